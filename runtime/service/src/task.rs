//! Task descriptions (`models/tasks/<name>.json`, written by `lumos_bridge.tasks`).
//!
//! The ground-truth undo map in a task file exists **only to verify** a fitted map; the
//! calibration code never reads it before the fit is done.

use std::path::{Path, PathBuf};

use serde::Deserialize;

/// Errors of loading task descriptions.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    /// The task name is not among `models/tasks/*.json`.
    #[error("unknown task '{name}' (known: {known})")]
    Unknown {
        /// Name asked for.
        name: String,
        /// Comma-separated list of known tasks.
        known: String,
    },
    /// The tasks directory cannot be read.
    #[error("cannot read task directory {path}: {source}")]
    Dir {
        /// Directory.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// A task file cannot be read or parsed.
    #[error("task file {path}: {message}")]
    File {
        /// File.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// Sparse ground-truth undo map: φ_S = A φ_T + b.
#[derive(Debug, Clone, Deserialize)]
pub struct GroundTruth {
    /// d_S.
    pub rows: usize,
    /// d_T.
    pub cols: usize,
    /// Non-zero entries `[i, j, value]` of A.
    pub entries: Vec<(usize, usize, f64)>,
    /// b (length d_S).
    pub bias: Vec<f64>,
}

impl GroundTruth {
    /// Dense row-major A.
    pub fn dense_a(&self) -> Vec<f64> {
        let mut a = vec![0.0; self.rows * self.cols];
        for &(i, j, v) in &self.entries {
            a[i * self.cols + j] = v;
        }
        a
    }
}

/// One task as described by its JSON file.
#[derive(Debug, Clone, Deserialize)]
pub struct TaskSpec {
    /// Task name, e.g. `rotated-halfcheetah`.
    pub name: String,
    /// `source`, `rotated`, `fusion`, … .
    pub family: String,
    /// Name of the source task.
    pub source: String,
    /// Target observation dimension d_T.
    pub obs_dim: usize,
    /// Source observation dimension d_S.
    pub source_obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// One-line description.
    #[serde(default)]
    pub description: String,
    /// Ground truth, for verification only.
    #[serde(default)]
    pub ground_truth_undo: Option<GroundTruth>,
    /// Where the description was read from.
    #[serde(skip)]
    pub path: PathBuf,
}

impl TaskSpec {
    fn from_file(path: &Path) -> Result<Self, TaskError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| TaskError::File { path: path.to_path_buf(), message: e.to_string() })?;
        let mut spec: TaskSpec = serde_json::from_str(&text)
            .map_err(|e| TaskError::File { path: path.to_path_buf(), message: e.to_string() })?;
        spec.path = path.to_path_buf();
        if let Some(gt) = &spec.ground_truth_undo {
            let bad = |m: String| TaskError::File { path: path.to_path_buf(), message: m };
            if gt.rows != spec.source_obs_dim || gt.cols != spec.obs_dim {
                return Err(bad(format!(
                    "field `ground_truth_undo` is {}x{}, expected {}x{} (source_obs_dim x obs_dim)",
                    gt.rows, gt.cols, spec.source_obs_dim, spec.obs_dim
                )));
            }
            if gt.bias.len() != gt.rows {
                return Err(bad(format!("field `ground_truth_undo.bias` has {} entries, expected {}", gt.bias.len(), gt.rows)));
            }
            if let Some(&(i, j, _)) = gt.entries.iter().find(|(i, j, _)| *i >= gt.rows || *j >= gt.cols) {
                return Err(bad(format!("field `ground_truth_undo.entries` has index ({i}, {j}) outside {}x{}", gt.rows, gt.cols)));
            }
        }
        Ok(spec)
    }

    /// Loads the task `name` from `dir`.
    pub fn load(dir: &Path, name: &str) -> Result<Self, TaskError> {
        let valid = !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        let path = dir.join(format!("{name}.json"));
        if !valid || !path.is_file() {
            let known = Self::list(dir)?.into_iter().map(|t| t.name).collect::<Vec<_>>().join(", ");
            return Err(TaskError::Unknown { name: name.to_string(), known });
        }
        Self::from_file(&path)
    }

    /// All tasks in `dir`, sorted by family then name.
    pub fn list(dir: &Path) -> Result<Vec<Self>, TaskError> {
        let rd = std::fs::read_dir(dir).map_err(|e| TaskError::Dir { path: dir.to_path_buf(), source: e })?;
        let mut out = Vec::new();
        for entry in rd.flatten() {
            let p = entry.path();
            if p.extension().is_some_and(|e| e == "json") {
                out.push(Self::from_file(&p)?);
            }
        }
        let rank = |f: &str| match f { "source" => 0, "rotated" => 1, "fusion" => 2, "polar" => 3, "pixel" => 4, _ => 5 };
        out.sort_by(|a, b| (rank(&a.family), &a.name).cmp(&(rank(&b.family), &b.name)));
        Ok(out)
    }
}
