//! Parity with the official CSTR forward pass, stage by stage and end to end, on both backends.
//!
//! Fixtures: `tests/fixtures/syn-136x212-L2` (committed) and, when the folder exists, every set
//! in `../shared/golden`. Each holds seeded random weights, the inputs, the official fp32
//! intermediates and the outputs of the same weights run in float64.
//!
//! Tolerances: final outputs are held to the project's bar against the f64 truth
//! (max|Δ| ≤ 1e-5·max|ref| for both disparities, ≤ 1e-5 for occlusion). Intermediates are
//! compared with the official *fp32* dumps, whose own rounding differs from ours (different
//! summation orders in convolutions and matmuls, BatchNorm folded into weights), so they get
//! 1e-4·max|ref|: far below any real bug, far above fp32 reordering noise.

use std::path::{Path, PathBuf};

use cstr_core::model::Trace;
use cstr_core::{Backend, Bf16Dot, Isa, Level, Model, NormalizedImage, Precision, StateDict};

const OUTPUT_REL_TOL: f32 = 1e-5;
const OCCLUSION_ABS_TOL: f32 = 1e-5;
const STAGE_REL_TOL: f32 = 1e-4;
/// bf16 bounds, set at about twice the worst measured on the three sets when bf16 landed
/// (logits 1.5e-2; disparity mean 1.3 px and 25 % of pixels over 1 px; occlusion mean
/// 4.7e-4). The Winograd convolutions moved the f32 inputs by ~1e-7 and these figures with
/// them (now logits 1.6e-2; disparity 1.45 px and 31 %; occlusion 6.8e-4, all on
/// syn-136x212-L2): these weights are random, so their attention is nearly flat and small
/// changes move the argmax. Trained weights, with peaked attention, should deviate less, but
/// none are available to measure.
const BF16_LOGITS_REL: f32 = 3e-2;
const BF16_DISPARITY_MEAN_PX: f64 = 3.0;
const BF16_DISPARITY_BAD_SHARE: f64 = 0.5;
const BF16_OCCLUSION_MEAN: f64 = 1e-3;

fn fixture_sets() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut sets = vec![root.join("tests/fixtures/syn-136x212-L2")];
    let shared = root.join("../../../shared/golden");
    match std::fs::read_dir(&shared) {
        Ok(entries) => {
            let mut extra: Vec<PathBuf> = entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join("io.safetensors").is_file())
                .filter(|p| !sets.iter().any(|s| s.file_name() == p.file_name()))
                .collect();
            extra.sort();
            sets.extend(extra);
        }
        Err(_) => eprintln!("note: {} not found; checking the committed fixture only", shared.display()),
    }
    sets
}

struct Golden {
    io: StateDict,
}

impl Golden {
    fn load(dir: &Path) -> Self {
        Self { io: StateDict::from_safetensors_file(&dir.join("io.safetensors")).expect("io.safetensors") }
    }

    fn get(&self, key: &str) -> &[f32] {
        &self.io.get(key).unwrap_or_else(|| panic!("fixture lacks {key}")).data
    }

    fn shape(&self, key: &str) -> &[usize] {
        &self.io.get(key).unwrap().shape
    }

    fn image(&self, key: &str) -> NormalizedImage {
        let s = self.shape(key);
        NormalizedImage::from_normalized(self.get(key).to_vec(), s[3], s[2]).unwrap()
    }
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().filter(|x| x.is_finite()).fold(0f32, |m, x| m.max(x.abs()))
}

/// Max |got − want| over finite entries; the positions of non-finite entries must agree.
fn max_diff(name: &str, got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len(), "{name}: length");
    let mut worst = 0f32;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if w.is_finite() {
            assert!(g.is_finite(), "{name}[{i}]: got {g}, want {w}");
            worst = worst.max((g - w).abs());
        } else {
            assert_eq!(g, w, "{name}[{i}]: non-finite mismatch");
        }
    }
    worst
}

fn assert_rel(set: &str, name: &str, got: &[f32], want: &[f32], tol: f32) {
    let (diff, scale) = (max_diff(name, got, want), max_abs(want));
    eprintln!("{set} {name}: max|Δ| = {diff:.3e}, max|ref| = {scale:.3e}, ratio {:.2e}", diff / scale);
    assert!(diff <= tol * scale, "{set} {name}: max|Δ| {diff:e} > {tol:e} × {scale:e}");
}

fn assert_abs(set: &str, name: &str, got: &[f32], want: &[f32], tol: f32) {
    let diff = max_diff(name, got, want);
    eprintln!("{set} {name}: max|Δ| = {diff:.3e}");
    assert!(diff <= tol, "{set} {name}: max|Δ| {diff:e} > {tol:e}");
}

fn check_stages(set: &str, g: &Golden, t: &Trace) {
    for (i, got) in t.backbone.iter().enumerate() {
        assert_rel(set, &format!("backbone.{i}"), got, g.get(&format!("backbone.{i}")), STAGE_REL_TOL);
    }
    assert_rel(set, "tokens", &t.tokens, g.get("tokens"), STAGE_REL_TOL);
    assert_rel(set, "tokens_ctx", &t.tokens_ctx, g.get("tokens_ctx"), STAGE_REL_TOL);
    // The official encodings take sin/cos of f32 arguments up to w−1: their own error is about
    // one ulp of the argument (4e-6 at 53). Ours are computed in f64 and rounded once.
    for key in ["pos_x", "pos_y", "pos_x_ctx"] {
        let got = match key {
            "pos_x" => &t.pos_x,
            "pos_y" => &t.pos_y,
            _ => &t.pos_x_ctx,
        };
        assert_abs(set, key, got, g.get(key), 2e-5);
    }
    assert_rel(set, "attn_raw", &t.attn_raw, g.get("attn_raw"), STAGE_REL_TOL);
    assert_abs(set, "attn_ot", &t.attn_ot, g.get("attn_ot"), 1e-4);
    assert_rel(set, "upsample_mask", &t.upsample_mask, g.get("upsample_mask"), STAGE_REL_TOL);
}

/// One set on `backend`, its kernels at `isa` (`None`: the default level).
/// Whether [`check_set`] also runs the pass from the PNGs: once per set and engine is enough
/// (the PNGs' normalisation is checked against the official inputs at every level, and the
/// levels' kernels are checked by the pass from the official tensors), and under QEMU each
/// forward pass costs minutes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FromPng {
    Also,
    Skip,
}

fn check_set(dir: &Path, backend: Backend, isa: Option<Isa>, from_png: FromPng) {
    let level = isa.map_or(String::new(), |isa| format!(" {isa}"));
    let set = format!("{}[{backend}{level}]", dir.file_name().unwrap().to_string_lossy());
    let model = Model::load(dir.join("weights.safetensors"), backend).expect("weights load");
    let model = match isa {
        Some(isa) => model.with_isa(isa.level()).expect("an available level"),
        None => model,
    };
    check_model(dir, &set, &model, from_png);
}

/// One set through a loaded `model`, named `set` in the messages.
fn check_model(dir: &Path, set: &str, model: &Model, from_png: FromPng) {
    let (set, backend) = (set.to_string(), model.backend());
    let g = Golden::load(dir);

    // The PNGs normalise to the official input tensors.
    let left_png = NormalizedImage::from_image(&image::open(dir.join("left.png")).unwrap());
    let right_png = NormalizedImage::from_image(&image::open(dir.join("right.png")).unwrap());
    assert_abs(&set, "left", &left_png.data, g.get("left"), 1e-6);
    assert_abs(&set, "right", &right_png.data, g.get("right"), 1e-6);

    let (pred, trace) = model.trace_normalized(&g.image("left"), &g.image("right")).unwrap();
    // The engine that ran is the one asked for: flex and ndarray run the burn engine.
    assert_eq!(pred.engine, backend, "{set}: computed by the wrong engine");
    check_stages(&set, &g, &trace);
    assert_rel(&set, "disp_pred_low_res", &pred.disparity_low_res, g.get("disp_pred_low_res_f64"), OUTPUT_REL_TOL);
    assert_rel(&set, "disp_pred", &pred.disparity, g.get("disp_pred_f64"), OUTPUT_REL_TOL);
    assert_abs(&set, "occ_pred", &pred.occlusion, g.get("occ_pred_f64"), OCCLUSION_ABS_TOL);

    if from_png == FromPng::Skip {
        return;
    }
    // End to end from the PNGs gives the same result as from the official tensors.
    let from_png = model.predict_normalized(&left_png, &right_png).unwrap();
    assert_rel(&set, "disp_pred (png)", &from_png.disparity, g.get("disp_pred_f64"), OUTPUT_REL_TOL);
    assert_abs(&set, "occ_pred (png)", &from_png.occlusion, g.get("occ_pred_f64"), OCCLUSION_ABS_TOL);
}

/// Where `CSTR_GOLDEN_FIXTURE_ONLY_AT` (comma-separated levels and bf16 paths) asks for the
/// committed fixture alone: at a level named there the f32 sets check it alone, from the
/// official tensors only, and on a bf16 path named there (`neon-bf16`, `avx512-bf16`,
/// `amx-bf16`) so do the bf16 bounds. `scripts/test-aarch64.sh` names `portable` and
/// `neon-bf16`: under QEMU a forward pass costs minutes; the portable kernels are the same
/// source that every x86 run checks on every set, and `neon` f32, the code only aarch64 runs,
/// still checks them all. A name that is neither fails the test rather than quietly checking
/// less.
struct FixtureOnly {
    levels: Vec<Level>,
    bf16_paths: Vec<String>,
}

fn fixture_only() -> FixtureOnly {
    const VAR: &str = "CSTR_GOLDEN_FIXTURE_ONLY_AT";
    const BF16_PATHS: [Bf16Dot; 3] = [Bf16Dot::Avx512Bf16, Bf16Dot::Amx, Bf16Dot::NeonBf16];
    let value = std::env::var(VAR).unwrap_or_default();
    let mut only = FixtureOnly { levels: Vec::new(), bf16_paths: Vec::new() };
    for name in value.split(',').map(str::trim).filter(|name| !name.is_empty()) {
        if BF16_PATHS.iter().any(|path| path.name() == name) {
            only.bf16_paths.push(name.to_string());
        } else {
            only.levels.push(name.parse().unwrap_or_else(|e| panic!("{VAR}={value}: {e} (nor a bf16 path)")));
        }
    }
    only
}

/// Every set on `backend` with its host kernels at every instruction-set level this CPU has
/// (capped by `CSTR_ISA`), the pass from the PNGs at the first.
fn check_every_level(backend: Backend) {
    let fixture_only = fixture_only().levels;
    for (i, isa) in Isa::available().into_iter().enumerate() {
        let mut from_png = if i == 0 { FromPng::Also } else { FromPng::Skip };
        let mut sets = fixture_sets();
        if fixture_only.contains(&isa.level()) {
            eprintln!(
                "note: {backend} {isa}: the committed fixture only, from the official tensors (CSTR_GOLDEN_FIXTURE_ONLY_AT)"
            );
            sets.truncate(1);
            from_png = FromPng::Skip;
        }
        for dir in sets {
            check_set(&dir, backend, Some(isa), from_png);
        }
    }
}

#[test]
fn golden_sets_match_official_on_native() {
    check_every_level(Backend::Native);
}

/// The burn engine's custom operations on the host kernels at every level this CPU has.
#[test]
#[cfg(feature = "burn")]
fn golden_sets_match_official_on_flex() {
    check_every_level(Backend::Flex);
}

/// Every step in burn operations: what the burn engine runs on a device without host kernels.
#[test]
#[cfg(feature = "burn")]
fn golden_sets_match_official_on_flex_with_burn_ops_only() {
    check_burn_ops_only(Backend::Flex);
}

#[test]
#[cfg(feature = "burn")]
fn golden_sets_match_official_on_ndarray() {
    for dir in fixture_sets() {
        check_set(&dir, Backend::NdArray, None, FromPng::Also);
    }
}

#[test]
#[cfg(feature = "burn")]
fn golden_sets_match_official_on_ndarray_with_burn_ops_only() {
    check_burn_ops_only(Backend::NdArray);
}

#[cfg(feature = "burn")]
fn check_burn_ops_only(backend: Backend) {
    use cstr_core::burn_engine::ops::CustomOps;
    for dir in fixture_sets() {
        let set = format!("{}[{backend}, burn ops only]", dir.file_name().unwrap().to_string_lossy());
        let model = Model::load(dir.join("weights.safetensors"), backend).unwrap();
        let model = model.with_custom_ops(CustomOps::BurnOps).unwrap();
        assert_eq!(model.isa(), None, "{set}: burn ops only run no host kernel");
        check_model(&dir, &set, &model, FromPng::Skip);
    }
}

/// Deviation of `got` from `want`: (mean |Δ|, share of entries with |Δ| > `bad`, max |Δ|).
fn deviation(got: &[f32], want: &[f32], bad: f32) -> (f64, f64, f32) {
    let diffs: Vec<f32> = got.iter().zip(want).map(|(g, w)| (g - w).abs()).collect();
    let mean = diffs.iter().map(|&d| d as f64).sum::<f64>() / diffs.len() as f64;
    let share = diffs.iter().filter(|&&d| d > bad).count() as f64 / diffs.len() as f64;
    (mean, share, diffs.iter().copied().fold(0.0, f32::max))
}

/// bf16 is not held to the parity bar: its projections round inputs and weights to 8-bit
/// mantissas (relative error up to 2^-9 each). It is held to bounds on the deviation from the
/// f64 truth that are loose for that rounding and far below what a wrong product gives (a
/// transposed or shifted weight moves most pixels by many pixels); the logits' deviation is
/// also bounded, and must be non-zero, which shows that the bf16 path ran.
#[test]
fn bf16_precision_stays_close_to_official_outputs() {
    if !Precision::Bf16.is_supported() {
        eprintln!("skipped: this CPU has no bf16 dot product (AVX512-BF16, AMX-BF16 or FEAT_BF16)");
        return;
    }
    // Every bf16 path this CPU has (an AMX machine also runs AVX512-BF16 at `avx512`).
    let levels: Vec<Isa> = Isa::available().into_iter().filter(|isa| Precision::Bf16.runs_at(*isa)).collect();
    let fixture_only = fixture_only().bf16_paths;
    for isa in levels {
        let path = isa.bf16_dot().expect("a bf16 level");
        let mut sets = fixture_sets();
        if fixture_only.iter().any(|name| name == path.name()) {
            eprintln!("note: bf16 {path}: the committed fixture only (CSTR_GOLDEN_FIXTURE_ONLY_AT)");
            sets.truncate(1);
        }
        for dir in sets {
            check_bf16_set(&dir, isa);
        }
    }
}

/// One set's bf16 outputs on `isa`'s bf16 path against the official float64 ones.
fn check_bf16_set(dir: &Path, isa: Isa) {
    let path = isa.bf16_dot().expect("a bf16 level");
    let set = format!("{}[bf16 {path}]", dir.file_name().unwrap().to_string_lossy());
    let g = Golden::load(dir);
    let model = Model::load(dir.join("weights.safetensors"), Backend::Native)
        .unwrap()
        .with_isa(isa.level())
        .unwrap()
        .with_precision(Precision::Bf16)
        .unwrap();
    assert_eq!(model.precision(), Precision::Bf16);
    let (pred, trace) = model.trace_normalized(&g.image("left"), &g.image("right")).unwrap();
    let logits = max_diff("attn_raw", &trace.attn_raw, g.get("attn_raw")) / max_abs(g.get("attn_raw"));
    let (d_mean, d_bad, d_max) = deviation(&pred.disparity, g.get("disp_pred_f64"), 1.0);
    let (o_mean, o_bad, o_max) = deviation(&pred.occlusion, g.get("occ_pred_f64"), 0.1);
    eprintln!(
        "{set}: logits max|Δ|/max|ref| {logits:.2e}; disparity mean|Δ| {d_mean:.3e} px, >1 px {:.3}%, max {d_max:.3e}; occlusion mean|Δ| {o_mean:.3e}, >0.1 {:.3}%, max {o_max:.3e}",
        d_bad * 100.0,
        o_bad * 100.0
    );
    assert!(logits > 0.0 && logits < BF16_LOGITS_REL, "{set}: logits deviate by {logits:e}");
    assert!(
        d_mean < BF16_DISPARITY_MEAN_PX && d_bad < BF16_DISPARITY_BAD_SHARE,
        "{set}: disparity mean |Δ| {d_mean} px, {d_bad} over 1 px"
    );
    assert!(o_mean < BF16_OCCLUSION_MEAN, "{set}: occlusion mean |Δ| {o_mean}");
}

/// The burn engine as a burn user calls it (`[B, 3, H, W]` tensors in, tensors out), with a
/// budget so small that every row of the last layer is its own OT chunk and the context
/// adjustment runs in bands of 18 rows: the same outputs, held to the same bars.
#[test]
#[cfg(feature = "burn")]
fn burn_engine_on_its_own_in_the_smallest_chunks_matches_official() {
    use burn::tensor::{Device, Tensor, TensorData};
    use cstr_core::burn_engine::Cstr;
    use cstr_core::burn_engine::ops::CustomOps;

    let dir = fixture_sets().remove(0);
    let g = Golden::load(&dir);
    let device = Device::flex();
    // The chunks bound the burn ops' logits and the host kernels' token buffers: both forms.
    for ops in [CustomOps::BurnOps, CustomOps::Host(Isa::detected())] {
        let model =
            Cstr::load(dir.join("weights.safetensors"), &device).unwrap().with_chunk_budget(1).with_custom_ops(ops);
        assert_eq!(model.custom_ops(), ops);
        let image = |key: &str| {
            let s = g.shape(key);
            Tensor::<4>::from_data(TensorData::new(g.get(key).to_vec(), [s[0], s[1], s[2], s[3]]), &device)
        };
        let out = model.forward(image("left"), image("right")).unwrap();
        let (h, w) = (g.shape("left")[2], g.shape("left")[3]);
        assert_eq!(out.disparity.dims(), [1, h, w]);
        assert_eq!(out.occlusion.dims(), [1, h, w]);
        assert_eq!(out.disparity_low_res.dims(), [1, h.div_ceil(4), w.div_ceil(4)]);
        let host = |t: Tensor<3>| t.into_data().try_into_vec::<f32>().unwrap();
        let set = format!("syn-136x212-L2[burn, {ops:?}, 1-byte budget]");
        let low = host(out.disparity_low_res);
        assert_rel(&set, "disp_pred_low_res", &low, g.get("disp_pred_low_res_f64"), OUTPUT_REL_TOL);
        assert_rel(&set, "disp_pred", &host(out.disparity), g.get("disp_pred_f64"), OUTPUT_REL_TOL);
        assert_abs(&set, "occ_pred", &host(out.occlusion), g.get("occ_pred_f64"), OCCLUSION_ABS_TOL);
    }
}
