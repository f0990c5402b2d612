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
}

impl Default for LinFitOptions {
    fn default() -> Self {
        Self {
            affine: false,
            ridge: 0.0,
            rcond: 1e-10,
            regress: Regress::SourceOnTarget,
            free_bias: false,
        }
    }
}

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
        Ok(())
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
    let (d_s, d_t, p) = (eq.d_s, eq.d_t, eq.unknowns_per_row());

    let x = Mat::<f64>::from_fn(n, p, |i, j| eq.x[i * p + j]);
    let y = Mat::<f64>::from_fn(n, d_s, |i, j| eq.y[i * d_s + j]);
    let xs = Svd::of(&x, opts.rcond)?;
    // `w` is the p x d_s solution of `Y ~= X W` in both directions; `reg` is the SVD of
    // the regression actually solved, for the diagnostics.
    let (w, reg, forward_rank) = match opts.regress {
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
