//! A whole LUMOS-LIN calibration: simulators up, jobs out, batches in, fit, verify, save.
//!
//! Every observation that arrives is either accumulated or rejected with a reason; the
//! simulators report how many they sent per chunk, and the run fails loudly if the two
//! disagree. Target samples are the expensive resource, so they are counted separately
//! from the (free) source samples.

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use lumos_stats::accumulate::{BatchOutcome, StepAccumulator};
use lumos_stats::fit::{fit_lin, undo_error_max, Equations, LinFitOptions};
use lumos_stats::map_file::UndoMap;
use lumos_wire::{task_hash, BatchHeader, BatchKind, JobHeader, JobKind, Role, ServiceNames, MAGIC, MAX_BATCH_ELEMS, WIRE_VERSION};
use serde::Serialize;

use crate::actions::{random_sequences, ActionPlan};
use crate::fleet::{Fleet, FleetError, SimLaunch};
use crate::project::Project;
use crate::task::{TaskError, TaskSpec};
use crate::transport::{Transport, TransportError};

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
    /// Fit φ_S = Aφ_T + b instead of φ_S = Aφ_T.
    pub affine: bool,
    /// Ridge penalty (0 = plain least squares, minimum-norm where rank-deficient).
    pub ridge: f64,
    /// Rollouts per job chunk; `None` = chosen from the observation size.
    pub chunk_worlds: Option<usize>,
    /// Where the map is written.
    pub out: PathBuf,
    /// Give up when no batch arrives for this long.
    pub stall_timeout: Duration,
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

/// Why an observation batch was not accumulated.
#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq)]
pub struct Rejected {
    /// Contained NaN or Inf (quarantined whole).
    pub nonfinite: u64,
    /// Wrong magic/version, unknown kind, payload length not matching the header.
    pub malformed: u64,
    /// Batch of another task or obs dimension.
    pub foreign: u64,
    /// A step range of a chunk that had already arrived.
    pub duplicate: u64,
    /// A chunk this run never issued (or already finished).
    pub unknown_chunk: u64,
}

impl Rejected {
    /// Total rejected samples.
    pub fn total(&self) -> u64 {
        self.nonfinite + self.malformed + self.foreign + self.duplicate + self.unknown_chunk
    }
}

/// Sample accounting of one role.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Accounting {
    /// Samples the simulators said they sent (sum over finished chunks).
    pub sent: u64,
    /// Samples that arrived.
    pub received: u64,
    /// Samples accumulated into the statistics.
    pub accumulated: u64,
    /// Samples rejected, by reason.
    pub rejected: Rejected,
    /// Samples of chunks lost with a simulator that died; those chunks were re-issued.
    pub discarded: u64,
    /// Chunks re-issued after their simulator died.
    pub reissued_chunks: u64,
    /// Rollouts completed.
    pub rollouts: u64,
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
}

/// Progress as seen by a front end (the CLI draws a bar from it).
#[derive(Debug, Clone, Copy)]
pub struct ProgressState {
    /// Target samples accumulated so far.
    pub target_done: u64,
    /// Target samples planned.
    pub target_total: u64,
    /// Source samples accumulated so far.
    pub source_done: u64,
    /// Source samples planned.
    pub source_total: u64,
}

/// Receives progress updates.
pub trait Progress {
    /// Called a few times per second while sampling.
    fn update(&self, state: ProgressState);
    /// Called once when a phase starts ("starting simulators", "sampling", "fitting").
    fn phase(&self, name: &str);
}

/// A progress sink that ignores everything.
pub struct NoProgress;
impl Progress for NoProgress {
    fn update(&self, _: ProgressState) {}
    fn phase(&self, _: &str) {}
}

/// A chunk in flight. Its batches go into its own accumulator, merged into the job's only
/// when the simulator reports the chunk complete: a chunk lost with a dead simulator can
/// then be re-issued without counting any sample twice.
struct Chunk {
    sim: usize,
    job: usize,
    role: Role,
    rollout_begin: u64,
    worlds: u32,
    steps_seen: Vec<bool>,
    acc: StepAccumulator,
    accepted: u64,
    nonfinite: u64,
}

struct SimInfo {
    act_low: Vec<f32>,
    act_high: Vec<f32>,
}

/// The resolved identity of the run's task.
struct Resolved {
    label: String,
    sim_task: String,
    source: String,
    d_s: usize,
    d_t: Option<usize>,
    act_dim: usize,
    spec: Option<TaskSpec>,
}

fn resolve(project: &Project, cfg: &CalibrateConfig) -> Result<Resolved, CalibrateError> {
    let dir = project.tasks_dir();
    match (&cfg.target_env, &cfg.source) {
        (Some(env), Some(source)) => {
            let src = TaskSpec::load(&dir, source)?;
            if src.family != "source" {
                return Err(CalibrateError::Config(format!("--source {source} is not a source task (family {})", src.family)));
            }
            Ok(Resolved {
                label: format!("user:{env}"),
                sim_task: source.clone(),
                source: source.clone(),
                d_s: src.obs_dim,
                d_t: None,
                act_dim: src.act_dim,
                spec: None,
            })
        }
        _ => {
            let spec = TaskSpec::load(&dir, &cfg.task)?;
            Ok(Resolved {
                label: spec.name.clone(),
                sim_task: spec.name.clone(),
                source: spec.source.clone(),
                d_s: spec.source_obs_dim,
                d_t: Some(spec.obs_dim),
                act_dim: spec.act_dim,
                spec: Some(spec),
            })
        }
    }
}

fn unique_run_id() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!("r{}_{:x}", std::process::id(), nanos & 0xffff_ffff)
}

/// Runs a LUMOS-LIN calibration end to end and writes the map to `cfg.out`.
pub fn calibrate(project: &Project, cfg: &CalibrateConfig, progress: &dyn Progress) -> Result<CalibrationReport, CalibrateError> {
    cfg.validate()?;
    let mut task = resolve(project, cfg)?;
    if cfg.actions == ActionPlan::Source {
        let policy = project.models().join(&task.source).join("policy.pt");
        if !policy.exists() {
            return Err(CalibrateError::Actions(format!(
                "--actions source needs a trained source policy at {} (train one, or use --actions random)",
                policy.display()
            )));
        }
    }
    let names = ServiceNames::new(unique_run_id());
    progress.phase("starting simulators");
    let transport = Transport::create(names.clone(), cfg.sims)?;
    let launch = SimLaunch {
        task: task.sim_task.clone(),
        target_env: cfg.target_env.clone(),
        source: cfg.source.clone(),
        threads: cfg.threads_per_sim,
        backend: cfg.backend.clone(),
    };
    let mut fleet = Fleet::spawn(project, names.run_id(), cfg.sims, &launch)?;
    let result = run(cfg, &mut task, &transport, &mut fleet, progress);
    // Shut down politely whatever happened; stragglers are killed.
    for sim in 0..fleet.len() {
        let h = job_header(&task, JobKind::Shutdown, Role::Target, sim, 0, 0, 0, 0, 0, cfg.seed);
        let _ = transport.send_job(sim, h, &[]);
    }
    fleet.wait_or_kill(Duration::from_secs(5));
    result
}

#[allow(clippy::too_many_arguments)]
fn job_header(task: &Resolved, kind: JobKind, role: Role, sim: usize, job: usize, chunk: u64, rollout_begin: u64, worlds: u32, horizon: u32, seed: u64) -> JobHeader {
    JobHeader {
        magic: MAGIC,
        version: WIRE_VERSION,
        task_hash: task_hash(&task.sim_task),
        job_id: job as u64,
        chunk_id: chunk,
        rollout_begin,
        seed,
        kind: kind as u32,
        role: role as u32,
        num_worlds: worlds,
        horizon,
        act_dim: task.act_dim as u32,
        sim_id: sim as u32,
    }
}

fn read_error_message(h: &BatchHeader, payload: &[f32]) -> String {
    let bytes: Vec<u8> = payload.iter().flat_map(|f| f.to_ne_bytes()).take(h.num_worlds as usize).collect();
    String::from_utf8_lossy(&bytes).into_owned()
}

/// Source-anchored sequences: sequence `j` is the actions of one rollout of the shipped
/// source policy in the source task, run by simulator `j % sims` (free source samples).
fn policy_sequences(cfg: &CalibrateConfig, task: &Resolved, transport: &Transport, fleet: &mut Fleet, horizon: usize) -> Result<Vec<Vec<f32>>, CalibrateError> {
    // Rollout index u32::MAX keeps the policy's initial state apart from every open-loop rollout's.
    const POLICY_ROLLOUT: u64 = u32::MAX as u64;
    for job in 0..cfg.sequences {
        let sim = job % cfg.sims;
        let h = job_header(task, JobKind::PolicyRollout, Role::Source, sim, job, u64::MAX - job as u64, POLICY_ROLLOUT, 1, horizon as u32, cfg.seed);
        transport.send_job(sim, h, &[])?;
    }
    let mut out: Vec<Option<Vec<f32>>> = vec![None; cfg.sequences];
    let started = Instant::now();
    while out.iter().any(Option::is_none) {
        let Some(sample) = transport.receive()? else {
            fleet.check_alive()?;
            if started.elapsed() > cfg.stall_timeout {
                return Err(CalibrateError::Stalled { seconds: cfg.stall_timeout.as_secs_f64(), done: out.iter().flatten().count(), total: cfg.sequences });
            }
            std::thread::sleep(Duration::from_millis(1));
            continue;
        };
        let h = *sample.user_header();
        match BatchKind::from_raw(h.kind) {
            Some(BatchKind::Actions) => {
                let job = h.job_id as usize;
                let p = sample.payload();
                if job >= cfg.sequences || h.num_steps as usize != horizon || p.len() != horizon * task.act_dim {
                    return Err(CalibrateError::Mismatch { sim: h.sim_id, task: task.label.clone(), message: format!("policy rollout answer of {} values for job {job}, expected {}", p.len(), horizon * task.act_dim) });
                }
                if p.iter().any(|x| !x.is_finite()) {
                    return Err(CalibrateError::Simulator { sim: h.sim_id, message: format!("source policy produced non-finite actions for sequence {job}") });
                }
                out[job] = Some(p.to_vec());
            }
            Some(BatchKind::Error) => {
                return Err(CalibrateError::Simulator { sim: h.sim_id, message: read_error_message(&h, sample.payload()) })
            }
            _ => {}
        }
    }
    Ok(out.into_iter().flatten().collect())
}

fn run(cfg: &CalibrateConfig, task: &mut Resolved, transport: &Transport, fleet: &mut Fleet, progress: &dyn Progress) -> Result<CalibrationReport, CalibrateError> {
    let expected_hash = task_hash(&task.sim_task);
    // --- handshake: every simulator says hello with its dimensions and action bounds.
    let mut infos: Vec<Option<SimInfo>> = (0..cfg.sims).map(|_| None).collect();
    let started = Instant::now();
    while infos.iter().any(Option::is_none) {
        fleet.check_alive()?;
        if started.elapsed() > Duration::from_secs(120) {
            return Err(CalibrateError::Stalled { seconds: 120.0, done: 0, total: 0 });
        }
        let Some(sample) = transport.receive()? else {
            std::thread::sleep(Duration::from_millis(2));
            continue;
        };
        let h = *sample.user_header();
        if h.magic != MAGIC || h.version != WIRE_VERSION || (h.sim_id as usize) >= cfg.sims {
            continue;
        }
        match BatchKind::from_raw(h.kind) {
            Some(BatchKind::Hello) => {}
            Some(BatchKind::Error) => {
                return Err(CalibrateError::Simulator { sim: h.sim_id, message: read_error_message(&h, sample.payload()) })
            }
            _ => continue,
        }
        let mismatch = |message: String| CalibrateError::Mismatch { sim: h.sim_id, task: task.label.clone(), message };
        if h.task_hash != expected_hash {
            return Err(mismatch("it serves another task (task hash differs)".into()));
        }
        if h.source_obs_dim as usize != task.d_s {
            return Err(mismatch(format!("source obs_dim {} , expected {}", h.source_obs_dim, task.d_s)));
        }
        if h.act_dim as usize != task.act_dim {
            return Err(mismatch(format!("act_dim {}, expected {}", h.act_dim, task.act_dim)));
        }
        match task.d_t {
            Some(d) if d != h.obs_dim as usize => {
                return Err(mismatch(format!("target obs_dim {}, expected {d}", h.obs_dim)));
            }
            None => task.d_t = Some(h.obs_dim as usize),
            _ => {}
        }
        let p = sample.payload();
        if p.len() != 2 * task.act_dim {
            return Err(mismatch(format!("hello carries {} action-bound values, expected {}", p.len(), 2 * task.act_dim)));
        }
        infos[h.sim_id as usize] = Some(SimInfo { act_low: p[..task.act_dim].to_vec(), act_high: p[task.act_dim..].to_vec() });
    }
    let d_t = task.d_t.expect("set by the handshake");
    let d_s = task.d_s;
    let info = infos[0].as_ref().expect("all simulators said hello");
    if infos.iter().flatten().any(|i| i.act_low != info.act_low || i.act_high != info.act_high) {
        return Err(CalibrateError::Mismatch { sim: 0, task: task.label.clone(), message: "simulators disagree on action bounds".into() });
    }
    if info.act_low.iter().zip(&info.act_high).any(|(l, h)| !(l.is_finite() && h.is_finite() && l <= h)) {
        return Err(CalibrateError::Mismatch { sim: 0, task: task.label.clone(), message: "action bounds are not finite; random actions need a bounded Box".into() });
    }

    // --- plan: sequences × roles × chunks.
    // The paper uses H = d_T, the fewest equations that identify a linear map; an affine
    // fit has one more unknown per row, so the default grows by one.
    let horizon = cfg.horizon.unwrap_or(d_t + usize::from(cfg.affine));
    let sequences = match cfg.actions {
        ActionPlan::Random => random_sequences(cfg.seed, cfg.sequences, horizon, &info.act_low, &info.act_high),
        ActionPlan::Source => {
            progress.phase("source policy rollouts");
            policy_sequences(cfg, task, transport, fleet, horizon)?
        }
    };
    let max_dim = d_t.max(d_s);
    let by_memory = (8usize << 20) / (horizon * max_dim).max(1);
    let by_batch = MAX_BATCH_ELEMS / max_dim.max(1);
    let per_sim = (cfg.rollouts as usize).div_ceil(cfg.sims);
    let chunk_worlds = cfg.chunk_worlds.unwrap_or(256).min(by_memory.max(1)).min(by_batch.max(1)).min(per_sim.max(1)).max(1);
    let mut pending: VecDeque<(usize, Role, u64, u32)> = VecDeque::new();
    for job in 0..cfg.sequences {
        let mut t = 0u64;
        let mut s = 0u64;
        while t < cfg.rollouts || s < cfg.source_rollouts {
            for (role, next, total) in [(Role::Target, &mut t, cfg.rollouts), (Role::Source, &mut s, cfg.source_rollouts)] {
                if *next < total {
                    let n = (total - *next).min(chunk_worlds as u64);
                    pending.push_back((job, role, *next, n as u32));
                    *next += n;
                }
            }
        }
    }
    let total_chunks = pending.len();
    let mut acc: HashMap<(usize, Role), StepAccumulator> = HashMap::new();
    for job in 0..cfg.sequences {
        acc.insert((job, Role::Target), StepAccumulator::new(horizon, d_t));
        acc.insert((job, Role::Source), StepAccumulator::new(horizon, d_s));
    }
    let mut chunks: HashMap<u64, Chunk> = HashMap::new();
    let mut inflight = vec![0usize; cfg.sims];
    let mut next_chunk_id = 0u64;
    let mut done_chunks = 0usize;
    let mut target = Accounting::default();
    let mut source = Accounting::default();
    let target_total = cfg.rollouts * horizon as u64 * cfg.sequences as u64;
    let source_total = cfg.source_rollouts * horizon as u64 * cfg.sequences as u64;
    let mut last_seq: Vec<Option<u64>> = vec![None; cfg.sims];
    const MAX_INFLIGHT: usize = 2;

    progress.phase("sampling");
    let t0 = Instant::now();
    let mut last_progress = Instant::now();
    let mut last_arrival = Instant::now();
    let mut last_alive_check = Instant::now();
    let mut idle_polls = 0u32;
    let mut alive = vec![true; cfg.sims];
    let mut dead: Vec<String> = Vec::new();
    let mut discarded_chunks: std::collections::HashSet<u64> = std::collections::HashSet::new();
    while done_chunks < total_chunks {
        // Dispatch: keep every simulator busy with up to MAX_INFLIGHT chunks, least loaded first.
        while let Some(&(job, role, rb, n)) = pending.front() {
            let Some((sim, load)) = inflight.iter().enumerate().filter(|(s, _)| alive[*s]).min_by_key(|(_, l)| **l).map(|(s, l)| (s, *l)) else {
                break;
            };
            if load >= MAX_INFLIGHT {
                break;
            }
            pending.pop_front();
            let id = next_chunk_id;
            next_chunk_id += 1;
            let h = job_header(task, JobKind::OpenLoop, role, sim, job, id, rb, n, horizon as u32, cfg.seed);
            transport.send_job(sim, h, &sequences[job])?;
            let dim = if role == Role::Target { d_t } else { d_s };
            chunks.insert(id, Chunk { sim, job, role, rollout_begin: rb, worlds: n, steps_seen: vec![false; horizon], acc: StepAccumulator::new(horizon, dim), accepted: 0, nonfinite: 0 });
            inflight[sim] += 1;
        }

        let mut got_any = false;
        while let Some(sample) = transport.receive()? {
            got_any = true;
            let h = *sample.user_header();
            let payload = sample.payload();
            let role = Role::from_raw(h.role);
            let samples = h.num_steps as u64 * h.num_worlds as u64;
            let acct = if role == Some(Role::Source) { &mut source } else { &mut target };
            if h.magic != MAGIC || h.version != WIRE_VERSION || role.is_none() {
                acct.rejected.malformed += samples;
                acct.received += samples;
                continue;
            }
            if (h.sim_id as usize) < cfg.sims {
                if let Some(prev) = last_seq[h.sim_id as usize] {
                    if h.seq != prev + 1 {
                        return Err(CalibrateError::Accounting(format!("simulator {} batch sequence jumped from {prev} to {}: batches were lost", h.sim_id, h.seq)));
                    }
                }
                last_seq[h.sim_id as usize] = Some(h.seq);
            }
            let role = role.expect("checked");
            match BatchKind::from_raw(h.kind) {
                Some(BatchKind::Obs) => {
                    acct.received += samples;
                    last_arrival = Instant::now();
                    if h.task_hash != expected_hash {
                        acct.rejected.foreign += samples;
                        continue;
                    }
                    let want_dim = if role == Role::Target { d_t } else { d_s };
                    if h.obs_dim as usize != want_dim {
                        acct.rejected.foreign += samples;
                        continue;
                    }
                    if payload.len() != h.expected_len() {
                        acct.rejected.malformed += samples;
                        continue;
                    }
                    let Some(chunk) = chunks.get_mut(&h.chunk_id) else {
                        if discarded_chunks.contains(&h.chunk_id) {
                            acct.discarded += samples; // still in flight when its simulator died
                        } else {
                            acct.rejected.unknown_chunk += samples;
                        }
                        continue;
                    };
                    let (sb, ns) = (h.step_begin as usize, h.num_steps as usize);
                    if chunk.role != role || chunk.job as u64 != h.job_id || chunk.worlds != h.num_worlds || chunk.rollout_begin != h.rollout_begin || sb + ns > horizon {
                        acct.rejected.malformed += samples;
                        continue;
                    }
                    if chunk.steps_seen[sb..sb + ns].iter().any(|s| *s) {
                        acct.rejected.duplicate += samples;
                        continue;
                    }
                    chunk.steps_seen[sb..sb + ns].iter_mut().for_each(|s| *s = true);
                    match chunk.acc.add_batch(sb, ns, h.num_worlds as usize, payload) {
                        Ok(BatchOutcome::Accepted { .. }) => chunk.accepted += samples,
                        Ok(BatchOutcome::Rejected { .. }) => {
                            chunk.nonfinite += samples;
                            acct.rejected.nonfinite += samples;
                        }
                        Err(e) => return Err(CalibrateError::Fit(e.to_string())),
                    }
                }
                Some(BatchKind::ChunkDone) => {
                    let Some(chunk) = chunks.remove(&h.chunk_id) else {
                        continue;
                    };
                    let seen = chunk.steps_seen.iter().filter(|s| **s).count();
                    if seen != horizon {
                        return Err(CalibrateError::Accounting(format!("chunk {} finished with {seen} of {horizon} steps delivered", h.chunk_id)));
                    }
                    acc.get_mut(&(chunk.job, role))
                        .expect("accumulator per job and role")
                        .merge(&chunk.acc)
                        .map_err(|e| CalibrateError::Fit(e.to_string()))?;
                    acct.accumulated += chunk.accepted;
                    acct.sent += chunk.worlds as u64 * horizon as u64;
                    acct.rollouts += chunk.worlds as u64;
                    inflight[chunk.sim] -= 1;
                    done_chunks += 1;
                }
                Some(BatchKind::Error) => {
                    return Err(CalibrateError::Simulator { sim: h.sim_id, message: read_error_message(&h, payload) });
                }
                Some(BatchKind::Hello) | Some(BatchKind::Bye) | Some(BatchKind::Actions) => {}
                None => {
                    acct.rejected.malformed += samples;
                    acct.received += samples;
                }
            }
        }

        if last_progress.elapsed() > Duration::from_millis(100) {
            last_progress = Instant::now();
            progress.update(ProgressState { target_done: target.accumulated, target_total, source_done: source.accumulated, source_total });
        }
        if !got_any {
            if last_alive_check.elapsed() > Duration::from_millis(200) {
                last_alive_check = Instant::now();
                for (sim, why) in fleet.reap() {
                    alive[sim] = false;
                    dead.push(format!("simulator {sim} ({why})"));
                    // Its chunks go back to the front of the queue with the same seeds, so
                    // the run ends with exactly the samples of a fault-free run.
                    let lost: Vec<u64> = chunks.iter().filter(|(_, c)| c.sim == sim).map(|(id, _)| *id).collect();
                    for id in lost {
                        let c = chunks.remove(&id).expect("listed above");
                        let acct = if c.role == Role::Source { &mut source } else { &mut target };
                        acct.rejected.nonfinite -= c.nonfinite;
                        acct.discarded += c.accepted + c.nonfinite;
                        acct.reissued_chunks += 1;
                        discarded_chunks.insert(id);
                        pending.push_front((c.job, c.role, c.rollout_begin, c.worlds));
                    }
                    inflight[sim] = 0;
                    let _ = transport.node().try_cleanup_dead_nodes();
                    if !alive.iter().any(|a| *a) {
                        return Err(CalibrateError::Fleet(FleetError::Exited { sim, status: "all simulators died".into(), message: why }));
                    }
                }
                if last_arrival.elapsed() > cfg.stall_timeout {
                    return Err(CalibrateError::Stalled { seconds: cfg.stall_timeout.as_secs_f64(), done: done_chunks, total: total_chunks });
                }
            }
            // Spin briefly (a batch often follows at once), then sleep: a spinning runtime
            // would take a core from the simulators' MuJoCo threads on a 2-core machine,
            // and 200 µs is nothing against a chunk's ~100 ms of physics.
            idle_polls += 1;
            if idle_polls < 64 {
                std::thread::yield_now();
            } else {
                std::thread::sleep(Duration::from_micros(200));
            }
        } else {
            idle_polls = 0;
        }
    }
    let sampling_s = t0.elapsed().as_secs_f64();
    progress.update(ProgressState { target_done: target.accumulated, target_total, source_done: source.accumulated, source_total });
    for (name, a) in [("target", &target), ("source", &source)] {
        // Every sample of a completed chunk is accumulated or quarantined; everything that
        // arrived is accumulated, rejected, or discarded with a dead simulator's chunk.
        if a.sent != a.accumulated + a.rejected.nonfinite || a.received != a.accumulated + a.rejected.total() + a.discarded {
            return Err(CalibrateError::Accounting(format!(
                "{name}: sent {}, received {}, accumulated {}, rejected {} ({} non-finite), discarded {}",
                a.sent, a.received, a.accumulated, a.rejected.total(), a.rejected.nonfinite, a.discarded
            )));
        }
    }

    // --- fit.
    progress.phase("fitting");
    let t_fit = Instant::now();
    let mut eq = Equations::new(d_s, d_t, cfg.affine);
    for job in 0..cfg.sequences {
        let ps = acc[&(job, Role::Source)].feature_sums().map_err(|e| CalibrateError::Fit(format!("source job {job}: {e}")))?;
        let pt = acc[&(job, Role::Target)].feature_sums().map_err(|e| CalibrateError::Fit(format!("target job {job}: {e}")))?;
        eq.push_job(&ps, &pt).map_err(|e| CalibrateError::Fit(e.to_string()))?;
    }
    let opts = LinFitOptions { affine: cfg.affine, ridge: cfg.ridge, ..LinFitOptions::default() };
    let fit = fit_lin(&eq, &opts).map_err(|e| CalibrateError::Fit(e.to_string()))?;
    let fit_s = t_fit.elapsed().as_secs_f64();

    // --- verify against the ground truth, only now that the fit is done.
    let (err_id, err_raw) = match task.spec.as_ref().and_then(|s| s.ground_truth_undo.as_ref()) {
        Some(gt) => {
            let e = undo_error_max(&fit.a, fit.b.as_deref(), &gt.dense_a(), Some(&gt.bias), &fit)
                .map_err(|e| CalibrateError::Fit(format!("verification against the ground truth: {e}")))?;
            (Some(e.max_abs_identifiable), Some(e.max_abs))
        }
        None => (None, None),
    };

    let d = &fit.diagnostics;
    let report = CalibrationReport {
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
        actions: match cfg.actions { ActionPlan::Random => "random", ActionPlan::Source => "source" }.into(),
        affine: cfg.affine,
        ridge: cfg.ridge,
        lambda_min: d.lambda_min,
        lambda_max: d.lambda_max,
        condition_number: d.condition_number,
        rank: d.rank,
        unknowns: d.unknowns_per_row,
        equations: d.equations,
        residual: d.residual_rms,
        residual_max: d.residual_max,
        undo_error_max: err_id,
        undo_error_max_raw: err_raw,
        env_steps_per_s: (target.accumulated + source.accumulated) as f64 / sampling_s,
        target_steps_per_s: target.accumulated as f64 / sampling_s,
        sampling_s,
        fit_s,
        sims: cfg.sims,
        seed: cfg.seed,
        dead_simulators: dead,
        target,
        source_accounting: source,
        out: cfg.out.display().to_string(),
    };
    let map = UndoMap::from_fit(&task.label, &task.source, &fit, report.target_samples, serde_json::to_value(&report).unwrap_or_default());
    map.save(&cfg.out).map_err(|e| CalibrateError::MapFile(e.to_string()))?;
    Ok(report)
}
