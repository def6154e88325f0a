//! This machine's peak f32 FMA rate at an instruction-set level, measured the way
//! `peakperf`/likwid-bench do it: a register-only loop of independent fused multiply-adds on
//! every thread of the rayon pool (the pool the forward pass runs on), best of a few runs.
//!
//! Each loop keeps more independent accumulators than FMA latency × FMA ports needs (4 cycles ×
//! 2 ports = 8 on current x86 cores), so it runs at the FMA units' throughput: 16 of the 32
//! AVX-512 registers, 12 of the 16 AVX2 ones (the other registers hold the constants).
//!
//! The bf16 peak ([`measure_bf16`]) is the same kind of loop on the level's bf16 dot product:
//! `vdpbf16ps` on 16 zmm accumulators (AVX512-BF16: 16 lanes × a pair = 64 FLOPs per
//! instruction), what the bf16 rows of the roofline are a share of.

use std::time::Instant;

use cstr_core::{Isa, Level};

/// The measured peak of one level (of its f32 FMA, or of its bf16 dot product).
#[derive(Debug, Clone, Copy)]
pub struct Peak {
    pub level: Level,
    /// The bf16 dot product's loop rather than the f32 FMA's.
    pub bf16: bool,
    pub threads: usize,
    /// FLOPs per second, all threads together (one FMA = 2 FLOPs).
    pub flops_per_second: f64,
}

/// The levels with an FMA loop here: those with vector FMA of their own. `portable` has none
/// (its products run in the `gemm` crate, which picks its own kernels at run time) and `amx`'s
/// f32 work runs on its AVX-512 units.
pub fn levels() -> Vec<Level> {
    Isa::available().into_iter().map(|isa| isa.level()).filter(|&level| FmaLoop::of(level).is_some()).collect()
}

/// One level's loop: FLOPs per iteration and the loop itself (iterations → a value to keep).
#[derive(Clone, Copy)]
struct FmaLoop {
    flops_per_iteration: u64,
    run: fn(u64) -> f32,
}

impl FmaLoop {
    fn of(level: Level) -> Option<FmaLoop> {
        // An `Isa` of the level exists only where the CPU has its features (cstr-kernels' isa.rs
        // is the one place that asks the CPU), which is what the loops' `unsafe` needs.
        Isa::new(level).ok()?;
        match level {
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => Some(FmaLoop { flops_per_iteration: 2 * 16 * x86::AVX512_ACCUMULATORS, run: x86::avx512 }),
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => Some(FmaLoop { flops_per_iteration: 2 * 8 * x86::AVX2_ACCUMULATORS, run: x86::avx2 }),
            _ => None,
        }
    }
}

/// The bf16 dot-product loop of a level, where this build has one for its `Isa::bf16_dot`.
fn bf16_loop(level: Level) -> Option<FmaLoop> {
    let dot = Isa::new(level).ok()?.bf16_dot()?;
    match dot {
        #[cfg(target_arch = "x86_64")]
        cstr_core::Bf16Dot::Avx512Bf16 => {
            Some(FmaLoop { flops_per_iteration: 4 * 16 * x86::AVX512_ACCUMULATORS, run: x86::avx512_bf16 })
        }
        _ => None,
    }
}

/// The levels with a bf16 dot-product loop here (`avx512` with AVX512-BF16).
pub fn bf16_levels() -> Vec<Level> {
    Isa::available().into_iter().map(|isa| isa.level()).filter(|&level| bf16_loop(level).is_some()).collect()
}

/// Runs `iterations` of the loop on every thread of the pool; returns the seconds it took.
fn run_on_every_thread(fma: FmaLoop, iterations: u64) -> f64 {
    let start = Instant::now();
    let kept = rayon::broadcast(|_| (fma.run)(iterations));
    let seconds = start.elapsed().as_secs_f64();
    std::hint::black_box(kept);
    seconds
}

/// The peak of `level` (`None` for a level without a loop): the best of `repetitions` runs of
/// about `seconds` each.
pub fn measure(level: Level, repetitions: usize, seconds: f64) -> Option<Peak> {
    measure_loop(level, FmaLoop::of(level)?, false, repetitions, seconds)
}

/// [`measure`] for the level's bf16 dot product (`None` where it has no loop here).
pub fn measure_bf16(level: Level, repetitions: usize, seconds: f64) -> Option<Peak> {
    measure_loop(level, bf16_loop(level)?, true, repetitions, seconds)
}

fn measure_loop(level: Level, fma: FmaLoop, bf16: bool, repetitions: usize, seconds: f64) -> Option<Peak> {
    // Size the run from a short one (which also wakes the pool and the FMA units).
    let mut iterations = 1u64 << 16;
    while run_on_every_thread(fma, iterations) < 0.02 {
        iterations *= 2;
    }
    let elapsed = run_on_every_thread(fma, iterations);
    let iterations = ((iterations as f64 * seconds / elapsed) as u64).max(1);
    let threads = rayon::current_num_threads();
    let best = (0..repetitions.max(1)).map(|_| run_on_every_thread(fma, iterations)).fold(f64::INFINITY, f64::min);
    let flops = (threads as u64 * iterations * fma.flops_per_iteration) as f64;
    Some(Peak { level, bf16, threads, flops_per_second: flops / best })
}

/// A vector register's worth of f32 lanes, for the one loop body both x86 levels share. Its
/// methods are one intrinsic each, and only run inside that level's `#[target_feature]` entry
/// (they are inlined into it).
#[cfg(target_arch = "x86_64")]
trait Lanes: Copy {
    fn splat(v: f32) -> Self;
    fn mul_add(self, a: Self, b: Self) -> Self;
    fn add(self, other: Self) -> Self;
    fn sum(self) -> f32;
}

/// `acc = acc·a + b` on `N` independent accumulators, `iterations` times; `a` just below 1 keeps
/// the values finite. Returns the sum of every lane (so that nothing is optimised away).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn fma_loop<V: Lanes, const N: usize>(iterations: u64) -> f32 {
    let (a, b) = (V::splat(0.999_999), V::splat(1e-6));
    let mut acc: [V; N] = std::array::from_fn(|i| V::splat(i as f32));
    for _ in 0..iterations {
        for v in &mut acc {
            *v = v.mul_add(a, b);
        }
    }
    acc.into_iter().fold(V::splat(0.0), V::add).sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Lanes, fma_loop};
    use std::arch::x86_64::*;

    pub const AVX512_ACCUMULATORS: u64 = 16;
    pub const AVX2_ACCUMULATORS: u64 = 12;

    /// `Lanes` for a vector type from its four intrinsics.
    macro_rules! lanes {
        ($vector:ty, $splat:ident, $mul_add:ident, $add:ident, $sum:path) => {
            // SAFETY (each block): these methods are reached only from `avx512_loop` /
            // `avx2_loop`, which enable the features the intrinsics need, and are inlined there.
            impl Lanes for $vector {
                #[inline(always)]
                fn splat(v: f32) -> Self {
                    unsafe { $splat(v) }
                }
                #[inline(always)]
                fn mul_add(self, a: Self, b: Self) -> Self {
                    unsafe { $mul_add(self, a, b) }
                }
                #[inline(always)]
                fn add(self, other: Self) -> Self {
                    unsafe { $add(self, other) }
                }
                #[inline(always)]
                fn sum(self) -> f32 {
                    unsafe { $sum(self) }
                }
            }
        };
    }
    lanes!(__m512, _mm512_set1_ps, _mm512_fmadd_ps, _mm512_add_ps, _mm512_reduce_add_ps);
    lanes!(__m256, _mm256_set1_ps, _mm256_fmadd_ps, _mm256_add_ps, reduce_add_256);

    /// The sum of the 8 lanes (AVX2 has no reduction instruction).
    #[inline(always)]
    unsafe fn reduce_add_256(v: __m256) -> f32 {
        // SAFETY: as the `lanes!` methods: inlined into `avx2_loop` only.
        unsafe {
            let halves = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
            let pairs = _mm_hadd_ps(halves, halves);
            _mm_cvtss_f32(_mm_hadd_ps(pairs, pairs))
        }
    }

    /// The loop on 16 zmm accumulators.
    pub fn avx512(iterations: u64) -> f32 {
        // SAFETY: only reached through `FmaLoop::of(Level::Avx512)`, which requires an `Isa` of
        // that level, i.e. a CPU with AVX-512 F.
        unsafe { avx512_loop(iterations) }
    }

    #[target_feature(enable = "avx512f")]
    fn avx512_loop(iterations: u64) -> f32 {
        fma_loop::<__m512, { AVX512_ACCUMULATORS as usize }>(iterations)
    }

    /// The loop on 12 ymm accumulators.
    pub fn avx2(iterations: u64) -> f32 {
        // SAFETY: only reached through `FmaLoop::of(Level::Avx2)`, which requires an `Isa` of
        // that level, i.e. a CPU with AVX2 and FMA.
        unsafe { avx2_loop(iterations) }
    }

    #[target_feature(enable = "avx2,fma")]
    fn avx2_loop(iterations: u64) -> f32 {
        fma_loop::<__m256, { AVX2_ACCUMULATORS as usize }>(iterations)
    }

    /// The `vdpbf16ps` loop on 16 zmm accumulators: `acc += a₀·b₀ + a₁·b₁` per lane with
    /// `a` = 1 and `b` = 2⁻²⁰ in bf16, so each iteration adds 2⁻¹⁹ to every lane.
    pub fn avx512_bf16(iterations: u64) -> f32 {
        // SAFETY: only reached through `bf16_loop`, which requires an `Isa` whose `bf16_dot` is
        // AVX512-BF16, i.e. a CPU with AVX-512 F and AVX512-BF16.
        unsafe { avx512_bf16_loop(iterations) }
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    fn avx512_bf16_loop(iterations: u64) -> f32 {
        const N: usize = AVX512_ACCUMULATORS as usize;
        // bf16 pairs (1.0, 1.0) and (2⁻²⁰, 2⁻²⁰): 0x3f80 and 0x3580 in each half.
        let (a, b) = (_mm512_set1_epi32(0x3f80_3f80), _mm512_set1_epi32(0x3580_3580));
        // SAFETY: __m512i and __m512bh are both 512 bits of plain integers.
        let (a, b) =
            unsafe { (std::mem::transmute::<__m512i, __m512bh>(a), std::mem::transmute::<__m512i, __m512bh>(b)) };
        let mut acc: [__m512; N] = std::array::from_fn(|i| _mm512_set1_ps(i as f32));
        for _ in 0..iterations {
            for v in &mut acc {
                *v = _mm512_dpbf16_ps(*v, a, b);
            }
        }
        _mm512_reduce_add_ps(acc.into_iter().fold(_mm512_setzero_ps(), |s, v| _mm512_add_ps(s, v)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_fma_level_has_a_positive_peak_and_wider_vectors_run_more() {
        let peaks: Vec<Peak> = levels().into_iter().filter_map(|l| measure(l, 1, 0.02)).collect();
        if peaks.is_empty() {
            eprintln!("skipped: this CPU has no level with an FMA loop (avx2, avx512)");
            return;
        }
        assert!(peaks.iter().all(|p| p.flops_per_second > 1e8 && p.threads == rayon::current_num_threads()));
        // AVX-512 has twice AVX2's lanes: at least as fast, even on a core that splits it.
        if let [avx2, avx512] = peaks.as_slice() {
            assert!(avx512.flops_per_second > 0.8 * avx2.flops_per_second, "{peaks:?}");
        }
    }

    #[test]
    fn the_bf16_loops_compute_what_they_say() {
        for level in bf16_levels() {
            let dot = bf16_loop(level).expect("loop");
            // 16 accumulators of 16 lanes from i, each gaining 2·2⁻²⁰ per iteration.
            let want: f64 = (0..16).map(|i| (i as f64 + 3.0 * 2.0f64.powi(-19)) * 16.0).sum();
            let got = (dot.run)(3) as f64;
            assert!((got - want).abs() < 1e-3, "{level:?}: {got} vs {want}");
            let peak = measure_bf16(level, 1, 0.02).expect("peak");
            assert!(peak.bf16 && peak.flops_per_second > 1e8, "{peak:?}");
        }
        if bf16_levels().is_empty() {
            eprintln!("skipped: no bf16 dot-product loop on this CPU (AVX512-BF16)");
        }
    }

    #[test]
    fn the_loops_compute_what_they_say() {
        // acc_i after n steps of acc·a + b, summed over accumulators and lanes.
        for level in levels() {
            let fma = FmaLoop::of(level).expect("loop");
            let (lanes, accs) = match level {
                Level::Avx512 => (16.0, 16),
                _ => (8.0, 12),
            };
            let want: f64 = (0..accs)
                .map(|i| (0..3).fold(i as f64, |v, _| (v as f32).mul_add(0.999_999, 1e-6) as f64) * lanes)
                .sum();
            let got = (fma.run)(3) as f64;
            assert!((got - want).abs() < 1e-3 * want, "{level:?}: {got} vs {want}");
        }
    }
}
