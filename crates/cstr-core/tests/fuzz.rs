//! Bounded-time property fuzzing of every parser that reads untrusted bytes: random and
//! mutated inputs must give a value or an error, never a panic or a huge allocation.

use std::path::Path;

use cstr_core::formats::pfm;
use cstr_core::StateDict;
use proptest::prelude::*;

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 512,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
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
