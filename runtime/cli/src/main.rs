//! `lumos`: the command-line front end of the lumos runtime.
//!
//! Subcommands live one per file in `cmd/`. Parsing (clap) validates flags; each command
//! then opens shared memory, starts simulators and loads models in a second stage.

mod cmd;

use clap::{Parser, Subcommand};

/// lumos — learn to undo a state-space transformation and reuse a source policy on it.
#[derive(Debug, Parser)]
#[command(name = "lumos", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
#[allow(clippy::large_enum_variant)] // parsed once per process; boxing buys nothing
enum Command {
    /// Fit an undo map for a target task from matched open-loop feature sums.
    Calibrate(cmd::calibrate::Args),
    /// Benchmarks, each against its baseline in the same run (fit, calibrate, deploy, render).
    #[command(subcommand)]
    Bench(cmd::bench::Cmd),
    /// Run the lifted policy π_S∘Û on the target task in the closed loop: returns and latency.
    Deploy(cmd::deploy::Args),
    /// Evaluate or serve a shipped source policy.
    #[command(subcommand)]
    Policy(cmd::policy::Cmd),
    /// List the built-in tasks.
    Tasks(cmd::tasks::Args),
    /// Calibrations back to back under load: sample accounting, memory, shared memory, latency.
    Stress(cmd::stress::Args),
}

fn main() {
    // A closed stdout (`lumos deploy --json | head`) ends the process quietly, as it does any
    // Unix tool, instead of a panic in println! (Rust ignores SIGPIPE by default). lumos
    // never writes into a child's pipe, so only its own stdout/stderr can raise it.
    // SAFETY: called before any other thread exists; SIG_DFL is a valid disposition.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Calibrate(a) => cmd::calibrate::run(a),
        Command::Bench(c) => cmd::bench::run(c),
        Command::Deploy(a) => cmd::deploy::run(a),
        Command::Policy(c) => cmd::policy::run(c),
        Command::Tasks(a) => cmd::tasks::run(a),
        Command::Stress(a) => cmd::stress::run(a),
    };
    if let Err(e) = result {
        // One line: the context chain joined, never a backtrace.
        let msg = format!("{e:#}").replace('\n', " ");
        eprintln!("lumos: error: {msg}");
        std::process::exit(2);
    }
}
