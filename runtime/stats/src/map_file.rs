//! The undo-map file: a fitted map plus what is needed to judge and reuse it.
//!
//! JSON, one object, `format = "lumos-undo-map"`, `version = 1`, and `kind` either
//! `"linear"` ([`UndoMap`], LUMOS-LIN: `phi_S = A phi_T (+ b)`) or `"mlp"` ([`MlpUndoMap`],
//! LUMOS: an MLP `U_theta`, layers as plain JSON arrays; its docs give the exact layout and
//! evaluation). [`AnyUndoMap::load`] reads either kind; both implement [`Undo`], the one
//! trait a consumer (`lumos deploy`) needs: dimensions, identity and a native f64 `lift`.
//! [`UndoMap::save`] writes atomically (temporary file in the same directory, fsync,
//! rename), so a reader never sees a half-written map. [`UndoMap::load`] checks every
//! field and names the file and the field in its errors. A map saved to a path ending in
//! `.gz` is gzip-compressed JSON (an MLP ensemble's masked weights are mostly zeros, so
//! PolarAnt's 6.6 MB map becomes 1.3 MB); loading detects gzip by its magic bytes, not the
//! name.

use std::io;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::fit::{FitDiagnostics, LinFit};
use crate::json_file::JsonFileError;

/// Value of the `format` field.
pub const FORMAT: &str = "lumos-undo-map";
/// The only `version` this build reads and writes.
pub const VERSION: u32 = 1;
/// Value of the `kind` field for a linear (or affine) map.
pub const KIND_LINEAR: &str = "linear";

/// A stored undo map `phi_S = A phi_T (+ b)` for one target task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UndoMap {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`].
    pub version: u32,
    /// Always [`KIND_LINEAR`].
    pub kind: String,
    /// Target task the map was fitted on.
    pub task: String,
    /// Source task whose policy the lifted observations feed.
    pub source: String,
    /// Target feature dimension (columns of `a`).
    pub d_t: usize,
    /// Source feature dimension (rows of `a`).
    pub d_s: usize,
    /// Whether `b` is present.
    pub affine: bool,
    /// `d_s` rows of `d_t` entries.
    pub a: Vec<Vec<f64>>,
    /// Per-step bias, `d_s` entries; present exactly when `affine`.
    pub b: Option<Vec<f64>>,
    /// Diagnostics of the fit that produced the map.
    pub diagnostics: FitDiagnostics,
    /// Accepted target observations the fit used.
    pub target_samples: u64,
    /// Creation time, RFC 3339 UTC.
    pub created: String,
    /// Free-form provenance (run configuration, seeds, ...).
    #[serde(default)]
    pub metadata: Value,
}

/// Errors of reading, writing, validating and checking undo-map files.
#[derive(Debug, thiserror::Error)]
pub enum MapFileError {
    /// The file could not be read.
    #[error("undo map {}: cannot read: {source}", .path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: io::Error,
    },
    /// The file (or its temporary sibling) could not be written or renamed.
    #[error("undo map {}: cannot write: {source}", .path.display())]
    Write {
        /// The destination file.
        path: PathBuf,
        /// The I/O error.
        source: io::Error,
    },
    /// The file starts as gzip but does not decompress (truncated or corrupt).
    #[error("undo map {}: gzip data does not decompress: {source}", .path.display())]
    Gzip {
        /// The file.
        path: PathBuf,
        /// The decoder's error.
        source: io::Error,
    },
    /// The file is not a JSON object (syntax error, truncation, wrong top-level type).
    #[error("undo map {}: invalid JSON: {source}", .path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's error, with line and column.
        source: serde_json::Error,
    },
    /// A field is missing, unknown, of the wrong type, or inconsistent with the others.
    #[error("undo map {}: field `{field}` {problem}", location(.path))]
    Invalid {
        /// The file, or `None` for a map validated in memory.
        path: Option<PathBuf>,
        /// The field (dotted for nested ones).
        field: String,
        /// What is wrong with it.
        problem: String,
    },
    /// A valid map that was fitted for something else.
    #[error("undo map for task `{map_task}`: field `{field}` is {got}, expected {expected}")]
    Incompatible {
        /// The map's own `task`.
        map_task: String,
        /// The field that disagrees (`task`, `d_t`, `d_s`).
        field: &'static str,
        /// What the caller needs.
        expected: String,
        /// What the map holds.
        got: String,
    },
}

fn location(path: &Option<PathBuf>) -> String {
    match path {
        Some(p) => p.display().to_string(),
        None => "(in memory)".to_string(),
    }
}

const FIELDS: &[&str] = &[
    "format",
    "version",
    "kind",
    "task",
    "source",
    "d_t",
    "d_s",
    "affine",
    "a",
    "b",
    "diagnostics",
    "target_samples",
    "created",
    "metadata",
];

struct Problem {
    field: String,
    problem: String,
}

fn problem(field: impl Into<String>, problem: impl Into<String>) -> Problem {
    Problem {
        field: field.into(),
        problem: problem.into(),
    }
}

/// serde_json's errors from `from_slice::<UndoMap>` do not say which field failed, so
/// `load` decodes the object field by field instead.
fn take<T: DeserializeOwned>(
    obj: &mut Map<String, Value>,
    field: &'static str,
) -> Result<T, Problem> {
    let value = obj
        .remove(field)
        .ok_or_else(|| problem(field, "is missing"))?;
    serde_json::from_value(value).map_err(|e| problem(field, format!("is invalid: {e}")))
}

fn decode(value: Value) -> Result<UndoMap, Problem> {
    let Value::Object(mut obj) = value else {
        return Err(problem("(top level)", "is not a JSON object"));
    };
    if let Some(unknown) = obj.keys().find(|k| !FIELDS.contains(&k.as_str())) {
        return Err(problem(
            unknown.clone(),
            format!("is not a known field (known: {})", FIELDS.join(", ")),
        ));
    }
    let b: Option<Vec<f64>> = match obj.remove("b") {
        None | Some(Value::Null) => None,
        Some(v) => {
            Some(serde_json::from_value(v).map_err(|e| problem("b", format!("is invalid: {e}")))?)
        }
    };
    Ok(UndoMap {
        format: take(&mut obj, "format")?,
        version: take(&mut obj, "version")?,
        kind: take(&mut obj, "kind")?,
        task: take(&mut obj, "task")?,
        source: take(&mut obj, "source")?,
        d_t: take(&mut obj, "d_t")?,
        d_s: take(&mut obj, "d_s")?,
        affine: take(&mut obj, "affine")?,
        a: take(&mut obj, "a")?,
        b,
        diagnostics: take(&mut obj, "diagnostics")?,
        target_samples: take(&mut obj, "target_samples")?,
        created: take(&mut obj, "created")?,
        metadata: obj.remove("metadata").unwrap_or(Value::Null),
    })
}

fn first_non_finite(v: &[f64]) -> Option<usize> {
    v.iter().position(|x| !x.is_finite())
}

impl UndoMap {
    /// A map from a fit, stamped with the current time.
    pub fn from_fit(
        task: impl Into<String>,
        source: impl Into<String>,
        fit: &LinFit,
        target_samples: u64,
        metadata: Value,
    ) -> Self {
        let d_t = fit.d_t;
        Self {
            format: FORMAT.to_string(),
            version: VERSION,
            kind: KIND_LINEAR.to_string(),
            task: task.into(),
            source: source.into(),
            d_t,
            d_s: fit.d_s,
            affine: fit.b.is_some(),
            a: fit.a.chunks(d_t.max(1)).map(<[f64]>::to_vec).collect(),
            b: fit.b.clone(),
            diagnostics: fit.diagnostics.clone(),
            target_samples,
            created: now_rfc3339(),
            metadata,
        }
    }

    /// `a` flattened row-major (`d_s x d_t`), the layout of [`crate::fit::lift`].
    pub fn a_row_major(&self) -> Vec<f64> {
        self.a.concat()
    }

    fn check(&self) -> Result<(), Problem> {
        if self.format != FORMAT {
            return Err(problem(
                "format",
                format!("is `{}`, expected `{FORMAT}`", self.format),
            ));
        }
        if self.version != VERSION {
            return Err(problem(
                "version",
                format!("is {}, expected {VERSION}", self.version),
            ));
        }
        if self.kind != KIND_LINEAR {
            return Err(problem(
                "kind",
                format!("is `{}`, expected `{KIND_LINEAR}`", self.kind),
            ));
        }
        if self.d_t == 0 {
            return Err(problem("d_t", "is 0, expected a positive dimension"));
        }
        if self.d_s == 0 {
            return Err(problem("d_s", "is 0, expected a positive dimension"));
        }
        if self.a.len() != self.d_s {
            return Err(problem(
                "a",
                format!("has {} rows, expected d_s = {}", self.a.len(), self.d_s),
            ));
        }
        for (i, row) in self.a.iter().enumerate() {
            if row.len() != self.d_t {
                return Err(problem(
                    "a",
                    format!(
                        "row {i} has {} entries, expected d_t = {}",
                        row.len(),
                        self.d_t
                    ),
                ));
            }
            if let Some(j) = first_non_finite(row) {
                return Err(problem("a", format!("row {i} entry {j} is not finite")));
            }
        }
        match (&self.b, self.affine) {
            (None, true) => {
                return Err(problem(
                    "b",
                    format!(
                        "is missing, expected d_s = {} entries since `affine` is true",
                        self.d_s
                    ),
                ))
            }
            (Some(_), false) => return Err(problem("b", "is present but `affine` is false")),
            (Some(b), true) if b.len() != self.d_s => {
                return Err(problem(
                    "b",
                    format!("has {} entries, expected d_s = {}", b.len(), self.d_s),
                ))
            }
            (Some(b), true) => {
                if let Some(j) = first_non_finite(b) {
                    return Err(problem("b", format!("entry {j} is not finite")));
                }
            }
            (None, false) => {}
        }
        // A target-on-source fit (it has a forward_rank) solved for d_s (+1) unknowns.
        let (p, what) = match self.diagnostics.forward_rank {
            None => (self.d_t + usize::from(self.affine), "d_t + affine"),
            Some(_) => (self.d_s + usize::from(self.affine), "d_s + affine (a target-on-source fit)"),
        };
        if self.diagnostics.unknowns_per_row != p {
            return Err(problem(
                "diagnostics.unknowns_per_row",
                format!(
                    "is {}, expected {what} = {p}",
                    self.diagnostics.unknowns_per_row
                ),
            ));
        }
        if let Some(r) = self.diagnostics.forward_rank {
            if r > self.d_s {
                return Err(problem(
                    "diagnostics.forward_rank",
                    format!("is {r}, more than d_s = {}", self.d_s),
                ));
            }
        }
        Ok(())
    }

    fn check_at(&self, path: Option<&Path>) -> Result<(), MapFileError> {
        self.check()
            .map_err(|Problem { field, problem }| MapFileError::Invalid {
                path: path.map(Path::to_path_buf),
                field,
                problem,
            })
    }

    /// Checks the invariants [`load`](Self::load) enforces (format, version, kind, shapes
    /// of `a` and `b`, finiteness).
    pub fn validate(&self) -> Result<(), MapFileError> {
        self.check_at(None)
    }

    /// Reads and validates a map file (gzip-compressed or not, see the module docs).
    pub fn load(path: impl AsRef<Path>) -> Result<UndoMap, MapFileError> {
        let path = path.as_ref();
        UndoMap::from_value(read_json(path)?, path)
    }

    fn from_value(value: Value, path: &Path) -> Result<UndoMap, MapFileError> {
        let map = decode(value).map_err(|Problem { field, problem }| MapFileError::Invalid {
            path: Some(path.to_path_buf()),
            field,
            problem,
        })?;
        map.check_at(Some(path))?;
        Ok(map)
    }

    /// Validates, then writes the map to `path` atomically: a temporary file in the same
    /// directory is written, fsynced and renamed over `path`, so readers see the old map
    /// or the new one, never a mixture. On failure the temporary file is removed. A path
    /// ending in `.gz` gets the JSON gzip-compressed.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), MapFileError> {
        let path = path.as_ref();
        self.check_at(Some(path))?;
        write_atomic(path, self)
    }

    /// Checks that the map was fitted for target `task` with these dimensions.
    pub fn check_compatible(&self, task: &str, d_t: usize, d_s: usize) -> Result<(), MapFileError> {
        let incompatible = |field, expected: String, got: String| MapFileError::Incompatible {
            map_task: self.task.clone(),
            field,
            expected,
            got,
        };
        if self.task != task {
            return Err(incompatible(
                "task",
                format!("`{task}`"),
                format!("`{}`", self.task),
            ));
        }
        if self.d_t != d_t {
            return Err(incompatible("d_t", d_t.to_string(), self.d_t.to_string()));
        }
        if self.d_s != d_s {
            return Err(incompatible("d_s", d_s.to_string(), self.d_s.to_string()));
        }
        Ok(())
    }
}

/// Current UTC time as `YYYY-MM-DDTHH:MM:SSZ`, without a date-time dependency.
fn now_rfc3339() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    format_rfc3339(secs)
}

pub(crate) fn format_rfc3339(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Howard Hinnant's days-to-civil conversion.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

// ---------------------------------------------------------------------------------------
// Non-linear maps (`kind = "mlp"`) and the one trait both kinds are used through.
// ---------------------------------------------------------------------------------------

/// Value of the `kind` field for a multilayer-perceptron map (LUMOS, Algorithm 2).
pub const KIND_MLP: &str = "mlp";

/// Elementwise affine normalisation of an MLP map's input or output.
///
/// As input normalisation it maps `x' = (x - mean) / std`; as output normalisation it
/// maps the network's raw output `z` to `y = mean + std * z`. Both vectors have the
/// dimension of the side they normalise, and every `std` entry is finite and `> 0`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalisation {
    /// Per-component offset.
    pub mean: Vec<f64>,
    /// Per-component scale, `> 0`.
    pub std: Vec<f64>,
}

/// One fully connected layer `z = W x + b` of an [`MlpUndoMap`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpLayer {
    /// `out` rows of `in` entries (PyTorch's `nn.Linear.weight` layout).
    pub w: Vec<Vec<f64>>,
    /// `out` entries.
    pub b: Vec<f64>,
}

/// A linear skip connection of an [`MlpUndoMap`] (the residual architecture): `z += W h_0`,
/// from the normalised input `h_0` straight to the network's raw output `z`, so the map is
/// an affine part plus a non-linear correction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpSkip {
    /// `d_s` rows of `d_t` entries.
    pub w: Vec<Vec<f64>>,
}

/// How an [`MlpUndoMap`] is evaluated outside the box its training data filled.
///
/// The network is evaluated at `c(x) = clamp(x, lo, hi)` (per component), and the part of
/// `x` outside the box is carried linearly: `y = U(c(x)) + slope (x - c(x))`. Inside the
/// box this is the plain network. Why: training data says nothing about `U` outside the
/// box, and a ReLU network's own extrapolation there follows whatever slopes its last
/// linear regions happen to have; `slope` is instead the network's mean Jacobian over
/// the training data, its global linear trend.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpExtrapolation {
    /// Per target component, the lower edge of the box (raw units).
    pub lo: Vec<f64>,
    /// Per target component, the upper edge, `>= lo`.
    pub hi: Vec<f64>,
    /// `d_s` rows of `d_t` entries: `dy/dx` beyond the box (raw units).
    pub slope: Vec<Vec<f64>>,
}

/// How the training that produced an [`MlpUndoMap`] went.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpTraining {
    /// Epochs (passes over the ready sequences) trained.
    pub epochs: f64,
    /// Gradient steps taken.
    pub steps: u64,
    /// Action sequences whose equations the loss covered at the end.
    pub sequences: usize,
    /// The eq. 9 objective (mean over sequences of `sum_h ||psi^S_h - undone_h||^2`) at
    /// the returned weights, over all sequences.
    #[serde(with = "crate::fit::extended_f64")]
    pub final_loss: f64,
    /// Adam learning rate.
    pub lr: f64,
    /// Adam (L2) weight decay.
    pub weight_decay: f64,
}

/// A stored non-linear undo map `phi_S = U_theta(phi_T)`: an MLP with `layers.len() - 1`
/// hidden layers.
///
/// JSON, one object: `format = "lumos-undo-map"`, `version = 1`, `kind = "mlp"`, and
///
/// * `d_t`, `d_s`: input and output dimensions;
/// * `activation`: `"relu"` or `"tanh"`, applied after every layer but the last;
/// * `layers`: `[{ "w": [[...], ...], "b": [...] }, ...]`, `w` of layer `l` has one row per
///   output (`out_l` rows of `in_l` entries, `in_0 = d_t`, `in_{l+1} = out_l`,
///   `out_last = d_s`); the values are the f32 weights the network was trained with,
///   written as JSON numbers (exact as f64, so casting back to f32 is lossless);
/// * `input_norm`, `output_norm`: a [`Normalisation`] or `null`;
/// * `skip` (optional, [`MlpSkip`]): `{ "w": [[...], ...] }`, `d_s` rows of `d_t`;
/// * `extrapolation` (optional, [`MlpExtrapolation`]): `{ "lo": [...], "hi": [...],
///   "slope": [[...], ...] }`, `lo`/`hi` of `d_t` entries, `slope` `d_s` rows of `d_t`;
/// * `training`, `target_samples`, `created`, `metadata`: provenance.
///
/// Files without `skip` and `extrapolation` (all files before they existed) evaluate as
/// before. Evaluation, for one target observation `x` (what [`Undo::lift_into`] computes
/// in f64):
///
/// ```text
/// c = clamp(x, extrapolation.lo, extrapolation.hi)    (c = x without extrapolation)
/// h_0 = (c - input_norm.mean) / input_norm.std        (h_0 = c without input_norm)
/// h_{l+1} = act(W_l h_l + b_l)   for l < last,   z = W_last h_last + b_last
/// z = z + skip.w h_0                                  (only with skip)
/// y = output_norm.mean + output_norm.std * z          (y = z without output_norm)
/// y = y + extrapolation.slope (x - c)                 (only with extrapolation)
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpUndoMap {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`].
    pub version: u32,
    /// Always [`KIND_MLP`].
    pub kind: String,
    /// Target task the map was trained on.
    pub task: String,
    /// Source task whose policy the lifted observations feed.
    pub source: String,
    /// Target feature dimension (the input).
    pub d_t: usize,
    /// Source feature dimension (the output).
    pub d_s: usize,
    /// Hidden activation, `relu` or `tanh`.
    pub activation: String,
    /// Input normalisation, if any.
    pub input_norm: Option<Normalisation>,
    /// Output normalisation, if any.
    pub output_norm: Option<Normalisation>,
    /// The layers, input first.
    pub layers: Vec<MlpLayer>,
    /// Linear skip connection (residual architecture); absent in plain MLPs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skip: Option<MlpSkip>,
    /// Evaluation outside the training data's box; absent = the network everywhere.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extrapolation: Option<MlpExtrapolation>,
    /// Training summary.
    pub training: MlpTraining,
    /// Accepted target observations the training used.
    pub target_samples: u64,
    /// Creation time, RFC 3339 UTC.
    pub created: String,
    /// Free-form provenance (run configuration, report, ...).
    #[serde(default)]
    pub metadata: Value,
}

/// A hidden activation of an [`MlpUndoMap`].
fn activation_fn(name: &str) -> Option<fn(f64) -> f64> {
    match name {
        "relu" => Some(|x: f64| x.max(0.0)),
        "tanh" => Some(f64::tanh),
        _ => None,
    }
}

impl MlpUndoMap {
    /// A map from trained layers, stamped with the current time.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        task: impl Into<String>,
        source: impl Into<String>,
        activation: impl Into<String>,
        input_norm: Option<Normalisation>,
        output_norm: Option<Normalisation>,
        layers: Vec<MlpLayer>,
        training: MlpTraining,
        target_samples: u64,
        metadata: Value,
    ) -> Self {
        let d_t = layers.first().and_then(|l| l.w.first()).map_or(0, Vec::len);
        let d_s = layers.last().map_or(0, |l| l.w.len());
        Self {
            format: FORMAT.to_string(),
            version: VERSION,
            kind: KIND_MLP.to_string(),
            task: task.into(),
            source: source.into(),
            d_t,
            d_s,
            activation: activation.into(),
            input_norm,
            output_norm,
            layers,
            skip: None,
            extrapolation: None,
            training,
            target_samples,
            created: now_rfc3339(),
            metadata,
        }
    }

    /// The same map with a skip connection (see [`MlpSkip`]).
    pub fn with_skip(mut self, skip: Option<MlpSkip>) -> Self {
        self.skip = skip;
        self
    }

    /// The same map with an extrapolation rule (see [`MlpExtrapolation`]).
    pub fn with_extrapolation(mut self, extrapolation: Option<MlpExtrapolation>) -> Self {
        self.extrapolation = extrapolation;
        self
    }

    /// One map computing the mean of `members`' outputs: an ensemble of networks trained
    /// on the same data (so with the same normalisations and box), merged exactly into one
    /// wider network. The first layers are stacked, deeper hidden layers block-diagonal,
    /// the last layers concatenated and divided by `n`; skips and tail slopes averaged.
    /// Provenance (`training`, `metadata`, ...) is the first member's.
    pub fn ensemble(members: &[MlpUndoMap]) -> Result<MlpUndoMap, MapFileError> {
        let bad = |field: &str, problem: String| MapFileError::Invalid { path: None, field: field.to_string(), problem };
        let first = members.first().ok_or_else(|| bad("(ensemble)", "has no members".into()))?;
        for (i, m) in members.iter().enumerate() {
            m.validate()?;
            if (m.d_t, m.d_s, m.layers.len(), &m.activation) != (first.d_t, first.d_s, first.layers.len(), &first.activation) {
                return Err(bad("(ensemble)", format!("member {i} has another shape or activation than member 0")));
            }
            if m.input_norm != first.input_norm || m.output_norm != first.output_norm {
                return Err(bad("(ensemble)", format!("member {i} has other normalisations than member 0 (trained on other data?)")));
            }
            if m.skip.is_some() != first.skip.is_some() || m.extrapolation.as_ref().map(|e| (&e.lo, &e.hi)) != first.extrapolation.as_ref().map(|e| (&e.lo, &e.hi)) {
                return Err(bad("(ensemble)", format!("member {i} differs from member 0 in its skip or its box")));
            }
        }
        let n = members.len() as f64;
        let last = first.layers.len() - 1;
        let mut layers = Vec::with_capacity(first.layers.len());
        for l in 0..=last {
            let layer = if l == last {
                // Concatenated inputs, averaged outputs.
                let w = (0..first.d_s).map(|i| members.iter().flat_map(|m| m.layers[l].w[i].iter().map(|v| v / n)).collect()).collect();
                let b = (0..first.d_s).map(|i| members.iter().map(|m| m.layers[l].b[i]).sum::<f64>() / n).collect();
                MlpLayer { w, b }
            } else if l == 0 {
                MlpLayer { w: members.iter().flat_map(|m| m.layers[0].w.iter().cloned()).collect(), b: members.iter().flat_map(|m| m.layers[0].b.iter().copied()).collect() }
            } else {
                // Block-diagonal: member k's rows read only member k's previous units.
                let widths: Vec<usize> = members.iter().map(|m| m.layers[l - 1].w.len()).collect();
                let total: usize = widths.iter().sum();
                let mut w = Vec::new();
                let mut offset = 0;
                for (m, width) in members.iter().zip(&widths) {
                    for row in &m.layers[l].w {
                        let mut r = vec![0.0; total];
                        r[offset..offset + width].copy_from_slice(row);
                        w.push(r);
                    }
                    offset += width;
                }
                MlpLayer { w, b: members.iter().flat_map(|m| m.layers[l].b.iter().copied()).collect() }
            };
            layers.push(layer);
        }
        let mean_matrix = |get: &dyn Fn(&MlpUndoMap) -> &Vec<Vec<f64>>| -> Vec<Vec<f64>> {
            (0..first.d_s).map(|i| (0..first.d_t).map(|j| members.iter().map(|m| get(m)[i][j]).sum::<f64>() / n).collect()).collect()
        };
        let skip = first.skip.as_ref().map(|_| MlpSkip { w: mean_matrix(&|m| &m.skip.as_ref().expect("checked above").w) });
        let extrapolation = first.extrapolation.as_ref().map(|e| MlpExtrapolation {
            lo: e.lo.clone(),
            hi: e.hi.clone(),
            slope: mean_matrix(&|m| &m.extrapolation.as_ref().expect("checked above").slope),
        });
        let map = MlpUndoMap { layers, skip, extrapolation, created: now_rfc3339(), ..first.clone() };
        map.validate()?;
        Ok(map)
    }

    /// Hidden layer widths (empty for a single affine layer).
    pub fn hidden(&self) -> Vec<usize> {
        let n = self.layers.len().saturating_sub(1);
        self.layers[..n].iter().map(|l| l.w.len()).collect()
    }

    fn check(&self) -> Result<(), Problem> {
        if self.format != FORMAT {
            return Err(problem("format", format!("is `{}`, expected `{FORMAT}`", self.format)));
        }
        if self.version != VERSION {
            return Err(problem("version", format!("is {}, expected {VERSION}", self.version)));
        }
        if self.kind != KIND_MLP {
            return Err(problem("kind", format!("is `{}`, expected `{KIND_MLP}`", self.kind)));
        }
        if self.d_t == 0 {
            return Err(problem("d_t", "is 0, expected a positive dimension"));
        }
        if self.d_s == 0 {
            return Err(problem("d_s", "is 0, expected a positive dimension"));
        }
        if activation_fn(&self.activation).is_none() {
            return Err(problem(
                "activation",
                format!("is `{}`, expected `relu` or `tanh`", self.activation),
            ));
        }
        if self.layers.is_empty() {
            return Err(problem("layers", "is empty, expected at least one layer"));
        }
        let mut fan_in = self.d_t;
        for (l, layer) in self.layers.iter().enumerate() {
            let rows = layer.w.len();
            if rows == 0 {
                return Err(problem(format!("layers[{l}].w"), "has no rows"));
            }
            for (i, row) in layer.w.iter().enumerate() {
                if row.len() != fan_in {
                    return Err(problem(
                        format!("layers[{l}].w"),
                        format!("row {i} has {} entries, expected {fan_in} (the layer's input size)", row.len()),
                    ));
                }
                if let Some(j) = first_non_finite(row) {
                    return Err(problem(format!("layers[{l}].w"), format!("row {i} entry {j} is not finite")));
                }
            }
            if layer.b.len() != rows {
                return Err(problem(
                    format!("layers[{l}].b"),
                    format!("has {} entries, expected {rows} (rows of w)", layer.b.len()),
                ));
            }
            if let Some(j) = first_non_finite(&layer.b) {
                return Err(problem(format!("layers[{l}].b"), format!("entry {j} is not finite")));
            }
            fan_in = rows;
        }
        if fan_in != self.d_s {
            return Err(problem(
                format!("layers[{}].w", self.layers.len() - 1),
                format!("has {fan_in} rows, expected d_s = {}", self.d_s),
            ));
        }
        for (field, norm, dim) in [
            ("input_norm", &self.input_norm, self.d_t),
            ("output_norm", &self.output_norm, self.d_s),
        ] {
            let Some(n) = norm else { continue };
            for (part, v) in [("mean", &n.mean), ("std", &n.std)] {
                if v.len() != dim {
                    return Err(problem(format!("{field}.{part}"), format!("has {} entries, expected {dim}", v.len())));
                }
                if let Some(j) = first_non_finite(v) {
                    return Err(problem(format!("{field}.{part}"), format!("entry {j} is not finite")));
                }
            }
            if let Some(j) = n.std.iter().position(|s| *s <= 0.0) {
                return Err(problem(format!("{field}.std"), format!("entry {j} is {}, expected > 0", n.std[j])));
            }
        }
        let matrix = |field: &str, m: &[Vec<f64>]| -> Result<(), Problem> {
            if m.len() != self.d_s {
                return Err(problem(field, format!("has {} rows, expected d_s = {}", m.len(), self.d_s)));
            }
            for (i, row) in m.iter().enumerate() {
                if row.len() != self.d_t {
                    return Err(problem(field, format!("row {i} has {} entries, expected d_t = {}", row.len(), self.d_t)));
                }
                if let Some(j) = first_non_finite(row) {
                    return Err(problem(field, format!("row {i} entry {j} is not finite")));
                }
            }
            Ok(())
        };
        if let Some(skip) = &self.skip {
            matrix("skip.w", &skip.w)?;
        }
        if let Some(e) = &self.extrapolation {
            for (part, v) in [("lo", &e.lo), ("hi", &e.hi)] {
                if v.len() != self.d_t {
                    return Err(problem(format!("extrapolation.{part}"), format!("has {} entries, expected d_t = {}", v.len(), self.d_t)));
                }
                if let Some(j) = first_non_finite(v) {
                    return Err(problem(format!("extrapolation.{part}"), format!("entry {j} is not finite")));
                }
            }
            if let Some(j) = (0..self.d_t).find(|&j| e.lo[j] > e.hi[j]) {
                return Err(problem("extrapolation.hi", format!("entry {j} is {}, below lo = {}", e.hi[j], e.lo[j])));
            }
            matrix("extrapolation.slope", &e.slope)?;
        }
        Ok(())
    }

    fn check_at(&self, path: Option<&Path>) -> Result<(), MapFileError> {
        self.check().map_err(|Problem { field, problem }| MapFileError::Invalid {
            path: path.map(Path::to_path_buf),
            field,
            problem,
        })
    }

    /// Checks the invariants [`load`](Self::load) enforces (format, version, kind, layer
    /// shapes chaining `d_t -> ... -> d_s`, finiteness, positive scales).
    pub fn validate(&self) -> Result<(), MapFileError> {
        self.check_at(None)
    }

    /// Reads and validates an MLP map file (see [`AnyUndoMap::load`] for either kind).
    pub fn load(path: impl AsRef<Path>) -> Result<MlpUndoMap, MapFileError> {
        match AnyUndoMap::load(path.as_ref())? {
            AnyUndoMap::Mlp(m) => Ok(m),
            AnyUndoMap::Linear(_) => Err(MapFileError::Invalid {
                path: Some(path.as_ref().to_path_buf()),
                field: "kind".into(),
                problem: format!("is `{KIND_LINEAR}`, expected `{KIND_MLP}`"),
            }),
        }
    }

    /// Validates, then writes the map atomically (as [`UndoMap::save`]).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), MapFileError> {
        let path = path.as_ref();
        self.check_at(Some(path))?;
        write_atomic(path, self)
    }
}

/// The file's JSON value, decompressed first when the file is gzip.
fn read_json(path: &Path) -> Result<Value, MapFileError> {
    crate::json_file::read(path).map_err(MapFileError::from)
}

/// Writes `map` atomically ([`crate::json_file::write_atomic`]).
fn write_atomic(path: &Path, map: &impl Serialize) -> Result<(), MapFileError> {
    crate::json_file::write_atomic(path, map).map_err(MapFileError::from)
}

impl From<JsonFileError> for MapFileError {
    fn from(e: JsonFileError) -> Self {
        match e {
            JsonFileError::Read { path, source } => MapFileError::Read { path, source },
            JsonFileError::Write { path, source } => MapFileError::Write { path, source },
            JsonFileError::Gzip { path, source } => MapFileError::Gzip { path, source },
            JsonFileError::Parse { path, source } => MapFileError::Parse { path, source },
        }
    }
}

/// What every undo map offers a consumer (`lumos deploy`): identity, dimensions, and the
/// lift `phi_T -> phi_S`, whatever its kind.
pub trait Undo {
    /// `linear` or `mlp`.
    fn kind(&self) -> &str;
    /// Target task the map was fitted on.
    fn task(&self) -> &str;
    /// Source task whose policy the lifted observations feed.
    fn source(&self) -> &str;
    /// Input (target) dimension.
    fn d_t(&self) -> usize;
    /// Output (source) dimension.
    fn d_s(&self) -> usize;
    /// Accepted target observations the map was fitted with.
    fn target_samples(&self) -> u64;
    /// Writes `U(phi_t)` into `out` (length `d_s`), in f64; `phi_t` has length `d_t`.
    fn lift_into(&self, phi_t: &[f64], out: &mut [f64]) -> Result<(), MapFileError>;
    /// `U(phi_t)` as a new vector.
    fn lift(&self, phi_t: &[f64]) -> Result<Vec<f64>, MapFileError> {
        let mut out = vec![0.0; self.d_s()];
        self.lift_into(phi_t, &mut out)?;
        Ok(out)
    }
    /// Checks that the map was fitted for target `task` with these dimensions.
    fn check_compatible(&self, task: &str, d_t: usize, d_s: usize) -> Result<(), MapFileError> {
        let incompatible = |field, expected: String, got: String| MapFileError::Incompatible {
            map_task: self.task().to_string(),
            field,
            expected,
            got,
        };
        if self.task() != task {
            return Err(incompatible("task", format!("`{task}`"), format!("`{}`", self.task())));
        }
        if self.d_t() != d_t {
            return Err(incompatible("d_t", d_t.to_string(), self.d_t().to_string()));
        }
        if self.d_s() != d_s {
            return Err(incompatible("d_s", d_s.to_string(), self.d_s().to_string()));
        }
        Ok(())
    }
}

fn lift_lengths(d_t: usize, d_s: usize, phi_t: &[f64], out: &[f64]) -> Result<(), MapFileError> {
    let bad = |field: &str, expected: usize, got: usize| MapFileError::Invalid {
        path: None,
        field: field.to_string(),
        problem: format!("has {got} values, expected {expected}"),
    };
    if phi_t.len() != d_t {
        return Err(bad("(lift input phi_t)", d_t, phi_t.len()));
    }
    if out.len() != d_s {
        return Err(bad("(lift output)", d_s, out.len()));
    }
    Ok(())
}

impl Undo for UndoMap {
    fn kind(&self) -> &str {
        &self.kind
    }
    fn task(&self) -> &str {
        &self.task
    }
    fn source(&self) -> &str {
        &self.source
    }
    fn d_t(&self) -> usize {
        self.d_t
    }
    fn d_s(&self) -> usize {
        self.d_s
    }
    fn target_samples(&self) -> u64 {
        self.target_samples
    }
    fn lift_into(&self, phi_t: &[f64], out: &mut [f64]) -> Result<(), MapFileError> {
        lift_lengths(self.d_t, self.d_s, phi_t, out)?;
        for (i, o) in out.iter_mut().enumerate() {
            let dot: f64 = self.a[i].iter().zip(phi_t).map(|(x, y)| x * y).sum();
            *o = dot + self.b.as_ref().map_or(0.0, |b| b[i]);
        }
        Ok(())
    }
}

impl Undo for MlpUndoMap {
    fn kind(&self) -> &str {
        &self.kind
    }
    fn task(&self) -> &str {
        &self.task
    }
    fn source(&self) -> &str {
        &self.source
    }
    fn d_t(&self) -> usize {
        self.d_t
    }
    fn d_s(&self) -> usize {
        self.d_s
    }
    fn target_samples(&self) -> u64 {
        self.target_samples
    }
    fn lift_into(&self, phi_t: &[f64], out: &mut [f64]) -> Result<(), MapFileError> {
        lift_lengths(self.d_t, self.d_s, phi_t, out)?;
        // Validated maps only reach here through load/validate; an unknown name would
        // have been refused there, so relu is only a defensive fallback.
        let act = activation_fn(&self.activation).unwrap_or(|x: f64| x.max(0.0));
        let c: Vec<f64> = match &self.extrapolation {
            Some(e) => phi_t.iter().zip(e.lo.iter().zip(&e.hi)).map(|(x, (lo, hi))| x.clamp(*lo, *hi)).collect(),
            None => phi_t.to_vec(),
        };
        let h0: Vec<f64> = match &self.input_norm {
            Some(n) => c.iter().zip(&n.mean).zip(&n.std).map(|((x, m), s)| (x - m) / s).collect(),
            None => c.clone(),
        };
        let mut h = h0.clone();
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let mut z: Vec<f64> = layer
                .w
                .iter()
                .zip(&layer.b)
                .map(|(row, b)| row.iter().zip(&h).map(|(w, x)| w * x).sum::<f64>() + b)
                .collect();
            if l < last {
                z.iter_mut().for_each(|v| *v = act(*v));
            }
            h = z;
        }
        if let Some(skip) = &self.skip {
            for (z, row) in h.iter_mut().zip(&skip.w) {
                *z += row.iter().zip(&h0).map(|(w, x)| w * x).sum::<f64>();
            }
        }
        match &self.output_norm {
            Some(n) => {
                for (((o, z), m), s) in out.iter_mut().zip(&h).zip(&n.mean).zip(&n.std) {
                    *o = m + s * z;
                }
            }
            None => out.copy_from_slice(&h),
        }
        if let Some(e) = &self.extrapolation {
            for (o, row) in out.iter_mut().zip(&e.slope) {
                *o += row.iter().zip(phi_t.iter().zip(&c)).map(|(w, (x, cx))| w * (x - cx)).sum::<f64>();
            }
        }
        Ok(())
    }
}

/// An undo map of either kind, as read from a file whose `kind` decides.
#[derive(Clone, Debug, PartialEq)]
pub enum AnyUndoMap {
    /// `kind = "linear"`.
    Linear(UndoMap),
    /// `kind = "mlp"`.
    Mlp(MlpUndoMap),
}

impl AnyUndoMap {
    /// Reads a map file of either kind, dispatching on its `kind` field, and validates it.
    pub fn load(path: impl AsRef<Path>) -> Result<AnyUndoMap, MapFileError> {
        let path = path.as_ref();
        let value = read_json(path)?;
        let invalid = |field: &str, problem: String| MapFileError::Invalid {
            path: Some(path.to_path_buf()),
            field: field.to_string(),
            problem,
        };
        let kind = match value.get("kind") {
            Some(Value::String(k)) => k.clone(),
            Some(other) => return Err(invalid("kind", format!("is {other}, expected a string"))),
            None if value.is_object() => return Err(invalid("kind", "is missing".into())),
            None => return Err(invalid("(top level)", "is not a JSON object".into())),
        };
        match kind.as_str() {
            KIND_LINEAR => UndoMap::from_value(value, path).map(AnyUndoMap::Linear),
            KIND_MLP => {
                let map: MlpUndoMap = serde_json::from_value(value)
                    .map_err(|e| invalid("(mlp map)", format!("does not decode: {e}")))?;
                map.check_at(Some(path))?;
                Ok(AnyUndoMap::Mlp(map))
            }
            other => Err(invalid("kind", format!("is `{other}`, expected `{KIND_LINEAR}` or `{KIND_MLP}`"))),
        }
    }

    /// The map as the trait object `lumos deploy` uses.
    pub fn as_undo(&self) -> &dyn Undo {
        match self {
            AnyUndoMap::Linear(m) => m,
            AnyUndoMap::Mlp(m) => m,
        }
    }
}

impl Undo for AnyUndoMap {
    fn kind(&self) -> &str {
        self.as_undo().kind()
    }
    fn task(&self) -> &str {
        self.as_undo().task()
    }
    fn source(&self) -> &str {
        self.as_undo().source()
    }
    fn d_t(&self) -> usize {
        self.as_undo().d_t()
    }
    fn d_s(&self) -> usize {
        self.as_undo().d_s()
    }
    fn target_samples(&self) -> u64 {
        self.as_undo().target_samples()
    }
    fn lift_into(&self, phi_t: &[f64], out: &mut [f64]) -> Result<(), MapFileError> {
        self.as_undo().lift_into(phi_t, out)
    }
}
