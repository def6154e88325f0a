//! Several pairs in flight at once: on a machine with more cores than one forward pass uses
//! well, a batch runs `jobs` pairs side by side, each on its own pool of threads.
//!
//! One [`Model`](crate::Model) serves every job: a forward pass borrows it shared (`&self`),
//! its weights and their packed forms (built once, behind `OnceLock`) are read-only, and the
//! kernels' scratch buffers are per thread (`thread_local!`), so each job's pool has its own
//! scratch and no job shares a buffer with another. The kernels give the same bytes whatever
//! the thread count, so a pair's outputs do not depend on how many jobs run beside it.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

use crate::{Backend, Error, Result, estimate_peak_bytes};

/// Predicted parallel efficiency of one native forward pass at KITTI size (375×1242, f32) on T
/// threads, as the scaling model predicts it: each row is `threads.T.efficiency` from
/// `CSTR_SCALING_JSON=scaling.json cargo bench -p cstr-benches --bench scaling` (the trace for T
/// threads replayed on T workers, against the same trace on one), run on main after the task
/// splits of issue 35, with the large-block cache of `cstr-alloc` and its 1000 ms purge delay, on
/// the 2-core AMD EPYC (Zen 5 class) VM with nothing else running (2026-12-25 16:15 UTC; two
/// earlier runs with a 25 ms delay gave 0.901 and 0.893 at 16, 0.827 and 0.822 at 32, 0.687 and
/// 0.672 at 64). Rerun it and replace the rows when the splits change.
pub const SCALING_CURVE: &[(usize, f64)] =
    &[(1, 1.0), (2, 0.989), (4, 0.972), (8, 0.947), (16, 0.902), (32, 0.841), (64, 0.703)];

/// The least predicted efficiency a pair's thread count may have: past it, the cores do more
/// for the batch as another pair in flight than as more threads on this one. Running every pair
/// on one thread would lose nothing to scaling at all, but holds T times as many pairs in memory
/// and takes T times as long per pair; at 0.8 a batch gives up at most a fifth of that
/// throughput, and fewer pairs at once leave more memory bandwidth to each (which the curve,
/// measured one pair at a time, does not see).
pub const MIN_EFFICIENCY: f64 = 0.8;

/// How a batch uses the machine: `jobs` pairs at once, each on `threads_per_job` threads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JobPlan {
    pub jobs: usize,
    pub threads_per_job: usize,
}

impl JobPlan {
    /// `jobs` pairs on `threads` threads in all: each job gets `threads ÷ jobs` (at least one).
    /// `jobs` is at least 1 and at most `pairs` (a job without a pair would idle its threads).
    pub fn split(threads: usize, jobs: usize, pairs: usize) -> Self {
        let jobs = jobs.clamp(1, pairs.max(1));
        Self { jobs, threads_per_job: (threads / jobs).max(1) }
    }
}

/// Threads per pair: the largest T of [`SCALING_CURVE`], at most `cores`, whose predicted
/// efficiency is at least [`MIN_EFFICIENCY`]; `cores` itself where it is below the curve's
/// next row (the curve is read as a step at its rows).
pub fn threads_per_pair(cores: usize) -> usize {
    SCALING_CURVE
        .iter()
        .filter(|&&(threads, efficiency)| threads <= cores.max(1) && efficiency >= MIN_EFFICIENCY)
        .map(|&(threads, _)| threads)
        .max()
        .unwrap_or(1)
}

/// The default number of pairs in flight on `cores` cores: `cores ÷` [`threads_per_pair`],
/// capped so that that many pairs of `pair_peak_bytes` each (see
/// [`Model::estimate_peak_bytes`](crate::Model::estimate_peak_bytes)) fit in `memory_limit`
/// (no cap where it is `None`). At least 1: one pair over the limit is refused by the model
/// itself, with the reason.
///
/// Each pair's estimate counts the weights again, which the jobs share, so the cap errs on the
/// safe side by about 128 MiB a job.
pub fn default_jobs(cores: usize, memory_limit: Option<u64>, pair_peak_bytes: u64) -> usize {
    let by_cores = (cores / threads_per_pair(cores)).max(1);
    let by_memory = match memory_limit {
        Some(limit) => usize::try_from(limit / pair_peak_bytes.max(1)).unwrap_or(usize::MAX),
        None => usize::MAX,
    };
    by_cores.min(by_memory).max(1)
}

/// The default plan for `pairs` pairs on `threads` threads: [`default_jobs`] for the native
/// engine, whose scaling [`SCALING_CURVE`] describes and whose peak memory at the largest pair
/// (`largest`, height × width) [`estimate_peak_bytes`] gives; one job on the burn engine, which
/// the curve does not describe.
pub fn default_plan(
    backend: Backend,
    threads: usize,
    memory_limit: Option<u64>,
    largest: (usize, usize),
    pairs: usize,
) -> JobPlan {
    let jobs = match backend {
        Backend::Native => default_jobs(threads, memory_limit, estimate_peak_bytes(largest.0, largest.1)),
        _ => 1,
    };
    JobPlan::split(threads, jobs, pairs)
}

/// Runs `work` on every item, `plan.jobs` at a time, and hands each result to `done` on the
/// calling thread as it comes (with the item's index; in the order the items finish, which with
/// one job is their order). `done` returning `Break` hands out no further item; those running
/// finish first, and `done` sees their results too.
///
/// With one job, `work` runs on the calling thread and its parallel loops on the process-wide
/// pool, as a single pair does. With more, each job has a pool of `plan.threads_per_job`
/// threads of its own, and `work` runs inside it, so every parallel loop of that item runs
/// there. An error where the threads cannot be started.
pub fn run_in_flight<T, R>(
    items: &[T],
    plan: JobPlan,
    work: impl Fn(&T) -> R + Sync,
    mut done: impl FnMut(usize, R) -> ControlFlow<()>,
) -> Result<()>
where
    T: Sync,
    R: Send,
{
    if plan.jobs <= 1 {
        for (index, item) in items.iter().enumerate() {
            if done(index, work(item)).is_break() {
                break;
            }
        }
        return Ok(());
    }
    let pools = (0..plan.jobs.min(items.len()))
        .map(|job| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(plan.threads_per_job)
                .thread_name(move |thread| format!("cstr-job{job}-{thread}"))
                .build()
                .map_err(|e| Error::InvalidInput(format!("cannot start the threads of job {job}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let next = AtomicUsize::new(0);
    let (sender, results) = mpsc::channel();
    std::thread::scope(|scope| {
        let mut replies = Vec::with_capacity(pools.len());
        for (job, pool) in pools.iter().enumerate() {
            let (sender, next, work) = (sender.clone(), &next, &work);
            // A job takes its next item only once `done` has seen its last result and not said
            // stop, so that after a `Break` no job starts another item.
            let (reply, go_on) = mpsc::channel::<bool>();
            replies.push(reply);
            scope.spawn(move || {
                pool.install(move || {
                    loop {
                        let index = next.fetch_add(1, Ordering::Relaxed);
                        let Some(item) = items.get(index) else { break };
                        if sender.send((job, index, work(item))).is_err() || !go_on.recv().unwrap_or(false) {
                            break;
                        }
                    }
                })
            });
        }
        drop(sender); // `results` ends when every job's sender is gone
        let mut stopped = false;
        for (job, index, result) in results {
            stopped |= done(index, result).is_break();
            // A job that has gone (no item left) no longer listens.
            let _ = replies[job].send(!stopped);
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIB: u64 = 1 << 20;

    #[test]
    fn the_curve_starts_at_one_thread_and_falls() {
        assert_eq!(SCALING_CURVE[0], (1, 1.0));
        for pair in SCALING_CURVE.windows(2) {
            assert!(pair[0].0 < pair[1].0 && pair[0].1 >= pair[1].1, "{pair:?}");
        }
    }

    #[test]
    fn threads_per_pair_is_the_largest_efficient_row() {
        assert_eq!(threads_per_pair(1), 1);
        assert_eq!(threads_per_pair(2), 2);
        assert_eq!(threads_per_pair(3), 2, "between rows: the row below");
        assert_eq!(threads_per_pair(15), 8, "between rows: the row below");
        assert_eq!(threads_per_pair(16), 16);
        assert_eq!(threads_per_pair(31), 16, "between rows: the row below");
        assert_eq!(threads_per_pair(32), 32);
        assert_eq!(threads_per_pair(64), 32, "at 64 the curve is under {MIN_EFFICIENCY}");
        assert_eq!(threads_per_pair(0), 1);
    }

    #[test]
    fn two_cores_run_one_pair_and_many_cores_several() {
        let kitti = crate::estimate_peak_bytes(375, 1242);
        assert_eq!(default_jobs(2, Some(16 << 30), kitti), 1);
        assert_eq!(default_jobs(8, Some(16 << 30), kitti), 1);
        assert_eq!(default_jobs(16, Some(16 << 30), kitti), 1);
        assert_eq!(default_jobs(15, Some(16 << 30), kitti), 1);
        assert_eq!(default_jobs(32, Some(16 << 30), kitti), 1);
        assert_eq!(default_jobs(64, Some(200 << 30), kitti), 2);
        assert_eq!(default_jobs(128, None, kitti), 4);
        assert_eq!(default_jobs(100, None, kitti), 3, "100 cores: 3 jobs of 32 threads, 4 cores left");
    }

    #[test]
    fn tight_memory_holds_fewer_pairs() {
        assert_eq!(default_jobs(128, Some(1000 * MIB), 300 * MIB), 3);
        assert_eq!(default_jobs(64, Some(100 * MIB), 300 * MIB), 1, "one pair even over the limit");
    }

    #[test]
    fn the_default_plan_splits_the_threads_on_the_native_engine_only() {
        let kitti = (375, 1242);
        let native = default_plan(Backend::Native, 64, None, kitti, 1000);
        assert_eq!(native, JobPlan { jobs: 2, threads_per_job: 32 });
        assert_eq!(default_plan(Backend::Native, 64, None, kitti, 2), JobPlan { jobs: 2, threads_per_job: 32 });
        let tight = default_plan(Backend::Native, 64, Some(300 * MIB), kitti, 1000);
        assert_eq!(
            tight,
            JobPlan { jobs: 1, threads_per_job: 64 },
            "one KITTI pair's estimate fits in 300 MiB, two do not"
        );
        assert_eq!(default_plan(Backend::Flex, 64, None, kitti, 1000), JobPlan { jobs: 1, threads_per_job: 64 });
    }

    #[test]
    fn a_split_gives_each_job_its_share_of_the_threads() {
        assert_eq!(JobPlan::split(64, 4, 100), JobPlan { jobs: 4, threads_per_job: 16 });
        assert_eq!(JobPlan::split(2, 3, 100), JobPlan { jobs: 3, threads_per_job: 1 });
        assert_eq!(JobPlan::split(8, 4, 2), JobPlan { jobs: 2, threads_per_job: 4 }, "no more jobs than pairs");
        assert_eq!(JobPlan::split(8, 0, 0), JobPlan { jobs: 1, threads_per_job: 8 });
    }

    /// Every item is run once, on a pool of the plan's size, and `done` sees each result once.
    fn run_all(plan: JobPlan, items: &[u64]) -> Vec<(usize, u64, usize)> {
        let mut seen = Vec::new();
        let work = |x: &u64| (x * x, rayon::current_num_threads());
        run_in_flight(items, plan, work, |index, (square, threads)| {
            seen.push((index, square, threads));
            ControlFlow::Continue(())
        })
        .unwrap();
        seen.sort();
        seen
    }

    #[test]
    fn every_item_runs_once_on_its_jobs_pool() {
        let items: Vec<u64> = (0..20).collect();
        let got = run_all(JobPlan { jobs: 3, threads_per_job: 2 }, &items);
        let want: Vec<_> = items.iter().map(|&x| (x as usize, x * x, 2)).collect();
        assert_eq!(got, want);
        let alone = run_all(JobPlan { jobs: 1, threads_per_job: 1 }, &items);
        assert!(alone.iter().all(|&(_, _, threads)| threads == rayon::current_num_threads()), "the process pool");
    }

    #[test]
    fn break_hands_out_no_further_item() {
        let items: Vec<u64> = (0..1000).collect();
        for jobs in [1, 3] {
            let mut seen = 0;
            run_in_flight(
                &items,
                JobPlan { jobs, threads_per_job: 1 },
                |x| *x,
                |_, _| {
                    seen += 1;
                    ControlFlow::Break(())
                },
            )
            .unwrap();
            // The jobs already running finish their item: at most one more per other job.
            assert!((1..=jobs).contains(&seen), "{jobs} jobs: {seen} results after a Break at the first");
        }
    }
}
