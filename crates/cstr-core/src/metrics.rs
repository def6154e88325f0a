//! Benchmark metrics as the official CSTR/STTR evaluation computes them.
//!
//! A pixel is *evaluated* when its ground truth is valid, positive and finite, and it is not
//! occluded (the official loader zeroes occluded disparities, which its `disp <= 0` test then
//! drops). On evaluated pixels: EPE = mean |pred − gt|, 3-px error = share with |Δ| > 3, KITTI D1 =
//! share with |Δ| > 3 px *and* > 5 % of gt. Occlusion IoU is the official two-class one: the
//! occluded class (prediction > 0.5 vs gt occluded) and the non-occluded class (prediction ≤ 0.5
//! vs evaluated pixels), intersections and unions summed; pixels without ground truth count in
//! neither.
//!
//! Over a data set, like the official `evaluate`: EPE and IoU are averaged per image, while the
//! 3-px and D1 rates pool the pixels of all images.

const PX_THRESHOLD: f32 = 3.0;
const D1_RELATIVE: f32 = 0.05;
const OCC_THRESHOLD: f32 = 0.5;

/// Metrics of one image, with the counts aggregation needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Metrics {
    /// Mean absolute disparity error (px) over evaluated pixels; NaN when there are none.
    pub epe: f64,
    /// Fraction of evaluated pixels with error > 3 px.
    pub px3: f64,
    /// Fraction of evaluated pixels with error > 3 px and > 5 % of the ground truth.
    pub d1: f64,
    /// Two-class occlusion IoU; `None` without a predicted and a ground-truth occlusion.
    pub occ_iou: Option<f64>,
    pub n_valid: usize,
    pub n_px3: usize,
    pub n_d1: usize,
}

fn ratio(count: usize, total: usize) -> f64 {
    if total == 0 { f64::NAN } else { count as f64 / total as f64 }
}

/// Metrics for one image; all slices are row-major over the same pixels.
///
/// # Panics
/// If the slices differ in length (a caller bug, not a data problem).
pub fn compute(
    pred: &[f32],
    gt: &[f32],
    valid: Option<&[bool]>,
    pred_occ: Option<&[f32]>,
    gt_occ: Option<&[bool]>,
) -> Metrics {
    let n = gt.len();
    assert_eq!(pred.len(), n, "prediction and ground truth differ in size");
    for len in [valid.map(<[bool]>::len), pred_occ.map(<[f32]>::len), gt_occ.map(<[bool]>::len)].into_iter().flatten() {
        assert_eq!(len, n, "mask and ground truth differ in size");
    }
    let occluded = |i: usize| gt_occ.is_some_and(|o| o[i]);
    let evaluated = |i: usize| gt[i].is_finite() && gt[i] > 0.0 && valid.is_none_or(|v| v[i]) && !occluded(i);
    let (mut sum_err, mut n_valid, mut n_px3, mut n_d1) = (0f64, 0usize, 0usize, 0usize);
    let (mut inter, mut union) = (0usize, 0usize);
    for i in 0..n {
        let is_evaluated = evaluated(i);
        if is_evaluated {
            let err = (pred[i] - gt[i]).abs();
            // NaN compares false with every threshold: count a non-finite prediction as infinitely wrong.
            let err = if err.is_finite() { err } else { f32::INFINITY };
            sum_err += err as f64;
            n_valid += 1;
            n_px3 += usize::from(err > PX_THRESHOLD);
            n_d1 += usize::from(err > PX_THRESHOLD && err > D1_RELATIVE * gt[i]);
        }
        if let Some(occ) = pred_occ {
            let says_occluded = occ[i] > OCC_THRESHOLD;
            let (is_occ, is_noc) = (occluded(i), is_evaluated);
            // occluded class, then non-occluded class; a pixel in neither set counts in neither
            inter += usize::from(says_occluded && is_occ) + usize::from(!says_occluded && is_noc);
            union +=
                usize::from((says_occluded && is_noc) || is_occ) + usize::from((!says_occluded && is_occ) || is_noc);
        }
    }
    Metrics {
        epe: if n_valid == 0 { f64::NAN } else { sum_err / n_valid as f64 },
        px3: ratio(n_px3, n_valid),
        d1: ratio(n_d1, n_valid),
        occ_iou: match (pred_occ, gt_occ) {
            (Some(_), Some(_)) if union > 0 => Some(inter as f64 / union as f64),
            _ => None,
        },
        n_valid,
        n_px3,
        n_d1,
    }
}

/// Totals over a data set: EPE and IoU averaged over images, error rates pooled over pixels.
/// Images without evaluated pixels are skipped, as the official evaluation skips them.
pub fn aggregate(per_image: &[Metrics]) -> Metrics {
    let counted: Vec<&Metrics> = per_image.iter().filter(|m| m.n_valid > 0).collect();
    let mean =
        |values: Vec<f64>| if values.is_empty() { f64::NAN } else { values.iter().sum::<f64>() / values.len() as f64 };
    let ious: Vec<f64> = counted.iter().filter_map(|m| m.occ_iou).collect();
    let n_valid = counted.iter().map(|m| m.n_valid).sum();
    let n_px3 = counted.iter().map(|m| m.n_px3).sum();
    let n_d1 = counted.iter().map(|m| m.n_d1).sum();
    Metrics {
        epe: mean(counted.iter().map(|m| m.epe).collect()),
        px3: ratio(n_px3, n_valid),
        d1: ratio(n_d1, n_valid),
        occ_iou: (!ious.is_empty()).then(|| mean(ious)),
        n_valid,
        n_px3,
        n_d1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_disparity_metrics() {
        // errors: 1, 4 (4 > 3 but 4 < 5 % of 100), 10 (> 3 and > 5 % of 20), pixel 3 has no gt
        let gt = [10.0, 100.0, 20.0, 0.0];
        let pred = [11.0, 96.0, 30.0, 50.0];
        let m = compute(&pred, &gt, None, None, None);
        assert_eq!(m.n_valid, 3);
        assert!((m.epe - 5.0).abs() < 1e-12);
        assert!((m.px3 - 2.0 / 3.0).abs() < 1e-12);
        assert!((m.d1 - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(m.occ_iou, None);
    }

    #[test]
    fn validity_mask_and_occlusion_exclude_pixels() {
        let gt = [10.0, 10.0, 10.0, f32::INFINITY];
        let pred = [10.0, 20.0, 30.0, 10.0];
        let valid = [true, false, true, true];
        let occ = [false, false, true, false];
        let m = compute(&pred, &gt, Some(&valid), None, Some(&occ));
        assert_eq!(m.n_valid, 1);
        assert_eq!(m.epe, 0.0);
        assert_eq!(m.px3, 0.0);
    }

    #[test]
    fn hand_computed_two_class_iou() {
        // pixel:    0     1     2     3     4 (no gt)
        // gt:       noc   noc   occ   occ   —
        // pred occ: 0.1   0.9   0.8   0.2   0.9
        let gt = [5.0, 5.0, 5.0, 5.0, 0.0];
        let gt_occ = [false, false, true, true, false];
        let pred_occ = [0.1, 0.9, 0.8, 0.2, 0.9];
        let m = compute(&gt, &gt, None, Some(&pred_occ), Some(&gt_occ));
        // occluded class: inter {2} = 1, union {1, 2, 3} = 3
        // non-occluded:   inter {0} = 1, union {0, 1, 3} = 3
        assert_eq!(m.occ_iou, Some(2.0 / 6.0));
        assert_eq!(m.n_valid, 2);
    }

    #[test]
    fn non_finite_prediction_counts_as_an_error() {
        let m = compute(&[f32::NAN, 1.0], &[1.0, 1.0], None, None, None);
        assert_eq!((m.n_valid, m.n_px3, m.n_d1), (2, 1, 1));
        assert!(m.epe.is_infinite());
    }

    #[test]
    fn aggregation_averages_epe_per_image_and_pools_rates() {
        let a = compute(&[0.0, 10.0], &[1.0, 1.0], None, None, None); // epe 5, 1 of 2 > 3 px
        let b = compute(&[1.0; 4], &[2.0; 4], None, None, None); // epe 1, 0 of 4
        let empty = compute(&[1.0], &[0.0], None, None, None);
        let total = aggregate(&[a, b, empty]);
        assert!((total.epe - 3.0).abs() < 1e-12);
        assert!((total.px3 - 1.0 / 6.0).abs() < 1e-12);
        assert_eq!(total.n_valid, 6);
        assert!(total.epe.is_finite());
    }
}
