//! The burn engine on burn's wgpu device (only in builds with the `wgpu` feature), on the
//! committed fixture, against the official float64 outputs. `scripts/test-wgpu.sh` installs
//! Mesa's software Vulkan driver (llvmpipe) and runs it on `DeviceKind::Cpu`.
//!
//! Tolerance: wgpu's shaders reduce in another order than the CPU backends (tiled matmuls and
//! convolutions, tree reductions) and WGSL's `exp`/`log` are not correctly rounded. Measured on
//! llvmpipe (Mesa 22.3.6, `DeviceKind::Cpu`), three runs in a row, identical each time:
//! disparity max|Δ| = 2.53e-4 of max|ref| 127.5 (ratio 1.98e-6), low-res disparity ratio
//! 2.20e-7, occlusion max|Δ| = 1.79e-7 — inside the CPU engines' 1e-5 bars. The bars below are
//! about 10× the worst seen: WGPU_REL_TOL of the disparity range, WGPU_OCC_ABS_TOL on the
//! occlusion probability. A wrong operation moves most pixels by many pixels, far beyond them.
#![cfg(feature = "wgpu")]

use std::path::Path;

use burn::tensor::{Device, DeviceKind, Tensor, TensorData};
use cstr_core::StateDict;
use cstr_core::burn_engine::Cstr;

const WGPU_REL_TOL: f32 = 2e-5;
const WGPU_OCC_ABS_TOL: f32 = 2e-6;

fn max_diff(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    got.iter().zip(want).fold(0f32, |m, (g, w)| m.max((g - w).abs()))
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0f32, |m, x| m.max(x.abs()))
}

#[test]
fn burn_engine_on_wgpu_matches_official_outputs() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/syn-136x212-L2");
    let io = StateDict::from_safetensors_file(&dir.join("io.safetensors")).unwrap();
    let kind = match std::env::var("CSTR_WGPU_DEVICE").as_deref() {
        Ok("default") => DeviceKind::DefaultDevice,
        _ => DeviceKind::Cpu,
    };
    let device = Device::wgpu(kind);
    let model = Cstr::load(dir.join("weights.safetensors"), &device).unwrap();
    let image = |key: &str| {
        let t = io.get(key).unwrap();
        let s = &t.shape;
        Tensor::<4>::from_data(TensorData::new(t.data.clone(), [s[0], s[1], s[2], s[3]]), &device)
    };
    let start = std::time::Instant::now();
    let out = model.forward(image("left"), image("right")).unwrap();
    let host = |t: Tensor<3>| t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    let (disparity, occlusion, low) = (host(out.disparity), host(out.occlusion), host(out.disparity_low_res));
    eprintln!("wgpu forward pass: {:.2} s", start.elapsed().as_secs_f64());
    for (name, got, key) in
        [("disp_pred", &disparity, "disp_pred_f64"), ("disp_pred_low_res", &low, "disp_pred_low_res_f64")]
    {
        let want = &io.get(key).unwrap().data;
        let (diff, scale) = (max_diff(got, want), max_abs(want));
        eprintln!("wgpu {name}: max|Δ| = {diff:.3e}, max|ref| = {scale:.3e}, ratio {:.2e}", diff / scale);
        assert!(diff <= WGPU_REL_TOL * scale, "{name}: {diff:e} > {WGPU_REL_TOL:e} × {scale:e}");
    }
    let diff = max_diff(&occlusion, &io.get("occ_pred_f64").unwrap().data);
    eprintln!("wgpu occ_pred: max|Δ| = {diff:.3e}");
    assert!(diff <= WGPU_OCC_ABS_TOL, "occ_pred: {diff:e} > {WGPU_OCC_ABS_TOL:e}");
}
