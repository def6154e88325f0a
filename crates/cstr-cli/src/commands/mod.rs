//! The subcommands, and the model options they share.

pub mod eval;
pub mod predict;
pub mod weights;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use cstr_core::{Backend, Model};

/// How to load and run the model.
#[derive(Args, Debug, Clone)]
pub struct ModelArgs {
    /// CSTR weights (.safetensors; make one from a checkpoint with `cstr-cli convert`)
    #[arg(long, value_name = "W.safetensors")]
    pub weights: PathBuf,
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
        // Weights errors from the model name tensors, not the file: add it.
        Model::load(&self.weights, self.backend).with_context(|| self.weights.display().to_string())
    }
}
