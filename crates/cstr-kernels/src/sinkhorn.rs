//! Log-domain Sinkhorn with dustbins (the regression head's optimal transport), compiled per
//! level: exponentials in f32 (the vectorisable [`crate::fast_math::exp`]), sums in f64, every
//! inner loop branch-free so that it vectorises.
//!
//! The last layer masks future keys, so about half of each row's logits are `−inf`. Such an
//! entry adds exactly nothing to any sum here (`e^−inf` is `+0`) and never wins a maximum, so
//! whole 16-lane chunks of `−inf` are skipped: the remaining terms meet the same accumulators in
//! the same order, and the plan has the same bits as without the skip (the tests check it).

use std::ops::Range;

use crate::fast_math::{exp, max_of_parts, multiversion};
use crate::isa::Isa;

/// Lanes of the reductions, as in [`max_of_parts`] (and the granularity of the skipped `−inf`
/// runs).
const LANES: usize = 16;

/// The entries of one row of the bordered `[w+1, w+1]` matrix that can carry mass: all of them
/// but a run of whole `LANES`-chunks, `head_end..tail_start`, known to hold only `−inf` (both
/// bounds are multiples of `LANES`; `0..0` when nothing is skipped).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Live {
    head_end: usize,
    tail_start: usize,
}

impl Live {
    const ALL: Live = Live { head_end: 0, tail_start: 0 };

    /// A logit row (`w` long, without the dustbin) whose entries from `len` on are `−inf`: the
    /// chunks wholly inside `len..w` are dead (the dustbin's, at `w`, never is).
    fn after(len: usize, w: usize) -> Live {
        let (first, end) = (len.div_ceil(LANES), w / LANES);
        if first < end { Live { head_end: first * LANES, tail_start: end * LANES } } else { Live::ALL }
    }

    /// The live element ranges of a row of `n` entries.
    fn ranges(self, n: usize) -> [Range<usize>; 2] {
        [0..self.head_end, self.tail_start..n]
    }

    /// The live parts of `row`: the head is a whole number of chunks from 0 and the tail starts
    /// on a chunk boundary, so chunk k of either part is chunk k of the row.
    fn parts(self, row: &[f32]) -> [&[f32]; 2] {
        self.ranges(row.len()).map(|r| &row[r])
    }

    /// Whether the columns `start..end` lie wholly in the skipped run.
    fn skips(self, start: usize, end: usize) -> bool {
        self.head_end <= start && end <= self.tail_start
    }
}

/// Each logit row's live entries. Skipping is exact only while every `u_i` and `v_j` stays
/// finite (then `−inf + u_i` is `−inf`); that holds when `phi` is finite and no logit is NaN or
/// `+inf`, so any other input skips nothing and runs the full iteration.
fn live_rows(logits: &[f32], w: usize, phi: f32) -> Vec<Live> {
    let mut live = vec![Live::ALL; w + 1];
    if !phi.is_finite() || logits.iter().any(|x| x.is_nan() || *x == f32::INFINITY) {
        return live;
    }
    for (row, live) in logits.chunks_exact(w).zip(&mut live) {
        let len = row.iter().rposition(|&x| x != f32::NEG_INFINITY).map_or(0, |j| j + 1);
        *live = Live::after(len, w);
    }
    live
}

/// `max[j] = max_i (s_ij + u_i)` over the live entries of `s` (`[n, n]`, `n = max.len()`), one
/// chunk of columns at a time so that the running maxima stay in registers (a row-by-row update
/// of `max` in memory compiles to masked stores); rows meet each column in the same order either
/// way.
#[inline(always)]
fn column_max(max: &mut [f32], s: &[f32], u: &[f32], live: &[Live]) {
    let n = max.len();
    let mut chunks = max.chunks_exact_mut(LANES);
    for (c, out) in (&mut chunks).enumerate() {
        let (start, end) = (c * LANES, (c + 1) * LANES);
        let mut lanes = [f32::NEG_INFINITY; LANES];
        for ((row, &ui), live) in s.chunks_exact(n).zip(u).zip(live) {
            if live.skips(start, end) {
                continue;
            }
            for (lane, &x) in lanes.iter_mut().zip(&row[start..end]) {
                let y = x + ui;
                *lane = if y > *lane { y } else { *lane };
            }
        }
        out.copy_from_slice(&lanes);
    }
    // the last columns (the dustbin's among them, never dead)
    let tail = n / LANES * LANES;
    for (j, out) in chunks.into_remainder().iter_mut().enumerate() {
        *out = s.chunks_exact(n).zip(u).fold(f32::NEG_INFINITY, |m, (row, &ui)| {
            let y = row[tail + j] + ui;
            if y > m { y } else { m }
        });
    }
}

/// `out[j] = e^(x[j] − shift)`: a plain map, which the compiler vectorises at the full f32
/// width (computed straight into an f64 sum, the exponentials would get only as many lanes as an
/// f64 vector holds).
#[inline(always)]
fn exp_shifted_into(out: &mut [f32], x: &[f32], shift: f32) {
    out.iter_mut().zip(x).for_each(|(e, &x)| *e = exp(x - shift));
}

/// Σ e^(x − shift) over the live parts of a row, exponentials in f32 (staged in `staging`), sums
/// in f64 lanes.
#[inline(always)]
fn sum_exp_live(parts: [&[f32]; 2], shift: f32, staging: &mut [f32]) -> f64 {
    let mut lanes = [0f64; LANES];
    let mut rest = 0f64;
    for part in parts {
        let e = &mut staging[..part.len()];
        exp_shifted_into(e, part, shift);
        let mut chunks = e.chunks_exact(LANES);
        for chunk in &mut chunks {
            for (lane, &e) in lanes.iter_mut().zip(chunk) {
                *lane += e as f64;
            }
        }
        rest += chunks.remainder().iter().map(|&e| e as f64).sum::<f64>();
    }
    rest + lanes.iter().sum::<f64>()
}

/// Log-sum-exp of a row's live parts; `−inf` when nothing is finite.
#[inline(always)]
fn log_sum_exp_live(parts: [&[f32]; 2], staging: &mut [f32]) -> f32 {
    let max = max_of_parts(parts);
    if max == f32::NEG_INFINITY {
        return f32::NEG_INFINITY;
    }
    max + sum_exp_live(parts, max, staging).ln() as f32
}

/// `sums[j] += e^(row[j] + ui − max[j])` (nothing where a column's maximum is `−inf`: its
/// entries would give `−inf − (−inf)` = NaN), the exponentials staged as f32 first.
#[inline(always)]
fn add_column_exps(sums: &mut [f64], row: &[f32], ui: f32, max: &[f32], staging: &mut [f32]) {
    let e = &mut staging[..row.len()];
    e.iter_mut().zip(row).zip(max).for_each(|((e, &x), &m)| {
        let y = exp(x + ui - m);
        *e = if m > f32::NEG_INFINITY { y } else { 0.0 };
    });
    sums.iter_mut().zip(e.iter()).for_each(|(sum, &e)| *sum += e as f64);
}

/// The transport plan of one row: `logits` `[w, w]` (left × right) bordered by a dustbin row
/// and column of `phi`, log marginals `log([1,…,1, w]/(2w))`, `iterations` rounds (v first,
/// then u), returned as `exp(S + u + v + log 2w)`, `[w+1, w+1]`.
pub fn optimal_transport(isa: Isa, logits: &[f32], w: usize, phi: f32, iterations: usize) -> Vec<f32> {
    assert!(w > 0 && logits.len() == w * w, "optimal transport of {} logits as {w}x{w}", logits.len());
    sinkhorn(isa, logits, w, phi, iterations, live_rows(logits, w, phi))
}

multiversion! {
fn sinkhorn(isa: Isa, logits: &[f32], w: usize, phi: f32, iterations: usize, live: Vec<Live>) -> Vec<f32> {
    let n = w + 1;
    let mut s = vec![phi; n * n];
    for i in 0..w {
        s[i * n..i * n + w].copy_from_slice(&logits[i * w..(i + 1) * w]);
    }
    let log_inner = (1.0 / (2.0 * w as f64)).ln() as f32;
    let log_bin = (w as f64 / (2.0 * w as f64)).ln() as f32;
    let log_marginal = |k: usize| if k < w { log_inner } else { log_bin };
    let mut u = vec![0f32; n];
    let mut v = vec![0f32; n];
    let mut col_max = vec![0f32; n];
    let mut col_sum = vec![0f64; n];
    let mut shifted = vec![0f32; n];
    let mut staging = vec![0f32; n];
    for _ in 0..iterations {
        // v_j = log ν_j − LSE_i(S_ij + u_i): the maxima a chunk of columns at a time, the sums
        // row by row (for locality).
        column_max(&mut col_max, &s, &u, &live);
        col_sum.fill(0.0);
        for ((row, &ui), live) in s.chunks_exact(n).zip(&u).zip(&live) {
            for r in live.ranges(n) {
                add_column_exps(&mut col_sum[r.clone()], &row[r.clone()], ui, &col_max[r], &mut staging);
            }
        }
        for j in 0..n {
            let lse = if col_max[j] == f32::NEG_INFINITY { f32::NEG_INFINITY } else { col_max[j] + col_sum[j].ln() as f32 };
            v[j] = log_marginal(j) - lse;
        }
        // u_i = log μ_i − LSE_j(S_ij + v_j)
        for (i, (row, live)) in s.chunks_exact(n).zip(&live).enumerate() {
            for r in live.ranges(n) {
                shifted[r.clone()].iter_mut().zip(&row[r.clone()]).zip(&v[r]).for_each(|((t, &x), &vj)| *t = x + vj);
            }
            u[i] = log_marginal(i) - log_sum_exp_live(live.parts(&shifted), &mut staging);
        }
    }
    let log_scale = (2.0 * w as f64).ln() as f32;
    let mut plan = s;
    for ((row, &ui), live) in plan.chunks_exact_mut(n).zip(&u).zip(&live) {
        for r in live.ranges(n) {
            for (x, &vj) in row[r.clone()].iter_mut().zip(&v[r]) {
                *x = exp(*x + ui + vj + log_scale);
            }
        }
        row[live.head_end..live.tail_start].fill(0.0);
    }
    plan
}
}

/// The naive twin: the same iteration in f64 with libm's `exp`.
#[cfg(any(test, feature = "reference"))]
pub fn reference(logits: &[f32], w: usize, phi: f32, iterations: usize) -> Vec<f64> {
    let n = w + 1;
    let s: Vec<f64> = (0..n * n)
        .map(|k| if k / n < w && k % n < w { logits[k / n * w + k % n] as f64 } else { phi as f64 })
        .collect();
    let marginal = |k: usize| if k < w { (1.0 / (2.0 * w as f64)).ln() } else { 0.5f64.ln() };
    let lse = |vals: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = vals.collect();
        let m = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
    };
    let (mut u, mut v) = (vec![0f64; n], vec![0f64; n]);
    for _ in 0..iterations {
        for j in 0..n {
            v[j] = marginal(j) - lse(&mut (0..n).map(|i| s[i * n + j] + u[i]));
        }
        for i in 0..n {
            u[i] = marginal(i) - lse(&mut (0..n).map(|j| s[i * n + j] + v[j]));
        }
    }
    (0..n * n).map(|k| (s[k] + u[k / n] + v[k % n] + (2.0 * w as f64).ln()).exp()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    // Logits as the last layer hands them over: right positions after the left one are `−inf`.
    use crate::attention::mask_future_keys;
    use crate::testing::noise;

    fn check_against_the_twin(logits: &[f32], w: usize) {
        let want = reference(logits, w, 0.37, 10);
        for isa in Isa::available() {
            let plan = optimal_transport(isa, logits, w, 0.37, 10);
            for (k, (&g, &r)) in plan.iter().zip(&want).enumerate() {
                assert!((g as f64 - r).abs() <= 1e-4 * (1.0 + r.abs()), "{isa} w={w} [{k}]: {g} vs {r}");
            }
            // After a final u-update every row sums to 2w·μ_i: 1 inside, w for the bin.
            for i in 0..=w {
                let sum: f32 = plan[i * (w + 1)..(i + 1) * (w + 1)].iter().sum();
                let row_want = if i < w { 1.0 } else { w as f32 };
                assert!((sum - row_want).abs() < 1e-4 * row_want.max(1.0), "{isa} w={w} row {i} sums to {sum}");
            }
        }
    }

    #[test]
    fn plans_match_the_f64_twin_at_every_level() {
        for (seed, w) in [1, 2, 6, 17, 40].into_iter().enumerate() {
            let logits: Vec<f32> = noise(w * w, seed as u64).into_iter().map(|v| v * 4.0).collect();
            check_against_the_twin(&logits, w);
        }
    }

    #[test]
    fn masked_plans_match_the_f64_twin_at_every_level() {
        for (seed, w) in [1, 6, 17, 40, 70].into_iter().enumerate() {
            let mut logits: Vec<f32> = noise(w * w, 10 + seed as u64).into_iter().map(|v| v * 4.0).collect();
            mask_future_keys(&mut logits, w);
            check_against_the_twin(&logits, w);
        }
    }

    #[test]
    fn dead_chunks_are_the_whole_chunks_of_the_masked_tail() {
        let w = 40;
        let mut logits = noise(w * w, 3);
        mask_future_keys(&mut logits, w);
        let live = live_rows(&logits, w, 0.37);
        // Row 0 is finite at j = 0 only: chunk 1 (16..32) is dead, chunk 2 holds the dustbin.
        assert_eq!(live[0], Live { head_end: 16, tail_start: 32 });
        assert_eq!(live[15], Live { head_end: 16, tail_start: 32 });
        // From row 16 on the first chunk past the finite entries is the dustbin's.
        assert_eq!(live[16], Live::ALL);
        assert_eq!(live[w], Live::ALL);
        assert_eq!(Live { head_end: 16, tail_start: 32 }.ranges(w + 1), [0..16, 32..41]);
        let skipped = Live { head_end: 16, tail_start: 32 };
        assert_eq!([(0, 16), (16, 32), (32, 48)].map(|(a, b)| skipped.skips(a, b)), [false, true, false]);
        assert!(!Live::ALL.skips(0, 16));
        // Nothing is skipped where skipping would not be exact.
        assert!(live_rows(&logits, w, f32::NEG_INFINITY).iter().all(|&l| l == Live::ALL));
        let mut with_nan = logits.clone();
        with_nan[5 * w] = f32::NAN;
        assert!(live_rows(&with_nan, w, 0.37).iter().all(|&l| l == Live::ALL));
    }

    #[test]
    fn skipping_dead_chunks_keeps_every_bit_at_every_level() {
        for (seed, w) in [17, 40, 70, 311].into_iter().enumerate() {
            let mut logits: Vec<f32> = noise(w * w, 20 + seed as u64).into_iter().map(|v| v * 6.0).collect();
            mask_future_keys(&mut logits, w);
            // a row that is −inf everywhere, and a few −inf entries inside live chunks
            logits[(w / 2) * w..(w / 2 + 1) * w].fill(f32::NEG_INFINITY);
            logits[w - 1] = 1.0;
            logits[(w - 1) * w + 3] = f32::NEG_INFINITY;
            let live = live_rows(&logits, w, 0.37);
            assert!(live.iter().any(|&l| l != Live::ALL), "w={w}: nothing to skip");
            for isa in Isa::available() {
                let skipped = sinkhorn(isa, &logits, w, 0.37, 10, live.clone());
                let full = sinkhorn(isa, &logits, w, 0.37, 10, vec![Live::ALL; w + 1]);
                let bits = |p: &[f32]| p.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&skipped), bits(&full), "{isa} w={w}");
            }
        }
    }
}
