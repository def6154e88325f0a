//! Converting an official PyTorch checkpoint to the safetensors file the engine loads.
//!
//! Takes a training checkpoint (`torch.save` of `{'state_dict', 'optimizer', 'epoch', …}`) or a
//! bare state dict, zip or legacy format. The file is parsed by `pytorch-reader`, a pickle
//! *reader*: it builds data from the opcodes and never imports or calls Python code, so a
//! malicious `__reduce__` is read as an opaque object, not run. The weights are validated by
//! building the model before anything is written.

use std::path::{Path, PathBuf};

use pytorch_reader::{DType, PickleValue, PytorchReader};

use crate::backend::Backend;
use crate::error::{Error, Result};
use crate::formats::{check_writable, write_atomic};
use crate::predictor::Model;
use crate::weights::{HostTensor, StateDict};

/// The top-level key under which training checkpoints keep the model weights.
const STATE_DICT_KEY: &str = "state_dict";
/// `nn.DataParallel` prefixes every name with this.
const DATA_PARALLEL_PREFIX: &str = "module.";

/// What a conversion kept and what it left behind.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvertReport {
    pub source: PathBuf,
    pub num_layers: usize,
    pub num_parameters: usize,
    /// Tensors written to the safetensors file.
    pub kept_tensors: usize,
    /// Checkpoint entries not written: other top-level entries (optimizer state, epoch, …) and
    /// state-dict tensors inference does not use (`num_batches_tracked`, `transformer.norm`).
    pub dropped: Vec<String>,
}

fn bad_checkpoint(path: &Path, reason: impl ToString) -> Error {
    Error::BadCheckpoint { path: path.to_path_buf(), reason: reason.to_string() }
}

/// Top-level keys of the checkpoint, when its root is a dictionary.
fn top_level_keys(path: &Path) -> Result<Vec<String>> {
    let root = PytorchReader::read_pickle_data(path, None).map_err(|e| bad_checkpoint(path, e))?;
    Ok(match root {
        PickleValue::Dict(entries) => {
            let mut keys: Vec<String> = entries.into_keys().collect();
            keys.sort();
            keys
        }
        _ => Vec::new(),
    })
}

/// The dtypes converted to f32 (the others are listed as dropped, never read).
fn is_float(dtype: DType) -> bool {
    matches!(dtype, DType::F32 | DType::F64 | DType::F16 | DType::BF16)
}

fn to_f32(dtype: DType, bytes: &[u8]) -> Option<Vec<f32>> {
    // pytorch-reader hands bytes native-endian; every supported host is little-endian.
    let data = match dtype {
        DType::F32 => bytes.chunks_exact(4).map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]])).collect(),
        DType::F64 => bytes
            .chunks_exact(8)
            .map(|b| f64::from_ne_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32)
            .collect(),
        DType::F16 => bytes.chunks_exact(2).map(|b| half::f16::from_ne_bytes([b[0], b[1]]).to_f32()).collect(),
        DType::BF16 => bytes.chunks_exact(2).map(|b| half::bf16::from_ne_bytes([b[0], b[1]]).to_f32()).collect(),
        DType::I64
        | DType::I32
        | DType::I16
        | DType::I8
        | DType::U64
        | DType::U32
        | DType::U16
        | DType::U8
        | DType::Bool => {
            return None;
        }
    };
    Some(data)
}

/// How many float elements a checkpoint of `file_len` bytes may hold: one per 2 bytes of the
/// file, so f16/bf16 tensors stored once each, or f32 ones each read twice (views sharing a
/// storage). A tensor can be a view whose stride is 0, declaring up to `pytorch-reader`'s 10 GiB
/// from a few bytes of storage; this refuses it before its data is read, so that the state dict
/// never holds more than 2 bytes of f32 per byte of file.
fn max_float_elements(file_len: u64) -> u64 {
    file_len / 2
}

/// Refuses a checkpoint whose float tensors declare more elements than its size allows
/// ([`max_float_elements`]), before any of their data is read.
fn check_declared_size(path: &Path, file_len: u64, reader: &PytorchReader) -> Result<()> {
    let declared: u64 = reader
        .tensors()
        .values()
        .filter(|t| is_float(t.dtype()))
        .map(|t| t.num_elements() as u64)
        .fold(0, u64::saturating_add);
    let limit = max_float_elements(file_len);
    if declared > limit {
        return Err(bad_checkpoint(
            path,
            format!(
                "its float tensors declare {declared} elements, more than a {file_len}-byte file can hold \
                 ({limit}: a view that repeats its storage?)"
            ),
        ));
    }
    Ok(())
}

/// The most bytes the pickle of a zip checkpoint (`data.pkl`) may declare. CSTR's state dict
/// pickles to tens of kilobytes, a training checkpoint's (with the optimizer state) to a few
/// hundred. While it parses, pytorch-reader holds one value per opcode, about 170 bytes per
/// pickle byte (measured: 1.7 GB of RSS and 45 s under AddressSanitizer for 10 MB of
/// `EMPTY_LIST`), and a deflated entry can declare a thousand times its compressed size: a
/// 10 KB file did exactly that before this bound.
pub const MAX_PICKLE_BYTES: u64 = 4 << 20;

/// Refuses a zip checkpoint whose `data.pkl` declares more than [`MAX_PICKLE_BYTES`] or more
/// bytes than the whole file holds (`torch.save` stores its entries uncompressed), before it is
/// inflated. Not a zip archive (a legacy or TAR checkpoint, whose pickle is stored as is, or
/// no checkpoint at all): nothing to check here, pytorch-reader tells which.
fn check_zip_pickle(path: &Path, file: &std::fs::File, file_len: u64) -> Result<()> {
    let Ok(mut archive) = zip::ZipArchive::new(file) else { return Ok(()) };
    let limit = MAX_PICKLE_BYTES.min(file_len);
    for index in 0..archive.len() {
        let entry = archive.by_index_raw(index).map_err(|e| bad_checkpoint(path, e))?;
        let (name, size) = (entry.name().map_err(|e| bad_checkpoint(path, e))?, entry.size());
        if name.ends_with("data.pkl") && size > limit {
            return Err(bad_checkpoint(
                path,
                format!(
                    "its pickle `{name}` declares {size} bytes, over the limit of {limit} (the file's size or 4 MiB)"
                ),
            ));
        }
    }
    Ok(())
}

/// Reads the weights of a checkpoint into a state dict, listing the entries it passed over.
pub fn read_checkpoint(path: &Path) -> Result<(StateDict, Vec<String>)> {
    // A file that cannot be opened is an I/O error (not found, denied), not a bad checkpoint.
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    check_zip_pickle(path, &file, file_len)?;
    let top = top_level_keys(path)?;
    let is_training_checkpoint = top.iter().any(|k| k == STATE_DICT_KEY);
    let reader = if is_training_checkpoint {
        PytorchReader::with_top_level_key(path, STATE_DICT_KEY)
    } else {
        PytorchReader::new(path)
    }
    .map_err(|e| bad_checkpoint(path, e))?;
    check_declared_size(path, file_len, &reader)?;
    let mut dropped: Vec<String> =
        if is_training_checkpoint { top.into_iter().filter(|k| k != STATE_DICT_KEY).collect() } else { Vec::new() };
    let strip_prefix = !reader.is_empty() && reader.keys().iter().all(|k| k.starts_with(DATA_PARALLEL_PREFIX));
    let mut dict = StateDict::new();
    for (name, tensor) in reader.tensors() {
        let name = if strip_prefix { &name[DATA_PARALLEL_PREFIX.len()..] } else { name.as_str() };
        let shape = tensor.shape().to_vec();
        let bytes = tensor.read().map_err(|e| bad_checkpoint(path, e))?;
        match to_f32(tensor.dtype(), &bytes) {
            Some(data) if data.len() == shape.iter().product::<usize>() => {
                dict.insert(name, HostTensor::new(shape, data))
            }
            Some(_) => {
                return Err(bad_checkpoint(path, format!("tensor `{name}`: data does not match shape {shape:?}")));
            }
            None => dict.insert_non_float(name, format!("{:?}", tensor.dtype()), shape),
        }
    }
    if dict.is_empty() {
        return Err(bad_checkpoint(path, "no tensors found (neither a state dict nor a training checkpoint)"));
    }
    dropped.extend(dict.non_float().map(|(k, _)| k.clone()));
    dropped.extend(dict.tensors().map(|(k, _)| k.clone()).filter(|k| k.starts_with("transformer.norm.")));
    dropped.sort();
    Ok((dict, dropped))
}

/// Converts `src` (checkpoint) to `dst` (safetensors, f32). Nothing is written unless the
/// weights build a complete CSTR model.
pub fn convert_checkpoint(src: &Path, dst: &Path) -> Result<ConvertReport> {
    check_writable(dst)?;
    let (bytes, report) = convert_to_bytes(src)?;
    write_atomic(dst, &bytes)?;
    Ok(report)
}

/// What [`convert_checkpoint`] would write (the safetensors bytes), and its report, without
/// writing anything.
pub fn convert_to_bytes(src: &Path) -> Result<(Vec<u8>, ConvertReport)> {
    let (dict, dropped) = read_checkpoint(src)?;
    let model = Model::from_state_dict(&dict, Backend::default())?;
    let bytes = dict.to_safetensors_bytes()?;
    let written = StateDict::from_safetensors_bytes(&bytes, src)?;
    let report = ConvertReport {
        source: src.to_path_buf(),
        num_layers: model.num_layers(),
        num_parameters: written.num_parameters(),
        kept_tensors: written.len(),
        dropped,
    };
    Ok((bytes, report))
}
