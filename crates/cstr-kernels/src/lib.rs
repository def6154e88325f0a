//! `cstr-kernels`: the host compute kernels of cstr-rs, behind safe APIs and one
//! instruction-set switch.
//!
//! Every kernel takes an [`Isa`], a level this CPU is known to have (see [`isa`]): `portable`,
//! `avx2`, `avx512` or `amx` on x86-64, `portable` or `neon` on aarch64. The model code
//! (`cstr-core`) says what is computed and calls these; this crate says how. Its entry points
//! take slices or small view types and check them against the shapes they are given (a
//! mismatch panics with the sizes), so that no caller needs `unsafe`.
//!
//! # Layout
//! One module per kernel family at the crate root, each with its safe wrapper, its portable
//! code and, for the SIMD families, its shared driver; the levels' halves below
//! `x86_64/<level>/` and `aarch64/<level>/`, compiled only for their architecture:
//!
//! | family | safe wrapper | shared driver | levels' halves |
//! |---|---|---|---|
//! | GEMM | [`gemm::matmul`] | — (the `gemm` crate per level, see [`gemm`]) | — |
//! | linear layers | [`linear::Linear::forward_block`] | [`linear::driver`] (packing common to the levels) | `x86_64::{avx2, avx512}::linear`, `aarch64::neon::linear`; `x86_64::amx` (bf16) |
//! | direct 3×3 convolution | [`conv`] | [`conv::direct`] | `x86_64::{avx2, avx512}::conv`, `aarch64::neon::conv` |
//! | Winograd F(2×2, 3×3), NCHW and NHWC, and the context adjustment's band walk | [`conv::layer::Conv`], [`conv::residual`] | [`conv::winograd`], [`conv::winograd_nhwc`] | `x86_64::{avx2, avx512}::{winograd, winograd_nhwc}`, `aarch64::neon::{winograd, winograd_nhwc}`; `x86_64::amx` (bf16) |
//! | strided and transposed convolutions | [`conv`] | — (im2col + GEMM) | — |
//! | attention | [`attention::attend`], [`attention::summed_logits`] | `attention::blocked` | `x86_64::{avx2, avx512}::attention`, `aarch64::neon::attention`; `x86_64::amx::attention` (bf16) |
//! | exp, softmax, LayerNorm, Sinkhorn | [`fast_math`], [`layer_norm`], [`sinkhorn`] | one auto-vectorised body, compiled per level by `multiversion!` (x86-64: AVX-512, AVX2+FMA and baseline copies; aarch64: the baseline copy is the NEON one; LayerNorm's mean pass has a NEON form) | — |
//! | scratch and fills | [`buffers`] | — | — |
//!
//! # Shared drivers, and adding a level
//! A SIMD family's tiling, task split, bounds checks, transforms, tails and loops are written
//! once, in arch-neutral code generic over a small per-family level trait (`LinearLevel`,
//! `Direct3x3Level`, `winograd::PairKernel`, `winograd_nhwc::Kernel`, `attention::blocked`'s
//! `Kernel`): the level's vector type behind `simd::F32Vector` (one intrinsic per method, so the
//! generic code compiles to the instructions a hand-written kernel would have, in the same
//! order), its register-block constants, the few steps that differ between instruction sets
//! (an `exp` rounding, a gather, a lane-indexed product), and a `#[target_feature]` entry that
//! compiles the driver for the level. A level is then one file per family implementing that
//! trait, one `pub mod` line, and one arm at the family's dispatch point (the one place that
//! reads the `Isa`). `simd/mod.rs` says why this is `std::arch` behind the crate's own trait
//! rather than pulp or macerator.
//!
//! The naive twins of the kernels (`reference` functions) are built for this crate's tests
//! and, with the `reference` feature, for other crates' tests; they are not public API.
#![deny(clippy::undocumented_unsafe_blocks)]

#[cfg(target_arch = "aarch64")]
pub mod aarch64;
pub mod attention;
pub mod bf16;
pub mod buffers;
pub mod conv;
pub mod fast_math;
pub mod gemm;
pub mod isa;
pub mod layer_norm;
pub mod linear;
pub mod par;
pub(crate) mod simd;
pub mod sinkhorn;
#[doc(hidden)]
pub mod testing;
#[cfg(target_arch = "x86_64")]
pub mod x86_64;

pub use isa::{Bf16Dot, Isa, IsaError, Level};
