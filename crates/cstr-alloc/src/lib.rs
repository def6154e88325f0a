//! The allocator of cstr-rs's programs and of its Python extension (mimalloc: a crate that
//! links this one gets it as its global allocator), and the one setting that differs between
//! the engines.
//!
//! The burn engine allocates every op's output afresh; with glibc's malloc each large block goes
//! back to the OS on free and the next op faults its pages in again (at KITTI size on flex that
//! was about 40 % of the forward pass). mimalloc keeps freed memory for reuse a while (its purge
//! delay, 1 s by default in mimalloc 3), which is what the burn engine gains from it.
//!
//! The native engine keeps its own scratch buffers from call to call and gains nothing from that
//! retention; it only pays for it in resident memory (issue 22: KITTI 264–277 MB → 310–345 MB,
//! 188×621 113 MB → 183–203 MB). Most of that is transparent huge pages: mimalloc advises its
//! arenas `MADV_HUGEPAGE`, so a touched byte makes a 2 MiB page resident; the rest is the purge
//! delay. For the native engine the CLI turns THP off for the process (what mimalloc's own
//! `allow_thp=0` does at start-up, which is too early to know the engine) and sets the purge
//! delay to [`NATIVE_PURGE_DELAY_MS`]; what was freed before then is purged at once, or it would
//! keep the default delay's expiry.
//!
//! Its large blocks are not mimalloc's (module `large`): a block of 1 MiB or more is mapped by
//! itself, kept when freed for the next request it fits (never more kept and in use together than
//! the most ever in use at once), and unmapped by a thread of its own. With mimalloc's short purge
//! delay, the forward pass's activations were purged and faulted in again a few hundred times a
//! frame, on the thread every other one waited for.
//!
//! The wheel lives in the user's Python process, whose other libraries' pages are not ours to
//! change: there the native engine sets only mimalloc's options ([`Scope::Allocator`]). With
//! `allow_thp` off mimalloc stops advising the regions it maps from then on `MADV_HUGEPAGE`, so
//! on the usual `madvise` THP setting they get 4 KiB pages; under THP `always` they still get
//! huge ones (the process switch is what would stop that).

use std::ffi::{c_int, c_long};

mod large;

#[global_allocator]
static ALLOCATOR: large::Allocator = large::Allocator;

/// mimalloc 3's option numbers (`mi_option_t` in `mimalloc.h` of the bundled v3 sources; the
/// `libmimalloc-sys` crate does not export them). The test below checks them against the
/// options' defaults, which differ from those of their neighbours.
const PURGE_DELAY: c_int = 15;
const ALLOW_THP: c_int = 43;

/// The native engine's purge delay, now for blocks under 1 MiB only (the large ones are the
/// `large` module's). While mimalloc held the large blocks too it was 25 ms (KITTI, 2 threads,
/// THP off, one run each on a loaded machine: 0 ms 209 MB but 0.94 s of system time, 25 ms 218
/// MB and 0.34 s, 250 ms 244 MB; mimalloc's 1000 ms with THP on, 294 MB). With the large blocks
/// apart, 25 ms still purged small pages on the allocating thread between parallel loops (up to
/// 1 ms at a time, in the gaps the scaling bench counts), and 1000 ms costs 2–4 MB of peak RSS at
/// KITTI (5 alternated runs: 240 against 238 MB at 2 threads, 232 against 228 MB at 1).
const NATIVE_PURGE_DELAY_MS: c_long = 1000;

unsafe extern "C" {
    // The options' reads/writes are thread-safe, as is a collection; the symbols come from the
    // mimalloc library that the `mimalloc` crate links into every binary of this crate.
    #[cfg(test)]
    fn mi_option_get(option: c_int) -> c_long;
    fn mi_option_set(option: c_int, value: c_long);
    fn mi_collect(force: bool);
}

#[cfg(test)]
fn option(index: c_int) -> c_long {
    // SAFETY: `mi_option_get` takes any option number below `_mi_option_last` (both used here
    // are) and only reads the option table.
    unsafe { mi_option_get(index) }
}

fn set_option(index: c_int, value: c_long) {
    // SAFETY: as in `option`; setting an option is allowed at any time (mimalloc reads them at
    // each use: the purge delay when a page is freed, the eager commit when an arena is reserved).
    unsafe { mi_option_set(index, value) }
}

/// Whether transparent huge pages are off for this process.
#[cfg(test)]
fn huge_pages_disabled() -> bool {
    // SAFETY: PR_GET_THP_DISABLE takes no pointer and only reads the process's flag.
    unsafe { libc::prctl(libc::PR_GET_THP_DISABLE, 0, 0, 0, 0) == 1 }
}

/// Turns transparent huge pages off for this process (pages faulted in from now on are 4 KiB).
fn disable_huge_pages() {
    // SAFETY: PR_SET_THP_DISABLE takes no pointer; it sets a flag of the calling process. A
    // kernel without it returns an error, which leaves THP as it was (only the footprint differs).
    unsafe {
        libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0);
    }
}

/// How far [`tune_for_native`] reaches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// The whole process, for a program of ours (the CLI): THP off for it, and mimalloc's
    /// options.
    Process,
    /// mimalloc's options only, for a library in someone else's process (the wheel).
    Allocator,
}

/// Sets the allocator up for the native engine before its model is loaded: no huge pages, a
/// short purge delay, and freed large blocks kept for the next ones (`large`; the burn engine
/// keeps mimalloc's defaults: call nothing for it).
pub fn tune_for_native(scope: Scope) {
    if scope == Scope::Process {
        disable_huge_pages();
    }
    set_option(ALLOW_THP, 0);
    set_option(PURGE_DELAY, NATIVE_PURGE_DELAY_MS);
    purge_what_was_freed();
    large::enable();
}

/// Hands what was freed before the tuning back to the OS now. mimalloc keeps one purge expiry
/// per arena (and one for them all), set by the first free after a purge and not moved by later
/// ones: a free before the tuning (start-up, reading the weights) left the default's expiry, 10 s
/// away, and with it every buffer the forward pass freed until then. Whether such a free came
/// first decided KITTI's peak RSS from one build to the next (220–231 MB or 270–316 MB, the
/// same code path).
fn purge_what_was_freed() {
    // SAFETY: mi_collect takes no pointer; it collects this thread's heap and purges the
    // arenas' freed ranges, which is allowed at any time.
    unsafe { mi_collect(true) }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FREED_BEFORE_TUNING: usize = 64 << 20;

    /// This process's resident memory (`/proc/self/statm`, pages × page size).
    fn resident_bytes() -> usize {
        let statm = std::fs::read_to_string("/proc/self/statm").unwrap();
        let pages: usize = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
        // SAFETY: sysconf takes no pointer and only reads a system constant.
        pages * unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as usize
    }

    #[test]
    fn option_numbers_name_the_options_they_mean() {
        // The tuning test below runs in the same process: run both in one test, in order.
        if std::env::vars().any(|(k, _)| k.starts_with("MIMALLOC_")) {
            eprintln!("skipped: a MIMALLOC_* variable is set, so the options do not hold their defaults");
            return;
        }
        // Defaults of mimalloc 3 on Linux: purge delay 1000 ms (its neighbours 1 and 0), THP
        // allowed, 1 (its neighbours: minimal purge size 0, page cross-thread reclaim 32).
        assert_eq!([PURGE_DELAY - 1, PURGE_DELAY, PURGE_DELAY + 1].map(option), [1, 1000, 0]);
        assert_eq!([ALLOW_THP - 1, ALLOW_THP, ALLOW_THP + 1].map(option), [32, 1, 0]);
        assert!(!huge_pages_disabled(), "THP is off before any tuning");
        // A buffer freed before the tuning is due back to the OS only after the default delay
        // (10 s for arenas); the tuning hands it back at once.
        drop(std::hint::black_box(vec![1u8; FREED_BEFORE_TUNING]));
        let before = resident_bytes();
        // The wheel's scope leaves the process's switch alone; the CLI's turns it off.
        tune_for_native(Scope::Allocator);
        assert_eq!((option(PURGE_DELAY), option(ALLOW_THP), huge_pages_disabled()), (NATIVE_PURGE_DELAY_MS, 0, false));
        let handed_back = before.saturating_sub(resident_bytes());
        assert!(handed_back >= FREED_BEFORE_TUNING * 3 / 4, "{handed_back} bytes handed back of {FREED_BEFORE_TUNING}");
        tune_for_native(Scope::Process);
        assert_eq!((option(PURGE_DELAY), option(ALLOW_THP), huge_pages_disabled()), (NATIVE_PURGE_DELAY_MS, 0, true));
    }
}
