//! Designed open-loop action sequences (`lumos calibrate --actions design`).
//!
//! LUMOS-LIN needs sequences whose feature-sum equations identify the undo map well: the
//! fit inverts `Sigma = X^T X / N` (rows of `X`: the target feature sums `psihat^T_h`, plus
//! `h` in affine mode), and its error scales with `1 / lambda_min(Sigma)`. The paper leaves
//! finding such sequences open. This module searches for them **in the source task only**
//! (source rollouts are free; no target sample is spent, and the task's ground-truth
//! transformation is never read): it scores candidates by a criterion of the *source*
//! design `Sigma_S` (rows `psihat^S_h`, plus `h`) with [`lumos_stats::criterion`].
//!
//! Why the source design stands in for the target's: for an invertible linear transform
//! `phi_T = M phi_S + c`, every target row is `(psi^T_h, h) = (psi^S_h, h) G^T` with the
//! block matrix `G = [[M, c], [0, 1]]`, so `Sigma_T = G Sigma_S G^T` and
//! `lambda_min(Sigma_T) >= sigma_min(G)^2 lambda_min(Sigma_S)`: a design that is good on
//! the source is good on the target up to the transform's conditioning (exactly as good
//! for a rotation). docs/DESIGN_ACTIONS.md has the argument and its limits.
//!
//! The search is greedy over sequences and a cross-entropy method (CEM) within each: for
//! sequence `j` it keeps the sequences `0..j` already chosen, draws a population of
//! candidates from a per-entry Gaussian clipped to the action bounds, scores each stacked
//! with the chosen ones, and moves the Gaussian towards the elite. The seeded random
//! sequence of `--actions random` is the first incumbent of every slot, so the result
//! never scores below it on the search's own evaluations.
//!
//! [`DesignSearch::Pool`] (`--design-search pool`, the default for LUMOS) is for the
//! hundreds of short sequences of the MLP method: a pool of seeded random sequences is
//! evaluated once, and sequences are added greedily, each the candidate that scores best
//! stacked with those already chosen. The stack is a `p x p` QR factor
//! ([`CompressedDesign`]), so every score is one small SVD. For LUMOS the criterion scores
//! LUMOS-LIN's design matrix: the equations of the residual network's affine skip, which
//! every component of the map goes through.
//!
//! With [`DesignStart::Source`] (`--design-start source`) the search is anchored at the
//! source policy's own sequences instead: they are the incumbents, and each slot's
//! Gaussian starts at its anchor with a small spread (`--design-spread`). Why: on the Ant
//! the designs that win on the source criterion from a random start lose to the paper's
//! source-anchored sequences in the closed loop (docs/DESIGN_ACTIONS.md), since those visit
//! the states the policy will visit; a local search keeps that and improves the
//! criterion. Every candidate rollout runs on
//! the real simulators through [`Session::sample_chunks`], with rollout indices far above
//! the calibration's, so the design never sees the initial states it is calibrated on.

use std::time::Instant;

use lumos_stats::accumulate::{BatchOutcome, StepAccumulator};
use lumos_stats::criterion::{moment_from_mean_var, CompressedDesign, Criterion, Score};
use lumos_stats::fit::Equations;
use lumos_wire::Role;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::actions::random_sequences;
use crate::calibrate::CalibrateError;
use crate::sampler::{default_chunk_worlds, AddOutcome, ChunkMeta, ChunkSink, Progress, ProgressState, SamplingPlan, Session, SinkError};

/// First rollout index of the design's source rollouts: far above any calibration's
/// (`0..source_rollouts`), so design and calibration never share an initial state.
pub const DESIGN_ROLLOUT_BASE: u64 = 1 << 40;

/// Fraction of a generation kept as its elite.
const ELITE_FRACTION: f64 = 0.25;
/// How far the sampling distribution moves to the elite's per generation (CEM smoothing:
/// a full step collapses the spread after a few noisy generations).
const SMOOTHING: f64 = 0.7;
/// Smallest spread per entry, as a fraction of the action range, so the search keeps
/// exploring instead of collapsing on a noisy early winner.
const MIN_STD_FRACTION: f64 = 0.05;

/// Most candidates a pool search holds: every one is kept with its feature sums and scored
/// at every pick, so a budget far beyond this is a mistake, not a bigger search.
const MAX_POOL: u64 = 100_000;

/// Where the search starts (`--design-start`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DesignStart {
    /// From the seeded random sequences of `--actions random`, with a wide spread.
    Random,
    /// From one rollout of the source policy per sequence (`--actions source`'s
    /// sequences), with a small spread; needs a shipped source policy.
    Source,
}

impl DesignStart {
    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            DesignStart::Random => "random",
            DesignStart::Source => "source",
        }
    }

    /// The start of a command-line or config name.
    pub fn parse(name: &str) -> Option<DesignStart> {
        [DesignStart::Random, DesignStart::Source].into_iter().find(|s| s.name() == name)
    }

    /// The initial spread per entry, as a fraction of the action range, when
    /// `--design-spread` is not given: half the range from a random start (the whole box
    /// is in play), 2 % from the policy's sequences. Why so small: on RotatedAnt a spread
    /// of 0.1 already lifts the design to the open-loop maximum rank and loses the
    /// policy's directions (it deploys below the anchor), 0.02 keeps them and deploys above
    /// it (docs/DESIGN_ACTIONS.md, session 15).
    pub fn default_spread(self) -> f64 {
        match self {
            DesignStart::Random => 0.5,
            DesignStart::Source => 0.02,
        }
    }
}

/// How the search picks the sequences (`--design-search`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DesignSearch {
    /// Greedy over sequences, a cross-entropy search within each: for LUMOS-LIN's few
    /// long sequences, where each slot is worth many candidate evaluations.
    Cem,
    /// Greedy selection from a pool of seeded random sequences: the pool is evaluated
    /// once (`--design-budget / --design-rollouts` candidates, the first `--sequences` of
    /// them the very sequences of `--actions random`), then sequences are added one at a
    /// time, each the candidate that scores best stacked with those already chosen. For
    /// the hundreds of short sequences of LUMOS (`--method mlp`), where a CEM per slot
    /// would cost hundreds of generations.
    Pool,
}

impl DesignSearch {
    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            DesignSearch::Cem => "cem",
            DesignSearch::Pool => "pool",
        }
    }

    /// The search of a command-line or config name.
    pub fn parse(name: &str) -> Option<DesignSearch> {
        [DesignSearch::Cem, DesignSearch::Pool].into_iter().find(|s| s.name() == name)
    }
}

/// How the design search runs (the `--design-*` flags).
#[derive(Debug, Clone, PartialEq)]
pub struct DesignConfig {
    /// What is maximised.
    pub criterion: Criterion,
    /// Source rollouts the search may spend, baseline evaluation included.
    pub budget_rollouts: u64,
    /// Wall-clock cap of the search in seconds (`None`: the rollout budget only).
    pub budget_secs: Option<f64>,
    /// Candidates per CEM generation.
    pub population: usize,
    /// Source rollouts per candidate (the feature sums are their means).
    pub rollouts_per_candidate: u64,
    /// Where each sequence's search starts.
    pub start: DesignStart,
    /// Initial spread per entry as a fraction of the action range (`None`: the start's
    /// [`DesignStart::default_spread`]).
    pub spread: Option<f64>,
    /// How the sequences are searched.
    pub search: DesignSearch,
}

impl Default for DesignConfig {
    fn default() -> Self {
        DesignConfig { criterion: Criterion::MinEig, budget_rollouts: 4096, budget_secs: None, population: 16, rollouts_per_candidate: 8, start: DesignStart::Random, spread: None, search: DesignSearch::Cem }
    }
}

impl DesignConfig {
    /// Source rollouts of one generation of one sequence.
    pub fn generation_cost(&self) -> u64 {
        self.population as u64 * self.rollouts_per_candidate
    }

    /// Candidates of the baseline evaluation of one sequence: the random sequence, and
    /// the policy's anchor too from a source start.
    pub fn baseline_candidates(&self) -> u64 {
        if self.start == DesignStart::Source { 2 } else { 1 }
    }

    /// Source rollouts of the baseline evaluation of one sequence.
    pub fn baseline_cost(&self) -> u64 {
        self.rollouts_per_candidate * self.baseline_candidates()
    }

    /// Candidates of a pool search of `sequences` slots: as many as the budget evaluates,
    /// less the seeded random plan that a pool of policy sequences also scores as a baseline.
    pub fn pool_size(&self, sequences: usize) -> u64 {
        let all = self.budget_rollouts / self.rollouts_per_candidate.max(1);
        match self.start {
            DesignStart::Random => all,
            DesignStart::Source => all.saturating_sub(sequences as u64),
        }
    }

    /// The initial spread in effect.
    pub fn spread(&self) -> f64 {
        self.spread.unwrap_or(self.start.default_spread())
    }

    /// Checks ranges, and that the budget buys the baseline evaluation plus at least one
    /// generation per sequence (a budget that cannot search is a mistake, not a design).
    pub fn validate(&self, sequences: usize) -> Result<(), CalibrateError> {
        let bad = |m: String| Err(CalibrateError::Config(m));
        if !(2..=4096).contains(&self.population) {
            return bad(format!("--design-population must be in 2..=4096, got {}", self.population));
        }
        if !(1..=100_000).contains(&self.rollouts_per_candidate) {
            return bad(format!("--design-rollouts must be in 1..=100000, got {}", self.rollouts_per_candidate));
        }
        if self.criterion.needs_noise() && self.rollouts_per_candidate < 2 {
            return bad(format!("--design-criterion {} estimates noise from the spread over rollouts: --design-rollouts must be at least 2", self.criterion.name()));
        }
        if let Some(s) = self.budget_secs {
            if !(s > 0.0 && s <= 86_400.0) {
                return bad(format!("--design-secs must be in (0, 86400], got {s}"));
            }
        }
        if let Some(f) = self.spread {
            if !(f > 0.0 && f <= 1.0) {
                return bad(format!("--design-spread must be in (0, 1] (a fraction of the action range), got {f}"));
            }
        }
        if self.search == DesignSearch::Pool {
            if self.spread.is_some() {
                return bad("--design-spread is for --design-search cem (a pool search draws whole sequences: uniform random ones, or the source policy's with --design-start source)".into());
            }
            let pool = self.pool_size(sequences);
            if pool > MAX_POOL {
                return bad(format!(
                    "--design-budget {} source rollouts at {} per candidate is a pool of {pool} candidates; at most {MAX_POOL} are held and scored",
                    self.budget_rollouts, self.rollouts_per_candidate
                ));
            }
            if pool <= sequences as u64 {
                // A pool of policy sequences also evaluates the random plan, `sequences` more candidates.
                let baseline = if self.start == DesignStart::Source { sequences as u64 } else { 0 };
                return bad(format!(
                    "--design-budget {} source rollouts at {} per candidate is a pool of {pool} candidates, which leaves nothing to choose for {sequences} sequence(s): give a budget above {}",
                    self.budget_rollouts,
                    self.rollouts_per_candidate,
                    (sequences as u64 + 1 + baseline) * self.rollouts_per_candidate - 1
                ));
            }
            return Ok(());
        }
        let need = sequences as u64 * (self.baseline_cost() + self.generation_cost());
        if self.budget_rollouts < need {
            return bad(format!(
                "--design-budget {} source rollouts is below one generation: {sequences} sequence(s) x ({} baseline + {} population x {} rollouts) = {need}",
                self.budget_rollouts,
                self.baseline_cost(),
                self.population,
                self.rollouts_per_candidate
            ));
        }
        Ok(())
    }
}

/// What the design search did (part of the calibration report as `design`). Its rollouts
/// are source rollouts, reported here and not in the calibration's target or source counts.
#[derive(Debug, Clone, Serialize)]
pub struct DesignReport {
    /// `min-eig`, `logdet`, `snr` or `policy`.
    pub criterion: String,
    /// `cem` or `pool`.
    pub search: String,
    /// The source-rollout budget given.
    pub budget_rollouts: u64,
    /// The wall-clock cap given.
    pub budget_secs: Option<f64>,
    /// Source rollouts spent by the search (the design cost).
    pub source_rollouts: u64,
    /// Source samples (observations) spent by the search.
    pub source_samples: u64,
    /// Target samples spent by the search: always 0, the design runs on the source only.
    pub target_samples: u64,
    /// CEM generations run, over all sequences (0 for a pool search).
    pub generations: usize,
    /// Candidate sequences scored, baseline included (a pool search: the pool's size).
    pub candidates: usize,
    /// A pool search: how many of the chosen sequences are among the first `--sequences`
    /// of the pool, i.e. also in `--actions random`'s plan (from a source start, in
    /// `--actions source`'s).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kept_random: Option<usize>,
    /// Candidates per generation.
    pub population: usize,
    /// Source rollouts per candidate.
    pub rollouts_per_candidate: u64,
    /// Why the search stopped: `budget` (rollouts) or `time`.
    pub stopped_by: String,
    /// Seconds the search took.
    pub seconds: f64,
    /// Where the search started: `random` or `source` (the policy's sequences).
    pub start: String,
    /// The initial spread per entry, as a fraction of the action range.
    pub spread: f64,
    /// The seeded random sequences (`--actions random`, same seed) on the source design.
    pub random: Score,
    /// The source policy's sequences (the anchors) on the source design; only from a
    /// source start.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<Score>,
    /// The designed sequences on the source design (their search evaluations).
    pub designed: Score,
    /// Simulators that died during the search (their work was re-issued).
    pub dead_simulators: Vec<String>,
    /// For `policy`: the file of the source policy's state statistics weighed with.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy_statistics: Option<String>,
}

/// The second moment of the source policy's states that [`Criterion::Policy`] weighs
/// with, from the observation-normalisation statistics the policy was trained with
/// (`<source model dir>/obs_norm.json`: running `mean` and `var` of its observations over
/// training, so of the states it learned to visit). Source-side data only.
pub fn policy_moment(source_dir: &std::path::Path, d_s: usize, affine: bool) -> Result<(Vec<f64>, String), CalibrateError> {
    #[derive(serde::Deserialize)]
    struct ObsNorm {
        mean: Vec<f64>,
        var: Vec<f64>,
    }
    let path = source_dir.join("obs_norm.json");
    let shown = path.display().to_string();
    let bad = |m: String| CalibrateError::Config(format!("--design-criterion policy: {shown}: {m}"));
    let text = std::fs::read_to_string(&path).map_err(|e| bad(format!("cannot read the source policy's observation statistics ({e})")))?;
    let n: ObsNorm = serde_json::from_str(&text).map_err(|e| bad(format!("not observation statistics with `mean` and `var` ({e})")))?;
    if n.mean.len() != d_s {
        return Err(bad(format!("`mean` has {} values, the source task observes {d_s}", n.mean.len())));
    }
    let c = moment_from_mean_var(&n.mean, &n.var, affine).map_err(|e| bad(e.to_string()))?;
    Ok((c, shown))
}

/// [`Criterion::Policy`] was asked for without the moment of [`policy_moment`].
fn missing_policy_statistics() -> CalibrateError {
    CalibrateError::Config("design: --design-criterion policy needs the source policy's state statistics".into())
}

/// Renames the sampler's "sampling" phase, so a progress bar shows that the design runs.
struct DesignProgress<'a>(&'a dyn Progress);

impl Progress for DesignProgress<'_> {
    fn update(&self, s: ProgressState) {
        self.0.update(s)
    }
    fn phase(&self, name: &str) {
        self.0.phase(if name == "sampling" { "designing actions" } else { name })
    }
}

/// Per-rollout noise of one candidate's feature sums: the scatter
/// `sum_h sum_w (psi_hw - mean_h)(psi_hw - mean_h)^T` pooled over chunks (`d x d`,
/// row-major) and its degrees of freedom (rollouts minus one per chunk).
#[derive(Clone)]
struct Noise {
    scatter: Vec<f64>,
    dof: u64,
}

impl Noise {
    /// `sum_h Cov_h(psi)`, the candidate's contribution to the stacked rows' noise.
    fn covariance_sum(&self) -> Option<Vec<f64>> {
        (self.dof > 0).then(|| self.scatter.iter().map(|v| v / self.dof as f64).collect())
    }
}

/// Per-candidate source statistics of one evaluation round; with `noise`, also the
/// spread of the per-rollout feature sums that the noise criteria ([`Criterion::needs_noise`]) weigh against.
struct SourceSink {
    acc: Vec<StepAccumulator>,
    noise: Option<Vec<Noise>>,
}

/// A chunk's statistics while its batches arrive; `raw` (`[step][world][dim]`) only when
/// the noise is measured.
struct Part {
    acc: StepAccumulator,
    raw: Option<Vec<f32>>,
}

impl ChunkSink for SourceSink {
    type Partial = Part;
    fn begin(&mut self, meta: &ChunkMeta) -> Part {
        let raw = self.noise.is_some().then(|| vec![0.0; meta.horizon * meta.worlds * meta.dim]);
        Part { acc: StepAccumulator::new(meta.horizon, meta.dim), raw }
    }
    fn add(&mut self, part: &mut Part, meta: &ChunkMeta, step_begin: usize, num_steps: usize, obs: &[f32]) -> Result<AddOutcome, SinkError> {
        match part.acc.add_batch(step_begin, num_steps, meta.worlds, obs) {
            Ok(BatchOutcome::Accepted { .. }) => {
                if let Some(raw) = &mut part.raw {
                    let at = step_begin * meta.worlds * meta.dim;
                    raw[at..at + obs.len()].copy_from_slice(obs);
                }
                Ok(AddOutcome::Accepted)
            }
            Ok(BatchOutcome::Rejected { .. }) => Ok(AddOutcome::NonFinite),
            Err(e) => Err(SinkError(e.to_string())),
        }
    }
    fn commit(&mut self, part: Part, meta: &ChunkMeta) -> Result<(), SinkError> {
        if meta.role != Role::Source {
            return Err(SinkError(format!("design round received a {:?} chunk; it samples the source only", meta.role)));
        }
        let (n, d) = (meta.worlds, meta.dim);
        // A chunk with a diverged step range has no usable per-rollout sums; its means are
        // still summed (or rejected) by the accumulator as in a calibration.
        let complete = part.acc.counts().iter().all(|&c| c == n as u64);
        if let (Some(noise), Some(raw), true) = (&mut self.noise, &part.raw, complete && n > 1) {
            let nz = noise.get_mut(meta.job).ok_or_else(|| SinkError(format!("no candidate {}", meta.job)))?;
            let mut psi = vec![0.0f64; n * d];
            for t in 0..meta.horizon {
                for (k, p) in psi.iter_mut().enumerate() {
                    *p += f64::from(raw[t * n * d + k]);
                }
                let mean: Vec<f64> = (0..d).map(|i| (0..n).map(|w| psi[w * d + i]).sum::<f64>() / n as f64).collect();
                for w in 0..n {
                    for i in 0..d {
                        let di = psi[w * d + i] - mean[i];
                        for j in 0..d {
                            nz.scatter[i * d + j] += di * (psi[w * d + j] - mean[j]);
                        }
                    }
                }
            }
            nz.dof += n as u64 - 1;
        }
        self.acc.get_mut(meta.job).ok_or_else(|| SinkError(format!("no candidate {}", meta.job)))?.merge(&part.acc).map_err(|e| SinkError(e.to_string()))
    }
}

/// What the search knows of one evaluated candidate: its mean source feature sums
/// (`horizon x d_s`) and, for the noise criteria ([`Criterion::needs_noise`]), `sum_h Cov_h` of its per-rollout sums
/// (`d_s x d_s`).
#[derive(Clone)]
pub struct Evaluated {
    /// Mean feature sums, row-major `horizon x d_s`.
    pub sums: Vec<f64>,
    /// `sum_h Cov_h(psi)`, row-major `d_s x d_s` (the noise criteria only).
    pub noise: Option<Vec<f64>>,
}

impl Evaluated {
    /// This candidate's design rows (`horizon` rows of `(psi_h, h)`, `h` in affine mode)
    /// and its noise embedded in the `p x p` of a design row. The source sums stand on
    /// both sides of the equations; only the design matrix is scored, so the left side is
    /// a placeholder of the right shape.
    fn design(&self, d_s: usize, affine: bool) -> Result<(CompressedDesign, Vec<f64>), CalibrateError> {
        let p = d_s + usize::from(affine);
        let mut eq = Equations::new(d_s, d_s, affine);
        eq.push_job(&self.sums, &self.sums).map_err(design_err)?;
        let mut omega = vec![0.0; p * p];
        if let Some(n) = &self.noise {
            // The affine column h is the same in every rollout: no noise there.
            for i in 0..d_s {
                omega[i * p..i * p + d_s].copy_from_slice(&n[i * d_s..(i + 1) * d_s]);
            }
        }
        Ok((CompressedDesign::from_rows(eq.design_matrix(), p).map_err(design_err)?, omega))
    }
}

/// One candidate's evaluation; `None` when every rollout of some step diverged (a
/// candidate the search must not pick).
type Sums = Option<Evaluated>;

/// Scores the stack of `chosen` plus `extra` as a source design; a diverged member makes
/// the stack the worst score.
pub fn stack_score(chosen: &[Evaluated], extra: Option<&Evaluated>, d_s: usize, affine: bool, criterion: Criterion, moment: Option<&[f64]>) -> Result<Score, CalibrateError> {
    let p = d_s + usize::from(affine);
    let mut stack = CompressedDesign::empty(p);
    let mut omega = vec![0.0; p * p];
    for ev in chosen.iter().chain(extra) {
        let (rows, om) = ev.design(d_s, affine)?;
        stack = stack.stacked(&rows).map_err(design_err)?;
        omega.iter_mut().zip(&om).for_each(|(a, b)| *a += b);
    }
    score_stack(&stack, &omega, criterion, moment)
}

/// `stack` under `criterion`, with `omega_sum` the summed noise of its candidates (used by
/// the noise criteria, averaged over the stack's equations).
fn score_stack(stack: &CompressedDesign, omega_sum: &[f64], criterion: Criterion, moment: Option<&[f64]>) -> Result<Score, CalibrateError> {
    if criterion == Criterion::Policy && moment.is_none() {
        return Err(missing_policy_statistics());
    }
    let rcond = lumos_stats::fit::LinFitOptions::default().rcond;
    let rows = stack.equations().max(1) as f64;
    let noise: Option<Vec<f64>> = criterion.needs_noise().then(|| omega_sum.iter().map(|v| v / rows).collect());
    stack.score(criterion, noise.as_deref(), moment, rcond).map_err(design_err)
}

fn design_err(e: lumos_stats::fit::FitError) -> CalibrateError {
    CalibrateError::Fit(format!("design: {e}"))
}

struct Evaluator<'s, 'p> {
    session: &'s mut Session,
    progress: DesignProgress<'p>,
    horizon: usize,
    rollouts: u64,
    noise: bool,
    next_rollout: u64,
    spent_rollouts: u64,
    spent_samples: u64,
    dead: Vec<String>,
}

impl Evaluator<'_, '_> {
    /// Runs `rollouts` source rollouts of every candidate and returns their feature sums.
    fn eval(&mut self, candidates: &[Vec<f32>]) -> Result<Vec<Sums>, CalibrateError> {
        let d_s = self.session.d_s();
        let per_sim = (candidates.len() * self.rollouts as usize).div_ceil(self.session.sims().max(1));
        let plan = SamplingPlan {
            sequences: candidates.to_vec(),
            horizon: self.horizon,
            rollouts: 0,
            source_rollouts: self.rollouts,
            first_rollout: self.next_rollout,
            chunk_worlds: default_chunk_worlds(self.horizon, d_s, per_sim, None, false), // candidates are a few rollouts each: small chunks on any backend
        };
        // Fresh initial states every round: a candidate is not scored on the draws that
        // happened to favour an earlier one.
        self.next_rollout += self.rollouts;
        let noise = self.noise.then(|| vec![Noise { scatter: vec![0.0; d_s * d_s], dof: 0 }; candidates.len()]);
        let mut sink = SourceSink { acc: (0..candidates.len()).map(|_| StepAccumulator::new(self.horizon, d_s)).collect(), noise };
        let out = self.session.sample(&plan, &mut sink, &self.progress)?;
        self.spent_rollouts += out.source.rollouts;
        self.spent_samples += out.source.accumulated;
        self.dead.extend(out.dead);
        let noise = sink.noise;
        Ok(sink
            .acc
            .iter()
            .enumerate()
            .map(|(i, a)| {
                let sums = a.feature_sums().ok()?;
                match &noise {
                    // A noise criterion without a noise estimate (every chunk diverged somewhere) is no
                    // candidate at all.
                    Some(n) => Some(Evaluated { sums, noise: Some(n[i].covariance_sum()?) }),
                    None => Some(Evaluated { sums, noise: None }),
                }
            })
            .collect())
    }
}

/// Designs `count` sequences of `horizon` observations on the source task of `session`
/// (row-major `horizon x act_dim` each, as [`random_sequences`] makes them).
/// `policy` is the second moment of [`policy_moment`] and the file it came from; it is
/// required for [`Criterion::Policy`] and ignored otherwise. From [`DesignStart::Source`]
/// the anchors are [`Session::policy_sequences`] of this session.
#[allow(clippy::too_many_arguments)]
pub fn design_sequences(
    session: &mut Session,
    cfg: &DesignConfig,
    seed: u64,
    count: usize,
    horizon: usize,
    affine: bool,
    policy: Option<(Vec<f64>, String)>,
    progress: &dyn Progress,
) -> Result<(Vec<Vec<f32>>, DesignReport), CalibrateError> {
    cfg.validate(count)?;
    // Every score on one thread: the search's own threads do the parallel part, and a
    // design then does not depend on the core count (lumos_stats::criterion::SequentialLinalg).
    let _sequential = lumos_stats::criterion::SequentialLinalg::enter();
    let (moment, policy_statistics) = match (cfg.criterion, policy) {
        (Criterion::Policy, Some((c, from))) => (Some(c), Some(from)),
        (Criterion::Policy, None) => return Err(missing_policy_statistics()),
        _ => (None, None),
    };
    let moment = moment.as_deref();
    let t0 = Instant::now();
    let (low, high) = (session.act_low().to_vec(), session.act_high().to_vec());
    let d_s = session.d_s();
    let act = low.len();
    let len = horizon * act;
    let crit = cfg.criterion;
    let mut ev = Evaluator { session, progress: DesignProgress(progress), horizon, rollouts: cfg.rollouts_per_candidate, noise: cfg.criterion.needs_noise(), next_rollout: DESIGN_ROLLOUT_BASE, spent_rollouts: 0, spent_samples: 0, dead: Vec::new() };
    if cfg.search == DesignSearch::Pool {
        return pool_design(&mut ev, cfg, seed, count, affine, moment, policy_statistics, t0);
    }

    // The baseline: the very sequences `--actions random` would use with this seed.
    let random = random_sequences(seed, count, horizon, &low, &high);
    let random_sums = ev.eval(&random)?;
    let stacked = |sums: &[Option<Evaluated>]| -> Result<Score, CalibrateError> {
        match sums.iter().cloned().collect::<Option<Vec<_>>>() {
            Some(all) => stack_score(&all, None, d_s, affine, crit, moment),
            None => Ok(Score::worst(d_s + usize::from(affine))),
        }
    };
    let random_score = stacked(&random_sums)?;
    // The incumbents: the random sequences, or the policy's from a source start.
    let (starts, start_sums, source_score) = match cfg.start {
        DesignStart::Source => {
            progress.phase("source policy rollouts");
            let a = ev.session.policy_sequences(count, horizon)?;
            let sums = ev.eval(&a)?;
            let sc = stacked(&sums)?;
            (a, sums, Some(sc))
        }
        DesignStart::Random => (random, random_sums, None),
    };
    let spread = cfg.spread();
    let min_std = MIN_STD_FRACTION.min(spread);

    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xDE51_6000_0000_0000);
    let slot_budget = (cfg.budget_rollouts - ev.spent_rollouts) / count as u64;
    let mut chosen: Vec<Vec<f32>> = Vec::with_capacity(count);
    let mut chosen_sums: Vec<Evaluated> = Vec::with_capacity(count);
    let (mut generations, mut candidates) = (0usize, count * cfg.baseline_candidates() as usize);
    let mut stopped_by = "budget";
    let mut best_score = Score::worst(d_s + usize::from(affine));
    for slot in 0..count {
        // Incumbent: this slot's start sequence, already evaluated.
        let (mut best, mut best_sums) = (starts[slot].clone(), start_sums[slot].clone());
        best_score = match &best_sums {
            Some(s) => stack_score(&chosen_sums, Some(s), d_s, affine, crit, moment)?,
            None => Score::worst(d_s + usize::from(affine)),
        };
        // From a random start the Gaussian is centred in the box (the random incumbent is
        // one draw of the uniform law, not a centre); from a source start, on the anchor.
        let mut mean: Vec<f64> = match cfg.start {
            DesignStart::Random => (0..len).map(|k| 0.5 * f64::from(low[k % act] + high[k % act])).collect(),
            DesignStart::Source => starts[slot].iter().map(|&a| f64::from(a)).collect(),
        };
        let range: Vec<f64> = (0..len).map(|k| f64::from(high[k % act] - low[k % act])).collect();
        let mut std: Vec<f64> = range.iter().map(|r| spread * r).collect();
        let mut spent = 0u64;
        while spent + cfg.generation_cost() <= slot_budget {
            // Later slots get their generation even when time runs out mid-way, so that
            // every sequence is at least the random incumbent plus one generation.
            if cfg.budget_secs.is_some_and(|s| t0.elapsed().as_secs_f64() > s) && spent > 0 {
                stopped_by = "time";
                break;
            }
            let pop: Vec<Vec<f32>> = (0..cfg.population)
                .map(|_| {
                    (0..len)
                        .map(|k| {
                            let z: f64 = gaussian(&mut rng);
                            (mean[k] + std[k] * z).clamp(f64::from(low[k % act]), f64::from(high[k % act])) as f32
                        })
                        .collect()
                })
                .collect();
            let sums = ev.eval(&pop)?;
            spent += cfg.generation_cost();
            generations += 1;
            candidates += pop.len();
            let mut scored: Vec<(usize, Score)> = Vec::with_capacity(pop.len());
            for (i, s) in sums.iter().enumerate() {
                let sc = match s {
                    Some(s) => stack_score(&chosen_sums, Some(s), d_s, affine, crit, moment)?,
                    None => Score::worst(d_s + usize::from(affine)),
                };
                scored.push((i, sc));
            }
            scored.sort_by(|a, b| b.1.cmp_better(&a.1));
            if scored[0].1.cmp_better(&best_score).is_gt() {
                best_score = scored[0].1;
                best = pop[scored[0].0].clone();
                best_sums = sums[scored[0].0].clone();
            }
            let elite = ((cfg.population as f64 * ELITE_FRACTION).ceil() as usize).clamp(1, cfg.population);
            for k in 0..len {
                let vals: Vec<f64> = scored[..elite].iter().map(|(i, _)| f64::from(pop[*i][k])).collect();
                let m = vals.iter().sum::<f64>() / elite as f64;
                let v = vals.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / elite as f64;
                mean[k] = SMOOTHING * m + (1.0 - SMOOTHING) * mean[k];
                std[k] = (SMOOTHING * v.sqrt() + (1.0 - SMOOTHING) * std[k]).max(min_std * range[k]);
            }
        }
        let Some(sums) = best_sums else {
            return Err(CalibrateError::Actions(format!("design: every candidate of sequence {slot} diverged on the source (non-finite observations)")));
        };
        chosen.push(best);
        chosen_sums.push(sums);
    }
    let report = DesignReport {
        criterion: crit.name().into(),
        search: cfg.search.name().into(),
        kept_random: None,
        budget_rollouts: cfg.budget_rollouts,
        budget_secs: cfg.budget_secs,
        source_rollouts: ev.spent_rollouts,
        source_samples: ev.spent_samples,
        target_samples: 0,
        generations,
        candidates,
        population: cfg.population,
        rollouts_per_candidate: cfg.rollouts_per_candidate,
        stopped_by: stopped_by.into(),
        seconds: t0.elapsed().as_secs_f64(),
        start: cfg.start.name().into(),
        spread,
        random: random_score,
        source: source_score,
        designed: best_score,
        dead_simulators: ev.dead,
        policy_statistics,
    };
    Ok((chosen, report))
}

/// A usable pool candidate: its compressed design rows and its rows' noise moment.
type PoolRow = Option<(CompressedDesign, Vec<f64>)>;

/// The unpicked candidate that scores best stacked with `stack`, and its score: the first
/// of the best in pool order, exactly what one scan in pool order finds, on `threads`
/// threads. Why threads: the scores are independent, and on the Ant (106 unknowns) one
/// costs a few ms, so a 500-sequence design is ~10^6 of them; the simulators are idle
/// meanwhile. Each thread scans a contiguous block and the blocks are merged in order, so
/// the pick (and the design) does not depend on the thread count.
fn best_candidate(
    rows: &[PoolRow],
    taken: &[bool],
    stack: &CompressedDesign,
    omega_sum: &[f64],
    crit: Criterion,
    moment: Option<&[f64]>,
    threads: usize,
) -> Result<Option<(usize, Score)>, CalibrateError> {
    let scan = |from: usize, to: usize| -> Result<Option<(usize, Score)>, CalibrateError> {
        let mut best: Option<(usize, Score)> = None;
        for i in from..to {
            let Some((x, om)) = &rows[i] else { continue };
            if taken[i] {
                continue;
            }
            let cand = stack.stacked(x).map_err(design_err)?;
            let omega: Vec<f64> = omega_sum.iter().zip(om).map(|(a, b)| a + b).collect();
            let sc = score_stack(&cand, &omega, crit, moment)?;
            if best.as_ref().is_none_or(|(_, b)| sc.cmp_better(b).is_gt()) {
                best = Some((i, sc));
            }
        }
        Ok(best)
    };
    let open = taken.iter().filter(|t| !**t).count();
    // Below a few candidates per thread the spawns cost more than they save.
    let threads = threads.clamp(1, open.div_ceil(8).max(1));
    if threads == 1 {
        return scan(0, rows.len());
    }
    let block = rows.len().div_ceil(threads);
    let blocks: Vec<Result<Option<(usize, Score)>, CalibrateError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let (from, to) = ((t * block).min(rows.len()), ((t + 1) * block).min(rows.len()));
                scope.spawn(move || scan(from, to))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect()
    });
    let mut best: Option<(usize, Score)> = None;
    for b in blocks {
        if let Some((i, sc)) = b? {
            if best.as_ref().is_none_or(|(_, cur)| sc.cmp_better(cur).is_gt()) {
                best = Some((i, sc));
            }
        }
    }
    Ok(best)
}

/// [`DesignSearch::Pool`]: evaluates a pool of seeded random sequences once on the source,
/// then greedily stacks the candidate that scores best with those chosen so far. The
/// stack is kept as a [`CompressedDesign`] (a `p x p` QR factor), so each of the
/// `count x pool` scores is one small SVD whatever the number of rows chosen. If the
/// greedy set scores below the random plan (the pool's first `count`) on these same
/// evaluations, the random plan is returned: never worse on the search's own criterion.
#[allow(clippy::too_many_arguments)]
fn pool_design(
    ev: &mut Evaluator<'_, '_>,
    cfg: &DesignConfig,
    seed: u64,
    count: usize,
    affine: bool,
    moment: Option<&[f64]>,
    policy_statistics: Option<String>,
    t0: Instant,
) -> Result<(Vec<Vec<f32>>, DesignReport), CalibrateError> {
    let (low, high) = (ev.session.act_low().to_vec(), ev.session.act_high().to_vec());
    let d_s = ev.session.d_s();
    let p = d_s + usize::from(affine);
    let crit = cfg.criterion;
    // Sequence j of the pool depends on (seed, j) only: its first `count` are the plan of
    // `--actions random` with this seed, or from a source start the policy's sequences,
    // whose first `count` are the plan of `--actions source`. Either way that plan is the
    // incumbent the design must beat on its own evaluations.
    let size = cfg.pool_size(count) as usize;
    let pool = match cfg.start {
        DesignStart::Random => random_sequences(seed, size, ev.horizon, &low, &high),
        DesignStart::Source => ev.session.policy_sequences(size, ev.horizon)?,
    };
    let sums = ev.eval(&pool)?;
    let score_of = |sums: &[Sums], idx: &[usize]| -> Result<Score, CalibrateError> {
        match idx.iter().map(|&i| sums[i].clone()).collect::<Option<Vec<_>>>() {
            Some(all) => stack_score(&all, None, d_s, affine, crit, moment),
            None => Ok(Score::worst(p)),
        }
    };
    let stacked = |idx: &[usize]| score_of(&sums, idx);
    let plan_idx: Vec<usize> = (0..count).collect();
    let incumbent = stacked(&plan_idx)?;
    // A pool of policy sequences reports the random plan's score too, as the CEM's source start does.
    let (random_score, source_score) = match cfg.start {
        DesignStart::Random => (incumbent, None),
        DesignStart::Source => {
            let plan = random_sequences(seed, count, ev.horizon, &low, &high);
            let plan_sums = ev.eval(&plan)?;
            (score_of(&plan_sums, &plan_idx)?, Some(incumbent))
        }
    };
    let rows: Vec<PoolRow> = sums.iter().map(|s| s.as_ref().map(|e| e.design(d_s, affine)).transpose()).collect::<Result<_, _>>()?;
    let usable = rows.iter().filter(|r| r.is_some()).count();
    if usable < count {
        return Err(CalibrateError::Actions(format!(
            "design: only {usable} of the pool's {} candidates stayed finite on the source, fewer than the {count} sequences asked for",
            pool.len()
        )));
    }
    let mut taken = vec![false; pool.len()];
    let mut chosen: Vec<usize> = Vec::with_capacity(count);
    let mut stack = CompressedDesign::empty(p);
    let mut omega_sum = vec![0.0; p * p];
    let mut stopped_by = "budget";
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    while chosen.len() < count {
        if cfg.budget_secs.is_some_and(|s| t0.elapsed().as_secs_f64() > s) {
            stopped_by = "time";
            break;
        }
        let Some((i, _)) = best_candidate(&rows, &taken, &stack, &omega_sum, crit, moment, threads)? else { break };
        let (x, om) = rows[i].as_ref().expect("a usable candidate");
        stack = stack.stacked(x).map_err(design_err)?;
        stack.compress();
        omega_sum.iter_mut().zip(om).for_each(|(a, b)| *a += b);
        taken[i] = true;
        chosen.push(i);
    }
    // Out of time: the rest in pool order, so the plan still has `count` sequences.
    for (i, r) in rows.iter().enumerate() {
        if chosen.len() == count {
            break;
        }
        if r.is_some() && !taken[i] {
            taken[i] = true;
            chosen.push(i);
        }
    }
    // Pool order, not pick order: a hold-out split by position then sees no ranking.
    chosen.sort_unstable();
    let mut designed = stacked(&chosen)?;
    if incumbent.cmp_better(&designed).is_gt() {
        chosen = plan_idx;
        designed = incumbent;
    }
    let kept_random = chosen.iter().filter(|&&i| i < count).count();
    let report = DesignReport {
        criterion: crit.name().into(),
        search: cfg.search.name().into(),
        kept_random: Some(kept_random),
        budget_rollouts: cfg.budget_rollouts,
        budget_secs: cfg.budget_secs,
        source_rollouts: ev.spent_rollouts,
        source_samples: ev.spent_samples,
        target_samples: 0,
        generations: 0,
        candidates: pool.len(),
        population: 0,
        rollouts_per_candidate: cfg.rollouts_per_candidate,
        stopped_by: stopped_by.into(),
        seconds: t0.elapsed().as_secs_f64(),
        start: cfg.start.name().into(),
        // A policy pool has no spread; a random one draws over the whole range.
        spread: if cfg.start == DesignStart::Source { 0.0 } else { 1.0 },
        random: random_score,
        source: source_score,
        designed,
        dead_simulators: std::mem::take(&mut ev.dead),
        policy_statistics,
    };
    Ok((chosen.into_iter().map(|i| pool[i].clone()).collect(), report))
}

/// Standard normal draw (Box-Muller), from the seeded stream only.
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budget_must_buy_one_generation() {
        let cfg = DesignConfig { budget_rollouts: 100, population: 4, rollouts_per_candidate: 8, ..DesignConfig::default() };
        // 2 sequences x (8 + 4 x 8) = 80 <= 100; 3 sequences need 120.
        assert!(cfg.validate(2).is_ok());
        let e = cfg.validate(3).unwrap_err().to_string();
        assert!(e.contains("--design-budget 100") && e.contains("= 120"), "{e}");
        // From the source policy the baseline evaluates the anchor too: 2 x (16 + 32) = 96.
        let src = DesignConfig { start: DesignStart::Source, ..cfg.clone() };
        assert!(src.validate(2).is_ok());
        assert_eq!((src.baseline_cost(), src.spread()), (16, 0.02));
        let e = DesignConfig { budget_rollouts: 95, ..src }.validate(2).unwrap_err().to_string();
        assert!(e.contains("(16 baseline + 4 population x 8 rollouts) = 96"), "{e}");
        assert_eq!(DesignConfig { spread: Some(0.3), ..cfg }.spread(), 0.3);
        assert_eq!(DesignStart::parse("source"), Some(DesignStart::Source));
        assert_eq!(DesignStart::parse("policy"), None);
        for (bad, flag) in [
            (DesignConfig { population: 1, ..DesignConfig::default() }, "--design-population"),
            (DesignConfig { rollouts_per_candidate: 0, ..DesignConfig::default() }, "--design-rollouts"),
            (DesignConfig { budget_secs: Some(0.0), ..DesignConfig::default() }, "--design-secs"),
            (DesignConfig { budget_secs: Some(f64::NAN), ..DesignConfig::default() }, "--design-secs"),
            (DesignConfig { spread: Some(0.0), ..DesignConfig::default() }, "--design-spread"),
            (DesignConfig { spread: Some(1.01), ..DesignConfig::default() }, "--design-spread"),
            (DesignConfig { spread: Some(f64::NAN), ..DesignConfig::default() }, "--design-spread"),
        ] {
            let e = bad.validate(1).unwrap_err().to_string();
            assert!(e.contains(flag), "{e}");
        }
    }

    #[test]
    fn a_pool_needs_more_candidates_than_sequences() {
        let pool = DesignConfig { search: DesignSearch::Pool, budget_rollouts: 2000, rollouts_per_candidate: 4, ..DesignConfig::default() };
        assert_eq!(pool.pool_size(10), 500);
        assert!(pool.validate(499).is_ok());
        // A CEM's per-slot generation is not needed: 499 sequences of LUMOS fit a pool of 500.
        assert!(DesignConfig { search: DesignSearch::Cem, ..pool.clone() }.validate(499).is_err());
        let e = pool.validate(500).unwrap_err().to_string();
        assert!(e.contains("a pool of 500 candidates") && e.contains("give a budget above 2003"), "{e}");
        // A pool of policy sequences spends `sequences` candidates' rollouts on the random
        // plan's baseline: 500 - 10 = 490 candidates, and a pool of 490 cannot serve 490.
        let src = DesignConfig { start: DesignStart::Source, ..pool.clone() };
        assert_eq!(src.pool_size(10), 490);
        assert!(src.validate(10).is_ok() && src.validate(249).is_ok());
        let e = src.validate(250).unwrap_err().to_string();
        assert!(e.contains("a pool of 250 candidates") && e.contains("give a budget above 2003"), "{e}");
        let e = DesignConfig { spread: Some(0.1), ..pool.clone() }.validate(10).unwrap_err().to_string();
        assert!(e.contains("--design-spread is for --design-search cem"), "{e}");
        assert_eq!(DesignSearch::parse("pool"), Some(DesignSearch::Pool));
        assert_eq!(DesignSearch::parse(DesignSearch::Cem.name()), Some(DesignSearch::Cem));
        assert_eq!(DesignSearch::parse("greedy"), None);
        let e = DesignConfig { budget_rollouts: 1 << 30, ..pool }.validate(10).unwrap_err().to_string();
        assert!(e.contains("at most 100000 are held"), "{e}");
    }

    #[test]
    fn the_pool_pick_is_the_same_on_any_number_of_threads() {
        // 61 seeded candidates (3 of them diverged, 5 already taken), 3-d sums over 4 steps;
        // ties are built in, so "the first of the best" is what the block merge has to keep.
        let (d_s, h, affine) = (3, 4, true);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut sums: Vec<Sums> = (0..61)
            .map(|i| {
                (i % 20 != 3).then(|| {
                    let v: Vec<f64> = (0..h * d_s).map(|_| rng.random_range(-1.0..1.0)).collect();
                    let n: Vec<f64> = (0..d_s * d_s).map(|k| if k % (d_s + 1) == 0 { rng.random_range(0.01..0.2) } else { 0.0 }).collect();
                    Evaluated { sums: v, noise: Some(n) }
                })
            })
            .collect();
        // Candidate 10, made strong, and its two copies: a pick among them is a three-way tie.
        if let Some(e) = sums[10].as_mut() {
            e.sums.iter_mut().for_each(|v| *v *= 10.0);
        }
        sums[40] = sums[10].clone();
        sums[50] = sums[10].clone();
        let rows: Vec<PoolRow> = sums.iter().map(|s| s.as_ref().map(|e| e.design(d_s, affine)).transpose()).collect::<Result<_, _>>().unwrap();
        let p = d_s + 1;
        for crit in [Criterion::MinEig, Criterion::LogDet, Criterion::Snr, Criterion::SnrLogDet] {
            // A greedy of 12 picks from the same start, at 1, 2, 7 and 64 threads.
            let picks = |threads: usize| -> Vec<usize> {
                let mut taken = vec![false; rows.len()];
                for t in [0, 13, 27, 44, 58] {
                    taken[t] = true;
                }
                let (mut stack, mut omega) = (CompressedDesign::empty(p), vec![0.0; p * p]);
                let mut out = Vec::new();
                for _ in 0..12 {
                    let (i, _) = best_candidate(&rows, &taken, &stack, &omega, crit, None, threads).unwrap().unwrap();
                    let (x, om) = rows[i].as_ref().unwrap();
                    stack = stack.stacked(x).unwrap();
                    stack.compress();
                    omega.iter_mut().zip(om).for_each(|(a, b)| *a += b);
                    taken[i] = true;
                    out.push(i);
                }
                out
            };
            let one = picks(1);
            let at = |i: usize| one.iter().position(|&j| j == i);
            assert!(at(10).is_some() && at(10) < at(40).or(Some(usize::MAX)), "{crit:?}: {one:?}");
            assert!(one.iter().all(|i| rows[*i].is_some() && ![0, 13, 27, 44, 58].contains(i)), "{crit:?}: {one:?}");
            for threads in [2, 7, 64] {
                assert_eq!(picks(threads), one, "{crit:?} at {threads} threads");
            }
        }
    }

    #[test]
    fn stacking_a_second_job_never_lowers_the_logdet_rank() {
        // Cumulative sums of a 2-d signal; the second job adds rows, so rank can only grow.
        let a = Evaluated { sums: vec![1.0, 0.0, 2.0, 0.0, 3.0, 0.0], noise: None };
        let b = Evaluated { sums: vec![0.0, 1.0, 0.0, 2.0, 0.0, 3.0], noise: None };
        let one = stack_score(std::slice::from_ref(&a), None, 2, false, Criterion::LogDet, None).unwrap();
        let two = stack_score(&[a], Some(&b), 2, false, Criterion::LogDet, None).unwrap();
        assert_eq!((one.rank, two.rank), (1, 2));
    }
}
