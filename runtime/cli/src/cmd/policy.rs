//! `lumos policy`: evaluate a shipped source policy, or serve one as a deployment's policy process.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use lumos_service::deploy::{deploy, pin_to, DeployConfig, Engine, Rows, WaitMode};
use lumos_service::policy_server::{serve, ServeConfig};
use lumos_service::project::Project;

/// `lumos policy` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum Cmd {
    /// Run the shipped policy on its source task through the sim bridge; print mean ± std return.
    Eval(EvalArgs),
    /// The policy process of a deployment (started by `lumos deploy`).
    Serve(ServeArgs),
}

/// Flags of `lumos policy eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Source task (models/<source>/).
    #[arg(long)]
    pub source: String,
    /// Episodes.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Worlds stepped together.
    #[arg(long, default_value_t = 1)]
    pub worlds: usize,
    /// Seed of the episodes' initial states.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Policy engine: `native` or `tch`.
    #[arg(long, default_value = "native", value_parser = ["native", "tch"])]
    pub engine: String,
    /// Python interpreter for the simulator (default: .venv/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Flags of `lumos policy serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Run id of the deployment.
    #[arg(long)]
    pub run_id: String,
    /// Model directory (models/<source>/).
    #[arg(long)]
    pub model: PathBuf,
    /// Policy engine: `native` or `tch`.
    #[arg(long, default_value = "native", value_parser = ["native", "tch"])]
    pub engine: String,
    /// `spin` or `polite`.
    #[arg(long, default_value = "spin", value_parser = ["spin", "polite"])]
    pub wait: String,
    /// Pin to this CPU.
    #[arg(long)]
    pub pin_cpu: Option<usize>,
    /// Exit when this process is gone.
    #[arg(long, default_value_t = 0)]
    pub parent_pid: u32,
}

fn engine(s: &str) -> Engine {
    if s == "tch" {
        Engine::Tch
    } else {
        Engine::Native
    }
}

/// Runs `lumos policy …`.
pub fn run(cmd: Cmd) -> anyhow::Result<()> {
    match cmd {
        Cmd::Serve(a) => {
            if let Some(c) = a.pin_cpu {
                if !pin_to(c) {
                    anyhow::bail!("cannot pin the policy process to CPU {c}");
                }
            }
            let cfg = ServeConfig { run_id: a.run_id, model: a.model.clone(), engine: engine(&a.engine), wait: if a.wait == "polite" { WaitMode::Polite } else { WaitMode::Spin }, parent_pid: a.parent_pid };
            serve(&cfg).with_context(|| format!("failed to serve policy {}", a.model.display()))?;
            Ok(())
        }
        Cmd::Eval(a) => {
            let project = Project::discover(a.python.as_deref()).context("failed to locate the project")?;
            let cfg = DeployConfig {
                task: a.source.clone(),
                target_env: None,
                source: None,
                undo: None,
                episodes: a.episodes,
                worlds: a.worlds,
                seed: a.seed,
                wait: WaitMode::Spin,
                pin: true,
                engine: engine(&a.engine),
                rows: Rows { source: true, lifted: false, raw: false },
                threads: 1,
                max_episode_steps: 0,
                stall_timeout: Duration::from_secs(60),
                drift: None,
            };
            let r = deploy(&project, &cfg).with_context(|| format!("failed to evaluate the {} policy", a.source))?;
            let row = &r.rows[0];
            if a.json {
                println!("{}", serde_json::json!({"source": a.source, "episodes": row.episodes, "return_mean": row.return_mean, "return_std": row.return_std, "returns": row.returns, "lengths": row.lengths, "engine": r.engine, "seed": a.seed}));
            } else {
                println!("{}: {:.1} ± {:.1} over {} episodes (seed {}, {} engine)", a.source, row.return_mean, row.return_std, row.episodes, a.seed, r.engine.as_str());
            }
            Ok(())
        }
    }
}
