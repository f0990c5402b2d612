//! The crate's error type.

use std::path::PathBuf;

/// Errors of building, feeding, training, checkpointing and exporting a [`crate::Trainer`].
#[derive(Debug, thiserror::Error)]
pub enum MlpError {
    /// A configuration value is out of range or inconsistent.
    #[error("invalid MLP configuration: {0}")]
    Config(String),
    /// A slice has the wrong number of values.
    #[error("{what} has {got} values, expected {expected}")]
    Shape {
        /// What was passed.
        what: String,
        /// The number required.
        expected: usize,
        /// The number given.
        got: usize,
    },
    /// A job (action-sequence) index beyond the planned sequences.
    #[error("job {job} is out of range: the plan has {sequences} sequences")]
    JobOutOfRange {
        /// The job given.
        job: usize,
        /// Planned sequences.
        sequences: usize,
    },
    /// Observations with a NaN or an infinity reached the trainer (the sink quarantines
    /// them before; this is the trainer's own guard).
    #[error("{role} rollouts {begin}..{end} of job {job}: value {index} is not finite")]
    NonFinite {
        /// `target` or `source`.
        role: &'static str,
        /// Job.
        job: usize,
        /// First rollout of the chunk.
        begin: u64,
        /// One past its last rollout.
        end: u64,
        /// Index of the first bad value in the chunk.
        index: usize,
    },
    /// Rollouts that were already ingested (a chunk delivered twice).
    #[error("{role} rollouts {begin}..{end} of job {job} overlap rollouts already ingested")]
    Duplicate {
        /// `target` or `source`.
        role: &'static str,
        /// Job.
        job: usize,
        /// First rollout of the chunk.
        begin: u64,
        /// One past its last rollout.
        end: u64,
    },
    /// The memory cap cannot hold one target rollout per sequence.
    #[error(
        "buffer cap of {cap_bytes} bytes cannot hold one target rollout per sequence: \
         {sequences} sequences x horizon {horizon} x d_T {d_t} x 4 bytes needs {need_bytes} bytes \
         (raise --buffer-mb to at least {need_mb})"
    )]
    BufferTooSmall {
        /// The cap.
        cap_bytes: u64,
        /// Bytes for one rollout per sequence.
        need_bytes: u64,
        /// The same in MiB, rounded up.
        need_mb: u64,
        /// Planned sequences.
        sequences: usize,
        /// Horizon.
        horizon: usize,
        /// Target dimension.
        d_t: usize,
    },
    /// libtorch reported an error.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// The requested device is not available.
    #[error("device {0} is not available (tch sees no CUDA device; use --device cpu or auto)")]
    Device(String),
    /// A checkpoint file is unreadable, truncated, corrupt, or does not fit the run.
    #[error("checkpoint {}: {problem}", .path.display())]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What is wrong, in one line.
        problem: String,
    },
    /// A checkpoint could not be written.
    #[error("checkpoint {}: cannot write: {source}", .path.display())]
    CheckpointWrite {
        /// The destination.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The map file could not be built, read or written.
    #[error(transparent)]
    Map(#[from] lumos_stats::MapFileError),
    /// Training has no sequence with both source statistics and a target rollout.
    #[error("nothing to train on: no sequence has both source statistics and a kept target rollout")]
    NoData,
}
