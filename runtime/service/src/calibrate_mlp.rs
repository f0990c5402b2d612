//! A whole LUMOS calibration (the paper's Algorithm 2): a tch MLP `U_theta` trained online
//! while the simulators still stream batches, then to the end of its schedule.
//!
//! - [`MlpCalibrateConfig`]: the shared sampling settings ([`CalibrateConfig`]) plus the
//!   network, optimiser, buffer cap, checkpointing and verification settings.
//! - [`MlpSink`]: the [`ChunkSink`] that copies each chunk's batches into its partial
//!   state, moves a chunk into the trainer only on [`ChunkSink::commit`], and takes
//!   gradient steps in [`ChunkSink::idle`] (a few milliseconds each time, sized from the
//!   measured cost of a step), checkpointing as it goes.
//! - [`calibrate_mlp`] runs it: sequences, sampling, training, verification, map file, and
//!   an [`MlpCalibrationReport`].
//!
//! Target samples are counted end to end: every committed target observation is in the
//! trainer (kept in the buffer, or dropped by the memory cap and counted as such), or in a
//! chunk quarantined for a non-finite batch (counted), and the identity is checked.
//! Verification against a task's ground truth runs only after training, on fresh held-out
//! target rollouts that training never sees (their samples are reported separately).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use lumos_mlp::tch::Device;
use lumos_mlp::{checkpoint, Activation, Arch, BestWeights, DeviceChoice, LossForm, LossSummary, LossWeights, StepBudget, TchUndo, Trainer, TrainerConfig};
use lumos_stats::map_file::MlpUndoMap;
use lumos_stats::map_file::Undo;
use lumos_wire::Role;
use serde::Serialize;

use crate::actions::{random_sequences, ActionPlan};
use crate::calibrate::{Accounting, CalibrateConfig, CalibrateError, Progress};
use crate::project::Project;
use crate::sampler::{default_chunk_worlds, AddOutcome, ChunkMeta, ChunkSink, ChunkSpec, SamplingPlan, Session, SinkError};
use crate::task::{NonlinearTruth, TaskSpec};

/// Settings of a LUMOS calibration (validated by [`MlpCalibrateConfig::validate`]).
#[derive(Debug, Clone)]
pub struct MlpCalibrateConfig {
    /// Task, sampling plan, simulators, output path (`affine` and `ridge` are unused).
    pub base: CalibrateConfig,
    /// Hidden layer widths; `None` = the paper's per task (128 PolarHalfCheetah, 256
    /// PolarAnt, 16 PixelCartPole, else 128).
    pub hidden: Option<Vec<usize>>,
    /// Hidden activation.
    pub activation: Activation,
    /// Epochs in all (paper: 10,000).
    pub epochs: u64,
    /// Epochs at least after the last batch arrived.
    pub final_epochs: u64,
    /// Adam learning rate (paper: 1e-3).
    pub lr: f64,
    /// Adam weight decay (paper: 1e-4).
    pub weight_decay: f64,
    /// Sequences per gradient step, 0 = all (full batch).
    pub batch_sequences: usize,
    /// Memory cap of the target-observation buffer, bytes.
    pub buffer_bytes: u64,
    /// Where training runs.
    pub device: DeviceChoice,
    /// libtorch intra-op threads for CPU training (1 leaves the other cores to the
    /// simulators; on a loaded 2-core machine 2 threads ran 2-12x slower than 1).
    pub train_threads: usize,
    /// libtorch threads of the calling thread once sampling is over: the head network
    /// trains alone then, and the map's assembly (extrapolation slopes, final loss) runs
    /// there too, so with `train_parallel` P a value of `train_threads` x P uses the cores
    /// the pool uses. The thread count may change the map's last digits.
    pub head_threads: usize,
    /// Networks trained at a time after sampling (the ensemble's further members, and
    /// `auto`'s candidates), each on its own thread with `train_threads` libtorch threads.
    /// The maps and reports are bit-identical for every value: each network is a
    /// deterministic function of its data and configuration.
    pub train_parallel: usize,
    /// Checkpoint file, written atomically every `checkpoint_every` epochs and at the end.
    pub checkpoint: Option<PathBuf>,
    /// Epochs between checkpoints.
    pub checkpoint_every: u64,
    /// Longest time between checkpoints while work completes.
    pub checkpoint_interval: Duration,
    /// Resume from this checkpoint: its committed chunks are not sampled again and
    /// training continues from its exact state; only `epochs`, `final_epochs` and (when
    /// set) `fast_loss` are taken from this configuration, everything else from the
    /// checkpoint.
    pub resume: Option<PathBuf>,
    /// Longest stretch of gradient steps while the sampler waits for a batch; zero =
    /// no steps until sampling is done (a run then depends on its seed only).
    pub idle_budget: Duration,
    /// Held-out target rollouts for verification against the ground truth (0 = none).
    pub verify_rollouts: u64,
    /// Standardise inputs (target observations).
    pub input_norm: bool,
    /// Scale outputs by the source observations' statistics.
    pub output_norm: bool,
    /// Network architecture.
    pub arch: Arch,
    /// Loss form.
    pub loss: LossForm,
    /// Fraction of the sequences held out for model selection (0 = none).
    pub holdout: f64,
    /// Stop after this many epochs without a better held-out loss (0 = never).
    pub patience: u64,
    /// Export a linear tail beyond the training data's box.
    pub extrapolate: bool,
    /// With `resume`: keep the checkpoint's data but train a fresh network under these
    /// settings (the checkpoint's own weights and schedule are discarded).
    pub retrain: bool,
    /// Networks trained on the same data from different initial weights and minibatch
    /// orders (member 0 is the checkpointed one); the map is their mean, merged into one
    /// wider network (`MlpUndoMap::ensemble`).
    pub ensemble: usize,
    /// Which target components the residual network's non-linear branch reads.
    pub branch_inputs: BranchInputs,
    /// Subtract each sequence's sampling variance of its mean lifted observation from
    /// the loss (`TrainerConfig::debias`).
    pub debias: bool,
    /// Average the kept rollouts before the network's affine parts
    /// (`TrainerConfig::fast_loss`).
    pub fast_loss: bool,
    /// How the per-step loss weighs its equations (`TrainerConfig::loss_weights`).
    pub loss_weights: LossWeights,
    /// Which source components the residual network's non-linear branch writes
    /// (`TrainerConfig::branch_outputs`); `Auto` ranks them by
    /// [`Trainer::output_nonlinearity_scores`] and runs after the inputs are chosen.
    pub branch_outputs: BranchInputs,
    /// `auto` choices: a larger set replaces the incumbent only if it lowers the held-out
    /// loss by more than this many standard errors of the paired per-sequence difference
    /// (0 = any decrease, the rule before this existed).
    pub branch_margin: f64,
}

/// How the loss weighed its equations, in a report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LossWeightsReport {
    /// `uniform` or `noise`.
    pub mode: String,
    /// The smallest and largest weight (`noise` only).
    pub range: Option<(f64, f64)>,
}

/// The inputs (`--branch-inputs`) or outputs (`--branch-outputs`) of the residual
/// architecture's non-linear branch; the skip always reads and writes every component.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BranchInputs {
    /// Every component (the residual network as before).
    All,
    /// Chosen from the data: a network on all inputs ranks the components by
    /// [`Trainer::nonlinearity_scores`] (outputs: [`Trainer::output_nonlinearity_scores`]);
    /// networks whose branch reads (writes) the top 1, 2, ... are trained on the same
    /// data, and the set with the lowest held-out loss is kept (all components if none
    /// beats it; with `branch_margin` > 0 a set must beat the incumbent by that many
    /// paired standard errors). Stops after two sets in a row that do not improve, and
    /// tries at most [`AUTO_BRANCH_MAX`] components.
    Auto,
    /// These components (0-based, distinct).
    List(Vec<usize>),
}

impl BranchInputs {
    /// A given list, sorted (`None` for `All` and `Auto`: the trainer starts with every
    /// component either way).
    fn listed(&self) -> Option<Vec<usize>> {
        match self {
            BranchInputs::List(l) => {
                let mut l = l.clone();
                l.sort_unstable();
                Some(l)
            }
            _ => None,
        }
    }
}

/// The most components `--branch-inputs auto` tries for the branch.
pub const AUTO_BRANCH_MAX: usize = 16;

/// How a branch set was chosen (shared by the inputs' and the outputs' records).
#[derive(Debug, Clone, Serialize)]
pub struct BranchSearch {
    /// `all`, `auto` or `list`.
    pub mode: String,
    /// Auto: the all-input network's non-linearity score per component.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scores: Option<Vec<f64>>,
    /// Auto: the candidates tried, as (components, best held-out loss); the first is
    /// all of them (for the outputs: the network the inputs' choice kept).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub candidates: Vec<(Option<Vec<usize>>, f64)>,
    /// Auto: per candidate after the first, its paired held-out loss difference to the
    /// incumbent of its turn and that difference's standard error.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub paired: Vec<(f64, f64)>,
}

impl BranchSearch {
    /// A set given on the command line (`all` or a list): nothing was searched.
    fn given(choice: &BranchInputs) -> Self {
        let mode = if *choice == BranchInputs::All { "all" } else { "list" };
        BranchSearch { mode: mode.into(), scores: None, candidates: Vec::new(), paired: Vec::new() }
    }
}

/// How the branch inputs were chosen, for the report.
#[derive(Debug, Clone, Serialize)]
pub struct BranchSelection {
    /// The components the exported map's branch reads (`None` = all).
    pub inputs: Option<Vec<usize>>,
    /// How they were chosen.
    #[serde(flatten)]
    pub search: BranchSearch,
}

/// How the branch outputs were chosen, for the report.
#[derive(Debug, Clone, Serialize)]
pub struct OutputSelection {
    /// The source components the exported map's branch writes (`None` = all).
    pub outputs: Option<Vec<usize>>,
    /// How they were chosen.
    #[serde(flatten)]
    pub search: BranchSearch,
}

impl MlpCalibrateConfig {
    /// Checks ranges before anything starts.
    pub fn validate(&self) -> Result<(), CalibrateError> {
        self.base.validate()?;
        let bad = |m: String| Err(CalibrateError::Config(m));
        if self.epochs == 0 {
            return bad("--epochs must be at least 1".into());
        }
        if self.checkpoint_every == 0 {
            return bad("--checkpoint-every must be at least 1".into());
        }
        for (flag, n) in [("--train-threads", self.train_threads), ("--head-threads", self.head_threads)] {
            if !(1..=1024).contains(&n) {
                return bad(format!("{flag} must be in 1..=1024, got {n}"));
            }
        }
        if !(1..=64).contains(&self.train_parallel) {
            return bad(format!("--train-parallel must be in 1..=64, got {}", self.train_parallel));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!("--lr must be a finite number > 0, got {}", self.lr));
        }
        if !(self.weight_decay >= 0.0 && self.weight_decay.is_finite()) {
            return bad(format!("--weight-decay must be a finite number >= 0, got {}", self.weight_decay));
        }
        if self.buffer_bytes == 0 {
            return bad("--buffer-mb must be positive".into());
        }
        if let Some(h) = &self.hidden {
            if h.is_empty() || h.iter().any(|w| *w == 0 || *w > 65_536) {
                return bad(format!("--hidden must list widths in 1..=65536, got {h:?}"));
            }
        }
        if let Some(r) = &self.resume {
            if !r.is_file() {
                return bad(format!("--resume {}: no such file", r.display()));
            }
        }
        if self.retrain && self.resume.is_none() {
            return bad("--retrain needs --resume CHECKPOINT (the data to retrain on)".into());
        }
        if !(0.0..0.9).contains(&self.holdout) {
            return bad(format!("--holdout must be in [0, 0.9), got {}", self.holdout));
        }
        if !(1..=64).contains(&self.ensemble) {
            return bad(format!("--ensemble must be in 1..=64, got {}", self.ensemble));
        }
        if self.branch_inputs != BranchInputs::All && self.arch != Arch::Residual {
            return bad("--branch-inputs needs --mlp-arch residual (the plain network has no skip to carry the other components)".into());
        }
        if self.branch_inputs == BranchInputs::Auto && self.holdout <= 0.0 {
            return bad("--branch-inputs auto needs held-out sequences (--holdout > 0) to compare the candidate sets".into());
        }
        if self.branch_outputs != BranchInputs::All && self.arch != Arch::Residual {
            return bad("--branch-outputs needs --mlp-arch residual (the plain network has no skip to carry the other components)".into());
        }
        if !(self.branch_margin >= 0.0 && self.branch_margin.is_finite()) {
            return bad(format!("--branch-margin must be a finite number >= 0, got {}", self.branch_margin));
        }
        if self.branch_outputs == BranchInputs::Auto && self.holdout <= 0.0 {
            return bad("--branch-outputs auto needs held-out sequences (--holdout > 0) to compare the candidate sets".into());
        }
        if self.loss_weights == LossWeights::Noise {
            if self.loss != LossForm::PerStep {
                return bad("--loss-weights noise needs --mlp-loss per-step (a cumulative sum mixes the noise of every earlier step)".into());
            }
            if self.base.source_rollouts < 2 {
                return bad(format!("--loss-weights noise needs --source-rollouts >= 2 to estimate each step's noise, got {}", self.base.source_rollouts));
            }
        }
        Ok(())
    }
}

/// The paper's hidden width for a task (Appendix D).
pub fn paper_hidden(task: &str) -> usize {
    match task {
        "polar-ant" => 256,
        "pixelcartpole" => 16,
        _ => 128,
    }
}

/// Lifted-observation error of `U_theta` against the ground truth on held-out target
/// observations (verification only).
#[derive(Debug, Clone, Serialize)]
pub struct Verification {
    /// Held-out target observations compared.
    pub samples: u64,
    /// RMS over observations and components of `U_theta(x) - U*(x)`.
    pub rms: f64,
    /// Largest absolute component error.
    pub max_abs: f64,
    /// `rms / RMS(U*(x) - mean U*(x))`: 0 is perfect, 1 is no better than a constant.
    pub relative_rms: f64,
    /// Per source component, the RMS error.
    pub rms_per_component: Vec<f64>,
    /// What the truth is (`linear` or `polar`).
    pub truth: String,
}

/// CPU thread counts of a run (`--train-threads`, `--head-threads`, `--train-parallel`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrainThreads {
    /// libtorch threads while sampling and for each network trained after it in the pool.
    pub train: usize,
    /// libtorch threads of the calling thread after sampling (the head network's training
    /// and the map's assembly).
    pub head: usize,
    /// Networks trained at a time after sampling.
    pub parallel: usize,
}

/// Everything a LUMOS calibration reports (table, or JSON with `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct MlpCalibrationReport {
    /// Task label.
    pub task: String,
    /// Source task.
    pub source: String,
    /// Always `mlp`.
    pub method: String,
    /// Target dimension.
    pub d_t: usize,
    /// Source dimension.
    pub d_s: usize,
    /// Observations per rollout.
    pub horizon: usize,
    /// Action sequences.
    pub sequences: usize,
    /// `random`, `extreme`, `mixed`, `source` or `design`.
    pub actions: String,
    /// The design search of `--actions design` (its source rollouts are counted there,
    /// not in `source_samples`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub design: Option<crate::design::DesignReport>,
    /// The action-plan file the sequences came from: `--actions-from`, or on a resume of a
    /// plan that is not seeded the checkpoint's `<checkpoint>.actions.json.gz`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub actions_file: Option<crate::actions_file::ActionsFileInfo>,
    /// Target rollouts planned per sequence.
    pub rollouts: u64,
    /// Source rollouts planned per sequence.
    pub source_rollouts: u64,
    /// Target observations ingested by the trainer (the budget spent for the map).
    pub target_samples: u64,
    /// Target rollouts ingested.
    pub target_rollouts: u64,
    /// Target rollouts kept in the buffer (used by the loss).
    pub target_rollouts_kept: u64,
    /// Target rollouts ingested but not kept because of the memory cap.
    pub target_rollouts_dropped_by_cap: u64,
    /// Target rollouts of chunks quarantined for a non-finite batch.
    pub target_rollouts_quarantined: u64,
    /// Target observations of quarantined chunks that were finite (accepted by the
    /// sampler, unusable without the rest of their rollouts).
    pub target_samples_quarantined_finite: u64,
    /// Source observations ingested.
    pub source_samples: u64,
    /// Rollouts per sequence the buffer holds.
    pub buffer_quota: usize,
    /// Bytes of the observation buffer.
    pub buffer_bytes: u64,
    /// Hidden widths.
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: String,
    /// Adam learning rate.
    pub lr: f64,
    /// Adam weight decay.
    pub weight_decay: f64,
    /// Sequences per step (0 = all).
    pub batch_sequences: usize,
    /// Training device.
    pub device: String,
    /// Epochs trained.
    pub epochs: f64,
    /// Gradient steps.
    pub steps: u64,
    /// Epochs trained while batches still arrived.
    pub epochs_during_sampling: f64,
    /// Gradient steps taken while batches still arrived.
    pub steps_during_sampling: u64,
    /// The loss curve in brief (per-step minibatch losses).
    pub loss: LossSummary,
    /// The configured loss over the training sequences at the exported weights.
    pub final_loss: f64,
    /// The paper's eq. 9 objective over the training sequences at the exported weights
    /// (comparable across loss forms).
    pub final_loss_eq9: f64,
    /// Network architecture (`plain` or `residual`).
    pub arch: String,
    /// Loss form (`cumulative` = eq. 9, or `per-step`).
    pub loss_form: String,
    /// Sequences held out of the gradient for model selection.
    pub holdout_sequences: usize,
    /// Where the lowest held-out loss was seen: the exported weights (`None` without
    /// held-out sequences: the last weights are exported).
    pub best: Option<BestWeights>,
    /// The held-out loss at the last weights.
    pub holdout_loss_last: Option<f64>,
    /// The held-out loss at every evaluation, `(epochs, loss)`.
    pub holdout_curve: Vec<(f64, f64)>,
    /// Training stopped because the held-out loss stopped improving (`--patience`).
    pub stopped_early: bool,
    /// The residual architecture's closed-form start: equations, condition number, rank.
    pub residual_init: Option<serde_json::Value>,
    /// Whether the map carries a linear tail beyond the training data's box.
    pub extrapolation: bool,
    /// Held-out verification observations outside that box (a component beyond it),
    /// as a fraction.
    pub verification_outside_box: Option<f64>,
    /// This run retrained a fresh network on a checkpoint's data (`--retrain`).
    pub retrained: bool,
    /// Networks averaged into the map (1 = a single network).
    pub ensemble: usize,
    /// Per member: where its lowest held-out loss was seen (its exported weights).
    pub member_best: Vec<Option<BestWeights>>,
    /// Which target components the non-linear branch reads, and how that was chosen.
    pub branch_inputs: BranchSelection,
    /// Whether the loss was debiased (`--debias`).
    pub debias: bool,
    /// Whether the loss averaged the kept rollouts before the affine parts (`--fast-loss`).
    #[serde(default)]
    pub fast_loss: bool,
    /// How the per-step loss weighed its equations (`--loss-weights`).
    pub loss_weights: LossWeightsReport,
    /// Which source components the non-linear branch writes, and how that was chosen.
    pub branch_outputs: OutputSelection,
    /// The configured loss of the exported map over the held-out sequences (`None`
    /// without held-out sequences).
    pub holdout_loss: Option<f64>,
    /// Kept target rollouts pushed through forward and backward passes per second of
    /// training compute (`kept rollouts x epochs / train_compute_s`).
    pub train_rollouts_per_s: f64,
    /// Epochs per second of training compute.
    pub epochs_per_s: f64,
    /// Target rollouts ingested per second of sampling.
    pub ingest_rollouts_per_s: f64,
    /// Seconds in gradient steps (during and after sampling).
    pub train_compute_s: f64,
    /// Seconds sampling (this process; a resumed run counts only its own).
    pub sampling_s: f64,
    /// Seconds from the end of sampling to the end of training.
    pub training_after_sampling_s: f64,
    /// libtorch threads on the CPU (`None` on CUDA): the thread count may change a map's
    /// last digits, so it is part of how a map was made.
    pub threads: Option<TrainThreads>,
    /// Verification against the ground truth (held-out rollouts), where the task has one.
    pub verification: Option<Verification>,
    /// Held-out target samples drawn for verification only (not used by training).
    pub verification_target_samples: u64,
    /// Simulators that died (their chunks were re-issued).
    pub dead_simulators: Vec<String>,
    /// Target accounting of this process's sampling.
    pub target: Accounting,
    /// Source accounting of this process's sampling.
    pub source_accounting: Accounting,
    /// Whether this run resumed a checkpoint.
    pub resumed_from: Option<String>,
    /// Checkpoint written.
    pub checkpoint: Option<String>,
    /// Checkpoints written by this process.
    pub checkpoints_written: u64,
    /// Networks trained after sampling (`auto`'s candidates, ensemble members) that were
    /// restored from the checkpoint's network files (`<checkpoint>.nets/`) instead of
    /// trained again, by file name.
    pub restored_networks: Vec<String>,
    /// Network files found but not used (other data or settings, damaged), one line each;
    /// those networks were trained again.
    pub refused_network_files: Vec<String>,
    /// Simulator processes.
    pub sims: usize,
    /// Run seed.
    pub seed: u64,
    /// Where the map was written.
    pub out: String,
}

/// A chunk's observations while its batches arrive, step-major `[horizon][worlds][dim]`.
pub struct MlpPartial {
    data: Vec<f32>,
    quarantined: bool,
    finite_samples: u64,
}

/// When and where checkpoints are written: every `every` epochs or `interval`, whichever
/// comes first.
#[derive(Debug, Clone)]
pub struct Checkpointing {
    /// The file.
    pub path: PathBuf,
    /// Epochs between checkpoints.
    pub every: u64,
    /// Longest time between checkpoints.
    pub interval: Duration,
    last_epoch: f64,
    last_time: Instant,
    /// Checkpoints written.
    pub written: u64,
}

impl Checkpointing {
    /// A schedule starting now, at `epochs`.
    pub fn new(path: PathBuf, every: u64, interval: Duration, epochs: f64) -> Self {
        Self { path, every, interval, last_epoch: epochs, last_time: Instant::now(), written: 0 }
    }

    /// Writes a checkpoint if one is due (or `force`).
    pub fn maybe_save(&mut self, t: &Trainer, force: bool) -> Result<(), lumos_mlp::MlpError> {
        let due = t.state().epochs - self.last_epoch >= self.every as f64 || self.last_time.elapsed() >= self.interval;
        if force || due {
            checkpoint::save(t, &self.path)?;
            self.last_epoch = t.state().epochs;
            self.last_time = Instant::now();
            self.written += 1;
        }
        Ok(())
    }
}

/// The [`ChunkSink`] of a LUMOS calibration: see the module docs.
pub struct MlpSink<'a> {
    trainer: &'a mut Trainer,
    idle_budget: Duration,
    checkpoint: Option<Checkpointing>,
    quarantined_rollouts: u64,
    quarantined_finite: u64,
}

impl<'a> MlpSink<'a> {
    /// A sink feeding `trainer`, stepping at most `idle_budget` per idle call, and
    /// checkpointing to `checkpoint` every `every` epochs.
    pub fn new(trainer: &'a mut Trainer, idle_budget: Duration, checkpoint: Option<Checkpointing>) -> Self {
        Self { trainer, idle_budget, checkpoint, quarantined_rollouts: 0, quarantined_finite: 0 }
    }

    fn maybe_checkpoint(&mut self) -> Result<(), SinkError> {
        if let Some(c) = &mut self.checkpoint {
            c.maybe_save(self.trainer, false).map_err(|e| SinkError(e.to_string()))?;
        }
        Ok(())
    }
}

impl ChunkSink for MlpSink<'_> {
    type Partial = MlpPartial;

    fn begin(&mut self, meta: &ChunkMeta) -> MlpPartial {
        MlpPartial { data: vec![0.0; meta.horizon * meta.worlds * meta.dim], quarantined: false, finite_samples: 0 }
    }

    fn add(&mut self, part: &mut MlpPartial, meta: &ChunkMeta, step_begin: usize, num_steps: usize, obs: &[f32]) -> Result<AddOutcome, SinkError> {
        let per_step = meta.worlds * meta.dim;
        if obs.len() != num_steps * per_step || step_begin + num_steps > meta.horizon {
            return Err(SinkError(format!(
                "{:?} batch of job {} steps {step_begin}..{}: wrong observation size, {} values, expected {num_steps} steps x {} worlds x dim {} = {}",
                meta.role,
                meta.job,
                step_begin + num_steps,
                obs.len(),
                meta.worlds,
                meta.dim,
                num_steps * per_step
            )));
        }
        if obs.iter().any(|x| !x.is_finite()) {
            // The rollouts of this chunk now miss these steps: none of them can enter the
            // per-rollout buffer, so the whole chunk is quarantined at commit.
            part.quarantined = true;
            return Ok(AddOutcome::NonFinite);
        }
        part.data[step_begin * per_step..(step_begin + num_steps) * per_step].copy_from_slice(obs);
        part.finite_samples += (num_steps * meta.worlds) as u64;
        Ok(AddOutcome::Accepted)
    }

    fn commit(&mut self, part: MlpPartial, meta: &ChunkMeta) -> Result<(), SinkError> {
        if part.quarantined {
            if meta.role == Role::Target {
                self.quarantined_rollouts += meta.worlds as u64;
                self.quarantined_finite += part.finite_samples;
            }
            return Ok(());
        }
        let r = match meta.role {
            Role::Target => self.trainer.add_target_chunk(meta.job, meta.rollout_begin, meta.worlds, &part.data).map(|_| ()),
            Role::Source => self.trainer.add_source_chunk(meta.job, meta.rollout_begin, meta.worlds, &part.data),
        };
        r.map_err(|e| SinkError(e.to_string()))?;
        // Committed chunks are what a resume skips: checkpoint them on the same schedule.
        self.maybe_checkpoint()
    }

    fn idle(&mut self) -> Result<(), SinkError> {
        if self.idle_budget.is_zero() {
            return Ok(()); // --idle-ms 0: train only after sampling
        }
        self.trainer.step_some(StepBudget::time(self.idle_budget)).map_err(|e| SinkError(e.to_string()))?;
        self.maybe_checkpoint()
    }
}

/// Keeps the target observations of held-out verification chunks.
struct VerifySink {
    obs: Vec<f32>,
    dim: usize,
}

impl ChunkSink for VerifySink {
    type Partial = (Vec<f32>, bool);
    fn begin(&mut self, meta: &ChunkMeta) -> Self::Partial {
        (vec![0.0; meta.horizon * meta.worlds * meta.dim], false)
    }
    fn add(&mut self, part: &mut Self::Partial, meta: &ChunkMeta, step_begin: usize, num_steps: usize, obs: &[f32]) -> Result<AddOutcome, SinkError> {
        let per_step = meta.worlds * meta.dim;
        if obs.len() != num_steps * per_step {
            return Err(SinkError(format!("verification batch: {} values, expected {}", obs.len(), num_steps * per_step)));
        }
        if obs.iter().any(|x| !x.is_finite()) {
            part.1 = true;
            return Ok(AddOutcome::NonFinite);
        }
        part.0[step_begin * per_step..(step_begin + num_steps) * per_step].copy_from_slice(obs);
        Ok(AddOutcome::Accepted)
    }
    fn commit(&mut self, part: Self::Partial, meta: &ChunkMeta) -> Result<(), SinkError> {
        if !part.1 && meta.dim == self.dim {
            self.obs.extend_from_slice(&part.0);
        }
        Ok(())
    }
}

fn covered(ranges: &[(u64, u64)], begin: u64, end: u64) -> bool {
    ranges.iter().any(|&(b, e)| b <= begin && end <= e) || {
        // Several adjacent ranges may cover one chunk.
        let mut at = begin;
        for &(b, e) in ranges {
            if b <= at && at < e {
                at = e;
            }
        }
        at >= end
    }
}

/// The ground truth as a function, where the task has one with a closed form.
fn truth_fn(spec: &TaskSpec) -> Option<(String, Box<dyn Fn(&[f64]) -> Vec<f64>>)> {
    if let Some(gt) = &spec.ground_truth_undo {
        let (a, b, rows, cols) = (gt.dense_a(), gt.bias.clone(), gt.rows, gt.cols);
        return Some((
            "linear".into(),
            Box::new(move |x: &[f64]| (0..rows).map(|i| (0..cols).map(|j| a[i * cols + j] * x[j]).sum::<f64>() + b[i]).collect()),
        ));
    }
    match &spec.ground_truth {
        Some(t @ NonlinearTruth::Polar { .. }) => {
            let t = t.clone();
            Some(("polar".into(), Box::new(move |x: &[f64]| t.true_undo(x).unwrap_or_default())))
        }
        _ => None,
    }
}

fn verify(undo: &TchUndo, obs: &[f32], d_t: usize, d_s: usize, truth: &(String, Box<dyn Fn(&[f64]) -> Vec<f64>>)) -> Result<Verification, CalibrateError> {
    let y = undo.lift_batch(obs).map_err(|e| CalibrateError::Fit(e.to_string()))?;
    let n = obs.len() / d_t;
    let mut truths: Vec<Vec<f64>> = Vec::with_capacity(n);
    for x in obs.chunks(d_t) {
        let x64: Vec<f64> = x.iter().map(|&v| f64::from(v)).collect();
        truths.push((truth.1)(&x64));
    }
    let mut mean = vec![0.0; d_s];
    for t in &truths {
        for c in 0..d_s {
            mean[c] += t[c] / n as f64;
        }
    }
    let (mut se, mut sv, mut max) = (0.0f64, 0.0f64, 0.0f64);
    let mut per = vec![0.0f64; d_s];
    for (i, t) in truths.iter().enumerate() {
        for c in 0..d_s {
            let e = f64::from(y[i * d_s + c]) - t[c];
            se += e * e;
            per[c] += e * e;
            sv += (t[c] - mean[c]).powi(2);
            max = max.max(e.abs());
        }
    }
    let cells = (n * d_s).max(1) as f64;
    Ok(Verification {
        samples: n as u64,
        rms: (se / cells).sqrt(),
        max_abs: max,
        relative_rms: if sv > 0.0 { (se / sv).sqrt() } else { f64::NAN },
        rms_per_component: per.iter().map(|p| (p / n.max(1) as f64).sqrt()).collect(),
        truth: truth.0.clone(),
    })
}

/// The trainer's settings from a calibration's.
fn trainer_config(cfg: &MlpCalibrateConfig, d_t: usize, d_s: usize, horizon: usize, task: &str) -> TrainerConfig {
    let base = &cfg.base;
    let mut tc = TrainerConfig::paper(d_t, d_s, horizon, base.sequences, base.rollouts, paper_hidden(task));
    if let Some(h) = &cfg.hidden {
        tc.hidden = h.clone();
    }
    tc.activation = cfg.activation;
    tc.lr = cfg.lr;
    tc.weight_decay = cfg.weight_decay;
    tc.epochs = cfg.epochs;
    tc.final_epochs = cfg.final_epochs;
    tc.batch_sequences = cfg.batch_sequences;
    tc.buffer_bytes = cfg.buffer_bytes;
    tc.seed = base.seed;
    tc.input_norm = cfg.input_norm;
    tc.output_norm = cfg.output_norm;
    tc.arch = cfg.arch;
    tc.loss = cfg.loss;
    tc.holdout_fraction = cfg.holdout;
    tc.patience = cfg.patience;
    tc.extrapolate = cfg.extrapolate;
    tc.debias = cfg.debias;
    tc.fast_loss = cfg.fast_loss;
    tc.loss_weights = cfg.loss_weights;
    tc.branch_outputs = cfg.branch_outputs.listed();
    tc.branch_inputs = cfg.branch_inputs.listed();
    tc
}

/// `--branch-inputs auto` on a trained all-input network (see [`BranchInputs::Auto`]):
/// the best candidate's trained network (`None` when all inputs stay best) and the record.
fn select_branch_inputs(trainer: &Trainer, margin: f64, pool: Pool<'_>, progress: &dyn Progress) -> Result<(Option<Trainer>, BranchSelection), CalibrateError> {
    let fit_err = |e: lumos_mlp::MlpError| CalibrateError::Fit(e.to_string());
    let scores = trainer.nonlinearity_scores().map_err(fit_err)?;
    let all_loss = trainer.state().best.as_ref().map(|b| b.loss).ok_or_else(|| CalibrateError::Fit("--branch-inputs auto: no held-out loss was recorded for the all-input network".into()))?;
    let (best, candidates, paired) = select_prefix(trainer, trainer, &scores, all_loss, "inputs", |tc, keep| tc.branch_inputs = Some(keep), margin, pool, progress)?;
    let inputs = best.as_ref().map(|(k, _)| k.clone());
    Ok((best.map(|(_, t)| t), BranchSelection { inputs, search: BranchSearch { mode: "auto".into(), scores: Some(scores), candidates, paired } }))
}

/// `--branch-outputs auto`, after the inputs' choice: `head` is the network that choice
/// kept (trained on `trainer`'s data), the scores come from the all-input `trainer`.
fn select_branch_outputs(trainer: &Trainer, head: &Trainer, margin: f64, pool: Pool<'_>, progress: &dyn Progress) -> Result<(Option<Trainer>, OutputSelection), CalibrateError> {
    let fit_err = |e: lumos_mlp::MlpError| CalibrateError::Fit(e.to_string());
    let scores = trainer.output_nonlinearity_scores().map_err(fit_err)?;
    let head_loss = head.state().best.as_ref().map(|b| b.loss).ok_or_else(|| CalibrateError::Fit("--branch-outputs auto: no held-out loss was recorded for the all-output network".into()))?;
    let (best, candidates, paired) = select_prefix(trainer, head, &scores, head_loss, "outputs", |tc, keep| tc.branch_outputs = Some(keep), margin, pool, progress)?;
    let outputs = best.as_ref().map(|(k, _)| k.clone());
    Ok((best.map(|(_, t)| t), OutputSelection { outputs, search: BranchSearch { mode: "auto".into(), scores: Some(scores), candidates, paired } }))
}

/// The prefix search of [`BranchInputs::Auto`]: networks under `base`'s settings with
/// `set(cfg, top-k components by score)` for k = 1, 2, ... on `trainer`'s data, against
/// `base` as it is (held-out loss `start_loss`). A candidate replaces the incumbent when
/// its held-out loss is lower by more than `margin` standard errors of the paired
/// per-sequence difference (a one-standard-error rule: nested sets whose losses differ by
/// sampling noise alone keep the smaller set); `margin` 0 keeps any decrease. Returns the
/// last incumbent if a candidate, every candidate's loss (the first being `base`'s) and
/// the paired differences.
#[allow(clippy::type_complexity, clippy::too_many_arguments)]
fn select_prefix(
    trainer: &Trainer,
    base: &Trainer,
    scores: &[f64],
    start_loss: f64,
    what: &str,
    set: impl Fn(&mut TrainerConfig, Vec<usize>),
    margin: f64,
    pool: Pool<'_>,
    progress: &dyn Progress,
) -> Result<(Option<(Vec<usize>, Trainer)>, Vec<(Option<Vec<usize>>, f64)>, Vec<(f64, f64)>), CalibrateError> {
    let fit_err = |e: lumos_mlp::MlpError| CalibrateError::Fit(e.to_string());
    let mut incumbent = base.holdout_losses().map_err(fit_err)?;
    let mut paired = Vec::new();
    let d = scores.len();
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    let mut candidates = vec![(None, start_loss)];
    let (mut best_loss, mut best): (f64, Option<(Vec<usize>, Trainer)>) = (start_loss, None);
    let mut worse = 0;
    let ks: Vec<usize> = (1..d.min(AUTO_BRANCH_MAX + 1)).collect();
    // Candidates are trained `pool.parallel` at a time, then judged one by one in order,
    // exactly as if trained one at a time: a batch's candidates after the search stops
    // are dropped unreported (the cost of training ahead).
    for batch in ks.chunks(pool.parallel.max(1)) {
        let mut keeps = Vec::with_capacity(batch.len());
        let mut forks = Vec::with_capacity(batch.len());
        for &k in batch {
            let mut keep = order[..k].to_vec();
            keep.sort_unstable();
            let mut tc = base.config().clone();
            set(&mut tc, keep.clone());
            let mut t = trainer.fork(tc).map_err(fit_err)?;
            t.finish_ingest();
            keeps.push(keep);
            forks.push(t);
        }
        let trained = pool.train(forks, &|i| format!("branch {what}, candidate {} {:?}", batch[i], keeps[i]), &|i| format!("{what}-{}", batch[i]), progress)?;
        for (keep, t) in keeps.into_iter().zip(trained) {
            if worse >= 2 {
                break;
            }
            let loss = t.state().best.as_ref().map_or(f64::INFINITY, |b| b.loss);
            candidates.push((Some(keep.clone()), loss));
            let losses = t.holdout_losses().map_err(fit_err)?;
            let (mean, se) = paired_difference(&losses, &incumbent);
            paired.push((mean, se));
            // margin 0: the plain comparison of the recorded losses, as before the margin.
            let better = if margin > 0.0 { mean < -margin * se } else { loss < best_loss };
            if better {
                incumbent = losses;
                (best_loss, best, worse) = (loss, Some((keep, t)), 0);
            } else {
                worse += 1;
            }
        }
        if worse >= 2 {
            break;
        }
    }
    Ok((best, candidates, paired))
}

/// How networks are trained after sampling: `parallel` at a time, each on its own thread.
#[derive(Clone, Copy)]
struct Pool<'a> {
    parallel: usize,
    /// libtorch threads per network on the CPU (`None` on CUDA).
    threads: Option<usize>,
    /// Steps between the training callbacks (progress, checkpoints).
    every_steps: u64,
    /// Where trained networks are kept (with `--checkpoint`).
    stash: Option<&'a Stash>,
}

/// The network files of a checkpoint, `<checkpoint>.nets/<name>.net`: every network the
/// search and the ensemble train after sampling is written there once trained, so a run
/// stopped during that phase and resumed restores what was done instead of training it
/// again (on this project's CPU machine one PolarAnt candidate is ~10 minutes). A file is
/// used only for a network of the same configuration on data of the same fingerprint;
/// since each network is a deterministic function of both, a restored one is bit for bit
/// the one training would give.
struct Stash {
    dir: PathBuf,
    data: u64,
    /// Written by [`restore`](Self::restore), which runs on the calling thread only.
    restored: std::cell::RefCell<Vec<String>>,
    refused: std::cell::RefCell<Vec<String>>,
}

impl Stash {
    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.net"))
    }

    /// Restores `t` from its file if there is a usable one (then `true`).
    fn restore(&self, t: &mut Trainer, name: &str, progress: &dyn Progress) -> bool {
        let path = self.path(name);
        if !path.exists() {
            return false;
        }
        match checkpoint::load_network(t, self.data, &path) {
            Ok(()) if t.is_done() => {
                progress.phase(&format!("{name}: restored from {}", path.display()));
                self.restored.borrow_mut().push(format!("{name}.net"));
                true
            }
            Ok(()) => {
                // Not a finished network (this code writes none): training goes on from
                // it, and a restored trainer continues exactly.
                false
            }
            Err(e) => {
                let line = format!("{e}; trained again");
                progress.phase(&line);
                self.refused.borrow_mut().push(line);
                false
            }
        }
    }
}

impl Pool<'_> {
    /// Trains `trainers` to the end of their schedules and returns them in order. One at a
    /// time (`parallel` 1), progress is reported as they train; in parallel, once per batch,
    /// since the progress sink is not shared across threads. Each network is its own state
    /// and its ops run on its own thread, so the weights are those of training them one
    /// after the other.
    fn train(&self, trainers: Vec<Trainer>, label: &dyn Fn(usize) -> String, name: &dyn Fn(usize) -> String, progress: &dyn Progress) -> Result<Vec<Trainer>, CalibrateError> {
        let fit_err = |e: lumos_mlp::MlpError| CalibrateError::Fit(e.to_string());
        // Networks restored from their files are done; the rest train below and are
        // written as each finishes.
        let mut trainers: Vec<(Trainer, bool)> = trainers.into_iter().enumerate().map(|(i, mut t)| {
            let done = self.stash.is_some_and(|s| s.restore(&mut t, &name(i), progress));
            (t, done)
        }).collect();
        let files: Vec<Option<(PathBuf, u64)>> = (0..trainers.len()).map(|i| self.stash.map(|s| (s.path(&name(i)), s.data))).collect();
        let save = |t: &Trainer, i: usize| -> Result<(), lumos_mlp::MlpError> {
            match &files[i] {
                Some((path, data)) => checkpoint::save_network(t, *data, path),
                None => Ok(()),
            }
        };
        if self.parallel <= 1 {
            let mut out = Vec::with_capacity(trainers.len());
            for (i, (mut t, done)) in trainers.drain(..).enumerate() {
                if done {
                    out.push(t);
                    continue;
                }
                let mut last = Instant::now();
                t.train_to_end(self.every_steps, |t| {
                    if last.elapsed() > Duration::from_millis(500) {
                        last = Instant::now();
                        progress.phase(&format!("{}: {:.0}/{} epochs, loss {:.3e}", label(i), t.state().epochs, t.config().epochs, t.state().losses.last().copied().unwrap_or(f32::NAN)));
                    }
                    Ok(true)
                })
                .map_err(fit_err)?;
                save(&t, i).map_err(fit_err)?;
                out.push(t);
            }
            return Ok(out);
        }
        let mut out: Vec<Option<Trainer>> = Vec::with_capacity(trainers.len());
        let mut todo = Vec::new();
        for (i, (t, done)) in trainers.into_iter().enumerate() {
            if done {
                out.push(Some(t));
            } else {
                out.push(None);
                todo.push((i, t));
            }
        }
        let mut rest = todo.into_iter().peekable();
        while rest.peek().is_some() {
            let batch: Vec<(usize, Trainer)> = rest.by_ref().take(self.parallel).collect();
            progress.phase(&format!("training {} at a time: {}", batch.len(), batch.iter().map(|(i, _)| label(*i)).collect::<Vec<_>>().join(", ")));
            let (every, threads) = (self.every_steps, self.threads);
            let save = &save;
            let done: Vec<(usize, Result<Trainer, lumos_mlp::MlpError>)> = std::thread::scope(|scope| {
                let handles: Vec<_> = batch
                    .into_iter()
                    .map(|(i, mut t)| {
                        (i, scope.spawn(move || {
                            if let Some(n) = threads {
                                // libtorch's intra-op thread count is per OS thread.
                                lumos_mlp::tch::set_num_threads(n.max(1) as i32);
                            }
                            t.train_to_end(every, |_| Ok(true))?;
                            save(&t, i)?;
                            Ok(t)
                        }))
                    })
                    .collect();
                handles.into_iter().map(|(i, h)| (i, h.join().unwrap_or_else(|_| Err(lumos_mlp::MlpError::Config("a training thread panicked".into()))))).collect()
            });
            for (i, t) in done {
                out[i] = Some(t.map_err(fit_err)?);
            }
        }
        Ok(out.into_iter().map(|t| t.expect("every network trained or restored")).collect())
    }
}

/// Whether networks are trained after the head one (a search or further members).
fn needs_pool(cfg: &MlpCalibrateConfig) -> bool {
    matches!(cfg.branch_inputs, BranchInputs::Auto) || matches!(cfg.branch_outputs, BranchInputs::Auto) || cfg.ensemble > 1
}

/// Mean and standard error of `a[j] - b[j]`.
fn paired_difference(a: &[f64], b: &[f64]) -> (f64, f64) {
    let n = a.len().min(b.len());
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let mean = d.iter().sum::<f64>() / n as f64;
    let var = if n > 1 { d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64 } else { 0.0 };
    (mean, (var / n as f64).sqrt())
}

/// Runs a LUMOS calibration end to end and writes the MLP map to `cfg.base.out`.
pub fn calibrate_mlp(project: &Project, cfg: &MlpCalibrateConfig, progress: &dyn Progress) -> Result<MlpCalibrationReport, CalibrateError> {
    cfg.validate()?;
    let base = &cfg.base;
    let device = cfg.device.resolve().map_err(|e| CalibrateError::Config(e.to_string()))?;
    if device == Device::Cpu {
        lumos_mlp::tch::set_num_threads(cfg.train_threads.max(1) as i32);
        lumos_mlp::keep_freed_memory();
    }
    // Checked before the simulators start: a bad checkpoint is an instant one-line error.
    let resumed = match &cfg.resume {
        Some(p) => Some(checkpoint::load(p, device).map_err(|e| CalibrateError::Config(e.to_string()))?),
        None => None,
    };
    if base.actions == ActionPlan::Design && base.design.search != crate::design::DesignSearch::Pool {
        return Err(CalibrateError::Config("--actions design with --method mlp needs --design-search pool (a CEM per sequence does not scale to LUMOS's hundreds of sequences)".into()));
    }
    if base.actions == ActionPlan::Source {
        let source = match (&base.target_env, &base.source) {
            (Some(_), Some(s)) => s.clone(),
            _ => TaskSpec::load(&project.tasks_dir(), &base.task)?.source,
        };
        let policy = project.models().join(&source).join("policy.pt");
        if !policy.exists() {
            return Err(CalibrateError::Actions(format!(
                "--actions source needs a trained source policy at {} (train one, or use --actions random)",
                policy.display()
            )));
        }
    }
    let mut session = Session::start_with_run_id(project, &base.session(), base.run_id.as_deref(), progress)?;
    let (d_t, d_s) = (session.d_t(), session.d_s());
    let task = session.task().clone();
    // The paper: horizon d_T for the Polar tasks, 5 for the pixel task.
    let horizon = base.horizon.unwrap_or(if task.spec.as_ref().is_some_and(|s| s.family == "pixel") { 5 } else { d_t });
    // A design scores the feature-sum equations of the network's affine skip (LUMOS-LIN's
    // design matrix of the source), the part of the map every component goes through.
    // A plan the seed cannot regenerate (source policy, design, file) is kept beside the
    // checkpoint, so a resume neither searches again nor reruns the source policy.
    let seeded = base.actions.is_seeded();
    let kept_at = cfg.resume.as_ref().filter(|_| !seeded).map(|p| crate::actions_file::checkpoint_sidecar(p)).filter(|p| p.is_file());
    let keep_at = cfg.checkpoint.as_ref().or(cfg.resume.as_ref()).filter(|_| !seeded).map(|p| crate::actions_file::checkpoint_sidecar(p));
    let chosen = match &kept_at {
        Some(sc) => {
            let (seqs, f) = crate::calibrate::sequences_from_file(sc, "--resume", base, &session, horizon)?;
            crate::calibrate::save_actions(base, &session, horizon, &seqs, f.design.clone())?;
            crate::calibrate::ChosenSequences { sequences: seqs, design: None, file: Some(f.info(sc)) }
        }
        None => crate::calibrate::fresh_sequences(project, &mut session, base, horizon, progress)?,
    };
    if let Some(sc) = keep_at.as_ref().filter(|sc| Some(*sc) != kept_at.as_ref()) {
        crate::calibrate::write_actions(sc, "--checkpoint", base, &session, horizon, &chosen.sequences, chosen.design_value())?;
    }
    let crate::calibrate::ChosenSequences { sequences, design, file: actions_file } = chosen;
    let per_sim = (base.rollouts.max(base.source_rollouts) as usize).div_ceil(base.sims);
    let plan = SamplingPlan {
        sequences,
        horizon,
        rollouts: base.rollouts,
        source_rollouts: base.source_rollouts,
        first_rollout: 0,
        chunk_worlds: default_chunk_worlds(horizon, d_t.max(d_s), per_sim, base.chunk_worlds, base.backend == "warp"),
    };
    let run_meta = serde_json::json!({
        "task": task.label,
        "seed": base.seed,
        "actions": base.actions.name(),
        "horizon": horizon,
        "sequences": base.sequences,
        "rollouts": base.rollouts,
        "source_rollouts": base.source_rollouts,
        "chunk_worlds": plan.chunk_worlds,
        "sequences_fingerprint": crate::actions_file::fingerprint(&plan.sequences),
    });
    let mut trainer = match resumed {
        Some(t) => {
            if t.run_meta() != &run_meta {
                return Err(CalibrateError::Config(format!(
                    "--resume {}: the checkpoint belongs to another run ({}), this run is {}",
                    cfg.resume.as_ref().map(|p| p.display().to_string()).unwrap_or_default(),
                    t.run_meta(),
                    run_meta
                )));
            }
            let mut t = t;
            if cfg.retrain {
                // The checkpoint's data, a fresh network under this run's settings.
                let mut tc = trainer_config(cfg, d_t, d_s, horizon, &task.label);
                tc.buffer_bytes = t.config().buffer_bytes;
                t.retrain(tc).map_err(|e| CalibrateError::Config(e.to_string()))?
            } else {
                // The settings a resume may change: how long to train, and (asked for
                // with --fast-loss) how the same loss is evaluated.
                t.set_schedule(cfg.epochs, cfg.final_epochs).map_err(|e| CalibrateError::Config(e.to_string()))?;
                if cfg.fast_loss {
                    t.set_fast_loss(true).map_err(|e| CalibrateError::Config(format!("--resume: {e}")))?;
                }
                t
            }
        }
        None => {
            let tc = trainer_config(cfg, d_t, d_s, horizon, &task.label);
            let mut t = Trainer::new(tc, device).map_err(|e| CalibrateError::Config(e.to_string()))?;
            t.set_run_meta(run_meta);
            t
        }
    };
    let quota = trainer.buffer().quota_per_sequence();
    if (quota as u64) < base.rollouts {
        eprintln!(
            "lumos: note: --buffer-mb {} holds {quota} of {} target rollouts per sequence; the others are sampled, counted and dropped (a uniform subsample is kept; see docs/MLP.md)",
            cfg.buffer_bytes >> 20,
            base.rollouts
        );
    }

    // --- sampling, with gradient steps in the gaps; only chunks not in a checkpoint.
    let todo: Vec<ChunkSpec> = plan
        .chunks()
        .into_iter()
        .filter(|c| {
            let (b, e) = (c.rollout_begin, c.rollout_begin + u64::from(c.worlds));
            let done = match c.role {
                Role::Target => covered(trainer.buffer().committed(c.job), b, e),
                Role::Source => covered(trainer.source_committed(c.job), b, e),
            };
            !done
        })
        .collect();
    let steps0 = trainer.state().steps;
    let samples0 = trainer.target_samples();
    let epochs0 = trainer.state().epochs;
    let ckpt = cfg.checkpoint.clone().map(|p| Checkpointing::new(p, cfg.checkpoint_every, cfg.checkpoint_interval, trainer.state().epochs));
    let (outcome, quarantined_rollouts, quarantined_finite, mut ckpt) = {
        let mut sink = MlpSink::new(&mut trainer, cfg.idle_budget, ckpt);
        let outcome = if todo.is_empty() { Default::default() } else { session.sample_chunks(&plan.sequences, horizon, &todo, &mut sink, progress)? };
        (outcome, sink.quarantined_rollouts, sink.quarantined_finite, sink.checkpoint)
    };
    if let Some(c) = &mut ckpt {
        // Sampling is the expensive part: never lose it to a crash during training.
        c.maybe_save(&trainer, true).map_err(|e| CalibrateError::Fit(e.to_string()))?;
    }
    let sampling_done = Instant::now();
    let steps_during = trainer.state().steps - steps0;
    let epochs_during = trainer.state().epochs - epochs0;
    // Every accepted target observation of this process is in the trainer (kept, or
    // dropped by the cap and counted) or in a quarantined chunk.
    let ingested = trainer.target_samples() - samples0;
    if outcome.target.accumulated != ingested + quarantined_finite {
        return Err(CalibrateError::Accounting(format!(
            "target: sampler accumulated {}, trainer ingested {ingested}, quarantined finite {quarantined_finite}",
            outcome.target.accumulated
        )));
    }

    // --- train to the end of the schedule; the simulators are gone, so the head network
    // may take the cores they had.
    progress.phase("training");
    if device == Device::Cpu && cfg.head_threads != cfg.train_threads {
        lumos_mlp::tch::set_num_threads(cfg.head_threads.max(1) as i32);
    }
    let mut last_report = Instant::now();
    let every_steps = if cfg.batch_sequences == 0 { 10 } else { 50 };
    let every_steps: u64 = every_steps;
    trainer
        .train_to_end(every_steps, |t| {
            if let Some(c) = &mut ckpt {
                c.maybe_save(t, false)?;
            }
            if last_report.elapsed() > Duration::from_millis(500) {
                last_report = Instant::now();
                progress.phase(&format!("training {:.0}/{} epochs, loss {:.3e}", t.state().epochs, t.config().epochs, t.state().losses.last().copied().unwrap_or(f32::NAN)));
            }
            Ok(true)
        })
        .map_err(|e| CalibrateError::Fit(e.to_string()))?;
    if let Some(c) = &mut ckpt {
        c.maybe_save(&trainer, true).map_err(|e| CalibrateError::Fit(e.to_string()))?;
    }
    // The branch's inputs: an automatic choice trains candidates on the same data; the
    // chosen one (`lead`) becomes member 0 of the map, `trainer` keeps the accounting.
    let stash = match &cfg.checkpoint {
        Some(ck) if needs_pool(cfg) => {
            let mut dir = ck.clone().into_os_string();
            dir.push(".nets");
            let data = checkpoint::data_fingerprint(&trainer).map_err(|e| CalibrateError::Fit(e.to_string()))?;
            Some(Stash { dir: PathBuf::from(dir), data, restored: Default::default(), refused: Default::default() })
        }
        _ => None,
    };
    let pool = Pool { parallel: cfg.train_parallel.max(1), threads: (device == Device::Cpu).then_some(cfg.train_threads), every_steps, stash: stash.as_ref() };
    let (lead, branch) = match &cfg.branch_inputs {
        BranchInputs::Auto => select_branch_inputs(&trainer, cfg.branch_margin, pool, progress)?,
        given => (None, BranchSelection { inputs: trainer.config().branch_inputs.clone(), search: BranchSearch::given(given) }),
    };
    // Then its outputs, on top of that choice.
    let (lead, outputs) = match &cfg.branch_outputs {
        BranchInputs::Auto => {
            let (picked, sel) = select_branch_outputs(&trainer, lead.as_ref().unwrap_or(&trainer), cfg.branch_margin, pool, progress)?;
            (picked.or(lead), sel)
        }
        given => (lead, OutputSelection { outputs: trainer.config().branch_outputs.clone(), search: BranchSearch::given(given) }),
    };
    let head = lead.as_ref().unwrap_or(&trainer);
    // Further ensemble members: fresh networks on copies of the same data. Each is a
    // deterministic function of the data and its index, so a resumed run retrains them
    // to the very weights of a straight run.
    let mut forks: Vec<Trainer> = Vec::new();
    for m in 1..cfg.ensemble {
        let mut tc = head.config().clone();
        tc.member = m as u64;
        let mut t = head.fork(tc).map_err(|e| CalibrateError::Fit(e.to_string()))?;
        t.finish_ingest();
        forks.push(t);
    }
    let n = cfg.ensemble;
    let members = pool.train(forks, &|i| format!("ensemble member {}/{n}", i + 2), &|i| format!("member-{}", i + 1), progress)?;
    let fit_err = |e: lumos_mlp::MlpError| CalibrateError::Fit(e.to_string());
    let mut map = head.to_map(&task.label, &task.source, serde_json::Value::Null).map_err(fit_err)?;
    if !members.is_empty() {
        let mut maps = vec![map];
        for t in &members {
            maps.push(t.to_map(&task.label, &task.source, serde_json::Value::Null).map_err(fit_err)?);
        }
        map = MlpUndoMap::ensemble(&maps).map_err(|e| CalibrateError::Fit(e.to_string()))?;
    }
    let undo = TchUndo::from_map(&map, device).map_err(fit_err)?;
    let final_loss = trainer.loss_of_undo(&undo, trainer.config().loss, false).map_err(fit_err)?;
    map.training.final_loss = final_loss;
    let training_after_s = sampling_done.elapsed().as_secs_f64();

    // --- verification on held-out rollouts, only now that training is done.
    let truth = task.spec.as_ref().and_then(truth_fn);
    let mut outside_box = None;
    let (verification, verify_samples) = match (&truth, cfg.verify_rollouts) {
        (Some(truth), n) if n > 0 => {
            progress.phase("verification");
            let vseqs = 8usize.min(n as usize).max(1);
            let per = n.div_ceil(vseqs as u64);
            let seqs = random_sequences(base.seed ^ 0x7E57_0000_0000_0000, vseqs, horizon, session.act_low(), session.act_high());
            // Rollout indices far above any training rollout: fresh initial states.
            let first = 1u64 << 40;
            let chunks: Vec<ChunkSpec> = (0..vseqs).map(|job| ChunkSpec { job, role: Role::Target, rollout_begin: first, worlds: per as u32 }).collect();
            let mut vs = VerifySink { obs: Vec::new(), dim: d_t };
            let o = session.sample_chunks(&seqs, horizon, &chunks, &mut vs, progress)?;
            outside_box = map.extrapolation.as_ref().map(|e| {
                let n = vs.obs.len() / d_t;
                let out = vs.obs.chunks(d_t).filter(|x| x.iter().enumerate().any(|(j, &v)| f64::from(v) < e.lo[j] || f64::from(v) > e.hi[j])).count();
                out as f64 / n.max(1) as f64
            });
            (Some(verify(&undo, &vs.obs, d_t, d_s, truth)?), o.target.accumulated)
        }
        _ => (None, 0),
    };
    drop(session);

    let st = trainer.state().clone();
    let buf = trainer.buffer();
    let kept = buf.kept_total();
    let report = MlpCalibrationReport {
        task: task.label.clone(),
        source: task.source.clone(),
        method: "mlp".into(),
        d_t,
        d_s,
        horizon,
        sequences: base.sequences,
        actions: base.actions.name().into(),
        design,
        actions_file,
        rollouts: base.rollouts,
        source_rollouts: base.source_rollouts,
        target_samples: trainer.target_samples(),
        target_rollouts: buf.committed_total(),
        target_rollouts_kept: kept,
        target_rollouts_dropped_by_cap: buf.dropped_rollouts(),
        target_rollouts_quarantined: quarantined_rollouts,
        target_samples_quarantined_finite: quarantined_finite,
        source_samples: trainer.source_rollouts() * horizon as u64,
        buffer_quota: buf.quota_per_sequence(),
        buffer_bytes: buf.bytes(),
        hidden: trainer.config().hidden.clone(),
        activation: trainer.config().activation.name().into(),
        lr: trainer.config().lr,
        weight_decay: trainer.config().weight_decay,
        batch_sequences: trainer.config().batch_sequences,
        device: match device {
            Device::Cpu => "cpu".into(),
            d => format!("{d:?}").to_lowercase(),
        },
        epochs: st.epochs,
        steps: st.steps,
        epochs_during_sampling: epochs_during,
        steps_during_sampling: steps_during,
        loss: trainer.loss_summary(),
        final_loss,
        final_loss_eq9: trainer.loss_of_undo(&undo, LossForm::Cumulative, false).map_err(fit_err)?,
        arch: trainer.config().arch.name().into(),
        loss_form: trainer.config().loss.name().into(),
        holdout_sequences: trainer.holdout_ready().len(),
        best: head.state().best.clone(),
        holdout_loss_last: head.holdout_loss().map_err(|e| CalibrateError::Fit(e.to_string()))?,
        holdout_curve: head.state().holdout_curve.clone(),
        stopped_early: st.stopped_early,
        residual_init: st.residual_init.as_ref().map(|r| serde_json::json!({"equations": r.equations, "condition_number": r.condition_number, "rank": r.rank})),
        extrapolation: trainer.config().extrapolate,
        verification_outside_box: outside_box,
        retrained: cfg.retrain,
        ensemble: cfg.ensemble,
        member_best: std::iter::once(head).chain(&members).map(|t| t.state().best.clone()).collect(),
        branch_inputs: branch,
        debias: cfg.debias,
        fast_loss: trainer.config().fast_loss,
        branch_outputs: outputs,
        loss_weights: LossWeightsReport {
            mode: cfg.loss_weights.name().into(),
            range: trainer.loss_weight_range(),
        },
        holdout_loss: if trainer.holdout_ready().is_empty() { None } else { Some(trainer.loss_of_undo(&undo, trainer.config().loss, true).map_err(fit_err)?) },
        train_rollouts_per_s: kept as f64 * st.epochs / st.train_seconds.max(1e-9),
        epochs_per_s: st.epochs / st.train_seconds.max(1e-9),
        ingest_rollouts_per_s: outcome.target.rollouts as f64 / outcome.sampling_s.max(1e-9),
        train_compute_s: st.train_seconds,
        sampling_s: outcome.sampling_s,
        training_after_sampling_s: training_after_s,
        threads: (device == Device::Cpu).then_some(TrainThreads { train: cfg.train_threads, head: cfg.head_threads, parallel: cfg.train_parallel }),
        verification,
        verification_target_samples: verify_samples,
        dead_simulators: outcome.dead,
        target: outcome.target,
        source_accounting: outcome.source,
        resumed_from: cfg.resume.as_ref().map(|p| p.display().to_string()),
        checkpoint: cfg.checkpoint.as_ref().map(|p| p.display().to_string()),
        checkpoints_written: ckpt.as_ref().map_or(0, |c| c.written),
        restored_networks: stash.as_ref().map(|s| s.restored.borrow().clone()).unwrap_or_default(),
        refused_network_files: stash.as_ref().map(|s| s.refused.borrow().clone()).unwrap_or_default(),
        sims: base.sims,
        seed: base.seed,
        out: base.out.display().to_string(),
    };
    map.metadata = serde_json::to_value(&report).unwrap_or_default();
    map.save(&base.out).map_err(|e| CalibrateError::MapFile(e.to_string()))?;
    debug_assert_eq!(map.d_t(), d_t);
    Ok(report)
}
