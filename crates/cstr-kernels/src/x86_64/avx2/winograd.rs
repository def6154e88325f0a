//! AVX2+FMA twin of the Winograd F(2×2, 3×3) kernel of NCHW planes (`x86_64/avx512/winograd.rs`), with the
//! same entry point [`conv3x3_pair`] and the same filters, rings and scratch: column tiles run
//! along 8 lanes, the per-frequency channel sums in 4-channel × 24-tile register blocks (12
//! accumulators). Each sum runs over the input channels in the AVX-512 kernel's order and the
//! transforms are the same additions, so the outputs are the same. Only compiled for x86-64;
//! callers check [`available`] first.

use std::arch::x86_64::*;

use crate::x86_64::avx512::winograd::{
    CHUNK_TILES, CO_BLOCK, Filters, M_XI_STRIDE, PairKernel, RowRing, Scratch, TILE_BLOCK, XI, conv3x3_pair_on,
    input_transform, output_transform,
};

const LANES: usize = 8;
/// Output channels per register block: half of a filter block of [`CO_BLOCK`].
const CO_ROWS: usize = 4;
/// Vectors of tiles per full register block.
const TILE_VECS: usize = 3;

pub use super::available;

/// Output rows `top + 1` and `top + 2` of the 3×3 "same" convolution whose input rows
/// `top ..= top + 3` are in `ring`, without bias, as [`crate::x86_64::avx512::winograd::conv3x3_pair`] lays
/// them out. Returns the row stride.
pub fn conv3x3_pair(ring: &RowRing, top: isize, filters: &Filters, scratch: &mut Scratch, out: &mut Vec<f32>) -> usize {
    conv3x3_pair_on::<Avx2>(ring, top, filters, scratch, out)
}

/// The AVX2+FMA level: 8 tiles per vector, 4 channels × 24 tiles per register block.
struct Avx2;

impl PairKernel for Avx2 {
    fn available() -> bool {
        available()
    }

    /// `Bᵀ d B` for the `n` tiles (multiple of 8) starting at padded column `c0` of four input rows:
    /// frequency ξ = 4i + j of tile t goes to `v[ξ·xi_stride + t]`.
    ///
    /// # Safety
    /// AVX2; every row must hold `c0 + 2n + 2` values, `v` `15·xi_stride + n`.
    #[target_feature(enable = "avx2")]
    unsafe fn transform_input(rows: [&[f32]; 4], c0: usize, n: usize, v: &mut [f32], xi_stride: usize) {
        assert!(
            rows.iter().all(|r| r.len() >= c0 + 2 * n + 2) && v.len() >= 15 * xi_stride + n && n.is_multiple_of(LANES),
            "Winograd input transform bounds"
        );
        for t in (0..n).step_by(LANES) {
            // Columns 2t + {0, 1, 2, 3} of each row as four vectors over the 8 tiles.
            let cols = rows.map(|r| {
                // SAFETY: p + 18 ≤ c0 + 2n + 2 ≤ the row's end (checked above).
                let (a, b, a2, b2) = unsafe {
                    let p = r.as_ptr().add(c0 + 2 * t);
                    (
                        _mm256_loadu_ps(p),
                        _mm256_loadu_ps(p.add(LANES)),
                        _mm256_loadu_ps(p.add(2)),
                        _mm256_loadu_ps(p.add(2 + LANES)),
                    )
                };
                let ((c0, c1), (c2, c3)) = (deinterleave(a, b), deinterleave(a2, b2));
                [c0, c1, c2, c3]
            });
            // SAFETY: AVX2 (this function's contract).
            let frequencies = unsafe { input_transform(cols) };
            for (xi, value) in frequencies.into_iter().enumerate() {
                // SAFETY: ξ·xi_stride + t + 8 ≤ v.len() (checked above).
                unsafe { _mm256_storeu_ps(v.as_mut_ptr().add(xi * xi_stride + t), value) };
            }
        }
    }

    /// `m[ξ][co][t] = Σ_ci u[ξ][co][ci] · v[ξ][ci][t]` for the 8 channels of block `b` and the
    /// chunk's `n ∈ {16, 32, 48}` tiles, every ξ, in `m`'s `[ξ][8][48]` layout.
    ///
    /// # Safety
    /// AVX2 and FMA; `v` must hold `15·v_stride + (cin − 1)·CHUNK_TILES + 48` values.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn products(filters: &Filters, b: usize, v: &[f32], v_stride: usize, m: &mut [f32], n: usize) {
        let (cin, blocks) = (filters.cin(), filters.blocks());
        assert!(
            v.len() >= 15 * v_stride + (cin - 1) * CHUNK_TILES + TILE_BLOCK
                && m.len() >= XI * M_XI_STRIDE
                && b < blocks
                && n <= CHUNK_TILES
                && n.is_multiple_of(LANES),
            "Winograd product bounds"
        );
        let block = TILE_VECS * LANES;
        for xi in 0..XI {
            let u = &filters.u()[(xi * blocks + b) * cin * CO_BLOCK..][..cin * CO_BLOCK];
            for c0 in (0..CO_BLOCK).step_by(CO_ROWS) {
                for t in (0..n).step_by(block) {
                    let (v, m) =
                        (v[xi * v_stride + t..].as_ptr(), m[xi * M_XI_STRIDE + c0 * TILE_BLOCK + t..].as_mut_ptr());
                    // SAFETY: v holds cin rows of n − t values CHUNK_TILES apart from ξ·v_stride + t,
                    // m 4 rows of n − t values TILE_BLOCK apart (checked above); u holds cin rows
                    // of 8 filters, of which c0..c0 + 4 are read.
                    unsafe {
                        match (n - t).min(block) / LANES {
                            3 => register_block::<3>(u, c0, v, cin, m),
                            2 => register_block::<2>(u, c0, v, cin, m),
                            1 => register_block::<1>(u, c0, v, cin, m),
                            _ => unreachable!("register blocks hold 1 to {TILE_VECS} vectors of tiles"),
                        }
                    }
                }
            }
        }
    }

    /// `Aᵀ M A` for the `n` tiles of one output channel (frequency ξ at `m[ξ·xi_stride..]`): the
    /// two outputs of tile t in each row go to columns 2t and 2t + 1 of `row0` and `row1`.
    ///
    /// # Safety
    /// AVX2; `m` must hold `15·xi_stride + n` values, the rows `2n`.
    #[target_feature(enable = "avx2")]
    unsafe fn transform_output(m: &[f32], xi_stride: usize, n: usize, row0: &mut [f32], row1: &mut [f32]) {
        assert!(
            m.len() >= 15 * xi_stride + n && row0.len() >= 2 * n && row1.len() >= 2 * n && n.is_multiple_of(LANES),
            "Winograd output transform bounds"
        );
        for t in (0..n).step_by(LANES) {
            // SAFETY: ξ·xi_stride + t + 8 ≤ m.len() (checked above).
            let f: [__m256; XI] =
                std::array::from_fn(|xi| unsafe { _mm256_loadu_ps(m.as_ptr().add(xi * xi_stride + t)) });
            // SAFETY: AVX2 (this function's contract).
            let y = unsafe { output_transform(&f) };
            for ([y0, y1], row) in y.into_iter().zip([&mut *row0, &mut *row1]) {
                // (y0_0 y1_0 y0_1 y1_1 | y0_4 ..) and (y0_2 .. | y0_6 ..): the halves in column order.
                let (lo, hi) = (_mm256_unpacklo_ps(y0, y1), _mm256_unpackhi_ps(y0, y1));
                // SAFETY: columns 2t .. 2t + 16 ≤ 2n ≤ row.len() (checked above).
                unsafe {
                    _mm256_storeu_ps(row.as_mut_ptr().add(2 * t), _mm256_permute2f128_ps::<0x20>(lo, hi));
                    _mm256_storeu_ps(row.as_mut_ptr().add(2 * t + LANES), _mm256_permute2f128_ps::<0x31>(lo, hi));
                }
            }
        }
    }
}

/// The even and the odd elements of `a` then `b` (16 consecutive values): two vectors of 8.
#[target_feature(enable = "avx2")]
#[inline]
fn deinterleave(a: __m256, b: __m256) -> (__m256, __m256) {
    // In-lane shuffles give (a0 a2 b0 b2 | a4 a6 b4 b6); the 64-bit permute restores the order.
    let even = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
    let odd = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
    let order = |x: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(x)));
    (order(even), order(odd))
}

/// Output channels `c0 .. c0 + 4` of a filter block (`u[ci·8 + c]`) × `8·VECS` tiles of one
/// frequency: input rows `CHUNK_TILES` apart, output rows `TILE_BLOCK` apart.
///
/// # Safety
/// AVX2 and FMA; `v` must hold cin rows of `8·VECS` values, `m` 4 rows.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn register_block<const VECS: usize>(u: &[f32], c0: usize, v: *const f32, cin: usize, m: *mut f32) {
    let mut acc = [[_mm256_setzero_ps(); VECS]; CO_ROWS];
    for (ci, u) in u.chunks_exact(CO_BLOCK).take(cin).enumerate() {
        // SAFETY: row ci of v, 8·VECS values (the caller's contract).
        let x: [__m256; VECS] =
            std::array::from_fn(|k| unsafe { _mm256_loadu_ps(v.add(ci * CHUNK_TILES + k * LANES)) });
        for (acc, &w) in acc.iter_mut().zip(&u[c0..c0 + CO_ROWS]) {
            let w = _mm256_set1_ps(w);
            for (a, &x) in acc.iter_mut().zip(&x) {
                *a = _mm256_fmadd_ps(x, w, *a);
            }
        }
    }
    for (c, acc) in acc.iter().enumerate() {
        for (k, &a) in acc.iter().enumerate() {
            // SAFETY: row c of the block, 8·VECS values (the caller's contract).
            unsafe { _mm256_storeu_ps(m.add(c * TILE_BLOCK + k * LANES), a) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::Planes;
    use crate::testing::noise;

    #[test]
    fn pairs_match_the_naive_convolution_on_random_shapes() {
        if !available() {
            eprintln!("skipped: no AVX2+FMA");
            return;
        }
        crate::x86_64::avx512::winograd::tests::check_pairs(conv3x3_pair);
    }

    /// The same sums in the same order as the AVX-512 kernel: the same outputs.
    #[test]
    fn pairs_are_the_avx512_kernels() {
        if !available() || !crate::x86_64::avx512::available() {
            eprintln!("skipped: needs AVX2+FMA and AVX-512");
            return;
        }
        let (cin, cout, h, w) = (19, 24, 4, 201);
        let (x, weight) = (noise(cin * h * w, 5), noise(cout * cin * 9, 6));
        let filters = Filters::new(&weight, cin, cout);
        let (mut ring, mut scratch) = (RowRing::default(), Scratch::default());
        ring.reset(cin, w + 2);
        for r in -1..3 {
            ring.fill_row(Planes::Image(&x), h, w, r, -1);
        }
        let (mut got, mut want) = (Vec::new(), Vec::new());
        let stride = conv3x3_pair(&ring, -1, &filters, &mut scratch, &mut got);
        assert_eq!(stride, crate::x86_64::avx512::winograd::conv3x3_pair(&ring, -1, &filters, &mut scratch, &mut want));
        assert_eq!(got, want);
    }
}
