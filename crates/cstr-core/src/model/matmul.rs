//! Single-threaded matrix products on host buffers through the `gemm` crate (the AVX-512
//! kernels burn-flex uses). Operands are given by pointer and (row, column) strides, so
//! transposes and column blocks cost nothing. Callers parallelise over independent tiles.

use gemm::Parallelism;

/// Whether the product overwrites the destination or is added to it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accumulate {
    Overwrite,
    Add,
}

/// An operand: pointer and (row, column) strides in elements.
#[derive(Debug, Clone, Copy)]
pub struct Operand {
    pub ptr: *const f32,
    pub row_stride: usize,
    pub col_stride: usize,
}

impl Operand {
    /// A row-major matrix starting at `data[0]` with `row_stride` elements per row.
    pub fn rows(data: &[f32], row_stride: usize) -> Self {
        Self { ptr: data.as_ptr(), row_stride, col_stride: 1 }
    }

    /// The transpose of a row-major matrix: element (r, c) read at `data[c·row_stride + r]`.
    pub fn transposed(data: &[f32], row_stride: usize) -> Self {
        Self { ptr: data.as_ptr(), row_stride: 1, col_stride: row_stride }
    }
}

/// `dst[m×n] (+)= lhs[m×k] · rhs[k×n]`, `dst` row-major with `dst_stride` elements per row.
///
/// # Safety
/// Every element reached through the strides must lie inside the buffers the pointers come
/// from, and `dst` must not overlap `lhs` or `rhs` nor be written by another thread meanwhile.
#[allow(clippy::too_many_arguments)]
pub unsafe fn matmul(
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
    // gemm computes dst = alpha·dst + beta·lhs·rhs, reading dst only when asked to.
    let read_dst = acc == Accumulate::Add;
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_stride as isize,
            read_dst,
            lhs.ptr,
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.ptr,
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// 64 bytes, 64-byte aligned: the unit of [`Aligned`].
#[derive(Debug, Clone, Copy, Default)]
#[repr(C, align(64))]
struct Line([u32; 16]);

/// A growable buffer of `T` (`f32` or `u16`) on cache-line boundaries: AMX tile rows that
/// straddle cache lines load and store at about half speed, so every buffer the tiles touch
/// is one of these.
#[derive(Debug, Clone, Default)]
pub(crate) struct Aligned<T> {
    lines: Vec<Line>,
    len: usize,
    _t: std::marker::PhantomData<T>,
}

impl<T: Copy + Default> Aligned<T> {
    /// Grows to at least `len` values (zero); keeps the contents otherwise.
    pub(crate) fn fit(&mut self, len: usize) {
        let lines = (len * size_of::<T>()).div_ceil(64);
        if self.lines.len() < lines {
            self.lines.resize(lines, Line::default());
        }
        self.len = self.lines.len() * 64 / size_of::<T>();
    }

    pub(crate) fn as_slice(&self) -> &[T] {
        // SAFETY: the lines hold `len` values of T (plain numbers, every bit pattern valid).
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast(), self.len) }
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: as in `as_slice`, and the borrow is unique.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast(), self.len) }
    }
}

/// A pointer that tasks of one parallel loop share to write disjoint parts of one buffer.
#[derive(Debug, Clone, Copy)]
pub struct SharedMut(pub *mut f32);
// SAFETY: every user documents why its tasks write disjoint elements.
unsafe impl Send for SharedMut {}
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
    fn strided_products_match_naive_sums() {
        for (seed, (m, n, k)) in [(1, 1, 1), (3, 5, 7), (17, 33, 9), (64, 20, 128)].into_iter().enumerate() {
            let a = noise(m * k, seed as u64);
            let b = noise(n * k, 10 + seed as u64);
            let start = noise(m * n, 20 + seed as u64);
            for acc in [Accumulate::Overwrite, Accumulate::Add] {
                let mut dst = start.clone();
                // a is [m, k] row-major; b is stored [n, k] and read transposed
                unsafe { matmul(m, n, k, dst.as_mut_ptr(), n, Operand::rows(&a, k), Operand::transposed(&b, k), acc) };
                for i in 0..m {
                    for j in 0..n {
                        let dot: f64 = (0..k).map(|t| a[i * k + t] as f64 * b[j * k + t] as f64).sum();
                        let want = dot + if acc == Accumulate::Add { start[i * n + j] as f64 } else { 0.0 };
                        assert!((dst[i * n + j] as f64 - want).abs() < 1e-4, "{m}x{n}x{k} {acc:?} at ({i},{j})");
                    }
                }
            }
        }
    }
}
