//! `cstr-cli`: stereo disparity and occlusion with CSTR from the command line — predict,
//! evaluate on benchmarks, convert official checkpoints, inspect weights.
//!
//! Exit codes: 0 success, 2 bad input or usage (the one line on stderr names the file and the
//! problem), 1 internal error.

mod allocator;
mod commands;
mod failure;
mod progress;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "cstr-cli", version, about = "CSTR stereo depth: predict, evaluate, convert and inspect weights")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    Predict(commands::predict::PredictArgs),
    Eval(commands::eval::EvalArgs),
    Convert(commands::weights::ConvertArgs),
    Info(commands::weights::InfoArgs),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Predict(args) => commands::predict::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Convert(args) => commands::weights::convert(args),
        Command::Info(args) => commands::weights::info(args),
    }
}

fn main() -> ExitCode {
    // clap prints usage errors itself and exits with 2
    let cli = Cli::parse();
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
