//! The one way the kernels and the model run a parallel loop, so that a scaling trace can
//! time every task of every loop without a timer at each site.
//!
//! Every parallel loop goes through [`for_each`], [`for_each_init`] or [`map_collect`], naming
//! its region. Normally these are the rayon calls themselves plus one thread-local flag read per
//! loop: no clock is read. Inside [`record`] (on one thread, in a one-thread pool) each task's
//! start and end and each loop's start and end are kept, and [`threads`] answers the thread
//! count the trace is for, so that the loops split their work as they would on that many
//! threads. [`replay`] then schedules such a trace onto any number of workers.

pub mod replay;

use std::cell::{Cell, RefCell};
use std::time::Instant;

use rayon::iter::{FromParallelIterator, ParallelIterator};

/// One parallel loop of a recorded run: its name, its span on the recording thread and its
/// tasks' spans, in the order they ran.
#[derive(Debug, Clone)]
pub struct Region {
    pub name: &'static str,
    pub start: Instant,
    pub end: Instant,
    pub tasks: Vec<(Instant, Instant)>,
}

/// The parallel loops of a run recorded by [`record`], in running order, and the run's span.
#[derive(Debug, Clone)]
pub struct TaskTrace {
    pub start: Instant,
    pub end: Instant,
    pub regions: Vec<Region>,
}

struct Recorder {
    threads: usize,
    regions: Vec<Region>,
}

thread_local! {
    static RECORDER: RefCell<Option<Recorder>> = const { RefCell::new(None) };
    /// Set while a recorded task runs: a loop inside a task runs inline, as part of it.
    static IN_TASK: Cell<bool> = const { Cell::new(false) };
}

/// Runs `body` on this thread with every parallel loop timed, splitting the work as for
/// `threads` threads. Meant for a one-thread pool (`pool.install(|| record(..))`): tasks that
/// run on other threads are not seen.
pub fn record<R>(threads: usize, body: impl FnOnce() -> R) -> (R, TaskTrace) {
    let start = Instant::now();
    let previous = RECORDER.replace(Some(Recorder { threads: threads.max(1), regions: Vec::new() }));
    let result = body();
    let recorder = RECORDER.replace(previous).expect("the recorder set above");
    (result, TaskTrace { start, end: Instant::now(), regions: recorder.regions })
}

/// The thread count the loops size their tasks for: the pool's, or the one a [`record`]ing
/// is for.
pub fn threads() -> usize {
    RECORDER.with_borrow(|r| r.as_ref().map(|r| r.threads)).unwrap_or_else(rayon::current_num_threads).max(1)
}

/// Whether this loop is to be recorded (a recording is on and this is not inside a task).
fn recording() -> bool {
    !IN_TASK.get() && RECORDER.with_borrow(Option::is_some)
}

/// The recorded form of a loop: `run` gets a timer to wrap each task in.
fn recorded<R>(name: &'static str, run: impl FnOnce(&(dyn Fn(&mut dyn FnMut()) + Sync)) -> R) -> R {
    let start = Instant::now();
    let tasks = std::sync::Mutex::new(Vec::new());
    let time_task = |task: &mut dyn FnMut()| {
        IN_TASK.set(true);
        let t0 = Instant::now();
        task();
        let t1 = Instant::now();
        IN_TASK.set(false);
        tasks.lock().expect("task list").push((t0, t1));
    };
    let result = run(&time_task);
    let region = Region { name, start, end: Instant::now(), tasks: tasks.into_inner().expect("task list") };
    RECORDER.with_borrow_mut(|r| r.as_mut().expect("recording").regions.push(region));
    result
}

/// `iter.for_each(f)`, as parallel region `name`.
pub fn for_each<I, F>(name: &'static str, iter: I, f: F)
where
    I: ParallelIterator,
    F: Fn(I::Item) + Sync + Send,
{
    if !recording() {
        return iter.for_each(f);
    }
    recorded(name, |time| {
        iter.for_each(|item| {
            let mut item = Some(item);
            time(&mut || f(item.take().expect("one call")));
        })
    })
}

/// `iter.for_each_init(init, f)`, as parallel region `name`.
pub fn for_each_init<I, T, INIT, F>(name: &'static str, iter: I, init: INIT, f: F)
where
    I: ParallelIterator,
    INIT: Fn() -> T + Sync + Send,
    F: Fn(&mut T, I::Item) + Sync + Send,
{
    if !recording() {
        return iter.for_each_init(init, f);
    }
    recorded(name, |time| {
        iter.for_each_init(init, |state, item| {
            let mut item = Some(item);
            time(&mut || f(state, item.take().expect("one call")));
        })
    })
}

/// `iter.map(f).collect()`, as parallel region `name`.
pub fn map_collect<I, R, F, C>(name: &'static str, iter: I, f: F) -> C
where
    I: ParallelIterator,
    R: Send,
    F: Fn(I::Item) -> R + Sync + Send,
    C: FromParallelIterator<R>,
{
    if !recording() {
        return iter.map(f).collect();
    }
    recorded(name, |time| {
        iter.map(|item| {
            let (mut item, mut out) = (Some(item), None);
            time(&mut || out = Some(f(item.take().expect("one call"))));
            out.expect("the task ran")
        })
        .collect()
    })
}

#[cfg(test)]
mod tests {
    use rayon::prelude::*;

    use super::*;

    fn one_thread() -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool")
    }

    #[test]
    fn a_recording_keeps_every_task_of_every_outer_loop_and_the_thread_count() {
        let (out, trace) = one_thread().install(|| {
            record(12, || {
                let mut v = vec![0u32; 10];
                for_each("fill", v.par_chunks_mut(3), |c| {
                    c.fill(threads() as u32);
                    // A loop inside a task is part of it, not a region of its own.
                    for_each("inner", (0..4).into_par_iter(), |_| {});
                });
                let squares: Vec<u32> = map_collect("squares", v.par_iter(), |x| x * x);
                for_each_init("init", (0..5).into_par_iter(), || 1, |s, _| *s += 1);
                squares
            })
        });
        assert_eq!(out, vec![144; 10]);
        let names: Vec<&str> = trace.regions.iter().map(|r| r.name).collect();
        assert_eq!(names, ["fill", "squares", "init"]);
        let counts: Vec<usize> = trace.regions.iter().map(|r| r.tasks.len()).collect();
        assert_eq!(counts, [4, 10, 5]);
        for r in &trace.regions {
            assert!(trace.start <= r.start && r.end <= trace.end);
            assert!(r.tasks.iter().all(|&(a, b)| r.start <= a && a <= b && b <= r.end));
            assert!(r.tasks.windows(2).all(|p| p[0].1 <= p[1].0), "one thread: tasks in sequence");
        }
    }

    #[test]
    fn without_a_recording_loops_run_plain_and_threads_is_the_pool_size() {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().expect("pool");
        let sum: Vec<usize> = pool.install(|| {
            assert_eq!(threads(), 3);
            map_collect("plain", (0..100usize).into_par_iter(), |i| i * 2)
        });
        assert_eq!(sum.iter().sum::<usize>(), 9900);
        let ((), trace) = record(2, || {});
        assert!(trace.regions.is_empty());
        assert_eq!(threads(), rayon::current_num_threads(), "the override ends with the recording");
    }
}
