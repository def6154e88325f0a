//! Vectorisable elementwise maths for the hot loops: an `exp` that the compiler can inline and
//! vectorise (libm's `expf` is a scalar call), and a dispatch macro that compiles a loop nest
//! once per level and picks the copy of the level in use at run time.
//!
//! The family (exp, softmax numerators, [`crate::layer_norm`], [`crate::sinkhorn`]) has no
//! hand-written kernels: one plain-Rust body per operation, written with fixed 16-lane
//! accumulators and branch-free selects so that the compiler vectorises it, compiled per level
//! by `multiversion!`. On x86-64 that is three copies (AVX-512, AVX2+FMA, the SSE2 baseline).
//! On aarch64 NEON is part of the baseline, so the one baseline copy already is the `neon`
//! copy: its loops compile to 4-lane `.4s` instructions (`fmul`, `fadd`, `fmax`/`fcmgt`+`bsl`,
//! `shl`/`add` for the exponent; counted in docs/aarch64-evidence/math.md), and `portable`
//! runs the same code. Rust never contracts a multiply and an add into an FMA, so every copy,
//! on either architecture, computes the same f32 operations in the same order and gives the
//! same bits; the wider ones are only faster.

/// `ln 2` split for the Cody–Waite reduction `r = x − n·ln2` (the high part is exact in f32).
pub const EXP_LN2_HI: f32 = 0.693_359_4;
pub const EXP_LN2_LO: f32 = -2.121_944_4e-4;
/// The Cephes `expf` minimax polynomial, highest degree first:
/// `e^r ≈ 1 + r + r²·P(r)` for `|r| ≤ ln2/2`.
pub const EXP_POLY: [f32; 6] = [1.987_569_2e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 5e-1];

/// `e^x` for f32, within 2 ulp of the exact value for x ≥ −87.3; smaller arguments (and
/// `−inf`) give 0, arguments above 88.37 saturate at e^88.37 (the callers' arguments are logits
/// minus their maximum, so ≤ 0). Cody–Waite range reduction `x = n·ln2 + r`, `|r| ≤ ln2/2`, and
/// [`EXP_POLY`].
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const ROUND: f32 = 12_582_912.0; // 1.5·2^23: adding and subtracting it rounds to an integer
    const LO: f32 = -87.336_55;
    const HI: f32 = 88.376_26;
    let clamped = x.clamp(LO, HI);
    let shifted = clamped * LOG2E + ROUND;
    let n = shifted - ROUND;
    // n as an integer, read from the mantissa (an `as` cast would not vectorise: it saturates)
    let n_int = shifted.to_bits() as i32 - ROUND.to_bits() as i32;
    let r = clamped - n * EXP_LN2_HI - n * EXP_LN2_LO;
    let p = EXP_POLY[1..].iter().fold(EXP_POLY[0], |p, &c| p * r + c);
    let p = p * r * r + r + 1.0;
    let scale = f32::from_bits(((n_int + 127) << 23) as u32);
    if x < LO { 0.0 } else { p * scale }
}

/// Defines `pub fn $name(isa: Isa, args) -> ret` (the definition names its `isa: Isa` first
/// argument, which `$body` may use) that runs `$body` compiled for the highest
/// level `isa` allows: on x86-64 with AVX-512 (F, VL, DQ, BW), with AVX2 and FMA, or the
/// baseline build; on aarch64 the baseline build, which has NEON (so `neon` and `portable`
/// run one copy). Rust never contracts a multiply and an add into an FMA, so every copy gives
/// the same bits; the wider ones are only faster. Helpers the body calls should be
/// `#[inline(always)]` so that they are compiled into each copy.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($isa:ident: Isa $(, $arg:ident: $ty:ty)* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($isa: $crate::isa::Isa, $($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(unused_variables)]
            fn body($isa: $crate::isa::Isa, $($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
                fn avx512($isa: $crate::isa::Isa, $($arg: $ty),*) $(-> $ret)? {
                    body($isa, $($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2($isa: $crate::isa::Isa, $($arg: $ty),*) $(-> $ret)? {
                    body($isa, $($arg),*)
                }
                if $isa.has($crate::isa::Level::Avx512) {
                    // SAFETY: an `Isa` of this level exists only where the CPU has its features.
                    return unsafe { avx512($isa, $($arg),*) };
                }
                if $isa.has($crate::isa::Level::Avx2) {
                    // SAFETY: as above.
                    return unsafe { avx2($isa, $($arg),*) };
                }
            }
            // aarch64: NEON is baseline, so this copy is the `neon` one (and `portable`'s): a
            // second copy compiled with `target_feature(enable = "neon")` would be the same code.
            body($isa, $($arg),*)
        }
    };
}
pub(crate) use multiversion;

multiversion! {
    /// Softmax numerators of each `len`-long row of `rows`, in place (`e^(x − row max)`), and
    /// the reciprocal of each row's sum into `inv_sums`.
    pub fn softmax_numerators(isa: Isa, rows: &mut [f32], len: usize, inv_sums: &mut [f32]) {
        for (row, inv) in rows.chunks_exact_mut(len).zip(inv_sums.iter_mut()) {
            *inv = 1.0 / exp_shifted(row);
        }
    }
}

/// `row[j] = e^(row[j] − max row)` in place; returns the sum.
#[inline(always)]
fn exp_shifted(row: &mut [f32]) -> f32 {
    let max = max_of(row);
    let mut lanes = [0f32; 16];
    let mut chunks = row.chunks_exact_mut(16);
    for chunk in &mut chunks {
        for (x, lane) in chunk.iter_mut().zip(lanes.iter_mut()) {
            *x = exp(*x - max);
            *lane += *x;
        }
    }
    let rest: f32 = chunks
        .into_remainder()
        .iter_mut()
        .map(|x| {
            *x = exp(*x - max);
            *x
        })
        .sum();
    rest + lanes.iter().sum::<f32>()
}

/// The maximum of a slice (`−inf` when empty), in 16 independent lanes so that it vectorises.
#[inline(always)]
pub fn max_of(values: &[f32]) -> f32 {
    max_of_parts([values])
}

/// The maximum over `parts` taken as one row with gaps (`−inf` when all are empty), in the lanes
/// of [`max_of`] over that row: value k of each part's chunks of 16 goes to lane k, and what is
/// left past a part's last whole chunk is folded in beside the lanes. With every part but the
/// last a whole number of chunks long, and each starting on a chunk boundary of the row, the
/// result is [`max_of`] of the row with the gaps' values left out (the same bits, when the gaps
/// hold nothing larger).
#[inline(always)]
pub fn max_of_parts<const N: usize>(parts: [&[f32]; N]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 16];
    let mut rest = f32::NEG_INFINITY;
    for part in parts {
        let mut chunks = part.chunks_exact(16);
        for chunk in &mut chunks {
            for (lane, &x) in lanes.iter_mut().zip(chunk) {
                *lane = if x > *lane { x } else { *lane };
            }
        }
        rest = chunks.remainder().iter().copied().fold(rest, f32::max);
    }
    lanes.iter().copied().fold(rest, f32::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::isa::Isa;

    fn ulps(got: f32, want: f64) -> f64 {
        let want32 = want as f32;
        let ulp = (f32::from_bits(want32.to_bits() + 1) - want32) as f64;
        (got as f64 - want).abs() / ulp
    }

    #[test]
    fn exp_is_within_two_ulp_over_the_range() {
        let mut worst = 0f64;
        let mut x = -87.3f32;
        while x < 88.3 {
            worst = worst.max(ulps(exp(x), (x as f64).exp()));
            x += 0.000_731;
        }
        assert!(worst <= 2.0, "worst error {worst} ulp");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-200.0), 0.0);
    }

    #[test]
    fn softmax_numerators_match_f64_on_every_length_at_every_level() {
        for (isa, len) in Isa::available().into_iter().flat_map(|isa| [1, 5, 16, 17, 100].map(|len| (isa, len))) {
            let rows: Vec<f32> = (0..3 * len).map(|i| ((i * 37 % 11) as f32 - 5.0) * 1.7).collect();
            let mut got = rows.clone();
            let mut inv = vec![0f32; 3];
            softmax_numerators(isa, &mut got, len, &mut inv);
            for (r, row) in rows.chunks(len).enumerate() {
                let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let want: Vec<f64> = row.iter().map(|&x| ((x - max) as f64).exp()).collect();
                for (g, w) in got[r * len..(r + 1) * len].iter().zip(&want) {
                    assert!(ulps(*g, *w) <= 2.0, "{isa} len {len}: {g} vs {w}");
                }
                let sum: f64 = want.iter().sum();
                assert!((inv[r] as f64 * sum - 1.0).abs() < 1e-6, "len {len}: 1/sum {} vs {}", inv[r], 1.0 / sum);
            }
        }
    }
}
