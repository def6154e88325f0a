//! What each fuzz target runs on one input, in one place: the libFuzzer binaries
//! (`fuzz_targets/`) call these, and cstr-core's ordinary test suite replays the committed
//! findings and seeds through the same functions (`crates/cstr-core/tests/fuzz.rs` includes
//! this file), so that a regression test exercises exactly what the fuzzer did.
//!
//! Each function feeds the bytes to one reader of untrusted input and checks what an accepted
//! input promises; a panic, an out-of-bounds access, a hang or a huge allocation is a finding.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use cstr_core::batch::{Camera, pairs};
use cstr_core::formats::png::MAX_PIXELS;
use cstr_core::formats::{kitti, middlebury, npy, pfm};
use cstr_core::{Backend, Model, NormalizedImage, StateDict};

/// What a target runs on one input.
pub type Target = fn(&[u8]);

/// Every target by name, as `cargo fuzz list` gives them.
pub const TARGETS: [(&str, Target); 9] = [
    ("checkpoint", checkpoint),
    ("weights", weights),
    ("pfm", pfm),
    ("npy", npy),
    ("kitti_disparity", kitti_disparity),
    ("image", image),
    ("calib", calib),
    ("middlebury_mask", middlebury_mask),
    ("pair_list", pair_list),
];

/// `pytorch-reader` reads checkpoints from a path only, so each input is written to one file
/// per process (and thread, for the test harness), on tmpfs where there is one.
fn checkpoint_scratch() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    let dir = DIR.get_or_init(|| {
        let shm = Path::new("/dev/shm");
        if shm.is_dir() { shm.to_path_buf() } else { std::env::temp_dir() }
    });
    let thread = format!("{:?}", std::thread::current().id()).replace(|c: char| !c.is_ascii_alphanumeric(), "");
    dir.join(format!("cstr-fuzz-checkpoint-{}-{thread}.pth", std::process::id()))
}

/// The checkpoint converter (`cstr-cli convert`): a zip, TAR or legacy PyTorch container and its
/// pickle, through the model build to the safetensors bytes it would write.
pub fn checkpoint(bytes: &[u8]) {
    let path = checkpoint_scratch();
    std::fs::write(&path, bytes).expect("scratch file");
    let converted = cstr_core::convert::convert_to_bytes(&path);
    let _ = std::fs::remove_file(&path);
    if let Ok((safetensors, report)) = converted {
        let written = StateDict::from_safetensors_bytes(&safetensors, &path).expect("what it writes reads back");
        assert_eq!(written.len(), report.kept_tensors);
    }
}

/// The weights loader: a safetensors file (header, dtypes, shapes, offsets) through the native
/// model's construction (names, shapes, missing and unknown tensors, the layer count).
pub fn weights(bytes: &[u8]) {
    let Ok(dict) = StateDict::from_safetensors_bytes(bytes, Path::new("fuzz.safetensors")) else { return };
    for (_, tensor) in dict.tensors() {
        assert_eq!(tensor.data.len(), tensor.shape.iter().product::<usize>());
    }
    if let Ok(model) = Model::from_state_dict(&dict, Backend::Native) {
        assert!(model.num_layers() >= 1);
    }
}

/// PFM (Scene Flow and Middlebury ground truth).
pub fn pfm(bytes: &[u8]) {
    if let Ok(map) = pfm::decode(bytes) {
        assert_eq!(map.data.len(), map.width * map.height);
    }
}

/// NumPy `.npy` 2-D float arrays.
pub fn npy(bytes: &[u8]) {
    if let Ok(map) = npy::decode(bytes) {
        assert_eq!(map.data.len(), map.width * map.height);
    }
}

/// KITTI 16-bit disparity PNGs (`eval --dataset kitti2015`).
pub fn kitti_disparity(bytes: &[u8]) {
    if let Ok(gt) = kitti::decode_disparity(bytes, Path::new("disp_occ_0/fuzz.png")) {
        assert_eq!(gt.disparity.len(), gt.width * gt.height);
        assert_eq!(gt.valid.len(), gt.disparity.len());
    }
}

/// The input images (`predict`, `eval`, the wheel): PNG or JPEG decoding with its pixel limit,
/// then the network's normalised input. The first byte picks the file name's extension, the
/// format's hint where the bytes do not tell (0: `.png`, 1: `.jpg`, 2: none).
pub fn image(bytes: &[u8]) {
    let Some((&pick, bytes)) = bytes.split_first() else { return };
    let name = ["left.png", "left.jpg", "left"][pick as usize % 3];
    if let Ok(rgb) = cstr_core::input::decode_rgb8(bytes, Path::new(name)) {
        assert!(u64::from(rgb.width()) * u64::from(rgb.height()) <= MAX_PIXELS);
        let input = NormalizedImage::from_rgb8(&rgb);
        assert_eq!(input.data.len(), 3 * input.width * input.height);
    }
}

/// Calibration files: KITTI's (`P_rect_02:` or `P2:` rows) and Middlebury's `calib.txt`, each
/// parser on every input, and the detection `--calib` uses to tell them apart.
pub fn calib(bytes: &[u8]) {
    // `read_calib` reads the file as UTF-8 text: other bytes are an I/O error before parsing.
    let Ok(text) = std::str::from_utf8(bytes) else { return };
    if let Ok(camera) = kitti::parse_calib(text) {
        assert!(camera.focal > 0.0 && camera.baseline > 0.0);
    }
    if let Ok(calib) = middlebury::parse_calib(text) {
        assert!(calib.focal > 0.0 && calib.baseline > 0.0);
    }
    if let Ok(camera) = Camera::parse_calib(text, Path::new("calib.txt")) {
        assert!(camera.focal > 0.0 && camera.baseline > 0.0);
    }
}

/// Middlebury occlusion masks (`mask0nocc.png`: 8-bit gray, values 0, 128, 255).
pub fn middlebury_mask(bytes: &[u8]) {
    if let Ok((width, height, classes)) = middlebury::decode_mask(bytes, Path::new("mask0nocc.png")) {
        assert_eq!(classes.len(), width * height);
    }
}

/// Pair-list files (`predict --list`, `cstr_rs.ray`): `LEFT RIGHT` per line, comments, blank lines.
pub fn pair_list(bytes: &[u8]) {
    let Ok(text) = std::str::from_utf8(bytes) else { return };
    if let Ok(list) = pairs::parse_list(text, Path::new("lists/pairs.txt")) {
        assert!(!list.is_empty());
        let _ = pairs::check_unique_names(&list);
    }
}
