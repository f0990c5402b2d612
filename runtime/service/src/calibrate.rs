//! A whole LUMOS-LIN calibration: simulators up, jobs out, batches in, fit, verify, save.
//!
//! Every observation that arrives is either accumulated or rejected with a reason; the
//! simulators report how many they sent per chunk, and the run fails loudly if the two
//! disagree. Target samples are the expensive resource, so they are counted separately
//! from the (free) source samples.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use lumos_stats::accumulate::{BatchOutcome, StepAccumulator};
use lumos_stats::fit::{fit_lin, undo_error_max, Equations, LinFit, LinFitOptions, Regress, Weights};
use lumos_stats::map_file::UndoMap;
use lumos_wire::Role;
use serde::Serialize;

use crate::actions::{seeded_sequences, ActionPlan};
use crate::checkpoint::{remaining_chunks, CheckpointError, CheckpointPolicy, CheckpointingSink, LinCheckpoint, RunFingerprint};
use crate::fleet::FleetError;
use crate::project::Project;
use crate::stress::LatencyProbe;
use crate::task::TaskError;
use crate::transport::TransportError;

pub use crate::sampler::{Accounting, NoProgress, Progress, ProgressState, Rejected};
use crate::sampler::{default_chunk_worlds, AddOutcome, ChunkMeta, ChunkSink, Resolved, SamplingOutcome, SamplingPlan, Session, SessionConfig, SinkError};

/// What to calibrate and how (validated by [`CalibrateConfig::validate`]).
#[derive(Debug, Clone)]
pub struct CalibrateConfig {
    /// Built-in target task (e.g. `rotated-halfcheetah`); ignored when `target_env` is set.
    pub task: String,
    /// A user's own target, `pkg.module:make_env`.
    pub target_env: Option<String>,
    /// Registered source of the user's target (required with `target_env`).
    pub source: Option<String>,
    /// Target rollouts per action sequence (the expensive part).
    pub rollouts: u64,
    /// Source rollouts per action sequence (free; default: same as `rollouts`).
    pub source_rollouts: u64,
    /// Number of action sequences whose equations are stacked.
    pub sequences: usize,
    /// Observations per rollout; `None` = d_T (+1 when affine), the paper's choice.
    pub horizon: Option<usize>,
    /// Simulator processes.
    pub sims: usize,
    /// MuJoCo threads per simulator.
    pub threads_per_sim: usize,
    /// Simulator backend: `cpu` or `warp`.
    pub backend: String,
    /// Run seed (action sequences and initial states).
    pub seed: u64,
    /// How action sequences are chosen.
    pub actions: ActionPlan,
    /// The design search of `ActionPlan::Design` (checked only for that plan).
    pub design: crate::design::DesignConfig,
    /// The action-plan file of `ActionPlan::File` (`--actions-from`).
    pub actions_from: Option<PathBuf>,
    /// Write the run's sequences to this action-plan file once they are chosen
    /// (`--save-actions`; [`crate::actions_file`]), before any target sample.
    pub save_actions: Option<PathBuf>,
    /// Fit φ_S = Aφ_T + b instead of φ_S = Aφ_T.
    pub affine: bool,
    /// Ridge penalty (0 = plain least squares, minimum-norm where rank-deficient).
    pub ridge: f64,
    /// Choose the ridge on the source's twin instead (`--ridge twin`; see
    /// [`crate::twin`]); `ridge` is then unused.
    pub twin: Option<crate::twin::TwinConfig>,
    /// Keep only the coefficients the calibration determines (`--prune`; see
    /// [`lumos_stats::prune`]).
    pub prune: Option<crate::anytime::PruneConfig>,
    /// Which side of the feature-sum equations is regressed on which
    /// (`lumos_stats::fit::Regress`; the paper's source-on-target by default).
    pub regress: Regress,
    /// Leave the bias out of the ridge penalty (`--free-bias`;
    /// `lumos_stats::fit::LinFitOptions::free_bias`).
    pub free_bias: bool,
    /// How the equations are weighted (`--weights`; `lumos_stats::fit::Weights`).
    pub weights: Weights,
    /// Rollouts per job chunk; `None` = chosen from the observation size.
    pub chunk_worlds: Option<usize>,
    /// Where the map is written.
    pub out: PathBuf,
    /// Give up when no batch arrives for this long.
    pub stall_timeout: Duration,
    /// Service names `lumos/<run_id>/...`; `None` = unique to this process.
    pub run_id: Option<String>,
    /// Write a checkpoint of the completed chunks here (with `resume` and no `checkpoint`,
    /// the resumed file is updated).
    pub checkpoint: Option<PathBuf>,
    /// Write it after this many newly completed chunks (`None`: by time only).
    pub checkpoint_every: Option<usize>,
    /// Write it after this long with newly completed chunks.
    pub checkpoint_interval: Duration,
    /// Continue the run a checkpoint describes: only the chunks it had not completed are
    /// sampled, with the same sequences and seeds.
    pub resume: Option<PathBuf>,
    /// Stop sampling target rollouts once a confidence bound on the error is below a
    /// tolerance (`--tolerance`; see [`crate::anytime`]).
    pub anytime: Option<crate::anytime::AnytimeConfig>,
}

/// Errors of [`calibrate`].
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// A flag or config value is out of range.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// The task is unknown or its file is bad.
    #[error(transparent)]
    Task(#[from] TaskError),
    /// Shared memory could not be set up or used.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// A simulator process failed.
    #[error(transparent)]
    Fleet(#[from] FleetError),
    /// A simulator reported that it cannot serve this run.
    #[error("simulator {sim}: {message}")]
    Simulator {
        /// Simulator id.
        sim: u32,
        /// Its message.
        message: String,
    },
    /// The simulators do not match the task (dimensions, task identity).
    #[error("simulator {sim} does not match task {task}: {message}")]
    Mismatch {
        /// Simulator id.
        sim: u32,
        /// Task name.
        task: String,
        /// What differs.
        message: String,
    },
    /// Nothing arrived for too long.
    #[error("no progress for {seconds:.0} s ({done} of {total} chunks done); simulators alive but silent")]
    Stalled {
        /// Timeout.
        seconds: f64,
        /// Chunks completed.
        done: usize,
        /// Chunks in total.
        total: usize,
    },
    /// Sample accounting does not balance (a bug, reported rather than hidden).
    #[error("sample accounting mismatch: {0}")]
    Accounting(String),
    /// Statistics or fitting failed.
    #[error("fit failed: {0}")]
    Fit(String),
    /// The map could not be written.
    #[error("{0}")]
    MapFile(String),
    /// The requested action plan needs something that is missing.
    #[error("{0}")]
    Actions(String),
    /// A checkpoint could not be written, read, or does not fit this run.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The source twin of `--ridge twin` failed (sampling, fitting or deploying it).
    #[error("source twin: {0}")]
    Twin(String),
}

impl CalibrateConfig {
    /// Checks ranges and combinations before anything is started.
    pub fn validate(&self) -> Result<(), CalibrateError> {
        let bad = |m: String| Err(CalibrateError::Config(m));
        if self.rollouts == 0 {
            return bad("--rollouts must be at least 1".into());
        }
        if self.source_rollouts == 0 {
            return bad("--source-rollouts must be at least 1".into());
        }
        if self.sequences == 0 {
            return bad("--sequences must be at least 1".into());
        }
        if !(1..=64).contains(&self.sims) {
            return bad(format!("--sims must be in 1..=64, got {}", self.sims));
        }
        if !(1..=256).contains(&self.threads_per_sim) {
            return bad(format!("threads per simulator must be in 1..=256, got {}", self.threads_per_sim));
        }
        if let Some(h) = self.horizon {
            if !(1..=100_000).contains(&h) {
                return bad(format!("--horizon must be in 1..=100000, got {h}"));
            }
        }
        if !(self.ridge >= 0.0 && self.ridge.is_finite()) {
            return bad(format!("--ridge must be a finite number >= 0, got {}", self.ridge));
        }
        if !matches!(self.backend.as_str(), "cpu" | "warp") {
            return bad(format!("--backend must be cpu or warp, got '{}'", self.backend));
        }
        if let Some(c) = self.chunk_worlds {
            if c == 0 {
                return bad("--chunk-worlds must be at least 1".into());
            }
        }
        if self.checkpoint_every == Some(0) {
            return bad("--checkpoint-every must be at least 1".into());
        }
        let secs = self.checkpoint_interval.as_secs_f64();
        if !(secs > 0.0 && secs <= 86_400.0) {
            return bad(format!("--checkpoint-secs must be in (0, 86400], got {secs}"));
        }
        if let Some(id) = &self.run_id {
            crate::sampler::check_run_id(id)?;
        }
        if let Some(t) = &self.twin {
            t.validate().map_err(CalibrateError::Config)?;
            if self.anytime.is_some() || self.prune.is_some() {
                return bad("--ridge twin cannot be combined with --tolerance or --prune (each decides what the fit keeps)".into());
            }
            if self.regress != Regress::SourceOnTarget {
                return bad("--ridge twin needs --regress source-on-target (the ridge of target-on-source acts on the source sums)".into());
            }
        }
        if self.free_bias {
            if !self.affine {
                return bad("--free-bias needs the affine fit (it has no bias with --no-affine)".into());
            }
            if self.regress != Regress::SourceOnTarget {
                return bad("--free-bias needs --regress source-on-target".into());
            }
        }
        if self.weights == Weights::Noise {
            if self.regress != Regress::SourceOnTarget {
                return bad("--weights noise needs --regress source-on-target".into());
            }
            if self.free_bias {
                return bad("--weights noise cannot be combined with --free-bias".into());
            }
            if self.prune.is_some() {
                return bad("--weights noise cannot be combined with --prune (its noise test is of the unweighted design)".into());
            }
        }
        if self.actions == ActionPlan::Design {
            self.design.validate(self.sequences)?;
        }
        match (self.actions, &self.actions_from) {
            (ActionPlan::File, None) => return bad("--actions file needs --actions-from PATH (an action-plan file written by --save-actions)".into()),
            (ActionPlan::File, Some(p)) if !p.is_file() => return bad(format!("--actions-from {}: no such file", p.display())),
            (a, Some(_)) if a != ActionPlan::File => return bad(format!("--actions-from reads the sequences from a file; it cannot be combined with --actions {}", a.name())),
            _ => {}
        }
        if let Some(p) = &self.save_actions {
            let taken = [Some(&self.out), self.checkpoint.as_ref(), self.resume.as_ref(), self.actions_from.as_ref()];
            if taken.into_iter().flatten().any(|q| q == p) {
                return bad(format!("--save-actions {} is also the map, checkpoint or --actions-from path", p.display()));
            }
        }
        if let (Some(c), Some(r)) = (&self.checkpoint, &self.resume) {
            if c == &self.out || r == &self.out {
                return bad(format!("--checkpoint/--resume {} is the map's --out path", c.display()));
            }
        } else if let Some(c) = self.checkpoint.as_ref().or(self.resume.as_ref()) {
            if c == &self.out {
                return bad(format!("checkpoint {} is the map's --out path", c.display()));
            }
        }
        match (&self.target_env, &self.source) {
            (Some(t), None) => return bad(format!("--target-env {t} needs --source <registered source task>")),
            (Some(t), Some(_)) => {
                let ok = t.split_once(':').is_some_and(|(m, f)| {
                    !m.is_empty() && !f.is_empty() && m.split('.').all(|p| !p.is_empty()) && !f.contains(':')
                });
                if !ok {
                    return bad(format!("--target-env must look like pkg.module:make_env, got '{t}'"));
                }
            }
            _ => {}
        }
        Ok(())
    }
}

/// Everything a calibration reports (printed as a table, or as JSON with `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct CalibrationReport {
    /// Task name (or `user:<target_env>`).
    pub task: String,
    /// Source task.
    pub source: String,
    /// Always `lin` here.
    pub method: String,
    /// Target samples accumulated (observations of target rollouts).
    pub target_samples: u64,
    /// Target rollouts run.
    pub target_rollouts: u64,
    /// Source samples accumulated.
    pub source_samples: u64,
    /// Target dimension.
    pub d_t: usize,
    /// Source dimension.
    pub d_s: usize,
    /// Observations per rollout.
    pub horizon: usize,
    /// Action sequences stacked.
    pub sequences: usize,
    /// `random` or `source`.
    pub actions: String,
    /// Affine fit.
    pub affine: bool,
    /// Ridge penalty.
    pub ridge: f64,
    /// The bias was left out of the ridge penalty (`--free-bias`).
    pub free_bias: bool,
    /// `uniform` (the paper's) or `noise` (`--weights`).
    pub weights: String,
    /// What `--prune` kept.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prune: Option<crate::anytime::Prune>,
    /// `source-on-target` (the paper's) or `target-on-source`.
    pub regress: String,
    /// `target-on-source` only: rank of the fitted forward map (d_s when identified).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub forward_rank: Option<usize>,
    /// λ_min(Σ) of the regression's design.
    pub lambda_min: f64,
    /// λ_max(Σ).
    pub lambda_max: f64,
    /// λ_max/λ_min; `"inf"` in JSON when rank-deficient.
    #[serde(serialize_with = "lumos_stats::fit::extended_f64::serialize")]
    pub condition_number: f64,
    /// Numerical rank of the design.
    pub rank: usize,
    /// Unknowns per output row.
    pub unknowns: usize,
    /// Equations (rows of the design).
    pub equations: usize,
    /// RMS residual of the fit.
    pub residual: f64,
    /// Largest absolute residual.
    pub residual_max: f64,
    /// ‖Û − U*‖_max on the directions the data identifies (null without ground truth).
    pub undo_error_max: Option<f64>,
    /// ‖Û − U*‖_max over all entries (differs from the above only when rank-deficient).
    pub undo_error_max_raw: Option<f64>,
    /// All samples (source + target) accumulated per second of sampling.
    pub env_steps_per_s: f64,
    /// Target samples accumulated per second of sampling.
    pub target_steps_per_s: f64,
    /// Seconds spent sampling.
    pub sampling_s: f64,
    /// Seconds spent fitting.
    pub fit_s: f64,
    /// Simulator processes.
    pub sims: usize,
    /// Run seed.
    pub seed: u64,
    /// Simulators that died during sampling (their work was re-issued to the others).
    pub dead_simulators: Vec<String>,
    /// Target accounting.
    pub target: Accounting,
    /// Source accounting.
    pub source_accounting: Accounting,
    /// Where the map was written.
    pub out: String,
    /// The run id of this attempt (service names `lumos/<run_id>/...`).
    pub run_id: String,
    /// The checkpoint this run resumed from.
    pub resumed_from: Option<String>,
    /// What the checkpoint already held (included in every total above).
    pub carried_over: Option<CarriedOver>,
    /// Where checkpoints were written.
    pub checkpoint: Option<String>,
    /// Checkpoints written by this attempt.
    pub checkpoints_written: u64,
    /// Dead nodes of crashed earlier runs whose shared memory was removed at start.
    pub stale_nodes_cleaned: u64,
    /// Samples used against the budget, the confidence bound and its coverage (with
    /// `--tolerance` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub anytime: Option<crate::anytime::AnytimeReport>,
    /// The design search of `--actions design` (its source rollouts are counted there,
    /// not in `source_samples`); absent for other plans and on a resume.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub design: Option<crate::design::DesignReport>,
    /// The action-plan file the sequences came from (`--actions-from`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub actions_file: Option<crate::actions_file::ActionsFileInfo>,
    /// The source twin that chose the ridge (`--ridge twin` only; its source rollouts
    /// and episodes are counted there, not in `source_samples`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub twin: Option<crate::twin::TwinReport>,
}

/// What a finished LUMOS-LIN run (fixed-budget or anytime) hands to
/// [`CalibrationReport::lin`].
pub(crate) struct LinRun<'a> {
    /// The task sampled.
    pub task: &'a Resolved,
    /// Target dimension.
    pub d_t: usize,
    /// Source dimension.
    pub d_s: usize,
    /// Observations per rollout.
    pub horizon: usize,
    /// The final fit.
    pub fit: &'a LinFit,
    /// Seconds spent fitting.
    pub fit_s: f64,
    /// `(identified directions, all entries)` of the error against the ground truth.
    pub error: Option<(f64, f64)>,
    /// The run's totals (a resume's include its checkpoint's) and this attempt's sampling
    /// time and dead simulators.
    pub sampled: SamplingOutcome,
    /// `(all, target)` samples this attempt sampled itself: over `sampled.sampling_s`, the
    /// throughput (a resume's carried-over samples took no time of this attempt).
    pub fresh: (u64, u64),
    /// The run id of this attempt.
    pub run_id: String,
    /// Dead nodes of crashed earlier runs removed at start.
    pub stale_nodes_cleaned: u64,
    /// The design search of `--actions design`.
    pub design: Option<crate::design::DesignReport>,
    /// The action-plan file the sequences came from.
    pub actions_file: Option<crate::actions_file::ActionsFileInfo>,
}

impl CalibrationReport {
    /// The report of a LUMOS-LIN run of `cfg`, as if it neither resumed nor checkpointed
    /// nor was anytime: the callers set `resumed_from`, `carried_over`, `checkpoint`,
    /// `checkpoints_written` and `anytime` where theirs differ.
    pub(crate) fn lin(cfg: &CalibrateConfig, run: LinRun) -> Self {
        let LinRun { task, d_t, d_s, horizon, fit, fit_s, error, sampled, fresh, run_id, stale_nodes_cleaned, design, actions_file } = run;
        let SamplingOutcome { target, source, sampling_s, dead } = sampled;
        let per_s = |samples: u64| if sampling_s > 0.0 { samples as f64 / sampling_s } else { 0.0 };
        let d = &fit.diagnostics;
        CalibrationReport {
            task: task.label.clone(),
            source: task.source.clone(),
            method: "lin".into(),
            target_samples: target.accumulated,
            target_rollouts: target.rollouts,
            source_samples: source.accumulated,
            d_t,
            d_s,
            horizon,
            sequences: cfg.sequences,
            actions: actions_name(cfg.actions).into(),
            affine: cfg.affine,
            ridge: d.ridge,
            free_bias: cfg.free_bias,
            weights: cfg.weights.name().into(),
            prune: None,
            regress: cfg.regress.name().into(),
            forward_rank: d.forward_rank,
            lambda_min: d.lambda_min,
            lambda_max: d.lambda_max,
            condition_number: d.condition_number,
            rank: d.rank,
            unknowns: d.unknowns_per_row,
            equations: d.equations,
            residual: d.residual_rms,
            residual_max: d.residual_max,
            undo_error_max: error.map(|e| e.0),
            undo_error_max_raw: error.map(|e| e.1),
            env_steps_per_s: per_s(fresh.0),
            target_steps_per_s: per_s(fresh.1),
            sampling_s,
            fit_s,
            sims: cfg.sims,
            seed: cfg.seed,
            dead_simulators: dead,
            target,
            source_accounting: source,
            out: cfg.out.display().to_string(),
            run_id,
            resumed_from: None,
            carried_over: None,
            checkpoint: None,
            checkpoints_written: 0,
            stale_nodes_cleaned,
            anytime: None,
            design,
            actions_file,
            twin: None,
        }
    }

    /// Writes the map file of `fit` to `out`, with this report as its metadata.
    pub(crate) fn save_map(&self, fit: &LinFit, out: &Path) -> Result<(), CalibrateError> {
        let map = UndoMap::from_fit(&self.task, &self.source, fit, self.target_samples, serde_json::to_value(self).unwrap_or_default());
        map.save(out).map_err(|e| CalibrateError::MapFile(e.to_string()))
    }
}

/// `(identified directions, all entries)` of `||U^ - U*||_max` of `fit` against the
/// ground truth of `task` (built-in tasks only; `None` otherwise). For verification: no
/// decision reads it.
pub(crate) fn ground_truth_error(fit: &LinFit, task: &Resolved) -> Result<Option<(f64, f64)>, CalibrateError> {
    let Some(gt) = task.spec.as_ref().and_then(|s| s.ground_truth_undo.as_ref()) else { return Ok(None) };
    let e = undo_error_max(&fit.a, fit.b.as_deref(), &gt.dense_a(), Some(&gt.bias), fit).map_err(|e| CalibrateError::Fit(format!("verification against the ground truth: {e}")))?;
    Ok(Some((e.max_abs_identifiable, e.max_abs)))
}

/// The part of a resumed run's totals that came from its checkpoint.
#[derive(Debug, Clone, Serialize)]
pub struct CarriedOver {
    /// Completed chunks.
    pub chunks: usize,
    /// Target samples.
    pub target_samples: u64,
    /// Target rollouts.
    pub target_rollouts: u64,
    /// Source samples.
    pub source_samples: u64,
    /// Earlier attempts this checkpoint went through.
    pub resumes: u32,
}

impl CalibrateConfig {
    /// The simulator side of this configuration.
    pub fn session(&self) -> SessionConfig {
        SessionConfig {
            task: self.task.clone(),
            target_env: self.target_env.clone(),
            source: self.source.clone(),
            sims: self.sims,
            threads_per_sim: self.threads_per_sim,
            backend: self.backend.clone(),
            seed: self.seed,
            stall_timeout: self.stall_timeout,
            sim_args: Vec::new(),
        }
    }
}

/// LUMOS-LIN's sink: per-step sums of every (sequence, role), one accumulator per chunk
/// merged into the sequence's when the chunk completes.
pub struct LinSink {
    acc: HashMap<(usize, Role), StepAccumulator>,
}

impl LinSink {
    /// Accumulators for `sequences` sequences of `horizon` steps.
    pub fn new(sequences: usize, horizon: usize, d_t: usize, d_s: usize) -> Self {
        let mut acc = HashMap::new();
        for job in 0..sequences {
            acc.insert((job, Role::Target), StepAccumulator::new(horizon, d_t));
            acc.insert((job, Role::Source), StepAccumulator::new(horizon, d_s));
        }
        LinSink { acc }
    }

    /// The accumulator of one sequence and role.
    pub fn accumulator(&self, job: usize, role: Role) -> Option<&StepAccumulator> {
        self.acc.get(&(job, role))
    }

    /// Every (sequence, role) accumulator (for checkpoints).
    pub fn accumulators(&self) -> Vec<((usize, Role), &StepAccumulator)> {
        self.acc.iter().map(|(k, v)| (*k, v)).collect()
    }

    /// Replaces the accumulator of one sequence and role (a resume from a checkpoint).
    pub fn restore(&mut self, job: usize, role: Role, acc: StepAccumulator) -> Result<(), CalibrateError> {
        let slot = self.acc.get_mut(&(job, role)).ok_or_else(|| CalibrateError::Fit(format!("no accumulator for sequence {job}")))?;
        if slot.horizon() != acc.horizon() || slot.dim() != acc.dim() {
            return Err(CalibrateError::Fit(format!("restored accumulator of sequence {job} is {}x{}, expected {}x{}", acc.horizon(), acc.dim(), slot.horizon(), slot.dim())));
        }
        *slot = acc;
        Ok(())
    }

    /// The stacked LUMOS-LIN equations of all sequences.
    pub fn equations(&self, sequences: usize, d_s: usize, d_t: usize, affine: bool) -> Result<Equations, CalibrateError> {
        self.equations_against(self, sequences, d_s, d_t, affine)
    }

    /// The equations of this sink's source sums against `target`'s target sums (the
    /// source twin pairs the run's source sums with its own).
    pub fn equations_against(&self, target: &LinSink, sequences: usize, d_s: usize, d_t: usize, affine: bool) -> Result<Equations, CalibrateError> {
        let mut eq = Equations::new(d_s, d_t, affine);
        for job in 0..sequences {
            let ps = self.acc[&(job, Role::Source)].feature_sums().map_err(|e| CalibrateError::Fit(format!("source job {job}: {e}")))?;
            let pt = target.acc[&(job, Role::Target)].feature_sums().map_err(|e| CalibrateError::Fit(format!("target job {job}: {e}")))?;
            // The per-step variances ride along for --weights noise (a uniform fit ignores them).
            let vs = self.acc[&(job, Role::Source)].mean_variance().map_err(|e| CalibrateError::Fit(format!("source job {job}: {e}")))?;
            let vt = target.acc[&(job, Role::Target)].mean_variance().map_err(|e| CalibrateError::Fit(format!("target job {job}: {e}")))?;
            eq.push_job_with_noise(&ps, &pt, &vs, &vt).map_err(|e| CalibrateError::Fit(e.to_string()))?;
        }
        Ok(eq)
    }
}

impl ChunkSink for LinSink {
    type Partial = StepAccumulator;
    fn begin(&mut self, meta: &ChunkMeta) -> StepAccumulator {
        StepAccumulator::new(meta.horizon, meta.dim)
    }
    fn add(&mut self, part: &mut StepAccumulator, meta: &ChunkMeta, step_begin: usize, num_steps: usize, obs: &[f32]) -> Result<AddOutcome, SinkError> {
        match part.add_batch(step_begin, num_steps, meta.worlds, obs) {
            Ok(BatchOutcome::Accepted { .. }) => Ok(AddOutcome::Accepted),
            Ok(BatchOutcome::Rejected { .. }) => Ok(AddOutcome::NonFinite),
            Err(e) => Err(SinkError(e.to_string())),
        }
    }
    fn commit(&mut self, part: StepAccumulator, meta: &ChunkMeta) -> Result<(), SinkError> {
        self.acc.get_mut(&(meta.job, meta.role)).ok_or_else(|| SinkError(format!("no accumulator for sequence {}", meta.job)))?.merge(&part).map_err(|e| SinkError(e.to_string()))
    }
}

/// Runs a LUMOS-LIN calibration end to end and writes the map to `cfg.out`.
pub fn calibrate(project: &Project, cfg: &CalibrateConfig, progress: &dyn Progress) -> Result<CalibrationReport, CalibrateError> {
    calibrate_probed(project, cfg, progress, None)
}

/// [`calibrate`], recording batch and chunk latencies into `probe` (`lumos stress`).
pub fn calibrate_probed(project: &Project, cfg: &CalibrateConfig, progress: &dyn Progress, probe: Option<&LatencyProbe>) -> Result<CalibrationReport, CalibrateError> {
    cfg.validate()?;
    if cfg.actions == ActionPlan::Source {
        let source = source_task(project, cfg)?;
        let policy = project.models().join(&source).join("policy.pt");
        if !policy.exists() {
            return Err(CalibrateError::Actions(format!(
                "--actions source needs a trained source policy at {} (train one, or use --actions random)",
                policy.display()
            )));
        }
    }
    if cfg.twin.is_some() {
        crate::twin::check(project, &source_task(project, cfg)?)?;
    }
    if cfg.anytime.is_some() || cfg.prune.is_some() {
        return crate::anytime::calibrate_anytime(project, cfg, progress);
    }
    // A resume is checked against the flags before any simulator starts, and against the
    // dimensions and sequences once they are known.
    let resumed = match &cfg.resume {
        Some(p) => {
            let ck = LinCheckpoint::load(p)?;
            let mut run = ck.fingerprint.clone();
            run.method = "lin".into();
            run.seed = cfg.seed;
            run.rollouts = cfg.rollouts;
            run.source_rollouts = cfg.source_rollouts;
            run.sequences = cfg.sequences;
            run.actions = actions_name(cfg.actions).into();
            run.backend = cfg.backend.clone();
            run.source = cfg.target_env.as_ref().and(cfg.source.clone());
            run.task = match &cfg.target_env {
                Some(t) => format!("user:{t}"),
                None => cfg.task.clone(),
            };
            if let Some(h) = cfg.horizon {
                run.horizon = h;
            }
            ck.check_matches(p, &run)?;
            Some((p.clone(), ck))
        }
        None => None,
    };
    let mut session = Session::start_with_run_id(project, &cfg.session(), cfg.run_id.as_deref(), progress)?;
    let (d_t, d_s) = (session.d_t(), session.d_s());
    let run_id = session.run_id().to_string();
    let stale = session.stale_cleanup();

    // The paper uses H = d_T, the fewest equations that identify a linear map; an affine
    // fit has one more unknown per row, so the default grows by one.
    let horizon = cfg.horizon.unwrap_or(d_t + usize::from(cfg.affine));
    let fingerprint = RunFingerprint {
        method: "lin".into(),
        task: session.task().label.clone(),
        source: cfg.target_env.as_ref().and(cfg.source.clone()),
        seed: cfg.seed,
        rollouts: cfg.rollouts,
        source_rollouts: cfg.source_rollouts,
        sequences: cfg.sequences,
        horizon,
        actions: actions_name(cfg.actions).into(),
        backend: cfg.backend.clone(),
        d_t,
        d_s,
        act_dim: session.act_dim(),
    };
    let mut design = None;
    let mut actions_file = None;
    let sequences = match (&resumed, cfg.actions) {
        (Some((p, ck)), actions) => {
            ck.check_matches(p, &fingerprint)?;
            // Regenerated from the seed: must be the checkpoint's, bit for bit.
            if let Some(fresh) = seeded_sequences(actions, cfg.seed, cfg.sequences, horizon, session.act_low(), session.act_high()) {
                if fresh != ck.sequences {
                    return Err(CheckpointError::Mismatch { path: p.clone(), field: "action sequences", checkpoint: "stored sequences".into(), run: "other sequences from the same seed (action bounds differ?)".into() }.into());
                }
            }
            save_actions(cfg, &session, horizon, &ck.sequences, serde_json::Value::Null)?;
            ck.sequences.clone()
        }
        (None, _) => {
            let chosen = fresh_sequences(project, &mut session, cfg, horizon, progress)?;
            design = chosen.design;
            actions_file = chosen.file;
            chosen.sequences
        }
    };
    let per_sim = (cfg.rollouts.max(cfg.source_rollouts) as usize).div_ceil(cfg.sims);
    let plan = SamplingPlan {
        sequences,
        horizon,
        rollouts: cfg.rollouts,
        source_rollouts: cfg.source_rollouts,
        first_rollout: 0,
        chunk_worlds: default_chunk_worlds(horizon, d_t.max(d_s), per_sim, cfg.chunk_worlds, cfg.backend == "warp"),
    };
    let mut sink = LinSink::new(cfg.sequences, horizon, d_t, d_s);
    let (state, todo, carried) = match resumed {
        Some((p, mut ck)) => {
            for a in std::mem::take(&mut ck.accumulators) {
                sink.restore(a.job, a.role.into(), a.acc)?;
            }
            let todo = remaining_chunks(&plan.chunks(), &ck.done, &fingerprint).map_err(|problem| CheckpointError::Corrupt { path: p.clone(), problem })?;
            let carried = CarriedOver { chunks: ck.done.len(), target_samples: ck.target.accumulated, target_rollouts: ck.target.rollouts, source_samples: ck.source.accumulated, resumes: ck.resumes };
            ck.resumes += 1;
            (ck, todo, Some((p, carried)))
        }
        None => {
            let ck = LinCheckpoint {
                fingerprint: fingerprint.clone(),
                sequences: plan.sequences.clone(),
                done: Vec::new(),
                accumulators: Vec::new(),
                target: Accounting::default(),
                source: Accounting::default(),
                sampling_s: 0.0,
                resumes: 0,
            };
            (ck, plan.chunks(), None)
        }
    };
    let (carried_target, carried_source) = (state.target.clone(), state.source.clone());
    // A twin run keeps its target samples in a checkpoint until the map is written, so a
    // twin that fails after the target was sampled loses nothing (`--resume` continues).
    let auto_ck = (cfg.twin.is_some() && cfg.checkpoint.is_none() && cfg.resume.is_none()).then(|| crate::twin::auto_checkpoint_path(&cfg.out));
    let ck_path = cfg.checkpoint.clone().or_else(|| cfg.resume.clone()).or_else(|| auto_ck.clone());
    let policy = ck_path.clone().map(|path| CheckpointPolicy { path, every_chunks: cfg.checkpoint_every, every: cfg.checkpoint_interval });
    let mut ck_sink = CheckpointingSink::new(&mut sink, state, policy).with_probe(probe);
    let sampled = session.sample_chunks(&plan.sequences, horizon, &todo, &mut ck_sink, progress);
    let mut outcome = match sampled {
        Ok(o) => o,
        Err(e) => return Err(ck_sink.take_error().map(CalibrateError::from).unwrap_or(e)),
    };
    // All chunks are in: a crash while fitting resumes without sampling anything.
    ck_sink.write()?;
    let checkpoints_written = ck_sink.writes();
    drop(ck_sink);
    outcome.target.add(&carried_target);
    outcome.source.add(&carried_source);
    outcome.target.check("target (with the checkpoint's)")?;
    outcome.source.check("source (with the checkpoint's)")?;
    let task = session.task().clone();
    drop(session);

    // --- the twin's ridge (free source samples and episodes), then the fit.
    let eq = sink.equations(cfg.sequences, d_s, d_t, cfg.affine)?;
    let (ridge, twin) = match &cfg.twin {
        Some(t) => {
            let run = crate::twin::TwinRun { project, cfg, twin: t, task: &task, sequences: &plan.sequences, horizon, run_sink: &sink, target: &eq, progress };
            let (r, rep) = crate::twin::select_ridge(&run).map_err(|e| {
                let kept = ck_path.as_ref().map(|p| format!("; the target samples are kept in {}: rerun with --resume {} to retry without sampling them again", p.display(), p.display())).unwrap_or_default();
                let what = match e {
                    CalibrateError::Twin(m) => m,
                    other => other.to_string(),
                };
                CalibrateError::Twin(format!("{what}{kept}"))
            })?;
            (r, Some(rep))
        }
        None => (cfg.ridge, None),
    };
    progress.phase("fitting");
    let t_fit = Instant::now();
    let opts = LinFitOptions { affine: cfg.affine, ridge, regress: cfg.regress, free_bias: cfg.free_bias, weights: cfg.weights, ..LinFitOptions::default() };
    let fit = fit_lin(&eq, &opts).map_err(|e| CalibrateError::Fit(e.to_string()))?;
    let fit_s = t_fit.elapsed().as_secs_f64();

    // --- verify against the ground truth, only now that the fit is done.
    let error = ground_truth_error(&fit, &task)?;

    // Throughput is this attempt's: its own samples over its own sampling time.
    let fresh_target = outcome.target.accumulated - carried_target.accumulated;
    let fresh_samples = fresh_target + (outcome.source.accumulated - carried_source.accumulated);
    let mut report = CalibrationReport::lin(cfg, LinRun {
        task: &task,
        d_t,
        d_s,
        horizon,
        fit: &fit,
        fit_s,
        error,
        sampled: outcome,
        fresh: (fresh_samples, fresh_target),
        run_id,
        stale_nodes_cleaned: stale.dead_nodes_cleaned,
        design,
        actions_file,
    });
    report.resumed_from = carried.as_ref().map(|(p, _)| p.display().to_string());
    report.carried_over = carried.map(|(_, c)| c);
    // An automatic twin checkpoint is removed below, so the report does not name it.
    if auto_ck.is_none() {
        report.checkpoint = ck_path.map(|p| p.display().to_string());
        report.checkpoints_written = checkpoints_written;
    }
    report.twin = twin;
    report.save_map(&fit, &cfg.out)?;
    if let Some(p) = &auto_ck {
        // The map holds everything now; the samples' checkpoint was only a safety net.
        let _ = std::fs::remove_file(p);
    }
    Ok(report)
}

/// The registered source task of `cfg`'s target, known before any simulator starts.
fn source_task(project: &Project, cfg: &CalibrateConfig) -> Result<String, CalibrateError> {
    Ok(match (&cfg.target_env, &cfg.source) {
        (Some(_), Some(s)) => s.clone(),
        _ => crate::task::TaskSpec::load(&project.tasks_dir(), &cfg.task)?.source,
    })
}

/// The action sequences of a run, where they came from, and the design search's report.
pub(crate) struct ChosenSequences {
    /// One per sequence, `horizon × act_dim` actions each.
    pub sequences: Vec<Vec<f32>>,
    /// The design search of `ActionPlan::Design`.
    pub design: Option<crate::design::DesignReport>,
    /// The file of `ActionPlan::File`.
    pub file: Option<crate::actions_file::ActionsFileInfo>,
}

/// The action sequences of a run that starts fresh (no checkpoint), by `cfg.actions`, saved
/// to `--save-actions` when asked. Shared by the fixed-budget, the anytime and the MLP
/// calibration.
pub(crate) fn fresh_sequences(project: &Project, session: &mut Session, cfg: &CalibrateConfig, horizon: usize, progress: &dyn Progress) -> Result<ChosenSequences, CalibrateError> {
    let (sequences, design, file) = match cfg.actions {
        plan @ (ActionPlan::Random | ActionPlan::Extreme | ActionPlan::Mixed) => {
            (seeded_sequences(plan, cfg.seed, cfg.sequences, horizon, session.act_low(), session.act_high()).expect("a seeded plan"), None, None)
        }
        ActionPlan::Source => {
            progress.phase("source policy rollouts");
            (session.policy_sequences(cfg.sequences, horizon)?, None, None)
        }
        ActionPlan::Design => {
            let policy = match cfg.design.criterion {
                lumos_stats::criterion::Criterion::Policy => Some(crate::design::policy_moment(&project.models().join(&session.task().source), session.d_s(), cfg.affine)?),
                _ => None,
            };
            let (seqs, report) = crate::design::design_sequences(session, &cfg.design, cfg.seed, cfg.sequences, horizon, cfg.affine, policy, progress)?;
            (seqs, Some(report), None)
        }
        ActionPlan::File => {
            let path = cfg.actions_from.as_deref().ok_or_else(|| CalibrateError::Config("--actions file needs --actions-from PATH".into()))?;
            let (seqs, f) = sequences_from_file(path, "--actions-from", cfg, session, horizon)?;
            (seqs, None, Some(f.info(path)))
        }
    };
    let chosen = ChosenSequences { sequences, design, file };
    save_actions(cfg, session, horizon, &chosen.sequences, chosen.design_value())?;
    Ok(chosen)
}

impl ChosenSequences {
    /// The design report an action-plan file of these sequences carries: this run's
    /// search, or the one its file carried, or null.
    pub(crate) fn design_value(&self) -> serde_json::Value {
        match (&self.design, &self.file) {
            (Some(d), _) => serde_json::to_value(d).unwrap_or_default(),
            (None, Some(f)) => f.design.clone(),
            _ => serde_json::Value::Null,
        }
    }
}

/// The sequences of the action-plan file at `path`, checked against this run (its source
/// task, horizon, `--sequences` and action bounds), and the file; `flag` names the setting
/// that gave the path in an error.
pub(crate) fn sequences_from_file(path: &Path, flag: &str, cfg: &CalibrateConfig, session: &Session, horizon: usize) -> Result<(Vec<Vec<f32>>, crate::actions_file::ActionsFile), CalibrateError> {
    let err = |e: crate::actions_file::ActionsFileError| CalibrateError::Actions(format!("{flag}: {e}"));
    let f = crate::actions_file::ActionsFile::load(path).map_err(err)?;
    let seqs = f.sequences_for(path, &session.task().source, horizon, cfg.sequences, session.act_low(), session.act_high()).map_err(err)?;
    Ok((seqs, f))
}

/// Writes `--save-actions` (`design`: the design report the file carries, or null).
pub(crate) fn save_actions(cfg: &CalibrateConfig, session: &Session, horizon: usize, sequences: &[Vec<f32>], design: serde_json::Value) -> Result<(), CalibrateError> {
    match &cfg.save_actions {
        Some(path) => write_actions(path, "--save-actions", cfg, session, horizon, sequences, design),
        None => Ok(()),
    }
}

/// Writes the action-plan file of this run's `sequences` to `path` (`flag` names the
/// setting that asked for it in an error).
pub(crate) fn write_actions(path: &Path, flag: &str, cfg: &CalibrateConfig, session: &Session, horizon: usize, sequences: &[Vec<f32>], design: serde_json::Value) -> Result<(), CalibrateError> {
    let t = session.task();
    let f = crate::actions_file::ActionsFile::new(&t.source, &t.label, horizon, session.act_low(), session.act_high(), cfg.actions.name(), cfg.seed, design, sequences.to_vec());
    f.save(path).map_err(|e| CalibrateError::Actions(format!("{flag}: {e}")))
}

pub(crate) fn actions_name(a: ActionPlan) -> &'static str {
    a.name()
}
