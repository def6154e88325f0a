//! `cstr-cli`: stereo disparity and occlusion with CSTR from the command line — predict,
//! evaluate on benchmarks, convert official checkpoints, inspect weights.
//!
//! Exit codes: 0 success, 2 bad input or usage (the one line on stderr names the file and the
//! problem), 1 internal error.

mod commands;
mod failure;
mod progress;

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use cstr_core::Backend;

#[derive(Parser)]
#[command(name = "cstr-cli", version, about = "CSTR stereo depth: predict, evaluate, convert and inspect weights")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    // Boxed: its many options make it several times the size of the other commands' arguments.
    Predict(Box<commands::predict::PredictArgs>),
    Eval(commands::eval::EvalArgs),
    Convert(commands::weights::ConvertArgs),
    Info(commands::weights::InfoArgs),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Predict(args) => commands::predict::run(*args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Convert(args) => commands::weights::convert(args),
        Command::Info(args) => commands::weights::info(args),
    }
}

/// What `--version` prints after the name: the version, the commit built from (build.rs) and
/// what was compiled in. The run-time side (the CPU's instruction-set levels) is `info`'s.
fn long_version() -> String {
    let engines: Vec<&str> = Backend::ALL.iter().filter(|b| b.is_built()).map(|b| b.name()).collect();
    let wgpu = if cfg!(feature = "wgpu") { "on" } else { "off" };
    format!(
        "{}\ncommit:   {}\nengines:  {}\nfeatures: wgpu {wgpu}\n(the instruction-set levels this CPU runs: `cstr-cli info WEIGHTS`)",
        env!("CARGO_PKG_VERSION"),
        env!("CSTR_GIT_COMMIT"),
        engines.join(", "),
    )
}

fn main() -> ExitCode {
    // clap prints usage errors itself and exits with 2. The long version is built at run time
    // (the engines of the build) and lives as long as the process: leaking it is what clap asks.
    let command = Cli::command().long_version(&*Box::leak(long_version().into_boxed_str()));
    let cli = Cli::from_arg_matches(&command.get_matches()).unwrap_or_else(|e| e.exit());
    // A panic is a bug: report it on one line and exit 1 rather than Rust's 101.
    std::panic::set_hook(Box::new(|info| eprintln!("error: internal error: {}", info.to_string().replace('\n', " "))));
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(cli))) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(err)) => {
            eprintln!("error: {}", failure::one_line(&err));
            ExitCode::from(failure::exit_code(&err))
        }
        Err(_) => ExitCode::from(failure::EXIT_INTERNAL),
    }
}
