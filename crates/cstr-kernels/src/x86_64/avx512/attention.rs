//! The AVX-512 level's half of the blocked attention kernel (`attention/blocked.rs`, which has
//! the scheme and the driver): 16 lanes and 32 registers.
//!
//! Blocks of 16 queries × 16 keys keep their logits in 16 accumulators: two groups of 8 rows,
//! each group with its own encoding loads (2 per channel), both sharing the 8 shifted key
//! loads (unaligned, so mostly cache-line splits: the loads, not the FMAs, bound this loop).
//! The value product accumulates 8 rows × 32 channels (16 accumulators). `e^x` scales by `2^n`
//! with `vscalefps`, which also underflows gracefully (clamped at −104); the keys are
//! transposed with gathers. Only compiled for x86-64.

use std::arch::x86_64::*;

use crate::attention::blocked::{Bf16, Blocking, Buffers, F32, Head, Kernel, PairDot, Rows, Task, copy_columns};
use crate::isa::{Bf16Dot, Isa, Level};

const LANES: usize = 16;

/// The AVX-512F level of the kernel.
pub(crate) struct Avx512;

/// Its blocking (`QUERIES, SHIFTS, GROUPS, VALUE_ROWS, VALUE_VECS`): 16 queries per block of
/// logits in 2 groups of 8 key shifts (rows r and r + 8 read the same keys); values in blocks of
/// 8 rows × 2 vectors, the whole head.
type Blocks = Blocking<Avx512, 16, 8, 2, 8, 2>;

impl Kernel for Avx512 {
    type V = __m512;
    /// `vscalefps` gives the subnormals down to here, and 0 below.
    const LEVEL: Level = Level::Avx512;
    const EXP_FLOOR: f32 = -104.0;

    #[inline(always)]
    unsafe fn round(x: __m512) -> __m512 {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x) }
    }

    #[inline(always)]
    unsafe fn scale(p: __m512, n: __m512, _x: __m512) -> __m512 {
        // SAFETY: AVX-512F (the trait's contract).
        unsafe { _mm512_scalef_ps(p, n) }
    }

    /// Blocks of 16 rows of one column per gather, the last rows one by one.
    #[inline(always)]
    unsafe fn transpose(src: &Rows, dst: &mut [f32], row: usize) {
        let (l, full) = (src.len, src.len / LANES * LANES);
        assert!(row >= l && (l == 0 || dst.len() >= (src.columns - 1) * row + l), "transpose bounds");
        let stride = i32::try_from(src.stride).expect("transposed stride fits i32");
        // SAFETY: AVX-512F (the trait's contract); the gather reads src[(j0 + lane)·stride + c]
        // for rows < full ≤ len and c < columns, inside `src` (checked rows); the store writes
        // dst[c·row + j0..+16] < (columns − 1)·row + len.
        unsafe {
            let offsets = _mm512_mullo_epi32(
                _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
                _mm512_set1_epi32(stride),
            );
            for j0 in (0..full).step_by(LANES) {
                for c in 0..src.columns {
                    let column = _mm512_i32gather_ps::<4>(offsets, src.data.as_ptr().add(j0 * src.stride + c).cast());
                    _mm512_storeu_ps(dst.as_mut_ptr().add(c * row + j0), column);
                }
            }
        }
        copy_columns(src, full, dst, row);
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn run(h: &Head, bufs: &mut Buffers, task: Task<'_>) {
        // SAFETY: AVX-512F is enabled here; the rest is the caller's contract.
        unsafe { Blocks::run::<F32>(h, bufs, task) }
    }
}

/// AVX512-BF16: `vdpbf16ps` sums the two products of each lane's pair into its f32 lane, 32
/// multiply-adds per instruction where an FMA does 16. The same blocking as f32: 16
/// accumulators of logits take 3 dot products per channel pair (48 per block and pair, where
/// f32 takes 32 FMAs and 16 additions per channel), and the value product 8 rows × 32 channels
/// per pair of keys.
impl PairDot for Avx512 {
    fn pair_dot_available() -> bool {
        Isa::new(Level::Avx512).is_ok_and(|isa| isa.bf16_dot() == Some(Bf16Dot::Avx512Bf16))
    }

    #[inline(always)]
    unsafe fn dot_pairs(acc: __m512, a: __m512, b: __m512) -> __m512 {
        // SAFETY: AVX512-BF16 (the trait's contract); __m512 and __m512bh are both 512 bits of
        // plain data, here the lanes' bf16 pairs.
        unsafe {
            _mm512_dpbf16_ps(
                acc,
                std::mem::transmute::<__m512, __m512bh>(a),
                std::mem::transmute::<__m512, __m512bh>(b),
            )
        }
    }

    /// One `vcvtne2ps2bf16` (both vectors' lanes in order, `lo`'s first) and one `vpermw`
    /// that interleaves them.
    #[inline(always)]
    unsafe fn round_pairs(lo: __m512, hi: __m512) -> __m512 {
        // SAFETY: AVX-512F, BW and BF16 (the trait's contract).
        unsafe {
            let lanes_in_order = _mm512_cvtne2ps_pbh(hi, lo);
            let interleave = _mm512_set_epi16(
                31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2,
                17, 1, 16, 0,
            );
            let pairs = _mm512_permutexvar_epi16(interleave, std::mem::transmute::<__m512bh, __m512i>(lanes_in_order));
            _mm512_castsi512_ps(pairs)
        }
    }

    /// One `vcvtne2ps2bf16`: its 32 results, `a`'s lanes then `b`'s, are the pairs in order.
    #[inline(always)]
    unsafe fn round_consecutive(a: __m512, b: __m512) -> __m512 {
        // SAFETY: AVX-512F and BF16 (the trait's contract); __m512bh and __m512 are both 512
        // bits of plain data.
        unsafe { std::mem::transmute::<__m512bh, __m512>(_mm512_cvtne2ps_pbh(b, a)) }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn run_bf16(h: &Head, bufs: &mut Buffers, task: Task<'_>) {
        // SAFETY: AVX-512F, BW and BF16 are enabled here; the rest is the caller's contract.
        unsafe { Blocks::run::<Bf16>(h, bufs, task) }
    }
}
