//! Anytime LUMOS-LIN: sample target rollouts in looks, refit after each, and stop as soon
//! as a confidence bound on the map's error is below the tolerance.
//!
//! - The rollouts of every sequence are dealt into `K` groups by chunk (chunk `c` of a
//!   role goes to group `c mod K`); a group's statistics are independent of the others'
//!   because rollouts are independent, whatever the correlation between the steps of one
//!   rollout. The bound is the delete-one-group jackknife of `lumos_stats::bound`.
//! - The source side (free samples) is sampled whole in the first look; the target side
//!   `check_every` rollouts per sequence per look, `K` chunks each, so every group grows
//!   alike.
//! - The stopping rule looks at the bound up to `L` times (the looks the budget allows), so
//!   each look's bound is computed at `delta / L`: by the union bound, the bound at
//!   whichever look stops holds with probability `>= 1 - delta` (optional stopping would
//!   otherwise pick the looks where the bound happened to be small).
//! - The ground truth (built-in tasks) is compared with every look's fit only to report
//!   it; the decision reads the bound alone.
//! - `--prune` uses the same groups without the stopping rule: the whole budget is sampled
//!   in one look, and the fit keeps only the coefficients the jackknife over the groups
//!   finds significant (`lumos_stats::prune`).

use std::collections::HashMap;
use std::time::Instant;

use lumos_stats::accumulate::{BatchOutcome, StepAccumulator};
use lumos_stats::bound::{jackknife_max_bound, MaxErrorBound};
use lumos_stats::fit::{fit_lin, Equations, LinFit, LinFitOptions};
use lumos_stats::prune::{prune_fit, PruneReport};
use lumos_wire::Role;
use serde::Serialize;

use crate::calibrate::{fresh_sequences, ground_truth_error, CalibrateConfig, CalibrateError, CalibrationReport, LinRun};
use crate::project::Project;
use crate::sampler::{default_chunk_worlds, Accounting, AddOutcome, ChunkMeta, ChunkSink, ChunkSpec, Progress, SamplingOutcome, Session, SinkError};

/// Settings of an anytime calibration (`--tolerance` and its companions).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnytimeConfig {
    /// Stop when the bound on `||U^ - U*||_max` is at most this (0: never stop early).
    pub tolerance: f64,
    /// Confidence `1 - delta` of the bound.
    pub confidence: f64,
    /// Groups `K` of the jackknife.
    pub groups: usize,
    /// Target rollouts per sequence added per look (`None`: a tenth of the budget).
    pub check_every: Option<u64>,
}

impl AnytimeConfig {
    /// Checks ranges and combinations with the rest of `cfg`.
    pub fn validate(&self, cfg: &CalibrateConfig) -> Result<(), CalibrateError> {
        // The same groups serve --prune without --tolerance; name what asked for them.
        let who = if cfg.anytime.is_some() { "--tolerance" } else { "--prune" };
        let bad = |m: String| Err(CalibrateError::Config(m));
        if !(self.tolerance.is_finite() && self.tolerance >= 0.0) {
            return bad(format!("--tolerance must be a finite number >= 0, got {}", self.tolerance));
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return bad(format!("--confidence must be in (0, 1), got {}", self.confidence));
        }
        if !(2..=1000).contains(&self.groups) {
            return bad(format!("--groups must be in 2..=1000, got {}", self.groups));
        }
        if self.check_every == Some(0) {
            return bad("--check-every must be at least 1".into());
        }
        if cfg.rollouts < self.groups as u64 || cfg.source_rollouts < self.groups as u64 {
            return bad(format!(
                "{who} needs at least --groups ({}) target and source rollouts per sequence, got {} and {}",
                self.groups, cfg.rollouts, cfg.source_rollouts
            ));
        }
        if cfg.checkpoint.is_some() || cfg.resume.is_some() {
            return bad(format!("{who} cannot be combined with --checkpoint or --resume (its rollout groups are not checkpointed)"));
        }
        if cfg.chunk_worlds.is_some() {
            return bad(format!("--chunk-worlds is set by {who} (chunks are dealt into --groups groups)"));
        }
        Ok(())
    }
}

/// `--prune`: keep only the coefficients the rollout groups show to be significant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PruneConfig {
    /// Groups `K` of the jackknife.
    pub groups: usize,
    /// Level `delta` of each coefficient's test.
    pub delta: f64,
}

impl PruneConfig {
    /// Checks ranges and combinations with the rest of `cfg`.
    pub fn validate(&self, cfg: &CalibrateConfig) -> Result<(), CalibrateError> {
        if !(self.delta > 0.0 && self.delta < 1.0) {
            return Err(CalibrateError::Config(format!("--prune level must be in (0, 1), got {}", self.delta)));
        }
        if cfg.anytime.is_some() {
            return Err(CalibrateError::Config("--prune cannot be combined with --tolerance yet (the bound is of the unpruned fit)".into()));
        }
        Ok(())
    }
}

/// The state of the fit after one look.
#[derive(Debug, Clone, Serialize)]
pub struct Look {
    /// Target rollouts per sequence so far.
    pub target_rollouts_per_sequence: u64,
    /// Target samples so far.
    pub target_samples: u64,
    /// The bound at this look (at `delta / looks_planned`).
    pub bound: f64,
    /// Largest jackknife standard error of an entry.
    pub se_max: f64,
    /// `||U^ - U*||_max` on the identified directions, verification only.
    pub true_error: Option<f64>,
}

/// What the anytime part of a calibration did (`anytime` in the report).
#[derive(Debug, Clone, Serialize)]
pub struct AnytimeReport {
    /// The tolerance asked for.
    pub tolerance: f64,
    /// Confidence `1 - delta` of the bound.
    pub confidence: f64,
    /// Norm the bound is on.
    pub norm: String,
    /// Jackknife groups `K`.
    pub groups: usize,
    /// Target rollouts per sequence added per look.
    pub check_every: u64,
    /// Looks the budget allows (the union bound's `L`).
    pub looks_planned: usize,
    /// Looks made.
    pub looks_made: usize,
    /// Student-t quantile of the bound (`t_{K-1}(1 - delta / (2 m L))`).
    pub quantile: f64,
    /// Target samples used.
    pub target_samples_used: u64,
    /// Target samples of the full budget (`--rollouts` x sequences x horizon).
    pub target_samples_budget: u64,
    /// Stopped because the bound reached the tolerance before the budget was spent.
    pub stopped_early: bool,
    /// The bound of the final map.
    pub bound: f64,
    /// The final map's true error on the identified directions (ground truth only).
    pub true_error: Option<f64>,
    /// `true_error <= bound` (ground truth only).
    pub covered: Option<bool>,
    /// Every look, in order.
    pub looks: Vec<Look>,
}

/// What `--prune` kept (`prune` in the calibration report).
#[derive(Debug, Clone, Serialize)]
pub struct Prune {
    /// Thresholds and counts.
    #[serde(flatten)]
    pub report: PruneReport,
    /// `||U^ - U*||_max` of the fit before pruning (ground truth only; verification).
    pub undo_error_max_unpruned: Option<f64>,
}

/// Per (group, sequence, role) accumulators; a chunk's group comes from its first rollout.
struct GroupedSink {
    groups: usize,
    chunk_target: u64,
    chunk_source: u64,
    acc: HashMap<(usize, usize, Role), StepAccumulator>,
}

impl GroupedSink {
    fn group_of(&self, role: Role, rollout_begin: u64) -> usize {
        let chunk = if role == Role::Target { self.chunk_target } else { self.chunk_source };
        ((rollout_begin / chunk) % self.groups as u64) as usize
    }

    /// The pooled accumulator of one sequence and role, leaving group `skip` out.
    fn pooled(&self, job: usize, role: Role, horizon: usize, dim: usize, skip: Option<usize>) -> Result<StepAccumulator, CalibrateError> {
        let mut out = StepAccumulator::new(horizon, dim);
        for g in (0..self.groups).filter(|g| Some(*g) != skip) {
            if let Some(a) = self.acc.get(&(g, job, role)) {
                out.merge(a).map_err(|e| CalibrateError::Fit(e.to_string()))?;
            }
        }
        Ok(out)
    }
}

impl ChunkSink for GroupedSink {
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
        let g = self.group_of(meta.role, meta.rollout_begin);
        let (h, d) = (part.horizon(), part.dim());
        self.acc.entry((g, meta.job, meta.role)).or_insert_with(|| StepAccumulator::new(h, d)).merge(&part).map_err(|e| SinkError(e.to_string()))
    }
}

struct Dims {
    sequences: usize,
    horizon: usize,
    d_t: usize,
    d_s: usize,
}

/// The equations of every group but `skip`.
fn equations(sink: &GroupedSink, dims: &Dims, affine: bool, skip: Option<usize>) -> Result<Equations, CalibrateError> {
    let mut eq = Equations::new(dims.d_s, dims.d_t, affine);
    let which = skip.map(|g| format!(" without group {g}")).unwrap_or_default();
    for job in 0..dims.sequences {
        let s = sink.pooled(job, Role::Source, dims.horizon, dims.d_s, skip)?;
        let t = sink.pooled(job, Role::Target, dims.horizon, dims.d_t, skip)?;
        let ps = s.feature_sums().map_err(|e| CalibrateError::Fit(format!("source job {job}{which}: {e}")))?;
        let pt = t.feature_sums().map_err(|e| CalibrateError::Fit(format!("target job {job}{which}: {e}")))?;
        // Each leave-one-group-out fit weighs its equations by the noise of its own rollouts, so
        // with --weights noise the jackknife sees the weights' variability too (a uniform fit
        // ignores them).
        let vs = s.mean_variance().map_err(|e| CalibrateError::Fit(format!("source job {job}{which}: {e}")))?;
        let vt = t.mean_variance().map_err(|e| CalibrateError::Fit(format!("target job {job}{which}: {e}")))?;
        eq.push_job_with_noise(&ps, &pt, &vs, &vt).map_err(|e| CalibrateError::Fit(e.to_string()))?;
    }
    Ok(eq)
}

/// The fit on every group but `skip`, with its equations.
fn fit_pooled(sink: &GroupedSink, dims: &Dims, opts: &LinFitOptions, skip: Option<usize>) -> Result<(Equations, LinFit), CalibrateError> {
    let eq = equations(sink, dims, opts.affine, skip)?;
    let fit = fit_lin(&eq, opts).map_err(|e| CalibrateError::Fit(e.to_string()))?;
    Ok((eq, fit))
}

/// The full fit, its bound at failure probability `delta`, and with `prune` the pruned
/// fit that replaces it.
fn fit_and_bound(sink: &GroupedSink, dims: &Dims, opts: &LinFitOptions, delta: f64, prune: Option<PruneConfig>) -> Result<(LinFit, MaxErrorBound, Option<(LinFit, PruneReport)>), CalibrateError> {
    let (eq, full) = fit_pooled(sink, dims, opts, None)?;
    let (loo_eq, loo): (Vec<Equations>, Vec<LinFit>) = (0..sink.groups).map(|g| fit_pooled(sink, dims, opts, Some(g))).collect::<Result<Vec<_>, _>>()?.into_iter().unzip();
    let bound = jackknife_max_bound(&full, &loo, delta).map_err(|e| CalibrateError::Fit(format!("confidence bound: {e}")))?;
    let pruned = match prune {
        Some(p) => Some(prune_fit(&eq, &full, &loo, &loo_eq, p.delta).map_err(|e| CalibrateError::Fit(format!("pruning: {e}")))?),
        None => None,
    };
    Ok((full, bound, pruned))
}

/// Chunks of `role` covering rollouts `begin..end` of every sequence, `chunk` rollouts
/// each, aligned to multiples of `chunk` so a chunk's group does not depend on the look.
fn chunks(sequences: usize, role: Role, begin: u64, end: u64, chunk: u64) -> Vec<ChunkSpec> {
    let mut out = Vec::new();
    for job in 0..sequences {
        let mut r = begin;
        while r < end {
            let n = (end - r).min(chunk - r % chunk);
            out.push(ChunkSpec { job, role, rollout_begin: r, worlds: n as u32 });
            r += n;
        }
    }
    out
}

/// Runs an anytime LUMOS-LIN calibration (`cfg.anytime` must be set) and writes the map.
pub fn calibrate_anytime(project: &Project, cfg: &CalibrateConfig, progress: &dyn Progress) -> Result<CalibrationReport, CalibrateError> {
    // `--prune` alone: the groups without the stopping rule, one look at the end.
    let any = match (cfg.anytime, cfg.prune) {
        (Some(a), _) => a,
        (None, Some(p)) => AnytimeConfig { tolerance: 0.0, confidence: 0.95, groups: p.groups, check_every: Some(cfg.rollouts) },
        (None, None) => return Err(CalibrateError::Config("calibrate_anytime needs --tolerance or --prune".into())),
    };
    cfg.validate()?;
    any.validate(cfg)?;
    if let Some(p) = cfg.prune {
        p.validate(cfg)?;
    }
    let mut session = Session::start_with_run_id(project, &cfg.session(), cfg.run_id.as_deref(), progress)?;
    let (d_t, d_s) = (session.d_t(), session.d_s());
    let run_id = session.run_id().to_string();
    let stale = session.stale_cleanup();
    let horizon = cfg.horizon.unwrap_or(d_t + usize::from(cfg.affine));
    let crate::calibrate::ChosenSequences { sequences, design, file: actions_file } = fresh_sequences(project, &mut session, cfg, horizon, progress)?;
    let k = any.groups as u64;
    // Equal groups: the fewest whole rounds of K chunks that respect the chunk cap.
    let equal_chunks = |rollouts: u64, dim: usize| {
        let per_sim = (rollouts as usize).div_ceil(cfg.sims);
        let cap = default_chunk_worlds(horizon, dim, per_sim, None, cfg.backend == "warp") as u64;
        let rounds = rollouts.div_ceil(k * cap).max(1);
        (rollouts / (k * rounds)).max(1)
    };
    let (chunk_target, check_every) = if cfg.anytime.is_some() {
        let step_wanted = any.check_every.unwrap_or_else(|| cfg.rollouts.div_ceil(10));
        // At least one chunk per group in the first look, however small the budget.
        let chunk_target = (step_wanted / k).clamp(1, cfg.rollouts / k);
        (chunk_target, chunk_target * k)
    } else {
        (equal_chunks(cfg.rollouts, d_t), cfg.rollouts)
    };
    let looks_planned = cfg.rollouts.div_ceil(check_every) as usize;
    let chunk_source = equal_chunks(cfg.source_rollouts, d_s);
    let mut sink = GroupedSink { groups: any.groups, chunk_target, chunk_source, acc: HashMap::new() };
    let dims = Dims { sequences: cfg.sequences, horizon, d_t, d_s };
    let opts = LinFitOptions { affine: cfg.affine, ridge: cfg.ridge, regress: cfg.regress, free_bias: cfg.free_bias, weights: cfg.weights, ..LinFitOptions::default() };
    let delta_per_look = (1.0 - any.confidence) / looks_planned as f64;
    let task = session.task().clone();

    let (mut target, mut source) = (Accounting::default(), Accounting::default());
    let (mut sampling_s, mut fit_s) = (0.0, 0.0);
    let mut dead = Vec::new();
    let mut looks = Vec::new();
    let mut done = 0u64;
    let mut last: Option<(LinFit, MaxErrorBound, Option<(LinFit, PruneReport)>)> = None;
    while done < cfg.rollouts {
        let next = (done + check_every).min(cfg.rollouts);
        let mut todo = chunks(cfg.sequences, Role::Target, done, next, chunk_target);
        if done == 0 {
            todo.extend(chunks(cfg.sequences, Role::Source, 0, cfg.source_rollouts, chunk_source));
        }
        let o = session.sample_chunks(&sequences, horizon, &todo, &mut sink, progress)?;
        target.add(&o.target);
        source.add(&o.source);
        sampling_s += o.sampling_s;
        dead.extend(o.dead);
        done = next;

        progress.phase("fitting");
        let t_fit = Instant::now();
        let (fit, bound, pruned) = fit_and_bound(&sink, &dims, &opts, delta_per_look, cfg.prune)?;
        fit_s += t_fit.elapsed().as_secs_f64();
        let err = ground_truth_error(&fit, &task)?;
        looks.push(Look { target_rollouts_per_sequence: done, target_samples: target.accumulated, bound: bound.bound, se_max: bound.se_max, true_error: err.map(|e| e.0) });
        let reached = bound.bound <= any.tolerance;
        last = Some((fit, bound, pruned));
        if reached {
            break;
        }
    }
    target.check("target")?;
    source.check("source")?;
    let (unpruned, bound, pruned) = last.ok_or_else(|| CalibrateError::Fit("no look was made".into()))?;
    drop(session);
    // The report keeps the unpruned error beside the pruned map's (verification only).
    let (fit, prune) = match pruned {
        Some((f, r)) => {
            let unpruned_error = ground_truth_error(&unpruned, &task)?;
            (f, Some(Prune { report: r, undo_error_max_unpruned: unpruned_error.map(|e| e.0) }))
        }
        None => (unpruned, None),
    };

    let err = ground_truth_error(&fit, &task)?;
    let budget = cfg.rollouts * cfg.sequences as u64 * horizon as u64;
    let anytime = AnytimeReport {
        tolerance: any.tolerance,
        confidence: any.confidence,
        norm: "max-abs entry of (A | b) on the identified directions".into(),
        groups: any.groups,
        check_every,
        looks_planned,
        looks_made: looks.len(),
        quantile: bound.quantile,
        target_samples_used: target.accumulated,
        target_samples_budget: budget,
        stopped_early: done < cfg.rollouts,
        bound: bound.bound,
        true_error: err.map(|e| e.0),
        covered: err.map(|e| e.0 <= bound.bound),
        looks,
    };
    // Throughput over every sample: an anytime run does not resume.
    let fresh = (target.accumulated + source.accumulated, target.accumulated);
    let mut report = CalibrationReport::lin(cfg, LinRun {
        task: &task,
        d_t,
        d_s,
        horizon,
        fit: &fit,
        fit_s,
        error: err,
        sampled: SamplingOutcome { target, source, sampling_s, dead },
        fresh,
        run_id,
        stale_nodes_cleaned: stale.dead_nodes_cleaned,
        design,
        actions_file,
    });
    report.anytime = cfg.anytime.is_some().then_some(anytime);
    report.prune = prune;
    report.save_map(&fit, &cfg.out)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_are_aligned_and_cover_every_rollout_once() {
        let c = chunks(2, Role::Target, 7, 23, 5);
        for job in 0..2 {
            let mine: Vec<_> = c.iter().filter(|s| s.job == job).collect();
            let total: u64 = mine.iter().map(|s| s.worlds as u64).sum();
            assert_eq!(total, 16);
            assert_eq!(mine.iter().map(|s| (s.rollout_begin, s.worlds)).collect::<Vec<_>>(), vec![(7, 3), (10, 5), (15, 5), (20, 3)]);
        }
    }

    #[test]
    fn a_chunk_keeps_its_group_across_looks() {
        let sink = GroupedSink { groups: 4, chunk_target: 5, chunk_source: 50, acc: HashMap::new() };
        // Rollouts 20..25 are chunk 4 whether they come in the first look or a later one.
        assert_eq!(sink.group_of(Role::Target, 20), 0);
        assert_eq!(sink.group_of(Role::Target, 35), 3);
        assert_eq!(sink.group_of(Role::Source, 150), 3);
        assert_eq!(sink.group_of(Role::Source, 220), 0);
    }
}
