//! The `avx2` level's half of the packed linear kernel ([`crate::linear::driver`]): 8-lane
//! `__m256` vectors, register blocks of 6 tokens × 2 vectors (one packed 16-output block: 12
//! accumulators, 2 weight vectors and a broadcast of the 16 registers), compiled with AVX2 and
//! FMA. The sums run in the driver's order, so the outputs are the `avx512` level's.

use std::arch::x86_64::__m256;

use crate::isa::Level;
use crate::linear::driver::{Call, LinearLevel, drive};

/// The AVX2+FMA level.
pub(crate) struct Avx2;

impl LinearLevel for Avx2 {
    type V = __m256;
    type Step = __m256;
    const LEVEL: Level = Level::Avx2;
    const ROWS: usize = 6;
    const VECS: usize = 2;

    #[target_feature(enable = "avx2,fma")]
    unsafe fn run(call: &Call<'_>) {
        // SAFETY: AVX2 and FMA are enabled here; the rest is the caller's contract.
        unsafe { drive::<Self>(call) }
    }
}
