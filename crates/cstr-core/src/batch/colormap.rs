//! Colourising disparity with Turbo (Google's perceptual rainbow map), via the published
//! degree-5 polynomial fit of its RGB curves. Near is warm (red), far is cool (blue).

/// Polynomial coefficients (constant term first) of the red, green and blue curves.
const RED: [f64; 6] = [0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943];
const GREEN: [f64; 6] = [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604];
const BLUE: [f64; 6] = [0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973];

fn polynomial(coefficients: &[f64; 6], t: f64) -> f64 {
    coefficients.iter().rev().fold(0.0, |acc, c| acc * t + c)
}

/// Turbo at `t` in [0, 1] (clamped).
pub fn turbo(t: f64) -> [u8; 3] {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    [RED, GREEN, BLUE].map(|c| (polynomial(&c, t).clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// The range colours run over: `[0, max]` with `max` given or, automatically, the largest finite
/// disparity among non-occluded pixels (at least 1, so a flat map still renders).
pub fn disparity_range(disparity: &[f32], occluded: &[bool], max: Option<f32>) -> f32 {
    max.unwrap_or_else(|| {
        disparity.iter().zip(occluded).filter(|(d, occ)| d.is_finite() && !**occ).fold(1.0f32, |m, (d, _)| m.max(*d))
    })
}

/// Interleaved RGB: occluded and non-finite pixels black, the rest Turbo of `d / max`.
pub fn colorize(disparity: &[f32], occluded: &[bool], max: f32) -> Vec<u8> {
    disparity
        .iter()
        .zip(occluded)
        .flat_map(|(&d, &occ)| if occ || !d.is_finite() { [0, 0, 0] } else { turbo(d as f64 / max as f64) })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turbo_runs_dark_blue_to_green_to_dark_red() {
        // values of the polynomial fit, worked out by hand from the coefficients
        assert_eq!(turbo(0.0), [35, 23, 27]);
        assert_eq!(turbo(0.5), [150, 250, 80]);
        assert_eq!(turbo(1.0), [144, 13, 0]);
        assert_eq!(turbo(-3.0), turbo(0.0));
    }

    #[test]
    fn occluded_pixels_are_black_and_range_ignores_them() {
        let disparity = [10.0, 20.0, 500.0, f32::NAN];
        let occluded = [false, false, true, false];
        assert_eq!(disparity_range(&disparity, &occluded, None), 20.0);
        assert_eq!(disparity_range(&disparity, &occluded, Some(64.0)), 64.0);
        let rgb = colorize(&disparity, &occluded, 20.0);
        assert_eq!(&rgb[6..12], &[0, 0, 0, 0, 0, 0]);
        assert_eq!(&rgb[3..6], &turbo(1.0));
    }
}
