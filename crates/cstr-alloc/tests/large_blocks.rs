//! The large-block table as the global allocator of a process that turned it on (a process of
//! its own: the library's unit tests check mimalloc's options before any tuning).

use std::time::{Duration, Instant};

use cstr_alloc::{Scope, tune_for_native};

const MB: usize = 1 << 20;

unsafe extern "C" {
    // mimalloc's, linked through cstr-alloc.
    fn mi_collect(force: bool);
}

fn resident_bytes() -> usize {
    let statm = std::fs::read_to_string("/proc/self/statm").unwrap();
    let pages: usize = statm.split_whitespace().nth(1).unwrap().parse().unwrap();
    // SAFETY: sysconf takes no pointer and only reads a system constant.
    pages * unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as usize
}

/// Page faults this process has taken so far.
fn minor_faults() -> i64 {
    // SAFETY: getrusage writes only into the struct it is given.
    unsafe {
        let mut usage = std::mem::zeroed::<libc::rusage>();
        libc::getrusage(libc::RUSAGE_SELF, &mut usage);
        usage.ru_minflt
    }
}

#[test]
fn large_blocks_are_kept_reused_and_unmapped_past_the_peak() {
    tune_for_native(Scope::Allocator);
    // A freed block serves the next request of its size with its pages still there, long past
    // mimalloc's purge delay (which would have given them back, and the writes below would
    // fault each in again), and zeroed when asked.
    let first = vec![1u8; 48 * MB];
    let addr = first.as_ptr() as usize;
    drop(vec![2u8; 2 * MB]);
    drop(first);
    std::thread::sleep(Duration::from_millis(100));
    // SAFETY: mi_collect takes no pointer; it purges what mimalloc holds freed.
    unsafe { mi_collect(true) };
    let faults = minor_faults();
    let mut again = vec![0u8; 48 * MB];
    again.iter_mut().step_by(4096).for_each(|b| *b = 3);
    let refaulted = minor_faults() - faults;
    assert_eq!(again.as_ptr() as usize, addr, "the kept block serves the next request");
    assert!(refaulted < 48 * MB as i64 / 4096 / 10, "{refaulted} page faults writing a kept block");
    again.iter_mut().step_by(4096).for_each(|b| *b = 0);
    drop(again);
    let again = vec![0u8; 48 * MB];
    assert!(again.iter().all(|&b| b == 0), "a kept block handed out zeroed reads as zeros");
    // Growing a block past its mapping moves its bytes to a new one.
    let mut grown = again;
    grown[48 * MB - 1] = 5;
    grown.resize(64 * MB, 7);
    assert_eq!((grown[0], grown[48 * MB - 1], grown[48 * MB], grown[64 * MB - 1]), (0, 5, 7, 7));
    // A block shrunk below the large size moves to mimalloc (its free will not look in the
    // table); its mapping, the 2 MB one kept above, is kept again.
    let mut shrunk = vec![9u8; 2 * MB];
    shrunk.truncate(1000);
    shrunk.shrink_to_fit();
    assert!(shrunk.iter().all(|&b| b == 9), "a block shrunk below the large size keeps its bytes");
    drop(shrunk);
    // 48 and 2 MB kept, 64 MB in use: 114 MB, the peak so far. Freeing the 64 MB and asking for
    // 96 MB, which no kept block fits, gives all three back (unmapped by the cache's thread).
    drop(grown);
    let before = resident_bytes();
    let mut big = vec![0u8; 96 * MB];
    big.iter_mut().step_by(4096).for_each(|b| *b = 1);
    let deadline = Instant::now() + Duration::from_secs(5);
    while resident_bytes().saturating_sub(before) > 40 * MB && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    let rose = resident_bytes().saturating_sub(before);
    assert!(rose <= 40 * MB, "resident memory rose by {} MB for a 96 MB block after freeing 114 MB", rose / MB);
    drop(big);
}
