//! Single-threaded matrix products on host buffers through the `gemm` crate, at the caller's
//! instruction-set level. Operands are slices read through (row, column) strides, so
//! transposes and column blocks cost nothing; every element a product reaches is checked to
//! lie inside its slice. Callers parallelise over independent tiles.
//!
//! `gemm` picks its own kernels from the CPU at run time (AVX-512 where the CPU has it, its
//! `x86-v4` feature being on). To make each level run what it says, the levels below
//! `avx512` call gemm's per-ISA entry points directly through `gemm-common`, the same code
//! `gemm` itself runs on a CPU of that level: its FMA (AVX2) kernels at `avx2`, its scalar
//! ones at `portable` on x86-64. Elsewhere (aarch64: NEON is the baseline) and at `avx512`
//! and above, `gemm` dispatches as always.

use gemm::Parallelism;

use crate::isa::Isa;
#[cfg(target_arch = "x86_64")]
use crate::isa::Level;

/// Whether the product overwrites the destination or is added to it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accumulate {
    Overwrite,
    Add,
}

/// An operand: a slice read at (row, column) strides in elements.
#[derive(Debug, Clone, Copy)]
pub struct Operand<'a> {
    data: &'a [f32],
    row_stride: usize,
    col_stride: usize,
}

impl<'a> Operand<'a> {
    /// A row-major matrix starting at `data[0]` with `row_stride` elements per row.
    pub fn rows(data: &'a [f32], row_stride: usize) -> Self {
        Self { data, row_stride, col_stride: 1 }
    }

    /// The transpose of a row-major matrix: element (r, c) read at `data[c·row_stride + r]`.
    pub fn transposed(data: &'a [f32], row_stride: usize) -> Self {
        Self { data, row_stride: 1, col_stride: row_stride }
    }

    /// Element (r, c) read at `data[r·row_stride + c·col_stride]`.
    pub fn strided(data: &'a [f32], row_stride: usize, col_stride: usize) -> Self {
        Self { data, row_stride, col_stride }
    }

    /// Panics unless every element of a `rows × cols` read lies inside the slice.
    fn check(&self, rows: usize, cols: usize, what: &str) {
        if rows > 0 && cols > 0 {
            let last = (rows - 1) * self.row_stride + (cols - 1) * self.col_stride;
            assert!(
                last < self.data.len(),
                "matmul {what}: a {rows}x{cols} read at strides ({}, {}) needs {} values, the slice has {}",
                self.row_stride,
                self.col_stride,
                last + 1,
                self.data.len()
            );
        }
    }
}

/// `dst[m×n] (+)= lhs[m×k] · rhs[k×n]`, `dst` row-major with `dst_stride` elements per row.
/// Panics with the sizes where an operand or `dst` is too short for the shape.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    isa: Isa,
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_stride: usize,
    lhs: Operand,
    rhs: Operand,
    acc: Accumulate,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst_stride >= n, "matmul dst: row stride {dst_stride} under {n} columns");
    let needed = (m - 1) * dst_stride + n;
    assert!(dst.len() >= needed, "matmul dst: {m}x{n} at stride {dst_stride} needs {needed} values, has {}", dst.len());
    // SAFETY: dst holds every element written (checked above) and, a unique borrow, overlaps
    // neither operand nor is touched by another thread.
    unsafe { matmul_to_ptr(isa, m, n, k, dst.as_mut_ptr(), dst_stride, lhs, rhs, acc) }
}

/// [`matmul`] into a raw destination, for tiles that several threads write at once.
///
/// # Safety
/// `dst` must be valid for writes of rows `0..m`, columns `0..n` at `dst_stride` apart, not
/// overlap the operands, and not be touched by anyone else meanwhile.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn matmul_to_ptr(
    isa: Isa,
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_stride: usize,
    lhs: Operand,
    rhs: Operand,
    acc: Accumulate,
) {
    if m == 0 || n == 0 {
        return;
    }
    lhs.check(m, k, "lhs");
    rhs.check(k, n, "rhs");
    // gemm computes dst = alpha·dst + beta·lhs·rhs, reading dst only when asked to.
    let read_dst = acc == Accumulate::Add;
    let (lhs_cs, lhs_rs) = (lhs.col_stride as isize, lhs.row_stride as isize);
    let (rhs_cs, rhs_rs) = (rhs.col_stride as isize, rhs.row_stride as isize);
    let (lhs, rhs) = (lhs.data.as_ptr(), rhs.data.as_ptr());
    let kernel = kernel_for(isa);
    // SAFETY: the operands' reads are checked above, dst's writes are the caller's contract,
    // and `kernel_for` only returns kernels of levels `isa` proves this CPU has.
    unsafe {
        kernel(
            m,
            n,
            k,
            dst,
            1,
            dst_stride as isize,
            read_dst,
            lhs,
            lhs_cs,
            lhs_rs,
            rhs,
            rhs_cs,
            rhs_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        )
    }
}

/// gemm's f32 entry point signature.
type GemmFn = unsafe fn(
    usize,
    usize,
    usize,
    *mut f32,
    isize,
    isize,
    bool,
    *const f32,
    isize,
    isize,
    *const f32,
    isize,
    isize,
    f32,
    f32,
    bool,
    bool,
    bool,
    Parallelism,
);

/// `gemm`'s own dispatch (its best kernel for this CPU).
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_dispatch(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_cs: isize,
    dst_rs: isize,
    read_dst: bool,
    lhs: *const f32,
    lhs_cs: isize,
    lhs_rs: isize,
    rhs: *const f32,
    rhs_cs: isize,
    rhs_rs: isize,
    alpha: f32,
    beta: f32,
    conj_dst: bool,
    conj_lhs: bool,
    conj_rhs: bool,
    parallelism: Parallelism,
) {
    // SAFETY: forwarded contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            dst_cs,
            dst_rs,
            read_dst,
            lhs,
            lhs_cs,
            lhs_rs,
            rhs,
            rhs_cs,
            rhs_rs,
            alpha,
            beta,
            conj_dst,
            conj_lhs,
            conj_rhs,
            parallelism,
        )
    }
}

#[cfg(target_arch = "x86_64")]
fn kernel_for(isa: Isa) -> GemmFn {
    if isa.has(Level::Avx512) {
        gemm_dispatch
    } else if isa.has(Level::Avx2) {
        capped::fma
    } else {
        capped::scalar
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn kernel_for(_isa: Isa) -> GemmFn {
    gemm_dispatch
}

/// gemm's per-ISA kernels, instantiated the way `gemm-common`'s `gemm_def!` does for its own
/// dispatch table (same micro-kernels, same blocking), so that each level gets exactly the
/// code `gemm` runs on a CPU of that level.
#[cfg(target_arch = "x86_64")]
mod capped {
    use gemm::Parallelism;
    use gemm_common::simd::MixedSimd;

    macro_rules! level_kernel {
        ($name:ident, $simd:ty, $ukr:path, $lanes:expr) => {
            /// # Safety
            /// gemm's contract for its pointers and strides, and a CPU with the level's features.
            #[allow(clippy::too_many_arguments)]
            pub unsafe fn $name(
                m: usize,
                n: usize,
                k: usize,
                dst: *mut f32,
                dst_cs: isize,
                dst_rs: isize,
                read_dst: bool,
                lhs: *const f32,
                lhs_cs: isize,
                lhs_rs: isize,
                rhs: *const f32,
                rhs_cs: isize,
                rhs_rs: isize,
                alpha: f32,
                beta: f32,
                conj_dst: bool,
                conj_lhs: bool,
                conj_rhs: bool,
                parallelism: Parallelism,
            ) {
                use $ukr as ukr;
                const N: usize = $lanes;
                let simd = <$simd as MixedSimd<f32, f32, f32, f32>>::try_new().expect("the level's CPU features");
                // SAFETY: forwarded contract; the micro-kernels are those of `simd`'s level.
                unsafe {
                    gemm_common::gemm::gemm_basic_generic::<
                        _,
                        f32,
                        N,
                        { ukr::MR_DIV_N * N },
                        { ukr::NR },
                        { ukr::MR_DIV_N },
                        { ukr::H_M },
                        { ukr::H_N },
                    >(
                        simd,
                        m,
                        n,
                        k,
                        dst,
                        dst_cs,
                        dst_rs,
                        read_dst,
                        lhs,
                        lhs_cs,
                        lhs_rs,
                        rhs,
                        rhs_cs,
                        rhs_rs,
                        alpha,
                        beta,
                        conj_dst,
                        conj_lhs,
                        conj_rhs,
                        |a, b, c| a * b + c,
                        &ukr::UKR,
                        &ukr::H_UKR,
                        false,
                        parallelism,
                    )
                }
            }
        };
    }

    level_kernel!(fma, gemm_common::simd::V3, gemm_f32::microkernel::fma::f32, 8);
    level_kernel!(scalar, gemm_common::simd::Scalar, gemm_f32::microkernel::scalar::f32, 1);
}

/// 64 bytes, 64-byte aligned: the unit of [`Aligned`].
#[derive(Debug, Clone, Copy, Default)]
#[repr(C, align(64))]
struct Line([u32; 16]);

/// A growable buffer of `T` (`f32` or `u16`) on cache-line boundaries: AMX tile rows that
/// straddle cache lines load and store at about half speed, so every buffer the tiles touch
/// is one of these.
#[derive(Debug, Clone, Default)]
pub struct Aligned<T> {
    lines: Vec<Line>,
    len: usize,
    _t: std::marker::PhantomData<T>,
}

impl<T: Copy + Default> Aligned<T> {
    /// Grows to at least `len` values (zero); keeps the contents otherwise.
    pub fn fit(&mut self, len: usize) {
        let lines = (len * size_of::<T>()).div_ceil(64);
        if self.lines.len() < lines {
            self.lines.resize(lines, Line::default());
        }
        self.len = self.lines.len() * 64 / size_of::<T>();
    }

    pub fn as_slice(&self) -> &[T] {
        // SAFETY: the lines hold `len` values of T (plain numbers, every bit pattern valid).
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast(), self.len) }
    }

    pub fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: as in `as_slice`, and the borrow is unique.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast(), self.len) }
    }
}

/// A pointer that tasks of one parallel loop share to write disjoint parts of one buffer.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SharedMut(pub *mut f32);
// SAFETY: every user documents why its tasks write disjoint elements.
unsafe impl Send for SharedMut {}
// SAFETY: as for Send.
unsafe impl Sync for SharedMut {}

impl SharedMut {
    /// The pointer. Closures call this rather than read `.0`, so that they capture the whole
    /// `SharedMut` (`Send`), not its raw-pointer field (which is not).
    pub fn get(&self) -> *mut f32 {
        self.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    #[test]
    fn strided_products_match_naive_sums_at_every_level() {
        for isa in Isa::available() {
            for (seed, (m, n, k)) in [(1, 1, 1), (3, 5, 7), (17, 33, 9), (64, 20, 128)].into_iter().enumerate() {
                let a = noise(m * k, seed as u64);
                let b = noise(n * k, 10 + seed as u64);
                let start = noise(m * n, 20 + seed as u64);
                for acc in [Accumulate::Overwrite, Accumulate::Add] {
                    let mut dst = start.clone();
                    // a is [m, k] row-major; b is stored [n, k] and read transposed
                    matmul(isa, m, n, k, &mut dst, n, Operand::rows(&a, k), Operand::transposed(&b, k), acc);
                    for i in 0..m {
                        for j in 0..n {
                            let dot: f64 = (0..k).map(|t| a[i * k + t] as f64 * b[j * k + t] as f64).sum();
                            let want = dot + if acc == Accumulate::Add { start[i * n + j] as f64 } else { 0.0 };
                            assert!(
                                (dst[i * n + j] as f64 - want).abs() < 1e-4,
                                "{isa} {m}x{n}x{k} {acc:?} at ({i},{j})"
                            );
                        }
                    }
                }
            }
        }
    }
}
