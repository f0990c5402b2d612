//! `lumos calibrate`: fit an undo map for a target task.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use lumos_service::actions::ActionPlan;
use lumos_service::design::{DesignConfig, DesignSearch, DesignStart};
use lumos_stats::criterion::Criterion;
use lumos_stats::fit::{Regress, Weights};
use lumos_service::anytime::PruneConfig;
use lumos_service::calibrate::{calibrate, CalibrateConfig, CalibrationReport, Progress, ProgressState};
use lumos_service::project::Project;
use lumos_service::twin::TwinConfig;
use serde::Deserialize;

/// Flags of `lumos calibrate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Target task (see `lumos tasks`) [default: rotated-halfcheetah].
    #[arg(long)]
    task: Option<String>,
    /// Fitting method: `lin` (LUMOS-LIN, closed-form least squares) or `mlp` (LUMOS, a tch
    /// MLP trained online; its flags are marked [mlp]).
    #[arg(long, default_value = "lin", value_parser = ["lin", "mlp"])]
    method: String,
    /// A user's own target env, `pkg.module:make_env` (needs --source).
    #[arg(long)]
    target_env: Option<String>,
    /// Registered source task of --target-env.
    #[arg(long)]
    source: Option<String>,
    /// Target rollouts per action sequence (paper: ~5000).
    #[arg(long)]
    rollouts: Option<u64>,
    /// Source rollouts per action sequence (free samples; default: --rollouts).
    #[arg(long)]
    source_rollouts: Option<u64>,
    /// Action sequences whose equations are stacked.
    #[arg(long)]
    sequences: Option<usize>,
    /// Observations per rollout (default: d_T, as in the paper).
    #[arg(long)]
    horizon: Option<usize>,
    /// Simulator processes.
    #[arg(long)]
    sims: Option<usize>,
    /// MuJoCo threads per simulator (default: cores / sims, at least 1).
    #[arg(long)]
    threads: Option<usize>,
    /// Run seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Simulator backend: `cpu` (MuJoCo C, mujoco.rollout) or `warp` (mujoco-warp).
    #[arg(long, value_parser = ["cpu", "warp"])]
    backend: Option<String>,
    /// Action sequences: `random` (seeded uniform), `extreme` (seeded corners of the
    /// action box, bang-bang: reaches the speeds a trained policy does), `mixed` (random
    /// and extreme alternating), `source` (a rollout of the source policy) or `design`
    /// (searched on the source task for a well-conditioned design; with --method mlp
    /// only by --design-search pool), or `file` (--actions-from).
    #[arg(long, value_parser = ActionPlan::ALL.map(ActionPlan::name))]
    actions: Option<String>,
    /// Read the action sequences from an action-plan file written by --save-actions (e.g.
    /// a design searched once, spent at every budget); implies --actions file. The file
    /// must match the run's source task, action bounds, horizon and --sequences.
    #[arg(long, value_name = "PATH")]
    actions_from: Option<PathBuf>,
    /// Write the run's action sequences (and a design's report) to this action-plan file
    /// once they are chosen, before any target sample (gzip when it ends in .gz).
    #[arg(long, value_name = "PATH")]
    save_actions: Option<PathBuf>,
    /// [design] What the search maximises: `min-eig` (λ_min of Σ), `logdet` (ln det Σ),
    /// `snr` (λ_min of Σ against the per-rollout noise of the feature sums), `snr-logdet`
    /// (Σ ln(1 + g) over those signal-to-noise eigenvalues g: no one direction below the
    /// noise decides) or `policy` (1 / tr(C Σ⁺), C the second moment of the source policy's
    /// states from its models/<source>/obs_norm.json) [default: min-eig].
    #[arg(long, value_parser = ["min-eig", "logdet", "snr", "snr-logdet", "policy"])]
    design_criterion: Option<String>,
    /// [design] Source rollouts the search may spend [default: 4096 for cem; for pool,
    /// 4 candidates per sequence: 4 x --sequences x --design-rollouts]; no target sample is spent.
    #[arg(long)]
    design_budget: Option<u64>,
    /// [design] Wall-clock cap of the search in seconds [default: none].
    #[arg(long)]
    design_secs: Option<f64>,
    /// [design] Candidate sequences per search generation [default: 16].
    #[arg(long)]
    design_population: Option<usize>,
    /// [design] Source rollouts per candidate [default: 8].
    #[arg(long)]
    design_rollouts: Option<u64>,
    /// [design] Where each sequence's search starts: `random` (the seeded random
    /// sequences, wide spread) or `source` (one rollout of the source policy, the
    /// sequences of --actions source, searched locally around it) [default: random].
    #[arg(long, value_parser = ["random", "source"])]
    design_start: Option<String>,
    /// [design] Initial spread of the search per action entry, as a fraction of the
    /// action range, in (0, 1] [default: 0.5 from random, 0.02 from source].
    #[arg(long)]
    design_spread: Option<f64>,
    /// [design] How sequences are searched: `cem` (greedy over sequences, a cross-entropy
    /// search within each; for LUMOS-LIN's few long sequences) or `pool` (greedy selection
    /// from --design-budget / --design-rollouts seeded random candidates, the first
    /// --sequences of them those of --actions random; for LUMOS's hundreds of short ones)
    /// [default: cem, pool with --method mlp].
    #[arg(long, value_parser = ["cem", "pool"])]
    design_search: Option<String>,
    /// Fit φ_S = A φ_T (no bias column) instead of the default affine φ_S = A φ_T + b.
    #[arg(long)]
    no_affine: bool,
    /// Ridge penalty R >= 0 (default 0), or `twin` [lin]: chosen without target episodes
    /// on the source calibrated against itself with the same sequences and rollout count
    /// (free samples; its undo map is the identity), by the return of π_S∘Û on the source
    /// for every ridge of --twin-ridges (docs/CALIBRATION.md).
    #[arg(long, value_name = "R|twin")]
    ridge: Option<String>,
    /// Leave the bias b out of the ridge penalty [lin, affine, source-on-target]: the
    /// ridge then shrinks only A, and b is fitted exactly for it. A penalised bias is pulled
    /// towards 0 where the target has a large offset (the rotated tasks' angle offsets);
    /// with --ridge twin it makes the twin exact for affine isometries (docs/CALIBRATION.md).
    #[arg(long)]
    free_bias: bool,
    /// [twin] Source episodes deployed per candidate ridge [default: 30].
    #[arg(long)]
    twin_episodes: Option<usize>,
    /// [twin] Independent twins whose scores are averaged [default: 1]; more make the
    /// choice steadier where one twin's map is a noisy draw (few target rollouts).
    #[arg(long)]
    twin_draws: Option<usize>,
    /// [twin] Candidate ridges, in the source's units, increasing
    /// [default: 0,1e-4,3e-4,...,3,10 (half decades)].
    #[arg(long, value_delimiter = ',')]
    twin_ridges: Option<Vec<f64>>,
    /// Keep only the coefficients of the fit that the calibration determines [lin]: the
    /// rollouts are dealt into --groups groups (default 10); if the design has a direction
    /// excited below its own rollout noise, a coefficient (in the design's singular basis) is
    /// kept only if a jackknife t-test over the groups finds it non-zero at level DELTA
    /// [default: 0.01]; a well-excited design is left as least squares fits it. Removes the
    /// amplified noise of barely excited directions (Ant's contact forces) from the
    /// calibration data alone (docs/CALIBRATION.md).
    #[arg(long, value_name = "DELTA", num_args = 0..=1, default_missing_value = "0.01")]
    prune: Option<f64>,
    /// Regression direction: `source-on-target` (the paper's: source sums on target sums)
    /// or `target-on-source` (target sums on the nearly noise-free source sums, then the
    /// fitted forward map is inverted; unbiased for noisy target sums, and it needs only
    /// d_S + 1 equations) [default: source-on-target].
    #[arg(long, value_parser = ["source-on-target", "target-on-source"])]
    regress: Option<String>,
    /// Equation weights [lin]: `uniform` (the paper's cumulative feature sums, every one
    /// alike) or `noise` (per-step equations, each weighted by its own noise variance
    /// estimated from the rollouts: the nearly exact first steps count for more than the
    /// spread-out late ones; feasible weighted least squares, docs/CALIBRATION.md)
    /// [default: uniform].
    #[arg(long, value_name = "uniform|noise")]
    weights: Option<String>,
    /// Rollouts per job chunk.
    #[arg(long)]
    chunk_worlds: Option<usize>,
    /// Output path of the map (default: models/maps/<task>.json).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Read settings from a JSON file (flags override it).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Python interpreter for the simulators (default: .venv/bin/python).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Print one JSON object on stdout instead of the table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    mlp: super::calibrate_mlp::MlpArgs,
    #[command(flatten)]
    anytime: super::anytime::AnytimeArgs,
    /// iceoryx2 run id: services are `lumos/<run-id>/...`, so a simulator started by hand
    /// can join (default: unique to this process). A second runtime on a live id is refused.
    #[arg(long)]
    run_id: Option<String>,
    /// Checkpoint file, for every --method: written atomically (temporary file, fsync,
    /// rename) as work completes, so `--resume` can continue after a crash. With mlp, the
    /// networks trained after sampling (auto's candidates, ensemble members) are also
    /// written, each once trained, to PATH.nets/ (a few MB each), and a resumed run
    /// restores them instead of training them again.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Write the checkpoint after every N completed units of work, for every --method
    /// (lin: sampled chunks) [default: by time only].
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Write the checkpoint at least every T seconds while work completes, for every
    /// --method [default: 30].
    #[arg(long)]
    checkpoint_secs: Option<f64>,
    /// Continue a killed run from its checkpoint, for every --method: give the same
    /// settings; only work the checkpoint lacks is redone, and the file keeps being updated
    /// unless --checkpoint names another.
    #[arg(long)]
    resume: Option<PathBuf>,
}

/// The same settings as a file (`--config`); unknown keys are an error.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    task: Option<String>,
    target_env: Option<String>,
    source: Option<String>,
    rollouts: Option<u64>,
    source_rollouts: Option<u64>,
    sequences: Option<usize>,
    horizon: Option<usize>,
    sims: Option<usize>,
    threads: Option<usize>,
    seed: Option<u64>,
    backend: Option<String>,
    actions: Option<String>,
    actions_from: Option<PathBuf>,
    save_actions: Option<PathBuf>,
    design_criterion: Option<String>,
    design_budget: Option<u64>,
    design_secs: Option<f64>,
    design_population: Option<usize>,
    design_rollouts: Option<u64>,
    design_start: Option<String>,
    design_spread: Option<f64>,
    design_search: Option<String>,
    affine: Option<bool>,
    ridge: Option<serde_json::Value>,
    free_bias: Option<bool>,
    twin_episodes: Option<usize>,
    twin_draws: Option<usize>,
    twin_ridges: Option<Vec<f64>>,
    prune: Option<f64>,
    regress: Option<String>,
    weights: Option<String>,
    chunk_worlds: Option<usize>,
    out: Option<PathBuf>,
    checkpoint: Option<PathBuf>,
    checkpoint_every: Option<usize>,
    checkpoint_secs: Option<f64>,
}


/// `--ridge`: a fixed penalty, or the source twin's choice.
fn ridge_setting(args: &Args, file: &mut FileConfig) -> anyhow::Result<(f64, Option<TwinConfig>)> {
    let twin_flags = args.twin_episodes.is_some() || args.twin_ridges.is_some() || args.twin_draws.is_some() || file.twin_episodes.is_some() || file.twin_ridges.is_some() || file.twin_draws.is_some();
    let file_ridge = file.ridge.take();
    let (ridge, twin) = match (&args.ridge, &file_ridge) {
        (None, None) => (0.0, false),
        (Some(s), _) if s == "twin" => (0.0, true),
        (Some(s), _) => match s.parse::<f64>() {
            Ok(r) => (r, false),
            Err(_) => anyhow::bail!("invalid configuration: --ridge must be a number >= 0 or \"twin\", got \"{s}\""),
        },
        (None, Some(serde_json::Value::String(s))) if s == "twin" => (0.0, true),
        (None, Some(v)) => match v.as_f64() {
            Some(r) => (r, false),
            None => anyhow::bail!("config: field `ridge` must be a number >= 0 or \"twin\", got {v}"),
        },
    };
    if twin_flags && !twin {
        anyhow::bail!("invalid configuration: --twin-episodes/--twin-ridges/--twin-draws need --ridge twin");
    }
    if twin && args.method != "lin" {
        anyhow::bail!("invalid configuration: --ridge twin is for --method lin");
    }
    let twin = twin.then(|| {
        let d = TwinConfig::default();
        TwinConfig {
            ridges: args.twin_ridges.clone().or(file.twin_ridges.take()).unwrap_or(d.ridges),
            episodes: args.twin_episodes.or(file.twin_episodes).unwrap_or(d.episodes),
            worlds: d.worlds,
            draws: args.twin_draws.or(file.twin_draws).unwrap_or(d.draws),
        }
    });
    Ok((ridge, twin))
}

/// Groups of `--prune` without `--groups`: ten, so each jackknife fit keeps 90 % of the
/// rollouts and the t-test has 9 degrees of freedom.
const DEFAULT_PRUNE_GROUPS: usize = 10;

struct Bar(ProgressBar);

impl Progress for Bar {
    fn update(&self, s: ProgressState) {
        self.0.set_length(s.target_total + s.source_total);
        self.0.set_position(s.target_done + s.source_done);
        self.0.set_message(format!("target {}/{}", s.target_done, s.target_total));
    }
    fn phase(&self, name: &str) {
        self.0.set_prefix(name.to_string());
    }
}

fn load_file(path: &PathBuf) -> anyhow::Result<FileConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("failed to read config {}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))
}

fn build_config(args: &Args, project: &Project) -> anyhow::Result<CalibrateConfig> {
    let mut file = match &args.config {
        Some(p) => load_file(p)?,
        None => FileConfig::default(),
    };
    // Taken out before the other fields are moved out of `file`.
    let design_file = DesignFile {
        design_criterion: file.design_criterion.take(),
        design_budget: file.design_budget.take(),
        design_secs: file.design_secs.take(),
        design_population: file.design_population.take(),
        design_rollouts: file.design_rollouts.take(),
        design_start: file.design_start.take(),
        design_spread: file.design_spread.take(),
        design_search: file.design_search.take(),
    };
    let (ridge, twin) = ridge_setting(args, &mut file)?;
    let task = args.task.clone().or(file.task).unwrap_or_else(|| "rotated-halfcheetah".to_string());
    let sims = args.sims.or(file.sims).unwrap_or(1);
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mlp = (args.method == "mlp").then(|| super::calibrate_mlp::paper_plan(&task));
    let rollouts = args.rollouts.or(file.rollouts).unwrap_or(mlp.map_or(5000, |p| p.rollouts));
    let actions_from = args.actions_from.clone().or(file.actions_from.take());
    let actions = match args.actions.clone().or(file.actions.clone()).as_deref() {
        None if actions_from.is_some() => ActionPlan::File,
        None => mlp.map_or(ActionPlan::Random, |p| p.actions),
        Some(name) => ActionPlan::parse(name).ok_or_else(|| {
            let known: Vec<String> = ActionPlan::ALL.iter().map(|p| format!("\"{}\"", p.name())).collect();
            anyhow::anyhow!("config: field `actions` must be one of {}, got \"{name}\"", known.join(", "))
        })?,
    };
    let sequences = args.sequences.or(file.sequences).unwrap_or(mlp.map_or(1, |p| p.sequences));
    let design = design_config(args, design_file, actions, mlp.is_some(), sequences)?;
    if mlp.is_some() && design.search != DesignSearch::Pool && actions == ActionPlan::Design {
        // Before the budget is validated: a CEM's budget error would hide the real problem.
        anyhow::bail!("invalid configuration: --actions design with --method mlp needs --design-search pool (a CEM per sequence does not scale to LUMOS's hundreds of sequences)");
    }
    if mlp.is_some() && (args.regress.is_some() || file.regress.is_some()) {
        anyhow::bail!("invalid configuration: --regress is for --method lin (the MLP is trained on eq. 9's loss)");
    }
    let regress = match args.regress.clone().or(file.regress.clone()) {
        None => Regress::SourceOnTarget,
        Some(r) => Regress::parse(&r).ok_or_else(|| anyhow::anyhow!("config: field `regress` must be \"source-on-target\" or \"target-on-source\", got \"{r}\""))?,
    };
    let free_bias = args.free_bias || file.free_bias.unwrap_or(false);
    let weights = match (&args.weights, &file.weights) {
        (None, None) => Weights::Uniform,
        _ if args.method != "lin" => anyhow::bail!("invalid configuration: --weights is for --method lin"),
        (Some(w), _) => Weights::parse(w).ok_or_else(|| anyhow::anyhow!("invalid configuration: --weights must be \"uniform\" or \"noise\", got \"{w}\""))?,
        (None, Some(w)) => Weights::parse(w).ok_or_else(|| anyhow::anyhow!("config: field `weights` must be \"uniform\" or \"noise\", got \"{w}\""))?,
    };
    // The fit's own combinations are checked by CalibrateConfig::validate; the MLP path
    // never builds that config.
    if free_bias && args.method != "lin" {
        anyhow::bail!("invalid configuration: --free-bias is for --method lin");
    }
    let prune = match args.prune.or(file.prune.take()) {
        None => None,
        Some(_) if args.method != "lin" => anyhow::bail!("invalid configuration: --prune is for --method lin"),
        Some(delta) => Some(PruneConfig { groups: args.anytime.groups.unwrap_or(DEFAULT_PRUNE_GROUPS), delta }),
    };
    let target_env = args.target_env.clone().or(file.target_env);
    let checkpoint_secs = args.checkpoint_secs.or(file.checkpoint_secs).unwrap_or(30.0);
    if !(checkpoint_secs > 0.0 && checkpoint_secs <= 86_400.0) {
        anyhow::bail!("invalid configuration: --checkpoint-secs must be in (0, 86400], got {checkpoint_secs}");
    }
    let label = match &target_env {
        Some(t) => format!("user-{}", t.replace([':', '.', '/'], "_")),
        None => task.clone(),
    };
    Ok(CalibrateConfig {
        task,
        target_env,
        source: args.source.clone().or(file.source),
        rollouts,
        source_rollouts: args.source_rollouts.or(file.source_rollouts).unwrap_or(mlp.map_or(rollouts, |p| p.source_rollouts)),
        sequences,
        horizon: args.horizon.or(file.horizon),
        sims,
        threads_per_sim: args.threads.or(file.threads).unwrap_or((cores / sims.max(1)).max(1)),
        seed: args.seed.or(file.seed).unwrap_or(0),
        backend: args.backend.clone().or(file.backend).unwrap_or_else(|| "cpu".to_string()),
        actions,
        design,
        actions_from,
        save_actions: args.save_actions.clone().or(file.save_actions.take()),
        affine: if args.no_affine { false } else { file.affine.unwrap_or(true) },
        ridge,
        twin,
        prune,
        regress,
        free_bias,
        weights,
        chunk_worlds: args.chunk_worlds.or(file.chunk_worlds),
        out: args.out.clone().or(file.out).unwrap_or_else(|| project.models().join("maps").join(format!("{label}.json"))),
        stall_timeout: Duration::from_secs(120),
        run_id: args.run_id.clone(),
        checkpoint: args.checkpoint.clone().or(file.checkpoint),
        checkpoint_every: args.checkpoint_every.or(file.checkpoint_every),
        checkpoint_interval: Duration::from_secs_f64(checkpoint_secs),
        resume: args.resume.clone(),
        anytime: args.anytime.config(&args.method, prune.is_some())?,
    })
}

/// The `--design-*` settings, from the command line or the config file; given without
/// `--actions design` they are an error, since they would silently do nothing.
#[derive(Default)]
struct DesignFile {
    design_criterion: Option<String>,
    design_budget: Option<u64>,
    design_secs: Option<f64>,
    design_population: Option<usize>,
    design_rollouts: Option<u64>,
    design_start: Option<String>,
    design_spread: Option<f64>,
    design_search: Option<String>,
}

impl DesignFile {
    fn from_args(a: &Args) -> Self {
        DesignFile {
            design_criterion: a.design_criterion.clone(),
            design_budget: a.design_budget,
            design_secs: a.design_secs,
            design_population: a.design_population,
            design_rollouts: a.design_rollouts,
            design_start: a.design_start.clone(),
            design_spread: a.design_spread,
            design_search: a.design_search.clone(),
        }
    }

    /// Each setting from `self`, else from `other` (flags over the file).
    fn or(self, other: DesignFile) -> Self {
        DesignFile {
            design_criterion: self.design_criterion.or(other.design_criterion),
            design_budget: self.design_budget.or(other.design_budget),
            design_secs: self.design_secs.or(other.design_secs),
            design_population: self.design_population.or(other.design_population),
            design_rollouts: self.design_rollouts.or(other.design_rollouts),
            design_start: self.design_start.or(other.design_start),
            design_spread: self.design_spread.or(other.design_spread),
            design_search: self.design_search.or(other.design_search),
        }
    }
}

fn design_config(args: &Args, file: DesignFile, actions: ActionPlan, mlp: bool, sequences: usize) -> anyhow::Result<DesignConfig> {
    let s = DesignFile::from_args(args).or(file);
    let given = s.design_criterion.is_some()
        || s.design_budget.is_some()
        || s.design_secs.is_some()
        || s.design_population.is_some()
        || s.design_rollouts.is_some()
        || s.design_start.is_some()
        || s.design_spread.is_some()
        || s.design_search.is_some();
    if given && actions != ActionPlan::Design {
        anyhow::bail!("invalid configuration: --design-* settings need --actions design (actions is {})", actions.name());
    }
    let d = DesignConfig::default();
    let criterion = match s.design_criterion {
        None => d.criterion,
        Some(c) => Criterion::parse(&c).ok_or_else(|| anyhow::anyhow!("config: field `design_criterion` must be \"min-eig\", \"logdet\", \"snr\", \"snr-logdet\" or \"policy\", got \"{c}\""))?,
    };
    let start = match s.design_start {
        None => d.start,
        Some(x) => DesignStart::parse(&x).ok_or_else(|| anyhow::anyhow!("config: field `design_start` must be \"random\" or \"source\", got \"{x}\""))?,
    };
    let search = match s.design_search {
        None if mlp => DesignSearch::Pool,
        None => d.search,
        Some(x) => DesignSearch::parse(&x).ok_or_else(|| anyhow::anyhow!("config: field `design_search` must be \"cem\" or \"pool\", got \"{x}\""))?,
    };
    let rollouts_per_candidate = s.design_rollouts.unwrap_or(d.rollouts_per_candidate);
    // A pool's default is four candidates per sequence: the CEM's default budget would
    // leave LUMOS's 500 sequences a pool of 512, next to no choice.
    let budget_rollouts = match (s.design_budget, search) {
        (Some(b), _) => b,
        (None, DesignSearch::Pool) => POOL_CANDIDATES_PER_SEQUENCE * sequences as u64 * rollouts_per_candidate,
        (None, DesignSearch::Cem) => d.budget_rollouts,
    };
    Ok(DesignConfig {
        search,
        start,
        spread: s.design_spread,
        criterion,
        budget_rollouts,
        budget_secs: s.design_secs.or(d.budget_secs),
        population: s.design_population.unwrap_or(d.population),
        rollouts_per_candidate,
    })
}

/// Candidates per sequence in a pool search's default budget.
const POOL_CANDIDATES_PER_SEQUENCE: u64 = 4;

/// The two table rows of a design search: what it cost and what it found.
pub(crate) fn design_rows(d: &lumos_service::design::DesignReport) -> [(&'static str, String); 2] {
    // Only a pool search reports `kept_random`.
    let (how, from) = match d.kept_random {
        Some(k) => (format!("greedy from a pool of {} ({k} of the random plan kept)", d.candidates), "pool search".to_string()),
        None => (format!("{} generations", d.generations), format!("from {} (spread {})", d.start, d.spread)),
    };
    let cost = format!("{} source rollouts ({} samples), 0 target, {:.1} s, {how}, stopped by {}", d.source_rollouts, d.source_samples, d.seconds, d.stopped_by);
    let anchors = d.source.map(|s| format!(", source policy {:.4e} (rank {})", s.value, s.rank)).unwrap_or_default();
    let crit = format!("{} on the source, {from}: designed {:.4e} (rank {}), random {:.4e} (rank {}){anchors}", d.criterion, d.designed.value, d.designed.rank, d.random.value, d.random.rank);
    [("design cost", cost), ("design criterion", crit)]
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.4e}")).unwrap_or_else(|| "n/a (no ground truth)".into())
}

fn print_table(r: &CalibrationReport) {
    let rows: Vec<(&str, String)> = vec![
        ("task", format!("{} (source {})", r.task, r.source)),
        ("method", format!("{} ({} actions, affine {}, ridge {}{}, regress {})", r.method, r.actions, r.affine, r.ridge, if r.free_bias { " (bias free)" } else { "" }, r.regress)),
        ("weights", r.weights.clone()),
        ("dimensions", format!("d_T {} -> d_S {}, horizon {}, sequences {}", r.d_t, r.d_s, r.horizon, r.sequences)),
        ("target samples", format!("{} ({} rollouts)", r.target_samples, r.target_rollouts)),
        ("source samples", format!("{}", r.source_samples)),
        ("rejected", format!("target {}, source {}", r.target.rejected.total(), r.source_accounting.rejected.total())),
        ("lambda_min(Sigma)", format!("{:.4e}", r.lambda_min)),
        ("condition number", format!("{:.4e} (rank {} of {})", r.condition_number, r.rank, r.unknowns)),
        ("residual", format!("rms {:.4e}, max {:.4e}", r.residual, r.residual_max)),
        ("|U^ - U*|_max", format!("{} (all entries: {})", fmt_opt(r.undo_error_max), fmt_opt(r.undo_error_max_raw))),
        ("throughput", format!("{:.0} env steps/s ({:.0} target), {} sims", r.env_steps_per_s, r.target_steps_per_s, r.sims)),
        ("time", format!("sampling {:.2} s, fit {:.3} s", r.sampling_s, r.fit_s)),
        ("map", r.out.clone()),
    ];
    let mut rows = rows;
    if let Some(d) = &r.design {
        let [cost, crit] = design_rows(d);
        rows.insert(5, cost);
        rows.insert(6, crit);
    }
    if let (Some(from), Some(c)) = (&r.resumed_from, &r.carried_over) {
        rows.push(("resumed from", format!("{from} ({} chunks, {} target samples carried over)", c.chunks, c.target_samples)));
    }
    if let Some(c) = &r.checkpoint {
        rows.push(("checkpoint", format!("{c} ({} written)", r.checkpoints_written)));
    }
    if let Some(a) = &r.anytime {
        rows.extend(super::anytime::table_rows(a));
    }
    if let Some(t) = &r.twin {
        rows.push(("twin", format!("{}: {} draw(s), {} rollouts ({} source samples, free), {} episodes per ridge and draw, source return {:.1}, scale {:.4e}", t.task, t.draws, t.rollouts, t.samples, t.episodes, t.source_return, t.scale)));
        for (i, c) in t.candidates.iter().enumerate() {
            let mark = if i == t.chosen { "  <- chosen" } else { "" };
            let short = |r: f64| if r == 0.0 { "0".to_string() } else { format!("{r:.1e}") };
            rows.push(("", format!("ridge {} (target {}): ratio {:.3}, smoothed {:.3}{mark}", short(c.twin_ridge), short(c.ridge), c.ratio, c.smoothed_ratio)));
        }
    }
    if let Some(p) = &r.prune {
        let q = &p.report;
        rows.push(("pruned", format!("kept {} of {} coefficients ({} of {} directions) at level {} ({} groups, |t| > {:.2})", q.kept, q.coefficients, q.directions_kept, q.rank, q.delta, q.groups, q.quantile)));
        rows.push(("unpruned", format!("residual rms {:.4e}, |U^ - U*|_max {}", q.residual_rms_unpruned, fmt_opt(p.undo_error_max_unpruned))));
    }
    for (k, v) in rows {
        println!("{k:>18}  {v}");
    }
}

/// Runs `lumos calibrate`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let project = Project::discover(args.python.as_deref()).context("failed to locate the project")?;
    let cfg = build_config(&args, &project)?;
    cfg.validate().context("failed to start calibration")?;
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>20} [{bar:40}] {percent:>3}% {msg} ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let progress = Bar(bar);
    if args.method == "mlp" {
        let ck = super::calibrate_mlp::CheckpointFlags {
            checkpoint: cfg.checkpoint.clone(),
            every: cfg.checkpoint_every.map(|n| n as u64),
            interval: Some(cfg.checkpoint_interval),
            resume: cfg.resume.clone(),
        };
        return super::calibrate_mlp::run(&project, &cfg, &args.mlp, &ck, args.json, &progress, || progress.0.finish_and_clear());
    }
    let label = cfg.target_env.as_deref().map(|t| format!("user target {t}")).unwrap_or_else(|| cfg.task.clone());
    let report = calibrate(&project, &cfg, &progress).with_context(|| format!("failed to calibrate {label}"));
    progress.0.finish_and_clear();
    let report = report?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}
