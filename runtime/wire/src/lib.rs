//! # lumos-wire: the payload contract between simulator processes and the runtime
//!
//! This crate is the lowest layer of the lumos runtime. It declares, once for Rust, the
//! shared-memory messages exchanged over iceoryx2 (the Python mirror lives in
//! `sim_bridge/lumos_bridge/wire.py`; `tests/` checks both sides agree field by field):
//!
//! - [`JobHeader`]: runtime → simulator. A work order: run `num_worlds` open-loop
//!   rollouts of an action sequence (the `[f32]` payload, `horizon × act_dim`, row-major)
//!   from fresh random initial states, or shut down.
//! - [`BatchHeader`]: simulator → runtime. A batch of observations, payload `[f32]` laid out
//!   `[num_steps][num_worlds][obs_dim]`, plus the accounting fields the runtime needs to
//!   count every target sample exactly once.
//! - [`ServiceNames`]: the iceoryx2 service names of one run.
//! - [`task_hash`]: the 64-bit FNV-1a hash of a task name, carried in every header so a
//!   simulator of another task cannot silently join a run.
//!
//! Payload element type is `f32` on both sides (iceoryx2 type name `f32`).
#![deny(missing_docs)]

use iceoryx2::prelude::ZeroCopySend;

/// Magic number at the start of every lumos header (`"LMOS"` little-endian).
pub const MAGIC: u32 = 0x534F_4D4C;
/// Version of this contract; bumped on any layout change.
pub const WIRE_VERSION: u32 = 1;

/// What a [`JobHeader`] asks a simulator to do.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobKind {
    /// Run open-loop rollouts; payload holds the action sequence.
    OpenLoop = 1,
    /// Finish outstanding work and exit cleanly.
    Shutdown = 2,
    /// Roll out the shipped source policy once in the source task (initial state from
    /// `(seed, role, job_id, rollout_begin)`) for `horizon` steps and answer with its
    /// actions ([`BatchKind::Actions`]): a source-anchored action sequence.
    PolicyRollout = 3,
    /// Run closed-loop episodes for deployment: `num_worlds` worlds, each running
    /// `horizon` episodes (world `w`, episode `e` reset from `(seed, role, job_id, w, e)`),
    /// publishing every step's observations ([`BatchKind::Step`]) and waiting for the
    /// step's actions ([`BatchKind::StepActions`]) on its actions service.
    /// `rollout_begin` carries the episode step limit (0: the task's own, 1000).
    Deploy = 4,
}

impl JobKind {
    /// Decodes the raw field, `None` for an unknown value.
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::OpenLoop),
            2 => Some(Self::Shutdown),
            3 => Some(Self::PolicyRollout),
            4 => Some(Self::Deploy),
            _ => None,
        }
    }
}

/// What a [`BatchHeader`] carries.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchKind {
    /// A simulator announces itself; payload is `[act_low.., act_high..]` (2 × act_dim).
    Hello = 1,
    /// Observations of one slice of steps of one chunk.
    Obs = 2,
    /// The chunk named by the header is complete (empty payload); `num_worlds × horizon`
    /// samples were sent for it in total.
    ChunkDone = 3,
    /// The simulator failed on the chunk; payload is a UTF-8 message as bytes packed in f32s
    /// (`num_worlds` holds the byte length).
    Error = 4,
    /// The simulator is exiting (answer to [`JobKind::Shutdown`]).
    Bye = 5,
    /// Answer to [`JobKind::PolicyRollout`]: payload `[num_steps][act_dim]` actions.
    Actions = 6,
    /// Deployment: one closed-loop step's observations, `[num_worlds][obs_dim]`;
    /// `step_begin` is the step index within the job. The runtime forwards the lifted
    /// observations in the same kind (with `obs_dim` = d_S) to the policy process.
    Step = 7,
    /// Deployment: the policy's actions for one step, `[num_worlds][act_dim]`.
    StepActions = 8,
    /// Deployment: finished episodes, `[num_worlds][4]` rows of (world, episode, return,
    /// length); `num_worlds` is the number of rows.
    Episode = 9,
    /// Deployment: whole-loop latencies measured by the simulator (observation published →
    /// actions in hand), `num_worlds` values in microseconds.
    Latency = 10,
}

impl BatchKind {
    /// Decodes the raw field, `None` for an unknown value.
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::Hello),
            2 => Some(Self::Obs),
            3 => Some(Self::ChunkDone),
            4 => Some(Self::Error),
            5 => Some(Self::Bye),
            6 => Some(Self::Actions),
            7 => Some(Self::Step),
            8 => Some(Self::StepActions),
            9 => Some(Self::Episode),
            10 => Some(Self::Latency),
            _ => None,
        }
    }
}

/// Which MDP a rollout runs in. Source samples are free, target samples are counted.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// The source task (the policy's own observation space).
    Source = 0,
    /// The transformed target task.
    Target = 1,
}

impl Role {
    /// Decodes the raw field, `None` for an unknown value.
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            0 => Some(Self::Source),
            1 => Some(Self::Target),
            _ => None,
        }
    }
    /// Lower-case name, as used on the command line and in files.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Source => "source",
            Self::Target => "target",
        }
    }
}

/// Runtime → simulator work order (iceoryx2 user header; payload `[f32]` actions).
///
/// Field order keeps every field naturally aligned so `#[repr(C)]` and Python's
/// `ctypes.Structure` agree without padding surprises.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("lumos_JobHeader")]
pub struct JobHeader {
    /// Always [`MAGIC`].
    pub magic: u32,
    /// Always [`WIRE_VERSION`].
    pub version: u32,
    /// [`task_hash`] of the task the run is for.
    pub task_hash: u64,
    /// Action-sequence id within the run.
    pub job_id: u64,
    /// Unique id of this chunk of the job within the run.
    pub chunk_id: u64,
    /// Index (within the job) of the first rollout of this chunk.
    pub rollout_begin: u64,
    /// Run seed; each rollout's initial state is drawn from `(seed, role, job_id, rollout)`.
    pub seed: u64,
    /// A [`JobKind`] value.
    pub kind: u32,
    /// A [`Role`] value.
    pub role: u32,
    /// Rollouts in this chunk.
    pub num_worlds: u32,
    /// Observations per rollout (s_0 .. s_{horizon-1}); `horizon - 1` actions are applied.
    pub horizon: u32,
    /// Action dimension of the payload rows.
    pub act_dim: u32,
    /// Simulator this chunk is addressed to.
    pub sim_id: u32,
}

/// Simulator → runtime observation batch header (iceoryx2 user header; payload `[f32]`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("lumos_BatchHeader")]
pub struct BatchHeader {
    /// Always [`MAGIC`].
    pub magic: u32,
    /// Always [`WIRE_VERSION`].
    pub version: u32,
    /// [`task_hash`] of the simulator's task.
    pub task_hash: u64,
    /// Per-simulator batch sequence number, starting at 0, +1 per batch sent.
    pub seq: u64,
    /// Job (action sequence) the observations belong to.
    pub job_id: u64,
    /// Chunk the observations belong to.
    pub chunk_id: u64,
    /// Rollout index (within the job) of the first world in the batch.
    pub rollout_begin: u64,
    /// A [`BatchKind`] value.
    pub kind: u32,
    /// A [`Role`] value.
    pub role: u32,
    /// Sending simulator.
    pub sim_id: u32,
    /// Index h of the first step in the batch.
    pub step_begin: u32,
    /// Steps in the batch.
    pub num_steps: u32,
    /// Worlds (rollouts) in the batch.
    pub num_worlds: u32,
    /// Observation dimension.
    pub obs_dim: u32,
    /// Action dimension of the simulator's task.
    pub act_dim: u32,
    /// Source observation dimension of the simulator's task (set in every batch, so a
    /// [`BatchKind::Hello`] tells the runtime both dimensions).
    pub source_obs_dim: u32,
    /// Process id of the sending simulator (for diagnostics and dead-process detection).
    pub pid: u32,
}

impl BatchHeader {
    /// Number of `f32` elements the payload of this header must have.
    pub fn expected_len(&self) -> usize {
        match BatchKind::from_raw(self.kind) {
            Some(BatchKind::Obs) => {
                self.num_steps as usize * self.num_worlds as usize * self.obs_dim as usize
            }
            Some(BatchKind::Hello) => 2 * self.act_dim as usize,
            Some(BatchKind::Actions) => self.num_steps as usize * self.act_dim as usize,
            Some(BatchKind::Error) => (self.num_worlds as usize).div_ceil(4),
            Some(BatchKind::Step) => self.num_worlds as usize * self.obs_dim as usize,
            Some(BatchKind::StepActions) => self.num_worlds as usize * self.act_dim as usize,
            Some(BatchKind::Episode) => self.num_worlds as usize * 4,
            Some(BatchKind::Latency) => self.num_worlds as usize,
            _ => 0,
        }
    }
}

/// 64-bit FNV-1a of a task name; the Python side computes the same.
pub fn task_hash(name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// iceoryx2 service names of one run, all under `lumos/<run_id>/`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    run_id: String,
}

impl ServiceNames {
    /// Names for the run `run_id` (must be a valid service-name fragment: `[A-Za-z0-9_-]`).
    pub fn new(run_id: impl Into<String>) -> Self {
        Self { run_id: run_id.into() }
    }
    /// The run id.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }
    /// Runtime → simulator `sim_id`: jobs.
    pub fn jobs(&self, sim_id: u32) -> String {
        format!("lumos/{}/sim/{}/jobs", self.run_id, sim_id)
    }
    /// All simulators → runtime: observation batches.
    pub fn obs(&self) -> String {
        format!("lumos/{}/obs", self.run_id)
    }
    /// Deployment, runtime → policy process: lifted observations.
    pub fn lifted(&self) -> String {
        format!("lumos/{}/lifted", self.run_id)
    }
    /// Deployment, policy process → simulator `sim_id`: actions.
    pub fn actions(&self, sim_id: u32) -> String {
        format!("lumos/{}/sim/{}/actions", self.run_id, sim_id)
    }
    /// Event service that wakes the reader of the data service `data` (polite mode).
    pub fn event_of(data: &str) -> String {
        format!("{data}/ev")
    }
}

/// Largest payload of one observation batch in `f32` elements (16 MiB): one env step of a
/// chunk must fit, which bounds a chunk's worlds at `MAX_BATCH_ELEMS / obs_dim` (GPU chunks
/// of Ant, d = 105, need 32768 × 105 = 3.4 Mi).
pub const MAX_BATCH_ELEMS: usize = 1 << 22;
/// Simulators group consecutive steps of a chunk into one batch up to this many `f32`
/// elements (4 MiB): large enough to amortise a send, small enough that the CPU backend's
/// samples stay a few MiB (iceoryx2 segments grow by powers of two only when a batch needs it).
pub const PREFERRED_BATCH_ELEMS: usize = 1 << 20;
/// Subscriber buffer of the observation service, in batches.
pub const OBS_BUFFER: usize = 16;
/// `sim_id` of the policy process in the headers it publishes.
pub const POLICY_SIM_ID: u32 = 0xFFFF_FFF0;
/// Subscriber buffer of the deployment services (lifted observations, actions), in steps.
pub const STEP_BUFFER: usize = 4;
/// Subscriber buffer of each job service, in chunks.
pub const JOB_BUFFER: usize = 8;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_known_values() {
        // Reference values of 64-bit FNV-1a.
        assert_eq!(task_hash(""), 0xcbf29ce484222325);
        assert_eq!(task_hash("a"), 0xaf63dc4c8601ec8c);
    }

    #[test]
    fn header_layout_has_no_padding() {
        assert_eq!(core::mem::size_of::<JobHeader>(), 8 + 5 * 8 + 6 * 4);
        assert_eq!(core::mem::size_of::<BatchHeader>(), 8 + 5 * 8 + 10 * 4);
        assert_eq!(core::mem::align_of::<BatchHeader>(), 8);
    }

    #[test]
    fn expected_len_by_kind() {
        let mut h = BatchHeader {
            magic: MAGIC, version: WIRE_VERSION, task_hash: 0, seq: 0, job_id: 0, chunk_id: 0,
            rollout_begin: 0, kind: BatchKind::Obs as u32, role: 1, sim_id: 0, step_begin: 0,
            num_steps: 3, num_worlds: 4, obs_dim: 5, act_dim: 2, source_obs_dim: 5, pid: 0,
        };
        assert_eq!(h.expected_len(), 60);
        h.kind = BatchKind::Hello as u32;
        assert_eq!(h.expected_len(), 4);
        h.kind = BatchKind::ChunkDone as u32;
        assert_eq!(h.expected_len(), 0);
    }
}
