//! Arithmetic precision of the forward pass.

use std::fmt;
use std::str::FromStr;

pub use cstr_kernels::isa::BF16_DOT_NEEDS;
use cstr_kernels::{Bf16Dot, Isa};

use crate::error::{Error, Result};

/// How the heavy products are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// f32 everywhere: matches the official code (the parity tests' bar).
    #[default]
    F32,
    /// bf16 inputs and f32 sums on the CPU's bf16 dot product ([`Bf16Dot`]: AVX512-BF16 at
    /// `avx512`, AMX tiles at `amx`, FEAT_BF16 at `neon`): the transformer's linear projections
    /// and the fusion convolutions (`merge.0`, `merge.1`) on every path, and the attention
    /// logits and value products where the path has kernels for them (AMX, heads of 32). The
    /// softmax, LayerNorm, the backbone, the tokenizer, the regression head and the context
    /// adjustment stay f32. Faster, not bit-faithful: docs/engines.md has the measured
    /// deviation on trained weights. Needs [`BF16_DOT_NEEDS`]; there is no emulation.
    Bf16,
}

impl Precision {
    pub const ALL: [Precision; 2] = [Precision::F32, Precision::Bf16];

    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }

    /// Whether this CPU (and OS) can run the precision at some level.
    pub fn is_supported(self) -> bool {
        self.runs_at(Isa::detected())
    }

    /// Whether kernels at `isa` run the precision: bf16 wherever the level has a bf16 dot
    /// product ([`Isa::bf16_dot`]).
    pub fn runs_at(self, isa: Isa) -> bool {
        match self {
            Precision::F32 => true,
            Precision::Bf16 => isa.bf16_dot().is_some(),
        }
    }

    /// The bf16 dot product this CPU runs bf16 on at its highest level, if any (what `info`
    /// reports).
    pub fn bf16_path() -> Option<Bf16Dot> {
        Isa::detected().bf16_dot()
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Precision {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "fp32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            other => Err(Error::InvalidInput(format!("unknown precision `{other}` (expected f32 or bf16)"))),
        }
    }
}
