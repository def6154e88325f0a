//! The f32 vector of each SIMD level behind one trait, so that a kernel family's driver (its
//! tiling, task split, bounds checks, transforms and loops) is written once and a level
//! contributes only its register-block microkernel and its lane width.
//!
//! # Why `std::arch` behind our own trait
//! The project's kernels must give the same bits as the ones they replaced at each x86 level
//! (the KITTI disparity is compared with `cmp`), so each level's vector operation has to be
//! exactly the instruction it was before: `vfmadd…ps` where an FMA was, the level's own masked
//! loads, its own lane-reduction order and its own `exp`. A wrapper we own states that mapping
//! one intrinsic per method, and generic code over it compiles to the instructions a
//! hand-written kernel would have, in the same order. pulp's `Simd` (which `gemm` brings in) and
//! macerator (burn's) are portable-SIMD layers with their own choice of instructions for
//! reductions, masks and tails; adopting them would change those sums and add a dependency the
//! kernel crate does not otherwise need, for the dozen operations these kernels use.
//!
//! # Contract
//! The methods are `#[inline(always)]` wrappers of one intrinsic each (or a short fixed
//! sequence), without a `#[target_feature]` of their own: code generic over [`F32Vector`] must
//! itself be `#[inline(always)]` and reached from a level's `#[target_feature]` function
//! (x86-64), where the intrinsics inline as if written there. On aarch64, NEON is part of the
//! target's baseline, so any function may use `float32x4_t`.
//!
//! Implementations: `__m256` (`avx2`: AVX2 + FMA), `__m512` (`avx512`: AVX-512F) in
//! `simd/x86_64.rs`; `float32x4_t` (`neon`) in `simd/aarch64.rs`.

#[cfg(target_arch = "aarch64")]
mod aarch64;
#[cfg(target_arch = "x86_64")]
mod x86_64;

/// An f32 vector of one level and the operations the shared kernels need.
///
/// # Safety
/// Every method needs the CPU features of its level: AVX2 and FMA for `__m256`, AVX-512F for
/// `__m512`, NEON for `float32x4_t`; pointers must be valid for the lanes they touch (all
/// `LANES` for the plain loads and stores, the mask's lanes for the masked ones).
// Some methods wait for the families that move onto shared drivers.
#[allow(dead_code)]
pub(crate) trait F32Vector: Copy {
    /// f32 values per vector.
    const LANES: usize;
    /// A set of lanes, for loads and stores at the ends of rows.
    type Mask: Copy;

    /// All lanes zero.
    unsafe fn zero() -> Self;
    /// All lanes `x`.
    unsafe fn splat(x: f32) -> Self;
    /// `LANES` values from `p` (unaligned).
    unsafe fn load(p: *const f32) -> Self;
    /// `self` to `LANES` values at `p` (unaligned).
    unsafe fn store(self, p: *mut f32);
    /// Lane-wise `self + b`.
    unsafe fn add(self, b: Self) -> Self;
    /// Lane-wise `self − b`.
    unsafe fn sub(self, b: Self) -> Self;
    /// Lane-wise `self · b`.
    unsafe fn mul(self, b: Self) -> Self;
    /// Lane-wise `max(self, b)`.
    unsafe fn max(self, b: Self) -> Self;
    /// Lane-wise `a·b + c`, rounded once.
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self;
    /// Lane-wise `c − a·b`, rounded once.
    unsafe fn neg_mul_add(a: Self, b: Self, c: Self) -> Self;

    /// Lanes `λ` with `0 ≤ start + λ < end` (so `range_mask(0, n)` is the first `n`).
    unsafe fn range_mask(start: isize, end: isize) -> Self::Mask;
    /// The mask's lanes from `p`, zero elsewhere; lanes outside the mask are not read, so `p`
    /// may point outside an allocation there (form it with wrapping arithmetic).
    unsafe fn load_masked(mask: Self::Mask, p: *const f32) -> Self;
    /// The mask's lanes of `self` to `p`; lanes outside the mask are not written.
    unsafe fn store_masked(self, mask: Self::Mask, p: *mut f32);

    /// The sum of the lanes, in the level's fixed order.
    unsafe fn reduce_add(self) -> f32;
    /// The largest lane.
    unsafe fn reduce_max(self) -> f32;

    // Winograd family (`conv::winograd`): the lane shuffles of its NCHW transforms, where
    // column tiles run along the lanes.

    /// The even then the odd elements of the `2·LANES` consecutive values `a`, `b`.
    unsafe fn deinterleave(a: Self, b: Self) -> (Self, Self);
    /// `(a₀ b₀ a₁ b₁ …)`: the lanes of `a` and `b` alternated, as two vectors in order.
    unsafe fn interleave(a: Self, b: Self) -> (Self, Self);
}
