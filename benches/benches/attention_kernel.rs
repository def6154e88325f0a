//! The fused attention kernel alone (`cstr_kernels::attention::attend`: logits, softmax, value
//! product; no projections) in f32 and in bf16, at the KITTI 375×1242 row-attention shapes: the
//! main path's 188 sequences of 311 tokens and the context path's 188 of 155, 4 heads of 32
//! channels. Not criterion: f32 and bf16 alternate within each repetition, so that a
//! neighbour's load on a shared machine falls on both, and the line printed per shape gives
//! each one's median and best time and the bf16/f32 ratio of the medians, on one thread (one
//! task's share, as the model runs the kernel) and on every thread of rayon's pool (sequences in
//! parallel, each thread with its own scratch).
//!
//! `cargo bench -p cstr-benches --bench attention_kernel`. `CSTR_ATTENTION_REPS` (default 11)
//! sets the repetitions; `CSTR_ISA` caps the level as everywhere. Without a bf16 dot product at
//! the level in use the bf16 half is skipped, saying so.

use std::time::Instant;

use cstr_benches::{cpu_name, load_average, noise};
use cstr_kernels::attention::{Projections, Scratch, Shape, attend};
use cstr_kernels::isa::{BF16_DOT_NEEDS, Isa};
use rayon::prelude::*;

const HEADS: usize = 4;
const DIM: usize = 128;
const SEQUENCES: usize = 188;

/// One image's row attention: per sequence its fused `q|k|v` rows (stride 3C, as the model's
/// projection writes them), and the encodings all sequences share.
struct Inputs {
    shape: Shape,
    qkv: Vec<Vec<f32>>,
    q_r: Vec<f32>,
    k_r: Vec<f32>,
}

impl Inputs {
    fn new(len: usize) -> Self {
        let shape = Shape { len, dim: DIM, heads: HEADS };
        let positions = DIM * (2 * len - 1);
        // Scaled as a trained model's projections roughly are: logits of a few units.
        let scaled = |n, seed| noise(n, seed).into_iter().map(|x| x * 0.3).collect::<Vec<_>>();
        let qkv = (0..SEQUENCES).map(|b| scaled(len * 3 * DIM, 10 + b as u64)).collect();
        Inputs { shape, qkv, q_r: scaled(positions, 1), k_r: scaled(positions, 2) }
    }

    fn projections(&self, b: usize) -> Projections<'_> {
        let qkv = &self.qkv[b];
        Projections { q: qkv, k: &qkv[DIM..], v: &qkv[2 * DIM..], stride: 3 * DIM, q_r: &self.q_r, k_r: &self.k_r }
    }

    /// Every sequence once, one after the other on this thread.
    fn run_serial(&self, isa: Isa, bf16: bool, scratch: &mut Scratch, out: &mut [f32]) {
        for b in 0..SEQUENCES {
            // The sequences share the encodings, unchanged, as the model's do within a layer.
            scratch.reuse_positions();
            attend(isa, self.shape, &self.projections(b), bf16, scratch, out);
        }
    }

    /// Every sequence once, in parallel over rayon's pool.
    fn run_parallel(&self, isa: Isa, bf16: bool, outs: &mut [Vec<f32>]) {
        outs.par_iter_mut().enumerate().for_each_init(Scratch::default, |scratch, (b, out)| {
            // As in `run_serial`.
            scratch.reuse_positions();
            attend(isa, self.shape, &self.projections(b), bf16, scratch, out);
        });
    }
}

fn repetitions() -> usize {
    std::env::var("CSTR_ATTENTION_REPS").ok().and_then(|v| v.parse().ok()).unwrap_or(11).max(1)
}

/// Median and best of the times, in milliseconds.
fn summary(times: &mut [f64]) -> (f64, f64) {
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2] * 1e3, times[0] * 1e3)
}

fn timed(f: impl FnOnce()) -> f64 {
    let start = Instant::now();
    f();
    start.elapsed().as_secs_f64()
}

fn main() {
    let isa = Isa::from_env().expect("CSTR_ISA");
    let threads = rayon::current_num_threads();
    let bf16 = isa.bf16_dot();
    println!(
        "attention kernel, {SEQUENCES} sequences × {HEADS} heads of {}: {} at {isa}, bf16 {}; load {}",
        DIM / HEADS,
        cpu_name(),
        bf16.map_or_else(|| format!("skipped (needs {BF16_DOT_NEEDS})"), |d| d.to_string()),
        load_average()
    );
    let precisions: &[bool] = if bf16.is_some() { &[false, true] } else { &[false] };
    for len in [311, 155] {
        let inputs = Inputs::new(len);
        let mut out = vec![0f32; len * DIM];
        let mut outs = vec![vec![0f32; len * DIM]; SEQUENCES];
        let mut scratch = Scratch::default();
        // One warm-up pass of each, then [threads][precision] times.
        for &p in precisions {
            inputs.run_serial(isa, p, &mut scratch, &mut out);
            inputs.run_parallel(isa, p, &mut outs);
        }
        let mut times = [[vec![], vec![]], [vec![], vec![]]];
        for _ in 0..repetitions() {
            for (k, &p) in precisions.iter().enumerate() {
                times[0][k].push(timed(|| inputs.run_serial(isa, p, &mut scratch, &mut out)));
                times[1][k].push(timed(|| inputs.run_parallel(isa, p, &mut outs)));
            }
        }
        for (t, label) in [(0, "1 thread".to_string()), (1, format!("{threads} threads"))] {
            let (f32_median, f32_best) = summary(&mut times[t][0]);
            let mut line = format!("L = {len}, {label}: f32 {f32_median:.1} ms (best {f32_best:.1})");
            if bf16.is_some() {
                let (bf16_median, bf16_best) = summary(&mut times[t][1]);
                line += &format!(
                    ", bf16 {bf16_median:.1} ms (best {bf16_best:.1}), bf16/f32 {:.3}",
                    bf16_median / f32_median
                );
            }
            println!("{line}");
        }
    }
    println!("load {} (end)", load_average());
}
