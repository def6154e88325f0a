//! Shared inputs for the criterion benchmarks (built outside the timed loops).

use std::path::{Path, PathBuf};

pub mod peak;

pub use cstr_core::testing::noise;
use cstr_core::{NormalizedImage, StateDict};

// Every bench binary links this crate, and so `cstr-alloc`'s global allocator (mimalloc, the
// CLI's), at mimalloc's defaults: no engine tuning, the same for every bench.
use cstr_alloc as _;

/// The committed two-layer fixture's weights.
pub fn fixture_weights() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../crates/cstr-core/tests/fixtures/syn-136x212-L2/weights.safetensors")
}

/// A state dict with the released checkpoint's depth (6 layers), made from the two-layer
/// fixture by repeating its transformer layers: the cost of the real model, random values.
pub fn six_layer_weights() -> StateDict {
    let two = StateDict::from_safetensors_file(&fixture_weights()).expect("fixture weights");
    let mut dict = StateDict::new();
    for (key, tensor) in two.tensors() {
        match layer_of(key) {
            Some((prefix, layer, rest)) => {
                for target in (0..6).filter(|t| t % 2 == layer) {
                    dict.insert(format!("{prefix}{target}{rest}"), tensor.clone());
                }
            }
            None => dict.insert(key.clone(), tensor.clone()),
        }
    }
    dict
}

/// Splits `transformer.self_attn_layers.1.norm1.weight` into (`…layers.`, 1, `.norm1.weight`).
fn layer_of(key: &str) -> Option<(&str, usize, &str)> {
    ["transformer.self_attn_layers.", "transformer.cross_attn_layers."].iter().find_map(|prefix| {
        let rest = key.strip_prefix(prefix)?;
        let (index, _) = rest.split_once('.')?;
        Some((&key[..prefix.len()], index.parse().ok()?, &rest[index.len()..]))
    })
}

/// A deterministic textured stereo pair of `h × w` (the right image shifted by `shift` px).
pub fn synthetic_pair(h: usize, w: usize, shift: usize) -> (NormalizedImage, NormalizedImage) {
    let image = |offset: usize| {
        let data = (0..3 * h * w)
            .map(|i| {
                let (c, y, x) = (i / (h * w), (i / w) % h, i % w + offset);
                (((x * 7 + y * 3 + c * 5) % 23) as f32 / 11.0 - 1.0) * 0.8
            })
            .collect();
        NormalizedImage::from_normalized(data, w, h).expect("valid size")
    };
    (image(shift), image(0))
}

/// The CPU's model name (Linux), for the benches that print their machine beside their figures.
pub fn cpu_name() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let name = info.lines().find_map(|l| l.strip_prefix("model name").and_then(|r| r.split_once(':')));
    name.map_or_else(|| "unknown CPU".into(), |(_, n)| n.trim().to_string())
}

/// The 1-, 5- and 15-minute load averages (Linux): a shared machine's neighbours, beside a figure.
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map_or_else(|_| "?".into(), |l| l.split(' ').take(3).collect::<Vec<_>>().join(" "))
}
