//! `lumos calibrate --method mlp`: LUMOS (Algorithm 2), a tch MLP undo map trained online.
//!
//! The flags of the network and its training ([`MlpArgs`]) are flattened into
//! `lumos calibrate`'s own; the sampling flags (`--task`, `--sequences`, `--rollouts`,
//! `--horizon`, ...) and `--checkpoint`/`--checkpoint-every`/`--resume` are shared with
//! `--method lin`. Defaults follow the paper's Appendix D per task ([`paper_plan`]).

use std::time::Duration;

use anyhow::Context;
use lumos_mlp::{Activation, Arch, DeviceChoice, LossForm, LossWeights};
use lumos_service::actions::ActionPlan;
use lumos_service::calibrate::{CalibrateConfig, Progress};
use lumos_service::calibrate_mlp::{calibrate_mlp, BranchInputs, BranchSearch, MlpCalibrateConfig, MlpCalibrationReport};
use lumos_service::project::Project;

/// Flags of `--method mlp` (ignored by `--method lin`).
#[derive(Debug, Clone, clap::Args)]
pub struct MlpArgs {
    /// [mlp] Hidden layer widths, comma-separated [default: the paper's per task: 128
    /// polar-halfcheetah, 256 polar-ant, 16 pixelcartpole, else 128].
    #[arg(long, value_delimiter = ',')]
    pub hidden: Option<Vec<usize>>,
    /// [mlp] Training epochs in all, counting those taken while batches still arrive.
    #[arg(long, default_value_t = 10_000)]
    pub epochs: u64,
    /// [mlp] Epochs at least after the last batch arrived [default: epochs / 10].
    #[arg(long)]
    pub final_epochs: Option<u64>,
    /// [mlp] Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// [mlp] Adam weight decay (L2, as torch.optim.Adam).
    #[arg(long, default_value_t = 1e-4)]
    pub weight_decay: f64,
    /// [mlp] Action sequences per gradient step; 0 = all (full batch).
    #[arg(long, default_value_t = 0)]
    pub batch_sequences: usize,
    /// [mlp] Memory cap of the per-rollout target-observation buffer, MiB; beyond it a
    /// uniform subsample of rollouts per sequence is kept (see docs/MLP.md).
    #[arg(long, default_value_t = 1024)]
    pub buffer_mb: u64,
    /// [mlp] Training device: cpu, cuda, or auto (CUDA when tch sees a GPU).
    #[arg(long, default_value = "auto", value_parser = ["cpu", "cuda", "auto"])]
    pub device: String,
    /// [mlp] libtorch threads for CPU training (1 leaves the other cores to the simulators).
    #[arg(long, default_value_t = 1)]
    pub train_threads: usize,
    /// [mlp] libtorch threads after sampling for the head network's training and the map's
    /// assembly, which run alone (default: --train-threads). With --train-parallel P, give
    /// it --train-threads x P to use the cores the later networks will use.
    #[arg(long)]
    pub head_threads: Option<usize>,
    /// [mlp] Networks trained at a time after sampling (the ensemble's members and
    /// `auto`'s candidates), each on its own thread with --train-threads libtorch threads.
    /// The map is bit-identical for every value; use the number of idle cores. Each network
    /// holds its own copy of the buffered target data (up to --buffer-mb).
    #[arg(long, default_value_t = 1)]
    pub train_parallel: usize,
    /// [mlp] Hidden activation.
    #[arg(long, default_value = "relu", value_parser = ["relu", "tanh"])]
    pub activation: String,
    /// [mlp] Longest stretch of gradient steps while waiting for a batch, ms; 0 = train
    /// only after sampling (the run then depends on its seed alone).
    #[arg(long, default_value_t = 5)]
    pub idle_ms: u64,
    /// [mlp] Held-out target rollouts for verification against a task's ground truth
    /// (not used by training; 0 = skip).
    #[arg(long, default_value_t = 64)]
    pub verify_rollouts: u64,
    /// [mlp] Do not standardise the network's inputs.
    #[arg(long)]
    pub no_input_norm: bool,
    /// [mlp] Do not scale the network's outputs by the source statistics.
    #[arg(long)]
    pub no_output_norm: bool,
    /// [mlp] Architecture: `residual` (an affine skip started at the closed-form
    /// LUMOS-LIN fit of the same data, plus the MLP; trains after sampling) or `plain`
    /// (the paper's MLP).
    #[arg(long, default_value = "residual", value_parser = ["plain", "residual"])]
    pub mlp_arch: String,
    /// [mlp] Loss: `per-step` (eq. 9's moment conditions step by step) or `cumulative`
    /// (the paper's eq. 9 on cumulative feature sums).
    #[arg(long, default_value = "per-step", value_parser = ["per-step", "cumulative"])]
    pub mlp_loss: String,
    /// [mlp] Fraction of the action sequences held out of the gradient; the weights with
    /// the lowest held-out loss are exported (0 = none: the last weights).
    #[arg(long, default_value_t = 0.1)]
    pub holdout: f64,
    /// [mlp] Stop once the held-out loss has not improved for this many epochs (0 = train
    /// the whole schedule).
    #[arg(long, default_value_t = 0)]
    pub patience: u64,
    /// [mlp] Beyond the box of the training observations: `linear` (the network at the
    /// clamped input plus its mean Jacobian times the excess) or `none` (the network).
    #[arg(long, default_value = "linear", value_parser = ["linear", "none"])]
    pub extrapolate: String,
    /// [mlp] With --resume: keep the checkpoint's sampled data and train a fresh network
    /// under this run's flags (nothing is sampled again; no checkpoint is written unless
    /// --checkpoint names one).
    #[arg(long)]
    pub retrain: bool,
    /// [mlp] Networks trained on the same data from different initial weights (member 0
    /// is the one checkpointed); the map is their mean, merged into one wider network.
    #[arg(long, default_value_t = 1)]
    pub ensemble: usize,
    /// [mlp, residual] The target components the non-linear branch reads: `all`, `auto`
    /// (ranked by how non-linearly an all-input network uses them; the prefix with the
    /// lowest held-out loss wins) or a comma list of 0-based components. The linear skip
    /// reads every component either way.
    #[arg(long, default_value = "all")]
    pub branch_inputs: String,
    /// [mlp] Debias the loss: subtract each sequence's sampling variance of its mean
    /// lifted observation (from its kept rollouts), which removes the shrinkage that
    /// noisy mean target observations put on a least-squares fit (errors in variables).
    #[arg(long)]
    pub debias: bool,
    /// [mlp] Average each sequence's kept rollouts on the hidden activations, before the
    /// network's affine last layer, skip and normalisations: the same loss in exact
    /// arithmetic, 2-3x faster on wide networks (PolarAnt). Off by default so that maps
    /// trained without it are reproduced bit for bit. Not with --debias.
    #[arg(long)]
    pub fast_loss: bool,
    /// [mlp] How the per-step loss weighs its equations: `uniform` (the paper) or `noise`
    /// (each step and source component by the inverse of the source's per-step variance,
    /// pooled over the sequences: the first steps' means are nearly exact, the late ones
    /// noisy). Needs --mlp-loss per-step and --source-rollouts >= 2.
    #[arg(long, default_value = "uniform", value_parser = ["uniform", "noise"])]
    pub loss_weights: String,
    /// [mlp, residual] The source components the non-linear branch writes: `all`, `auto`
    /// (ranked by how non-linearly an all-input network computes them; after the inputs'
    /// choice, the prefix with the lowest held-out loss wins, see --branch-margin) or a comma list of 0-based
    /// components. The others are the linear skip's and the bias's (an affine map).
    #[arg(long, default_value = "all")]
    pub branch_outputs: String,
    /// [mlp] For `auto` branch choices: a larger set must lower the held-out loss by more
    /// than this many standard errors of the paired per-sequence difference to be chosen.
    /// 0 (the default, so that every committed command reproduces its maps) takes any
    /// decrease; 1 is the one-standard-error rule, recommended with --branch-outputs auto.
    #[arg(long, default_value_t = 0.0)]
    pub branch_margin: f64,
}

/// `--branch-inputs` as typed; the error is the one line after "invalid --branch-inputs: ".
fn parse_branch_inputs(s: &str) -> Result<BranchInputs, String> {
    match s {
        "all" => Ok(BranchInputs::All),
        "auto" => Ok(BranchInputs::Auto),
        list => {
            let v: Result<Vec<usize>, _> = list.split(',').map(|p| p.trim().parse::<usize>()).collect();
            match v {
                Ok(mut v) if !v.is_empty() => {
                    v.sort_unstable();
                    if v.windows(2).any(|w| w[0] == w[1]) {
                        return Err(format!("expected distinct components, got {list:?}"));
                    }
                    Ok(BranchInputs::List(v))
                }
                _ => Err(format!("expected `all`, `auto` or a comma list of 0-based components such as 11,12, got {list:?}")),
            }
        }
    }
}

/// The paper's sampling plan for `--method mlp` on a task (Appendix D).
#[derive(Debug, Clone, Copy)]
pub struct PaperPlan {
    /// Action sequences.
    pub sequences: usize,
    /// Target rollouts per sequence.
    pub rollouts: u64,
    /// Source rollouts per sequence.
    pub source_rollouts: u64,
    /// Source-anchored (pixel) or random (Polar) sequences.
    pub actions: ActionPlan,
}

/// Polar tasks: 500 random sequences of length d_T, 10 target rollouts each, 10 source
/// rollouts (HalfCheetah) or 3 (Ant); pixel: 500 source-anchored sequences of length 5,
/// 500 target and 20 source rollouts. Other tasks get the Polar-HalfCheetah plan.
pub fn paper_plan(task: &str) -> PaperPlan {
    match task {
        "polar-ant" => PaperPlan { sequences: 500, rollouts: 10, source_rollouts: 3, actions: ActionPlan::Random },
        "pixelcartpole" => PaperPlan { sequences: 500, rollouts: 500, source_rollouts: 20, actions: ActionPlan::Source },
        _ => PaperPlan { sequences: 500, rollouts: 10, source_rollouts: 10, actions: ActionPlan::Random },
    }
}

/// Checkpoint flags shared with `--method lin`.
#[derive(Debug, Clone, Default)]
pub struct CheckpointFlags {
    /// `--checkpoint PATH`.
    pub checkpoint: Option<std::path::PathBuf>,
    /// `--checkpoint-every N` (for mlp: epochs).
    pub every: Option<u64>,
    /// `--checkpoint-secs T`.
    pub interval: Option<Duration>,
    /// `--resume PATH`.
    pub resume: Option<std::path::PathBuf>,
}

fn mlp_config(base: &CalibrateConfig, a: &MlpArgs, ck: &CheckpointFlags) -> anyhow::Result<MlpCalibrateConfig> {
    let device = match a.device.as_str() {
        "cpu" => DeviceChoice::Cpu,
        "cuda" => DeviceChoice::Cuda,
        _ => DeviceChoice::Auto,
    };
    let activation = if a.activation == "tanh" { Activation::Tanh } else { Activation::Relu };
    if a.buffer_mb == 0 || a.buffer_mb > (1 << 24) {
        anyhow::bail!("invalid configuration: --buffer-mb must be in 1..=16777216, got {}", a.buffer_mb);
    }
    Ok(MlpCalibrateConfig {
        base: base.clone(),
        hidden: a.hidden.clone(),
        activation,
        epochs: a.epochs,
        final_epochs: a.final_epochs.unwrap_or(a.epochs / 10),
        lr: a.lr,
        weight_decay: a.weight_decay,
        batch_sequences: a.batch_sequences,
        buffer_bytes: a.buffer_mb << 20,
        device,
        train_threads: a.train_threads,
        head_threads: a.head_threads.unwrap_or(a.train_threads),
        train_parallel: a.train_parallel,
        // Resuming keeps writing the file it resumed from unless --checkpoint names another;
        // a retrain leaves the file it read alone.
        checkpoint: if a.retrain { ck.checkpoint.clone() } else { ck.checkpoint.clone().or_else(|| ck.resume.clone()) },
        checkpoint_every: ck.every.unwrap_or(1000).max(1),
        checkpoint_interval: ck.interval.unwrap_or(Duration::from_secs(30)),
        resume: ck.resume.clone(),
        idle_budget: Duration::from_millis(a.idle_ms),
        verify_rollouts: a.verify_rollouts,
        input_norm: !a.no_input_norm,
        output_norm: !a.no_output_norm,
        arch: if a.mlp_arch == "plain" { Arch::Plain } else { Arch::Residual },
        loss: if a.mlp_loss == "cumulative" { LossForm::Cumulative } else { LossForm::PerStep },
        holdout: a.holdout,
        patience: a.patience,
        extrapolate: a.extrapolate == "linear",
        retrain: a.retrain,
        ensemble: a.ensemble,
        debias: a.debias,
        fast_loss: a.fast_loss,
        branch_margin: a.branch_margin,
        branch_outputs: parse_branch_inputs(&a.branch_outputs).map_err(|e| anyhow::anyhow!("invalid configuration: --branch-outputs: {e}"))?,
        loss_weights: if a.loss_weights == "noise" { LossWeights::Noise } else { LossWeights::Uniform },
        branch_inputs: parse_branch_inputs(&a.branch_inputs).map_err(|e| anyhow::anyhow!("invalid configuration: --branch-inputs: {e}"))?,
    })
}

/// A branch set for the table: the components (or `all`), how they were chosen and how
/// many candidates were tried.
fn branch_row(set: &Option<Vec<usize>>, search: &BranchSearch) -> String {
    match set {
        None => format!("all ({})", search.mode),
        Some(v) => format!("{v:?} ({}; {} candidates)", search.mode, search.candidates.len()),
    }
}

fn print_table(r: &MlpCalibrationReport) {
    let mut rows: Vec<(&str, String)> = vec![
        ("task", format!("{} (source {})", r.task, r.source)),
        ("method", format!("mlp ({} actions, hidden {:?} {}, device {})", r.actions, r.hidden, r.activation, r.device)),
        ("dimensions", format!("d_T {} -> d_S {}, horizon {}, sequences {}", r.d_t, r.d_s, r.horizon, r.sequences)),
        ("target samples", format!("{} ({} rollouts; {} kept, {} dropped by the cap, {} quarantined)", r.target_samples, r.target_rollouts, r.target_rollouts_kept, r.target_rollouts_dropped_by_cap, r.target_rollouts_quarantined)),
        ("source samples", format!("{}", r.source_samples)),
        ("buffer", format!("{} rollouts per sequence, {:.1} MiB", r.buffer_quota, r.buffer_bytes as f64 / 1048576.0)),
        ("training", format!("{:.0} epochs, {} steps ({} while sampling), lr {}, wd {}, {} arch, {} loss{}{}, ensemble of {}", r.epochs, r.steps, r.steps_during_sampling, r.lr, r.weight_decay, r.arch, r.loss_form, match (r.debias, r.loss_weights.mode.as_str()) { (true, "noise") => " (debiased, noise weights)", (true, _) => " (debiased)", (false, "noise") => " (noise weights)", _ => "" }, if r.fast_loss { ", fast evaluation" } else { "" }, r.ensemble)),
        ("loss", format!("first {:.4e}, 10% {:.4e}, 50% {:.4e}, last {:.4e}, final full {:.4e} (eq. 9: {:.4e})", r.loss.first, r.loss.at_10, r.loss.at_50, r.loss.last, r.final_loss, r.final_loss_eq9)),
        ("throughput", format!("{:.3e} rollouts/s, {:.2} epochs/s in training; ingest {:.0} target rollouts/s", r.train_rollouts_per_s, r.epochs_per_s, r.ingest_rollouts_per_s)),
        ("time", format!("sampling {:.2} s, training after sampling {:.2} s (compute {:.2} s){}", r.sampling_s, r.training_after_sampling_s, r.train_compute_s, match &r.threads { Some(t) => format!("; libtorch threads {} (head after sampling {}), {} network(s) at a time", t.train, t.head, t.parallel), None => String::new() })),
    ];
    if let Some(d) = &r.design {
        let [cost, crit] = super::calibrate::design_rows(d);
        rows.insert(5, cost);
        rows.insert(6, crit);
    }
    match &r.best {
        Some(b) => rows.push(("held out", format!("{} sequences; map {:.4e}; member 0 best {:.4e} at epoch {:.0}, last {:.4e}{}", r.holdout_sequences, r.holdout_loss.unwrap_or(f64::NAN), b.loss, b.epochs, r.holdout_loss_last.unwrap_or(f64::NAN), if r.stopped_early { ", stopped early" } else { "" }))),
        None => rows.push(("held out", "none (the last weights are exported)".into())),
    }
    rows.push(("branch inputs", branch_row(&r.branch_inputs.inputs, &r.branch_inputs.search)));
    rows.push(("branch outputs", branch_row(&r.branch_outputs.outputs, &r.branch_outputs.search)));
    match &r.verification {
        Some(v) => rows.push(("|U - U*| lifted", format!("rms {:.4e}, max {:.4e}, relative rms {:.4} ({} held-out obs, {} truth)", v.rms, v.max_abs, v.relative_rms, v.samples, v.truth))),
        None => rows.push(("|U - U*| lifted", "n/a (no closed-form ground truth)".into())),
    }
    if let Some(c) = &r.checkpoint {
        rows.push(("checkpoint", format!("{c} (trained networks in {c}.nets/)")));
    }
    if !r.restored_networks.is_empty() || !r.refused_network_files.is_empty() {
        rows.push(("restored networks", format!("{} ({}); {} files refused", r.restored_networks.len(), r.restored_networks.join(", "), r.refused_network_files.len())));
    }
    if let Some(c) = &r.resumed_from {
        rows.push(("resumed from", c.clone()));
    }
    rows.push(("map", r.out.clone()));
    for (k, v) in rows {
        println!("{k:>18}  {v}");
    }
}

/// Runs `lumos calibrate --method mlp` with the shared settings `base`.
pub fn run(project: &Project, base: &CalibrateConfig, args: &MlpArgs, ck: &CheckpointFlags, json: bool, progress: &dyn Progress, finish: impl FnOnce()) -> anyhow::Result<()> {
    let cfg = mlp_config(base, args, ck)?;
    cfg.validate().context("failed to start calibration")?;
    let label = base.target_env.as_deref().map(|t| format!("user target {t}")).unwrap_or_else(|| base.task.clone());
    let report = calibrate_mlp(project, &cfg, progress).with_context(|| format!("failed to calibrate {label} (--method mlp)"));
    finish();
    let report = report?;
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}
