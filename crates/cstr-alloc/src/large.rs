//! Large blocks for the native engine: mapped directly, kept after a free for the next request,
//! unmapped on a thread of their own.
//!
//! A forward pass allocates its activations afresh, about 190 blocks of 1–60 MB a frame at
//! KITTI size, and frees each once the next stage has read it. Through mimalloc with the native
//! engine's short purge delay then (25 ms, for its resident memory) most of them were purged
//! (`madvise(MADV_DONTNEED)`, about 650 MB a frame) on whichever thread allocated or freed next,
//! which is often the one thread the others wait for between two parallel loops. The scaling
//! bench counted about 45 ms of such serial gaps a frame, which no thread count shortens.
//!
//! So a block of at least [`LARGE`] bytes is mapped by itself (`mmap`), and a freed one is kept
//! (its pages resident) for a later request that it fits, the smallest that does. The blocks in
//! use and those kept never exceed the most that were ever in use at once: a request none fits
//! first gives back the oldest kept blocks until a fresh one fits under that mark. So resident
//! memory stays what the largest working set needs. A block nothing reused for [`KEEP_FOR`] goes
//! back at the next large allocation or free. Blocks given back are unmapped by a thread of the
//! cache's own, so the allocating thread makes one `mmap` call at most.
//! Off until [`enable`]: the burn engine keeps mimalloc's own reuse.

use std::alloc::{GlobalAlloc, Layout};
use std::cell::UnsafeCell;
use std::ffi::c_void;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Once, OnceLock};
use std::time::{Duration, Instant};

use mimalloc::MiMalloc;

/// The smallest block mapped by itself; mimalloc serves smaller ones from its own pages.
pub const LARGE: usize = 1 << 20;

/// How long a kept block waits for a request before it is unmapped.
pub const KEEP_FOR: Duration = Duration::from_secs(10);

/// Blocks mapped at once at most, in use or kept (a KITTI frame has about 40 in use at its
/// peak; the table is fixed because the allocator cannot allocate). Past it, mimalloc serves.
const BLOCKS: usize = 256;

/// A request takes a kept block of at most its size plus an eighth (a larger one would hold
/// memory the request does not use, while a fitting one would be mapped beside it).
const SLACK_DIVISOR: usize = 8;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    InUse,
    /// Freed at this time, kept for reuse.
    Kept(Instant),
}

/// One mapping.
#[derive(Debug, Clone, Copy)]
struct Block {
    addr: usize,
    len: usize,
    state: State,
}

/// Mappings to unmap, taken out of the table.
#[derive(Debug)]
pub(crate) struct Victims {
    blocks: [(usize, usize); BLOCKS],
    count: usize,
}

impl Victims {
    const fn none() -> Self {
        Victims { blocks: [(0, 0); BLOCKS], count: 0 }
    }

    fn push(&mut self, block: Block) {
        self.push_mapping((block.addr, block.len));
    }

    fn push_mapping(&mut self, mapping: (usize, usize)) {
        self.blocks[self.count] = mapping;
        self.count += 1;
    }

    fn append(&mut self, other: &Victims) {
        other.mappings().iter().for_each(|&mapping| self.push_mapping(mapping));
    }

    /// `(address, length)` of each.
    fn mappings(&self) -> &[(usize, usize)] {
        &self.blocks[..self.count]
    }
}

/// The table of mappings and its counts, apart from the memory itself (addresses are plain
/// numbers here, so that the policy is tested without mapping anything).
#[derive(Debug)]
pub(crate) struct Cache {
    blocks: [Option<Block>; BLOCKS],
    kept: usize,
    in_use: usize,
    /// The most bytes ever in use at once.
    peak: usize,
}

impl Cache {
    pub(crate) const fn new() -> Self {
        Cache { blocks: [None; BLOCKS], kept: 0, in_use: 0, peak: 0 }
    }

    /// The smallest kept block that holds `size` bytes (and not much more) at `align`, now in
    /// use.
    pub(crate) fn take(&mut self, size: usize, align: usize) -> Option<usize> {
        let most = size + size / SLACK_DIVISOR;
        let fits = |b: &Block| {
            matches!(b.state, State::Kept(_)) && (size..=most).contains(&b.len) && b.addr.is_multiple_of(align)
        };
        let slot =
            (0..BLOCKS).filter(|&i| self.blocks[i].as_ref().is_some_and(fits)).min_by_key(|&i| self.len_at(i))?;
        let block = self.blocks[slot].as_mut()?;
        block.state = State::InUse;
        let (addr, len) = (block.addr, block.len);
        self.kept -= len;
        self.count_in_use(len);
        Some(addr)
    }

    /// Gives back the oldest kept blocks until `len` more bytes in use fit under the peak with
    /// those kept (or none is kept).
    pub(crate) fn make_room(&mut self, len: usize) -> Victims {
        let mut victims = Victims::none();
        while self.in_use + len + self.kept > self.peak {
            let Some(block) = self.remove_oldest() else { break };
            victims.push(block);
        }
        victims
    }

    /// Records a fresh mapping as in use; false when the table is full.
    pub(crate) fn insert(&mut self, addr: usize, len: usize) -> bool {
        let Some(slot) = self.blocks.iter().position(Option::is_none) else { return false };
        self.blocks[slot] = Some(Block { addr, len, state: State::InUse });
        self.count_in_use(len);
        true
    }

    /// The length of the mapping in use at `addr`, if it is one of the table's.
    pub(crate) fn len_in_use(&self, addr: usize) -> Option<usize> {
        self.blocks.iter().flatten().find(|b| b.addr == addr && b.state == State::InUse).map(|b| b.len)
    }

    /// Keeps the freed block at `addr` and gives back what that leaves over the peak, with every
    /// block kept since before `now − KEEP_FOR`; `None` when `addr` is none of the table's.
    pub(crate) fn keep(&mut self, addr: usize, now: Instant) -> Option<Victims> {
        let block = self.blocks.iter_mut().flatten().find(|b| b.addr == addr && b.state == State::InUse)?;
        block.state = State::Kept(now);
        let len = block.len;
        self.in_use -= len;
        self.kept += len;
        let mut victims = self.expire(now);
        while self.in_use + self.kept > self.peak {
            victims.push(self.remove_oldest().expect("bytes over the peak are kept ones"));
        }
        Some(victims)
    }

    /// Gives back every block kept since before `now − KEEP_FOR`.
    pub(crate) fn expire(&mut self, now: Instant) -> Victims {
        let mut victims = Victims::none();
        for slot in &mut self.blocks {
            if let Some(Block { state: State::Kept(freed), len, .. }) = *slot
                && now.saturating_duration_since(freed) >= KEEP_FOR
            {
                victims.push(slot.take().expect("matched just above"));
                self.kept -= len;
            }
        }
        victims
    }

    fn count_in_use(&mut self, len: usize) {
        self.in_use += len;
        self.peak = self.peak.max(self.in_use);
    }

    fn len_at(&self, slot: usize) -> usize {
        self.blocks[slot].map_or(usize::MAX, |b| b.len)
    }

    fn remove_oldest(&mut self) -> Option<Block> {
        let freed_at = |i: usize| match self.blocks[i] {
            Some(Block { state: State::Kept(freed), .. }) => Some(freed),
            _ => None,
        };
        let slot = (0..BLOCKS).filter(|&i| freed_at(i).is_some()).min_by_key(|&i| freed_at(i))?;
        let block = self.blocks[slot].take()?;
        self.kept -= block.len;
        Some(block)
    }
}

static ENABLED: AtomicBool = AtomicBool::new(false);
static CACHE: SpinLock<Cache> = SpinLock::new(Cache::new());
static PENDING: SpinLock<Victims> = SpinLock::new(Victims::none());
static PAGE_SIZE: AtomicUsize = AtomicUsize::new(4096);
static UNMAPPER: OnceLock<std::thread::Thread> = OnceLock::new();
static UNMAPPER_RUNS: AtomicBool = AtomicBool::new(false);

/// Turns large blocks' mapping and keeping on for the rest of the process.
pub fn enable() {
    static START: Once = Once::new();
    START.call_once(|| {
        // SAFETY: sysconf takes no pointer and only reads a system constant.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
        PAGE_SIZE.store(usize::try_from(page).unwrap_or(4096).max(1), Ordering::Relaxed);
        // SAFETY: the handlers are plain functions that only take and release this module's
        // locks and store a flag, which is what `pthread_atfork` allows.
        unsafe { libc::pthread_atfork(Some(before_fork), Some(after_fork_in_parent), Some(after_fork_in_child)) };
        start_unmapper();
    });
    ENABLED.store(true, Ordering::Relaxed);
}

/// A lock the fork handlers can hold across `fork` (a forked child has only the thread that
/// forked: a lock another thread held at that moment would stay held in it for ever).
/// Held for a scan of the table at most, so waiting spins.
struct SpinLock<T> {
    locked: AtomicBool,
    value: UnsafeCell<T>,
}

/// A table scan takes about a microsecond; a wait much longer means the holder is not running.
const SPINS_BEFORE_YIELDING: u32 = 1000;

// SAFETY: the value is reached only through a guard, and one guard exists at a time.
unsafe impl<T: Send> Sync for SpinLock<T> {}

struct Guard<'a, T>(&'a SpinLock<T>);

impl<T> SpinLock<T> {
    const fn new(value: T) -> Self {
        SpinLock { locked: AtomicBool::new(false), value: UnsafeCell::new(value) }
    }

    fn acquire(&self) {
        let mut spins = 0u32;
        while self.locked.compare_exchange_weak(false, true, Ordering::Acquire, Ordering::Relaxed).is_err() {
            spins += 1;
            if spins < SPINS_BEFORE_YIELDING {
                std::hint::spin_loop();
            } else {
                // The holder was preempted (an oversubscribed machine): let it run.
                std::thread::yield_now();
            }
        }
    }

    fn release(&self) {
        self.locked.store(false, Ordering::Release);
    }

    fn lock(&self) -> Guard<'_, T> {
        self.acquire();
        Guard(self)
    }
}

impl<T> std::ops::Deref for Guard<'_, T> {
    type Target = T;
    fn deref(&self) -> &T {
        // SAFETY: this guard holds the lock.
        unsafe { &*self.0.value.get() }
    }
}

impl<T> std::ops::DerefMut for Guard<'_, T> {
    fn deref_mut(&mut self) -> &mut T {
        // SAFETY: this guard holds the lock, and `&mut self` makes this the only reference.
        unsafe { &mut *self.0.value.get() }
    }
}

impl<T> Drop for Guard<'_, T> {
    fn drop(&mut self) {
        self.0.release();
    }
}

extern "C" fn before_fork() {
    CACHE.acquire();
    PENDING.acquire();
}

extern "C" fn after_fork_in_parent() {
    PENDING.release();
    CACHE.release();
}

extern "C" fn after_fork_in_child() {
    // The unmapping thread is not in the child: it unmaps what it gives back itself.
    UNMAPPER_RUNS.store(false, Ordering::Relaxed);
    after_fork_in_parent();
}

/// A fresh anonymous mapping of `len` bytes (a multiple of the page size), or null.
fn map(len: usize) -> *mut u8 {
    // SAFETY: an anonymous private mapping at an address of the kernel's choosing touches no
    // existing memory.
    let addr = unsafe {
        libc::mmap(
            std::ptr::null_mut(),
            len,
            libc::PROT_READ | libc::PROT_WRITE,
            libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
            -1,
            0,
        )
    };
    if addr == libc::MAP_FAILED { std::ptr::null_mut() } else { addr.cast() }
}

fn unmap(&(addr, len): &(usize, usize)) {
    // SAFETY: a mapping of this table's, taken out of it: nobody holds it any more.
    unsafe { libc::munmap(addr as *mut c_void, len) };
}

/// Hands the victims to the unmapping thread when it runs and has room (so that the thread
/// that allocates or frees makes no `munmap` call), else unmaps them here.
fn give_back(victims: Victims) {
    if victims.count == 0 {
        return;
    }
    if UNMAPPER_RUNS.load(Ordering::Relaxed)
        && let Some(unmapper) = UNMAPPER.get()
    {
        let mut pending = PENDING.lock();
        if pending.count + victims.count <= BLOCKS {
            pending.append(&victims);
            drop(pending);
            unmapper.unpark();
            return;
        }
    }
    victims.mappings().iter().for_each(unmap);
}

/// The unmapping thread's loop.
fn unmap_pending() {
    loop {
        let batch = std::mem::replace(&mut *PENDING.lock(), Victims::none());
        if batch.count == 0 {
            std::thread::park();
        }
        batch.mappings().iter().for_each(unmap);
    }
}

/// Starts the unmapping thread (without it, blocks are unmapped where they are given back).
fn start_unmapper() {
    if let Ok(handle) = std::thread::Builder::new().name("cstr-unmap".into()).spawn(unmap_pending) {
        UNMAPPER.get_or_init(|| handle.thread().clone());
        UNMAPPER_RUNS.store(true, Ordering::Relaxed);
    }
}

fn is_large(layout: Layout) -> bool {
    layout.size() >= LARGE && layout.align() <= PAGE_SIZE.load(Ordering::Relaxed) && ENABLED.load(Ordering::Relaxed)
}

/// mimalloc, with large blocks mapped and kept by the table above once [`enable`]d.
pub struct Allocator;

impl Allocator {
    /// A kept block that fits, else a fresh mapping; null only where mimalloc fails too.
    ///
    /// # Safety
    /// As [`GlobalAlloc::alloc`].
    unsafe fn alloc_large(&self, layout: Layout, zeroed: bool) -> *mut u8 {
        let page = PAGE_SIZE.load(Ordering::Relaxed);
        let len = layout.size().div_ceil(page) * page;
        let (taken, victims) = {
            let mut cache = CACHE.lock();
            let mut victims = cache.expire(Instant::now());
            let taken = cache.take(layout.size(), layout.align());
            if taken.is_none() {
                victims.append(&cache.make_room(len));
            }
            (taken, victims)
        };
        give_back(victims);
        if let Some(addr) = taken {
            let ptr = addr as *mut u8;
            if zeroed {
                // SAFETY: the kept block holds at least `layout.size()` bytes (it fit).
                unsafe { ptr.write_bytes(0, layout.size()) };
            }
            return ptr;
        }
        let ptr = map(len);
        if !ptr.is_null() && CACHE.lock().insert(ptr as usize, len) {
            return ptr; // fresh anonymous pages read as zeros
        }
        if !ptr.is_null() {
            unmap(&(ptr as usize, len));
        }
        // SAFETY: the caller's contract, passed on.
        unsafe { if zeroed { MiMalloc.alloc_zeroed(layout) } else { MiMalloc.alloc(layout) } }
    }
}

// SAFETY: a large block is a fresh page-aligned mapping of at least the requested size, or a kept
// one that `take` checked for size and alignment, handed out once until it is freed again; every
// other block is mimalloc's, and goes back to it.
unsafe impl GlobalAlloc for Allocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's contract, passed on.
        unsafe { if is_large(layout) { self.alloc_large(layout, false) } else { MiMalloc.alloc(layout) } }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's contract, passed on.
        unsafe { if is_large(layout) { self.alloc_large(layout, true) } else { MiMalloc.alloc_zeroed(layout) } }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // A layout `is_large` refuses was never mapped here.
        if is_large(layout)
            && let Some(victims) = CACHE.lock().keep(ptr as usize, Instant::now())
        {
            return give_back(victims);
        }
        // SAFETY: not one of the table's, so mimalloc's (the caller's contract, passed on).
        unsafe { MiMalloc.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller's layout, with the size it asks for.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        let mapped = if is_large(layout) { CACHE.lock().len_in_use(ptr as usize) } else { None };
        match mapped {
            // Still large and within its mapping (a block shrunk below `LARGE` moves to
            // mimalloc, because its free will not look in the table).
            Some(len) if new_size <= len && new_size >= LARGE => ptr,
            // SAFETY: the caller's contract, passed on (mimalloc's block, both sizes small).
            None if !is_large(new_layout) => unsafe { MiMalloc.realloc(ptr, layout, new_size) },
            // SAFETY: a new block through this allocator, the old one's bytes (at least the
            // smaller size in both) copied, then the old one freed once.
            _ => unsafe {
                let new = self.alloc(new_layout);
                if !new.is_null() {
                    new.copy_from_nonoverlapping(ptr, layout.size().min(new_size));
                    self.dealloc(ptr, layout);
                }
                new
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MB: usize = 1 << 20;

    fn at(start: Instant, ms: u64) -> Instant {
        start + Duration::from_millis(ms)
    }

    fn mapped(cache: &mut Cache, blocks: &[(usize, usize)]) {
        for &(addr, len) in blocks {
            assert!(cache.insert(addr, len));
        }
    }

    fn addrs(victims: &Victims) -> Vec<usize> {
        victims.mappings().iter().map(|&(addr, _)| addr).collect()
    }

    #[test]
    fn a_freed_block_serves_the_next_request_it_fits() {
        let (mut cache, t) = (Cache::new(), Instant::now());
        mapped(&mut cache, &[(0x1000_0000, 8 * MB)]);
        assert_eq!(addrs(&cache.keep(0x1000_0000, t).unwrap()), []);
        assert_eq!(cache.take(8 * MB + 1, 64), None, "too small");
        assert_eq!(cache.take(7 * MB, 64), None, "too large for it");
        assert_eq!(cache.take(8 * MB - 100, 64), Some(0x1000_0000));
        assert_eq!(cache.take(8 * MB - 100, 64), None, "handed out once");
        assert_eq!((cache.in_use, cache.kept), (8 * MB, 0));
    }

    #[test]
    fn the_smallest_fitting_aligned_block_is_taken() {
        let (mut cache, t) = (Cache::new(), Instant::now());
        let blocks =
            [(0x1000_0000, 9 * MB), (0x2000_0040, 8 * MB), (0x3000_0000, 8 * MB + 4096), (0x4000_0000, 3 * MB)];
        mapped(&mut cache, &blocks);
        for (addr, _) in blocks {
            cache.keep(addr, t).unwrap();
        }
        assert_eq!(cache.take(8 * MB, 128), Some(0x3000_0000), "the 8 MB block is misaligned");
        assert_eq!(cache.take(8 * MB, 64), Some(0x2000_0040));
        assert_eq!(cache.take(8 * MB, 64), Some(0x1000_0000));
        assert_eq!(cache.kept, 3 * MB);
    }

    #[test]
    fn in_use_and_kept_never_exceed_the_peak() {
        let (mut cache, t) = (Cache::new(), Instant::now());
        mapped(&mut cache, &[(0x1000_0000, 10 * MB), (0x2000_0000, 6 * MB)]);
        cache.keep(0x1000_0000, t).unwrap();
        cache.keep(0x2000_0000, at(t, 1)).unwrap();
        // 16 MB kept under a 16 MB peak: 4 MB more in use needs the oldest given back.
        assert_eq!(addrs(&cache.make_room(4 * MB)), [0x1000_0000]);
        mapped(&mut cache, &[(0x3000_0000, 4 * MB)]);
        assert_eq!(cache.kept, 6 * MB);
        // A fresh block larger than everything: all kept blocks go back, the peak rises.
        assert_eq!(addrs(&cache.make_room(20 * MB)), [0x2000_0000]);
        mapped(&mut cache, &[(0x4000_0000, 20 * MB)]);
        assert_eq!((cache.in_use, cache.kept, cache.peak), (24 * MB, 0, 24 * MB));
    }

    #[test]
    fn only_the_tables_blocks_are_kept() {
        let (mut cache, t) = (Cache::new(), Instant::now());
        mapped(&mut cache, &[(0x1000_0000, 2 * MB)]);
        assert!(cache.keep(0x5000_0000, t).is_none(), "not mapped here: mimalloc's");
        assert_eq!(cache.len_in_use(0x1000_0000), Some(2 * MB));
        cache.keep(0x1000_0000, t).unwrap();
        assert!(cache.keep(0x1000_0000, t).is_none(), "kept already, not in use");
        assert_eq!(cache.len_in_use(0x1000_0000), None);
    }

    #[test]
    fn blocks_unused_for_the_keep_time_go_back() {
        let (mut cache, t) = (Cache::new(), Instant::now());
        mapped(&mut cache, &[(0x1000_0000, 3 * MB), (0x2000_0000, 3 * MB)]);
        cache.keep(0x1000_0000, t).unwrap();
        let half = KEEP_FOR.as_millis() as u64 / 2;
        cache.keep(0x2000_0000, at(t, half)).unwrap();
        assert_eq!(addrs(&cache.expire(at(t, half))), []);
        assert_eq!(addrs(&cache.expire(t + KEEP_FOR)), [0x1000_0000]);
        assert_eq!(addrs(&cache.expire(t + KEEP_FOR * 2)), [0x2000_0000]);
        assert_eq!(cache.kept, 0);
    }

    #[test]
    fn a_full_table_maps_no_more() {
        let mut cache = Cache::new();
        for i in 0..BLOCKS {
            assert!(cache.insert(0x1000_0000 + i * 0x100_0000, MB));
        }
        assert!(!cache.insert(0x9000_0000_0000, MB));
        assert_eq!(cache.in_use, BLOCKS * MB);
    }
}
