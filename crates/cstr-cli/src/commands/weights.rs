//! `cstr-cli convert` (official PyTorch checkpoint → safetensors) and `cstr-cli info`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use cstr_core::{Backend, Model, StateDict, convert_checkpoint};

const CONVERT_EXAMPLES: &str = "\
Examples:
  cstr-cli convert cstr_sceneflow.pth.tar cstr.safetensors
  cstr-cli convert model_state_dict.pth cstr.safetensors

Reads a training checkpoint (weights under `state_dict`, optimizer state beside them) or a bare
state dict, without Python and without running any code from the file. The weights are checked
to build a complete CSTR model before the output is written.";

const INFO_EXAMPLES: &str = "\
Example:
  cstr-cli info cstr.safetensors";

#[derive(Args, Debug)]
#[command(about = "Convert an official PyTorch checkpoint to safetensors", after_help = CONVERT_EXAMPLES)]
pub struct ConvertArgs {
    /// Checkpoint (.pth.tar / .pth / .pt)
    #[arg(value_name = "IN.pth.tar")]
    pub input: PathBuf,
    /// Output weights
    #[arg(value_name = "OUT.safetensors")]
    pub output: PathBuf,
}

#[derive(Args, Debug)]
#[command(about = "Show what a weights file holds", after_help = INFO_EXAMPLES)]
pub struct InfoArgs {
    #[arg(value_name = "WEIGHTS.safetensors")]
    pub weights: PathBuf,
    /// Instruction-set level to report as in use, as for `predict --isa`
    #[arg(long, value_name = "LEVEL", value_parser = super::parse_isa)]
    pub isa: Option<cstr_core::Level>,
}

pub fn convert(args: ConvertArgs) -> Result<()> {
    // Checked here too, so that its error is not put under the input's name below.
    cstr_core::formats::check_writable(&args.output)?;
    // Weights errors name tensors, not the file: add it (one_line drops it when already named).
    let report = convert_checkpoint(&args.input, &args.output).with_context(|| args.input.display().to_string())?;
    println!("wrote {}", args.output.display());
    println!("attention layers: {}", report.num_layers);
    println!("parameters:       {}", report.num_parameters);
    println!("tensors kept:     {}", report.kept_tensors);
    // BatchNorm step counters are many and say nothing: count them, list the rest.
    let (counters, others): (Vec<&String>, Vec<&String>) =
        report.dropped.iter().partition(|entry| entry.ends_with(".num_batches_tracked"));
    println!("entries dropped:  {}", report.dropped.len());
    for entry in others {
        println!("  - {entry}");
    }
    if !counters.is_empty() {
        println!("  - {} × num_batches_tracked (BatchNorm step counters)", counters.len());
    }
    Ok(())
}

/// Element type names of a safetensors file, with how many tensors have each.
fn dtype_counts(bytes: &[u8], path: &std::path::Path) -> Result<BTreeMap<String, usize>> {
    let (_, metadata) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| cstr_core::Error::NotSafetensors { path: path.to_path_buf(), reason: e.to_string() })?;
    let mut counts = BTreeMap::new();
    for info in metadata.tensors().values() {
        *counts.entry(format!("{:?}", info.dtype)).or_insert(0) += 1;
    }
    Ok(counts)
}

pub fn info(args: InfoArgs) -> Result<()> {
    let path = &args.weights;
    let bytes = std::fs::read(path).map_err(|e| cstr_core::Error::Io { path: path.clone(), source: e })?;
    let dict = StateDict::from_safetensors_bytes(&bytes, path)?;
    super::warn_if_random(path, dict.random_weights());
    let dtypes = dtype_counts(&bytes, path)?;
    let model = Model::from_state_dict(&dict, Backend::default()).with_context(|| format!("{}", path.display()))?;
    let model = match args.isa {
        Some(level) => model.with_isa(level)?,
        None => model,
    };
    let dtype_text: Vec<String> = dtypes.iter().map(|(dtype, n)| format!("{dtype} ({n} tensors)")).collect();
    println!("file:             {}", path.display());
    println!("file size:        {} bytes ({:.1} MiB)", bytes.len(), bytes.len() as f64 / (1024.0 * 1024.0));
    println!("model:            CSTR");
    println!("attention layers: {}", model.num_layers());
    println!("parameters:       {}", dict.num_parameters());
    println!("tensors:          {}", dict.len());
    println!("dtype:            {}", dtype_text.join(", "));
    println!("random weights:   {}", dict.random_weights().unwrap_or("not marked random"));
    println!("isa detected:     {}", cstr_core::Isa::detected());
    match model.isa() {
        Some(isa) => println!("isa in use:       {isa}"),
        None => println!("isa in use:       none (the {} backend runs burn ops on its device)", model.backend()),
    }
    match cstr_core::Precision::bf16_path() {
        Some(path) => println!("bf16 dot product: {path} (--precision bf16 runs on it)"),
        None => println!("bf16 dot product: none (--precision bf16 needs {})", cstr_core::precision::BF16_DOT_NEEDS),
    }
    print_engines();
    Ok(())
}

/// The engines (`--backend` values) and burn devices of this build.
fn print_engines() {
    println!("engines (--backend):");
    for backend in Backend::ALL {
        let built = match backend.missing_feature() {
            None => String::new(),
            Some(feature) => format!(" — not in this build (rebuild with --features {feature})"),
        };
        println!("  {:<8} {}{built}", backend.name(), backend.description());
    }
}
