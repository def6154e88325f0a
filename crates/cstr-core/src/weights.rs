//! Weights in the official PyTorch state-dict layout, read from safetensors (or, for conversion,
//! from a PyTorch checkpoint), and a strict "taker" that hands them to the model constructors.
//!
//! Every tensor the model needs is taken by its official name with the shape the architecture
//! implies. At the end the taker checks that nothing was missing and nothing unknown was left:
//! a checkpoint from another model must never load "mostly".

use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use crate::error::{Error, Result};

/// A float tensor on the host, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl HostTensor {
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Self { shape, data }
    }
}

/// Tensors that are in the official state dict but take no part in inference.
fn is_ignored(key: &str) -> bool {
    key.ends_with(".num_batches_tracked") || key == "transformer.norm.weight" || key == "transformer.norm.bias"
}

/// The safetensors metadata key (`__metadata__`) that marks weights of random values, such as
/// the committed test fixture's: its value says where they come from. Loading such weights
/// warns (CLI on stderr, Python through `warnings`), so that nobody takes their output for
/// depth. Nothing in this crate writes it: converted checkpoints never carry it.
pub const RANDOM_WEIGHTS_KEY: &str = "cstr_rs.random_weights";

/// The text of the random-weights marker in a safetensors file's metadata, if it has one.
/// `None` too for bytes that are not safetensors: reading them reports that error elsewhere.
pub fn random_weights_marker(bytes: &[u8]) -> Option<String> {
    let (_, metadata) = SafeTensors::read_metadata(bytes).ok()?;
    metadata.metadata().as_ref()?.get(RANDOM_WEIGHTS_KEY).cloned()
}

/// The one-line warning the CLI (on stderr) and the wheel (through `warnings`) give for weights
/// that carry the random-weights marker.
pub fn random_weights_warning(path: &Path, marker: &str) -> String {
    format!(
        "{}: these weights are random ({RANDOM_WEIGHTS_KEY}: {marker}): the outputs check the pipeline, \
         they are not depth; get real weights with `cstr-cli convert` from the official checkpoint",
        path.display()
    )
}

/// A state dict: float tensors (converted to f32 on load) plus the names, dtypes and shapes of
/// the non-float ones (only `num_batches_tracked` is expected among those), and the
/// random-weights marker of the file it came from.
#[derive(Debug, Clone, Default)]
pub struct StateDict {
    tensors: BTreeMap<String, HostTensor>,
    non_float: BTreeMap<String, (String, Vec<usize>)>,
    random_weights: Option<String>,
}

impl StateDict {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn insert(&mut self, key: impl Into<String>, tensor: HostTensor) {
        self.tensors.insert(key.into(), tensor);
    }

    pub fn insert_non_float(&mut self, key: impl Into<String>, dtype: impl Into<String>, shape: Vec<usize>) {
        self.non_float.insert(key.into(), (dtype.into(), shape));
    }

    pub fn get(&self, key: &str) -> Option<&HostTensor> {
        self.tensors.get(key)
    }

    pub fn remove(&mut self, key: &str) -> Option<HostTensor> {
        self.tensors.remove(key)
    }

    pub fn tensors(&self) -> impl Iterator<Item = (&String, &HostTensor)> {
        self.tensors.iter()
    }

    pub fn non_float(&self) -> impl Iterator<Item = (&String, &(String, Vec<usize>))> {
        self.non_float.iter()
    }

    pub fn len(&self) -> usize {
        self.tensors.len() + self.non_float.len()
    }

    /// The marker's text when the file said its weights are random ([`RANDOM_WEIGHTS_KEY`]).
    pub fn random_weights(&self) -> Option<&str> {
        self.random_weights.as_deref()
    }

    pub fn set_random_weights(&mut self, marker: Option<String>) {
        self.random_weights = marker;
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Number of parameters the model uses (ignored tensors excluded).
    pub fn num_parameters(&self) -> usize {
        self.tensors.iter().filter(|(k, _)| !is_ignored(k)).map(|(_, t)| t.data.len()).sum()
    }

    /// Number of transformer layers, read from the names (`transformer.self_attn_layers.{i}.…`).
    /// The indices must run 0..n without a gap: the model builds every layer up to the highest
    /// index (zero-filling what is missing, to list it), so a single name claiming layer 10⁹
    /// would otherwise cost a billion layers' memory. With the gap refused, the layer count is
    /// bounded by the number of tensors in the file.
    pub fn num_attention_layers(&self) -> Result<usize> {
        const PREFIX: &str = "transformer.self_attn_layers.";
        let indices: BTreeSet<usize> = self
            .tensors
            .keys()
            .filter_map(|k| k.strip_prefix(PREFIX)?.split('.').next()?.parse::<usize>().ok())
            .collect();
        match indices.iter().enumerate().find(|(expected, found)| expected != *found) {
            Some((gap, _)) => Err(Error::BadWeights(format!(
                "transformer layer {gap} has no tensors, but layer {} has",
                indices.last().copied().unwrap_or_default()
            ))),
            None => Ok(indices.len()),
        }
    }

    /// Reads a `.safetensors` file. f16, bf16 and f64 tensors are converted to f32.
    pub fn from_safetensors_file(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_safetensors_bytes(&bytes, path)
    }

    /// Parses safetensors bytes; `path` only names the source in errors.
    pub fn from_safetensors_bytes(bytes: &[u8], path: &Path) -> Result<Self> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| Error::NotSafetensors { path: path.to_path_buf(), reason: e.to_string() })?;
        let mut dict = StateDict::new();
        for (name, view) in st.tensors() {
            let shape = view.shape().to_vec();
            match decode_float(view.dtype(), view.data()) {
                Some(data) => {
                    if data.len() != shape.iter().product::<usize>() {
                        return Err(Error::NotSafetensors {
                            path: path.to_path_buf(),
                            reason: format!("tensor `{name}`: data does not match shape {shape:?}"),
                        });
                    }
                    dict.insert(name, HostTensor::new(shape, data));
                }
                None => dict.insert_non_float(name, format!("{:?}", view.dtype()), shape),
            }
        }
        dict.set_random_weights(random_weights_marker(bytes));
        Ok(dict)
    }

    /// Serialises the float tensors (as f32) to safetensors bytes. Non-float tensors and the
    /// ignored ones are left out: they carry nothing inference needs. No metadata is written,
    /// the random-weights marker least of all: what this writes are real weights converted.
    pub fn to_safetensors_bytes(&self) -> Result<Vec<u8>> {
        let raw: Vec<(String, Vec<usize>, Vec<u8>)> = self
            .tensors
            .iter()
            .filter(|(k, _)| !is_ignored(k))
            .map(|(k, t)| {
                let bytes = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
                (k.clone(), t.shape.clone(), bytes)
            })
            .collect();
        let views = raw
            .iter()
            .map(|(k, shape, bytes)| {
                safetensors::tensor::TensorView::new(Dtype::F32, shape.clone(), bytes)
                    .map(|v| (k.clone(), v))
                    .map_err(|e| Error::BadWeights(e.to_string()))
            })
            .collect::<Result<Vec<_>>>()?;
        safetensors::serialize(views, None).map_err(|e| Error::BadWeights(e.to_string()))
    }
}

fn decode_float(dtype: Dtype, bytes: &[u8]) -> Option<Vec<f32>> {
    let data = match dtype {
        Dtype::F32 => bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
        Dtype::F64 => {
            bytes.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().expect("chunk of 8")) as f32).collect()
        }
        Dtype::F16 => bytes.chunks_exact(2).map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()).collect(),
        Dtype::BF16 => bytes.chunks_exact(2).map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32()).collect(),
        _ => return None,
    };
    Some(data)
}

/// Hands tensors to the model constructors by name and shape, and remembers what was taken.
/// Constructed only inside the crate; public so that model constructors can name it.
pub struct WeightTaker<'a> {
    dict: &'a StateDict,
    /// How a requested name is spelt in the dict (the burn engine asks by its module paths).
    official_key: fn(&str) -> Cow<'_, str>,
    /// The names asked for, as asked.
    requested: Vec<String>,
    taken: BTreeSet<String>,
    missing: Vec<(String, Vec<usize>)>,
    /// The zeros handed out for the missing tensors so far.
    missing_elements: usize,
}

/// The most zeros a [`WeightTaker`] hands out for missing tensors before it stops (4 Mi values,
/// 16 MiB). A file of one CSTR layer's names misses about 2.5 M values, so a foreign checkpoint
/// still gets every missing name listed; a file naming a thousand layers with a few bytes each
/// (each costs about 2.3 MiB of zeros) is refused here instead of taking gigabytes.
pub const MAX_MISSING_ELEMENTS: usize = 1 << 22;

impl<'a> WeightTaker<'a> {
    /// A taker asked for tensors by their official names.
    pub(crate) fn new(dict: &'a StateDict) -> Self {
        fn as_asked(key: &str) -> Cow<'_, str> {
            Cow::Borrowed(key)
        }
        Self::with_key_map(dict, as_asked)
    }

    /// A taker asked for tensors by names that `official_key` turns into official ones; errors
    /// name the official key.
    pub(crate) fn with_key_map(dict: &'a StateDict, official_key: fn(&str) -> Cow<'_, str>) -> Self {
        Self {
            dict,
            official_key,
            requested: Vec::new(),
            taken: BTreeSet::new(),
            missing: Vec::new(),
            missing_elements: 0,
        }
    }

    /// Every name asked for so far, as asked (the burn engine maps them to its module paths).
    #[cfg(feature = "burn")]
    pub(crate) fn requested(&self) -> &[String] {
        &self.requested
    }

    /// Takes `key` with exactly `shape`. A missing key is recorded (zeros stand in, so that every
    /// missing key can be listed at the end); a wrong shape or dtype fails at once.
    pub(crate) fn take(&mut self, requested: &str, shape: &[usize]) -> Result<Vec<f32>> {
        self.requested.push(requested.to_string());
        let key = &*(self.official_key)(requested);
        self.taken.insert(key.to_string());
        match self.dict.get(key) {
            Some(t) if t.shape == shape => Ok(t.data.clone()),
            // PyTorch stores a 0-d parameter (phi) with shape []; accept [1] for it as well.
            Some(t) if t.data.len() == 1 && shape.iter().product::<usize>() == 1 && t.shape.len() <= 1 => {
                Ok(t.data.clone())
            }
            Some(t) => {
                Err(Error::ShapeMismatch { key: key.to_string(), expected: shape.to_vec(), found: t.shape.clone() })
            }
            None => {
                if let Some((dtype, _)) = self.dict.non_float.get(key) {
                    return Err(Error::BadDtype { key: key.to_string(), dtype: dtype.clone() });
                }
                self.missing.push((key.to_string(), shape.to_vec()));
                let elements: usize = shape.iter().product();
                self.missing_elements += elements;
                if self.missing_elements > MAX_MISSING_ELEMENTS {
                    return Err(self.missing_error(true));
                }
                Ok(vec![0.0; elements])
            }
        }
    }

    /// The error listing the missing tensors; `cut_short` where the listing stopped at
    /// [`MAX_MISSING_ELEMENTS`].
    fn missing_error(&self, cut_short: bool) -> Error {
        if let ([(key, expected)], false) = (self.missing.as_slice(), cut_short) {
            return Error::MissingTensor { key: key.clone(), expected: expected.clone() };
        }
        let mut keys: Vec<String> = self.missing.iter().map(|(k, s)| format!("{k} {s:?}")).collect();
        if cut_short {
            keys.push(format!("… (listing stopped after {MAX_MISSING_ELEMENTS} missing values)"));
        }
        Error::MissingTensors { keys }
    }

    /// Fails if anything was missing, or if the dict holds a tensor nobody took.
    pub(crate) fn finish(self) -> Result<()> {
        if !self.missing.is_empty() {
            return Err(self.missing_error(false));
        }
        let unknown = self
            .dict
            .tensors
            .iter()
            .map(|(k, t)| (k, t.shape.clone()))
            .chain(self.dict.non_float.iter().map(|(k, (_, s))| (k, s.clone())))
            .find(|(k, _)| !is_ignored(k) && !self.taken.contains(*k));
        if let Some((key, shape)) = unknown {
            return Err(Error::UnknownTensor { key: key.clone(), shape });
        }
        Ok(())
    }
}
