//! A sampling session: simulators up, handshake, open-loop chunks out, batches in, every
//! sample accounted for — the part every calibration method shares.
//!
//! - [`Session`]: one run's transport and simulator fleet, started by [`Session::start`]
//!   (spawn + handshake: dimensions and action bounds). Dropping it shuts the simulators down.
//! - [`ChunkSink`]: what a fitting method does with the observations. The session hands each
//!   chunk's batches to the sink's per-chunk [`ChunkSink::Partial`] state and calls
//!   [`ChunkSink::commit`] only when the simulator reports the chunk complete; a chunk lost
//!   with a dead simulator is dropped and re-issued with the same seeds, so a sink never sees
//!   a sample twice and the run ends with exactly the samples of a fault-free run.
//! - [`SamplingPlan`] → [`ChunkSpec`]s: which rollouts of which sequence in which role.
//! - [`Accounting`]: per role, `sent == accumulated + rejected.nonfinite` and
//!   `received == accumulated + rejected + discarded`, checked at the end of every
//!   [`Session::sample`].

use std::collections::{HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};

use lumos_wire::{task_hash, BatchHeader, BatchKind, JobHeader, JobKind, Role, ServiceNames, MAGIC, MAX_BATCH_ELEMS, WIRE_VERSION};
use serde::{Deserialize, Serialize};

use crate::calibrate::CalibrateError;

// Jobs in flight per simulator. Job delivery is back-pressured (`JOB_BUFFER` jobs per
// simulator), and a simulator blocks on answers nobody reads (`OBS_BUFFER` batches): sending
// every job at once deadlocks from about OBS_BUFFER + JOB_BUFFER jobs on. A small cap per
// simulator keeps each one busy (the next job is queued while it runs one) and the runtime
// reading. A rollout chunk runs long enough that one more queued behind it keeps the
// simulator busy; policy rollouts are short, so four hide the round trip.
const MAX_CHUNKS_IN_FLIGHT: usize = 2;
const MAX_POLICY_ROLLOUTS_IN_FLIGHT: usize = 4;
use crate::fleet::{Fleet, FleetError, SimLaunch};
use crate::project::Project;
use crate::task::TaskSpec;
use crate::transport::Transport;

/// Which simulators to start, for which task.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    /// Built-in target task; ignored when `target_env` is set.
    pub task: String,
    /// A user's own target, `pkg.module:make_env`.
    pub target_env: Option<String>,
    /// Registered source of the user's target (required with `target_env`).
    pub source: Option<String>,
    /// Simulator processes.
    pub sims: usize,
    /// MuJoCo threads per simulator.
    pub threads_per_sim: usize,
    /// `cpu` or `warp`.
    pub backend: String,
    /// Run seed (initial states of every rollout derive from it).
    pub seed: u64,
    /// Give up when no batch arrives for this long.
    pub stall_timeout: Duration,
    /// Extra command-line arguments of every simulator (e.g. deployment wait mode).
    pub sim_args: Vec<String>,
}

/// The resolved identity of a session's task.
#[derive(Debug, Clone)]
pub struct Resolved {
    /// Task label (`rotated-swimmer`, or `user:<target_env>`).
    pub label: String,
    /// Task name the simulators are started with (the source name for a user's target).
    pub sim_task: String,
    /// Source task.
    pub source: String,
    /// Source dimension.
    pub d_s: usize,
    /// Target dimension (known after the handshake for a user's target).
    pub d_t: Option<usize>,
    /// Action dimension.
    pub act_dim: usize,
    /// The task file of a built-in task.
    pub spec: Option<TaskSpec>,
}

/// Finds the task of `cfg` (task file, or the registered source of a user's target).
pub fn resolve(project: &Project, cfg: &SessionConfig) -> Result<Resolved, CalibrateError> {
    let dir = project.tasks_dir();
    match (&cfg.target_env, &cfg.source) {
        (Some(env), Some(source)) => {
            let src = TaskSpec::load(&dir, source)?;
            if src.family != "source" {
                return Err(CalibrateError::Config(format!("--source {source} is not a source task (family {})", src.family)));
            }
            Ok(Resolved { label: format!("user:{env}"), sim_task: source.clone(), source: source.clone(), d_s: src.obs_dim, d_t: None, act_dim: src.act_dim, spec: None })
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

/// Why an observation batch was not accumulated.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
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
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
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

impl Accounting {
    /// Adds another round's accounting to this one.
    pub fn add(&mut self, o: &Accounting) {
        self.sent += o.sent;
        self.received += o.received;
        self.accumulated += o.accumulated;
        self.rejected.nonfinite += o.rejected.nonfinite;
        self.rejected.malformed += o.rejected.malformed;
        self.rejected.foreign += o.rejected.foreign;
        self.rejected.duplicate += o.rejected.duplicate;
        self.rejected.unknown_chunk += o.rejected.unknown_chunk;
        self.discarded += o.discarded;
        self.reissued_chunks += o.reissued_chunks;
        self.rollouts += o.rollouts;
    }

    /// Checks the two accounting identities; `name` labels the error.
    pub fn check(&self, name: &str) -> Result<(), CalibrateError> {
        // Every sample of a completed chunk is accumulated or quarantined; everything that
        // arrived is accumulated, rejected, or discarded with a dead simulator's chunk.
        if self.sent != self.accumulated + self.rejected.nonfinite || self.received != self.accumulated + self.rejected.total() + self.discarded {
            return Err(CalibrateError::Accounting(format!(
                "{name}: sent {}, received {}, accumulated {}, rejected {} ({} non-finite), discarded {}",
                self.sent,
                self.received,
                self.accumulated,
                self.rejected.total(),
                self.rejected.nonfinite,
                self.discarded
            )));
        }
        Ok(())
    }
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

/// What a chunk is: `worlds` rollouts of sequence `job` in `role`, rollouts
/// `rollout_begin..rollout_begin + worlds`, `horizon` observations of `dim` each.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkMeta {
    /// Sequence index into [`SamplingPlan::sequences`].
    pub job: usize,
    /// Source or target.
    pub role: Role,
    /// First rollout index of the chunk.
    pub rollout_begin: u64,
    /// Rollouts in the chunk.
    pub worlds: usize,
    /// Observations per rollout.
    pub horizon: usize,
    /// Observation dimension of `role`.
    pub dim: usize,
}

/// Result of [`ChunkSink::add`] for a well-shaped batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AddOutcome {
    /// The batch was taken.
    Accepted,
    /// The batch holds NaN or Inf and was quarantined whole (the sink's state is unchanged).
    NonFinite,
}

/// A sink's own failure (shape errors, fitting errors), as text for the user.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct SinkError(pub String);

/// What a calibration method does with the observations of completed chunks.
pub trait ChunkSink {
    /// Per-chunk state while its batches arrive.
    type Partial;
    /// A chunk was issued.
    fn begin(&mut self, meta: &ChunkMeta) -> Self::Partial;
    /// A batch of steps `step_begin..step_begin + num_steps` of the chunk arrived, laid out
    /// `[num_steps][worlds][dim]`. Each step range arrives exactly once.
    fn add(&mut self, part: &mut Self::Partial, meta: &ChunkMeta, step_begin: usize, num_steps: usize, obs: &[f32]) -> Result<AddOutcome, SinkError>;
    /// The simulator reported the chunk complete: its data may now be used.
    fn commit(&mut self, part: Self::Partial, meta: &ChunkMeta) -> Result<(), SinkError>;
    /// No batch is waiting: a chance for bounded background work (a few ms at most),
    /// such as gradient steps of an online fit.
    fn idle(&mut self) -> Result<(), SinkError> {
        Ok(())
    }
}

/// One chunk to sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkSpec {
    /// Sequence index.
    pub job: usize,
    /// Role.
    pub role: Role,
    /// First rollout index.
    pub rollout_begin: u64,
    /// Rollouts.
    pub worlds: u32,
}

/// Open-loop rollouts to run: for each sequence, `rollouts` target and `source_rollouts`
/// source rollouts numbered from `first_rollout`, in chunks of at most `chunk_worlds`.
#[derive(Debug, Clone)]
pub struct SamplingPlan {
    /// Action sequences, each `horizon - 1` (or more) rows of `act_dim`, row-major.
    pub sequences: Vec<Vec<f32>>,
    /// Observations per rollout.
    pub horizon: usize,
    /// Target rollouts per sequence.
    pub rollouts: u64,
    /// Source rollouts per sequence.
    pub source_rollouts: u64,
    /// Rollout index of the first rollout (a later round starts where the previous ended,
    /// so its initial states are fresh draws).
    pub first_rollout: u64,
    /// Rollouts per chunk.
    pub chunk_worlds: usize,
}

impl SamplingPlan {
    /// The chunks of the plan, target and source interleaved per sequence.
    pub fn chunks(&self) -> Vec<ChunkSpec> {
        let cw = self.chunk_worlds.max(1) as u64;
        let mut out = Vec::new();
        for job in 0..self.sequences.len() {
            let (mut t, mut s) = (0u64, 0u64);
            while t < self.rollouts || s < self.source_rollouts {
                for (role, next, total) in [(Role::Target, &mut t, self.rollouts), (Role::Source, &mut s, self.source_rollouts)] {
                    if *next < total {
                        let n = (total - *next).min(cw);
                        out.push(ChunkSpec { job, role, rollout_begin: self.first_rollout + *next, worlds: n as u32 });
                        *next += n;
                    }
                }
            }
        }
        out
    }
}

/// What one [`Session::sample`] call did.
#[derive(Debug, Clone, Default)]
pub struct SamplingOutcome {
    /// Target accounting.
    pub target: Accounting,
    /// Source accounting.
    pub source: Accounting,
    /// Seconds spent sampling.
    pub sampling_s: f64,
    /// Simulators that died during this call (their chunks were re-issued).
    pub dead: Vec<String>,
}

/// Default rollouts per chunk for observations of `max_dim` over `horizon` steps.
///
/// Always: one env step of a chunk within one batch (`MAX_BATCH_ELEMS`) and every
/// simulator busy (`per_sim` rollouts of the role with most rollouts per simulator).
/// `streamed` backends (warp) publish each env step straight from the device, so a chunk is
/// one GPU batch and its default is the largest chunk allowed; the CPU backend builds a
/// float64 (horizon, n, d) array per chunk, so its chunks stay within 8 Mi floats and 256
/// rollouts.
pub fn default_chunk_worlds(horizon: usize, max_dim: usize, per_sim: usize, requested: Option<usize>, streamed: bool) -> usize {
    let by_batch = MAX_BATCH_ELEMS / max_dim.max(1);
    let want = if streamed {
        requested.unwrap_or(usize::MAX)
    } else {
        let by_memory = (8usize << 20) / (horizon * max_dim).max(1);
        requested.unwrap_or(256).min(by_memory.max(1))
    };
    want.min(by_batch.max(1)).min(per_sim.max(1)).max(1)
}

struct SimInfo {
    act_low: Vec<f32>,
    act_high: Vec<f32>,
}

struct Chunk<P> {
    sim: usize,
    meta: ChunkMeta,
    steps_seen: Vec<bool>,
    part: P,
    accepted: u64,
    nonfinite: u64,
}

/// One run's simulators and transport; see the module docs.
pub struct Session {
    cfg: SessionConfig,
    task: Resolved,
    transport: Transport,
    fleet: Fleet,
    d_t: usize,
    act_low: Vec<f32>,
    act_high: Vec<f32>,
    last_seq: Vec<Option<u64>>,
    alive: Vec<bool>,
    dead_at_start: Vec<String>,
    next_chunk_id: u64,
}

fn unique_run_id() -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    format!("r{}_{:x}", std::process::id(), nanos & 0xffff_ffff)
}

/// Checks a user-chosen run id: it becomes part of iceoryx2 service names.
pub fn check_run_id(id: &str) -> Result<(), CalibrateError> {
    if id.is_empty() || id.len() > 64 || !id.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
        return Err(CalibrateError::Config(format!("--run-id must be 1 to 64 characters of [A-Za-z0-9_-], got '{id}'")));
    }
    Ok(())
}

pub(crate) fn read_error_message(h: &BatchHeader, payload: &[f32]) -> String {
    let bytes: Vec<u8> = payload.iter().flat_map(|f| f.to_ne_bytes()).take(h.num_worlds as usize).collect();
    String::from_utf8_lossy(&bytes).into_owned()
}

impl Session {
    /// Validates `cfg`, starts the simulators and waits for every one's hello.
    pub fn start(project: &Project, cfg: &SessionConfig, progress: &dyn Progress) -> Result<Session, CalibrateError> {
        Self::start_with_run_id(project, cfg, None, progress)
    }

    /// [`Session::start`] on the services of `run_id` (`[A-Za-z0-9_-]`, at most 64
    /// characters) instead of a fresh id unique to this process; a second runtime on the
    /// same id is refused.
    pub fn start_with_run_id(project: &Project, cfg: &SessionConfig, run_id: Option<&str>, progress: &dyn Progress) -> Result<Session, CalibrateError> {
        if !(1..=64).contains(&cfg.sims) {
            return Err(CalibrateError::Config(format!("--sims must be in 1..=64, got {}", cfg.sims)));
        }
        if let Some(id) = run_id {
            check_run_id(id)?;
        }
        let task = resolve(project, cfg)?;
        let names = ServiceNames::new(run_id.map(str::to_string).unwrap_or_else(unique_run_id));
        progress.phase("starting simulators");
        let transport = Transport::create(names.clone(), cfg.sims)?;
        let launch = SimLaunch {
            task: task.sim_task.clone(),
            target_env: cfg.target_env.clone(),
            source: cfg.source.clone(),
            threads: cfg.threads_per_sim,
            backend: cfg.backend.clone(),
            extra_args: cfg.sim_args.clone(),
        };
        let fleet = Fleet::spawn(project, names.run_id(), cfg.sims, &launch)?;
        let mut s = Session {
            cfg: cfg.clone(),
            task,
            transport,
            fleet,
            d_t: 0,
            act_low: Vec::new(),
            act_high: Vec::new(),
            last_seq: vec![None; cfg.sims],
            alive: vec![true; cfg.sims],
            dead_at_start: Vec::new(),
            next_chunk_id: 0,
        };
        s.handshake()?; // on error, Drop shuts the fleet down
        Ok(s)
    }

    /// The task.
    pub fn task(&self) -> &Resolved {
        &self.task
    }
    /// Target observation dimension.
    pub fn d_t(&self) -> usize {
        self.d_t
    }
    /// Source observation dimension.
    pub fn d_s(&self) -> usize {
        self.task.d_s
    }
    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        self.task.act_dim
    }
    /// Lower action bounds.
    pub fn act_low(&self) -> &[f32] {
        &self.act_low
    }
    /// Upper action bounds.
    pub fn act_high(&self) -> &[f32] {
        &self.act_high
    }
    /// Simulator processes.
    pub fn sims(&self) -> usize {
        self.cfg.sims
    }
    /// The session's configuration.
    pub fn config(&self) -> &SessionConfig {
        &self.cfg
    }
    /// The run id (service names are `lumos/<run_id>/...`).
    pub fn run_id(&self) -> &str {
        self.transport.names().run_id()
    }
    /// Dead nodes of crashed earlier runs removed when this session started.
    pub fn stale_cleanup(&self) -> crate::transport::StaleCleanup {
        self.transport.stale_cleanup()
    }
    /// Process ids of the simulators.
    pub fn sim_pids(&self) -> Vec<u32> {
        (0..self.fleet.len()).map(|s| self.fleet.pid(s)).collect()
    }

    /// The run's transport (deployment adds its own services to its node).
    pub fn transport(&self) -> &Transport {
        &self.transport
    }

    /// A simulator that exited since the last call, with its last words.
    pub fn dead_simulator(&mut self) -> Option<String> {
        self.fleet.reap().into_iter().next().map(|(sim, why)| {
            self.alive[sim] = false;
            format!("simulator {sim} exited ({why})")
        })
    }

    /// A job header of this session's task and seed.
    #[allow(clippy::too_many_arguments)]
    pub fn job_header(&self, kind: JobKind, role: Role, sim: usize, job: usize, chunk: u64, rollout_begin: u64, worlds: u32, horizon: u32) -> JobHeader {
        JobHeader {
            magic: MAGIC,
            version: WIRE_VERSION,
            task_hash: task_hash(&self.task.sim_task),
            job_id: job as u64,
            chunk_id: chunk,
            rollout_begin,
            seed: self.cfg.seed,
            kind: kind as u32,
            role: role as u32,
            num_worlds: worlds,
            horizon,
            act_dim: self.task.act_dim as u32,
            sim_id: sim as u32,
        }
    }

    /// Checks the per-simulator batch sequence (lossless transport: a gap is a bug).
    fn check_seq(&mut self, h: &BatchHeader) -> Result<(), CalibrateError> {
        if (h.sim_id as usize) < self.cfg.sims {
            if let Some(prev) = self.last_seq[h.sim_id as usize] {
                if h.seq != prev + 1 {
                    return Err(CalibrateError::Accounting(format!("simulator {} batch sequence jumped from {prev} to {}: batches were lost", h.sim_id, h.seq)));
                }
            }
            self.last_seq[h.sim_id as usize] = Some(h.seq);
        }
        Ok(())
    }

    fn handshake(&mut self) -> Result<(), CalibrateError> {
        let expected_hash = task_hash(&self.task.sim_task);
        let mut infos: Vec<Option<SimInfo>> = (0..self.cfg.sims).map(|_| None).collect();
        let started = Instant::now();
        while infos.iter().enumerate().any(|(i, x)| x.is_none() && self.alive[i]) {
            // A simulator killed before its hello (a crash, an OOM kill) leaves the others to
            // do the work; one that exits with its own message (bad task, bad target env)
            // fails the run with that message, since the others would fail the same way.
            for (sim, why) in self.fleet.reap() {
                if !self.fleet.was_killed(sim) || self.alive.iter().filter(|a| **a).count() == 1 {
                    std::thread::sleep(Duration::from_millis(100)); // let the stderr reader catch the last line
                    let status = why.split_once(": ").map(|(st, _)| st.to_string()).unwrap_or(why);
                    return Err(CalibrateError::Fleet(FleetError::Exited { sim, status, message: self.fleet.last_words(sim) }));
                }
                self.alive[sim] = false;
                self.dead_at_start.push(format!("simulator {sim} ({why})"));
                let _ = self.transport.node().try_cleanup_dead_nodes();
            }
            if started.elapsed() > Duration::from_secs(120) {
                return Err(CalibrateError::Stalled { seconds: 120.0, done: 0, total: 0 });
            }
            let Some(sample) = self.transport.receive()? else {
                std::thread::sleep(Duration::from_millis(2));
                continue;
            };
            let h = *sample.user_header();
            if h.magic != MAGIC || h.version != WIRE_VERSION || (h.sim_id as usize) >= self.cfg.sims {
                continue;
            }
            // Only the processes this session spawned take part: a simulator started by hand
            // on the run's services (which may have grabbed a slot before its owner
            // subscribed) is ignored, and the slot's owner then exits with its own message.
            if h.pid != 0 && h.pid != self.fleet.pid(h.sim_id as usize) {
                continue;
            }
            self.check_seq(&h)?;
            match BatchKind::from_raw(h.kind) {
                Some(BatchKind::Hello) => {}
                Some(BatchKind::Error) => return Err(CalibrateError::Simulator { sim: h.sim_id, message: read_error_message(&h, sample.payload()) }),
                _ => continue,
            }
            let task = &mut self.task;
            let mismatch = |message: String| CalibrateError::Mismatch { sim: h.sim_id, task: task.label.clone(), message };
            if h.task_hash != expected_hash {
                return Err(mismatch("it serves another task (task hash differs)".into()));
            }
            if h.source_obs_dim as usize != task.d_s {
                return Err(mismatch(format!("source obs_dim {}, expected {}", h.source_obs_dim, task.d_s)));
            }
            if h.act_dim as usize != task.act_dim {
                return Err(mismatch(format!("act_dim {}, expected {}", h.act_dim, task.act_dim)));
            }
            match task.d_t {
                Some(d) if d != h.obs_dim as usize => return Err(mismatch(format!("target obs_dim {}, expected {d}", h.obs_dim))),
                None => task.d_t = Some(h.obs_dim as usize),
                _ => {}
            }
            let p = sample.payload();
            if p.len() != 2 * task.act_dim {
                return Err(mismatch(format!("hello carries {} action-bound values, expected {}", p.len(), 2 * task.act_dim)));
            }
            infos[h.sim_id as usize] = Some(SimInfo { act_low: p[..task.act_dim].to_vec(), act_high: p[task.act_dim..].to_vec() });
        }
        let first = infos.iter().position(Option::is_some).expect("a live simulator said hello");
        let info = infos[first].take().expect("present");
        let label = self.task.label.clone();
        if infos.iter().flatten().any(|i| i.act_low != info.act_low || i.act_high != info.act_high) {
            return Err(CalibrateError::Mismatch { sim: 0, task: label, message: "simulators disagree on action bounds".into() });
        }
        if info.act_low.iter().zip(&info.act_high).any(|(l, h)| !(l.is_finite() && h.is_finite() && l <= h)) {
            return Err(CalibrateError::Mismatch { sim: 0, task: label, message: "action bounds are not finite; random actions need a bounded Box".into() });
        }
        self.d_t = self.task.d_t.expect("set by the handshake");
        self.act_low = info.act_low;
        self.act_high = info.act_high;
        Ok(())
    }

    /// Source-anchored sequences: sequence `j` is the actions of one rollout of the shipped
    /// source policy in the source task, run by simulator `j % sims` (free source samples).
    pub fn policy_sequences(&mut self, count: usize, horizon: usize) -> Result<Vec<Vec<f32>>, CalibrateError> {
        // Rollout index u32::MAX keeps the policy's initial state apart from every open-loop rollout's.
        const POLICY_ROLLOUT: u64 = u32::MAX as u64;
        let live: Vec<usize> = (0..self.cfg.sims).filter(|s| self.alive[*s]).collect();
        let sim_of = |job: usize| live[job % live.len()];
        let mut in_flight = vec![0usize; self.cfg.sims];
        let mut next = 0usize;
        let act_dim = self.task.act_dim;
        let mut out: Vec<Option<Vec<f32>>> = vec![None; count];
        let mut last_progress = Instant::now();
        while out.iter().any(Option::is_none) {
            while next < count && in_flight[sim_of(next)] < MAX_POLICY_ROLLOUTS_IN_FLIGHT {
                let sim = sim_of(next);
                let h = self.job_header(JobKind::PolicyRollout, Role::Source, sim, next, u64::MAX - next as u64, POLICY_ROLLOUT, 1, horizon as u32);
                self.transport.send_job(sim, h, &[])?;
                in_flight[sim] += 1;
                next += 1;
            }
            let Some(sample) = self.transport.receive()? else {
                self.fleet.check_alive()?;
                if last_progress.elapsed() > self.cfg.stall_timeout {
                    return Err(CalibrateError::Stalled { seconds: self.cfg.stall_timeout.as_secs_f64(), done: out.iter().flatten().count(), total: count });
                }
                std::thread::sleep(Duration::from_millis(1));
                continue;
            };
            let h = *sample.user_header();
            self.check_seq(&h)?;
            match BatchKind::from_raw(h.kind) {
                Some(BatchKind::Actions) => {
                    let job = h.job_id as usize;
                    let p = sample.payload();
                    if job >= count || h.num_steps as usize != horizon || p.len() != horizon * act_dim {
                        return Err(CalibrateError::Mismatch {
                            sim: h.sim_id,
                            task: self.task.label.clone(),
                            message: format!("policy rollout answer of {} values for job {job}, expected {}", p.len(), horizon * act_dim),
                        });
                    }
                    if p.iter().any(|x| !x.is_finite()) {
                        return Err(CalibrateError::Simulator { sim: h.sim_id, message: format!("source policy produced non-finite actions for sequence {job}") });
                    }
                    if out[job].replace(p.to_vec()).is_none() {
                        in_flight[sim_of(job)] -= 1;
                        last_progress = Instant::now();
                    }
                }
                Some(BatchKind::Error) => return Err(CalibrateError::Simulator { sim: h.sim_id, message: read_error_message(&h, sample.payload()) }),
                _ => {}
            }
        }
        Ok(out.into_iter().flatten().collect())
    }

    /// Runs every chunk of `plan`, feeding `sink`; see [`Session::sample_chunks`].
    pub fn sample<S: ChunkSink>(&mut self, plan: &SamplingPlan, sink: &mut S, progress: &dyn Progress) -> Result<SamplingOutcome, CalibrateError> {
        let chunks = plan.chunks();
        self.sample_chunks(&plan.sequences, plan.horizon, &chunks, sink, progress)
    }

    /// Runs `chunks` (each an open-loop rollout batch of `sequences[job]` over `horizon`
    /// steps), keeping every live simulator busy, and feeds `sink`. A simulator that dies
    /// has its chunks re-issued to the others with the same seeds. Returns this call's
    /// accounting, checked.
    pub fn sample_chunks<S: ChunkSink>(&mut self, sequences: &[Vec<f32>], horizon: usize, chunks_todo: &[ChunkSpec], sink: &mut S, progress: &dyn Progress) -> Result<SamplingOutcome, CalibrateError> {
        let (d_t, d_s) = (self.d_t, self.task.d_s);
        let expected_hash = task_hash(&self.task.sim_task);
        let need = horizon.saturating_sub(1) * self.task.act_dim;
        if let Some((j, s)) = sequences.iter().enumerate().find(|(_, s)| s.len() < need) {
            return Err(CalibrateError::Config(format!("action sequence {j} has {} values, horizon {horizon} needs {need}", s.len())));
        }
        if let Some(c) = chunks_todo.iter().find(|c| c.job >= sequences.len() || c.worlds == 0) {
            return Err(CalibrateError::Config(format!("chunk {c:?} names no sequence or no rollouts")));
        }
        let mut pending: VecDeque<ChunkSpec> = chunks_todo.iter().copied().collect();
        let total_chunks = pending.len();
        let target_total: u64 = chunks_todo.iter().filter(|c| c.role == Role::Target).map(|c| c.worlds as u64 * horizon as u64).sum();
        let source_total: u64 = chunks_todo.iter().filter(|c| c.role == Role::Source).map(|c| c.worlds as u64 * horizon as u64).sum();
        let mut chunks: HashMap<u64, Chunk<S::Partial>> = HashMap::new();
        let mut inflight = vec![0usize; self.cfg.sims];
        let mut done_chunks = 0usize;
        let mut target = Accounting::default();
        let mut source = Accounting::default();
        let mut dead: Vec<String> = std::mem::take(&mut self.dead_at_start);
        let mut discarded_chunks: HashSet<u64> = HashSet::new();

        progress.phase("sampling");
        let t0 = Instant::now();
        let mut last_progress = Instant::now();
        let mut last_arrival = Instant::now();
        let mut last_alive_check = Instant::now();
        let mut idle_polls = 0u32;
        while done_chunks < total_chunks {
            // Dispatch: keep every simulator busy with up to MAX_CHUNKS_IN_FLIGHT chunks, least loaded first.
            while let Some(&spec) = pending.front() {
                let alive = &self.alive;
                let Some((sim, load)) = inflight.iter().enumerate().filter(|(s, _)| alive[*s]).min_by_key(|(_, l)| **l).map(|(s, l)| (s, *l)) else {
                    break;
                };
                if load >= MAX_CHUNKS_IN_FLIGHT {
                    break;
                }
                pending.pop_front();
                let id = self.next_chunk_id;
                self.next_chunk_id += 1;
                let h = self.job_header(JobKind::OpenLoop, spec.role, sim, spec.job, id, spec.rollout_begin, spec.worlds, horizon as u32);
                self.transport.send_job(sim, h, &sequences[spec.job])?;
                let dim = if spec.role == Role::Target { d_t } else { d_s };
                let meta = ChunkMeta { job: spec.job, role: spec.role, rollout_begin: spec.rollout_begin, worlds: spec.worlds as usize, horizon, dim };
                let part = sink.begin(&meta);
                chunks.insert(id, Chunk { sim, meta, steps_seen: vec![false; horizon], part, accepted: 0, nonfinite: 0 });
                inflight[sim] += 1;
            }

            let mut got_any = false;
            while let Some(sample) = self.transport.receive()? {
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
                self.check_seq(&h)?;
                let role = role.expect("checked");
                let acct = if role == Role::Source { &mut source } else { &mut target };
                match BatchKind::from_raw(h.kind) {
                    Some(BatchKind::Obs) => {
                        acct.received += samples;
                        last_arrival = Instant::now();
                        let want_dim = if role == Role::Target { d_t } else { d_s };
                        if h.task_hash != expected_hash || h.obs_dim as usize != want_dim {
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
                        let m = &chunk.meta;
                        if m.role != role || m.job as u64 != h.job_id || m.worlds != h.num_worlds as usize || m.rollout_begin != h.rollout_begin || sb + ns > horizon {
                            acct.rejected.malformed += samples;
                            continue;
                        }
                        if chunk.steps_seen[sb..sb + ns].iter().any(|s| *s) {
                            acct.rejected.duplicate += samples;
                            continue;
                        }
                        chunk.steps_seen[sb..sb + ns].iter_mut().for_each(|s| *s = true);
                        match sink.add(&mut chunk.part, &chunk.meta, sb, ns, payload).map_err(|e| CalibrateError::Fit(e.0))? {
                            AddOutcome::Accepted => chunk.accepted += samples,
                            AddOutcome::NonFinite => {
                                chunk.nonfinite += samples;
                                acct.rejected.nonfinite += samples;
                            }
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
                        sink.commit(chunk.part, &chunk.meta).map_err(|e| CalibrateError::Fit(e.0))?;
                        acct.accumulated += chunk.accepted;
                        acct.sent += chunk.meta.worlds as u64 * horizon as u64;
                        acct.rollouts += chunk.meta.worlds as u64;
                        inflight[chunk.sim] -= 1;
                        done_chunks += 1;
                    }
                    Some(BatchKind::Error) => {
                        return Err(CalibrateError::Simulator { sim: h.sim_id, message: read_error_message(&h, payload) });
                    }
                    Some(BatchKind::Hello) | Some(BatchKind::Bye) | Some(BatchKind::Actions) => {}
                    // Deployment kinds have no place in a calibration: counted as malformed.
                    Some(BatchKind::Step | BatchKind::StepActions | BatchKind::Episode | BatchKind::Latency) => {
                        acct.rejected.malformed += samples;
                        acct.received += samples;
                    }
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
                    for (sim, why) in self.fleet.reap() {
                        self.alive[sim] = false;
                        dead.push(format!("simulator {sim} ({why})"));
                        // Its chunks go back to the front of the queue with the same seeds, so
                        // the run ends with exactly the samples of a fault-free run.
                        let lost: Vec<u64> = chunks.iter().filter(|(_, c)| c.sim == sim).map(|(id, _)| *id).collect();
                        for id in lost {
                            let c = chunks.remove(&id).expect("listed above");
                            let acct = if c.meta.role == Role::Source { &mut source } else { &mut target };
                            acct.rejected.nonfinite -= c.nonfinite;
                            acct.discarded += c.accepted + c.nonfinite;
                            acct.reissued_chunks += 1;
                            discarded_chunks.insert(id);
                            pending.push_front(ChunkSpec { job: c.meta.job, role: c.meta.role, rollout_begin: c.meta.rollout_begin, worlds: c.meta.worlds as u32 });
                        }
                        inflight[sim] = 0;
                        let _ = self.transport.node().try_cleanup_dead_nodes();
                        if !self.alive.iter().any(|a| *a) {
                            return Err(CalibrateError::Fleet(FleetError::Exited { sim, status: "all simulators died".into(), message: why }));
                        }
                    }
                    if last_arrival.elapsed() > self.cfg.stall_timeout {
                        return Err(CalibrateError::Stalled { seconds: self.cfg.stall_timeout.as_secs_f64(), done: done_chunks, total: total_chunks });
                    }
                }
                sink.idle().map_err(|e| CalibrateError::Fit(e.0))?;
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
        target.check("target")?;
        source.check("source")?;
        Ok(SamplingOutcome { target, source, sampling_s, dead })
    }
}

impl Drop for Session {
    fn drop(&mut self) {
        // Shut down politely whatever happened; stragglers are killed.
        for sim in 0..self.fleet.len() {
            let h = self.job_header(JobKind::Shutdown, Role::Target, sim, 0, 0, 0, 0, 0);
            let _ = self.transport.send_job(sim, h, &[]);
        }
        self.fleet.wait_or_kill(Duration::from_secs(5));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_chunks_stay_within_memory_and_256() {
        // HalfCheetah, H = 17: 256 by default, the request honoured below the caps.
        assert_eq!(default_chunk_worlds(17, 17, 10_000, None, false), 256);
        assert_eq!(default_chunk_worlds(17, 17, 10_000, Some(1000), false), 1000);
        // Fusion Ant: the (H, n, d) array caps it (8 Mi / (1050 × 1050) = 7).
        assert_eq!(default_chunk_worlds(1050, 1050, 10_000, None, false), 7);
        // Never more than a simulator's share.
        assert_eq!(default_chunk_worlds(17, 17, 40, None, false), 40);
    }

    #[test]
    fn streamed_chunks_are_one_gpu_batch() {
        // Ant (d = 105) at 32768 worlds: one env step is 3.4 Mi floats, within MAX_BATCH_ELEMS.
        assert_eq!(default_chunk_worlds(105, 105, 32_768, None, true), 32_768);
        assert_eq!(default_chunk_worlds(105, 105, 1 << 20, None, true), MAX_BATCH_ELEMS / 105);
        assert_eq!(default_chunk_worlds(8, 105, 1 << 20, Some(4096), true), 4096);
    }
}
