//! # lumos-service: runtime services
//!
//! The third layer of the runtime (wire types ← statistics/fitting ← **services** ← CLI).
//! It owns everything that involves other processes and shared memory:
//!
//! - [`project::Project`]: where the project lives (simulator package, `models/`, the Python
//!   interpreter) — found once, passed everywhere.
//! - [`task::TaskSpec`]: a task as described by `models/tasks/<name>.json` (dimensions,
//!   family, and the ground-truth undo used **only** to verify a fitted map).
//! - [`transport::Transport`]: the iceoryx2 node and services of one run (observation
//!   subscriber, one job publisher per simulator).
//! - [`fleet::Fleet`]: the simulator processes (spawn, handshake, exit, stderr).
//! - [`child::CapturedChild`]: a child process and the last lines of its stderr (a
//!   simulator, or a deployment's policy process).
//! - [`sampler::Session`]: a sampling session shared by every method — simulators up,
//!   open-loop chunks out, batches into a [`sampler::ChunkSink`], every sample accounted for.
//! - [`calibrate::calibrate`]: a whole LUMOS-LIN calibration — jobs out, batches in, every
//!   sample accounted for, fit, verification, map file.
//! - [`anytime::calibrate_anytime`]: LUMOS-LIN that stops sampling the target once a
//!   jackknife confidence bound on the map's error is below a tolerance.
//! - [`twin::select_ridge`]: the ridge of a LUMOS-LIN fit chosen on the source calibrated
//!   against itself (`--ridge twin`), whose undo map is the identity by construction.
//! - [`design::design_sequences`]: action sequences searched on the source task for a
//!   well-conditioned LUMOS-LIN design (`--actions design`).
//! - [`actions_file::ActionsFile`]: the sequences of a run saved (`--save-actions`) and
//!   spent again (`--actions-from`), so a design is searched once for every budget.
//! - [`checkpoint::LinCheckpoint`]: the crash-safe checkpoint of a calibration's completed
//!   chunks that `--resume` continues from.
//! - [`stress::stress`]: calibrations back to back under load, with sample accounting,
//!   memory, shared-memory and latency figures.
#![deny(missing_docs)]

pub mod actions;
pub mod actions_file;
pub mod anytime;
pub mod calibrate;
pub mod deploy;
pub mod drift;
pub mod design;
pub mod calibrate_mlp;
pub mod child;
pub mod checkpoint;
pub mod fleet;
pub mod project;
pub mod sampler;
pub mod stress;
pub mod task;
pub mod transport;
pub mod twin;
pub mod undo;
pub mod policy_server;
