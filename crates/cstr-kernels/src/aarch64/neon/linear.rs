//! The `neon` level's half of the packed linear kernel ([`crate::linear::driver`]): 4-lane
//! `float32x4_t` vectors, register blocks of 6 tokens × 4 vectors (one packed 16-output block).
//!
//! Why 6 × 4: NEON has 32 vector registers. 6 × 4 = 24 accumulators, the 4 weight vectors of
//! one input (a 64-byte row of the packed block, loaded as two `ldp q`), and the broadcast
//! token value (`fmla` by element takes it from lane 0 of a register loaded with `ldr s`) make
//! 29, leaving spare registers for the compiler; 7 rows would need 33. Four vectors are one
//! packed block, so the weight rows a block reads are contiguous (the common packing), and each
//! input costs 24 `fmla` (96 useful FMAs) for 4 + 6 loads. NEON is part of the aarch64
//! baseline: the entry needs no `#[target_feature]`.

use std::arch::aarch64::float32x4_t;

use crate::isa::Level;
use crate::linear::driver::{Call, LinearLevel, drive};

/// The NEON level.
pub(crate) struct Neon;

impl LinearLevel for Neon {
    type V = float32x4_t;
    const LEVEL: Level = Level::Neon;
    const ROWS: usize = 6;
    const VECS: usize = 4;

    unsafe fn run(call: &Call<'_>) {
        // SAFETY: NEON is baseline on aarch64; the rest is the caller's contract.
        unsafe { drive::<Self>(call) }
    }
}
