//! The `avx512` level's half of the packed linear kernel ([`crate::linear::driver`]): 16-lane
//! `__m512` vectors, register blocks of 6 tokens × 4 vectors (64 outputs: 24 accumulators, 4
//! weight vectors and a broadcast of the 32 registers), compiled with AVX-512F.

use std::arch::x86_64::__m512;

use crate::isa::Level;
use crate::linear::driver::{Call, LinearLevel, drive};

/// The AVX-512F level.
pub(crate) struct Avx512;

impl LinearLevel for Avx512 {
    type V = __m512;
    const LEVEL: Level = Level::Avx512;
    const ROWS: usize = 6;
    const VECS: usize = 4;

    #[target_feature(enable = "avx512f")]
    unsafe fn run(call: &Call<'_>) {
        // SAFETY: AVX-512F is enabled here; the rest is the caller's contract.
        unsafe { drive::<Self>(call) }
    }
}
