//! The subcommands, and the model options they share.

pub mod eval;
pub mod predict;
pub mod weights;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use cstr_core::{Backend, Level, Model, Precision};

/// How to load and run the model.
#[derive(Args, Debug, Clone)]
pub struct ModelArgs {
    /// CSTR weights (.safetensors; make one from a checkpoint with `cstr-cli convert`).
    /// Default: $CSTR_WEIGHTS, else the first .safetensors in the data folder ($XDG_DATA_HOME/cstr-rs or
    /// ~/.local/share/cstr-rs on Linux)
    #[arg(long, value_name = "W.safetensors")]
    pub weights: Option<PathBuf>,
    /// Engine: native (the host kernels), or the burn engine on flex, ndarray or wgpu (wgpu only
    /// in builds with the `wgpu` feature)
    #[arg(long, default_value_t = Backend::Native, value_parser = parse_backend)]
    pub backend: Backend,
    /// Arithmetic: f32 (matches the official code) or bf16 (the transformer's and the fusion's
    /// products with bf16 inputs and f32 sums: faster, not bit-faithful; needs a bf16 dot
    /// product: AVX512-BF16 (AMD Zen 4/5, Intel Cooper Lake and later), AMX-BF16 or Arm FEAT_BF16)
    #[arg(long, default_value_t = Precision::F32, value_parser = parse_precision)]
    pub precision: Precision,
    /// Instruction-set level of the host kernels (the native engine's; on flex and ndarray the
    /// burn engine's custom operations'): portable, avx2, avx512, amx or neon (default: the
    /// highest this CPU has, capped by $CSTR_ISA)
    #[arg(long, value_name = "LEVEL", value_parser = parse_isa)]
    pub isa: Option<Level>,
    /// Worker threads (default: one per core)
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Refuse inputs whose estimated peak memory is above SIZE (e.g. 4G, 512M, or `none`).
    /// Default: 80% of the machine's memory
    #[arg(long, value_name = "SIZE", value_parser = parse_size)]
    pub max_memory: Option<MemoryLimit>,
}

/// A `--max-memory` value: bytes, or no limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryLimit(pub Option<u64>);

/// `123`, `512K`, `512M`, `4G`, `1.5G` (powers of 1024) or `none`.
pub fn parse_size(text: &str) -> Result<MemoryLimit, String> {
    let t = text.trim();
    if t.eq_ignore_ascii_case("none") {
        return Ok(MemoryLimit(None));
    }
    let (number, unit) = t.split_at(t.find(|c: char| c.is_ascii_alphabetic()).unwrap_or(t.len()));
    let scale: u64 = match unit.to_ascii_uppercase().trim_end_matches(['B', 'I']) {
        "" => 1,
        "K" => 1 << 10,
        "M" => 1 << 20,
        "G" => 1 << 30,
        "T" => 1 << 40,
        _ => return Err(format!("`{text}`: expected a size such as 512M, 4G or none")),
    };
    let value: f64 =
        number.trim().parse().map_err(|_| format!("`{text}`: expected a size such as 512M, 4G or none"))?;
    if !value.is_finite() || value <= 0.0 {
        return Err(format!("`{text}`: the size must be positive"));
    }
    Ok(MemoryLimit(Some((value * scale as f64) as u64)))
}

/// 80 % of `MemTotal` from /proc/meminfo, where the system tells it.
fn default_memory_limit() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kb: u64 =
        info.lines().find_map(|l| l.strip_prefix("MemTotal:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kb * 1024 / 10 * 8)
}

fn parse_backend(text: &str) -> Result<Backend, String> {
    text.parse().map_err(|e: cstr_core::Error| e.to_string())
}

fn parse_precision(text: &str) -> Result<Precision, String> {
    text.parse().map_err(|e: cstr_core::Error| e.to_string())
}

pub fn parse_isa(text: &str) -> Result<Level, String> {
    text.parse().map_err(|e: cstr_core::IsaError| e.to_string())
}

impl ModelArgs {
    /// Sizes the thread pool (before any parallel work starts) and loads the weights.
    pub fn load(&self) -> Result<Model> {
        if let Some(threads) = self.threads {
            cstr_core::set_num_threads(threads)?;
        }
        let weights = self.weights_path()?;
        let limit = self.max_memory.map_or_else(default_memory_limit, |m| m.0);
        if self.backend == cstr_core::Backend::Native {
            cstr_alloc::tune_for_native(cstr_alloc::Scope::Process);
        }
        // Weights errors from the model name tensors, not the file: add it.
        let model = Model::load(&weights, self.backend).with_context(|| weights.display().to_string())?;
        warn_if_random(&weights, model.random_weights());
        let model = match self.isa {
            Some(level) => model.with_isa(level)?,
            None => model,
        };
        Ok(model.with_precision(self.precision)?.with_max_memory(limit))
    }

    /// `--weights`, else `$CSTR_WEIGHTS`, else the user's data folder (`cstr_core::find_weights`).
    pub fn weights_path(&self) -> Result<PathBuf> {
        match &self.weights {
            Some(path) => Ok(path.clone()),
            None => Ok(cstr_core::find_weights()?),
        }
    }
}

/// One line on stderr when the weights' file says they are random (the committed fixture's):
/// their maps look like depth and are not.
pub fn warn_if_random(weights: &std::path::Path, marker: Option<&str>) {
    if let Some(marker) = marker {
        eprintln!("warning: {}", cstr_core::weights::random_weights_warning(weights, marker));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_in_powers_of_1024() {
        assert_eq!(parse_size("512M"), Ok(MemoryLimit(Some(512 << 20))));
        assert_eq!(parse_size("4G"), Ok(MemoryLimit(Some(4 << 30))));
        assert_eq!(parse_size("1.5GiB"), Ok(MemoryLimit(Some(3 << 29))));
        assert_eq!(parse_size("2048"), Ok(MemoryLimit(Some(2048))));
        assert_eq!(parse_size("none"), Ok(MemoryLimit(None)));
        assert!(parse_size("lots").is_err());
        assert!(parse_size("-1G").is_err());
        assert!(parse_size("3X").is_err());
    }
}
