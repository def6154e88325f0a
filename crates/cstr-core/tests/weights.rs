//! Strict weight loading: every malformed state dict is refused with an error naming the key,
//! by the native loader and by the burn engine's (which asks by burn module paths and maps them
//! to the official names through its key table).

use std::path::{Path, PathBuf};

use cstr_core::{Backend, Error, HostTensor, Model, StateDict};

fn fixture_weights() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/syn-136x212-L2/weights.safetensors")
}

fn dict() -> StateDict {
    StateDict::from_safetensors_file(&fixture_weights()).unwrap()
}

/// Loads `d` on the native engine and, in builds with the burn engine, on it too; the two must
/// agree on the outcome.
fn load(d: &StateDict) -> Result<Model, Error> {
    let native = Model::from_state_dict(d, Backend::Native);
    #[cfg(feature = "burn")]
    {
        let burn = Model::from_state_dict(d, Backend::Flex);
        match (&native, &burn) {
            (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string(), "native and burn loaders disagree"),
            (Ok(a), Ok(b)) => assert_eq!(a.num_layers(), b.num_layers()),
            _ => panic!("native loader gave {:?}, burn loader {:?}", native.as_ref().err(), burn.as_ref().err()),
        }
    }
    native
}

/// Without the `burn` feature the burn backends are refused, naming the feature, before the
/// file is read; the native engine loads.
#[test]
#[cfg(not(feature = "burn"))]
fn a_build_without_burn_refuses_its_backends_naming_the_feature() {
    for backend in [Backend::Flex, Backend::NdArray] {
        assert!(!backend.is_built() && backend.missing_feature() == Some("burn"));
        let message = Model::load("no such file.safetensors", backend).unwrap_err().to_string();
        assert!(message.contains(&format!("the {backend} backend is not in this build")), "{message}");
        assert!(message.contains("`burn` cargo feature"), "{message}");
        assert!(Model::from_state_dict(&dict(), backend).is_err());
    }
    assert!(Backend::Native.is_built() && !Backend::Wgpu.is_built());
    assert!(Model::load(fixture_weights(), Backend::Native).is_ok());
}

#[test]
fn the_fixture_loads_with_its_layer_count() {
    let d = dict();
    assert_eq!(d.num_attention_layers().unwrap(), 2);
    assert_eq!(load(&d).unwrap().num_layers(), 2);
}

#[test]
fn a_missing_tensor_is_named_with_its_shape() {
    let mut d = dict();
    d.remove("regression_head.masknet.0.weight");
    match load(&d).unwrap_err() {
        Error::MissingTensor { key, expected } => {
            assert_eq!(key, "regression_head.masknet.0.weight");
            assert_eq!(expected, vec![256, 128, 3, 3]);
        }
        other => panic!("unexpected {other}"),
    }
}

#[test]
fn a_missing_batch_norm_statistic_is_named_by_its_official_key() {
    let mut d = dict();
    d.remove("backbone.in_conv.4.running_var");
    assert!(
        matches!(load(&d).unwrap_err(), Error::MissingTensor { key, .. } if key == "backbone.in_conv.4.running_var")
    );
}

#[test]
fn several_missing_tensors_are_all_listed() {
    let mut d = dict();
    d.remove("backbone.in_conv.0.weight");
    d.remove("tokenizer.up.1.convTrans.bias");
    let msg = load(&d).unwrap_err().to_string();
    assert!(msg.contains("backbone.in_conv.0.weight") && msg.contains("tokenizer.up.1.convTrans.bias"), "{msg}");
}

#[test]
fn an_unknown_tensor_is_refused() {
    let mut d = dict();
    d.insert("regression_head.extra.weight", HostTensor::new(vec![2], vec![0.0, 1.0]));
    assert!(matches!(load(&d).unwrap_err(), Error::UnknownTensor { key, .. } if key == "regression_head.extra.weight"));
}

#[test]
fn a_wrong_shape_names_both_shapes() {
    let mut d = dict();
    d.insert("transformer.cross_attn_layers.0.norm1.weight", HostTensor::new(vec![64], vec![1.0; 64]));
    let err = load(&d).unwrap_err();
    assert!(
        matches!(&err, Error::ShapeMismatch { expected, found, .. } if expected == &vec![128] && found == &vec![64])
    );
    assert!(err.to_string().contains("[64]") && err.to_string().contains("[128]"));
}

#[test]
fn an_integer_tensor_where_floats_belong_is_refused() {
    let mut d = dict();
    d.remove("regression_head.phi");
    d.insert_non_float("regression_head.phi", "I64", vec![]);
    assert!(matches!(load(&d).unwrap_err(), Error::BadDtype { key, .. } if key == "regression_head.phi"));
}

#[test]
fn unused_official_tensors_are_ignored() {
    let mut d = dict();
    d.insert("transformer.norm.weight", HostTensor::new(vec![128], vec![1.0; 128]));
    d.insert("transformer.norm.bias", HostTensor::new(vec![128], vec![0.0; 128]));
    assert!(load(&d).is_ok());
}

#[test]
fn half_precision_files_load_as_f32() {
    // Re-encode the fixture in f16 and bf16: the model loads and predicts close to f32.
    let d = dict();
    let f32_bytes = d.to_safetensors_bytes().unwrap();
    let st = safetensors::SafeTensors::deserialize(&f32_bytes).unwrap();
    for dtype in [safetensors::Dtype::F16, safetensors::Dtype::BF16] {
        let encoded: Vec<(String, Vec<usize>, Vec<u8>)> = st
            .tensors()
            .into_iter()
            .map(|(name, view)| {
                let bytes = view
                    .data()
                    .chunks_exact(4)
                    .flat_map(|b| {
                        let v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                        match dtype {
                            safetensors::Dtype::F16 => half::f16::from_f32(v).to_le_bytes(),
                            _ => half::bf16::from_f32(v).to_le_bytes(),
                        }
                    })
                    .collect();
                (name, view.shape().to_vec(), bytes)
            })
            .collect();
        let views: Vec<_> = encoded
            .iter()
            .map(|(n, s, b)| (n.clone(), safetensors::tensor::TensorView::new(dtype, s.clone(), b).unwrap()))
            .collect();
        let bytes = safetensors::serialize(views, None).unwrap();
        let half = StateDict::from_safetensors_bytes(&bytes, Path::new("mem")).unwrap();
        let key = "backbone.in_conv.0.weight";
        let (a, b) = (&d.get(key).unwrap().data, &half.get(key).unwrap().data);
        assert!(a.iter().zip(b.iter()).all(|(x, y)| (x - y).abs() <= 1e-2 * x.abs().max(1e-3)), "{dtype:?}");
        assert!(load(&half).is_ok(), "{dtype:?}");
    }
}

#[test]
fn garbage_and_truncated_files_are_not_safetensors() {
    let dir = std::env::temp_dir().join(format!("cstr-weights-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let garbage = dir.join("garbage.safetensors");
    std::fs::write(&garbage, b"definitely not a tensor file").unwrap();
    assert!(matches!(Model::load(&garbage, Backend::Native).unwrap_err(), Error::NotSafetensors { .. }));
    let bytes = std::fs::read(fixture_weights()).unwrap();
    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    assert!(matches!(Model::load(&truncated, Backend::Native).unwrap_err(), Error::NotSafetensors { .. }));
    let missing = dir.join("missing.safetensors");
    let err = Model::load(&missing, Backend::Native).unwrap_err();
    assert!(matches!(err, Error::Io { .. }) && err.to_string().contains("missing.safetensors"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_fixture_is_marked_random_on_both_loaders_and_a_rewrite_drops_the_marker() {
    let marker = cstr_core::weights::random_weights_marker(&std::fs::read(fixture_weights()).unwrap());
    let marker = marker.expect("the committed fixture carries the random-weights marker");
    assert!(marker.contains("syn-136x212-L2"), "{marker}");
    // Both loaders where the build has the burn engine (the aarch64 step builds without it).
    for backend in [Backend::Native, Backend::Flex].into_iter().filter(|b| b.is_built()) {
        let model = Model::load(fixture_weights(), backend).unwrap();
        assert_eq!(model.random_weights(), Some(marker.as_str()), "{backend}");
    }
    // The converter's writer: same tensors, no marker, and models of it say nothing.
    let bytes = dict().to_safetensors_bytes().unwrap();
    assert_eq!(cstr_core::weights::random_weights_marker(&bytes), None);
    let rewritten = StateDict::from_safetensors_bytes(&bytes, Path::new("rewritten")).unwrap();
    assert_eq!(rewritten.random_weights(), None);
    let original = dict();
    assert!(rewritten.tensors().count() > 300, "the model's tensors are all kept");
    for (key, tensor) in rewritten.tensors() {
        assert_eq!(original.get(key), Some(tensor), "{key}");
    }
    assert_eq!(Model::from_state_dict(&rewritten, Backend::Native).unwrap().random_weights(), None);
}
