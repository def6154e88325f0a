//! The scaling model: a one-thread [`TaskTrace`](super::TaskTrace) replayed onto `T` workers.
//!
//! A run is a sequence of [`Step`]s: serial work (the calling thread between loops, and each
//! loop's own overhead outside its tasks) and parallel regions. A region is scheduled greedily,
//! its tasks in their recorded order each onto the worker free earliest, and ends at a barrier
//! when its last task does; serial steps add up. The model knows nothing of memory bandwidth,
//! caches shared between workers, or rayon's own splitting: it is the bound the task
//! partition alone sets.

use std::time::Instant;

use super::TaskTrace;

/// One step of a run, in seconds.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    Serial(f64),
    /// A parallel loop: its name, its tasks' times, and its time outside them (run serially).
    Region {
        name: &'static str,
        tasks: Vec<f64>,
        overhead: f64,
    },
}

/// The time of one region's tasks on `workers` workers, greedy list scheduling in order.
pub fn makespan(tasks: &[f64], workers: usize) -> f64 {
    let mut free = vec![0f64; workers.max(1)];
    for &t in tasks {
        let earliest = free.iter_mut().min_by(|a, b| a.total_cmp(b)).expect("one worker at least");
        *earliest += t;
    }
    free.into_iter().fold(0.0, f64::max)
}

/// The predicted time of `steps` on `workers` workers.
pub fn replay(steps: &[Step], workers: usize) -> f64 {
    steps
        .iter()
        .map(|step| match step {
            Step::Serial(t) => *t,
            Step::Region { tasks, overhead, .. } => makespan(tasks, workers) + overhead,
        })
        .sum()
}

/// Predicted 1-worker time ÷ (`workers` × predicted time on `workers`).
pub fn efficiency(steps: &[Step], workers: usize) -> f64 {
    let parallel = replay(steps, workers);
    if parallel <= 0.0 { 1.0 } else { replay(steps, 1) / (workers as f64 * parallel) }
}

/// The steps of `trace` that fall in `from..to` (a stage of the run): the serial gaps between
/// its regions (and up to `from`, `to`), and the regions that start inside it.
pub fn steps_between(trace: &TaskTrace, from: Instant, to: Instant) -> Vec<Step> {
    let mut steps = Vec::new();
    let mut cursor = from;
    for region in trace.regions.iter().filter(|r| r.start >= from && r.start < to) {
        steps.push(Step::Serial(seconds(cursor, region.start)));
        let tasks: Vec<f64> = region.tasks.iter().map(|&(a, b)| seconds(a, b)).collect();
        let overhead = (seconds(region.start, region.end) - tasks.iter().sum::<f64>()).max(0.0);
        steps.push(Step::Region { name: region.name, tasks, overhead });
        cursor = region.end;
    }
    steps.push(Step::Serial(seconds(cursor, to)));
    steps
}

/// The same run traced several times, each step at its median time over the runs (the
/// middle one of an odd count, the upper middle of an even one), or `None` where the runs
/// differ in shape. The median rather than the least: the least of each task over a few runs
/// is biased low by every task's own noise, and the model then promises less time than any
/// one run takes.
pub fn median_of(runs: &[Vec<Step>]) -> Option<Vec<Step>> {
    let first = runs.first()?;
    if runs.iter().any(|r| r.len() != first.len()) {
        return None;
    }
    let middle = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    (0..first.len())
        .map(|i| match &first[i] {
            Step::Serial(_) => {
                let times: Option<Vec<f64>> =
                    runs.iter().map(|r| if let Step::Serial(t) = r[i] { Some(t) } else { None }).collect();
                Some(Step::Serial(middle(times?)))
            }
            Step::Region { name, tasks, .. } => {
                let mut overheads = Vec::with_capacity(runs.len());
                let mut columns = vec![Vec::with_capacity(runs.len()); tasks.len()];
                for run in runs {
                    let Step::Region { name: other, tasks: times, overhead } = &run[i] else { return None };
                    if other != name || times.len() != tasks.len() {
                        return None;
                    }
                    overheads.push(*overhead);
                    columns.iter_mut().zip(times).for_each(|(column, &t)| column.push(t));
                }
                Some(Step::Region {
                    name,
                    tasks: columns.into_iter().map(middle).collect(),
                    overhead: middle(overheads),
                })
            }
        })
        .collect()
}

/// The work in `steps`: every serial step and every task, as one worker would run them.
pub fn work(steps: &[Step]) -> f64 {
    replay(steps, 1)
}

fn seconds(from: Instant, to: Instant) -> f64 {
    to.saturating_duration_since(from).as_secs_f64()
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::super::Region;
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn greedy_list_scheduling_puts_each_task_on_the_earliest_free_worker() {
        // Two workers: 3 → w0, 3 → w1, 2 → w0 (3 + 2), 2 → w1 (3 + 2), 4 → w0: 9.
        assert!(close(makespan(&[3.0, 3.0, 2.0, 2.0, 4.0], 2), 9.0));
        // In order, not longest first: one long task last leaves the others idle.
        assert!(close(makespan(&[1.0, 1.0, 1.0, 1.0, 8.0], 4), 9.0));
        assert!(close(makespan(&[8.0, 1.0, 1.0, 1.0, 1.0], 4), 8.0));
        assert!(close(makespan(&[2.0; 6], 1), 12.0));
        assert!(close(makespan(&[2.0; 6], 64), 2.0));
        assert!(close(makespan(&[], 8), 0.0));
    }

    #[test]
    fn serial_steps_add_and_regions_end_at_barriers() {
        let steps = [
            Step::Serial(1.0),
            Step::Region { name: "a", tasks: vec![2.0; 4], overhead: 0.5 },
            Step::Serial(0.5),
            Step::Region { name: "b", tasks: vec![1.0, 3.0], overhead: 0.0 },
        ];
        assert!(close(replay(&steps, 1), 1.0 + 8.5 + 0.5 + 4.0));
        // Two workers: 1 + (4 + 0.5) + 0.5 + 3, the second region waiting for the first.
        assert!(close(replay(&steps, 2), 9.0));
        assert!(close(replay(&steps, 4), 1.0 + 2.5 + 0.5 + 3.0));
        assert!(close(efficiency(&steps, 2), 14.0 / 18.0));
        assert!(close(efficiency(&steps, 1), 1.0));
        let perfect = [Step::Region { name: "p", tasks: vec![1.0; 64], overhead: 0.0 }];
        assert!(close(efficiency(&perfect, 16), 1.0));
        assert!(close(efficiency(&perfect, 64), 1.0));
        assert!(close(efficiency(&perfect, 48), 64.0 / (48.0 * 2.0)));
    }

    #[test]
    fn a_trace_splits_into_gaps_regions_and_their_overheads() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let region = |name, start, end, tasks: &[(u64, u64)]| Region {
            name,
            start: at(start),
            end: at(end),
            tasks: tasks.iter().map(|&(a, b)| (at(a), at(b))).collect(),
        };
        let trace = TaskTrace {
            start: at(0),
            end: at(100),
            regions: vec![region("a", 10, 30, &[(11, 20), (20, 29)]), region("b", 50, 60, &[(50, 60)])],
        };
        let steps = steps_between(&trace, at(0), at(40));
        assert_eq!(steps.len(), 3);
        assert!(matches!(steps[0], Step::Serial(t) if close(t, 0.010)));
        let Step::Region { name, tasks, overhead } = &steps[1] else { panic!("a region") };
        assert_eq!(*name, "a");
        assert!(close(tasks[0], 0.009) && close(tasks[1], 0.009) && close(*overhead, 0.002));
        assert!(matches!(steps[2], Step::Serial(t) if close(t, 0.010)));
        // The whole run replayed on one worker is its recorded span.
        let all = steps_between(&trace, trace.start, trace.end);
        assert!(close(replay(&all, 1), 0.100));
        assert!(close(replay(&all, 2), 0.100 - 0.009));
    }

    #[test]
    fn the_median_of_several_traces_keeps_each_steps_middle_time() {
        let run = |serial: f64, a: f64, b: f64, overhead: f64| {
            vec![Step::Serial(serial), Step::Region { name: "r", tasks: vec![a, b], overhead }]
        };
        let runs = [run(1.0, 2.0, 5.0, 0.3), run(0.5, 3.0, 4.0, 0.1), run(0.7, 9.0, 6.0, 0.2)];
        let median = median_of(&runs).expect("the same shape");
        assert_eq!(median, run(0.7, 3.0, 5.0, 0.2));
        // Each task's median, not the run with the median total: 3 and 5 come from two runs.
        assert!(close(work(&median), 0.7 + 3.0 + 5.0 + 0.2));
        assert_eq!(median_of(&runs[..1]).expect("one run"), runs[0]);
        assert_eq!(median_of(&[runs[0].clone(), runs[1][..1].to_vec()]), None);
        let other = vec![Step::Serial(0.5), Step::Region { name: "s", tasks: vec![3.0, 4.0], overhead: 0.1 }];
        assert_eq!(median_of(&[runs[0].clone(), other]), None);
        let fewer = vec![Step::Serial(0.5), Step::Region { name: "r", tasks: vec![3.0], overhead: 0.1 }];
        assert_eq!(median_of(&[runs[0].clone(), fewer]), None);
        assert_eq!(median_of(&[]), None);
    }
}
