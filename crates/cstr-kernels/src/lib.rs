//! `cstr-kernels`: the host compute kernels of cstr-rs, behind safe APIs and one
//! instruction-set switch.
//!
//! Every kernel takes an [`Isa`], a level this CPU is known to have (see [`isa`]): `portable`,
//! `avx2`, `avx512` or `amx`. The model code (`cstr-core`) says what is computed and calls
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
//! | linear layers | [`linear::Linear::forward_block`] | one driver, [`linear::driver`] (packing common to the levels); its levels' halves `x86_64::{avx2, avx512}::linear`, `aarch64::neon::linear`; `x86_64::amx` (bf16) |
//! | direct 3×3 convolution | [`conv`] | one driver, [`conv::direct`]; its levels' halves `x86_64::{avx2, avx512}::conv`, `aarch64::neon::conv`; `x86_64::amx` (bf16) |
//! | Winograd F(2×2, 3×3), NCHW and NHWC (drivers [`conv::winograd`], [`conv::winograd_nhwc`]) | [`conv::layer::Conv`], [`conv::residual`] | `x86_64::{avx2, avx512}::{winograd, winograd_nhwc}`, `aarch64::neon::{winograd, winograd_nhwc}` |
//! | attention | [`attention::attend`], [`attention::summed_logits`] | `x86_64::{avx2, avx512}::attention`, `x86_64::amx::attention` |
//! | exp, softmax, LayerNorm, Sinkhorn | [`fast_math`], [`layer_norm`], [`sinkhorn`] | compiled per level by `multiversion!` |
//! | scratch and fills | [`buffers`] | — |
//!
//! # Shared drivers
//! A family moved onto a shared driver (so far Winograd: [`conv::winograd`],
//! [`conv::winograd_nhwc`]) keeps its tiling, task split, bounds checks, transforms and loops
//! in arch-neutral code generic over a small per-family trait (the vector type, behind
//! `simd::F32Vector`, the register-block constants, the level's `#[target_feature]` entry and
//! its register-block microkernel); a level's module only implements that trait, and the
//! family's dispatch function (`winograd::pair_kernel`, `winograd_nhwc::kernel`) is the one
//! place that picks a level from the `Isa`. The family's module docs say how to add a level.
//!
//! # Adding a level's kernels
//! Each family's safe wrapper dispatches on its `Isa` in one place (a `match`/`if` on
//! `isa.has(Level::…)`) to `x86_64::avx512::…` or to the portable code. The AVX-512 kernels'
//! inner `unsafe fn` signatures are the contract: an `x86_64::avx2` module whose kernels have
//! the same signatures slots in with one `pub mod` line in `x86_64/mod.rs` and one arm per
//! family at that dispatch point.
//!
//! Families on a shared driver (linear layers: [`linear::driver`]; direct 3×3 convolution:
//! [`conv::direct`]) are written once, generic over a small per-family level trait
//! (`LinearLevel`, `Direct3x3Level`: the level's `simd::F32Vector` type, its register block, its
//! `#[target_feature]` entry, and optionally its own form of the register block's products);
//! a level adds one `impl` of that trait in `x86_64/<level>/` or `aarch64/<level>/` and one
//! arm at the family's dispatch point. Their packed layouts are common to the levels.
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
