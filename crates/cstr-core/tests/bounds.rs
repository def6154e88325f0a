//! The resource bounds of the readers of untrusted files (docs/reliability.md): a small file
//! that declares a huge size, count or depth is an error before anything of that size is
//! allocated. Each test builds such a file by hand.

use std::path::{Path, PathBuf};

use cstr_core::formats::{kitti, middlebury, npy, pfm, png};
use cstr_core::{Backend, Error, HostTensor, Model, StateDict};

fn scratch(name: &str, bytes: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cstr-bounds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

/// CRC-32 (IEEE), for the PNG chunks written by hand.
fn crc32(bytes: &[u8]) -> u32 {
    !bytes.iter().fold(!0u32, |crc, &b| {
        (0..8).fold(crc ^ b as u32, |c, _| if c & 1 == 1 { (c >> 1) ^ 0xEDB8_8320 } else { c >> 1 })
    })
}

/// A PNG whose header declares `width × height` pixels (8-bit gray when `depth` is 8, else
/// 16-bit) and whose one data chunk holds a single empty deflate block.
fn png_declaring(width: u32, height: u32, depth: u8) -> Vec<u8> {
    let chunk = |kind: &[u8], data: &[u8]| {
        let mut out = (data.len() as u32).to_be_bytes().to_vec();
        out.extend(kind);
        out.extend(data);
        out.extend(crc32(&[kind, data].concat()).to_be_bytes());
        out
    };
    let mut ihdr = width.to_be_bytes().to_vec();
    ihdr.extend(height.to_be_bytes());
    ihdr.extend([depth, 0, 0, 0, 0]);
    let mut bytes = b"\x89PNG\r\n\x1a\n".to_vec();
    bytes.extend(chunk(b"IHDR", &ihdr));
    bytes.extend(chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]));
    bytes.extend(chunk(b"IEND", &[]));
    bytes
}

#[test]
fn the_png_helper_writes_files_the_decoder_reads() {
    // The same construction at 1×1 only fails for its (empty) image data, not its header.
    let err = png::decode_limited(&png_declaring(1, 1, 8), None).unwrap_err();
    assert!(!err.contains("over the limit"), "{err}");
}

#[test]
fn an_image_declaring_60000_by_60000_pixels_is_refused_from_its_header() {
    let bytes = png_declaring(60_000, 60_000, 8);
    // The CLI's batch test feeds the committed copy to `predict`.
    let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/hostile/60000x60000.png");
    assert_eq!(std::fs::read(committed).unwrap(), bytes);
    let err = cstr_core::input::decode_rgb8(&bytes, Path::new("left.png")).unwrap_err().to_string();
    assert!(err.contains("left.png") && err.contains("60000x60000") && err.contains("over the limit"), "{err}");
    // One pixel over the limit is refused too; KITTI disparities and masks share the check.
    let over = png_declaring(1 << 13, (1 << 12) + 1, 16);
    let err = kitti::decode_disparity(&over, Path::new("disp.png")).unwrap_err().to_string();
    assert!(err.contains("8192x4097") && err.contains("over the limit"), "{err}");
    let err = middlebury::decode_mask(&png_declaring(1 << 16, 1 << 16, 8), Path::new("mask0nocc.png")).unwrap_err();
    assert!(err.to_string().contains("over the limit"), "{err}");
}

#[test]
fn pfm_and_npy_headers_declaring_huge_arrays_are_refused_before_allocating() {
    let err = pfm::decode(b"Pf\n100000 100000\n-1.0\n\0\0\0\0").unwrap_err();
    assert!(err.contains("needs 40000000000 data bytes, file has 4"), "{err}");
    let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (100000, 100000), }";
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend((header.len() as u16).to_le_bytes());
    bytes.extend(header.as_bytes());
    bytes.extend([0; 8]);
    let err = npy::decode(&bytes).unwrap_err();
    assert!(err.contains("needs 80000000000 data bytes, file has 8"), "{err}");
}

/// A safetensors file with one tensor entry written as `header`.
fn safetensors_with_header(header: &str, data: &[u8]) -> Vec<u8> {
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header.as_bytes());
    bytes.extend(data);
    bytes
}

#[test]
fn a_safetensors_tensor_declaring_more_than_its_bytes_is_refused() {
    let header = r#"{"w":{"dtype":"F32","shape":[1099511627776],"data_offsets":[0,4]}}"#;
    let err = StateDict::from_safetensors_bytes(&safetensors_with_header(header, &[0; 4]), Path::new("w.safetensors"));
    assert!(matches!(err, Err(Error::NotSafetensors { .. })), "{err:?}");
    let header_len_beyond_file = (100u64 << 30).to_le_bytes();
    let err = StateDict::from_safetensors_bytes(&header_len_beyond_file, Path::new("w.safetensors"));
    assert!(matches!(err, Err(Error::NotSafetensors { .. })), "{err:?}");
}

#[test]
fn a_tensor_name_claiming_a_far_transformer_layer_is_refused_before_building_it() {
    for index in ["1000000000", "18446744073709551615"] {
        let mut dict = StateDict::new();
        let key = format!("transformer.self_attn_layers.{index}.norm1.weight");
        dict.insert(key, HostTensor::new(vec![1], vec![0.0]));
        let err = Model::from_state_dict(&dict, Backend::Native).unwrap_err();
        assert!(
            matches!(&err, Error::BadWeights(m) if m.contains("layer 0 has no tensors") && m.contains(index)),
            "{err}"
        );
    }
}

#[test]
fn a_file_naming_a_thousand_empty_layers_is_refused_before_zero_filling_them() {
    // Each layer's missing tensors would be about 2.3 MiB of zeros: 2.3 GB from a few kilobytes.
    let mut dict = StateDict::new();
    for layer in 0..1000 {
        dict.insert(format!("transformer.self_attn_layers.{layer}.x"), HostTensor::new(vec![1], vec![0.0]));
    }
    let err = Model::from_state_dict(&dict, Backend::Native).unwrap_err();
    let Error::MissingTensors { keys } = &err else { panic!("{err}") };
    assert!(keys.last().unwrap().contains("listing stopped after 4194304 missing values"), "{keys:?}");
    assert!(keys.iter().any(|k| k.starts_with("backbone.in_conv.0.weight")), "{keys:?}");
}

/// A legacy (pre-zip) PyTorch checkpoint holding one f32 tensor `w` of `shape` and `stride` on a
/// storage of `storage` values, as `torch.save(..., _use_new_zipfile_serialization=False)`
/// lays it out: five pickles (magic number, protocol, system info, the dict, the storage
/// keys), then each storage's element count and bytes.
fn legacy_checkpoint(shape: &[u32], stride: &[u32], storage: &[f32]) -> Vec<u8> {
    let text = |s: &str| [b"X".as_slice(), &(s.len() as u32).to_le_bytes(), s.as_bytes()].concat();
    let int = |v: u32| [b"J".as_slice(), &v.to_le_bytes()].concat();
    let tuple = |values: &[u32]| [b"(".to_vec(), values.iter().flat_map(|&v| int(v)).collect(), b"t".to_vec()].concat();
    let mut out = b"\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19.".to_vec();
    out.extend(b"\x80\x02M\xe9\x03.");
    out.extend(b"\x80\x02}(");
    out.extend([text("protocol_version"), b"M\xe9\x03".to_vec(), text("little_endian"), b"\x88".to_vec()].concat());
    out.extend(
        [text("type_sizes"), b"}(".to_vec(), text("short"), b"K\x02".to_vec(), text("int"), b"K\x04".to_vec()].concat(),
    );
    out.extend([text("long"), b"K\x04uu.".to_vec()].concat());
    out.extend(b"\x80\x02}(");
    out.extend(text("w"));
    out.extend(b"ctorch._utils\n_rebuild_tensor_v2\n((");
    out.extend([text("storage"), b"ctorch\nFloatStorage\n".to_vec(), text("0"), text("cpu")].concat());
    out.extend(int(storage.len() as u32));
    out.extend(b"NtQK\x00");
    out.extend(tuple(shape));
    out.extend(tuple(stride));
    out.extend(b"\x89ccollections\nOrderedDict\n)RtRu.");
    out.extend(b"\x80\x02](");
    out.extend(text("0"));
    out.extend(b"e.");
    out.extend((storage.len() as u64).to_le_bytes());
    out.extend(storage.iter().flat_map(|v| v.to_le_bytes()));
    out
}

#[test]
fn the_legacy_helper_writes_checkpoints_the_converter_reads() {
    let path = scratch("legacy.pth", &legacy_checkpoint(&[2, 3], &[3, 1], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]));
    let (dict, _) = cstr_core::convert::read_checkpoint(&path).unwrap();
    assert_eq!(dict.get("w"), Some(&HostTensor::new(vec![2, 3], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0])));
}

#[test]
fn a_checkpoint_view_repeating_one_value_billions_of_times_is_refused_before_reading_it() {
    // 40000 × 40000 f32 with stride 0 is 6.4 GB from a 4-byte storage: under pytorch-reader's
    // own 10 GiB tensor limit, so the converter's bound is what refuses it.
    let bytes = legacy_checkpoint(&[40_000, 40_000], &[0, 0], &[1.0]);
    let path = scratch("broadcast.pth", &bytes);
    let err = cstr_core::convert::read_checkpoint(&path).unwrap_err().to_string();
    assert!(err.contains("broadcast.pth") && err.contains("declare 1600000000 elements"), "{err}");
    // A view within the bound (one element per 2 bytes of file) still converts.
    let path = scratch("small_broadcast.pth", &legacy_checkpoint(&[100], &[0], &[1.5]));
    assert_eq!(cstr_core::convert::read_checkpoint(&path).unwrap().0.get("w").unwrap().data, vec![1.5; 100]);
}

/// A legacy checkpoint whose dict pickle is replaced by `pickle` (which ends in `.`).
fn legacy_with_pickle(pickle: &[u8]) -> Vec<u8> {
    let good = legacy_checkpoint(&[1], &[1], &[0.0]);
    // The dict pickle is the fourth; the first three end at the third STOP of the sys-info pickle.
    let stops: Vec<usize> = good.iter().enumerate().filter(|(_, b)| **b == b'.').map(|(i, _)| i).take(3).collect();
    [&good[..=stops[2]], pickle].concat()
}

#[test]
fn a_checkpoint_pickle_nested_two_million_deep_is_refused_at_the_nesting_limit() {
    let pickle = [b"\x80\x02".to_vec(), vec![b']'; 2_000_000], vec![b'a'; 1_999_999], b".".to_vec()].concat();
    let path = scratch("deep.pth", &legacy_with_pickle(&pickle));
    let err = cstr_core::convert::read_checkpoint(&path).unwrap_err().to_string();
    assert!(err.contains("deep.pth") && err.contains("nesting exceeds 1000 levels"), "{err}");
}

#[test]
fn a_checkpoint_pickle_whose_memo_doubles_forty_times_is_refused() {
    // memo[i] = [memo[i-1], memo[i-1]]: 2^40 list nodes once copied out of the memo, from 400 bytes.
    let mut pickle = b"\x80\x02]q\x000".to_vec();
    for i in 1u8..=40 {
        pickle.extend([b']', b'(', b'h', i - 1, b'h', i - 1, b'e', b'q', i, b'0']);
    }
    pickle.extend([b'h', 40, b'.']);
    let path = scratch("memo.pth", &legacy_with_pickle(&pickle));
    let err = cstr_core::convert::read_checkpoint(&path).unwrap_err().to_string();
    assert!(err.contains("memo.pth") && err.contains("memo bomb"), "{err}");
}

/// A zip archive of stored entries, each `(name, declared size, bytes)`, CRC 0 ("no checksum",
/// as `torch.save(..., compute_crc32=False)` writes).
fn zip(entries: &[(&str, u32, &[u8])]) -> Vec<u8> {
    let (mut out, mut central) = (Vec::new(), Vec::new());
    let header = |sig: u32, name: &str, size: u32| {
        let mut h = sig.to_le_bytes().to_vec();
        if sig == 0x0201_4b50 {
            h.extend(20u16.to_le_bytes());
        }
        h.extend([20, 0, 0, 0, 0, 0, 0, 0, 0x21, 0, 0, 0, 0, 0]);
        h.extend(size.to_le_bytes());
        h.extend(size.to_le_bytes());
        h.extend((name.len() as u16).to_le_bytes());
        h.extend([0, 0]);
        h
    };
    for (name, size, bytes) in entries {
        let offset = out.len() as u32;
        out.extend(header(0x0403_4b50, name, *size));
        out.extend(name.as_bytes());
        out.extend(*bytes);
        central.extend(header(0x0201_4b50, name, *size));
        // comment length, disk number, internal and external attributes
        central.extend([0; 10]);
        central.extend(offset.to_le_bytes());
        central.extend(name.as_bytes());
    }
    let (cd_offset, cd_len, n) = (out.len() as u32, central.len() as u32, entries.len() as u16);
    out.extend(central);
    out.extend(0x0605_4b50u32.to_le_bytes());
    out.extend([0, 0, 0, 0]);
    out.extend(n.to_le_bytes());
    out.extend(n.to_le_bytes());
    out.extend(cd_len.to_le_bytes());
    out.extend(cd_offset.to_le_bytes());
    out.extend([0, 0]);
    out
}

#[test]
fn the_zip_helper_writes_archives_the_converter_opens() {
    // A plain pickle of an empty dict: opened, then refused for holding no tensors.
    let pickle = b"\x80\x02}.";
    let path = scratch("empty.pth", &zip(&[("archive/data.pkl", pickle.len() as u32, pickle)]));
    let err = cstr_core::convert::read_checkpoint(&path).unwrap_err().to_string();
    assert!(err.contains("no tensors found"), "{err}");
}

#[test]
fn a_zip_entry_declaring_a_pickle_larger_than_the_file_is_refused_before_reading_it() {
    let path = scratch("big_pickle.pth", &zip(&[("archive/data.pkl", 200 << 20, b"\x80\x02}.")]));
    let err = cstr_core::convert::read_checkpoint(&path).unwrap_err().to_string();
    let size = std::fs::metadata(&path).unwrap().len();
    assert!(
        err.contains("big_pickle.pth") && err.contains(&format!("declares 209715200 bytes, over the limit of {size}")),
        "{err}"
    );
}

/// The finding of the review: 10 MB of `EMPTY_LIST` opcodes deflate to a 10 KB file, which
/// took 1.7 GB and 45 s to parse before the pickle was bounded by the file's size.
#[test]
fn a_deflated_pickle_bomb_is_refused_before_it_is_inflated() {
    let mut archive = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    archive.start_file("archive/data.pkl", options).unwrap();
    std::io::Write::write_all(&mut archive, &[b"\x80\x02".as_slice(), &vec![b']'; 10_000_000], b"."].concat()).unwrap();
    let bytes = archive.finish().unwrap().into_inner();
    assert!(bytes.len() < 64 << 10, "{} bytes", bytes.len());
    let path = scratch("bomb.pth", &bytes);
    let err = cstr_core::convert::read_checkpoint(&path).unwrap_err().to_string();
    assert!(err.contains("bomb.pth") && err.contains("declares 10000003 bytes, over the limit"), "{err}");
}
