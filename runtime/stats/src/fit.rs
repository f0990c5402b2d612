//! LUMOS-LIN: the least-squares undo map from feature sums.
//!
//! For every job (open-loop action sequence) and `h = 1..=H` one equation
//! `psibar^S_h ~= A psihat^T_h (+ h b)` is stacked into [`Equations`]; [`fit_lin`] solves
//! all of them at once through a thin SVD of the design matrix `X` (rows `psihat^T_h`,
//! plus a column `h` in affine mode — the per-step bias `b` sums to `h b`):
//!
//! `W = V diag(s / (s^2 + ridge)) U^T Y`, singular values `<= rcond * s_max` dropped.
//!
//! Dropping small singular values yields the minimum-norm solution when `X` is
//! rank-deficient. That is an expected situation, not an error: in the Fusion tasks the
//! target features span only a `d_s`-dimensional subspace of `R^{d_t}`. What the data does
//! identify is described by [`LinFit::row_space`] and measured by [`undo_error_max`].
//!
//! [`Regress::TargetOnSource`] solves the same equations the other way round: the forward
//! map `psihat^T_h ~= M psibar^S_h (+ h c)` by least squares on the design `Z` (rows
//! `psibar^S_h`, plus `h`), then `A = M^+`, `b = -A c`. The target sums are the noisy side
//! (few expensive rollouts) and the source sums the nearly exact side (many free ones);
//! least squares is unbiased for noise in the response but shrinks the slope for noise in
//! the regressor (errors in variables), so this direction puts the target noise where it
//! does no systematic harm. It also needs only `d_s + 1` equations instead of `d_t + 1`,
//! which for the Fusion tasks (`d_t = 10 d_s`) is a tenth of the horizon.
//!
//! [`Weights::Noise`] (feasible weighted least squares) solves the per-step form of the
//! same equations, `mean^S_t ~= A mean^T_t (+ b)` (the differences of consecutive
//! cumulative rows), each weighted by the inverse of its own noise variance
//! `Var(mean^S_t,i) + sum_j A_ij^2 Var(mean^T_t,j)`, estimated from the rollouts' per-step
//! sample variances ([`Equations::push_job_with_noise`]) and the previous iterate's `A`.
//! Why: the rollouts start from a narrow initial-state distribution and spread as the
//! open-loop actions act, so the first steps' means are nearly exact and the late ones
//! noisy; uniform weights on cumulative sums let the late, noisy (and mutually correlated)
//! rows dominate. Measured at the paper's budget on the same samples (docs/CALIBRATION.md):
//! ‖Û−U*‖_max falls from 0.35–1.14 to 0.02–0.24 on four RotatedWalker2d draws and from
//! 0.25–0.31 to 0.06–0.09 on three RotatedHalfCheetah draws.

use faer::Mat;
use serde::{Deserialize, Serialize};

/// Settings of [`fit_lin`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LinFitOptions {
    /// Fit `psi^S_h = A psi^T_h + h b` instead of `psi^S_h = A psi^T_h`; must match the
    /// [`Equations`] it is applied to.
    pub affine: bool,
    /// Tikhonov regularisation `>= 0` added to every `s_i^2`; 0 gives plain least squares.
    pub ridge: f64,
    /// Singular values `<= rcond * s_max` count as zero; in `[0, 1)`.
    pub rcond: f64,
    /// Which side of the equations is regressed on which (the paper's is the default).
    #[serde(default)]
    pub regress: Regress,
    /// Leave the bias `b` out of the ridge penalty (affine source-on-target fits with
    /// `ridge > 0` only): the `h` column is projected out of the design, `A` is the ridge
    /// solution of what is left and `b` its exact least-squares complement. A penalised
    /// bias is shrunk towards 0 even where the target's offset is known to be large (the
    /// rotated tasks' angle offsets), and it is not equivariant under an affine change of
    /// the target's coordinates, which the source twin relies on.
    #[serde(default)]
    pub free_bias: bool,
    /// How the equations are weighted ([`Weights::Noise`] needs equations built with
    /// [`Equations::push_job_with_noise`]).
    #[serde(default)]
    pub weights: Weights,
}

impl Default for LinFitOptions {
    fn default() -> Self {
        Self {
            affine: false,
            ridge: 0.0,
            rcond: 1e-10,
            regress: Regress::SourceOnTarget,
            free_bias: false,
            weights: Weights::Uniform,
        }
    }
}

/// The weighting of the equations in [`fit_lin`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Weights {
    /// The paper's: every cumulative equation `psi^S_h ~= A psi^T_h (+ h b)` counts the same.
    #[default]
    Uniform,
    /// Feasible weighted least squares on the per-step equations, each weighted by its
    /// estimated noise variance (see the [module docs](self)); source-on-target only.
    Noise,
}

impl Weights {
    /// The flag spelling: `uniform` or `noise`.
    pub fn name(self) -> &'static str {
        match self {
            Weights::Uniform => "uniform",
            Weights::Noise => "noise",
        }
    }

    /// Parses [`Weights::name`]'s spelling.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "uniform" => Some(Weights::Uniform),
            "noise" => Some(Weights::Noise),
            _ => None,
        }
    }

    /// `Uniform` (the default, left out of serialised diagnostics).
    pub fn is_uniform(&self) -> bool {
        *self == Weights::Uniform
    }
}

/// Reweighting passes of [`Weights::Noise`] after the unweighted start; the second pass
/// changed ‖Û−U*‖ by < 1e-3 on RotatedWalker2d, so two suffice.
const NOISE_ITERATIONS: usize = 2;
/// Above this many identified directions (the rank of the design), [`Weights::Noise`] shares one weight per
/// equation across the source components (one SVD) instead of a weighted solve per
/// component (`d_s` SVDs): FusionAnt's 1051 unknowns x 105 components would take minutes.
pub const NOISE_PER_COMPONENT_MAX_UNKNOWNS: usize = 256;
/// A noise variance is floored at this fraction of its component's mean over the
/// equations, so an equation with (numerically) zero variance gets a large, finite weight.
const NOISE_FLOOR_REL: f64 = 1e-6;

/// The direction of the least-squares regression in [`fit_lin`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Regress {
    /// The paper's: `psibar^S_h` on `psihat^T_h`, which gives the undo map directly.
    #[default]
    SourceOnTarget,
    /// `psihat^T_h` on `psibar^S_h` (the forward map `M`, `c`), then `A = M^+`,
    /// `b = -A c`; see the [module docs](self).
    TargetOnSource,
}

impl Regress {
    /// The flag spelling: `source-on-target` or `target-on-source`.
    pub fn name(self) -> &'static str {
        match self {
            Regress::SourceOnTarget => "source-on-target",
            Regress::TargetOnSource => "target-on-source",
        }
    }

    /// Parses [`Regress::name`]'s spelling.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "source-on-target" => Some(Regress::SourceOnTarget),
            "target-on-source" => Some(Regress::TargetOnSource),
            _ => None,
        }
    }
}

/// Errors of building [`Equations`], of [`fit_lin`], and of the helpers that apply a fit
/// ([`lift`], [`undo_error_max`], [`RowSpace::project`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// A feature dimension is zero.
    #[error("feature dimensions must be positive, got d_s = {d_s}, d_t = {d_t}")]
    ZeroDimension {
        /// Source feature dimension.
        d_s: usize,
        /// Target feature dimension.
        d_t: usize,
    },
    /// A row-major matrix argument's length is not a multiple of its row length.
    #[error("`{what}` has {len} values, not a multiple of its row length {row_len}")]
    RaggedRows {
        /// Which argument.
        what: &'static str,
        /// Its length.
        len: usize,
        /// The row length it must be a multiple of.
        row_len: usize,
    },
    /// Source and target feature sums of one job have different horizons.
    #[error("source_psi has {source_rows} rows but target_psi has {target_rows}")]
    HorizonMismatch {
        /// Rows of `source_psi`.
        source_rows: usize,
        /// Rows of `target_psi`.
        target_rows: usize,
    },
    /// A job without any step.
    #[error("job has no rows (horizon 0)")]
    EmptyJob,
    /// An input value is NaN or infinite.
    #[error("`{what}` value {index} is not finite")]
    NonFinite {
        /// Which argument.
        what: &'static str,
        /// Index of the first bad value.
        index: usize,
    },
    /// [`fit_lin`] was called on [`Equations`] without any row.
    #[error("no equations to fit")]
    NoEquations,
    /// `LinFitOptions::affine` disagrees with how the equations were built.
    #[error(
        "options say affine = {options} but the equations were built with affine = {equations}"
    )]
    AffineMismatch {
        /// `LinFitOptions::affine`.
        options: bool,
        /// `Equations::affine()`.
        equations: bool,
    },
    /// `ridge` is negative or not finite.
    #[error("ridge must be finite and >= 0, got {ridge}")]
    InvalidRidge {
        /// The value given.
        ridge: f64,
    },
    /// `rcond` is outside `[0, 1)`.
    #[error("rcond must be in [0, 1), got {rcond}")]
    InvalidRcond {
        /// The value given.
        rcond: f64,
    },
    /// faer's SVD did not converge.
    #[error("SVD of the {rows} x {cols} design matrix did not converge")]
    SvdNoConvergence {
        /// Rows of the design matrix.
        rows: usize,
        /// Columns of the design matrix.
        cols: usize,
    },
    /// [`Weights::Noise`] on equations without per-step noise variances.
    #[error("noise weights need per-step variances for every job ({noisy} of {jobs} jobs have them)")]
    MissingNoise {
        /// Jobs pushed with variances.
        noisy: usize,
        /// Jobs in all.
        jobs: usize,
    },
    /// [`Weights::Noise`] combined with an option it does not support.
    #[error("noise weights do not support {what}")]
    WeightsUnsupported {
        /// The option.
        what: &'static str,
    },
    /// A noise variance is NaN or negative.
    #[error("`{what}` value {index} is {value}, expected a variance >= 0 (or +inf)")]
    InvalidVariance {
        /// Which argument.
        what: &'static str,
        /// Index of the first bad value.
        index: usize,
        /// The value.
        value: f64,
    },
    /// An argument has the wrong number of values.
    #[error("`{what}` has {got} values, expected {expected}")]
    Length {
        /// Which argument.
        what: &'static str,
        /// The number required.
        expected: usize,
        /// The number given.
        got: usize,
    },
}

fn check_finite(what: &'static str, v: &[f64]) -> Result<(), FitError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(FitError::NonFinite { what, index }),
        None => Ok(()),
    }
}

fn check_len(what: &'static str, v: &[f64], expected: usize) -> Result<(), FitError> {
    if v.len() == expected {
        Ok(())
    } else {
        Err(FitError::Length {
            what,
            expected,
            got: v.len(),
        })
    }
}

/// The stacked LUMOS-LIN equations of one or more jobs.
#[derive(Clone, Debug, PartialEq)]
pub struct Equations {
    d_s: usize,
    d_t: usize,
    affine: bool,
    jobs: usize,
    /// Row-major `rows x unknowns_per_row` design matrix.
    x: Vec<f64>,
    /// Row-major `rows x d_s` right-hand sides.
    y: Vec<f64>,
    /// Rows of each job, in order.
    job_rows: Vec<usize>,
    /// Jobs pushed with per-step noise variances.
    noisy_jobs: usize,
    /// Row-major `rows x d_s`: variance of the source step mean of each row's step.
    var_s: Vec<f64>,
    /// Row-major `rows x d_t`: the same for the target.
    var_t: Vec<f64>,
}

impl Equations {
    /// No equations yet, for source features of `d_s` and target features of `d_t`
    /// components.
    pub fn new(d_s: usize, d_t: usize, affine: bool) -> Self {
        Self {
            d_s,
            d_t,
            affine,
            jobs: 0,
            x: Vec::new(),
            y: Vec::new(),
            job_rows: Vec::new(),
            noisy_jobs: 0,
            var_s: Vec::new(),
            var_t: Vec::new(),
        }
    }

    /// Appends the `H` equations of one job: `source_psi` is the row-major `H x d_s`
    /// matrix of `psibar^S_h` and `target_psi` the `H x d_t` matrix of `psihat^T_h`, row
    /// `h - 1` for `h = 1..=H`. On error nothing is appended.
    pub fn push_job(&mut self, source_psi: &[f64], target_psi: &[f64]) -> Result<(), FitError> {
        let (d_s, d_t) = (self.d_s, self.d_t);
        if d_s == 0 || d_t == 0 {
            return Err(FitError::ZeroDimension { d_s, d_t });
        }
        for (what, v, row_len) in [
            ("source_psi", source_psi, d_s),
            ("target_psi", target_psi, d_t),
        ] {
            if v.len() % row_len != 0 {
                return Err(FitError::RaggedRows {
                    what,
                    len: v.len(),
                    row_len,
                });
            }
        }
        let (source_rows, target_rows) = (source_psi.len() / d_s, target_psi.len() / d_t);
        if source_rows != target_rows {
            return Err(FitError::HorizonMismatch {
                source_rows,
                target_rows,
            });
        }
        if source_rows == 0 {
            return Err(FitError::EmptyJob);
        }
        check_finite("source_psi", source_psi)?;
        check_finite("target_psi", target_psi)?;

        self.y.extend_from_slice(source_psi);
        for (h, row) in target_psi.chunks_exact(d_t).enumerate() {
            self.x.extend_from_slice(row);
            if self.affine {
                self.x.push((h + 1) as f64);
            }
        }
        self.jobs += 1;
        self.job_rows.push(source_rows);
        Ok(())
    }

    /// [`push_job`](Self::push_job), plus what [`Weights::Noise`] needs: the variance of
    /// each step's mean, `s_t^2 / n_t` per component, row-major `H x d_s` (`source_var`)
    /// and `H x d_t` (`target_var`), row `t` for step `t` (not cumulative; see
    /// [`crate::StepAccumulator::mean_variance`]). `+inf` is allowed (a step seen once: its
    /// equation then gets weight 0). On error nothing is appended.
    pub fn push_job_with_noise(&mut self, source_psi: &[f64], target_psi: &[f64], source_var: &[f64], target_var: &[f64]) -> Result<(), FitError> {
        check_len("source_var", source_var, source_psi.len())?;
        check_len("target_var", target_var, target_psi.len())?;
        for (what, v) in [("source_var", source_var), ("target_var", target_var)] {
            if let Some((index, &value)) = v.iter().enumerate().find(|(_, x)| x.is_nan() || **x < 0.0) {
                return Err(FitError::InvalidVariance { what, index, value });
            }
        }
        let aligned = self.noisy_jobs == self.jobs;
        self.push_job(source_psi, target_psi)?;
        if aligned {
            self.var_s.extend_from_slice(source_var);
            self.var_t.extend_from_slice(target_var);
            self.noisy_jobs += 1;
        }
        Ok(())
    }

    /// Whether every job came with noise variances ([`Weights::Noise`] can be used).
    pub fn has_noise(&self) -> bool {
        self.jobs > 0 && self.noisy_jobs == self.jobs
    }

    /// Source feature dimension.
    pub fn d_s(&self) -> usize {
        self.d_s
    }

    /// Target feature dimension.
    pub fn d_t(&self) -> usize {
        self.d_t
    }

    /// Whether a bias column `h` is part of the design.
    pub fn affine(&self) -> bool {
        self.affine
    }

    /// Jobs pushed so far.
    pub fn jobs(&self) -> usize {
        self.jobs
    }

    /// Equations (rows of the design matrix) stacked so far.
    pub fn rows(&self) -> usize {
        self.y.len() / self.d_s.max(1)
    }

    /// Unknowns per source component: `d_t`, plus one in affine mode.
    pub fn unknowns_per_row(&self) -> usize {
        self.d_t + usize::from(self.affine)
    }

    /// The row-major `rows x unknowns_per_row` design matrix `X` that [`fit_lin`] solves
    /// with (read by [`crate::criterion`] to score a design).
    pub fn design_matrix(&self) -> &[f64] {
        &self.x
    }

    /// The row-major `rows x d_s` right-hand sides `Y` (the source feature sums).
    pub fn right_hand_sides(&self) -> &[f64] {
        &self.y
    }
}

/// Conditioning and quality of a fit; stored in undo-map files.
///
/// `Sigma = X^T X / N` is the empirical second-moment matrix of the design rows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitDiagnostics {
    /// Number of equations `N` (rows of `X`).
    pub equations: usize,
    /// Number of jobs the equations came from.
    pub jobs: usize,
    /// Columns `p` of `X`: `d_t`, plus one in affine mode.
    pub unknowns_per_row: usize,
    /// Smallest eigenvalue of `Sigma` (0 when `N < p`).
    #[serde(with = "extended_f64")]
    pub lambda_min: f64,
    /// Largest eigenvalue of `Sigma`.
    #[serde(with = "extended_f64")]
    pub lambda_max: f64,
    /// `lambda_max / lambda_min`; infinite when `rank < p`.
    #[serde(with = "extended_f64")]
    pub condition_number: f64,
    /// Singular values of `X` above `rcond * s_max`.
    pub rank: usize,
    /// `N < p`: fewer equations than unknowns, so the solution is only the minimum-norm
    /// one (or the ridge one) among many exact fits.
    pub underdetermined: bool,
    /// Root mean square of the entries of `Y - X W`.
    #[serde(with = "extended_f64")]
    pub residual_rms: f64,
    /// Largest absolute entry of `Y - X W`.
    #[serde(with = "extended_f64")]
    pub residual_max: f64,
    /// The ridge used.
    #[serde(with = "extended_f64")]
    pub ridge: f64,
    /// The rcond used.
    #[serde(with = "extended_f64")]
    pub rcond: f64,
    /// All `min(N, p)` singular values of `X`, largest first.
    pub singular_values: Vec<f64>,
    /// [`Regress::TargetOnSource`] only: the numerical rank of the fitted forward map `M`
    /// (`d_s` when the target observations determine the source ones). In that mode the
    /// fields above describe the regression actually solved: `Z` (source sums) stands for
    /// `X`, and `p = d_s (+1)`; the residuals are still those of the undo equations.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub forward_rank: Option<usize>,
    /// The weighting of the equations (absent in files of uniform fits). With
    /// [`Weights::Noise`] the fields above still describe the unweighted cumulative
    /// design `X`, so they compare across weightings.
    #[serde(default, skip_serializing_if = "Weights::is_uniform")]
    pub weights: Weights,
}

/// JSON has no infinity, and serde_json would write `null` and then fail to read it back;
/// a rank-deficient fit has an infinite condition number, so non-finite values are
/// written as the strings `"inf"`, `"-inf"`, `"nan"`. Public so reports built on a fit
/// (e.g. the runtime's calibration report) write these numbers the same way.
pub mod extended_f64 {
    use serde::{de, Deserializer, Serializer};
    use std::fmt;

    /// Writes a finite value as a number, a non-finite one as `"inf"`, `"-inf"` or `"nan"`.
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else if v.is_nan() {
            s.serialize_str("nan")
        } else if *v > 0.0 {
            s.serialize_str("inf")
        } else {
            s.serialize_str("-inf")
        }
    }

    struct Visitor;

    impl de::Visitor<'_> for Visitor {
        type Value = f64;

        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a number or one of \"inf\", \"-inf\", \"nan\"")
        }

        fn visit_f64<E: de::Error>(self, v: f64) -> Result<f64, E> {
            Ok(v)
        }

        fn visit_u64<E: de::Error>(self, v: u64) -> Result<f64, E> {
            Ok(v as f64)
        }

        fn visit_i64<E: de::Error>(self, v: i64) -> Result<f64, E> {
            Ok(v as f64)
        }

        fn visit_str<E: de::Error>(self, v: &str) -> Result<f64, E> {
            match v {
                "inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                "nan" => Ok(f64::NAN),
                _ => Err(E::invalid_value(de::Unexpected::Str(v), &self)),
            }
        }
    }

    /// Reads what [`serialize`] writes.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        d.deserialize_any(Visitor)
    }
}

/// Orthonormal basis of the row space of the design matrix `X`: the directions of
/// `(A | b)` that the equations identify. Directions orthogonal to it can be changed
/// without changing any fitted value.
///
/// For a linear fit this is the row space of the target feature sums. For an affine fit
/// the bias is one more coordinate, so a target direction `u` that the data confounds
/// with the bias (`X_T u` proportional to the column `h`) does not count as identified,
/// even though it lies in the row space of `X_T` alone.
#[derive(Clone, Debug, PartialEq)]
pub struct RowSpace {
    dim: usize,
    rank: usize,
    /// Row-major `dim x rank`: the first `rank` right singular vectors of `X`.
    basis: Vec<f64>,
}

impl RowSpace {
    /// Dimension of the ambient space (`unknowns_per_row`).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Dimension of the identified subspace.
    pub fn rank(&self) -> usize {
        self.rank
    }

    /// Row-major `dim x rank` orthonormal basis `V_r`.
    pub fn basis(&self) -> &[f64] {
        &self.basis
    }

    /// The row-major `dim x dim` orthogonal projector `P = V_r V_r^T`.
    pub fn projector(&self) -> Vec<f64> {
        let (p, r) = (self.dim, self.rank);
        let mut out = vec![0.0; p * p];
        for i in 0..p {
            for j in 0..p {
                out[i * p + j] = (0..r)
                    .map(|k| self.basis[i * r + k] * self.basis[j * r + k])
                    .sum();
            }
        }
        out
    }

    /// `P v`: the part of `v` (length `dim`) that lies in the identified subspace.
    pub fn project(&self, v: &[f64]) -> Result<Vec<f64>, FitError> {
        check_len("v", v, self.dim)?;
        let (p, r) = (self.dim, self.rank);
        let coef: Vec<f64> = (0..r)
            .map(|k| (0..p).map(|i| self.basis[i * r + k] * v[i]).sum())
            .collect();
        Ok((0..p)
            .map(|i| (0..r).map(|k| self.basis[i * r + k] * coef[k]).sum())
            .collect())
    }
}

/// A fitted linear (or affine) undo map `phi_S = A phi_T (+ b)`.
#[derive(Clone, Debug, PartialEq)]
pub struct LinFit {
    /// Source feature dimension (rows of `a`).
    pub d_s: usize,
    /// Target feature dimension (columns of `a`).
    pub d_t: usize,
    /// Row-major `d_s x d_t` matrix `A`.
    pub a: Vec<f64>,
    /// Per-step bias `b` (length `d_s`) in affine mode.
    pub b: Option<Vec<f64>>,
    /// Conditioning and residuals.
    pub diagnostics: FitDiagnostics,
    /// What the data identifies: the row space of `X` in the coordinates
    /// `(phi_T components, bias)`; see [`undo_error_max`].
    pub row_space: RowSpace,
}

impl LinFit {
    /// `d_s x d_t`, and ` affine` with a bias: how errors name a fit's shape.
    pub(crate) fn shape(&self) -> String {
        format!("{}x{}{}", self.d_s, self.d_t, if self.b.is_some() { " affine" } else { "" })
    }

    /// Same dimensions and the same affine mode as `other` (a leave-one-out fit must be).
    pub(crate) fn same_shape(&self, other: &LinFit) -> bool {
        self.d_s == other.d_s && self.d_t == other.d_t && self.b.is_some() == other.b.is_some()
    }

    /// `W` as `d_s` rows of `(A row | b)` (the bias only in affine mode): the coordinates
    /// of the row space (`unknowns_per_row`), one row per source component.
    pub(crate) fn rows(&self) -> Vec<Vec<f64>> {
        (0..self.d_s)
            .map(|i| {
                let mut r = self.a[i * self.d_t..(i + 1) * self.d_t].to_vec();
                if let Some(b) = &self.b {
                    r.push(b[i]);
                }
                r
            })
            .collect()
    }

    /// `A phi_t (+ b)` for one target feature vector.
    pub fn lift(&self, phi_t: &[f64]) -> Result<Vec<f64>, FitError> {
        check_len("phi_t", phi_t, self.d_t)?;
        lift(&self.a, self.b.as_deref(), phi_t)
    }
}

/// Solves the stacked equations; see the [module docs](self) for the method.
pub fn fit_lin(eq: &Equations, opts: &LinFitOptions) -> Result<LinFit, FitError> {
    if opts.affine != eq.affine {
        return Err(FitError::AffineMismatch {
            options: opts.affine,
            equations: eq.affine,
        });
    }
    if !(opts.ridge.is_finite() && opts.ridge >= 0.0) {
        return Err(FitError::InvalidRidge { ridge: opts.ridge });
    }
    if !(opts.rcond >= 0.0 && opts.rcond < 1.0) {
        return Err(FitError::InvalidRcond { rcond: opts.rcond });
    }
    let n = eq.rows();
    if n == 0 {
        return Err(FitError::NoEquations);
    }
    if opts.weights == Weights::Noise {
        if opts.regress != Regress::SourceOnTarget {
            return Err(FitError::WeightsUnsupported { what: "--regress target-on-source" });
        }
        if opts.free_bias {
            return Err(FitError::WeightsUnsupported { what: "--free-bias" });
        }
        if !eq.has_noise() {
            return Err(FitError::MissingNoise { noisy: eq.noisy_jobs, jobs: eq.jobs });
        }
    }
    let (d_s, d_t, p) = (eq.d_s, eq.d_t, eq.unknowns_per_row());

    let x = Mat::<f64>::from_fn(n, p, |i, j| eq.x[i * p + j]);
    let y = Mat::<f64>::from_fn(n, d_s, |i, j| eq.y[i * d_s + j]);
    let xs = Svd::of(&x, opts.rcond)?;
    // `w` is the p x d_s solution of `Y ~= X W` in both directions; `reg` is the SVD of
    // the regression actually solved, for the diagnostics.
    let (w, reg, forward_rank) = match opts.regress {
        Regress::SourceOnTarget if opts.weights == Weights::Noise => (solve_noise_weighted(eq, &xs, opts)?, None, None),
        Regress::SourceOnTarget if opts.free_bias && eq.affine && opts.ridge > 0.0 => (solve_free_bias(&x, &xs, &y, d_t, opts)?, None, None),
        Regress::SourceOnTarget => (xs.solve(&y, opts.ridge), None, None),
        Regress::TargetOnSource => {
            let q = d_s + usize::from(eq.affine);
            let z = Mat::<f64>::from_fn(n, q, |i, j| if j < d_s { eq.y[i * d_s + j] } else { eq.x[i * p + d_t] });
            let t = Mat::<f64>::from_fn(n, d_t, |i, j| eq.x[i * p + j]);
            let zs = Svd::of(&z, opts.rcond)?;
            let forward = zs.solve(&t, opts.ridge); // q x d_t: psi^T_h = M psi^S_h (+ h c)
            let (w, rank_m) = invert_forward(&forward, d_s, d_t, eq.affine, opts.rcond)?;
            (w, Some((zs, q)), Some(rank_m))
        }
    };

    let pred = x.as_ref() * w.as_ref();
    let (mut sq, mut residual_max) = (0.0f64, 0.0f64);
    for j in 0..d_s {
        for i in 0..n {
            let r = y[(i, j)] - pred[(i, j)];
            sq += r * r;
            residual_max = residual_max.max(r.abs());
        }
    }
    let residual_rms = (sq / (n * d_s) as f64).sqrt();

    let nf = n as f64;
    let (s, rank, cols) = match &reg {
        None => (&xs.s, xs.rank, p),
        Some((zs, q)) => (&zs.s, zs.rank, *q),
    };
    let s_max = s.first().copied().unwrap_or(0.0);
    let lambda_max = s_max * s_max / nf;
    let lambda_min = if n < cols { 0.0 } else { s[cols - 1] * s[cols - 1] / nf };
    let condition_number = if rank < cols {
        f64::INFINITY
    } else {
        lambda_max / lambda_min
    };

    let a: Vec<f64> = (0..d_s)
        .flat_map(|i| (0..d_t).map(move |j| (i, j)))
        .map(|(i, j)| w[(j, i)])
        .collect();
    let b = eq.affine.then(|| (0..d_s).map(|i| w[(d_t, i)]).collect());
    let basis = (0..p)
        .flat_map(|i| (0..xs.rank).map(move |k| (i, k)))
        .map(|(i, k)| xs.v[(i, k)])
        .collect();

    Ok(LinFit {
        d_s,
        d_t,
        a,
        b,
        diagnostics: FitDiagnostics {
            equations: n,
            jobs: eq.jobs,
            unknowns_per_row: cols,
            lambda_min,
            lambda_max,
            condition_number,
            rank,
            underdetermined: n < cols,
            residual_rms,
            residual_max,
            ridge: opts.ridge,
            rcond: opts.rcond,
            singular_values: s.clone(),
            forward_rank,
            weights: opts.weights,
        },
        row_space: RowSpace {
            dim: p,
            rank: xs.rank,
            basis,
        },
    })
}

/// `min ||Y - F A - h b^T||^2 + ridge ||A||^2` over `(A, b)`, with `X = [F | h]`: the `h`
/// column projected out of `F` and `Y` (`P = I - h h^T / h^T h`), `A` the ridge solution
/// of `P Y ~= P F A`, then `b = h^T (Y - F A) / h^T h`. Returned in the `p x d_s` layout of
/// [`Svd::solve`] (rows of `A^T`, then `b`); `xs` is the SVD of all of `X`.
fn solve_free_bias(x: &Mat<f64>, xs: &Svd, y: &Mat<f64>, d_t: usize, opts: &LinFitOptions) -> Result<Mat<f64>, FitError> {
    let (n, d_s) = (x.nrows(), y.ncols());
    let h: Vec<f64> = (0..n).map(|i| x[(i, d_t)]).collect();
    let hh: f64 = h.iter().map(|v| v * v).sum();
    if hh == 0.0 {
        // No bias column to speak of: nothing to leave unpenalised.
        return Ok(xs.solve(y, opts.ridge));
    }
    let proj = |m: &Mat<f64>, cols: usize| {
        let coef: Vec<f64> = (0..cols).map(|j| (0..n).map(|i| h[i] * m[(i, j)]).sum::<f64>() / hh).collect();
        Mat::<f64>::from_fn(n, cols, |i, j| m[(i, j)] - h[i] * coef[j])
    };
    let f = x.subcols(0, d_t).to_owned();
    let a_t = Svd::of(&proj(&f, d_t), opts.rcond)?.solve(&proj(y, d_s), opts.ridge); // d_t x d_s
    let rest = y - f.as_ref() * a_t.as_ref();
    Ok(Mat::<f64>::from_fn(d_t + 1, d_s, |i, j| {
        if i < d_t {
            a_t[(i, j)]
        } else {
            (0..n).map(|k| h[k] * rest[(k, j)]).sum::<f64>() / hh
        }
    }))
}

/// [`Weights::Noise`]: the per-step equations (consecutive cumulative rows of each job
/// differenced; the bias column becomes 1), solved unweighted, then [`NOISE_ITERATIONS`]
/// times reweighted by the inverse noise variance of each equation under the current `A`.
/// The weights of a component are normalised to mean 1 over the equations, so `ridge`
/// acts on the same scale as on the unweighted per-step equations. Returned in the
/// `p x d_s` layout of [`Svd::solve`].
///
/// The solution is kept in the row space the unweighted design identifies (`xs`, the
/// SVD of the cumulative `X`; differencing the rows of a job does not change it). Why:
/// where the design is rank-deficient (the Fusion tasks' sensors are exact linear
/// combinations of each other up to the f32 rounding of the observations) weights of
/// very different sizes lift those rounding directions above `rcond`, and a fit that
/// uses them amplifies rounding noise into the lifted observations (measured on
/// FusionHalfCheetah: 0.03 of the source return before this restriction).
fn solve_noise_weighted(eq: &Equations, xs: &Svd, opts: &LinFitOptions) -> Result<Mat<f64>, FitError> {
    let (n, d_s, d_t, p) = (eq.rows(), eq.d_s, eq.d_t, eq.unknowns_per_row());
    let (mut xd, mut yd) = (Mat::<f64>::zeros(n, p), Mat::<f64>::zeros(n, d_s));
    let mut r0 = 0;
    for &rows in &eq.job_rows {
        for h in 0..rows {
            let r = r0 + h;
            for j in 0..p {
                xd[(r, j)] = eq.x[r * p + j] - if h == 0 { 0.0 } else { eq.x[(r - 1) * p + j] };
            }
            for i in 0..d_s {
                yd[(r, i)] = eq.y[r * d_s + i] - if h == 0 { 0.0 } else { eq.y[(r - 1) * d_s + i] };
            }
        }
        r0 += rows;
    }
    // Coordinates in the identified row space: W = V_r C, so X_d W = (X_d V_r) C.
    let vr = &xs.v;
    let k = vr.ncols();
    let zd = xd.as_ref() * vr.as_ref();
    let mut w = vr.as_ref() * Svd::of(&zd, opts.rcond)?.solve(&yd, opts.ridge).as_ref();
    let per_component = k <= NOISE_PER_COMPONENT_MAX_UNKNOWNS;
    for _ in 0..NOISE_ITERATIONS {
        // v[r, i] = Var(mean^S) + sum_j A_ij^2 Var(mean^T): the variance of equation r's
        // residual for component i, target noise carried through the current A.
        let mut v = vec![0.0f64; n * d_s];
        for r in 0..n {
            let vt = &eq.var_t[r * d_t..(r + 1) * d_t];
            for i in 0..d_s {
                let mut acc = eq.var_s[r * d_s + i];
                for (j, &vtj) in vt.iter().enumerate() {
                    if vtj != 0.0 {
                        let a = w[(j, i)];
                        acc += a * a * vtj;
                    }
                }
                v[r * d_s + i] = acc;
            }
        }
        if per_component {
            let mut c = Mat::<f64>::zeros(k, d_s);
            for i in 0..d_s {
                let col: Vec<f64> = (0..n).map(|r| v[r * d_s + i]).collect();
                let sw = sqrt_weights(&col);
                let zw = Mat::<f64>::from_fn(n, k, |r, j| sw[r] * zd[(r, j)]);
                let yw = Mat::<f64>::from_fn(n, 1, |r, _| sw[r] * yd[(r, i)]);
                let sol = Svd::of(&zw, opts.rcond)?.solve(&yw, opts.ridge);
                for j in 0..k {
                    c[(j, i)] = sol[(j, 0)];
                }
            }
            w = vr.as_ref() * c.as_ref();
        } else {
            // One weight per equation: the mean over components of each one's variance
            // relative to its own mean, so no component's units dominate.
            let mut shared = vec![0.0f64; n];
            for i in 0..d_s {
                let (mean, _) = finite_mean((0..n).map(|r| v[r * d_s + i]));
                for (r, sh) in shared.iter_mut().enumerate() {
                    *sh += if mean > 0.0 { v[r * d_s + i] / mean } else { 1.0 } / d_s as f64;
                }
            }
            let sw = sqrt_weights(&shared);
            let zw = Mat::<f64>::from_fn(n, k, |r, j| sw[r] * zd[(r, j)]);
            let yw = Mat::<f64>::from_fn(n, d_s, |r, i| sw[r] * yd[(r, i)]);
            w = vr.as_ref() * Svd::of(&zw, opts.rcond)?.solve(&yw, opts.ridge).as_ref();
        }
    }
    Ok(w)
}

/// Square roots of the weights `1 / v` (normalised to mean 1 over the equations with a
/// finite variance; an infinite variance gets weight 0), `v` floored at
/// [`NOISE_FLOOR_REL`] times its mean. All-zero variances give uniform weights.
fn sqrt_weights(v: &[f64]) -> Vec<f64> {
    let (mean, finite) = finite_mean(v.iter().copied());
    if !(mean > 0.0) {
        return v.iter().map(|x| if x.is_finite() { 1.0 } else { 0.0 }).collect();
    }
    let floor = NOISE_FLOOR_REL * mean;
    let w: Vec<f64> = v.iter().map(|&x| if x.is_finite() { 1.0 / x.max(floor) } else { 0.0 }).collect();
    let wmean = w.iter().sum::<f64>() / finite as f64;
    w.iter().map(|x| (x / wmean).sqrt()).collect()
}

/// Mean of the finite values (0 when there are none) and how many there are.
fn finite_mean(values: impl Iterator<Item = f64>) -> (f64, usize) {
    let (sum, count) = values.filter(|x| x.is_finite()).fold((0.0, 0usize), |(s, c), x| (s + x, c + 1));
    (sum / count.max(1) as f64, count)
}

/// A thin SVD with the singular values above `rcond * s_max` counted as the rank.
struct Svd {
    /// Left singular vectors of the kept values (rows x rank).
    u: Mat<f64>,
    /// Right singular vectors of the kept values (cols x rank).
    v: Mat<f64>,
    /// All `min(rows, cols)` singular values, largest first.
    s: Vec<f64>,
    rank: usize,
}

impl Svd {
    fn of(x: &Mat<f64>, rcond: f64) -> Result<Self, FitError> {
        let (rows, cols) = (x.nrows(), x.ncols());
        let svd = x.thin_svd().map_err(|_| FitError::SvdNoConvergence { rows, cols })?;
        let s: Vec<f64> = svd.S().column_vector().iter().copied().collect();
        let cutoff = rcond * s.first().copied().unwrap_or(0.0);
        // Sorted largest first, so the kept values are a prefix.
        let rank = s.iter().take_while(|&&v| v > cutoff && v > 0.0).count();
        Ok(Self {
            u: svd.U().subcols(0, rank).to_owned(),
            v: svd.V().subcols(0, rank).to_owned(),
            s,
            rank,
        })
    }

    /// `V diag(s / (s^2 + ridge)) U^T y`: least squares (minimum norm where the matrix
    /// is rank-deficient), or ridge regression.
    fn solve(&self, y: &Mat<f64>, ridge: f64) -> Mat<f64> {
        let mut coef = self.u.transpose() * y.as_ref();
        for (i, &si) in self.s.iter().take(self.rank).enumerate() {
            let f = si / (si * si + ridge);
            for j in 0..coef.ncols() {
                coef[(i, j)] *= f;
            }
        }
        self.v.as_ref() * coef.as_ref()
    }
}

/// From the forward fit (`q x d_t`, rows: the coefficients of `psi^S` components, then of
/// `h`) to the undo map in the p x d_s layout of the source-on-target solution:
/// `A = M^+` (singular values of `M` below `rcond * s_max` dropped), `b = -A c`. Returns
/// it with the rank of `M`.
fn invert_forward(forward: &Mat<f64>, d_s: usize, d_t: usize, affine: bool, rcond: f64) -> Result<(Mat<f64>, usize), FitError> {
    let m = Mat::<f64>::from_fn(d_t, d_s, |i, j| forward[(j, i)]);
    let ms = Svd::of(&m, rcond)?;
    // M^+ = V diag(1/s) U^T, d_s x d_t; W wants its transpose (d_t x d_s) on top.
    let mut u_scaled = ms.u.clone();
    for k in 0..ms.rank {
        let inv = 1.0 / ms.s[k];
        for i in 0..d_t {
            u_scaled[(i, k)] *= inv;
        }
    }
    let a_t = u_scaled.as_ref() * ms.v.transpose(); // (M^+)^T, d_t x d_s
    let p = d_t + usize::from(affine);
    let w = Mat::<f64>::from_fn(p, d_s, |i, j| {
        if i < d_t {
            a_t[(i, j)]
        } else {
            // b_j = -(A c)_j = -sum_k A[j, k] c_k
            -(0..d_t).map(|k| a_t[(k, j)] * forward[(d_s, k)]).sum::<f64>()
        }
    });
    Ok((w, ms.rank))
}

/// How far an estimated undo map is from a reference one (e.g. the ground truth known
/// in tests). A measurement, not an error type.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct UndoError {
    /// Largest absolute entry of `A_hat - A_star` and `b_hat - b_star`.
    pub max_abs: f64,
    /// Largest absolute entry of `[A_hat - A_star | b_hat - b_star] P`, with `P` the
    /// projector onto the row space of the fit's design matrix: the error in the
    /// directions the data identifies. Equals `max_abs` when `X` has full column rank.
    pub max_abs_identifiable: f64,
}

/// Compares `(a_hat, b_hat)` with `(a_star, b_star)` (row-major `fit.d_s x fit.d_t`
/// matrices, biases of length `fit.d_s`), using `fit` only for its dimensions and
/// [`LinFit::row_space`].
///
/// A missing bias counts as zero when the other one is given, because a linear map is an
/// affine one with `b = 0`. For an affine fit the bias is one more coordinate of the row
/// space (the design column `h`), so an error in `A` that the data cannot tell apart from
/// one in `b` is not identifiable either. For a linear fit there is no bias coordinate to
/// project on, so a bias difference counts in full in both numbers.
pub fn undo_error_max(
    a_hat: &[f64],
    b_hat: Option<&[f64]>,
    a_star: &[f64],
    b_star: Option<&[f64]>,
    fit: &LinFit,
) -> Result<UndoError, FitError> {
    let (d_s, d_t) = (fit.d_s, fit.d_t);
    check_len("a_hat", a_hat, d_s * d_t)?;
    check_len("a_star", a_star, d_s * d_t)?;
    let zeros = vec![0.0; d_s];
    let with_bias = b_hat.is_some() || b_star.is_some();
    let b_hat = b_hat.unwrap_or(&zeros);
    let b_star = b_star.unwrap_or(&zeros);
    check_len("b_hat", b_hat, d_s)?;
    check_len("b_star", b_star, d_s)?;

    let p = fit.row_space.dim;
    if p != d_t && p != d_t + 1 {
        return Err(FitError::Length {
            what: "fit.row_space",
            expected: d_t,
            got: p,
        });
    }
    let affine = p == d_t + 1;
    let mut max_abs = 0.0f64;
    let mut max_abs_identifiable = 0.0f64;
    let mut row = vec![0.0; p];
    for i in 0..d_s {
        for j in 0..d_t {
            row[j] = a_hat[i * d_t + j] - a_star[i * d_t + j];
        }
        let db = b_hat[i] - b_star[i];
        if affine {
            row[d_t] = db;
        }
        if with_bias {
            max_abs = max_abs.max(db.abs());
            if !affine {
                max_abs_identifiable = max_abs_identifiable.max(db.abs());
            }
        }
        max_abs = row[..d_t].iter().fold(max_abs, |m, v| m.max(v.abs()));
        let projected = fit.row_space.project(&row)?;
        max_abs_identifiable = projected
            .iter()
            .fold(max_abs_identifiable, |m, v| m.max(v.abs()));
    }
    Ok(UndoError {
        max_abs,
        max_abs_identifiable,
    })
}

/// `A phi_t (+ b)` for one vector; `a` is row-major with `phi_t.len()` columns.
pub fn lift(a: &[f64], b: Option<&[f64]>, phi_t: &[f64]) -> Result<Vec<f64>, FitError> {
    let d_t = phi_t.len();
    let d_s = a
        .len()
        .checked_div(d_t)
        .filter(|d_s| d_s * d_t == a.len())
        .ok_or(FitError::RaggedRows {
            what: "a",
            len: a.len(),
            row_len: d_t,
        })?;
    let mut out = vec![0.0; d_s];
    lift_into(a, b, phi_t, &mut out)?;
    Ok(out)
}

/// Allocation-free [`lift`]: writes `A phi_t (+ b)` into `out` (length `d_s`), with `a`
/// row-major `out.len() x phi_t.len()`.
pub fn lift_into(
    a: &[f64],
    b: Option<&[f64]>,
    phi_t: &[f64],
    out: &mut [f64],
) -> Result<(), FitError> {
    let (d_s, d_t) = (out.len(), phi_t.len());
    check_len("a", a, d_s * d_t)?;
    if let Some(b) = b {
        check_len("b", b, d_s)?;
    }
    for (i, o) in out.iter_mut().enumerate() {
        let dot: f64 = a[i * d_t..(i + 1) * d_t]
            .iter()
            .zip(phi_t)
            .map(|(x, y)| x * y)
            .sum();
        *o = dot + b.map_or(0.0, |b| b[i]);
    }
    Ok(())
}
