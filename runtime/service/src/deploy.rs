//! Deployment: the lifted policy π_S(Û(φ_T)) on the target task, in a closed loop of three
//! kinds of process over iceoryx2:
//!
//! ```text
//!  simulator (Python) --Step φ_T--> runtime (this module: Û) --Step φ_S--> policy process
//!        ^------------------------------- StepActions ---------------------------'
//! ```
//!
//! - [`deploy`] runs the rows of a deployment report on one set of processes: (a) π_S on the
//!   source, (b) π_S∘Û on the target, (c) π_S on raw target observations (when d_T = d_S),
//!   every row on the same seeds, and returns a [`DeployReport`] with returns and latencies.
//! - [`WaitMode`]: `spin` (busy-wait with periodic yields, pinned CPUs: lowest latency) or
//!   `polite` (iceoryx2 events: each hop sleeps until the previous one notifies it).
//! - [`LatencySummary`]: p50/p99/p99.9/max of an HDR histogram, in microseconds.
//!
//! The runtime hop (observation in → lifted observation sent) is timed here; the whole loop
//! (simulator publishes → simulator holds the actions) is timed by the simulator and sent
//! back in `Latency` batches.

use std::mem::MaybeUninit;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use lumos_wire::{task_hash, BatchHeader, BatchKind, JobKind, Role, ServiceNames, MAGIC, POLICY_SIM_ID, STEP_BUFFER, WIRE_VERSION};
use serde::Serialize;

use crate::calibrate::CalibrateError;
use crate::child::CapturedChild;
use crate::drift::{DriftConfig, DriftMonitor, DriftReport, OnDrift, ReferenceBuilder};
use crate::project::Project;
use crate::sampler::{NoProgress, Session, SessionConfig};
use crate::undo::{load_undo, IdentityUndo, Undo, UndoError};

/// How the processes of the loop wait for their input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum WaitMode {
    /// Busy-wait (yielding now and then), processes pinned to CPUs: lowest latency.
    Spin,
    /// Sleep on an iceoryx2 event until the previous hop notifies: no idle CPU use.
    Polite,
}

impl WaitMode {
    /// Name on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            WaitMode::Spin => "spin",
            WaitMode::Polite => "polite",
        }
    }
}

/// Which engine the policy process runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Engine {
    /// Native SIMD MLP (plain MLP policies): no allocation, a few µs per step.
    Native,
    /// tch `CModule` (any exported TorchScript policy).
    Tch,
}

impl Engine {
    /// Name on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Engine::Native => "native",
            Engine::Tch => "tch",
        }
    }
}

/// What to deploy and how (validated by [`DeployConfig::validate`]).
#[derive(Debug, Clone)]
pub struct DeployConfig {
    /// Built-in target task; ignored with `target_env`.
    pub task: String,
    /// A user's own target, `pkg.module:make_env`.
    pub target_env: Option<String>,
    /// Registered source of the user's target.
    pub source: Option<String>,
    /// Undo map file (default: `models/maps/<task>.json`).
    pub undo: Option<PathBuf>,
    /// Episodes per row.
    pub episodes: usize,
    /// Worlds stepped together (one batch per step).
    pub worlds: usize,
    /// Seed of the episodes' initial states (the same for every row).
    pub seed: u64,
    /// Waiting strategy of every process of the loop.
    pub wait: WaitMode,
    /// Pin the simulator to CPU 0 and the runtime and policy to the last CPU (spin mode).
    pub pin: bool,
    /// Policy engine.
    pub engine: Engine,
    /// Rows to run: source, lifted target, raw target.
    pub rows: Rows,
    /// MuJoCo threads of the simulator.
    pub threads: usize,
    /// Episode step limit (0: the task's own, 1000 for the MuJoCo tasks).
    pub max_episode_steps: u64,
    /// Give up when the loop makes no progress for this long.
    pub stall_timeout: Duration,
    /// Check the lifted row against the source row's statistics ([`crate::drift`]).
    pub drift: Option<DriftConfig>,
}

/// Rows of a deployment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Rows {
    /// (a) π_S on the source task.
    pub source: bool,
    /// (b) π_S∘Û on the target.
    pub lifted: bool,
    /// (c) π_S on raw target observations (skipped when d_T ≠ d_S).
    pub raw: bool,
}

/// Errors of [`deploy`].
#[derive(Debug, thiserror::Error)]
pub enum DeployError {
    /// A flag is out of range.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// Starting the simulator or the shared services failed.
    #[error(transparent)]
    Session(#[from] CalibrateError),
    /// The undo map is missing, corrupt or for another task.
    #[error(transparent)]
    Undo(#[from] UndoError),
    /// An iceoryx2 operation failed.
    #[error("iceoryx2 {what}: {message}")]
    Ipc {
        /// What was attempted.
        what: String,
        /// iceoryx2's error.
        message: String,
    },
    /// The policy process failed to start or died.
    #[error("policy process: {0}")]
    Policy(String),
    /// The simulator reported an error or died.
    #[error("simulator: {0}")]
    Simulator(String),
    /// No progress for too long.
    #[error("deployment stalled: no message for {seconds:.0} s in row {row} at step {step}")]
    Stalled {
        /// Timeout.
        seconds: f64,
        /// Row name.
        row: String,
        /// Last step seen.
        step: u64,
    },
}

impl DeployConfig {
    /// Checks ranges before anything starts.
    pub fn validate(&self) -> Result<(), DeployError> {
        let bad = |m: String| Err(DeployError::Config(m));
        if !(1..=1_000_000).contains(&self.episodes) {
            return bad(format!("--episodes must be in 1..=1000000, got {}", self.episodes));
        }
        if !(1..=65_536).contains(&self.worlds) {
            return bad(format!("--worlds must be in 1..=65536, got {}", self.worlds));
        }
        if !(1..=256).contains(&self.threads) {
            return bad(format!("--threads must be in 1..=256, got {}", self.threads));
        }
        if !(self.rows.source || self.rows.lifted || self.rows.raw) {
            return bad("no row to run".into());
        }
        if self.target_env.is_some() && self.source.is_none() {
            return bad("--target-env needs --source <registered source task>".into());
        }
        if let Some(d) = &self.drift {
            d.validate().map_err(DeployError::Config)?;
            if !(self.rows.source && self.rows.lifted) {
                return bad("the drift monitor needs the rows source (its reference) and lifted".into());
            }
        }
        Ok(())
    }
}

/// Percentiles of a latency histogram, microseconds.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LatencySummary {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// 99.9th percentile.
    pub p999_us: f64,
    /// Largest.
    pub max_us: f64,
    /// Mean.
    pub mean_us: f64,
}

impl LatencySummary {
    /// From a histogram of nanoseconds.
    pub fn from_ns(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return LatencySummary::default();
        }
        let us = |v: u64| v as f64 / 1000.0;
        LatencySummary {
            count: h.len(),
            p50_us: us(h.value_at_quantile(0.5)),
            p99_us: us(h.value_at_quantile(0.99)),
            p999_us: us(h.value_at_quantile(0.999)),
            max_us: us(h.max()),
            mean_us: h.mean() / 1000.0,
        }
    }
}

fn histogram() -> Histogram<u64> {
    // 1 ns .. 100 s at 3 significant digits.
    Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("valid histogram bounds")
}

/// One row of a deployment.
#[derive(Debug, Clone, Serialize)]
pub struct RowReport {
    /// `source`, `lifted` or `raw`.
    pub row: String,
    /// What the row runs, in words.
    pub label: String,
    /// The map applied (`identity 17`, `linear 17x17 (Avx2Fma)`, …).
    pub undo: String,
    /// Episodes completed.
    pub episodes: usize,
    /// Mean return.
    pub return_mean: f64,
    /// Standard deviation of the returns.
    pub return_std: f64,
    /// Every episode's return, in (episode, world) order.
    pub returns: Vec<f64>,
    /// Every episode's length.
    pub lengths: Vec<u64>,
    /// Loop steps run (each steps `worlds` worlds).
    pub steps: u64,
    /// Runtime hop: observation received → lifted observation sent.
    pub runtime_hop: LatencySummary,
    /// Whole loop, measured by the simulator: observation published → actions in hand.
    pub whole_loop: LatencySummary,
    /// Seconds the row took.
    pub seconds: f64,
}

/// Everything a deployment reports.
#[derive(Debug, Clone, Serialize)]
pub struct DeployReport {
    /// Task label.
    pub task: String,
    /// Source task.
    pub source: String,
    /// Map file used by the lifted row.
    pub undo_path: Option<String>,
    /// Target samples the map was fitted with (from the map file).
    pub map_target_samples: Option<u64>,
    /// d_T.
    pub d_t: usize,
    /// d_S.
    pub d_s: usize,
    /// Worlds per step.
    pub worlds: usize,
    /// Episode seed.
    pub seed: u64,
    /// Wait mode.
    pub wait: WaitMode,
    /// Pinned CPUs.
    pub pinned: bool,
    /// Policy engine.
    pub engine: Engine,
    /// The rows, in the order run.
    pub rows: Vec<RowReport>,
    /// Mean return of (b) over mean return of (a), when both ran.
    pub ratio_lifted_over_source: Option<f64>,
    /// Mean return of (c) over mean return of (a), when both ran.
    pub ratio_raw_over_source: Option<f64>,
    /// Standard error of `ratio_lifted_over_source` over the episodes
    /// ([`paired_ratio_standard_error`]); `None` below 2 paired episodes.
    pub ratio_lifted_over_source_se: Option<f64>,
    /// Standard error of `ratio_raw_over_source`, the same way.
    pub ratio_raw_over_source_se: Option<f64>,
    /// Why a requested row was skipped.
    pub skipped: Vec<String>,
    /// The drift monitor of the lifted row (with `--drift` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub drift: Option<DriftReport>,
}

fn ipc<E: std::fmt::Debug>(what: impl Into<String>) -> impl FnOnce(E) -> DeployError {
    let what = what.into();
    move |e| DeployError::Ipc { what, message: format!("{e:?}") }
}

/// The runtime's deployment ports (the observation service belongs to the session).
struct Ports {
    _lifted_service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [f32], BatchHeader>,
    lifted: Publisher<ipc::Service, [f32], BatchHeader>,
    _actions_service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [f32], BatchHeader>,
    _events: Vec<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>>,
    lifted_notifier: Option<Notifier<ipc::Service>>,
    obs_listener: Option<Listener<ipc::Service>>,
}

fn step_service(node: &Node<ipc::Service>, name: &str) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [f32], BatchHeader>, DeployError> {
    let sn: ServiceName = name.try_into().map_err(ipc(format!("service name {name}")))?;
    node.service_builder(&sn)
        .publish_subscribe::<[f32]>()
        .user_header::<BatchHeader>()
        .max_publishers(1)
        .max_subscribers(1)
        .max_nodes(4)
        .subscriber_max_buffer_size(STEP_BUFFER)
        .history_size(0)
        .enable_safe_overflow(false)
        .create()
        .map_err(ipc(format!("create service {name}")))
}

fn event_service(node: &Node<ipc::Service>, data: &str) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, DeployError> {
    let name = ServiceNames::event_of(data);
    let sn: ServiceName = name.as_str().try_into().map_err(ipc(format!("service name {name}")))?;
    node.service_builder(&sn).event().max_notifiers(4).max_listeners(2).max_nodes(6).create().map_err(ipc(format!("create event service {name}")))
}

impl Ports {
    fn create(node: &Node<ipc::Service>, names: &ServiceNames, max_elems: usize, wait: WaitMode) -> Result<Ports, DeployError> {
        let lifted_service = step_service(node, &names.lifted())?;
        let lifted = lifted_service
            .publisher_builder()
            .initial_max_slice_len(max_elems.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .create()
            .map_err(ipc("create lifted publisher"))?;
        let actions_service = step_service(node, &names.actions(0))?;
        let mut events = Vec::new();
        let (mut lifted_notifier, mut obs_listener) = (None, None);
        if wait == WaitMode::Polite {
            let ev_lifted = event_service(node, &names.lifted())?;
            let ev_actions = event_service(node, &names.actions(0))?;
            let ev_obs = event_service(node, &names.obs())?;
            lifted_notifier = Some(ev_lifted.notifier_builder().create().map_err(ipc("create lifted notifier"))?);
            obs_listener = Some(ev_obs.listener_builder().create().map_err(ipc("create observation listener"))?);
            events.extend([ev_lifted, ev_actions, ev_obs]);
        }
        Ok(Ports { _lifted_service: lifted_service, lifted, _actions_service: actions_service, _events: events, lifted_notifier, obs_listener })
    }
}

/// Pins the calling thread (the whole process when called before other threads start) to `cpu`.
pub fn pin_to(cpu: usize) -> bool {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes inside it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
    }
}

/// CPUs this process may run on.
pub fn cpu_count() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// The `lumos policy serve` process of a deployment; dropping it waits up to 2 s for it
/// to exit, then kills it.
struct PolicyProc(CapturedChild);

impl PolicyProc {
    fn exited(&mut self) -> Option<String> {
        match self.0.try_wait() {
            Ok(Some(status)) => {
                std::thread::sleep(Duration::from_millis(50)); // let the stderr reader catch the last line
                Some(format!("exited ({status}): {}", self.0.last_line("lumos: error: ")))
            }
            _ => None,
        }
    }
}

impl Drop for PolicyProc {
    fn drop(&mut self) {
        self.0.wait_or_kill(Instant::now() + Duration::from_secs(2));
    }
}

fn spawn_policy(run_id: &str, source_dir: &std::path::Path, cfg: &DeployConfig, pin_cpu: Option<usize>) -> Result<PolicyProc, DeployError> {
    let exe = std::env::var_os("LUMOS_POLICY_EXE").map(PathBuf::from).map(Ok).unwrap_or_else(std::env::current_exe).map_err(|e| DeployError::Policy(format!("cannot find the lumos executable: {e}")))?;
    let mut cmd = Command::new(&exe);
    cmd.args(["policy", "serve", "--run-id", run_id])
        .arg("--model")
        .arg(source_dir)
        .args(["--engine", cfg.engine.as_str(), "--wait", cfg.wait.as_str()])
        .args(["--parent-pid", &std::process::id().to_string()])
        .stdin(Stdio::null())
        .stdout(Stdio::null());
    if let Some(c) = pin_cpu {
        cmd.args(["--pin-cpu", &c.to_string()]);
    }
    let child = CapturedChild::spawn(&mut cmd, "policy".into(), 100).map_err(|e| DeployError::Policy(format!("cannot start {} policy serve: {e}", exe.display())))?;
    Ok(PolicyProc(child))
}

struct RowSpec {
    name: &'static str,
    label: String,
    role: Role,
    undo: Box<dyn Undo>,
}

fn mean_std(x: &[f64]) -> (f64, f64) {
    if x.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = x.iter().sum::<f64>() / x.len() as f64;
    let v = x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / x.len() as f64;
    (m, v.sqrt())
}

/// Runs the deployment rows of `cfg` and reports returns and latencies.
pub fn deploy(project: &Project, cfg: &DeployConfig) -> Result<DeployReport, DeployError> {
    cfg.validate()?;
    let cpus = cpu_count();
    let pin = cfg.pin && cfg.wait == WaitMode::Spin && cpus >= 2;
    let mut sim_args = vec!["--deploy-wait".to_string(), cfg.wait.as_str().to_string()];
    if pin {
        sim_args.extend(["--pin-cpu".to_string(), "0".to_string()]);
    }
    let scfg = SessionConfig {
        task: cfg.task.clone(),
        target_env: cfg.target_env.clone(),
        source: cfg.source.clone(),
        sims: 1,
        threads_per_sim: cfg.threads,
        backend: "cpu".into(),
        seed: cfg.seed,
        stall_timeout: cfg.stall_timeout,
        sim_args,
    };
    // The map is checked before any process starts when its dimensions are known already.
    let task0 = crate::sampler::resolve(project, &scfg)?;
    let undo_path = cfg.undo.clone().unwrap_or_else(|| project.models().join("maps").join(format!("{}.json", default_map_name(cfg))));
    let check_name = cfg.target_env.is_none().then(|| task0.label.clone());
    if cfg.rows.lifted {
        if let Some(d_t) = task0.d_t {
            load_undo(&undo_path, check_name.as_deref(), d_t, task0.d_s)?;
        }
    }
    let source_dir = project.models().join(&task0.source);
    if !source_dir.join("policy.pt").is_file() {
        return Err(DeployError::Policy(format!("no source policy at {} (train it with sim_bridge/scripts/train_ppo.py --task {})", source_dir.join("policy.pt").display(), task0.source)));
    }

    let mut session = Session::start(project, &scfg, &NoProgress)?;
    let (d_t, d_s, act_dim) = (session.d_t(), session.d_s(), session.act_dim());
    let task = session.task().clone();
    let names = session.transport().names().clone();
    let ports = Ports::create(session.transport().node(), &names, cfg.worlds * d_s.max(act_dim), cfg.wait)?;
    if pin {
        pin_to(cpus - 1);
    }
    let mut policy = spawn_policy(names.run_id(), &source_dir, cfg, pin.then_some(cpus - 1))?;
    wait_policy_hello(&mut session, &mut policy, d_s, act_dim, cfg)?;

    let mut specs: Vec<RowSpec> = Vec::new();
    let mut skipped = Vec::new();
    if cfg.rows.source {
        specs.push(RowSpec { name: "source", label: format!("pi_S on {}", task.source), role: Role::Source, undo: Box::new(IdentityUndo::new(d_s)) });
    }
    let mut map_samples = None;
    if cfg.rows.lifted {
        let undo = load_undo(&undo_path, check_name.as_deref(), d_t, d_s)?;
        // Either kind of map (an MLP map's count was reported as null before).
        map_samples = lumos_stats::map_file::AnyUndoMap::load(&undo_path).ok().map(|m| lumos_stats::map_file::Undo::target_samples(&m));
        specs.push(RowSpec { name: "lifted", label: format!("pi_S o U^ on {}", task.label), role: Role::Target, undo });
    }
    if cfg.rows.raw {
        if d_t == d_s {
            specs.push(RowSpec { name: "raw", label: format!("pi_S on raw {} observations", task.label), role: Role::Target, undo: Box::new(IdentityUndo::new(d_s)) });
        } else {
            skipped.push(format!("raw: d_T {d_t} != d_S {d_s}, pi_S cannot read raw target observations"));
        }
    }
    let mut rows = Vec::new();
    let mut x_scratch = vec![0f32; cfg.worlds * d_t.max(d_s)];
    let mut drift = DriftHook::None;
    let mut drift_report = None;
    for (job, spec) in specs.iter_mut().enumerate() {
        if drift_report.as_ref().is_some_and(|r: &DriftReport| r.stopped) {
            skipped.push(format!("{}: the loop was stopped at the drift alarm", spec.name));
            continue;
        }
        if let Some(dc) = &cfg.drift {
            drift = match (spec.name, std::mem::replace(&mut drift, DriftHook::None)) {
                ("source", _) => DriftHook::Reference(ReferenceBuilder::new(d_s, dc.window)),
                ("lifted", DriftHook::Reference(b)) => DriftHook::Monitor(DriftMonitor::new(b.finish().map_err(DeployError::Config)?, *dc)),
                _ => DriftHook::None,
            };
        }
        rows.push(run_row(&mut session, &ports, &mut policy, job as u64, spec, cfg, &mut x_scratch, &mut drift)?);
        if let DriftHook::Monitor(m) = &drift {
            drift_report = Some(m.report().clone());
        }
    }
    // Tell the policy process to exit; the session's drop shuts the simulator down.
    let mut bye = BatchHeader { magic: MAGIC, version: WIRE_VERSION, task_hash: task_hash(&task.sim_task), kind: BatchKind::Bye as u32, ..Default::default() };
    bye.sim_id = 0;
    if let Ok(s) = ports.lifted.loan_slice_uninit(0) {
        let mut s = s;
        *s.user_header_mut() = bye;
        let _ = unsafe { s.assume_init() }.send();
        if let Some(n) = &ports.lifted_notifier {
            let _ = n.notify();
        }
    }
    drop(policy);
    drop(session);

    let row = |n: &str| rows.iter().find(|r| r.row == n);
    let ratio = |b: &str| {
        let (a, b) = (row("source")?.return_mean, row(b)?.return_mean);
        (a != 0.0).then(|| b / a)
    };
    let ratio_se = |b: &str| paired_ratio_standard_error(&row("source")?.returns, &row(b)?.returns);
    Ok(DeployReport {
        task: task.label.clone(),
        source: task.source.clone(),
        undo_path: cfg.rows.lifted.then(|| undo_path.display().to_string()),
        map_target_samples: map_samples,
        d_t,
        d_s,
        worlds: cfg.worlds,
        seed: cfg.seed,
        wait: cfg.wait,
        pinned: pin,
        engine: cfg.engine,
        ratio_lifted_over_source: ratio("lifted"),
        ratio_raw_over_source: ratio("raw"),
        ratio_lifted_over_source_se: ratio_se("lifted"),
        ratio_raw_over_source_se: ratio_se("raw"),
        rows,
        skipped,
        drift: drift_report,
    })
}

/// Standard error of the ratio of mean returns `mean(b) / mean(a)` over paired episodes:
/// every row runs the same initial states in the same (episode, world) order, so episode
/// i of `a` and of `b` start alike. By the delta method it is the standard error of the
/// mean of `b_i - R a_i` divided by `mean(a)`, R the ratio. Pairing is why it is small
/// when one initial state is hard for both rows (the source policy's own falls), and why
/// a fall of the lifted row alone widens it. `None` when the rows differ in length, have
/// fewer than 2 episodes, or `mean(a)` is 0. Why it is reported: one 10-episode ratio of
/// PolarHalfCheetah moves by 0.07 between deploy seeds (docs/DECISIONS.md, session 21).
pub fn paired_ratio_standard_error(a: &[f64], b: &[f64]) -> Option<f64> {
    let n = a.len();
    if n < 2 || b.len() != n {
        return None;
    }
    let mean_a = a.iter().sum::<f64>() / n as f64;
    if mean_a == 0.0 {
        return None;
    }
    let r = b.iter().sum::<f64>() / n as f64 / mean_a;
    // The residuals' mean is 0 by the choice of r.
    let ss: f64 = a.iter().zip(b).map(|(a, b)| (b - r * a).powi(2)).sum();
    Some((ss / (n * (n - 1)) as f64).sqrt() / mean_a.abs())
}

/// What the drift monitor does in a row: collect the reference (source row), check
/// (lifted row), or nothing.
enum DriftHook {
    None,
    Reference(ReferenceBuilder),
    Monitor(DriftMonitor),
}

/// Default map file name of a configuration (`models/maps/<name>.json`), as `lumos calibrate` writes it.
pub fn default_map_name(cfg: &DeployConfig) -> String {
    match &cfg.target_env {
        Some(t) => format!("user-{}", t.replace([':', '.', '/'], "_")),
        None => cfg.task.clone(),
    }
}

fn wait_policy_hello(session: &mut Session, policy: &mut PolicyProc, d_s: usize, act_dim: usize, cfg: &DeployConfig) -> Result<(), DeployError> {
    let started = Instant::now();
    loop {
        if let Some(why) = policy.exited() {
            return Err(DeployError::Policy(why));
        }
        if started.elapsed() > Duration::from_secs(60).max(cfg.stall_timeout) {
            return Err(DeployError::Policy("no hello within 60 s".into()));
        }
        let Some(sample) = session.transport().receive().map_err(|e| DeployError::Ipc { what: "receive".into(), message: e.to_string() })? else {
            std::thread::sleep(Duration::from_millis(2));
            continue;
        };
        let h = *sample.user_header();
        if h.sim_id != POLICY_SIM_ID || h.magic != MAGIC {
            continue;
        }
        match BatchKind::from_raw(h.kind) {
            Some(BatchKind::Hello) => {
                if h.obs_dim as usize != d_s || h.act_dim as usize != act_dim {
                    return Err(DeployError::Policy(format!("the policy reads obs_dim {} and writes act_dim {}, the task needs {d_s} and {act_dim}", h.obs_dim, h.act_dim)));
                }
                return Ok(());
            }
            Some(BatchKind::Error) => return Err(DeployError::Policy(crate::sampler::read_error_message(&h, sample.payload()))),
            _ => continue,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn run_row(session: &mut Session, ports: &Ports, policy: &mut PolicyProc, job: u64, spec: &mut RowSpec, cfg: &DeployConfig, _scratch: &mut [f32], drift: &mut DriftHook) -> Result<RowReport, DeployError> {
    let (d_in, d_out) = (spec.undo.d_t(), spec.undo.d_s());
    let episodes_per_world = cfg.episodes.div_ceil(cfg.worlds);
    let h = session.job_header(JobKind::Deploy, spec.role, 0, job as usize, job, cfg.max_episode_steps, cfg.worlds as u32, episodes_per_world as u32);
    session.transport().send_job(0, h, &[]).map_err(|e| DeployError::Ipc { what: "send deploy job".into(), message: e.to_string() })?;

    let mut hop = histogram();
    let mut whole = histogram();
    let mut episodes: Vec<(u64, u64, f64, u64)> = Vec::new();
    let started = Instant::now();
    let mut last_msg = Instant::now();
    let mut polls: u64 = 0;
    let mut last_step = 0u64;
    let stop_sim = |session: &mut Session| {
        let h = session.job_header(JobKind::Shutdown, Role::Target, 0, 0, 0, 0, 0, 0);
        let _ = session.transport().send_job(0, h, &[]);
    };
    loop {
        let received = session.transport().receive().map_err(|e| DeployError::Ipc { what: "receive".into(), message: e.to_string() })?;
        let Some(sample) = received else {
            polls += 1;
            if let Some(l) = &ports.obs_listener {
                let _ = l.timed_wait(|_| {}, Duration::from_millis(20));
            } else {
                // The policy process is pinned to this same CPU: yielding on every empty poll
                // hands it the CPU at once when it has work, and costs ~1 µs when it has none.
                std::thread::yield_now();
            }
            if polls % 4096 == 0 || ports.obs_listener.is_some() {
                if let Some(why) = policy.exited() {
                    stop_sim(session);
                    return Err(DeployError::Policy(format!("{why}; the loop was stopped in row {} at step {last_step}", spec.name)));
                }
                if let Some(why) = session.dead_simulator() {
                    return Err(DeployError::Simulator(why));
                }
                if last_msg.elapsed() > cfg.stall_timeout {
                    stop_sim(session);
                    return Err(DeployError::Stalled { seconds: cfg.stall_timeout.as_secs_f64(), row: spec.name.into(), step: last_step });
                }
            }
            continue;
        };
        let t_in = Instant::now();
        last_msg = t_in;
        let hd = *sample.user_header();
        if hd.magic != MAGIC || hd.version != WIRE_VERSION || hd.job_id != job {
            continue;
        }
        let payload = sample.payload();
        if payload.len() != hd.expected_len() {
            stop_sim(session);
            return Err(DeployError::Simulator(format!("batch kind {} of {} values, header says {}", hd.kind, payload.len(), hd.expected_len())));
        }
        match BatchKind::from_raw(hd.kind) {
            Some(BatchKind::Step) => {
                let n = hd.num_worlds as usize;
                if hd.obs_dim as usize != d_in || n != cfg.worlds {
                    stop_sim(session);
                    return Err(DeployError::Simulator(format!("step observation of {n} worlds x {} dims, expected {} x {d_in}", hd.obs_dim, cfg.worlds)));
                }
                let mut out = ports.lifted.loan_slice_uninit(n * d_out).map_err(ipc("loan lifted sample"))?;
                let mut oh = hd;
                oh.obs_dim = d_out as u32;
                *out.user_header_mut() = oh;
                let buf: &mut [MaybeUninit<f32>] = out.payload_mut();
                // SAFETY: f32 has no invalid bit patterns; `lift` writes every element.
                let y = unsafe { std::slice::from_raw_parts_mut(buf.as_mut_ptr() as *mut f32, buf.len()) };
                spec.undo.lift(payload, n, y);
                let out = unsafe { out.assume_init() };
                // Checked after the lifted step is handed on (the hop's latency excludes it),
                // on the exact values the policy reads.
                let alarm = match drift {
                    DriftHook::None => None,
                    DriftHook::Reference(b) => {
                        b.add_step(out.payload());
                        None
                    }
                    DriftHook::Monitor(m) => m.add_step(hd.step_begin as u64, out.payload()),
                };
                out.send().map_err(ipc("send lifted sample"))?;
                if let Some(nt) = &ports.lifted_notifier {
                    nt.notify().map_err(ipc("notify policy"))?;
                }
                let _ = hop.record(t_in.elapsed().as_nanos() as u64);
                last_step = hd.step_begin as u64;
                if let (Some(a), DriftHook::Monitor(m)) = (alarm, &mut *drift) {
                    let c = m.report().config;
                    eprintln!(
                        "lumos: warning: drift: row {} step {}: lifted observations left the source's statistics (component {} at {:.1} window spreads > {} for {} windows of {} steps); the map no longer undoes the target",
                        spec.name, a.step, a.component, a.statistic, c.threshold, c.consecutive, c.window
                    );
                    if c.on_drift != OnDrift::Warn {
                        m.set_stopped();
                        stop_sim(session);
                        break;
                    }
                }
            }
            Some(BatchKind::Latency) => {
                for v in payload {
                    let _ = whole.record((*v as f64 * 1000.0).max(1.0) as u64);
                }
            }
            Some(BatchKind::Episode) => {
                for r in payload.chunks_exact(4) {
                    episodes.push((r[1] as u64, r[0] as u64, r[2] as f64, r[3] as u64));
                }
            }
            Some(BatchKind::ChunkDone) => break,
            Some(BatchKind::Error) => return Err(DeployError::Simulator(crate::sampler::read_error_message(&hd, payload))),
            _ => {}
        }
    }
    // (episode, world) order, the first `episodes` only: every row counts the same episodes.
    episodes.sort_by(|a, b| (a.0, a.1).cmp(&(b.0, b.1)));
    episodes.truncate(cfg.episodes);
    let returns: Vec<f64> = episodes.iter().map(|e| e.2).collect();
    let (m, s) = mean_std(&returns);
    Ok(RowReport {
        row: spec.name.into(),
        label: spec.label.clone(),
        undo: spec.undo.describe(),
        episodes: returns.len(),
        return_mean: m,
        return_std: s,
        lengths: episodes.iter().map(|e| e.3).collect(),
        returns,
        steps: last_step + 1,
        runtime_hop: LatencySummary::from_ns(&hop),
        whole_loop: LatencySummary::from_ns(&whole),
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::paired_ratio_standard_error as se;

    #[test]
    fn the_ratio_standard_error_is_the_delta_method_on_paired_episodes() {
        // R = 0.7; residuals b - R a = +20, -20: sqrt(800 / (2 * 1)) / 100 = 0.2.
        assert!((se(&[100.0, 100.0], &[90.0, 50.0]).unwrap() - 0.2).abs() < 1e-12);
        // A lifted row proportional to the source, hard initial states included, has no spread.
        assert!(se(&[100.0, 50.0, 80.0], &[80.0, 40.0, 64.0]).unwrap() < 1e-12);
        // One fall of the lifted row alone widens it; a fall both rows share does not.
        let shared = se(&[1000.0, 1000.0, 300.0, 1000.0], &[950.0, 960.0, 290.0, 940.0]).unwrap();
        let alone = se(&[1000.0, 1000.0, 1000.0, 1000.0], &[950.0, 960.0, 290.0, 940.0]).unwrap();
        assert!(shared < 0.02 && alone > 0.15, "{shared} {alone}");
        // Scale-free: both rows times 7 give the same error.
        let a = [10.0, 12.0, 9.0];
        let b = [8.0, 11.0, 4.0];
        let s7 = se(&a.map(|x| 7.0 * x), &b.map(|x| 7.0 * x)).unwrap();
        assert!((se(&a, &b).unwrap() - s7).abs() < 1e-12);
    }

    #[test]
    fn the_ratio_standard_error_needs_two_paired_episodes_and_a_nonzero_source() {
        assert_eq!(se(&[1.0], &[1.0]), None);
        assert_eq!(se(&[1.0, 2.0], &[1.0]), None);
        assert_eq!(se(&[1.0, -1.0], &[1.0, 2.0]), None);
    }
}
