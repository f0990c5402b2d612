//! Source-policy runtime: load a shipped `models/<task>/` policy and act with it.
//!
//! # Overview
//!
//! A trained source policy π_S lives in `models/<task>/` (see `models/README.md`):
//!
//! * `policy.pt` — a frozen TorchScript module, `forward(obs_normalised: f32 [B, d]) -> f32 [B, a]`,
//!   the deterministic (Gaussian-mean) action, **not** clipped, **no** normalisation inside;
//! * `obs_norm.json` — the frozen VecNormalize observation statistics
//!   `{mean, var, epsilon, clip_obs}`;
//! * `metadata.json` — among much else `action_low` / `action_high` (and `obs_dim`,
//!   `action_dim`, checked when present).
//!
//! [`Policy::load`] reads and validates the three files and runs one probe forward pass;
//! every failure is a [`PolicyLoadError`] whose one-line message names the file (and the
//! field, or expected vs. got). [`Policy::act_batch`] and [`Policy::act`] apply exactly the
//! convention of `models/README.md`, which is what stable-baselines3's
//! `model.predict(vecnormalize.normalize_obs(obs), deterministic=True)` computes:
//!
//! ```text
//! obs'   = clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)   // in f64, then cast to f32
//! a_raw  = policy.pt(obs')                                                  // CModule forward under no_grad
//! action = clip(a_raw, action_low, action_high)
//! ```
//!
//! The normalisation is done in `f64` and then rounded to `f32`, as numpy does it in SB3
//! (float32 observations minus float64 statistics). The parity test
//! (`tests/parity.rs`) checks the actions against SB3's on 64 random and a few extreme
//! observations to 1e-5. Acting errors (wrong observation or output length, a failing
//! forward pass) are [`PolicyError`]s; NaN observations are not rejected and give NaN
//! actions, as in SB3.
//!
//! ```no_run
//! use lumos_policy::Policy;
//! let policy = Policy::load(std::path::Path::new("models/swimmer"))?;
//! let obs = vec![0.0f32; policy.obs_dim()];
//! let mut action = vec![0.0f32; policy.act_dim()];
//! policy.act(&obs, &mut action)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # The native path
//!
//! [`NativePolicy`] runs the same policy without libtorch in the step: the MLP's weights
//! are read once from the frozen `policy.pt` ([`NativeMlp::from_torchscript`]), run by
//! `lumos_kernels` (packed AVX2+FMA gemv with fused bias and ReLU/Tanh), with the same
//! normalisation and clipping code as [`Policy`] and no allocation per step.
//! [`NativePolicy::load`] (or [`Policy::native`]) checks it against the tch module on probe
//! observations before handing it out; `tests/native.rs` holds the shipped policies to
//! 1e-5. Non-MLP models are refused with [`NativeLoadError::UnsupportedArchitecture`] and
//! stay on [`Policy`]. About 10x faster than tch for one HalfCheetah observation
//! (`docs/BENCHMARKS.md`, "Deployment kernels").
//!
//! ```no_run
//! use lumos_policy::NativePolicy;
//! let mut policy = NativePolicy::load(std::path::Path::new("models/halfcheetah"))?;
//! let obs = vec![0.0f32; policy.obs_dim()];
//! let mut action = vec![0.0f32; policy.act_dim()];
//! policy.act(&obs, &mut action)?; // &mut self: the hidden buffers are the policy's own
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # Finding libtorch at run time
//!
//! `tch` links the shared libraries of the PyPI `torch` wheel (build with
//! `LIBTORCH_USE_PYTORCH=1` and the virtualenv's `python` first on `PATH`, as the
//! Makefile does). So that programs find them **without** `LD_LIBRARY_PATH`, this crate's
//! `build.rs` takes the libtorch library directory that `torch-sys` exports
//! (`DEP_TCH_LIBTORCH_LIB`; fallback: `LIBTORCH_LIB`, `LIBTORCH/lib`, or asking
//! `python3 -c "import torch"` on `PATH`) and
//!
//! * emits `cargo:rustc-link-arg=-Wl,-rpath,<dir>` — a `RUNPATH` entry in this crate's own
//!   test, bench and example binaries;
//! * re-exports the directory as `DEP_LUMOS_POLICY_LIBTORCH_LIB` (`links = "lumos_policy"`)
//!   to crates that depend on `lumos-policy` directly. Cargo does not pass link arguments on
//!   to dependents, so a binary crate using this one needs a two-line `build.rs`:
//!
//! ```text
//! fn main() {
//!     if let Ok(dir) = std::env::var("DEP_LUMOS_POLICY_LIBTORCH_LIB") {
//!         println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
//!     }
//! }
//! ```
//!
//! The rpath is the absolute path of the build machine's `torch/lib`; a binary copied to
//! another machine needs the same path there or `LD_LIBRARY_PATH`. `ldd` on a test binary
//! shows `libtorch_cpu.so => <venv>/lib/python3.11/site-packages/torch/lib/libtorch_cpu.so`.
//! [`LIBTORCH_LIB_DIR`] is the directory compiled in.
//!
//! # Threads
//!
//! libtorch's intra-op thread pool is left as it is; for the lowest single-observation
//! latency call `tch::set_num_threads(1)` once in the acting process.
#![deny(missing_docs)]

use std::fs;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use tch::{CModule, Device, Kind, Tensor};

mod native;
/// The kernels crate the native path runs on (its `Activation`, `Isa`, `Linear`).
pub use lumos_kernels;
pub use native::{
    NativeLayer, NativeLoadError, NativeMlp, NativePolicy, LOAD_CHECK_PROBES, LOAD_CHECK_TOL,
};

/// The libtorch library directory this crate was built against (and put into the rpath of
/// its own test binaries), as found by `build.rs`.
pub const LIBTORCH_LIB_DIR: &str = env!("LUMOS_POLICY_LIBTORCH_LIB");

/// File names of a policy directory.
pub const POLICY_FILE: &str = "policy.pt";
/// File name of the observation statistics.
pub const OBS_NORM_FILE: &str = "obs_norm.json";
/// File name of the metadata (action bounds).
pub const METADATA_FILE: &str = "metadata.json";

/// Why a policy directory could not be loaded. Each message is one line naming the path.
#[derive(Debug, thiserror::Error)]
pub enum PolicyLoadError {
    /// The policy directory does not exist or is not a directory.
    #[error("policy directory {} does not exist or is not a directory", path.display())]
    MissingDir {
        /// The directory given to [`Policy::load`].
        path: PathBuf,
    },
    /// A required file of the policy directory is missing.
    #[error("policy file {} is missing", path.display())]
    MissingFile {
        /// The missing file.
        path: PathBuf,
    },
    /// A file exists but could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// `policy.pt` is not a loadable TorchScript module, or its probe forward pass failed.
    #[error("corrupt TorchScript policy {}: {reason}", path.display())]
    CorruptTorchScript {
        /// The `policy.pt` file.
        path: PathBuf,
        /// libtorch's message, first line only.
        reason: String,
    },
    /// `obs_norm.json` is not valid JSON of the expected shape, or a value is invalid.
    #[error("bad observation statistics {}: {reason}", path.display())]
    BadObsNorm {
        /// The `obs_norm.json` file.
        path: PathBuf,
        /// What is wrong, naming the field.
        reason: String,
    },
    /// `metadata.json` is not valid JSON of the expected shape, or a value is invalid.
    #[error("bad policy metadata {}: {reason}", path.display())]
    BadMetadata {
        /// The `metadata.json` file.
        path: PathBuf,
        /// What is wrong, naming the field.
        reason: String,
    },
    /// Two files (or the module's output) disagree about a dimension.
    #[error("dimension mismatch in policy {}: {what}: expected {expected}, got {got}", dir.display())]
    DimensionMismatch {
        /// The policy directory.
        dir: PathBuf,
        /// Which fields disagree, e.g. `metadata.json obs_dim vs obs_norm.json mean length`.
        what: String,
        /// The value the first-named source implies.
        expected: String,
        /// The value found.
        got: String,
    },
}

/// Why acting failed.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The observation slice does not hold `n * obs_dim` values.
    #[error("observation length: expected {expected} f32 ({n} x obs_dim {obs_dim}), got {got}")]
    ObsLength {
        /// `n * obs_dim`.
        expected: usize,
        /// `obs.len()`.
        got: usize,
        /// Batch size asked for.
        n: usize,
        /// The policy's observation dimension.
        obs_dim: usize,
    },
    /// The action slice does not hold `n * act_dim` values.
    #[error("action buffer length: expected {expected} f32 ({n} x act_dim {act_dim}), got {got}")]
    OutLength {
        /// `n * act_dim`.
        expected: usize,
        /// `out.len()`.
        got: usize,
        /// Batch size asked for.
        n: usize,
        /// The policy's action dimension.
        act_dim: usize,
    },
    /// libtorch failed during the forward pass, or returned an unexpected shape.
    #[error("policy forward pass failed: {0}")]
    Forward(String),
}

#[derive(Deserialize)]
struct ObsNormFile {
    mean: Vec<f64>,
    var: Vec<f64>,
    epsilon: f64,
    clip_obs: f64,
}

#[derive(Deserialize)]
struct MetadataFile {
    action_low: Vec<f64>,
    action_high: Vec<f64>,
    #[serde(default)]
    obs_dim: Option<usize>,
    #[serde(default)]
    action_dim: Option<usize>,
}

/// A loaded source policy: TorchScript module, frozen observation statistics and action
/// bounds. `Send + Sync`; acting takes `&self`.
pub struct Policy {
    dir: PathBuf,
    module: CModule,
    mean: Vec<f64>,
    std: Vec<f64>,
    clip_obs: f64,
    action_low: Vec<f32>,
    action_high: Vec<f32>,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("dir", &self.dir)
            .field("obs_dim", &self.obs_dim())
            .field("act_dim", &self.act_dim())
            .field("clip_obs", &self.clip_obs)
            .finish_non_exhaustive()
    }
}

fn first_line(s: &str) -> String {
    s.lines()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("")
        .trim()
        .to_string()
}

fn read_file(path: &Path) -> Result<Vec<u8>, PolicyLoadError> {
    match fs::read(path) {
        Ok(b) => Ok(b),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(PolicyLoadError::MissingFile {
            path: path.to_path_buf(),
        }),
        Err(source) => Err(PolicyLoadError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

fn check_finite(name: &str, v: &[f64]) -> Result<(), String> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(format!("field `{name}`[{i}] is not finite ({})", v[i])),
        None => Ok(()),
    }
}

impl Policy {
    /// Loads `dir/policy.pt`, `dir/obs_norm.json` and `dir/metadata.json`, validates them
    /// against each other and runs one probe forward pass on a zero observation to check
    /// the module's output shape.
    pub fn load(dir: &Path) -> Result<Policy, PolicyLoadError> {
        if !dir.is_dir() {
            return Err(PolicyLoadError::MissingDir {
                path: dir.to_path_buf(),
            });
        }
        let norm_path = dir.join(OBS_NORM_FILE);
        let meta_path = dir.join(METADATA_FILE);
        let pt_path = dir.join(POLICY_FILE);
        for p in [&pt_path, &norm_path, &meta_path] {
            if !p.is_file() {
                return Err(PolicyLoadError::MissingFile { path: p.clone() });
            }
        }

        // obs_norm.json
        let bad_norm = |reason: String| PolicyLoadError::BadObsNorm {
            path: norm_path.clone(),
            reason,
        };
        let norm: ObsNormFile =
            serde_json::from_slice(&read_file(&norm_path)?).map_err(|e| bad_norm(e.to_string()))?;
        if norm.mean.is_empty() {
            return Err(bad_norm("field `mean` is empty".into()));
        }
        if norm.mean.len() != norm.var.len() {
            return Err(bad_norm(format!(
                "field `var` has {} entries, expected {} (length of `mean`)",
                norm.var.len(),
                norm.mean.len()
            )));
        }
        check_finite("mean", &norm.mean).map_err(bad_norm)?;
        check_finite("var", &norm.var).map_err(bad_norm)?;
        if let Some(i) = norm.var.iter().position(|&v| v < 0.0) {
            return Err(bad_norm(format!(
                "field `var`[{i}] is negative ({})",
                norm.var[i]
            )));
        }
        if !(norm.epsilon.is_finite() && norm.epsilon >= 0.0) {
            return Err(bad_norm(format!(
                "field `epsilon` must be finite and >= 0, got {}",
                norm.epsilon
            )));
        }
        if norm.clip_obs.is_nan() || norm.clip_obs <= 0.0 {
            return Err(bad_norm(format!(
                "field `clip_obs` must be > 0, got {}",
                norm.clip_obs
            )));
        }
        let std: Vec<f64> = norm.var.iter().map(|v| (v + norm.epsilon).sqrt()).collect();
        if let Some(i) = std.iter().position(|&s| s == 0.0) {
            return Err(bad_norm(format!(
                "field `var`[{i}] + `epsilon` is 0: division by zero"
            )));
        }
        let obs_dim = norm.mean.len();

        // metadata.json
        let bad_meta = |reason: String| PolicyLoadError::BadMetadata {
            path: meta_path.clone(),
            reason,
        };
        let meta: MetadataFile =
            serde_json::from_slice(&read_file(&meta_path)?).map_err(|e| bad_meta(e.to_string()))?;
        check_finite("action_low", &meta.action_low).map_err(bad_meta)?;
        check_finite("action_high", &meta.action_high).map_err(bad_meta)?;
        let mismatch =
            |what: &str, expected: usize, got: usize| PolicyLoadError::DimensionMismatch {
                dir: dir.to_path_buf(),
                what: what.to_string(),
                expected: expected.to_string(),
                got: got.to_string(),
            };
        if let Some(d) = meta.obs_dim {
            if d != obs_dim {
                return Err(mismatch(
                    "metadata.json `obs_dim` vs obs_norm.json `mean` length",
                    d,
                    obs_dim,
                ));
            }
        }
        let act_dim = meta.action_low.len();
        if act_dim == 0 {
            return Err(bad_meta("field `action_low` is empty".into()));
        }
        if meta.action_high.len() != act_dim {
            return Err(mismatch(
                "metadata.json `action_low` length vs `action_high` length",
                act_dim,
                meta.action_high.len(),
            ));
        }
        if let Some(a) = meta.action_dim {
            if a != act_dim {
                return Err(mismatch(
                    "metadata.json `action_dim` vs `action_low` length",
                    a,
                    act_dim,
                ));
            }
        }
        if let Some(i) = (0..act_dim).find(|&i| meta.action_low[i] > meta.action_high[i]) {
            return Err(bad_meta(format!(
                "field `action_low`[{i}] = {} exceeds `action_high`[{i}] = {}",
                meta.action_low[i], meta.action_high[i]
            )));
        }

        // policy.pt
        let corrupt = |reason: String| PolicyLoadError::CorruptTorchScript {
            path: pt_path.clone(),
            reason,
        };
        let mut module = CModule::load_on_device(&pt_path, Device::Cpu)
            .map_err(|e| corrupt(first_line(&e.to_string())))?;
        module.set_eval();

        let policy = Policy {
            dir: dir.to_path_buf(),
            module,
            mean: norm.mean,
            std,
            clip_obs: norm.clip_obs,
            action_low: meta.action_low.iter().map(|&x| x as f32).collect(),
            action_high: meta.action_high.iter().map(|&x| x as f32).collect(),
        };

        // Probe: one zero observation must give [1, act_dim].
        let probe = Tensor::zeros([1, obs_dim as i64], (Kind::Float, Device::Cpu));
        let out = tch::no_grad(|| policy.module.forward_ts(&[probe])).map_err(|e| {
            corrupt(format!(
                "probe forward on a [1, {obs_dim}] input failed: {}",
                first_line(&e.to_string())
            ))
        })?;
        let size = out.size();
        if size != [1, act_dim as i64] {
            return Err(PolicyLoadError::DimensionMismatch {
                dir: dir.to_path_buf(),
                what:
                    "policy.pt output shape for a [1, obs_dim] input vs metadata.json action bounds"
                        .into(),
                expected: format!("[1, {act_dim}]"),
                got: format!("{size:?}"),
            });
        }
        Ok(policy)
    }

    /// The policy directory this was loaded from.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Observation dimension `d` (length of `obs_norm.json` `mean`).
    pub fn obs_dim(&self) -> usize {
        self.mean.len()
    }

    /// Action dimension `a` (length of `metadata.json` `action_low`).
    pub fn act_dim(&self) -> usize {
        self.action_low.len()
    }

    /// Lower action bounds (`metadata.json` `action_low`).
    pub fn action_low(&self) -> &[f32] {
        &self.action_low
    }

    /// Upper action bounds (`metadata.json` `action_high`).
    pub fn action_high(&self) -> &[f32] {
        &self.action_high
    }

    /// Writes the normalised, clipped observations of `obs` (row-major `[n, obs_dim]`)
    /// into `dst` (same length). Computed in f64, rounded to f32, as SB3 does.
    pub fn normalise_into(&self, obs: &[f32], dst: &mut [f32]) {
        normalise_rows(obs, dst, &self.mean, &self.std, self.clip_obs);
    }

    /// Acts on a batch: `obs` is row-major `[n, obs_dim]` raw observations, `out` receives
    /// row-major `[n, act_dim]` clipped deterministic actions. `n == 0` is a no-op.
    pub fn act_batch(&self, obs: &[f32], n: usize, out: &mut [f32]) -> Result<(), PolicyError> {
        let (d, a) = (self.obs_dim(), self.act_dim());
        if obs.len() != n * d {
            return Err(PolicyError::ObsLength {
                expected: n * d,
                got: obs.len(),
                n,
                obs_dim: d,
            });
        }
        if out.len() != n * a {
            return Err(PolicyError::OutLength {
                expected: n * a,
                got: out.len(),
                n,
                act_dim: a,
            });
        }
        if n == 0 {
            return Ok(());
        }
        let mut norm = vec![0f32; n * d];
        self.normalise_into(obs, &mut norm);
        let fwd = |e: tch::TchError| PolicyError::Forward(first_line(&e.to_string()));
        let input = Tensor::f_from_slice(&norm)
            .and_then(|t| t.f_view([n as i64, d as i64]))
            .map_err(fwd)?;
        let raw = tch::no_grad(|| self.module.forward_ts(&[input])).map_err(fwd)?;
        let size = raw.size();
        if size != [n as i64, a as i64] {
            return Err(PolicyError::Forward(format!(
                "output shape: expected [{n}, {a}], got {size:?}"
            )));
        }
        let raw = if raw.kind() == Kind::Float {
            raw
        } else {
            raw.f_to_kind(Kind::Float).map_err(fwd)?
        };
        raw.f_copy_data(out, n * a).map_err(fwd)?;
        clip_actions(out, &self.action_low, &self.action_high);
        Ok(())
    }

    /// Acts on one observation (`obs_dim` values) into `out` (`act_dim` values).
    pub fn act(&self, obs: &[f32], out: &mut [f32]) -> Result<(), PolicyError> {
        self.act_batch(obs, 1, out)
    }
}

/// The normalisation of [`Policy::normalise_into`], shared with [`NativePolicy`]: rows of
/// `mean.len()` values, in f64, rounded to f32.
pub(crate) fn normalise_rows(obs: &[f32], dst: &mut [f32], mean: &[f64], std: &[f64], clip: f64) {
    let d = mean.len();
    for (row_in, row_out) in obs.chunks_exact(d).zip(dst.chunks_exact_mut(d)) {
        for j in 0..d {
            let z = (row_in[j] as f64 - mean[j]) / std[j];
            row_out[j] = z.clamp(-clip, clip) as f32;
        }
    }
}

/// Clips rows of `low.len()` actions to the bounds, shared with [`NativePolicy`].
pub(crate) fn clip_actions(out: &mut [f32], low: &[f32], high: &[f32]) {
    for row in out.chunks_exact_mut(low.len()) {
        for (x, (&lo, &hi)) in row.iter_mut().zip(low.iter().zip(high)) {
            // Comparisons, as np.clip does: a NaN action stays NaN.
            if *x < lo {
                *x = lo;
            } else if *x > hi {
                *x = hi;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policy_is_send_sync() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<Policy>();
    }

    #[test]
    fn libtorch_dir_is_known() {
        assert!(
            Path::new(LIBTORCH_LIB_DIR).join("libtorch_cpu.so").exists(),
            "{LIBTORCH_LIB_DIR}"
        );
    }
}
