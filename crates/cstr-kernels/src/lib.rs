//! `cstr-kernels`: the host compute kernels of cstr-rs, behind safe APIs and one
//! instruction-set switch.
//!
//! Every kernel takes an [`Isa`], a level this CPU is known to have (see [`isa`]): `portable`,
//! `avx2`, `avx512` or `amx` on x86-64, `portable` or `neon` on aarch64. The model code (`cstr-core`) says what is computed and calls
//! these; this crate says how. Its entry points take slices or small view types and check
//! them against the shapes they are given (a mismatch panics with the sizes), so that no
//! caller needs `unsafe`.
//!
//! # Layout
//! One module per kernel family at the crate root, each with its safe wrapper and its
//! portable code; the instruction-set-specific kernels below `x86_64/<level>/` (and, later,
//! `aarch64/`), compiled only for their architecture:
//!
//! | family | safe wrapper | level kernels |
//! |---|---|---|
//! | GEMM | [`gemm::matmul`] | `gemm` crate per level (see [`gemm`]) |
//! | linear layers | [`linear::Linear::forward_block`] | `x86_64::{avx2, avx512}::linear`, `x86_64::amx` |
//! | convolutions (NCHW, NHWC, strided, transposed) | [`conv`] | `x86_64::{avx2, avx512}::{conv, winograd, winograd_nhwc}`, `x86_64::amx` |
//! | attention | [`attention::attend`], [`attention::summed_logits`] | `x86_64::{avx2, avx512}::attention`, `x86_64::amx::attention` |
//! | exp, softmax, LayerNorm, Sinkhorn | [`fast_math`], [`layer_norm`], [`sinkhorn`] | one auto-vectorised body compiled per level by `multiversion!` (x86-64: AVX-512, AVX2+FMA, baseline copies; aarch64: the baseline copy is the NEON one) |
//! | scratch and fills | [`buffers`] | — |
//!
//! # Adding a level's kernels
//! Each family's safe wrapper dispatches on its `Isa` in one place (a `match`/`if` on
//! `isa.has(Level::…)`) to `x86_64::avx512::…` or to the portable code. The AVX-512 kernels'
//! inner `unsafe fn` signatures are the contract: an `x86_64::avx2` module whose kernels have
//! the same signatures slots in with one `pub mod` line in `x86_64/mod.rs` and one arm per
//! family at that dispatch point.
//!
//! The naive twins of the kernels (`reference` functions) are built for this crate's tests
//! and, with the `reference` feature, for other crates' tests; they are not public API.
#![deny(clippy::undocumented_unsafe_blocks)]

#[cfg(target_arch = "aarch64")]
pub mod aarch64;
pub mod attention;
pub mod buffers;
pub mod conv;
pub mod fast_math;
pub mod gemm;
pub mod isa;
pub mod layer_norm;
pub mod linear;
pub(crate) mod simd;
pub mod sinkhorn;
#[doc(hidden)]
pub mod testing;
#[cfg(target_arch = "x86_64")]
pub mod x86_64;

pub use isa::{Isa, IsaError, Level};
