//! One module per subcommand.
pub mod anytime;
pub mod bench;
pub mod bench_ingest;
pub mod calibrate;
pub mod calibrate_mlp;
pub mod deploy;
pub mod drift;
pub mod policy;
pub mod stress;
pub mod tasks;
