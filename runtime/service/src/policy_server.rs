//! The policy process of a deployment (`lumos policy serve`): subscribes to lifted
//! observations over iceoryx2 and publishes the source policy's actions to the simulator.
//!
//! - [`ServeConfig`]: run id, model directory, [`Engine`], [`WaitMode`], CPU pinning.
//! - [`serve`]: says hello on the run's observation service (dimensions), then answers every
//!   `Step` batch (any number of worlds) with one `StepActions` batch, written straight into
//!   the loaned sample, until a `Bye` or until the runtime process is gone.
//! - [`PolicyEngine`]: the tch `CModule` path (any exported model) or the native SIMD path
//!   (plain MLP policies; no allocation per step).

use std::mem::MaybeUninit;
use std::path::PathBuf;
use std::time::Duration;

use iceoryx2::prelude::*;
use lumos_policy::{NativePolicy, Policy};
use lumos_wire::{BatchHeader, BatchKind, ServiceNames, MAGIC, POLICY_SIM_ID, WIRE_VERSION};

use crate::deploy::{Engine, WaitMode};

/// Errors of [`serve`].
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The model could not be loaded.
    #[error("{0}")]
    Model(String),
    /// An iceoryx2 operation failed (e.g. the run's services do not exist).
    #[error("iceoryx2 {what}: {message}")]
    Ipc {
        /// What was attempted.
        what: String,
        /// iceoryx2's error.
        message: String,
    },
    /// A lifted observation of the wrong shape.
    #[error("lifted observation of {got} values for {worlds} worlds, expected {worlds} x {obs_dim}")]
    Shape {
        /// Values received.
        got: usize,
        /// Worlds in the header.
        worlds: usize,
        /// The policy's observation dimension.
        obs_dim: usize,
    },
}

/// What to serve.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Run id of the deployment (service names `lumos/<run>/…`).
    pub run_id: String,
    /// `models/<source>/` directory.
    pub model: PathBuf,
    /// Engine.
    pub engine: Engine,
    /// Waiting strategy.
    pub wait: WaitMode,
    /// Exit when this process is gone (0: never).
    pub parent_pid: u32,
}

/// A source policy behind one interface, whichever engine runs it.
pub enum PolicyEngine {
    /// tch `CModule`.
    Tch(Policy),
    /// Native SIMD MLP.
    Native(Box<NativePolicy>),
}

impl PolicyEngine {
    /// Loads `dir` with `engine`.
    pub fn load(dir: &std::path::Path, engine: Engine) -> Result<Self, ServeError> {
        let policy = Policy::load(dir).map_err(|e| ServeError::Model(e.to_string()))?;
        Ok(match engine {
            Engine::Tch => PolicyEngine::Tch(policy),
            Engine::Native => PolicyEngine::Native(Box::new(NativePolicy::from_policy(&policy).map_err(|e| ServeError::Model(e.to_string()))?)),
        })
    }
    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        match self {
            PolicyEngine::Tch(p) => p.obs_dim(),
            PolicyEngine::Native(p) => p.obs_dim(),
        }
    }
    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        match self {
            PolicyEngine::Tch(p) => p.act_dim(),
            PolicyEngine::Native(p) => p.act_dim(),
        }
    }
    /// Clipped deterministic actions of `n` raw observations.
    pub fn act_batch(&mut self, obs: &[f32], n: usize, out: &mut [f32]) -> Result<(), ServeError> {
        let r = match self {
            PolicyEngine::Tch(p) => p.act_batch(obs, n, out),
            PolicyEngine::Native(p) => p.act_batch(obs, n, out),
        };
        r.map_err(|e| ServeError::Model(e.to_string()))
    }
}

fn ipc<E: std::fmt::Debug>(what: impl Into<String>) -> impl FnOnce(E) -> ServeError {
    let what = what.into();
    move |e| ServeError::Ipc { what, message: format!("{e:?}") }
}

fn open_step_service(node: &Node<ipc::Service>, name: &str) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [f32], BatchHeader>, ServeError> {
    let sn: ServiceName = name.try_into().map_err(ipc(format!("service name {name}")))?;
    node.service_builder(&sn).publish_subscribe::<[f32]>().user_header::<BatchHeader>().open().map_err(ipc(format!("open {name} (is the deployment running?)")))
}

fn parent_alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks for existence.
    pid == 0 || unsafe { libc::kill(pid as i32, 0) } == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Serves the policy until `Bye` or the parent's exit; returns the steps answered.
pub fn serve(cfg: &ServeConfig) -> Result<u64, ServeError> {
    let mut engine = PolicyEngine::load(&cfg.model, cfg.engine)?;
    let (d, a) = (engine.obs_dim(), engine.act_dim());
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let node = NodeBuilder::new()
        .name(&"lumos-policy".try_into().map_err(ipc("node name"))?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(ipc("create node"))?;
    let names = ServiceNames::new(cfg.run_id.clone());
    let obs = open_step_service(&node, &names.obs())?;
    let hello_pub = obs.publisher_builder().create().map_err(ipc("create hello publisher"))?;
    let lifted_svc = open_step_service(&node, &names.lifted())?;
    let lifted = lifted_svc.subscriber_builder().create().map_err(ipc("create lifted subscriber"))?;
    let actions_svc = open_step_service(&node, &names.actions(0))?;
    let actions = actions_svc
        .publisher_builder()
        .initial_max_slice_len(a.max(1) * 64)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(ipc("create actions publisher"))?;
    let (mut listener, mut notifier) = (None, None);
    let mut _events = Vec::new();
    if cfg.wait == WaitMode::Polite {
        let open_ev = |data: &str| -> Result<_, ServeError> {
            let name = ServiceNames::event_of(data);
            let sn: ServiceName = name.as_str().try_into().map_err(ipc(format!("service name {name}")))?;
            node.service_builder(&sn).event().open().map_err(ipc(format!("open {name}")))
        };
        let ev_lifted = open_ev(&names.lifted())?;
        let ev_actions = open_ev(&names.actions(0))?;
        listener = Some(ev_lifted.listener_builder().create().map_err(ipc("create lifted listener"))?);
        notifier = Some(ev_actions.notifier_builder().create().map_err(ipc("create actions notifier"))?);
        _events.extend([ev_lifted, ev_actions]);
    }

    let hello = BatchHeader { magic: MAGIC, version: WIRE_VERSION, kind: BatchKind::Hello as u32, sim_id: POLICY_SIM_ID, obs_dim: d as u32, act_dim: a as u32, source_obs_dim: d as u32, pid: std::process::id(), ..Default::default() };
    let s = hello_pub.loan_slice_uninit(0).map_err(ipc("loan hello"))?;
    let mut s = s;
    *s.user_header_mut() = hello;
    unsafe { s.assume_init() }.send().map_err(ipc("send hello"))?;

    let mut steps = 0u64;
    let mut polls = 0u64;
    loop {
        let Some(sample) = lifted.receive().map_err(ipc("receive lifted"))? else {
            polls += 1;
            if let Some(l) = &listener {
                let _ = l.timed_wait(|_| {}, Duration::from_millis(50));
            } else {
                std::thread::yield_now(); // the runtime shares this CPU (see deploy.rs)
            }
            if (polls % 65_536 == 0 || listener.is_some()) && !parent_alive(cfg.parent_pid) {
                return Ok(steps);
            }
            continue;
        };
        let h = *sample.user_header();
        match BatchKind::from_raw(h.kind) {
            Some(BatchKind::Step) => {
                let n = h.num_worlds as usize;
                let x = sample.payload();
                if x.len() != n * d || h.obs_dim as usize != d {
                    return Err(ServeError::Shape { got: x.len(), worlds: n, obs_dim: d });
                }
                let mut out = actions.loan_slice_uninit(n * a).map_err(ipc("loan actions"))?;
                let mut oh = h;
                oh.kind = BatchKind::StepActions as u32;
                oh.act_dim = a as u32;
                *out.user_header_mut() = oh;
                let buf: &mut [MaybeUninit<f32>] = out.payload_mut();
                // SAFETY: f32 has no invalid bit patterns; act_batch writes every element.
                let y = unsafe { std::slice::from_raw_parts_mut(buf.as_mut_ptr() as *mut f32, buf.len()) };
                engine.act_batch(x, n, y)?;
                unsafe { out.assume_init() }.send().map_err(ipc("send actions"))?;
                if let Some(nt) = &notifier {
                    nt.notify().map_err(ipc("notify simulator"))?;
                }
                steps += 1;
            }
            Some(BatchKind::Bye) => return Ok(steps),
            _ => {}
        }
    }
}
