//! The subcommands, and the model options they share.

pub mod eval;
pub mod predict;
pub mod weights;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use cstr_core::{Backend, Model};

use crate::failure::bad_input;

/// How to load and run the model.
#[derive(Args, Debug, Clone)]
pub struct ModelArgs {
    /// CSTR weights (.safetensors; make one from a checkpoint with `cstr-cli convert`).
    /// Default: $CSTR_WEIGHTS, else the first .safetensors in ../shared/weights or shared/weights
    #[arg(long, value_name = "W.safetensors")]
    pub weights: Option<PathBuf>,
    /// CPU backend
    #[arg(long, default_value_t = Backend::Flex, value_parser = parse_backend)]
    pub backend: Backend,
    /// Worker threads (default: one per core)
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

fn parse_backend(text: &str) -> Result<Backend, String> {
    text.parse().map_err(|e: cstr_core::Error| e.to_string())
}

impl ModelArgs {
    /// Sizes the thread pool (before any parallel work starts) and loads the weights.
    pub fn load(&self) -> Result<Model> {
        if let Some(threads) = self.threads {
            cstr_core::set_num_threads(threads)?;
        }
        let weights = self.weights_path()?;
        // Weights errors from the model name tensors, not the file: add it.
        Model::load(&weights, self.backend).with_context(|| weights.display().to_string())
    }

    /// `--weights`, else `$CSTR_WEIGHTS`, else trained weights dropped into `shared/weights`.
    pub fn weights_path(&self) -> Result<PathBuf> {
        if let Some(path) = &self.weights {
            return Ok(path.clone());
        }
        if let Some(path) = std::env::var_os("CSTR_WEIGHTS").filter(|p| !p.is_empty()) {
            return Ok(PathBuf::from(path));
        }
        match DEFAULT_WEIGHT_DIRS.iter().find_map(|dir| first_safetensors(Path::new(dir))) {
            Some(path) => Ok(path),
            None => bad_input!(
                "no weights: pass --weights W.safetensors, set CSTR_WEIGHTS, or put trained weights in ../shared/weights \
                 (`cstr-cli convert` makes them from the official checkpoint)"
            ),
        }
    }
}

/// Where trained weights are looked for when none are named (relative to the working folder).
const DEFAULT_WEIGHT_DIRS: [&str; 2] = ["../shared/weights", "shared/weights"];

fn first_safetensors(dir: &Path) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    found.sort();
    found.into_iter().next()
}
