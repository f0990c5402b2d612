//! LUMOS (the paper's Algorithm 2, eq. 9): a non-linear undo map `U_theta`, an MLP in
//! tch, trained **online** while observation batches still stream in.
//!
//! Main types:
//!
//! * [`Trainer`] ([`trainer`]): holds the network, Adam's state, the per-job source
//!   statistics `psi^S` and the [`ReplayBuffer`]; ingests committed chunks
//!   ([`Trainer::add_target_chunk`], [`Trainer::add_source_chunk`]) and takes gradient
//!   steps on everything ingested so far ([`Trainer::step_some`] with a [`StepBudget`], the
//!   call a runtime makes while it waits for batches; [`Trainer::train_to_end`] after the
//!   last batch). The loss is eq. 9 over minibatches of action sequences; Adam with L2
//!   weight decay is computed exactly as `torch.optim.Adam`.
//! * [`ReplayBuffer`] ([`buffer`]): the per-rollout target observations under a byte cap,
//!   with a uniform, order-independent rollout subsample per sequence when the cap is
//!   smaller than the plan (the estimator and its bias are documented there).
//! * [`TrainerConfig`] ([`config`]): data shape, network, optimiser, schedule, cap
//!   ([`TrainerConfig::paper`] gives the paper's settings); [`DeviceChoice`] picks CPU or
//!   CUDA.
//! * [`checkpoint`]: atomic, checksummed checkpoints of the complete trainer state
//!   (weights, Adam, schedule, buffer, source statistics); a resumed trainer continues
//!   exactly.
//! * [`TchUndo`] ([`eval`]): a map file of kind `mlp` (`lumos_stats::MlpUndoMap`) loaded
//!   into tch for batched evaluation; [`Trainer::to_map`] writes one.
//!
//! libtorch is found at run time through an rpath, as in `lumos-policy`: this crate's
//! `build.rs` re-exports the directory as `DEP_LUMOS_MLP_LIBTORCH_LIB` to direct
//! dependents, whose own `build.rs` emits `-Wl,-rpath,<dir>`.
#![deny(missing_docs)]

pub mod buffer;
pub mod checkpoint;
pub mod config;
mod error;
pub mod eval;
pub mod trainer;

pub use buffer::{InsertOutcome, ReplayBuffer};
pub use config::{Activation, Arch, DeviceChoice, LossForm, LossWeights, TrainerConfig};
pub use error::MlpError;
pub use eval::TchUndo;
pub use trainer::{BestWeights, LossSummary, Norms, ResidualInit, StepBudget, StepReport, Trainer};

/// Tells glibc's allocator to keep freed memory for reuse instead of returning it to the
/// kernel, for the rest of the process (CPU training; a no-op elsewhere).
///
/// Why: a training step allocates and frees tens of MB of activations. By default glibc
/// unmaps (or trims) them on free, so every step faults the same pages in again and the
/// kernel zeroes them: on a 2-core VM that was half the time of a PolarAnt-sized step.
/// Blocks up to 32 MiB then come from the heap, and the heap is never trimmed below 2 GiB.
/// Process-wide, so it is the caller's choice (the calibration and `bench_train` call it).
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called before training
    // allocates, and glibc's mallopt is thread-safe.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

/// The tch version this crate is built with, for callers that name devices or tensors.
pub use tch;

/// The libtorch library directory this crate was built against (its rpath).
pub const LIBTORCH_LIB_DIR: &str = env!("LUMOS_MLP_LIBTORCH_LIB");
