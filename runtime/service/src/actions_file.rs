//! Action-plan files: the open-loop sequences a calibration used, saved with
//! `--save-actions PATH` and spent again with `--actions-from PATH`.
//!
//! A design search (`--actions design`) costs minutes of source simulation and depends on
//! the seed only, not on the target budget, so a sweep over budgets (or over targets of the
//! same source) searches once and reuses the file. A LUMOS checkpoint keeps the sequences of
//! a plan that cannot be regenerated from its seed in `<checkpoint>.actions.json.gz`, so a
//! resumed run neither searches again nor reruns the source policy.
//!
//! [`ActionsFile`] is the file (JSON, gzip when the name ends in `.gz`); [`ActionsFile::load`]
//! checks its shape and values, and [`ActionsFile::sequences_for`] checks that it fits a run
//! (source task, action dimension and bounds, horizon, number of sequences).

use std::path::{Path, PathBuf};

use lumos_stats::json_file::{self, JsonFileError};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// The `format` field of every action-plan file.
pub const FORMAT: &str = "lumos-actions";
/// The file version this build writes and reads.
pub const VERSION: u32 = 1;

/// An action-plan file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionsFile {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`].
    pub version: u32,
    /// The source task the sequences were made in (a design is searched there); any target
    /// calibrated against this source may use them.
    pub source: String,
    /// The target task of the run that saved them (provenance only).
    pub task: String,
    /// Action components per step.
    pub act_dim: usize,
    /// Steps per sequence.
    pub horizon: usize,
    /// The source's action bounds when saved.
    pub act_low: Vec<f32>,
    /// Upper action bounds.
    pub act_high: Vec<f32>,
    /// How the sequences were made (`random`, `extreme`, `mixed`, `source`, `design`, or
    /// `file` for a copy of another file).
    pub plan: String,
    /// The seed of the run that made them.
    pub seed: u64,
    /// [`fingerprint`] of `sequences`, checked on load.
    pub fingerprint: String,
    /// The design search's report when `plan` is `design` (null otherwise).
    #[serde(default)]
    pub design: Value,
    /// The sequences, each `horizon × act_dim` actions, step-major.
    pub sequences: Vec<Vec<f32>>,
}

/// Errors of reading, writing and matching an action-plan file.
#[derive(Debug, thiserror::Error)]
pub enum ActionsFileError {
    /// The file could not be read, written, decompressed or parsed as JSON.
    #[error("action plan {0}")]
    File(#[from] JsonFileError),
    /// The file is JSON but not a valid action plan (a field missing, unknown, of the wrong
    /// type, or inconsistent with the others).
    #[error("action plan {}: {problem}", .path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the field.
        problem: String,
    },
    /// The file is valid but made for another run shape.
    #[error("action plan {}: `{field}` is {file}, this run has {run}", .path.display())]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// The field that differs.
        field: &'static str,
        /// The file's value.
        file: String,
        /// The run's value.
        run: String,
    },
}

/// A cheap fingerprint of action sequences (FNV-style over the f32 bits), so a file or a
/// resume can tell that it holds the very sequences a run was sampled with.
pub fn fingerprint(seqs: &[Vec<f32>]) -> String {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    for s in seqs {
        for x in s {
            h = (h ^ u64::from(x.to_bits())).wrapping_mul(0x0000_0100_0000_01B3);
        }
        h = h.rotate_left(7) ^ s.len() as u64;
    }
    format!("{h:016x}")
}

/// Where a LUMOS checkpoint keeps the sequences of a plan that is not seeded.
pub fn checkpoint_sidecar(checkpoint: &Path) -> PathBuf {
    let mut name = checkpoint.as_os_str().to_os_string();
    name.push(".actions.json.gz");
    PathBuf::from(name)
}

/// How a run's sequences came from a file (part of the calibration report as
/// `actions_file`).
#[derive(Debug, Clone, Serialize)]
pub struct ActionsFileInfo {
    /// The file.
    pub path: String,
    /// How its sequences were made.
    pub plan: String,
    /// The seed of the run that made them.
    pub seed: u64,
    /// Its target task (provenance).
    pub task: String,
    /// The sequences' fingerprint.
    pub fingerprint: String,
    /// The design report it carries (null unless `plan` is `design`); its source
    /// rollouts were spent by the run that made the file, not by this one.
    pub design: Value,
}

impl ActionsFile {
    /// A file for `sequences` of the given shape and provenance.
    #[allow(clippy::too_many_arguments)]
    pub fn new(source: &str, task: &str, horizon: usize, act_low: &[f32], act_high: &[f32], plan: &str, seed: u64, design: Value, sequences: Vec<Vec<f32>>) -> ActionsFile {
        ActionsFile {
            format: FORMAT.into(),
            version: VERSION,
            source: source.into(),
            task: task.into(),
            act_dim: act_low.len(),
            horizon,
            act_low: act_low.to_vec(),
            act_high: act_high.to_vec(),
            plan: plan.into(),
            seed,
            fingerprint: fingerprint(&sequences),
            design,
            sequences,
        }
    }

    /// Checks the file's own consistency (`path` names it in errors).
    pub fn check(&self, path: &Path) -> Result<(), ActionsFileError> {
        let invalid = |problem: String| ActionsFileError::Invalid { path: path.to_path_buf(), problem };
        if self.format != FORMAT {
            return Err(invalid(format!("field `format` is \"{}\", expected \"{FORMAT}\"", self.format)));
        }
        if self.version != VERSION {
            return Err(invalid(format!("field `version` is {}, this build reads {VERSION}", self.version)));
        }
        if self.act_dim == 0 || self.horizon == 0 {
            return Err(invalid(format!("fields `act_dim` and `horizon` must be at least 1, got {} and {}", self.act_dim, self.horizon)));
        }
        if self.act_low.len() != self.act_dim || self.act_high.len() != self.act_dim {
            return Err(invalid(format!("fields `act_low`/`act_high` have {}/{} entries, `act_dim` is {}", self.act_low.len(), self.act_high.len(), self.act_dim)));
        }
        if self.sequences.is_empty() {
            return Err(invalid("field `sequences` is empty".into()));
        }
        let len = self.horizon * self.act_dim;
        for (j, s) in self.sequences.iter().enumerate() {
            if s.len() != len {
                return Err(invalid(format!("field `sequences[{j}]` has {} actions, expected horizon × act_dim = {len}", s.len())));
            }
            if let Some(i) = s.iter().position(|x| !x.is_finite()) {
                return Err(invalid(format!("field `sequences[{j}]` is not finite at step {} component {}", i / self.act_dim, i % self.act_dim)));
            }
        }
        let fp = fingerprint(&self.sequences);
        if fp != self.fingerprint {
            return Err(invalid(format!("field `fingerprint` is {}, the sequences hash to {fp} (edited or corrupt)", self.fingerprint)));
        }
        Ok(())
    }

    /// Reads and checks a file.
    pub fn load(path: &Path) -> Result<ActionsFile, ActionsFileError> {
        let value = json_file::read(path)?;
        let file: ActionsFile = serde_json::from_value(value).map_err(|e| ActionsFileError::Invalid { path: path.to_path_buf(), problem: e.to_string() })?;
        file.check(path)?;
        Ok(file)
    }

    /// Writes the file atomically (gzip when `path` ends in `.gz`).
    pub fn save(&self, path: &Path) -> Result<(), ActionsFileError> {
        json_file::write_atomic(path, self)?;
        Ok(())
    }

    /// The sequences, checked against a run's source task, horizon, number of sequences
    /// and action bounds (every action must lie within the run's bounds).
    #[allow(clippy::too_many_arguments)]
    pub fn sequences_for(&self, path: &Path, source: &str, horizon: usize, count: usize, low: &[f32], high: &[f32]) -> Result<Vec<Vec<f32>>, ActionsFileError> {
        let mismatch = |field, file: String, run: String| ActionsFileError::Mismatch { path: path.to_path_buf(), field, file, run };
        if self.source != source {
            return Err(mismatch("source", format!("\"{}\"", self.source), format!("\"{source}\"")));
        }
        if self.act_dim != low.len() {
            return Err(mismatch("act_dim", self.act_dim.to_string(), low.len().to_string()));
        }
        if self.horizon != horizon {
            return Err(mismatch("horizon", self.horizon.to_string(), format!("{horizon} (--horizon)")));
        }
        if self.sequences.len() != count {
            // A design picks its sequences together: its first k are not a design of k.
            return Err(mismatch("sequences", format!("{} sequences", self.sequences.len()), format!("--sequences {count}")));
        }
        for (j, s) in self.sequences.iter().enumerate() {
            for (i, x) in s.iter().enumerate() {
                let c = i % self.act_dim;
                if *x < low[c] || *x > high[c] {
                    return Err(ActionsFileError::Invalid {
                        path: path.to_path_buf(),
                        problem: format!("field `sequences[{j}]` step {} component {c} is {x}, outside this run's action bounds [{}, {}]", i / self.act_dim, low[c], high[c]),
                    });
                }
            }
        }
        Ok(self.sequences.clone())
    }

    /// The report's description of this file at `path`.
    pub fn info(&self, path: &Path) -> ActionsFileInfo {
        ActionsFileInfo {
            path: path.display().to_string(),
            plan: self.plan.clone(),
            seed: self.seed,
            task: self.task.clone(),
            fingerprint: self.fingerprint.clone(),
            design: self.design.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> ActionsFile {
        let seqs = vec![vec![0.25, -1.0, 0.999_999_9, 1.0e-7], vec![-0.3, 0.7, 1.0, -0.123_456_79]];
        ActionsFile::new("halfcheetah", "rotated-halfcheetah", 2, &[-1.0, -1.0], &[1.0, 1.0], "design", 3, serde_json::json!({"criterion": "snr"}), seqs)
    }

    fn dir() -> PathBuf {
        let d = std::env::temp_dir().join(format!("lumos-actions-file-{}-{:?}", std::process::id(), std::thread::current().id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_saved_plan_loads_bit_for_bit_plain_and_gzip() {
        let f = sample();
        for name in ["plan.json", "plan.json.gz"] {
            let p = dir().join(name);
            f.save(&p).unwrap();
            let g = ActionsFile::load(&p).unwrap();
            assert_eq!(g, f);
            let bits = |a: &ActionsFile| a.sequences.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&g), bits(&f), "{name}");
            let s = g.sequences_for(&p, "halfcheetah", 2, 2, &[-1.0, -1.0], &[1.0, 1.0]).unwrap();
            assert_eq!(s, f.sequences);
        }
    }

    #[test]
    fn a_plan_of_another_shape_is_a_one_line_error_naming_the_field() {
        let f = sample();
        let p = dir().join("shape.json");
        f.save(&p).unwrap();
        let cases: [(&str, usize, usize, &[f32], &str); 5] = [
            ("ant", 2, 2, &[-1.0, -1.0], "`source` is \"halfcheetah\", this run has \"ant\""),
            ("halfcheetah", 3, 2, &[-1.0, -1.0], "`horizon` is 2, this run has 3 (--horizon)"),
            ("halfcheetah", 2, 5, &[-1.0, -1.0], "`sequences` is 2 sequences, this run has --sequences 5"),
            ("halfcheetah", 2, 2, &[-1.0, -1.0, -1.0], "`act_dim` is 2, this run has 3"),
            ("halfcheetah", 2, 2, &[-1.0, -0.5], "outside this run's action bounds [-0.5, 1]"),
        ];
        for (source, h, n, low, want) in cases {
            let high = vec![1.0; low.len()];
            let e = f.sequences_for(&p, source, h, n, low, &high).unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("shape.json") && !e.contains('\n'), "{e}");
        }
    }

    #[test]
    fn an_edited_truncated_or_foreign_file_is_refused() {
        let d = dir();
        let f = sample();
        let p = d.join("edited.json");
        let mut v = serde_json::to_value(&f).unwrap();
        v["sequences"][1][0] = serde_json::json!(0.5);
        std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
        let e = ActionsFile::load(&p).unwrap_err().to_string();
        assert!(e.contains("`fingerprint`") && e.contains("edited or corrupt"), "{e}");

        v = serde_json::to_value(&f).unwrap();
        v["sequences"][0] = serde_json::json!([0.1, 0.2, 0.3]);
        std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
        let e = ActionsFile::load(&p).unwrap_err().to_string();
        assert!(e.contains("`sequences[0]` has 3 actions, expected horizon × act_dim = 4"), "{e}");

        v = serde_json::to_value(&f).unwrap();
        v["extra"] = serde_json::json!(1);
        std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
        let e = ActionsFile::load(&p).unwrap_err().to_string();
        assert!(e.contains("unknown field `extra`"), "{e}");

        let g = d.join("plan.json.gz");
        f.save(&g).unwrap();
        let bytes = std::fs::read(&g).unwrap();
        std::fs::write(&g, &bytes[..bytes.len() / 2]).unwrap();
        let e = ActionsFile::load(&g).unwrap_err().to_string();
        assert!(e.starts_with("action plan ") && e.contains("gzip data does not decompress"), "{e}");

        let e = ActionsFile::load(&d.join("missing.json")).unwrap_err().to_string();
        assert!(e.contains("missing.json: cannot read"), "{e}");

        std::fs::write(&p, b"{\"format\": \"lumos-undo-map\"}").unwrap();
        let e = ActionsFile::load(&p).unwrap_err().to_string();
        assert!(e.contains("missing field"), "{e}");
    }

    #[test]
    fn the_checkpoint_sidecar_sits_beside_the_checkpoint() {
        assert_eq!(checkpoint_sidecar(Path::new("/tmp/x/s0.ck")), PathBuf::from("/tmp/x/s0.ck.actions.json.gz"));
    }
}
