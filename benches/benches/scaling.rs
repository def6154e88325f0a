//! The scaling model of the native forward pass (issue 35): how a KITTI frame (375×1242, f32,
//! six layers) would run on T = 1…64 threads, from a one-thread task trace.
//!
//! `cargo bench -p cstr-benches --bench scaling`. For each T, one forward pass runs on a
//! one-thread pool with every parallel loop's tasks timed, the loops split as they are on T
//! threads (`Cstr::forward_traced`); the trace is replayed onto T workers
//! (`cstr_kernels::par::replay`: each loop's tasks in order onto the worker free earliest,
//! loops separated by barriers, the serial gaps added). It prints per stage and in total the
//! predicted time and efficiency (the predicted 1-thread time ÷ (T × the predicted T-thread
//! time), both replays of the one trace, so that a finer split's extra work shows in the
//! `work` row rather than hiding in the efficiency), then checks itself: the real 1- and 2-thread forward passes of the same build, in
//! the same run, against the model's T = 1 and 2 (the model is trusted within 10 %). Each T's
//! trace is the median, task by task, of `CSTR_SCALING_TRACES` (default 3) traced runs, after
//! one untraced pass that fills the model's cache of position encodings (a run's first frame
//! also builds them: not in the model) and one traced run per split that is left out (it grows
//! that split's scratch buffers); the traces and the real runs alternate, round by round. Then
//! what the model leaves out, measured: a traced run on a real 2-thread pool, each stage's wall
//! time and how much its work stretched against the one-thread trace (memory bandwidth and
//! caches the two cores share). `CSTR_SCALING_GAPS=n` lists the `n` longest serial gaps at the
//! largest T with the loops around them. `CSTR_SCALING_JSON=path` writes
//! `{"threads": {"1": {"predicted_s", "efficiency"}, …}, "measured_s": {"1", "2"}}`.
//!
//! Inputs: the first 375×1242 KITTI 2015 training pair under `../shared/data/KITTI_2015` when
//! it is there, else a synthetic pair of that size; weights: `../shared/golden/syn-128x256-L6`
//! when there, else the committed fixture's layers repeated to six (the time does not depend
//! on the values). Memory bandwidth, caches shared between cores and SMT are outside the
//! model (docs/performance.md).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use cstr_benches::{six_layer_weights, synthetic_pair};
use cstr_core::model::{Cstr, Profile, Stage, StageSteps};
use cstr_core::{Isa, NormalizedImage, StateDict, load_image};
use cstr_kernels::par::replay::{Step, makespan, median_of, replay};

const THREADS: [usize; 7] = [1, 2, 4, 8, 16, 32, 64];
const KITTI: (usize, usize) = (375, 1242);
/// How far the 2-thread prediction may be from the measurement for the model to be trusted.
const TRUSTED_ERROR: f64 = 0.10;

fn shared() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared")
}

fn weights() -> (StateDict, String) {
    let golden = shared().join("golden/syn-128x256-L6/weights.safetensors");
    match StateDict::from_safetensors_file(&golden) {
        Ok(dict) => (dict, "golden syn-128x256-L6".into()),
        Err(_) => (six_layer_weights(), "the fixture's layers repeated to six".into()),
    }
}

/// The first KITTI 2015 training pair of 375×1242, else a synthetic one.
fn inputs() -> ((NormalizedImage, NormalizedImage), String) {
    let dir = shared().join("data/KITTI_2015/training");
    let mut names: Vec<PathBuf> =
        std::fs::read_dir(dir.join("image_2")).map(|d| d.flatten().map(|e| e.path()).collect()).unwrap_or_default();
    names.sort();
    for left in names.iter().filter(|p| p.to_string_lossy().ends_with("_10.png")) {
        let right = dir.join("image_3").join(left.file_name().expect("a file"));
        if let (Ok(l), Ok(r)) = (load_image(left), load_image(&right))
            && (l.height, l.width) == KITTI
            && (r.height, r.width) == KITTI
        {
            return ((l, r), format!("KITTI 2015 {}", left.file_name().expect("a file").to_string_lossy()));
        }
    }
    (synthetic_pair(KITTI.0, KITTI.1, 9), "synthetic pair".into())
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("a thread pool")
}

fn env_count(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default).max(1)
}

/// One one-thread trace of the forward pass split for `threads`.
fn trace_once(model: &Cstr, pair: &(NormalizedImage, NormalizedImage), threads: usize) -> StageSteps {
    let (left, right) = pair;
    let mut profile = Profile::default();
    pool(1).install(|| model.forward_traced(&left.data, &right.data, left.height, left.width, threads, &mut profile)).1
}

/// Several traces of one split as one, each step at its median time over them.
fn median_trace(runs: &[StageSteps]) -> StageSteps {
    let stages = runs[0].iter().map(|(stage, _)| *stage);
    stages
        .enumerate()
        .map(|(i, stage)| {
            let steps: Vec<Vec<Step>> = runs.iter().map(|run| run[i].1.clone()).collect();
            assert!(runs.iter().all(|run| run[i].0 == stage), "the same stages in every run");
            let median = median_of(&steps).unwrap_or_else(|| panic!("{}", first_difference(stage, &steps)));
            (stage, median)
        })
        .collect()
}

/// Where runs of one split differ in shape (which a split that follows only the thread count
/// and the input size never does): the stage, the step, and each run's form of it.
fn first_difference(stage: Stage, runs: &[Vec<Step>]) -> String {
    let shape = |step: Option<&Step>| match step {
        None => "nothing".to_string(),
        Some(Step::Serial(_)) => "a serial gap".to_string(),
        Some(Step::Region { name, tasks, .. }) => format!("{name} with {} tasks", tasks.len()),
    };
    let steps = runs.iter().map(Vec::len).max().unwrap_or(0);
    for i in 0..steps {
        let forms: Vec<String> = runs.iter().map(|run| shape(run.get(i))).collect();
        if forms.iter().any(|f| *f != forms[0]) {
            return format!("{}: runs differ at step {i}: {}", stage.name(), forms.join(" / "));
        }
    }
    format!("{}: runs differ", stage.name())
}

/// The tasks' and serial steps' time, without the loops' own overheads (which a trace taken on
/// several threads cannot separate from waiting).
fn busy(steps: &[Step]) -> f64 {
    steps
        .iter()
        .map(|step| match step {
            Step::Serial(t) => *t,
            Step::Region { tasks, .. } => tasks.iter().sum(),
        })
        .sum()
}

/// What the model leaves out, measured: the forward pass traced on a real `threads`-thread
/// pool, per stage its wall time and how much longer its tasks and serial steps took than in
/// the one-thread trace of the same split (`alone`). A stage whose work stretches is waiting
/// on something the cores share (memory bandwidth, the last-level cache), which a task model
/// cannot see; the model corrected by these stretches says how much of the check's error
/// they explain.
fn print_contention(model: &Cstr, pair: &(NormalizedImage, NormalizedImage), threads: usize, alone: &StageSteps) {
    let (left, right) = pair;
    let (h, w) = (left.height, left.width);
    let mut profile = Profile::default();
    let together =
        pool(threads).install(|| model.forward_traced(&left.data, &right.data, h, w, threads, &mut profile)).1;
    println!();
    println!(
        "contention at T={threads}, measured (a traced run on a {threads}-thread pool against the one-thread trace):"
    );
    println!("| stage | predicted ms | measured ms | work stretch | predicted × stretch ms |");
    println!("|---|---:|---:|---:|---:|");
    let (mut predicted, mut measured, mut corrected) = (0.0, 0.0, 0.0);
    for ((stage, steps), (other, shared)) in alone.iter().zip(&together) {
        assert_eq!(stage, other, "the same stages in both runs");
        let stretch = busy(shared) / busy(steps).max(1e-12);
        let (p, m) = (replay(steps, threads), profile.time(*stage).as_secs_f64());
        println!("| {} | {:.0} | {:.0} | {stretch:.2} | {:.0} |", stage.name(), p * 1e3, m * 1e3, p * stretch * 1e3);
        (predicted, measured, corrected) = (predicted + p, measured + m, corrected + p * stretch);
    }
    println!(
        "| **total** | {:.0} | {:.0} | {:.2} | {:.0} |",
        predicted * 1e3,
        measured * 1e3,
        corrected / predicted.max(1e-12),
        corrected * 1e3
    );
}

/// The steps that cost the most at `threads` workers beyond a perfect share of the work:
/// `threads × time − work` per stage and loop name (the serial steps as one per stage).
fn print_losses(stages: &StageSteps, threads: usize) {
    let mut losses: BTreeMap<(String, &str), (f64, usize, usize)> = BTreeMap::new();
    for (stage, steps) in stages {
        for step in steps {
            let (name, loss, tasks) = match step {
                Step::Serial(t) => ("(serial)", (threads - 1) as f64 * t, 0),
                Step::Region { name, tasks, overhead } => {
                    let work: f64 = tasks.iter().sum();
                    (*name, threads as f64 * (makespan(tasks, threads) + overhead) - work - overhead, tasks.len())
                }
            };
            let entry = losses.entry((stage.name(), name)).or_default();
            entry.0 += loss;
            entry.1 += 1;
            entry.2 = entry.2.max(tasks);
        }
    }
    let mut sorted: Vec<_> = losses.into_iter().collect();
    sorted.sort_by(|a, b| b.1.0.total_cmp(&a.1.0));
    println!();
    println!("largest losses at T={threads} (thread-seconds beyond the work; loops, most tasks in one):");
    for ((stage, name), (loss, count, tasks)) in sorted.iter().take(15) {
        println!("  {loss:7.3}  {stage} · {name} ({count}×, ≤{tasks} tasks)");
    }
}

/// With `CSTR_SCALING_GAPS=n`: the `n` longest serial gaps of the trace, each with its stage and
/// the loops either side of it (what to look at to take serial work off the calling thread).
fn print_gaps(stages: &StageSteps, count: usize) {
    let mut gaps = Vec::new();
    println!();
    println!("serial time per stage (ms, gaps):");
    for (stage, steps) in stages {
        let serial: Vec<f64> =
            steps.iter().filter_map(|s| if let Step::Serial(t) = s { Some(*t) } else { None }).collect();
        println!("  {:7.3}  {} ({} gaps)", serial.iter().sum::<f64>() * 1e3, stage.name(), serial.len());
    }
    for (stage, steps) in stages {
        let name = |i: Option<usize>| match i.and_then(|i| steps.get(i)) {
            Some(Step::Region { name, .. }) => *name,
            _ => "-",
        };
        for (i, step) in steps.iter().enumerate() {
            if let Step::Serial(t) = step {
                gaps.push((*t, format!("{} #{i}", stage.name()), name(i.checked_sub(1)), name(Some(i + 1))));
            }
        }
    }
    gaps.sort_by(|a, b| b.0.total_cmp(&a.0));
    println!();
    println!("longest serial gaps (ms, stage, after loop → before loop):");
    for (t, stage, before, after) in gaps.iter().take(count) {
        println!("  {:7.3}  {stage}: {before} → {after}", t * 1e3);
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn cpu_name() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let name = info.lines().find_map(|l| l.strip_prefix("model name").and_then(|r| r.split_once(':')));
    name.map_or_else(|| "unknown CPU".into(), |(_, n)| n.trim().to_string())
}

/// The model's prediction at one thread count: total and per stage, in seconds.
struct Prediction {
    total: f64,
    stages: Vec<(String, f64)>,
    tasks: usize,
    regions: usize,
}

fn predict(stages: &StageSteps, threads: usize) -> Prediction {
    let per_stage: Vec<(String, f64)> = stages.iter().map(|(s, steps)| (s.name(), replay(steps, threads))).collect();
    let regions = stages.iter().flat_map(|(_, s)| s).filter(|s| matches!(s, Step::Region { .. }));
    let tasks = regions.clone().map(|s| if let Step::Region { tasks, .. } = s { tasks.len() } else { 0 }).sum();
    Prediction { total: per_stage.iter().map(|(_, t)| t).sum(), stages: per_stage, tasks, regions: regions.count() }
}

fn json(predictions: &BTreeMap<usize, (f64, f64)>, measured: &[(usize, f64)]) -> String {
    let threads: Vec<String> = predictions
        .iter()
        .map(|(t, (s, e))| format!("\"{t}\": {{\"predicted_s\": {s:.6}, \"efficiency\": {e:.6}}}"))
        .collect();
    let measured: Vec<String> = measured.iter().map(|(t, s)| format!("\"{t}\": {s:.6}")).collect();
    format!("{{\"threads\": {{{}}}, \"measured_s\": {{{}}}}}\n", threads.join(", "), measured.join(", "))
}

fn main() {
    if !std::env::args().any(|a| a == "--bench") {
        println!("scaling: nothing measured (run it with `cargo bench`, which passes --bench)");
        return;
    }
    // The allocator as `cstr-cli` sets it up for the native engine (no huge pages, a short purge
    // delay), so that the measured runs are the program users run.
    cstr_alloc::tune_for_native(cstr_alloc::Scope::Process);
    let (dict, weights_name) = weights();
    let isa = Isa::from_env().expect("CSTR_ISA names a level this CPU has");
    let model = Cstr::from_state_dict(&dict, isa).expect("model");
    let ((left, right), input_name) = inputs();
    let (h, w) = (left.height, left.width);
    println!(
        "scaling: {} · {h}x{w} {input_name} · weights: {weights_name} · {}",
        cpu_name(),
        model.isa().level().name()
    );

    let traces = env_count("CSTR_SCALING_TRACES", 3);
    // One pass first, so that every traced one finds the position encodings of this size in
    // the model's cache, as every frame but a run's first does (the same loops in each trace).
    std::hint::black_box(model.forward(&left.data, &right.data, h, w, None));
    let pair = (left, right);
    // The first run of each split grows the scratch buffers that split needs (their zero-fills
    // are loops of their own), which every later frame finds grown: it is left out.
    for &t in &THREADS {
        std::hint::black_box(trace_once(&model, &pair, t));
    }
    // Rounds of one trace per split and one real run at 1 and 2 threads each (inside their
    // pools), so that a spell of a neighbour's load on a shared machine falls on every split
    // and on the check alike rather than on one of them.
    let pools = [(1, pool(1)), (2, pool(2))];
    let (mut runs, mut times): (BTreeMap<usize, Vec<StageSteps>>, BTreeMap<usize, Vec<f64>>) = Default::default();
    for _ in 0..traces {
        for &t in &THREADS {
            runs.entry(t).or_default().push(trace_once(&model, &pair, t));
        }
        for (t, pool) in &pools {
            let start = Instant::now();
            std::hint::black_box(pool.install(|| model.forward(&pair.0.data, &pair.1.data, h, w, None)));
            times.entry(*t).or_default().push(start.elapsed().as_secs_f64());
        }
    }
    let (mut predictions, mut traced) = (Vec::new(), Vec::new());
    for &t in &THREADS {
        let stages = median_trace(&runs[&t]);
        // The trace for T threads, replayed on T workers and, for the efficiency, on one.
        let (p, serial) = (predict(&stages, t), predict(&stages, 1));
        eprintln!(
            "traced for {t} threads: {:.2} s on one thread, {} tasks in {} loops",
            serial.total, p.tasks, p.regions
        );
        if t == THREADS[THREADS.len() - 1] {
            print_losses(&stages, t);
            if let Ok(count) = std::env::var("CSTR_SCALING_GAPS").map(|v| v.parse().unwrap_or(20)) {
                print_gaps(&stages, count);
            }
        }
        predictions.push((t, p, serial));
        traced.push(stages);
    }
    let (left, right) = pair;
    let base = predictions[0].2.total;
    println!();
    println!("| stage | {} |", THREADS.map(|t| format!("T={t} ms (eff.)")).join(" | "));
    println!("|---|{}", "---:|".repeat(THREADS.len()));
    for (i, (name, _)) in predictions[0].2.stages.iter().enumerate() {
        let cells: Vec<String> = predictions
            .iter()
            .map(|(t, p, serial)| {
                let time = p.stages[i].1;
                format!("{:.0} ({:.0} %)", time * 1e3, 100.0 * serial.stages[i].1 / (*t as f64 * time.max(1e-12)))
            })
            .collect();
        println!("| {name} | {} |", cells.join(" | "));
    }
    let mut summary = BTreeMap::new();
    let totals: Vec<String> = predictions
        .iter()
        .map(|(t, p, serial)| {
            let efficiency = serial.total / (*t as f64 * p.total);
            summary.insert(*t, (p.total, efficiency));
            format!("{:.0} ({:.1} %)", p.total * 1e3, 100.0 * efficiency)
        })
        .collect();
    println!("| **total** | {} |", totals.join(" | "));
    let work: Vec<String> = predictions.iter().map(|(_, _, serial)| format!("{:.3}", serial.total / base)).collect();
    println!("| work vs T=1's split | {} |", work.join(" | "));

    // The check: the real runs of this build against the model's T = 1 and 2.
    let measured: Vec<(usize, f64)> = times.into_iter().map(|(t, v)| (t, median(v))).collect();
    println!();
    for &(t, real) in &measured {
        let predicted = summary[&t].0;
        let error = predicted / real - 1.0;
        let verdict = if error.abs() <= TRUSTED_ERROR { "within" } else { "NOT within" };
        println!(
            "T={t}: measured {real:.3} s (median of {}), predicted {predicted:.3} s: error {:+.1} % ({verdict} {:.0} %)",
            traces,
            100.0 * error,
            100.0 * TRUSTED_ERROR
        );
    }
    let two = THREADS.iter().position(|&t| t == 2).expect("T=2 is modelled");
    print_contention(&model, &(left, right), 2, &traced[two]);
    if let Ok(path) = std::env::var("CSTR_SCALING_JSON") {
        std::fs::write(&path, json(&summary, &measured)).unwrap_or_else(|e| panic!("writing {path}: {e}"));
        println!("wrote {path}");
    }
}
