//! The roofline: in one run, this machine's peak f32 FMA rate at each instruction-set level it
//! has (`cstr_benches::peak`), then the native forward pass (6 layers, f32) at KITTI half and
//! full size at each of those levels, and per stage and in total: the stage's FLOPs (the count
//! of `cstr_core::model::flops`), its time, its GFLOP/s and its share of the same-run peak of
//! its level.
//!
//! `cargo bench -p cstr-benches --bench roofline`. Levels, sizes and the peaks alternate within
//! each repetition, so that a neighbour's load on a shared machine falls on all of them; each
//! figure is the best repetition's (the forward pass: the repetition with the least total time).
//! `CSTR_ROOFLINE_REPS` (default 3) sets the repetitions; `CSTR_ROOFLINE_SIZES` (e.g. `188x621`)
//! the sizes; `CSTR_ISA` caps the levels as everywhere. `CSTR_ROOFLINE_MIN_SHARE=60` turns it
//! into a check: it exits 1, naming them, where a total falls below that share of its peak
//! (issue 22's target: `CSTR_ROOFLINE_SIZES=375x1242 CSTR_ROOFLINE_MIN_SHARE=60`). The weights are random (the committed
//! fixture's layers repeated to six, as the other benches): the time does not depend on them.
//!
//! Where a level has a bf16 dot product with a peak loop here (`avx512` with AVX512-BF16), the
//! run adds that loop's peak and the forward pass in bf16 precision at that level (`avx512
//! bf16` rows), each stage's share taken of the bf16 peak, and the bf16/f32 ratio of the totals.

use std::time::Duration;

use cstr_benches::peak::{self, Peak};
use cstr_benches::{cpu_name, load_average, six_layer_weights, synthetic_pair};
use cstr_core::model::flops::stage_flops;
use cstr_core::model::{Cstr, MIN_INPUT_SIZE, Profile, Stage};
use cstr_core::{Isa, Level, Precision};

const LAYERS: usize = 6;
const DEFAULT_SIZES: [(usize, usize); 2] = [(188, 621), (375, 1242)];

/// `CSTR_ROOFLINE_SIZES=HxW,HxW`, else KITTI half and full size.
fn sizes() -> Vec<(usize, usize)> {
    let Ok(text) = std::env::var("CSTR_ROOFLINE_SIZES") else { return DEFAULT_SIZES.to_vec() };
    let parse = |s: &str| {
        let (h, w) = s.trim().split_once('x')?;
        Some((h.parse().ok()?, w.parse().ok()?))
    };
    let size = |s: &str| {
        let (h, w) = parse(s).unwrap_or_else(|| panic!("CSTR_ROOFLINE_SIZES: `{s}` is not HxW"));
        // The forward pass takes no smaller input (`predict` pads such images up to it).
        assert!(
            h >= MIN_INPUT_SIZE && w >= MIN_INPUT_SIZE,
            "CSTR_ROOFLINE_SIZES: {h}x{w} is below the model's smallest input, {MIN_INPUT_SIZE}x{MIN_INPUT_SIZE}"
        );
        (h, w)
    };
    text.split(',').map(size).collect()
}

fn repetitions() -> usize {
    std::env::var("CSTR_ROOFLINE_REPS").ok().and_then(|v| v.parse().ok()).unwrap_or(3).max(1)
}

/// The best forward pass of one level at one size.
struct Timing {
    level: Level,
    bf16: bool,
    h: usize,
    w: usize,
    profile: Profile,
}

/// `CSTR_ROOFLINE_MIN_SHARE`, in percent of the peak; `None` when unset.
fn min_share() -> Option<f64> {
    let text = std::env::var("CSTR_ROOFLINE_MIN_SHARE").ok()?;
    Some(text.parse().unwrap_or_else(|_| panic!("CSTR_ROOFLINE_MIN_SHARE must be a percentage, not {text:?}")))
}

fn gflops(flops: u64) -> f64 {
    flops as f64 * 1e-9
}

/// Prints one size and level's table; returns the total's share of the peak, in percent.
fn print_table(timing: &Timing, peak: &Peak) -> f64 {
    let (h, w) = (timing.h, timing.w);
    let peak_gflops = peak.flops_per_second * 1e-9;
    println!();
    let what = if timing.bf16 { " bf16 (share of the bf16 dot-product peak)" } else { "" };
    println!("{h}x{w}, {}{what}: peak {peak_gflops:.0} GFLOP/s on {} threads", timing.level.name(), peak.threads);
    println!("| stage | GFLOP | ms | GFLOP/s | share of peak |");
    println!("|---|---:|---:|---:|---:|");
    // Prints one row; returns its share of the peak, in percent.
    let row = |name: &str, flops: u64, time: Duration| {
        let (ms, rate) = (time.as_secs_f64() * 1e3, gflops(flops) / time.as_secs_f64().max(1e-9));
        let share = 100.0 * rate / peak_gflops;
        let shown = if flops == 0 { "–".to_string() } else { format!("{share:.1} %") };
        let rate = if flops == 0 { "–".to_string() } else { format!("{rate:.0}") };
        println!("| {name} | {:.1} | {ms:.0} | {rate} | {shown} |", gflops(flops));
        share
    };
    let mut total = 0;
    for stage in Stage::all(LAYERS) {
        let flops = stage_flops(stage, h, w, LAYERS);
        total += flops;
        row(&stage.name(), flops, timing.profile.time(stage));
    }
    row("**total**", total, timing.profile.total())
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` does not, and a test run should
    // not spend minutes measuring.
    if !std::env::args().any(|a| a == "--bench") {
        println!("roofline: nothing measured (run it with `cargo bench`, which passes --bench)");
        return;
    }
    let levels = peak::levels();
    let bf16_levels = peak::bf16_levels();
    // (level, bf16) in the order they are timed: f32 then bf16 per level, alternated.
    let runs: Vec<(Level, bool)> = levels
        .iter()
        .flat_map(|&l| std::iter::once((l, false)).chain(bf16_levels.contains(&l).then_some((l, true))))
        .collect();
    let (sizes, reps, min) = (sizes(), repetitions(), min_share());
    println!(
        "roofline: {} · {} rayon threads · load {} (start)",
        cpu_name(),
        rayon::current_num_threads(),
        load_average()
    );
    if levels.is_empty() {
        println!("no instruction-set level with an FMA loop here (avx2, avx512): nothing to measure");
        return;
    }
    let mut model = Cstr::from_state_dict(&six_layer_weights(), Isa::detected()).expect("model");
    let inputs: Vec<_> = sizes.iter().map(|&(h, w)| ((h, w), synthetic_pair(h, w, 9))).collect();
    let mut peaks: Vec<Peak> = Vec::new();
    let mut best: Vec<Timing> = Vec::new();
    for rep in 0..reps {
        for &(level, bf16) in &runs {
            let p = match bf16 {
                false => peak::measure(level, 3, 0.25),
                true => peak::measure_bf16(level, 3, 0.25),
            };
            let p = p.expect("a level with a loop");
            match peaks.iter_mut().find(|q| q.level == level && q.bf16 == bf16) {
                Some(q) if q.flops_per_second >= p.flops_per_second => {}
                Some(q) => *q = p,
                None => peaks.push(p),
            }
        }
        for ((h, w), (left, right)) in &inputs {
            for &(level, bf16) in &runs {
                model.set_precision(Precision::F32);
                model.set_isa(Isa::new(level).expect("available level"));
                model.set_precision(if bf16 { Precision::Bf16 } else { Precision::F32 });
                let mut profile = Profile::default();
                std::hint::black_box(model.forward_profiled(&left.data, &right.data, *h, *w, &mut profile));
                let name = if bf16 { format!("{} bf16", level.name()) } else { level.name().to_string() };
                eprintln!("rep {rep}: {h}x{w} {name} {:.2} s", profile.total().as_secs_f64());
                let slot = best.iter_mut().find(|t| t.level == level && t.bf16 == bf16 && (t.h, t.w) == (*h, *w));
                match slot {
                    Some(t) if t.profile.total() <= profile.total() => {}
                    Some(t) => t.profile = profile,
                    None => best.push(Timing { level, bf16, h: *h, w: *w, profile }),
                }
            }
        }
    }
    println!("peaks (best of {reps}×3 runs of {:.2} s):", 0.25);
    for p in &peaks {
        let what = if p.bf16 { " bf16 dot product" } else { "" };
        println!("  {}{what}: {:.0} GFLOP/s ({} threads)", p.level.name(), p.flops_per_second * 1e-9, p.threads);
    }
    let mut below = Vec::new();
    for timing in &best {
        let peak = peaks.iter().find(|p| p.level == timing.level && p.bf16 == timing.bf16).expect("peak of the level");
        let share = print_table(timing, peak);
        if timing.bf16 {
            let same = |t: &&Timing| t.level == timing.level && !t.bf16 && (t.h, t.w) == (timing.h, timing.w);
            if let Some(f32) = best.iter().find(same) {
                let ratio = timing.profile.total().as_secs_f64() / f32.profile.total().as_secs_f64();
                println!("bf16 / f32 total at {} {}x{}: {ratio:.3}", timing.level.name(), timing.h, timing.w);
            }
            // The f32 check is of the f32 peak; the bf16 rows are reported, not checked.
            continue;
        }
        if min.is_some_and(|min| share < min) {
            below.push(format!("{}x{} {} at {share:.1} %", timing.h, timing.w, timing.level.name()));
        }
    }
    println!();
    println!("load {} (end)", load_average());
    if let Some(min) = min {
        if !below.is_empty() {
            println!("below {min} % of the peak: {}", below.join(", "));
            std::process::exit(1);
        }
        println!("every total at or above {min} % of its peak");
    }
}
