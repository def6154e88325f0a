//! Where each burn parameter comes from in the official state dict: one declarative table.
//!
//! The burn modules ask for their weights by their own module paths (`backbone.in_conv.1.weight`,
//! the path burn-store's `collect` gives the parameter), and [`official_key`] spells that path the
//! way `module/cstr.py`'s state dict does (`backbone.in_conv.3.weight`). The names differ because
//! burn's `Vec`s have no entries for PyTorch's parameter-free layers (ReLUs in `nn.Sequential`),
//! because a few official names are camel case, and because of what the loader folds:
//!
//! - a BatchNorm folded into the convolution before it is asked for as `{conv}.bn.*`;
//! - the tokenizer's unfoldable `norm1` (it follows a concatenation) as `{layer}.norm1.*`, giving
//!   the `norm1_scale` and `norm1_shift` parameters;
//! - the packed `in_proj_weight`/`in_proj_bias` as `{attention}.in_proj.{weight,bias}`, split into
//!   `in_proj_q`, `in_proj_k`, `in_proj_v`;
//! - a weight-normalised convolution as `{conv}.weight_g`/`{conv}.weight_v`, giving `weight`.
//!
//! A path that no row matches has the same name in both. Rows are tried in order; the first
//! match wins, so a row for a folded BatchNorm comes before the row for its convolution.

use std::borrow::Cow;
use std::sync::LazyLock;

use regex::Regex;

/// `(burn path pattern, official replacement)`, first match wins.
pub const KEY_MAP: &[(&str, &str)] = &[
    // Backbone: `in_conv` is conv, BN, ReLU three times; SPP `branch{n}` is pool, conv, BN, ReLU.
    (r"^backbone\.in_conv\.0\.bn\.", "backbone.in_conv.1."),
    (r"^backbone\.in_conv\.1\.bn\.", "backbone.in_conv.4."),
    (r"^backbone\.in_conv\.2\.bn\.", "backbone.in_conv.7."),
    (r"^backbone\.in_conv\.1\.", "backbone.in_conv.3."),
    (r"^backbone\.in_conv\.2\.", "backbone.in_conv.6."),
    (r"^(backbone\.resblock_[12]\.\d+)\.conv([12])\.bn\.", "$1.bn$2."),
    (r"^(backbone\.resblock_[12]\.\d+)\.downsample\.bn\.", "$1.downsample.1."),
    (r"^(backbone\.resblock_[12]\.\d+)\.downsample\.", "$1.downsample.0."),
    (r"^backbone\.branches\.0\.bn\.", "backbone.branch1.2."),
    (r"^backbone\.branches\.1\.bn\.", "backbone.branch2.2."),
    (r"^backbone\.branches\.2\.bn\.", "backbone.branch3.2."),
    (r"^backbone\.branches\.3\.bn\.", "backbone.branch4.2."),
    (r"^backbone\.branches\.0\.", "backbone.branch1.1."),
    (r"^backbone\.branches\.1\.", "backbone.branch2.1."),
    (r"^backbone\.branches\.2\.", "backbone.branch3.1."),
    (r"^backbone\.branches\.3\.", "backbone.branch4.1."),
    // Tokenizer: torchvision names dense layers from 1 and calls the BN after `conv1` `norm2`.
    (r"^(tokenizer\.(?:bottle_neck|dense_block\.\d+))\.layers\.0\.conv1\.bn\.", "$1.denselayer1.norm2."),
    (r"^(tokenizer\.(?:bottle_neck|dense_block\.\d+))\.layers\.1\.conv1\.bn\.", "$1.denselayer2.norm2."),
    (r"^(tokenizer\.(?:bottle_neck|dense_block\.\d+))\.layers\.2\.conv1\.bn\.", "$1.denselayer3.norm2."),
    (r"^(tokenizer\.(?:bottle_neck|dense_block\.\d+))\.layers\.3\.conv1\.bn\.", "$1.denselayer4.norm2."),
    (r"^(tokenizer\.(?:bottle_neck|dense_block\.\d+))\.layers\.0\.", "$1.denselayer1."),
    (r"^(tokenizer\.(?:bottle_neck|dense_block\.\d+))\.layers\.1\.", "$1.denselayer2."),
    (r"^(tokenizer\.(?:bottle_neck|dense_block\.\d+))\.layers\.2\.", "$1.denselayer3."),
    (r"^(tokenizer\.(?:bottle_neck|dense_block\.\d+))\.layers\.3\.", "$1.denselayer4."),
    (r"^(tokenizer\.up\.\d+)\.conv_trans\.", "$1.convTrans."),
    // Transformer: PyTorch's packed projections and LayerNorm's `weight`/`bias`.
    (r"^(transformer\..+)\.in_proj\.(weight|bias)$", "$1.in_proj_$2"),
    (r"^(transformer\..+\.norm[12])\.gamma$", "$1.weight"),
    (r"^(transformer\..+\.norm[12])\.beta$", "$1.bias"),
    // Regression head: `masknet` is conv, ReLU, conv; the context adjustment layer lives inside
    // the official head (burn's `Cstr` holds it beside); its blocks are conv, ReLU, conv and its
    // occlusion head conv, conv, ReLU, conv, conv, ReLU, conv.
    (r"^regression_head\.masknet\.1\.", "regression_head.masknet.2."),
    (r"^cal\.layers\.(\d+)\.module\.1\.", "regression_head.cal.layers.$1.module.2."),
    (r"^cal\.occ_head\.2\.", "regression_head.cal.occ_head.3."),
    (r"^cal\.occ_head\.3\.", "regression_head.cal.occ_head.4."),
    (r"^cal\.occ_head\.4\.", "regression_head.cal.occ_head.6."),
    (r"^cal\.", "regression_head.cal."),
];

static COMPILED: LazyLock<Vec<(Regex, &'static str)>> = LazyLock::new(|| {
    KEY_MAP.iter().map(|&(pattern, to)| (Regex::new(pattern).expect("KEY_MAP patterns are valid"), to)).collect()
});

/// The official state-dict name of the burn parameter (or fold input) at `burn_path`.
pub fn official_key(burn_path: &str) -> Cow<'_, str> {
    COMPILED
        .iter()
        .find(|(pattern, _)| pattern.is_match(burn_path))
        .map_or(Cow::Borrowed(burn_path), |(pattern, to)| pattern.replace(burn_path, *to))
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use burn::tensor::Device;
    use burn_store::ModuleSnapshot;

    use super::*;
    use crate::burn_engine::{Cstr, load};

    #[test]
    fn rows_spell_the_official_names() {
        let cases = [
            ("backbone.in_conv.0.weight", "backbone.in_conv.0.weight"),
            ("backbone.in_conv.2.bn.running_var", "backbone.in_conv.7.running_var"),
            ("backbone.in_conv.1.weight", "backbone.in_conv.3.weight"),
            ("backbone.resblock_2.0.conv2.bn.weight", "backbone.resblock_2.0.bn2.weight"),
            ("backbone.resblock_1.0.downsample.bn.bias", "backbone.resblock_1.0.downsample.1.bias"),
            ("backbone.resblock_1.0.downsample.weight", "backbone.resblock_1.0.downsample.0.weight"),
            ("backbone.branches.3.bn.running_mean", "backbone.branch4.2.running_mean"),
            ("tokenizer.dense_block.1.layers.3.conv1.bn.weight", "tokenizer.dense_block.1.denselayer4.norm2.weight"),
            ("tokenizer.bottle_neck.layers.0.norm1.bias", "tokenizer.bottle_neck.denselayer1.norm1.bias"),
            ("tokenizer.up.1.conv_trans.weight", "tokenizer.up.1.convTrans.weight"),
            (
                "transformer.self_attn_layers.5.self_attn3.in_proj.bias",
                "transformer.self_attn_layers.5.self_attn3.in_proj_bias",
            ),
            ("transformer.cross_attn_layers.0.norm2.gamma", "transformer.cross_attn_layers.0.norm2.weight"),
            ("regression_head.masknet.1.bias", "regression_head.masknet.2.bias"),
            ("cal.layers.7.module.1.weight_v", "regression_head.cal.layers.7.module.2.weight_v"),
            ("cal.occ_head.4.weight", "regression_head.cal.occ_head.6.weight"),
            ("cal.in_conv.bias", "regression_head.cal.in_conv.bias"),
            ("regression_head.phi", "regression_head.phi"),
        ];
        for (burn, official) in cases {
            assert_eq!(official_key(burn), official, "{burn}");
        }
    }

    /// The loader asks for tensors by burn paths that are the module's own parameter paths (as
    /// burn-store collects them), or fold inputs of one; every official tensor is asked for by
    /// exactly one path.
    #[test]
    fn the_loader_asks_by_the_modules_own_paths() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/syn-136x212-L2/weights.safetensors");
        let dict = load::read_safetensors(path.as_ref()).unwrap();
        let (model, requested) = Cstr::load_recording_keys(&dict, &Device::flex()).unwrap();
        let params: BTreeSet<String> = model.collect(None, None, false).into_iter().map(|t| t.name).collect();
        assert_eq!(params.len(), 276, "parameters of a two-layer CSTR");

        let officials: BTreeSet<String> = requested.iter().map(|k| official_key(k).into_owned()).collect();
        assert_eq!(officials.len(), requested.len(), "two burn paths name one official tensor");

        // What each fold input becomes in the module.
        let produced = |key: &str| -> Vec<String> {
            if let Some((conv, _)) = key.split_once(".bn.") {
                vec![format!("{conv}.bias")]
            } else if let Some(attn) = key.strip_suffix(".in_proj.weight") {
                ["q", "k", "v"].iter().map(|p| format!("{attn}.in_proj_{p}.weight")).collect()
            } else if let Some(attn) = key.strip_suffix(".in_proj.bias") {
                ["q", "k", "v"].iter().map(|p| format!("{attn}.in_proj_{p}.bias")).collect()
            } else if let Some((layer, _)) = key.split_once(".norm1.").filter(|_| key.starts_with("tokenizer.")) {
                vec![format!("{layer}.norm1_scale"), format!("{layer}.norm1_shift")]
            } else if let Some(conv) = key.strip_suffix(".weight_v") {
                vec![format!("{conv}.weight")]
            } else if key.ends_with(".weight_g") || key == "regression_head.phi" {
                vec![] // part of `weight`; phi is a constant, not a parameter
            } else {
                vec![key.to_string()]
            }
        };
        let made: BTreeSet<String> = requested.iter().flat_map(|k| produced(k)).collect();
        assert_eq!(made, params, "parameters the loader makes against the module's parameters");
    }
}
