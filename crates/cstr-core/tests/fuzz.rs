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
