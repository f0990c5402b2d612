//! `lumos calibrate --ridge twin`: the ridge chosen on the source's own twin.
//!
//! After the target is sampled, the source task is calibrated against itself with the
//! same action sequences and as many rollouts as the target had (fresh initial states:
//! the twin's rollout seed differs from the run's), paired with the run's own source
//! sums. Its undo map's truth is the identity, so every candidate ridge can be judged
//! where it matters: π_S∘Û_λ is deployed on the source task (free episodes) and the
//! candidate with the best return, smoothed over its neighbours on the grid, wins. The
//! ridge is carried to the target by the ratio of the two designs' feature energies
//! ([`lumos_stats::twin`]), exact for rotations and the Fusion sensors. No target episode
//! and no ground truth is used; the twin's samples and episodes are counted in the report.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use lumos_stats::fit::{fit_lin, Equations, LinFitOptions, Regress};
use lumos_stats::map_file::UndoMap;
use serde::Serialize;

use crate::calibrate::{ground_truth_error, CalibrateConfig, CalibrateError, LinSink};
use crate::deploy::{deploy, DeployConfig, Engine, Rows, WaitMode};
use crate::project::Project;
use crate::sampler::{default_chunk_worlds, Accounting, Progress, Resolved, SamplingPlan, Session, SessionConfig};

/// Mixed into the run seed for the twin's rollouts and episodes, so that its initial
/// states are independent draws from the target run's (equal seeds would replay the
/// target's own noise on the source).
pub const TWIN_SEED_SALT: u64 = 0x7477_696e_5f6c_756d;

/// Settings of the twin selection (`--ridge twin`).
#[derive(Debug, Clone, PartialEq)]
pub struct TwinConfig {
    /// Candidate ridges in the twin's (source) units, in increasing order.
    pub ridges: Vec<f64>,
    /// Source episodes per candidate.
    pub episodes: usize,
    /// Worlds stepped together in the twin's deployments.
    pub worlds: usize,
    /// Independent twins whose scores are averaged (each samples as many source rollouts
    /// as the target got and deploys every candidate).
    pub draws: usize,
}

impl Default for TwinConfig {
    fn default() -> Self {
        Self { ridges: lumos_stats::twin::DEFAULT_TWIN_RIDGES.to_vec(), episodes: 30, worlds: 10, draws: 1 }
    }
}

impl TwinConfig {
    /// Checks the grid and the episode count.
    pub fn validate(&self) -> Result<(), String> {
        if self.ridges.is_empty() {
            return Err("--twin-ridges needs at least one ridge".into());
        }
        if let Some(r) = self.ridges.iter().find(|r| !(r.is_finite() && **r >= 0.0)) {
            return Err(format!("--twin-ridges must be finite numbers >= 0, got {r}"));
        }
        if self.ridges.windows(2).any(|w| w[0] >= w[1]) {
            return Err(format!("--twin-ridges must be strictly increasing (the choice smooths over neighbours), got {:?}", self.ridges));
        }
        if !(1..=100_000).contains(&self.episodes) {
            return Err(format!("--twin-episodes must be in 1..=100000, got {}", self.episodes));
        }
        if !(1..=64).contains(&self.draws) {
            return Err(format!("--twin-draws must be in 1..=64, got {}", self.draws));
        }
        if !(1..=1024).contains(&self.worlds) {
            return Err(format!("twin worlds must be in 1..=1024, got {}", self.worlds));
        }
        Ok(())
    }
}

/// One candidate of the twin.
#[derive(Debug, Clone, Serialize)]
pub struct TwinCandidate {
    /// Ridge in the twin's units.
    pub twin_ridge: f64,
    /// The same ridge in the target's units (`scale * twin_ridge`).
    pub ridge: f64,
    /// Mean return of π_S∘Û on the source over the twin's episodes.
    pub return_mean: f64,
    /// Its standard deviation.
    pub return_std: f64,
    /// `return_mean` over the source row's (the mean over the draws).
    pub ratio: f64,
    /// The ratio of every draw.
    pub ratios: Vec<f64>,
    /// `ratio` averaged with its neighbours on the grid (what is maximised).
    pub smoothed_ratio: f64,
    /// ‖Û_twin − I‖_max on the directions the twin identifies (the twin's truth is the
    /// identity by construction; reported, not used).
    pub twin_error_max: Option<f64>,
}

/// What the twin did and chose.
#[derive(Debug, Clone, Serialize)]
pub struct TwinReport {
    /// The twin task (the source).
    pub task: String,
    /// Seed of the (first) twin's rollouts and episodes.
    pub seed: u64,
    /// Independent twins averaged.
    pub draws: usize,
    /// Every draw's seed.
    pub seeds: Vec<u64>,
    /// Source rollouts the twin ran (free; not in the run's totals).
    pub rollouts: u64,
    /// Source samples the twin accumulated.
    pub samples: u64,
    /// Twin accounting.
    pub accounting: Accounting,
    /// Source episodes per candidate.
    pub episodes: usize,
    /// Mean return of π_S on the source over the same episodes' initial states.
    pub source_return: f64,
    /// Target ridge per twin ridge: the ratio of the designs' feature energies (mean over
    /// the draws).
    pub scale: f64,
    /// Every draw's scale.
    pub scales: Vec<f64>,
    /// Every candidate, in grid order.
    pub candidates: Vec<TwinCandidate>,
    /// Index of the chosen candidate.
    pub chosen: usize,
    /// The chosen ridge in the twin's units.
    pub twin_ridge: f64,
    /// The ridge the target map is fitted with.
    pub ridge: f64,
    /// Seconds spent sampling the twin.
    pub sampling_s: f64,
    /// Seconds spent deploying the candidates.
    pub deploy_s: f64,
}

fn twin_err(what: &str) -> impl Fn(String) -> CalibrateError + '_ {
    move |m| CalibrateError::Twin(format!("{what}: {m}"))
}

/// A temporary directory for the candidates' map files, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new() -> Result<Self, CalibrateError> {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let p = std::env::temp_dir().join(format!("lumos-twin-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&p).map_err(|e| CalibrateError::Twin(format!("cannot create {}: {e}", p.display())))?;
        Ok(Self(p))
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Checks, before anything is sampled, that the twin can run: a trained source policy
/// that loads (the flags are checked by [`CalibrateConfig::validate`]).
pub fn check(project: &Project, source: &str) -> Result<(), CalibrateError> {
    let dir = project.models().join(source);
    let policy = dir.join("policy.pt");
    if !policy.is_file() {
        return Err(CalibrateError::Config(format!("--ridge twin deploys the source policy on its twin, and there is none at {} (train it, or give --ridge R)", policy.display())));
    }
    // Loaded (and its native path checked against tch) before any target sample is
    // spent, so a corrupt policy cannot fail the run after sampling.
    lumos_policy::NativePolicy::load(&dir).map_err(|e| CalibrateError::Config(format!("--ridge twin deploys the source policy on its twin, and it does not load: {e}")))?;
    Ok(())
}

/// Where a `--ridge twin` run without `--checkpoint` keeps its target samples until the
/// map is written: beside the map, removed once it is.
pub fn auto_checkpoint_path(out: &std::path::Path) -> PathBuf {
    let mut name = out.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".twin-checkpoint");
    out.with_file_name(name)
}

/// The twin's seed of draw `k`: draw 0 is the run seed XOR [`TWIN_SEED_SALT`], later draws
/// are further independent streams.
pub fn twin_seed(run_seed: u64, draw: usize) -> u64 {
    run_seed ^ TWIN_SEED_SALT ^ (draw as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

/// What one twin draw measured.
struct Draw {
    seed: u64,
    accounting: Accounting,
    scale: f64,
    source_return: f64,
    /// Per candidate: (mean return, std, twin error).
    rows: Vec<(f64, f64, Option<f64>)>,
    sampling_s: f64,
    deploy_s: f64,
    task: Resolved,
}

/// A sampled target run whose ridge the twin chooses.
pub struct TwinRun<'a> {
    /// The project.
    pub project: &'a Project,
    /// The run's configuration.
    pub cfg: &'a CalibrateConfig,
    /// The twin's settings.
    pub twin: &'a TwinConfig,
    /// The run's task (the twin samples its source).
    pub task: &'a Resolved,
    /// The run's action sequences.
    pub sequences: &'a [Vec<f32>],
    /// Observations per rollout.
    pub horizon: usize,
    /// The run's sink, whose source sums the twin pairs with its own target sums.
    pub run_sink: &'a LinSink,
    /// The run's target equations (for the scale).
    pub target: &'a Equations,
    /// Progress display.
    pub progress: &'a dyn Progress,
}

/// Samples the twin of `run`, deploys every candidate on the source (for each of
/// `twin.draws` independent twins), and returns the target's ridge with the report.
pub fn select_ridge(run: &TwinRun) -> Result<(f64, TwinReport), CalibrateError> {
    let twin = run.twin;
    twin.validate().map_err(CalibrateError::Config)?;
    let dir = TempDir::new()?;
    let mut draws = Vec::with_capacity(twin.draws);
    for k in 0..twin.draws {
        draws.push(one_draw(run, k, &dir)?);
    }
    let n = draws.len() as f64;
    // A ratio only where the source return has a sign to compare against; otherwise the
    // raw returns rank the candidates the same way.
    let ratio = |d: &Draw, m: f64| if d.source_return.is_finite() && d.source_return > 0.0 { m / d.source_return } else { m };
    let per_draw: Vec<Vec<f64>> = draws.iter().map(|d| d.rows.iter().map(|r| ratio(d, r.0)).collect()).collect();
    let scores: Vec<f64> = (0..twin.ridges.len()).map(|i| per_draw.iter().map(|r| r[i]).sum::<f64>() / n).collect();
    let (chosen, smoothed) = lumos_stats::twin::choose(&scores).map_err(|e| CalibrateError::Twin(e.to_string()))?;
    let scale = draws.iter().map(|d| d.scale).sum::<f64>() / n;
    let candidates = (0..twin.ridges.len())
        .map(|i| {
            let r = twin.ridges[i];
            let errs: Vec<f64> = draws.iter().filter_map(|d| d.rows[i].2).collect();
            TwinCandidate {
                twin_ridge: r,
                ridge: scale * r,
                return_mean: draws.iter().map(|d| d.rows[i].0).sum::<f64>() / n,
                return_std: draws.iter().map(|d| d.rows[i].1).sum::<f64>() / n,
                ratio: scores[i],
                ratios: per_draw.iter().map(|x| x[i]).collect(),
                smoothed_ratio: smoothed[i],
                twin_error_max: (!errs.is_empty()).then(|| errs.iter().sum::<f64>() / errs.len() as f64),
            }
        })
        .collect();
    let mut accounting = Accounting::default();
    for d in &draws {
        accounting.add(&d.accounting);
    }
    let twin_ridge = twin.ridges[chosen];
    let first = &draws[0];
    let report = TwinReport {
        task: first.task.label.clone(),
        seed: first.seed,
        draws: twin.draws,
        seeds: draws.iter().map(|d| d.seed).collect(),
        rollouts: accounting.rollouts,
        samples: accounting.accumulated,
        accounting,
        episodes: twin.episodes,
        source_return: draws.iter().map(|d| d.source_return).sum::<f64>() / n,
        scale,
        scales: draws.iter().map(|d| d.scale).collect(),
        candidates,
        chosen,
        twin_ridge,
        ridge: scale * twin_ridge,
        sampling_s: draws.iter().map(|d| d.sampling_s).sum(),
        deploy_s: draws.iter().map(|d| d.deploy_s).sum(),
    };
    Ok((scale * twin_ridge, report))
}

/// Twin draw `k`: sampled with its own seed, every candidate fitted and deployed.
fn one_draw(run: &TwinRun, k: usize, dir: &TempDir) -> Result<Draw, CalibrateError> {
    let TwinRun { project, cfg, twin, task, sequences, horizon, run_sink, target, progress } = *run;
    let seed = twin_seed(cfg.seed, k);
    let of = if twin.draws > 1 { format!(" {}/{}", k + 1, twin.draws) } else { String::new() };
    let scfg = SessionConfig {
        task: task.source.clone(),
        target_env: None,
        source: None,
        sims: cfg.sims,
        threads_per_sim: cfg.threads_per_sim,
        backend: cfg.backend.clone(),
        seed,
        stall_timeout: cfg.stall_timeout,
        sim_args: Vec::new(),
    };
    let mut session = Session::start(project, &scfg, progress)?;
    progress.phase(&format!("twin{of}: sampling the source"));
    let d_s = task.d_s;
    if session.d_t() != d_s || session.d_s() != d_s {
        return Err(CalibrateError::Twin(format!("the twin {} has d_T {} / d_S {}, the run's source d_S {d_s}", task.source, session.d_t(), session.d_s())));
    }
    let per_sim = (cfg.rollouts as usize).div_ceil(cfg.sims);
    let plan = SamplingPlan {
        sequences: sequences.to_vec(),
        horizon,
        rollouts: cfg.rollouts,
        source_rollouts: 0,
        first_rollout: 0,
        chunk_worlds: default_chunk_worlds(horizon, d_s, per_sim, cfg.chunk_worlds, cfg.backend == "warp"),
    };
    let mut sink = LinSink::new(sequences.len(), horizon, d_s, d_s);
    let t0 = Instant::now();
    let outcome = session.sample_chunks(&plan.sequences, horizon, &plan.chunks(), &mut sink, progress)?;
    outcome.target.check("twin")?;
    let sampling_s = t0.elapsed().as_secs_f64();
    let twin_task = session.task().clone();
    drop(session);

    let eq = run_sink.equations_against(&sink, sequences.len(), d_s, d_s, cfg.affine)?;
    let scale = lumos_stats::twin::ridge_scale(target, &eq).map_err(|e| CalibrateError::Twin(e.to_string()))?;

    let t1 = Instant::now();
    let mut rows: Vec<(f64, f64, Option<f64>)> = Vec::new();
    let mut source_return = f64::NAN;
    for (i, &r) in twin.ridges.iter().enumerate() {
        progress.phase(&format!("twin{of}: ridge {r:e} ({}/{})", i + 1, twin.ridges.len()));
        let opts = LinFitOptions { affine: cfg.affine, ridge: r, regress: Regress::SourceOnTarget, free_bias: cfg.free_bias, weights: cfg.weights, ..LinFitOptions::default() };
        let fit = fit_lin(&eq, &opts).map_err(|e| CalibrateError::Twin(format!("fit at ridge {r}: {e}")))?;
        let err = ground_truth_error(&fit, &twin_task)?.map(|e| e.0);
        let path = dir.0.join(format!("draw-{k}-ridge-{i}.json"));
        UndoMap::from_fit(&twin_task.label, &twin_task.source, &fit, outcome.target.accumulated, serde_json::json!({"twin_ridge": r}))
            .save(&path)
            .map_err(|e| twin_err("candidate map")(e.to_string()))?;
        let dcfg = DeployConfig {
            task: twin_task.label.clone(),
            target_env: None,
            source: None,
            undo: Some(path),
            episodes: twin.episodes,
            worlds: twin.worlds,
            seed,
            wait: WaitMode::Polite,
            pin: false,
            engine: Engine::Native,
            rows: Rows { source: i == 0, lifted: true, raw: false },
            threads: 1,
            max_episode_steps: 0,
            stall_timeout: Duration::from_secs(120).max(cfg.stall_timeout),
            drift: None,
        };
        let rep = deploy(project, &dcfg).map_err(|e| twin_err("deploy")(e.to_string()))?;
        let row = |n: &str| rep.rows.iter().find(|x| x.row == n).map(|x| (x.return_mean, x.return_std));
        if i == 0 {
            source_return = row("source").ok_or_else(|| CalibrateError::Twin("the twin's source row did not run".into()))?.0;
        }
        let (m, s) = row("lifted").ok_or_else(|| CalibrateError::Twin(format!("the twin's lifted row at ridge {r} did not run")))?;
        rows.push((m, s, err));
    }
    Ok(Draw { seed, accounting: outcome.target, scale, source_return, rows, sampling_s, deploy_s: t1.elapsed().as_secs_f64(), task: twin_task })
}
