//! `lumos deploy`: run π_S∘Û on the target task in the closed loop and report return and latency.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use lumos_service::deploy::{deploy, DeployConfig, DeployReport, Engine, LatencySummary, Rows, WaitMode};
use lumos_service::project::Project;

/// Flags of `lumos deploy`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Target task (see `lumos tasks`).
    #[arg(long, default_value = "rotated-halfcheetah")]
    pub task: String,
    /// Undo map from `lumos calibrate` [default: models/maps/<task>.json].
    #[arg(long)]
    pub undo: Option<PathBuf>,
    /// Episodes per row.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// Worlds stepped together (one observation batch per step).
    #[arg(long, default_value_t = 1)]
    pub worlds: usize,
    /// Seed of the episodes' initial states (the same for every row).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `spin`: busy-wait, pinned CPUs (lowest latency); `polite`: sleep on iceoryx2 events.
    #[arg(long, default_value = "spin", value_parser = ["spin", "polite"])]
    pub wait: String,
    /// Do not pin the processes to CPUs in spin mode.
    #[arg(long)]
    pub no_pin: bool,
    /// Policy engine: `native` (SIMD MLP) or `tch` (TorchScript CModule).
    #[arg(long, default_value = "native", value_parser = ["native", "tch"])]
    pub engine: String,
    /// Rows to run, comma-separated: source, lifted, raw.
    #[arg(long, default_value = "source,lifted,raw", value_delimiter = ',', value_parser = ["source", "lifted", "raw"])]
    pub rows: Vec<String>,
    /// A user's own target env, `pkg.module:make_env` (needs --source).
    #[arg(long)]
    pub target_env: Option<String>,
    /// Registered source task of --target-env.
    #[arg(long)]
    pub source: Option<String>,
    /// MuJoCo threads of the simulator.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Episode step limit (0: the task's own, 1000).
    #[arg(long, default_value_t = 0)]
    pub max_episode_steps: u64,
    /// Give up when the loop makes no progress for this many seconds.
    #[arg(long, default_value_t = 30.0)]
    pub stall_timeout: f64,
    /// Python interpreter for the simulator (default: .venv/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Print one JSON object on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub drift: super::drift::DriftArgs,
}

impl Args {
    /// The service configuration of these flags.
    pub fn config(&self) -> anyhow::Result<DeployConfig> {
        if !(self.stall_timeout.is_finite() && self.stall_timeout > 0.0) {
            anyhow::bail!("--stall-timeout must be a positive number of seconds, got {}", self.stall_timeout);
        }
        Ok(DeployConfig {
            task: self.task.clone(),
            target_env: self.target_env.clone(),
            source: self.source.clone(),
            undo: self.undo.clone(),
            episodes: self.episodes,
            worlds: self.worlds,
            seed: self.seed,
            wait: if self.wait == "polite" { WaitMode::Polite } else { WaitMode::Spin },
            pin: !self.no_pin,
            engine: if self.engine == "tch" { Engine::Tch } else { Engine::Native },
            rows: Rows { source: self.rows.iter().any(|r| r == "source"), lifted: self.rows.iter().any(|r| r == "lifted"), raw: self.rows.iter().any(|r| r == "raw") },
            threads: self.threads,
            max_episode_steps: self.max_episode_steps,
            stall_timeout: Duration::from_secs_f64(self.stall_timeout),
            drift: self.drift.config()?,
        })
    }
}

fn lat(l: &LatencySummary) -> String {
    format!("p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1} us", l.p50_us, l.p99_us, l.p999_us, l.max_us)
}

/// Prints the report as a table.
pub fn print_table(r: &DeployReport) {
    println!("task {} (source {}), d_T {} -> d_S {}, {} world(s), seed {}, {} wait{}, {} policy", r.task, r.source, r.d_t, r.d_s, r.worlds, r.seed, r.wait.as_str(), if r.pinned { " (pinned)" } else { "" }, r.engine.as_str());
    if let Some(p) = &r.undo_path {
        println!("undo map {p}{}", r.map_target_samples.map(|n| format!(" ({n} target samples)")).unwrap_or_default());
    }
    println!("{:<8} {:<44} {:>10} {:>9} {:>5}", "row", "what", "return", "std", "eps");
    for row in &r.rows {
        println!("{:<8} {:<44} {:>10.1} {:>9.1} {:>5}", row.row, row.label, row.return_mean, row.return_std, row.episodes);
    }
    let se = |s: Option<f64>| s.map(|s| format!(" ± {s:.3} (standard error over the paired episodes)")).unwrap_or_default();
    if let Some(x) = r.ratio_lifted_over_source {
        println!("ratio lifted/source {x:.3}{}", se(r.ratio_lifted_over_source_se));
    }
    if let Some(x) = r.ratio_raw_over_source {
        println!("ratio raw/source    {x:.3}{}", se(r.ratio_raw_over_source_se));
    }
    for s in &r.skipped {
        println!("skipped {s}");
    }
    if let Some(d) = &r.drift {
        println!("{}", super::drift::summary(d));
    }
    for row in &r.rows {
        println!("{:<8} runtime hop {}", row.row, lat(&row.runtime_hop));
        println!("{:<8} whole loop  {}", "", lat(&row.whole_loop));
    }
}

/// Runs `lumos deploy`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let project = Project::discover(args.python.as_deref()).context("failed to locate the project")?;
    let cfg = args.config()?;
    let label = cfg.target_env.as_deref().map(|t| format!("user target {t}")).unwrap_or_else(|| cfg.task.clone());
    let report = deploy(&project, &cfg).with_context(|| format!("failed to deploy on {label}"))?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report);
    }
    if let Some(code) = super::drift::after_deploy(&args, &cfg, &report) {
        std::process::exit(code);
    }
    Ok(())
}
