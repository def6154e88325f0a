//! Relative sine position encoding.
//!
//! Follows `module/pos_encoder.py`: one row per relative distance, `row k = enc(n−1−k)` for
//! k = 0 … 2n−2, with DETR-style frequencies `10000^(2⌊i/2⌋/C)` and sin on even / cos on odd
//! channels. Computed in f64 and rounded once.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

const TEMPERATURE: f64 = 10000.0;

/// The `[2n−1, channels]` table of relative encodings for a sequence of length `n`.
pub fn relative_sine_encoding(n: usize, channels: usize) -> Vec<f32> {
    let rows = 2 * n - 1;
    // The frequencies depend on the channel only: one `powf` per channel, not per value.
    let freqs: Vec<f64> = (0..channels).map(|i| TEMPERATURE.powf((2 * (i / 2)) as f64 / channels as f64)).collect();
    let mut table = Vec::with_capacity(rows * channels);
    for k in 0..rows {
        let distance = n as f64 - 1.0 - k as f64;
        for (i, freq) in freqs.iter().enumerate() {
            let angle = distance / freq;
            table.push(if i % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    table
}

/// How many input sizes a [`SizeCache`] keeps: a dataset's frames come in a few sizes.
const CACHED_SIZES: usize = 4;

/// The kept entries, oldest first, each with its input size.
type Entries<T> = VecDeque<((usize, usize), Arc<T>)>;

/// What the model derives from the input size alone (the encoding tables and their
/// projections), kept for the last [`CACHED_SIZES`] sizes. Shared by the threads that run
/// forward passes of one model at once (`--jobs`); a clone starts empty.
#[derive(Debug)]
pub struct SizeCache<T> {
    entries: Mutex<Entries<T>>,
    builds: AtomicUsize,
}

impl<T> Default for SizeCache<T> {
    fn default() -> Self {
        Self { entries: Mutex::new(VecDeque::new()), builds: AtomicUsize::new(0) }
    }
}

impl<T> Clone for SizeCache<T> {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl<T> SizeCache<T> {
    /// The entry for `size`, built by `build` (outside the lock, so that passes of other sizes
    /// never wait on it) when it is not kept; the oldest entry goes when the cache is full.
    pub fn get_or_build(&self, size: (usize, usize), build: impl FnOnce() -> T) -> Arc<T> {
        if let Some(hit) = self.find(size) {
            return hit;
        }
        let built = Arc::new(build());
        self.builds.fetch_add(1, Ordering::Relaxed);
        let mut entries = self.entries.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some((_, kept)) = entries.iter().find(|(s, _)| *s == size) {
            return kept.clone();
        }
        if entries.len() == CACHED_SIZES {
            entries.pop_front();
        }
        entries.push_back((size, built.clone()));
        built
    }

    fn find(&self, size: (usize, usize)) -> Option<Arc<T>> {
        let entries = self.entries.lock().unwrap_or_else(PoisonError::into_inner);
        entries.iter().find(|(s, _)| *s == size).map(|(_, v)| v.clone())
    }

    /// Forgets every entry (the weights or the level they were built with changed).
    pub fn clear(&mut self) {
        self.entries.get_mut().unwrap_or_else(PoisonError::into_inner).clear();
    }

    /// How many entries were built so far.
    pub fn builds(&self) -> usize {
        self.builds.load(Ordering::Relaxed)
    }
}

/// Width for which the official code builds the context path's encoding: `⌈w4/2⌉`, although the
/// context features have `⌊w4/2⌋` columns (quirk kept: with odd `w4` distances read one off).
pub fn context_encoding_width(w4: usize) -> usize {
    w4.div_ceil(2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centre_row_is_distance_zero() {
        let n = 5;
        let t = relative_sine_encoding(n, 8);
        let centre = &t[(n - 1) * 8..n * 8];
        assert_eq!(centre, &[0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0]);
        // first row is distance n−1 = 4 at the base frequency
        assert!((t[0] - 4f64.sin() as f32).abs() < 1e-7);
        assert!((t[1] - 4f64.cos() as f32).abs() < 1e-7);
    }

    #[test]
    fn a_size_cache_builds_each_size_once_and_keeps_the_last_few() {
        let cache = SizeCache::default();
        let first = cache.get_or_build((3, 4), || 12);
        assert_eq!((*first, cache.builds()), (12, 1));
        assert_eq!(*cache.get_or_build((3, 4), || unreachable!("kept")), 12);
        assert_eq!(cache.builds(), 1);
        for n in 0..CACHED_SIZES {
            cache.get_or_build((n, 0), || n);
        }
        assert_eq!(cache.builds(), 1 + CACHED_SIZES);
        assert_eq!(*cache.get_or_build((3, 4), || 99), 99, "the oldest size went");
        assert_eq!(cache.clone().builds(), 0, "a clone starts empty");
    }
}
