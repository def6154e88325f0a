//! bf16 twin of the attention logits on AMX tiles, for heads of 32 channels: the logits
//! `q_i·k_j + q_i·k_r[t] + k_j·q_r[t]` (`t = L−1−i+j`, see `attention_kernel.rs`) of a block
//! of 16 queries against all keys, with q, k and the encodings rounded to bf16.
//!
//! Per block of 16 queries × 16 keys the positions `t` span 31 values from
//! `T0 = L−16−i0+j0`, so five tile products cover the block: the content `Q·Kᵀ` (16 × 16),
//! `Q·k_r[T0..T0+32]ᵀ` and `K·q_r[T0..T0+32]ᵀ` (16 × 32 each). The skew is then a read: row
//! r of the first positional product at column `15−r+c`, and the diagonal `(c, 15−r+c)` of
//! the second, one gather per row. Inputs are packed once per head and sequence: q and k
//! rows in bf16, the keys transposed into tile pairs, the encodings as pairs of channels over
//! all positions with zeros on both sides (so edge blocks read zeros, not out of bounds).

use std::arch::asm;
use std::arch::x86_64::*;

use super::{Aligned, TileScope, round_rows, round16};
use crate::attention::blocked::{self, Head};
use crate::x86_64::avx512::attention::Avx512;

/// Channels per head.
pub const HEAD_DIM: usize = 32;
/// Queries (and keys) per tile block.
pub const BLOCK: usize = 16;
const PAIRS: usize = HEAD_DIM / 2;
/// Zero positions on each side of the packed encodings (a block reads from T0 ≥ −15 to
/// T0 + 32 ≤ 2L + 15).
const PAD: usize = 32;

/// One head of one sequence in the kernel's layouts (buffers reused between sequences).
#[derive(Debug, Default)]
pub struct PackedHead {
    len: usize,
    /// `[L↑16, 32]` bf16 query rows, zero rows past L
    q: Aligned<u16>,
    /// `[L↑16, 32]` bf16 key rows
    k: Aligned<u16>,
    /// per block of 16 keys, a tile: row p holds `(k_j[2p], k_j[2p+1])` for its 16 keys
    keys_t: Aligned<u16>,
    /// `[16 pairs, PAD + 2L−1 + PAD, 2]`: channels 2p, 2p+1 of each position
    k_r: Aligned<u16>,
    q_r: Aligned<u16>,
    /// the five products of one block: content `[16, 16]`, then `[16, 32]` twice
    products: Aligned<f32>,
}

/// Interleaves channel rows `2p` and `2p+1` of channel-major encodings (`np` positions per
/// row) into `dst` rows of `PAD + np + PAD` pairs (zero pads).
///
/// # Safety
/// AVX-512F and AVX512-BF16; `enc` holds 32 rows of `np`.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn pack_encodings(enc: &[f32], np: usize, dst: &mut [u16]) {
    let row_len = 2 * (PAD + np + PAD);
    assert!(enc.len() >= HEAD_DIM * np && dst.len() >= PAIRS * row_len);
    for p in 0..PAIRS {
        let row = &mut dst[p * row_len..(p + 1) * row_len];
        row[..2 * PAD].fill(0);
        row[2 * (PAD + np)..].fill(0);
        let (even, odd) = (&enc[2 * p * np..][..np], &enc[(2 * p + 1) * np..][..np]);
        for t0 in (0..np).step_by(16) {
            let mask: __mmask16 = if np - t0 >= 16 { 0xffff } else { ((1u32 << (np - t0)) - 1) as u16 };
            // SAFETY: lanes masked to t < np in both rows; the store writes pairs PAD + t0 +
            // lane < PAD + np of the row.
            unsafe {
                let a = round16(_mm512_maskz_loadu_ps(mask, even.as_ptr().add(t0)));
                let b = round16(_mm512_maskz_loadu_ps(mask, odd.as_ptr().add(t0)));
                let pairs = _mm512_or_si512(a, _mm512_slli_epi32::<16>(b));
                _mm512_mask_storeu_epi32(row.as_mut_ptr().add(2 * (PAD + t0)).cast(), mask, pairs);
            }
        }
    }
}

impl PackedHead {
    /// Packs one head: `q`, `k` rows of 32 channels at `stride` (q scaled), `q_r`, `k_r`
    /// channel-major `[32, 2L−1]`.
    pub fn pack(&mut self, len: usize, q: &[f32], k: &[f32], stride: usize, q_r: &[f32], k_r: &[f32]) {
        let np = 2 * len - 1;
        assert!(len > 0 && stride >= HEAD_DIM, "attention head shape");
        assert!(
            q.len() >= (len - 1) * stride + HEAD_DIM && k.len() >= (len - 1) * stride + HEAD_DIM,
            "attention head rows"
        );
        let padded = len.next_multiple_of(BLOCK);
        self.len = len;
        for (rows, src) in [(&mut self.q, q), (&mut self.k, k)] {
            rows.fit(padded * HEAD_DIM);
            // SAFETY: AVX-512F and AVX512-BF16 come with AMX (`TileScope` checks it before any product);
            // rows 0..len of `src` are inside it (asserted), rows len..padded become zero.
            unsafe { round_rows(src, stride, len, HEAD_DIM, padded, HEAD_DIM, rows.as_mut_slice()) };
        }
        self.keys_t.fit(padded * HEAD_DIM);
        {
            // The key rows as u32 channel pairs: row j, pair p at j·16 + p; each tile is
            // the 16 × 16 transpose of its keys' pairs.
            let (k_rows, keys_t) = (self.k.as_slice(), self.keys_t.as_mut_slice());
            for block in 0..padded / BLOCK {
                for p in 0..PAIRS {
                    for c in 0..BLOCK {
                        let j = block * BLOCK + c;
                        let at = ((block * PAIRS + p) * BLOCK + c) * 2;
                        keys_t[at..at + 2].copy_from_slice(&k_rows[j * HEAD_DIM + 2 * p..][..2]);
                    }
                }
            }
        }
        let row_len = 2 * (PAD + np + PAD);
        for (dst, enc) in [(&mut self.k_r, k_r), (&mut self.q_r, q_r)] {
            dst.fit(PAIRS * row_len);
            assert!(enc.len() >= HEAD_DIM * np, "attention head encodings");
            // SAFETY: as for the rows above; sizes checked just above.
            unsafe { pack_encodings(enc, np, dst.as_mut_slice()) };
        }
        self.products.fit(BLOCK * (BLOCK + 4 * BLOCK));
    }

    /// Bytes between the pair rows of the packed encodings.
    fn encoding_stride(&self) -> usize {
        2 * 2 * (PAD + 2 * self.len - 1 + PAD)
    }

    /// The logits of queries `i0..i0+16` (i0 a multiple of 16) against every key into `rows`
    /// (`[16, L]`, row stride L); rows past the sequence are not written.
    pub fn logits(&mut self, _tiles: &TileScope, i0: usize, rows: &mut [f32]) {
        let l = self.len;
        let valid = BLOCK.min(l - i0);
        assert!(i0.is_multiple_of(BLOCK) && i0 < l && rows.len() >= (valid - 1) * l + l, "logit block");
        for j0 in (0..l).step_by(BLOCK) {
            // SAFETY: AMX is configured (`_tiles`); the block's reads are inside the packed
            // buffers (see `block_products`); the epilogue writes rows < valid, keys < L.
            unsafe {
                self.block_products(i0, j0);
                self.skewed_sums(l, valid, j0, rows);
            }
        }
    }

    /// The five tile products of queries i0.. × keys j0.. into `products`.
    ///
    /// # Safety
    /// Tiles configured; i0, j0 multiples of 16 below L.
    #[target_feature(enable = "avx512f")]
    unsafe fn block_products(&mut self, i0: usize, j0: usize) {
        let l = self.len as isize;
        // positions T0 ≥ −15 and T0 + 32 ≤ 2L + 15, inside the zero pads
        let t0 = (l - BLOCK as isize - i0 as isize + j0 as isize + PAD as isize) as usize;
        let enc_stride = self.encoding_stride();
        let q = self.q.as_slice()[i0 * HEAD_DIM..].as_ptr();
        let k = self.k.as_slice()[j0 * HEAD_DIM..].as_ptr();
        let keys_t = self.keys_t.as_slice()[j0 * HEAD_DIM..].as_ptr();
        let (k_r, q_r) = (self.k_r.as_slice().as_ptr(), self.q_r.as_slice().as_ptr());
        let out = self.products.as_mut_slice().as_mut_ptr();
        // SAFETY: q and k rows i0.., j0.. (16 rows of 64 bytes) lie inside the padded row
        // buffers; a key tile is 16 rows of 64 bytes; the encoding tiles read 16 pair rows
        // at pairs t0..t0+16 and t0+16..t0+32 < row length; the stores fill `products`
        // (16 × 16 content at 64 bytes a row, then two 16 × 32 blocks at 128 bytes a row).
        unsafe {
            asm!(
                "tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", "tilezero tmm4",
                "tileloadd tmm5, [{q} + {s64}]",
                "tileloadd tmm6, [{k} + {s64}]",
                "tileloadd tmm7, [{kt} + {s64}]",
                "tdpbf16ps tmm0, tmm5, tmm7",
                "tileloadd tmm7, [{kr0} + {se}]",
                "tdpbf16ps tmm1, tmm5, tmm7",
                "tileloadd tmm7, [{kr1} + {se}]",
                "tdpbf16ps tmm2, tmm5, tmm7",
                "tileloadd tmm7, [{qr0} + {se}]",
                "tdpbf16ps tmm3, tmm6, tmm7",
                "tileloadd tmm7, [{qr1} + {se}]",
                "tdpbf16ps tmm4, tmm6, tmm7",
                q = in(reg) q, k = in(reg) k, kt = in(reg) keys_t,
                kr0 = in(reg) k_r.add(2 * t0), kr1 = in(reg) k_r.add(2 * (t0 + BLOCK)),
                qr0 = in(reg) q_r.add(2 * t0), qr1 = in(reg) q_r.add(2 * (t0 + BLOCK)),
                s64 = in(reg) 64usize, se = in(reg) enc_stride,
                options(nostack, readonly),
            );
            asm!(
                "tilestored [{c} + {s64}], tmm0",
                "tilestored [{p0} + {s128}], tmm1",
                "tilestored [{p1} + {s128}], tmm2",
                "tilestored [{r0} + {s128}], tmm3",
                "tilestored [{r1} + {s128}], tmm4",
                c = in(reg) out, p0 = in(reg) out.add(BLOCK * BLOCK), p1 = in(reg) out.add(BLOCK * BLOCK + BLOCK),
                r0 = in(reg) out.add(3 * BLOCK * BLOCK), r1 = in(reg) out.add(3 * BLOCK * BLOCK + BLOCK),
                s64 = in(reg) 64usize, s128 = in(reg) 128usize,
                options(nostack),
            );
        }
    }

    /// Row r of the block: content[r] + P[r][15−r+c] + R[c][15−r+c] over keys c, into
    /// `rows[r·L + j0 + c]` for keys < L.
    ///
    /// # Safety
    /// AVX-512F; `products` filled by `block_products`; rows holds `valid` rows of L.
    #[target_feature(enable = "avx512f")]
    unsafe fn skewed_sums(&self, l: usize, valid: usize, j0: usize, rows: &mut [f32]) {
        let products = self.products.as_slice();
        let (content, p, r) =
            (&products[..BLOCK * BLOCK], &products[BLOCK * BLOCK..3 * BLOCK * BLOCK], &products[3 * BLOCK * BLOCK..]);
        let diagonal = _mm512_mullo_epi32(
            _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
            _mm512_set1_epi32(2 * BLOCK as i32 + 1),
        );
        let keys = (l - j0).min(BLOCK);
        let mask: __mmask16 = if keys == BLOCK { 0xffff } else { ((1u32 << keys) - 1) as u16 };
        for row in 0..valid {
            let shift = BLOCK - 1 - row;
            // SAFETY: content row `row` (16 values); P row `row` from column shift (≤ 15,
            // so ≤ 31 < 32); the diagonal gather reads R[c][shift + c] at 33c + shift ≤
            // 33·15 + 15 < 16·32; the store writes keys j0 + c < L of row `row`.
            unsafe {
                let sum = _mm512_add_ps(
                    _mm512_loadu_ps(content.as_ptr().add(row * BLOCK)),
                    _mm512_loadu_ps(p.as_ptr().add(row * 2 * BLOCK + shift)),
                );
                let diag = _mm512_i32gather_ps::<4>(diagonal, r.as_ptr().add(shift).cast());
                _mm512_mask_storeu_ps(rows.as_mut_ptr().add(row * l + j0), mask, _mm512_add_ps(sum, diag));
            }
        }
    }
}

/// Per-thread buffers of `attend_head`: one block of rows and the head in bf16 tiles.
#[derive(Debug, Default)]
pub struct HeadBuffers {
    /// `[VALUE_ROWS, L]` logits, then softmax numerators
    rows: Vec<f32>,
    /// The head's values in bf16 tiles, for the value product
    values: super::PackedValues,
    value_scratch: super::ValueScratch,
    /// The head's queries, keys and encodings in bf16 tiles, for the logits
    head: PackedHead,
}

/// Attention output of one head with bf16 inputs to the logits and the value product:
/// `out[i·out_stride + ch]` for query i and ch < 32 (`out` starts at the head's first output
/// channel). The callers ask for the `amx` level (bf16 attention runs only there).
pub(crate) fn attend_head(h: &Head, bufs: &mut HeadBuffers, out: &mut [f32], out_stride: usize) {
    assert!(crate::x86_64::avx512::available(), "AVX-512 kernel on a CPU without AVX-512");
    h.check();
    assert!(out_stride >= HEAD_DIM && out.len() >= (h.len - 1) * out_stride + HEAD_DIM, "attention output rows");
    // SAFETY: AVX-512F was checked above (the AMX tiles by `TileScope::new`); every pointer
    // offset is bounded by the checks on `h` and `out`.
    unsafe { attend_head_amx(h, bufs, out, out_stride) }
}

/// Logits of 16 queries at a time on tiles, the softmax in f32 (the AVX-512 level's), then 32
/// rows of numerators, rounded to bf16, times the head's values.
#[target_feature(enable = "avx512f")]
fn attend_head_amx(h: &Head, bufs: &mut HeadBuffers, out: &mut [f32], out_stride: usize) {
    const ROWS: usize = super::VALUE_ROWS;
    const { assert!(ROWS == 2 * BLOCK && HEAD_DIM == super::HEAD_DIM && HEAD_DIM == blocked::HEAD_DIM) };
    let l = h.len;
    bufs.values.pack(h.p.v, h.p.stride, l);
    bufs.head.pack(l, h.p.q, h.p.k, h.p.stride, h.p.q_r, h.p.k_r);
    bufs.rows.resize(ROWS * l, 0.0);
    let tiles = TileScope::new();
    for i0 in (0..l).step_by(ROWS) {
        let valid = ROWS.min(l - i0);
        for q0 in (0..valid).step_by(BLOCK) {
            bufs.head.logits(&tiles, i0 + q0, &mut bufs.rows[q0 * l..]);
        }
        let mut inv = [0f32; ROWS];
        for (r, inv) in inv.iter_mut().enumerate().take(valid) {
            // SAFETY: AVX-512F is enabled in this function.
            *inv = 1.0 / unsafe { blocked::softmax_numerators::<Avx512>(&mut bufs.rows[r * l..(r + 1) * l]) };
        }
        let sums = super::weighted_values(&tiles, &bufs.rows, valid, &bufs.values, &mut bufs.value_scratch);
        for (r, (row, &inv)) in sums.chunks(HEAD_DIM).zip(&inv).enumerate().take(valid) {
            let dst = &mut out[(i0 + r) * out_stride..][..HEAD_DIM];
            dst.iter_mut().zip(row).for_each(|(o, &x)| *o = x * inv);
        }
    }
}
