//! The AVX2+FMA level's half of the blocked attention kernel (`attention/blocked.rs`, which has
//! the scheme and the driver), for CPUs without AVX-512: 8 lanes and 16 registers.
//!
//! Blocks of 8 queries × 8 keys keep their logits in 8 accumulators, two groups of 4 shifts
//! (rows r and r + 4 share each key window; the rows of a group share its two encoding loads):
//! per channel 4 key windows, 4 encoding vectors and 8 query vectors are loaded for 16 FMAs,
//! where one group of 8 shifts loaded 8 windows, 2 encodings and broadcast 8 queries (on a Zen
//! 3 the shifted key windows were what bounded the loop). The value product accumulates 4 rows
//! × 16 channels (8 accumulators). Each logit is summed over the channels in the AVX-512
//! level's order whatever the blocking; the softmax sums 8 lanes instead of 16. `e^x` builds
//! `2^n` in the exponent bits and gives 0 below −87.34, where `2^n` would leave f32's normal
//! range. A block's products over the channels, where no encoding is masked, run as assembly
//! (the driver's operations in its order: the same bits, checked by this file's test), so that
//! the 8 accumulators stay in registers; its query values are vectors of copies made once per
//! block of queries ([`Kernel::SPLAT_QUERIES`]), the memory operands of their FMAs. Only
//! compiled for x86-64.

use std::arch::{asm, x86_64::*};

use crate::attention::blocked::{Blocking, Buffers, Diagonal, F32, HEAD_DIM, Head, Kernel, Task};
use crate::isa::Level;

/// The AVX2+FMA level of the kernel.
pub(crate) struct Avx2;

/// Its blocking (`QUERIES, SHIFTS, GROUPS, VALUE_ROWS, VALUE_VECS`): 8 queries per block of
/// logits in two groups of 4 key shifts (rows r and r + 4 share each key window); values in
/// blocks of 4 rows × 2 vectors (16 channels, two blocks per head).
type Blocks = Blocking<Avx2, 8, 4, 2, 4, 2>;

impl Kernel for Avx2 {
    type V = __m256;
    /// The smallest argument whose `2^n` is a normal f32; below, 0.
    const LEVEL: Level = Level::Avx2;
    const EXP_FLOOR: f32 = -87.336_55;
    /// The assembly block reads its query values as FMA memory operands.
    const SPLAT_QUERIES: bool = true;

    #[inline(always)]
    unsafe fn round(x: __m256) -> __m256 {
        // SAFETY: AVX (the trait's contract).
        unsafe { _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x) }
    }

    #[inline(always)]
    unsafe fn scale(p: __m256, n: __m256, x: __m256) -> __m256 {
        // SAFETY: AVX2 (the trait's contract).
        unsafe {
            let underflow = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(Self::EXP_FLOOR));
            let biased = _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127));
            let pow2 = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(biased));
            _mm256_andnot_ps(underflow, _mm256_mul_ps(p, pow2))
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn run(h: &Head, bufs: &mut Buffers, task: Task<'_>) {
        // SAFETY: AVX2 and FMA are enabled here; the rest is the caller's contract.
        unsafe { Blocks::run::<F32>(h, bufs, task) }
    }

    /// The block of two groups of 4 shifts in assembly: LLVM's schedule of the driver's loop
    /// hoists the key loads until the 16 registers run out and spills an accumulator, which
    /// puts a store and a reload on the chain of FMAs each channel waits for.
    #[inline(always)]
    unsafe fn own_diagonal<const QUERIES: usize, const SHIFTS: usize, const GROUPS: usize>(
        d: &Diagonal<'_, QUERIES>,
    ) -> Option<[__m256; QUERIES]> {
        if (QUERIES, SHIFTS, GROUPS) != (8, 4, 2) {
            return None;
        }
        assert!(d.splats.len() >= HEAD_DIM * 8 * 8, "the block's query splats");
        // SAFETY: the blocking is two groups of 4 shifts; the loads lie inside their buffers
        // (the caller's contract).
        let acc = unsafe { diagonal_2x4(d) };
        Some(std::array::from_fn(|r| acc[r]))
    }
}

/// `acc[r] = Σ_ch fma(key_s + k_r[g], q[ch][r], ·) then fma(key_s, q_r[g], ·)` over the 32
/// channels for row r = 4g + s, key_s the window of shift s and k_r[g], q_r[g] group g's
/// encodings: the driver's operations in its order (the same bits). The 8 accumulators, both
/// groups' encodings and a key and its sum take 14 registers; each query value is the memory
/// operand of its FMA, read from the splats (no broadcast in the loop).
///
/// # Safety
/// AVX2 and FMA; `d` is a block of two groups of 4 shifts whose loads lie inside their buffers
/// (its encodings from position `t0 − 4 ≥ 0`, its splats `[32, 8, 8]`).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn diagonal_2x4<const QUERIES: usize>(d: &Diagonal<'_, QUERIES>) -> [__m256; 8] {
    let t0 = d.t0 as usize;
    let mut a = [_mm256_setzero_ps(); 8];
    // SAFETY: AVX2 and FMA (the caller's contract). Each channel reads 4 key windows at
    // `keys + s` (s < 4), 8 lanes of k_r and q_r at positions t0 and t0 − 4, and the 8 vectors
    // of its query splats; the pointers then step one channel on (key_row, enc_row, 64
    // floats), 32 times, all inside the buffers (the caller's contract).
    unsafe {
        asm!(
            "2:",
            "vmovups {kr0}, ymmword ptr [{k_r}]",
            "vmovups {qr0}, ymmword ptr [{q_r}]",
            "vmovups {kr1}, ymmword ptr [{k_r} - 16]",
            "vmovups {qr1}, ymmword ptr [{q_r} - 16]",
            "vmovups {k}, ymmword ptr [{keys}]",
            "vaddps {t}, {k}, {kr0}",
            "vfmadd231ps {a0}, {t}, ymmword ptr [{q}]",
            "vfmadd231ps {a0}, {k}, {qr0}",
            "vaddps {t}, {k}, {kr1}",
            "vfmadd231ps {a4}, {t}, ymmword ptr [{q} + 128]",
            "vfmadd231ps {a4}, {k}, {qr1}",
            "vmovups {k}, ymmword ptr [{keys} + 4]",
            "vaddps {t}, {k}, {kr0}",
            "vfmadd231ps {a1}, {t}, ymmword ptr [{q} + 32]",
            "vfmadd231ps {a1}, {k}, {qr0}",
            "vaddps {t}, {k}, {kr1}",
            "vfmadd231ps {a5}, {t}, ymmword ptr [{q} + 160]",
            "vfmadd231ps {a5}, {k}, {qr1}",
            "vmovups {k}, ymmword ptr [{keys} + 8]",
            "vaddps {t}, {k}, {kr0}",
            "vfmadd231ps {a2}, {t}, ymmword ptr [{q} + 64]",
            "vfmadd231ps {a2}, {k}, {qr0}",
            "vaddps {t}, {k}, {kr1}",
            "vfmadd231ps {a6}, {t}, ymmword ptr [{q} + 192]",
            "vfmadd231ps {a6}, {k}, {qr1}",
            "vmovups {k}, ymmword ptr [{keys} + 12]",
            "vaddps {t}, {k}, {kr0}",
            "vfmadd231ps {a3}, {t}, ymmword ptr [{q} + 96]",
            "vfmadd231ps {a3}, {k}, {qr0}",
            "vaddps {t}, {k}, {kr1}",
            "vfmadd231ps {a7}, {t}, ymmword ptr [{q} + 224]",
            "vfmadd231ps {a7}, {k}, {qr1}",
            "add {keys}, {key_step}",
            "add {k_r}, {pos_step}",
            "add {q_r}, {pos_step}",
            "add {q}, 256",
            "dec {n}",
            "jnz 2b",
            keys = inout(reg) d.keys => _,
            k_r = inout(reg) d.k_r.add(t0) => _,
            q_r = inout(reg) d.q_r.add(t0) => _,
            q = inout(reg) d.splats.as_ptr() => _,
            n = inout(reg) HEAD_DIM => _,
            key_step = in(reg) d.key_row * 4,
            pos_step = in(reg) d.enc_row * 4,
            a0 = inout(ymm_reg) a[0],
            a1 = inout(ymm_reg) a[1],
            a2 = inout(ymm_reg) a[2],
            a3 = inout(ymm_reg) a[3],
            a4 = inout(ymm_reg) a[4],
            a5 = inout(ymm_reg) a[5],
            a6 = inout(ymm_reg) a[6],
            a7 = inout(ymm_reg) a[7],
            kr0 = out(ymm_reg) _,
            qr0 = out(ymm_reg) _,
            kr1 = out(ymm_reg) _,
            qr1 = out(ymm_reg) _,
            k = out(ymm_reg) _,
            t = out(ymm_reg) _,
            options(nostack, readonly),
        );
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    /// The assembly block against the driver's loop it stands for: the same bits, on blocks
    /// at the start, inside and at the end of the buffers it reads (its queries from the
    /// driver's splats, the loop's from the plain values).
    #[test]
    fn assembly_block_gives_the_driver_loops_bits() {
        if !crate::x86_64::avx2::available() {
            eprintln!("skipped: this CPU has no AVX2+FMA");
            return;
        }
        let (len, row) = (45, 45 + Blocks::PAD * 2);
        let positions = 2 * len - 1;
        let keys = noise(HEAD_DIM * row, 1);
        let (k_r, q_r) = (noise(HEAD_DIM * positions, 2), noise(HEAD_DIM * positions, 3));
        let mut queries = [[0f32; 8]; HEAD_DIM];
        for (q, values) in queries.iter_mut().zip(noise(HEAD_DIM * 8, 4).chunks(8)) {
            q.copy_from_slice(values);
        }
        let mut splats = Vec::new();
        // SAFETY: AVX2 checked above.
        unsafe { Blocks::splat_queries(&queries, &mut splats) };
        // (first key window, first position): the lowest and highest the buffers allow (the
        // second group's encodings start 4 positions before t0).
        for (start, t0) in [(0, 4), (9, 17), (row - 11, positions - 8)] {
            let d = Diagonal {
                keys: keys[start..].as_ptr(),
                key_row: row,
                k_r: k_r.as_ptr(),
                q_r: q_r.as_ptr(),
                positions,
                enc_row: positions,
                t0: t0 as isize,
                queries: &queries,
                splats: &splats,
            };
            // SAFETY: AVX2 and FMA checked above; windows start..start+11 of every key row and
            // positions t0−4..t0+8 of every encoding row lie inside the buffers.
            let (own, driver) = unsafe {
                (
                    Avx2::own_diagonal::<8, 4, 2>(&d).expect("the 2 × 4 blocking"),
                    Blocks::diagonal_products::<F32, false>(&d),
                )
            };
            for (r, (o, w)) in own.iter().zip(&driver).enumerate() {
                let (mut o_lanes, mut w_lanes) = ([0f32; 8], [0f32; 8]);
                // SAFETY: AVX; 8 lanes each.
                unsafe {
                    _mm256_storeu_ps(o_lanes.as_mut_ptr(), *o);
                    _mm256_storeu_ps(w_lanes.as_mut_ptr(), *w);
                }
                assert_eq!(o_lanes.map(f32::to_bits), w_lanes.map(f32::to_bits), "row {r} at ({start}, {t0})");
                assert!(o_lanes.iter().any(|&x| x != 0.0), "row {r}: no products");
            }
        }
    }
}
