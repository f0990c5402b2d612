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

/// Ground truth of a non-linear target (`ground_truth` in its task file), typed by `kind`.
/// Like [`GroundTruth`], for verification only.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum NonlinearTruth {
    /// Cartesian pairs `(i, j)` of the source observation seen as raw polar coordinates:
    /// φ_T\[i\] = r = hypot(x, y), φ_T\[j\] = θ = atan2(y, x).
    Polar {
        /// The `(i, j)` index pairs.
        pairs: Vec<(usize, usize)>,
        /// The undo formula, in words.
        undo: String,
    },
    /// Rendered pixels: there is no closed-form undo of a frame difference.
    Pixel {
        /// How the true source observation is obtained instead, in words.
        undo: String,
    },
}

impl NonlinearTruth {
    /// φ_S of one target observation where the undo has a closed form (polar), else `None`
    /// (pixel, or an observation too short for the pairs).
    pub fn true_undo(&self, obs_t: &[f64]) -> Option<Vec<f64>> {
        match self {
            Self::Polar { pairs, .. } => {
                if pairs.iter().any(|&(i, j)| i.max(j) >= obs_t.len()) {
                    return None;
                }
                let mut x = obs_t.to_vec();
                for &(i, j) in pairs {
                    let (r, theta) = (obs_t[i], obs_t[j]);
                    x[i] = r * theta.cos();
                    x[j] = r * theta.sin();
                }
                Some(x)
            }
            Self::Pixel { .. } => None,
        }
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
    /// Ground truth of a non-linear target (polar, pixel), for verification only.
    #[serde(default)]
    pub ground_truth: Option<NonlinearTruth>,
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
        if let Some(NonlinearTruth::Polar { pairs, .. }) = &spec.ground_truth {
            let bad = |m: String| TaskError::File { path: path.to_path_buf(), message: m };
            if spec.obs_dim != spec.source_obs_dim {
                return Err(bad(format!("a polar task needs obs_dim == source_obs_dim, got {} and {}", spec.obs_dim, spec.source_obs_dim)));
            }
            if let Some(&(i, j)) = pairs.iter().find(|(i, j)| *i >= spec.obs_dim || *j >= spec.obs_dim || i == j) {
                return Err(bad(format!("field `ground_truth.pairs` has pair ({i}, {j}), expected two distinct indices < {}", spec.obs_dim)));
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

#[cfg(test)]
mod tests {
    use super::*;

    fn tasks_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/tasks")
    }

    #[test]
    fn nonlinear_task_files_load_with_typed_truth() {
        let names: Vec<_> = TaskSpec::list(&tasks_dir()).unwrap().into_iter().map(|t| t.name).collect();
        for n in ["polar-halfcheetah", "polar-ant", "pixelcartpole", "rotated-swimmer"] {
            assert!(names.iter().any(|m| m == n), "{n} not listed");
        }
        let polar = TaskSpec::load(&tasks_dir(), "polar-halfcheetah").unwrap();
        assert!(polar.ground_truth_undo.is_none());
        let truth = polar.ground_truth.expect("polar truth");
        assert!(matches!(&truth, NonlinearTruth::Polar { pairs, .. } if pairs == &vec![(11, 12)]));
        // (x, y) = (3, -4) is observed as (5, atan2(-4, 3)); the undo gives it back
        let mut obs_t = vec![0.5; 17];
        obs_t[11] = 5.0;
        obs_t[12] = (-4.0f64).atan2(3.0);
        let x = truth.true_undo(&obs_t).unwrap();
        assert!((x[11] - 3.0).abs() < 1e-12 && (x[12] + 4.0).abs() < 1e-12 && x[0] == 0.5);
        let ant = TaskSpec::load(&tasks_dir(), "polar-ant").unwrap();
        assert!(matches!(ant.ground_truth, Some(NonlinearTruth::Polar { ref pairs, .. }) if pairs == &vec![(16, 17)]));
        let pixel = TaskSpec::load(&tasks_dir(), "pixelcartpole").unwrap();
        assert_eq!((pixel.obs_dim, pixel.source_obs_dim, pixel.family.as_str()), (2400, 2, "pixel"));
        assert!(pixel.ground_truth.unwrap().true_undo(&[0.0; 2400]).is_none());
        assert!(truth.true_undo(&[1.0; 12]).is_none(), "too short for pair (11, 12)");
        let rotated = TaskSpec::load(&tasks_dir(), "rotated-swimmer").unwrap();
        assert!(rotated.ground_truth_undo.is_some() && rotated.ground_truth.is_none());
    }

    #[test]
    fn bad_nonlinear_truth_is_refused_naming_the_field() {
        let dir = std::env::temp_dir().join(format!("lumos-task-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let text = std::fs::read_to_string(tasks_dir().join("polar-halfcheetah.json")).unwrap();
        let cases = [
            (text.replace("\"pairs\": [[11, 12]]", "\"pairs\": [[11, 17]]"), "ground_truth.pairs"),
            (text.replace("\"kind\": \"polar\"", "\"kind\": \"spiral\""), "unknown variant `spiral`"),
        ];
        for (bad, words) in cases {
            std::fs::write(dir.join("polar-halfcheetah.json"), bad).unwrap();
            let err = TaskSpec::load(&dir, "polar-halfcheetah").unwrap_err().to_string();
            assert!(err.contains(words) && !err.contains('\n'), "{err}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
