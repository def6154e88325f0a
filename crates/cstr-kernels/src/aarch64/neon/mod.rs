//! NEON kernels: the `neon` level. Each is a level's half of a shared family driver (its
//! register-block microkernel and lane width, 4 f32 lanes and 32 vector registers), the other
//! halves being the x86 levels' under `x86_64/`.

pub mod attention;
pub mod conv;
pub mod linear;
pub mod winograd;
pub mod winograd_nhwc;

use crate::isa::{Isa, Level};

/// Whether this CPU runs these kernels: the soundness check of their safe entry points (which
/// kernels run is the caller's `Isa`).
pub fn available() -> bool {
    Isa::detected().has(Level::Neon)
}
