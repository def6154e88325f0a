//! Bounded-time property fuzzing of every parser that reads untrusted bytes: random and
//! mutated inputs must give a value or an error, never a panic or a huge allocation.

use std::path::Path;

use std::path::PathBuf;

use cstr_core::StateDict;
use cstr_core::formats::{kitti, middlebury, npy, pfm};
use proptest::prelude::*;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// A per-process scratch file for parsers that read paths.
fn scratch_file(name: &str, bytes: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cstr-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

fn kitti_seed() -> Vec<u8> {
    kitti::encode_disparity(4, 3, &[0.0, 1.5, 2.25, 100.0, 0.0, 3.0, 7.5, 8.0, 9.0, 10.0, 11.0, 12.0]).unwrap()
}

const CALIB_SEED: &str = "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\ncam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\ndoffs=131.111\nbaseline=193.001\nwidth=2964\nheight=1988\nndisp=280\n";

fn config() -> ProptestConfig {
    ProptestConfig { cases: 512, failure_persistence: None, ..ProptestConfig::default() }
}

/// A valid PFM to mutate.
fn pfm_seed() -> Vec<u8> {
    pfm::encode(5, 3, &(0..15).map(|v| v as f32 * 0.5).collect::<Vec<_>>())
}

/// A valid safetensors file to mutate (the header carries shapes and offsets).
fn safetensors_seed() -> Vec<u8> {
    let mut dict = StateDict::new();
    dict.insert("a.weight", cstr_core::HostTensor::new(vec![2, 3], vec![1.0; 6]));
    dict.insert("b.bias", cstr_core::HostTensor::new(vec![4], vec![2.0; 4]));
    dict.to_safetensors_bytes().unwrap()
}

fn mutate(mut bytes: Vec<u8>, edits: &[(usize, u8)], cut: usize) -> Vec<u8> {
    for &(pos, value) in edits {
        if !bytes.is_empty() {
            let n = bytes.len();
            bytes[pos % n] = value;
        }
    }
    bytes.truncate(bytes.len().saturating_sub(cut));
    bytes
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn kitti_png_reader_never_panics_on_mutated_files(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6), cut in 0usize..60) {
        let path = scratch_file("kitti.png", &mutate(kitti_seed(), &edits, cut));
        if let Ok(gt) = kitti::read_disparity(&path) {
            prop_assert_eq!(gt.disparity.len(), gt.width * gt.height);
        }
        let _ = middlebury::read_mask(&path);
    }

    #[test]
    fn npy_decode_never_panics_on_mutated_files(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6), cut in 0usize..60) {
        let seed = npy::encode(3, 2, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        if let Ok(img) = npy::decode(&mutate(seed, &edits, cut)) {
            prop_assert_eq!(img.data.len(), img.width * img.height);
        }
    }

    #[test]
    fn calib_parser_never_panics(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..8), cut in 0usize..200) {
        let bytes = mutate(CALIB_SEED.as_bytes().to_vec(), &edits, cut);
        let _ = middlebury::parse_calib(&String::from_utf8_lossy(&bytes));
    }

    #[test]
    fn checkpoint_reader_never_panics_on_mutated_checkpoints(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..4), cut in 0usize..300, which in 0usize..3) {
        let name = ["dtypes.pth", "not_cstr.pth", "malicious.pth.tar"][which];
        let seed = std::fs::read(fixtures().join("checkpoints").join(name)).unwrap();
        let path = scratch_file(&format!("fuzz-{which}.pth"), &mutate(seed, &edits, cut));
        let _ = cstr_core::convert::read_checkpoint(&path);
    }

    #[test]
    fn pfm_decode_never_panics_on_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        let _ = pfm::decode(&bytes);
    }

    #[test]
    fn pfm_decode_never_panics_on_mutated_files(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6), cut in 0usize..80) {
        let bytes = mutate(pfm_seed(), &edits, cut);
        if let Ok(img) = pfm::decode(&bytes) {
            prop_assert_eq!(img.data.len(), img.width * img.height);
        }
    }

    #[test]
    fn pfm_headers_claiming_huge_sizes_are_refused(w in 1u64..u64::MAX, h in 1u64..u64::MAX) {
        let bytes = format!("Pf\n{w} {h}\n-1.0\n").into_bytes();
        // No body: every positive size must be refused before width·height floats are allocated.
        prop_assert!(pfm::decode(&bytes).is_err());
    }

    #[test]
    fn safetensors_parse_never_panics_on_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        let _ = StateDict::from_safetensors_bytes(&bytes, Path::new("fuzz"));
    }

    #[test]
    fn safetensors_parse_never_panics_on_mutated_files(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6), cut in 0usize..40) {
        let bytes = mutate(safetensors_seed(), &edits, cut);
        if let Ok(dict) = StateDict::from_safetensors_bytes(&bytes, Path::new("fuzz")) {
            for (_, t) in dict.tensors() {
                prop_assert_eq!(t.data.len(), t.shape.iter().product::<usize>());
            }
        }
    }
}

#[test]
fn a_safetensors_header_length_beyond_the_file_is_an_error() {
    let mut bytes = (u64::MAX / 2).to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{}");
    assert!(StateDict::from_safetensors_bytes(&bytes, Path::new("fuzz")).is_err());
}

/// The libFuzzer targets' bodies (fuzz/src/lib.rs): the replays below run exactly what the
/// fuzzer ran.
#[path = "../../../fuzz/src/lib.rs"]
mod targets;

fn seeds() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/seeds")
}

/// Every committed fuzz finding (tests/fixtures/fuzz/<target>/, each the minimised input of a
/// fixed bug; docs/reliability.md lists them) and every seed (fuzz/seeds/<target>/) goes through
/// its target without a panic.
#[test]
fn fuzz_findings_and_seeds_replay_without_a_panic() {
    let mut replayed = 0;
    for (target, run) in targets::TARGETS {
        for root in [fixtures().join("fuzz"), seeds()] {
            let Ok(entries) = std::fs::read_dir(root.join(target)) else { continue };
            for entry in entries {
                let path = entry.unwrap().path();
                let bytes = std::fs::read(&path).unwrap();
                let outcome = std::panic::catch_unwind(|| run(&bytes));
                assert!(outcome.is_ok(), "{target}: {} panics", path.display());
                replayed += 1;
            }
        }
    }
    assert!(replayed >= 24, "only {replayed} inputs found under {}", seeds().display());
}

fn seed(target: &str, name: &str) -> Vec<u8> {
    std::fs::read(seeds().join(target).join(name)).unwrap()
}

/// The seeds (written by fuzz/make_seeds.py) are what their names say: files each reader
/// accepts, and a few it refuses for a stated reason, so that the fuzzer starts past the
/// first checks.
#[test]
fn the_fuzz_seeds_are_read_as_their_formats() {
    for name in ["batch_norm_f32", "batch_norm_f16", "batch_norm_bf16"] {
        let dict = StateDict::from_safetensors_bytes(&seed("weights", &format!("{name}.safetensors")), Path::new(name));
        assert_eq!(
            dict.unwrap().get("backbone.in_conv.1.running_var").unwrap().data[3],
            if name.ends_with("f32") { 1.5 } else { 3.0 }
        );
    }
    let layers =
        StateDict::from_safetensors_bytes(&seed("weights", "layers.safetensors"), Path::new("layers")).unwrap();
    assert_eq!(layers.num_attention_layers().unwrap(), 2);

    for (name, size) in [("rgb8.png", (8, 6)), ("gray8.png", (4, 3)), ("gray16.png", (3, 2)), ("gray.jpg", (8, 8))] {
        let bytes = seed("image", name);
        let rgb = cstr_core::input::decode_rgb8(&bytes[1..], Path::new(name)).unwrap();
        assert_eq!((rgb.width(), rgb.height()), size, "{name}");
    }
    let gt = kitti::decode_disparity(&seed("kitti_disparity", "disp_occ.png"), Path::new("d.png")).unwrap();
    assert_eq!(gt.disparity[..4], [0.0, 1.5, 2.25, 100.0]);
    let err = kitti::decode_disparity(&seed("kitti_disparity", "gray8.png"), Path::new("d.png")).unwrap_err();
    assert!(err.to_string().contains("16-bit"), "{err}");
    let (w, h, classes) =
        middlebury::decode_mask(&seed("middlebury_mask", "mask0nocc.png"), Path::new("m.png")).unwrap();
    assert_eq!((w, h, classes[1]), (3, 2, middlebury::MaskClass::Occluded));
    assert!(middlebury::decode_mask(&seed("middlebury_mask", "gray16.png"), Path::new("m.png")).is_err());

    for name in ["kitti_calib_cam_to_cam.txt", "kitti_object_calib.txt", "middlebury_calib.txt"] {
        let text = String::from_utf8(seed("calib", name)).unwrap();
        let camera = cstr_core::batch::Camera::parse_calib(&text, Path::new(name)).unwrap();
        assert!(camera.focal > 700.0, "{name}: {camera:?}");
    }
    let list = cstr_core::batch::pairs::parse_list(
        &String::from_utf8(seed("pair_list", "pairs.txt")).unwrap(),
        Path::new("lists/pairs.txt"),
    );
    assert_eq!(list.unwrap().len(), 3);
    let duplicates = String::from_utf8(seed("pair_list", "duplicates.txt")).unwrap();
    let duplicates = cstr_core::batch::pairs::parse_list(&duplicates, Path::new("lists/pairs.txt")).unwrap();
    assert!(cstr_core::batch::pairs::check_unique_names(&duplicates).is_err());

    assert_eq!(pfm::decode(&seed("pfm", "gray_le.pfm")).unwrap().data.len(), 15);
    // 2×2, three channels, big-endian, rows bottom-up: the first channel of each pixel, top row first.
    assert_eq!(pfm::decode(&seed("pfm", "rgb_be.pfm")).unwrap().data, [1.5, 2.25, 0.0, 0.75]);
    assert_eq!(npy::decode(&seed("npy", "f4.npy")).unwrap().data, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    assert_eq!(npy::decode(&seed("npy", "f8_be.npy")).unwrap().data, [1.5, -2.0]);
    for name in ["dtypes.pth", "not_cstr.pth", "malicious.pth.tar"] {
        let (dict, _) = cstr_core::convert::read_checkpoint(&seeds().join("checkpoint").join(name)).unwrap();
        assert!(!dict.is_empty(), "{name}");
    }
}

/// Found by the `image` target: a 137-byte JPEG whose frame header declares 65288 × 248 pixels,
/// which the decoder padded out to 16 Mpx (over 10 s under AddressSanitizer). Refused now
/// from its header: no file that small holds that many pixels.
#[test]
fn a_truncated_jpeg_declaring_16_megapixels_is_refused_from_its_header() {
    let bytes = std::fs::read(fixtures().join("fuzz/image/timeout-jpeg-65288x248-in-137-bytes")).unwrap();
    let err = cstr_core::input::decode_rgb8(&bytes[1..], Path::new("left.jpg")).unwrap_err().to_string();
    assert!(err.contains("left.jpg") && err.contains("65288x248 pixels cannot be held in 136 bytes"), "{err}");
}
