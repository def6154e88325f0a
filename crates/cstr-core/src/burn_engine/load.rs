//! Weights into burn-nn modules: the official tensors read through burn-store, asked for by burn
//! module paths (mapped to official names by [`super::keys::KEY_MAP`]), checked by the strict
//! taker the native engine uses, and folded at load time (BatchNorm into the convolution before
//! it, weight norm into its weight), in f64.

use std::path::Path;

use burn::module::Param;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::nn::{LayerNorm, LayerNormConfig, Linear, PaddingConfig2d};
use burn::tensor::{Device, Tensor, TensorData};
use burn_store::{ModuleStore, SafetensorsStore, bridge};

use crate::error::{Error, Result};
use crate::weights::{HostTensor, StateDict, WeightTaker, random_weights_marker};

pub use crate::model::blocks::NORM_EPS;
use crate::model::blocks::{batch_norm_scale_shift, take_weight_norm};

pub fn tensor<const D: usize>(data: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(data, shape), device)
}

/// Copies a tensor to the host as a row-major `Vec<f32>`.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("a float tensor converts to f32")
}

/// Reads a `.safetensors` file with burn-store into a state dict (names as in the file, every
/// float dtype widened to f32; other dtypes kept aside so the taker can name them).
pub fn read_safetensors(path: &Path) -> Result<StateDict> {
    if !path.is_file() {
        let source = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        return Err(Error::Io { path: path.to_path_buf(), source });
    }
    let mut store = SafetensorsStore::from_file(path);
    let tensors = store
        .get_all_tensors()
        .map_err(|e| Error::NotSafetensors { path: path.to_path_buf(), reason: e.to_string() })?;
    let mut dict = StateDict::new();
    for (name, packed) in tensors {
        let shape = packed.shape.to_vec();
        if !packed.dtype.is_float() {
            dict.insert_non_float(name.clone(), format!("{:?}", packed.dtype), shape);
            continue;
        }
        let data = bridge::to_data(packed)
            .map_err(|e| Error::NotSafetensors { path: path.to_path_buf(), reason: format!("`{name}`: {e}") })?
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| Error::NotSafetensors { path: path.to_path_buf(), reason: format!("`{name}`: {e:?}") })?;
        dict.insert(name.clone(), HostTensor::new(shape, data));
    }
    // burn-store does not hand out the file's metadata: read the header for the marker (the
    // file is in the page cache by now, and small beside a forward pass).
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    dict.set_random_weights(random_weights_marker(&bytes));
    Ok(dict)
}

pub use crate::model::blocks::ConvSpec;

fn conv2d(spec: ConvSpec, weight: Vec<f32>, bias: Option<Vec<f32>>, device: &Device) -> Conv2d {
    let p = spec.padding;
    Conv2d {
        weight: Param::from_tensor(tensor(weight, spec.weight_shape(), device)),
        bias: bias.map(|b| Param::from_tensor(tensor(b, [spec.out_channels], device))),
        stride: [spec.stride; 2],
        kernel_size: [spec.kernel; 2],
        dilation: [1, 1],
        groups: 1,
        padding: PaddingConfig2d::Explicit(p, p, p, p),
    }
}

/// `{prefix}.weight` and, if `bias`, `{prefix}.bias`.
pub fn conv(w: &mut WeightTaker, prefix: &str, spec: ConvSpec, bias: bool, device: &Device) -> Result<Conv2d> {
    let weight = w.take(&format!("{prefix}.weight"), &spec.weight_shape())?;
    let bias = match bias {
        true => Some(w.take(&format!("{prefix}.bias"), &[spec.out_channels])?),
        false => None,
    };
    Ok(conv2d(spec, weight, bias, device))
}

/// A bias-free convolution followed by a BatchNorm (asked for as `{prefix}.bn`), folded into
/// one convolution.
pub fn conv_batch_norm(w: &mut WeightTaker, prefix: &str, spec: ConvSpec, device: &Device) -> Result<Conv2d> {
    let weight = w.take(&format!("{prefix}.weight"), &spec.weight_shape())?;
    let (scale, shift) = batch_norm_scale_shift(w, &format!("{prefix}.bn"), spec.out_channels)?;
    let per_out = weight.len() / spec.out_channels;
    let folded = weight.iter().enumerate().map(|(i, &v)| (v as f64 * scale[i / per_out]) as f32).collect();
    let bias = shift.into_iter().map(|b| b as f32).collect();
    Ok(conv2d(spec, folded, Some(bias), device))
}

/// A weight-normalised convolution (`weight_g`, `weight_v`, `bias`): `w = g·v/‖v‖`, the norm per
/// output channel over the other three axes.
pub fn conv_weight_norm(w: &mut WeightTaker, prefix: &str, spec: ConvSpec, device: &Device) -> Result<Conv2d> {
    let (weight, bias) = take_weight_norm(w, prefix, spec)?;
    Ok(conv2d(spec, weight, Some(bias), device))
}

/// A BatchNorm that cannot be folded into a neighbour (it follows a concatenation and precedes
/// a ReLU): its per-channel scale and shift, `[1, C, 1, 1]` each.
pub fn batch_norm_affine(
    w: &mut WeightTaker,
    prefix: &str,
    channels: usize,
    device: &Device,
) -> Result<(Param<Tensor<4>>, Param<Tensor<4>>)> {
    let (scale, shift) = batch_norm_scale_shift(w, prefix, channels)?;
    let to = |v: Vec<f64>| {
        Param::from_tensor(tensor(v.into_iter().map(|x| x as f32).collect(), [1, channels, 1, 1], device))
    };
    Ok((to(scale), to(shift)))
}

/// `ConvTranspose2d` with PyTorch's `[in, out, k, k]` weight (burn keeps the same layout).
pub fn conv_transpose(
    w: &mut WeightTaker,
    prefix: &str,
    channels: usize,
    kernel: usize,
    stride: usize,
    device: &Device,
) -> Result<ConvTranspose2d> {
    let weight = w.take(&format!("{prefix}.weight"), &[channels, channels, kernel, kernel])?;
    let bias = w.take(&format!("{prefix}.bias"), &[channels])?;
    Ok(ConvTranspose2d {
        weight: Param::from_tensor(tensor(weight, [channels, channels, kernel, kernel], device)),
        bias: Some(Param::from_tensor(tensor(bias, [channels], device))),
        stride: [stride; 2],
        kernel_size: [kernel; 2],
        dilation: [1, 1],
        groups: 1,
        padding: [0, 0],
        padding_out: [0, 0],
        channels: [channels, channels],
    })
}

/// `y = x·Wᵀ + b` from PyTorch's `[out, in]` weight rows (burn's `Linear` holds `[in, out]`).
pub fn linear(weight: Vec<f32>, bias: Vec<f32>, out_dim: usize, in_dim: usize, device: &Device) -> Linear {
    Linear {
        weight: Param::from_tensor(tensor(weight, [out_dim, in_dim], device).transpose()),
        bias: Some(Param::from_tensor(tensor(bias, [out_dim], device))),
    }
}

/// `{prefix}.gamma` and `{prefix}.beta` of a LayerNorm over `dim` channels.
pub fn layer_norm(w: &mut WeightTaker, prefix: &str, dim: usize, device: &Device) -> Result<LayerNorm> {
    let mut norm = LayerNormConfig::new(dim).with_epsilon(NORM_EPS).init(device);
    norm.gamma = Param::from_tensor(tensor(w.take(&format!("{prefix}.gamma"), &[dim])?, [dim], device));
    norm.beta = Some(Param::from_tensor(tensor(w.take(&format!("{prefix}.beta"), &[dim])?, [dim], device)));
    Ok(norm)
}
