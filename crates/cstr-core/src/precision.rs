//! Arithmetic precision of the forward pass.

use std::fmt;
use std::str::FromStr;

use cstr_kernels::{Isa, Level};

use crate::error::{Error, Result};

/// How the heavy products are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// f32 everywhere: matches the official code (the parity tests' bar).
    #[default]
    F32,
    /// The transformer on AMX tiles with bf16 inputs and f32 sums: its linear projections,
    /// the attention logits and value products (heads of 32), and the fusion convolutions
    /// (`merge.0`, `merge.1`). The softmax, LayerNorm, the backbone, the tokenizer, the
    /// regression head and the context adjustment stay f32. Faster, not bit-faithful: see the
    /// README for the measured deviation. Needs a CPU with AMX-BF16 (Intel Sapphire Rapids or
    /// later) and Linux.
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

    /// Whether kernels at `isa` run the precision: bf16 is tied to the `amx` level.
    pub fn runs_at(self, isa: Isa) -> bool {
        match self {
            Precision::F32 => true,
            Precision::Bf16 => isa.level() == Level::Amx,
        }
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
