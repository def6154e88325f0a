//! Deterministic inputs shared by the kernel tests and the benchmarks.

/// `n` pseudo-random values in [−1, 1) from a xorshift generator: the same for a given seed on
/// every platform, so test failures and benchmark inputs reproduce exactly.
pub fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}
