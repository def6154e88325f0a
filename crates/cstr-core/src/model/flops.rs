//! The project's FLOP count of one forward pass, per [`Stage`]: the one place it is written.
//!
//! What counts: 2 FLOPs per multiply-add of the network's products — convolutions (including the
//! tokenizer's transposed ones), linear layers and the attention's matrix products — with the
//! layer shapes of the official code (`module/*.py`) at a padded input of `h × w`. Element-wise
//! work (biases, BatchNorm, LayerNorm, activations, softmax, Sinkhorn, resizes, copies) counts
//! nothing: its time is the "time that is not FLOPs" of the roofline.
//!
//! Where the native engine computes a product with less arithmetic, the count is still the
//! plain product's, as useful work: Winograd convolutions count the direct convolution's
//! FLOPs; the column attention's `out_proj` folded into the row attention's projection counts
//! both; `merge.0`'s context block, applied before the resize, counts at the main width.
//! Two departures from the official code, both of work that is not needed:
//! - the position projections count the `2L−1` distinct encoding rows of a sequence of length
//!   L (the official code gathers and projects an `L×L` tensor of them in every call, repeating
//!   each row; counting that would credit ≈150 GFLOP of repetition at KITTI size);
//! - the last layer counts only what its left-update logits need (the official code also
//!   computes a fusion, a context cross-attention and an attention output there, and drops
//!   them).

use super::profile::Stage;

/// Channels of the transformer (`channel_dim`), heads do not change the count.
const C: u64 = 128;

/// `2·cin·cout·k²` per output pixel, at `pixels` output pixels.
fn conv(cin: u64, cout: u64, k: u64, pixels: u64) -> u64 {
    2 * cin * cout * k * k * pixels
}

/// Output size of a 3×3 (padding 1) or 1×1 (padding 0) convolution of stride 2.
fn halve(n: u64) -> u64 {
    n.div_ceil(2)
}

/// The backbone of both images (`feat_extractor_backbone.py`).
fn backbone(h: u64, w: u64) -> u64 {
    let (h2, w2) = (halve(h), halve(w));
    let (h4, w4) = (halve(h2), halve(w2));
    let (h8, w8) = (halve(h4), halve(w4));
    let (p2, p4, p8) = (h2 * w2, h4 * w4, h8 * w8);
    let in_conv = conv(3, 16, 3, p2) + conv(16, 16, 3, p2) + conv(16, 32, 3, p2);
    // Each stage: a strided block (conv1, conv2, 1×1 downsample), then two plain blocks.
    let stage = |cin: u64, cout: u64, pixels: u64| {
        conv(cin, cout, 3, pixels)
            + conv(cout, cout, 3, pixels)
            + conv(cin, cout, 1, pixels)
            + 4 * conv(cout, cout, 3, pixels)
    };
    let spp: u64 = [16, 8, 4, 2].iter().map(|&k| conv(128, 32, 1, (h8 / k) * (w8 / k))).sum();
    2 * (in_conv + stage(32, 64, p4) + stage(64, 128, p8) + spp)
}

/// A torchvision dense block of 4 layers (growth 16, bottleneck 64) on `cin` channels.
fn dense_block(cin: u64, pixels: u64) -> u64 {
    (0..4).map(|i| conv(cin + 16 * i, 64, 1, pixels) + conv(64, 16, 3, pixels)).sum()
}

/// The tokenizer of both images (`feat_extractor_tokenizer.py`): each transposed convolution
/// (64→64, 3×3, stride 2) multiplies every input pixel by all 9 taps.
fn tokenizer(h: u64, w: u64) -> u64 {
    let (h4, w4) = (h.div_ceil(4), w.div_ceil(4));
    let (h8, w8) = (h.div_ceil(8), w.div_ceil(8));
    let (h16, w16) = (h.div_ceil(16), w.div_ceil(16));
    let per_image = dense_block(128, h16 * w16)
        + conv(64, 64, 3, h16 * w16)
        + dense_block(64 + 128, h8 * w8)
        + conv(64, 64, 3, h8 * w8)
        + dense_block(64 + 64, h4 * w4);
    2 * per_image
}

/// One attention call over `sequences` sequences of length `len`: q|k|v projections of every
/// token, the q and k projections of the `2·len − 1` encoding rows, the four `len × len`
/// products (q·k, q·k_r, k·q_r, attention·v) and `out_proj`.
fn attention(sequences: u64, len: u64) -> u64 {
    let tokens = sequences * len;
    2 * tokens * C * 3 * C + positions(len) + sequences * 4 * 2 * len * len * C + 2 * tokens * C * C
}

/// q and k projections of the `2·len − 1` distinct encoding rows.
fn positions(len: u64) -> u64 {
    2 * (2 * len - 1) * C * 2 * C
}

/// What the last layer's masked left update needs: q and k projections, the position
/// projections and the three logit products (no values, no output).
fn attention_logits(sequences: u64, len: u64) -> u64 {
    let tokens = sequences * len;
    2 * tokens * C * 2 * C + positions(len) + sequences * 3 * 2 * len * len * C
}

/// Transformer layer `layer` of `layers` at 1/4 resolution `h4 × w4` (context width ⌊w4/2⌋).
fn attention_layer(h4: u64, w4: u64, layer: usize, layers: usize) -> u64 {
    let wc = w4 / 2;
    // Self: column attention (sequences = columns of both images), then row attention.
    let main_self = attention(2 * w4, h4) + attention(2 * h4, w4);
    // Cross: right then left update, one image's rows each.
    let main_cross = attention(h4, w4);
    if layer + 1 == layers {
        return main_self + main_cross + attention_logits(h4, w4);
    }
    let context_self = attention(2 * wc, h4) + attention(2 * h4, wc);
    main_self + context_self + 2 * main_cross + 2 * attention(h4, wc)
}

/// `merge.0` (1×1, 2C→C) and `merge.1` (3×3, C→C) over the `2h4 × w4` plane, every layer but
/// the last.
fn path_fusion(h4: u64, w4: u64, layers: usize) -> u64 {
    let pixels = 2 * h4 * w4;
    (layers as u64).saturating_sub(1) * (conv(2 * C, C, 1, pixels) + conv(C, C, 3, pixels))
}

/// `masknet` (3×3 C→2C, 1×1 2C→144) on the left image's tokens.
fn upsampling(h4: u64, w4: u64) -> u64 {
    conv(C, 2 * C, 3, h4 * w4) + conv(2 * C, 144, 1, h4 * w4)
}

/// The context adjustment layer at full resolution: the disparity head (in_conv, 8 residual
/// blocks of 3×3 17→64 and 64→16, out_conv) and the occlusion head (five 3×3 convs).
fn context_adjustment(h: u64, w: u64) -> u64 {
    let pixels = h * w;
    let disparity =
        conv(4, 16, 3, pixels) + 8 * (conv(17, 64, 3, pixels) + conv(64, 16, 3, pixels)) + conv(16, 1, 3, pixels);
    let occlusion = conv(4, 16, 3, pixels) + 3 * conv(16, 16, 3, pixels) + conv(16, 1, 3, pixels);
    disparity + occlusion
}

/// The FLOPs of `stage` for a padded input of `h × w` with `layers` transformer layers.
pub fn stage_flops(stage: Stage, h: usize, w: usize, layers: usize) -> u64 {
    let (h, w) = (h as u64, w as u64);
    let (h4, w4) = (h.div_ceil(4), w.div_ceil(4));
    match stage {
        Stage::Backbone => backbone(h, w),
        Stage::Tokenizer => tokenizer(h, w),
        Stage::PositionEncodings | Stage::Regression => 0,
        Stage::Attention(layer) if layer < layers => attention_layer(h4, w4, layer, layers),
        Stage::Attention(_) => 0,
        Stage::PathFusion => path_fusion(h4, w4, layers),
        Stage::Upsampling => upsampling(h4, w4),
        Stage::ContextAdjustment => context_adjustment(h, w),
    }
}

/// The FLOPs of the whole forward pass.
pub fn total_flops(h: usize, w: usize, layers: usize) -> u64 {
    Stage::all(layers).into_iter().map(|s| stage_flops(s, h, w, layers)).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::StateDict;
    use std::path::Path;

    /// The committed two-layer fixture's input size and weights.
    const FIXTURE: (usize, usize, usize) = (136, 212, 2);

    #[test]
    fn stage_counts_match_an_independent_count() {
        // `python3 scripts/flop-reference.py 136 212 2`: the shapes pushed through the official
        // module structure, layer by layer.
        let (h, w, layers) = FIXTURE;
        let want = [
            (Stage::Backbone, 3_194_203_648),
            (Stage::Tokenizer, 839_852_032),
            (Stage::PositionEncodings, 0),
            (Stage::Attention(0), 2_824_175_616),
            (Stage::Attention(1), 1_816_309_248),
            (Stage::PathFusion, 1_299_054_592),
            (Stage::Regression, 0),
            (Stage::Upsampling, 1_195_720_704),
            (Stage::ContextAdjustment, 9_250_228_224),
        ];
        let got: Vec<(Stage, u64)> =
            Stage::all(layers).into_iter().map(|s| (s, stage_flops(s, h, w, layers))).collect();
        assert_eq!(got, want);
        assert_eq!(total_flops(h, w, layers), 20_419_544_064);
        // The same script at KITTI size with the released checkpoint's 6 layers.
        assert_eq!(total_flops(375, 1242, 6), 848_774_375_040);
    }

    /// 2 × (weights of the convolutions under `prefix`, from the file) × output pixels: every
    /// convolution of the context adjustment layer runs at full resolution, both of `masknet` at
    /// 1/4.
    fn from_weights(dict: &StateDict, prefix: &str, pixels: usize) -> u64 {
        let weights: usize = dict
            .tensors()
            .filter(|(k, t)| {
                k.starts_with(prefix) && (k.ends_with(".weight") || k.ends_with(".weight_v")) && t.shape.len() == 4
            })
            .map(|(_, t)| t.shape.iter().product::<usize>())
            .sum();
        2 * (weights * pixels) as u64
    }

    #[test]
    fn full_resolution_counts_match_the_weight_tensors() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/syn-136x212-L2/weights.safetensors");
        let dict = StateDict::from_safetensors_file(&path).expect("fixture weights");
        let (h, w, layers) = FIXTURE;
        let cal = from_weights(&dict, "regression_head.cal.", h * w);
        assert_eq!(stage_flops(Stage::ContextAdjustment, h, w, layers), cal);
        let masknet = from_weights(&dict, "regression_head.masknet.", h.div_ceil(4) * w.div_ceil(4));
        assert_eq!(stage_flops(Stage::Upsampling, h, w, layers), masknet);
    }
}
