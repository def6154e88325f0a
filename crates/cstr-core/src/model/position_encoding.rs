//! Relative sine position encoding.
//!
//! Follows `module/pos_encoder.py`: one row per relative distance, `row k = enc(n−1−k)` for
//! k = 0 … 2n−2, with DETR-style frequencies `10000^(2⌊i/2⌋/C)` and sin on even / cos on odd
//! channels. Computed in f64 and rounded once.

const TEMPERATURE: f64 = 10000.0;

/// The `[2n−1, channels]` table of relative encodings for a sequence of length `n`.
pub fn relative_sine_encoding(n: usize, channels: usize) -> Vec<f32> {
    let rows = 2 * n - 1;
    let mut table = Vec::with_capacity(rows * channels);
    for k in 0..rows {
        let distance = n as f64 - 1.0 - k as f64;
        for i in 0..channels {
            let freq = TEMPERATURE.powf((2 * (i / 2)) as f64 / channels as f64);
            let angle = distance / freq;
            table.push(if i % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    table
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
}
