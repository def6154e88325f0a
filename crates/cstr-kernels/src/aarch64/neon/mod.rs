//! NEON kernels: the `neon` level. Each is a level's half of a shared family driver (its
//! register-block microkernel and lane width, 4 f32 lanes and 32 vector registers), the other
//! halves being the x86 levels' under `x86_64/`. Where the CPU has Arm FEAT_BF16
//! ([`crate::isa::Bf16Dot::NeonBf16`]), the bf16 halves beside them use `bfdot` ([`bf16`]).

pub mod attention;
pub mod bf16;
pub mod conv;
pub mod linear;
pub mod winograd;
pub mod winograd_nhwc;

use crate::isa::{Bf16Dot, Isa, Level};

/// Whether this CPU runs these kernels: the soundness check of their safe entry points (which
/// kernels run is the caller's `Isa`).
pub fn available() -> bool {
    Isa::detected().has(Level::Neon)
}

/// Whether this CPU runs the FEAT_BF16 kernels of this level (the `neon` level with
/// [`Bf16Dot::NeonBf16`]): the soundness check of their entry points.
pub fn bf16_available() -> bool {
    Isa::detected().bf16_dot() == Some(Bf16Dot::NeonBf16)
}
