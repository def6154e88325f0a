//! Large host buffers filled by the rayon pool instead of the calling thread.
//!
//! The kernels write their outputs from many tasks, but the buffers they write into were
//! zeroed (`vec![0.0; n]`, `Vec::resize`) or copied by the one thread that called them while
//! the others waited. glibc serves large allocations from freed heap memory after the first
//! few, so even `calloc` clears them by hand. At KITTI size the calling thread alone ran for
//! about 10 % of `predict`'s wall time, mostly zeroing and copying; with these fills, about
//! 4.5 % (perf samples of that thread, one run each).

use std::marker::PhantomData;
use std::mem::MaybeUninit;
use std::ops::Range;
use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;

use crate::par;

/// Values per task: below this a fill is not worth splitting.
const MIN_CHUNK: usize = 1 << 15;

/// `len` zeros.
pub fn zeros(len: usize) -> Vec<f32> {
    let mut buf = Vec::new();
    resize_zeroed(&mut buf, len);
    buf
}

/// Resizes `buf` to `len` values: new ones are zero, the kept ones unchanged.
pub fn resize_zeroed(buf: &mut Vec<f32>, len: usize) {
    if len <= buf.len() {
        buf.truncate(len);
        return;
    }
    let old = buf.len();
    buf.reserve_exact(len - old);
    par::for_each("buffers.zeros", buf.spare_capacity_mut()[..len - old].par_chunks_mut(MIN_CHUNK), |chunk| {
        chunk.fill(MaybeUninit::new(0.0))
    });
    // SAFETY: values old..len were all written just above.
    unsafe { buf.set_len(len) };
}

/// `dst.copy_from_slice(src)`, in parallel chunks.
pub fn copy(dst: &mut [f32], src: &[f32]) {
    assert_eq!(dst.len(), src.len(), "copy lengths");
    par::for_each("buffers.copy", dst.par_chunks_mut(MIN_CHUNK).zip(src.par_chunks(MIN_CHUNK)), |(d, s)| {
        d.copy_from_slice(s)
    });
}

/// Appends `src` to `buf`, in parallel chunks.
pub fn extend(buf: &mut Vec<f32>, src: &[f32]) {
    extend_map(buf, src, |v| v);
}

/// Appends `f(v)` for each `v` of `src` to `buf`, in parallel chunks: an elementwise map
/// written straight into its place in a larger buffer.
pub fn extend_map(buf: &mut Vec<f32>, src: &[f32], f: impl Fn(f32) -> f32 + Sync + Send) {
    let old = buf.len();
    buf.reserve(src.len());
    par::for_each(
        "buffers.extend",
        buf.spare_capacity_mut()[..src.len()].par_chunks_mut(MIN_CHUNK).zip(src.par_chunks(MIN_CHUNK)),
        |(d, s)| {
            d.iter_mut().zip(s).for_each(|(d, &s)| *d = MaybeUninit::new(f(s)));
        },
    );
    // SAFETY: values old..old + src.len() were all written just above.
    unsafe { buf.set_len(old + src.len()) };
}

/// A buffer of equal rows that the tasks of one parallel loop write in disjoint parts: each
/// row can be handed out once, to whichever task asks first, and a second claim panics. What
/// would otherwise be a shared raw pointer and a promise is checked (one atomic flag per row).
pub struct DisjointRows<'a> {
    ptr: *mut f32,
    row_len: usize,
    claimed: Vec<AtomicBool>,
    _buffer: PhantomData<&'a mut [f32]>,
}

// SAFETY: the rows handed out are disjoint (checked by `claimed`), so tasks on other threads
// never reach the same element; the buffer is borrowed mutably for 'a.
unsafe impl Send for DisjointRows<'_> {}
// SAFETY: as for Send: `claim` hands each row out once, whatever thread asks.
unsafe impl Sync for DisjointRows<'_> {}

impl<'a> DisjointRows<'a> {
    /// `data` as rows of `row_len` values.
    pub fn new(data: &'a mut [f32], row_len: usize) -> Self {
        assert!(row_len > 0 && data.len().is_multiple_of(row_len), "{} values as rows of {row_len}", data.len());
        let claimed = (0..data.len() / row_len).map(|_| AtomicBool::new(false)).collect();
        Self { ptr: data.as_mut_ptr(), row_len, claimed, _buffer: PhantomData }
    }

    pub fn row_len(&self) -> usize {
        self.row_len
    }

    /// Rows `rows`, contiguous; panics if one of them was handed out before.
    #[allow(clippy::mut_from_ref)] // each row is handed out once: the borrows never alias
    pub fn claim(&self, rows: Range<usize>) -> &mut [f32] {
        assert!(rows.end <= self.claimed.len(), "rows {rows:?} of {}", self.claimed.len());
        for r in rows.clone() {
            assert!(!self.claimed[r].swap(true, Ordering::Relaxed), "row {r} written by two tasks");
        }
        // SAFETY: the rows lie inside the buffer (asserted), which is borrowed mutably for 'a,
        // and no other claim covers them (the flags above were all clear).
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(rows.start * self.row_len), rows.len() * self.row_len) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fills_and_copies_match_the_serial_ones() {
        for len in [0, 1, MIN_CHUNK - 1, 3 * MIN_CHUNK + 7] {
            assert_eq!(zeros(len), vec![0f32; len]);
            let src: Vec<f32> = (0..len).map(|i| i as f32 + 0.5).collect();
            let mut dst = vec![f32::NAN; len];
            copy(&mut dst, &src);
            assert_eq!(dst, src);

            let mut grown = src.clone();
            resize_zeroed(&mut grown, 2 * len + 1);
            let mut want = src.clone();
            want.resize(2 * len + 1, 0.0);
            assert_eq!(grown, want);
            resize_zeroed(&mut grown, len / 2);
            assert_eq!(grown, src[..len / 2]);

            let mut appended = src.clone();
            extend(&mut appended, &src);
            assert_eq!(appended, [src.as_slice(), &src].concat());
        }
    }

    #[test]
    fn disjoint_rows_are_handed_out_once() {
        let mut data = vec![0f32; 12];
        let rows = DisjointRows::new(&mut data, 3);
        let (a, b) = (rows.claim(0..2), rows.claim(3..4));
        a.fill(1.0);
        b.fill(2.0);
        let again = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| rows.claim(1..3).len()));
        assert!(again.is_err(), "row 1 was claimed twice");
        drop(rows);
        assert_eq!(data, [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 2.0, 2.0, 2.0]);
    }
}
