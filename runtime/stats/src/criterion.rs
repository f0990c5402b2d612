//! Identifiability criteria of a LUMOS-LIN design, for choosing action sequences.
//!
//! [`fit_lin`](crate::fit::fit_lin) inverts `Sigma = X^T X / N`, where the rows of `X` are
//! the feature sums `psihat_h` (plus the column `h` in affine mode) of every job. Its
//! estimation error grows like `1 / lambda_min(Sigma)` in the worst direction, so a design
//! search scores candidate sequences by a function of `Sigma`'s spectrum:
//!
//! * [`Criterion::MinEig`] (E-optimal): `lambda_min(Sigma)`, the quantity the fit reports;
//! * [`Criterion::LogDet`] (D-optimal): `sum_i ln lambda_i(Sigma)`, which rewards all
//!   directions and is smoother to search over;
//! * [`Criterion::Snr`] (noise-aware E-optimal, [`snr_score`]): the smallest generalised
//!   eigenvalue of `(Sigma, Omega)`, with `Omega` the per-rollout covariance of a design
//!   row. The fit regresses on *estimated* target sums, an errors-in-variables problem
//!   whose attenuation in a direction `u` is `u^T Omega u / (n u^T Sigma u)` for `n`
//!   rollouts; a sequence that raises `lambda_min(Sigma)` by driving the system into
//!   chaotic motion raises `Omega` with it and gains nothing. This ratio is also invariant
//!   under any invertible linear change of state coordinates (both matrices transform by
//!   the same `G`), so its value on the source is exactly its value on the target.
//! * [`Criterion::SnrLogDet`] (noise-aware Bayesian D-optimal, [`snr_logdet_score`]):
//!   `sum_i ln(1 + g_i)` over the same generalised eigenvalues `g_i`. `Snr` scores the
//!   worst direction only; where a task has directions that no sequence lifts above the
//!   noise (the Ant's contact forces), `Snr` spends the whole search on them, and a fit
//!   with a ridge then discards them anyway. Here a direction below the noise adds
//!   about `g_i` (nearly nothing) and one above it `ln g_i`, so the search improves the
//!   directions the fit can use. Invariant under a change of coordinates like `Snr`.
//!   Measured on RotatedAnt it deploys no better than `Snr` (docs/DESIGN_ACTIONS.md).
//! * [`Criterion::Policy`] (I-optimal at the policy's states, [`policy_score`]):
//!   `1 / tr(C Sigma^+)`, with `C` the second moment of `(phi_S, 1)` over the states the
//!   source policy visits. With noise of variance `sigma_i^2` on the fitted sums, row `i`
//!   of the map has covariance `sigma_i^2 (X^T X)^{-1}`, so the mean squared error of the
//!   lifted observation at a policy state is `sum_i sigma_i^2 tr(C Sigma^{-1}) / N`: this
//!   criterion spends the excitation where the deployed policy will need the map, not in
//!   the worst direction overall. It is invariant under an invertible change of
//!   coordinates too (`C` and `Sigma` both transform by `G`, and the trace of their
//!   product does not see it).
//!
//! The spectrum is computed from the singular values of `X` exactly as `fit_lin` does
//! (`lambda_i = s_i^2 / N`), so a design's score and the fit's reported `lambda_min`
//! agree to rounding. A design that does not identify every unknown (some `s_i` at or
//! below `rcond * s_max`) is scored on its identified directions and ranks below every
//! design of higher rank: [`Score`] orders by rank first, because no value on `p - 1`
//! directions makes up for a direction that is not identified at all.

use std::cmp::Ordering;

use faer::Mat;
use serde::{Deserialize, Serialize};

use crate::fit::{Equations, FitError};

/// While alive, faer runs on the calling thread only (`Par::Seq`); dropping it restores the
/// parallelism it found. A design search scores ~10^5-10^6 small problems: faer's own
/// rayon threads inside each of them contend with the caller's threads (which score
/// candidates side by side) and make each score's rounding depend on the core count, so
/// the same seed would design differently on another machine. Process-wide: hold it only
/// while nothing else uses faer (a design runs before any fit).
pub struct SequentialLinalg(faer::Par);

impl SequentialLinalg {
    /// Switches faer to sequential until the guard is dropped.
    #[must_use = "faer is sequential only while the guard lives"]
    pub fn enter() -> SequentialLinalg {
        let before = faer::get_global_parallelism();
        faer::set_global_parallelism(faer::Par::Seq);
        SequentialLinalg(before)
    }
}

impl Drop for SequentialLinalg {
    fn drop(&mut self) {
        faer::set_global_parallelism(self.0);
    }
}

/// What a design search maximises.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Criterion {
    /// `lambda_min(Sigma)` over the identified directions (E-optimal design).
    MinEig,
    /// `ln det Sigma` over the identified directions (D-optimal design).
    LogDet,
    /// `lambda_min(Omega^{-1/2} Sigma Omega^{-1/2})`: the worst direction's signal to
    /// per-rollout noise (needs the rows' noise covariance, see [`snr_score`]).
    Snr,
    /// `sum_i ln(1 + g_i)` over the generalised eigenvalues `g_i` of `(Sigma, Omega)` on
    /// the identified directions (needs the rows' noise, see [`snr_logdet_score`]).
    SnrLogDet,
    /// `1 / tr(C Sigma^+)`: the inverse mean prediction variance at the source policy's
    /// states (needs their second moment `C`, see [`policy_score`]).
    Policy,
}

impl Criterion {
    /// The name used on the command line and in reports (`min-eig`, `logdet`).
    pub fn name(self) -> &'static str {
        match self {
            Criterion::MinEig => "min-eig",
            Criterion::LogDet => "logdet",
            Criterion::Snr => "snr",
            Criterion::SnrLogDet => "snr-logdet",
            Criterion::Policy => "policy",
        }
    }

    /// Parses [`name`](Self::name).
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "min-eig" => Some(Criterion::MinEig),
            "logdet" => Some(Criterion::LogDet),
            "snr" => Some(Criterion::Snr),
            "snr-logdet" => Some(Criterion::SnrLogDet),
            "policy" => Some(Criterion::Policy),
            _ => None,
        }
    }

    /// Whether the criterion weighs the rows' per-rollout noise (the search then measures
    /// it from the spread of each candidate's rollouts).
    pub fn needs_noise(self) -> bool {
        matches!(self, Criterion::Snr | Criterion::SnrLogDet)
    }
}

/// A design's score: higher is better, rank first, then the criterion's value.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Score {
    /// Identified directions: singular values of `X` above `rcond * s_max`.
    pub rank: usize,
    /// Unknowns per row (`p`): a full-rank design has `rank == unknowns`.
    pub unknowns: usize,
    /// The criterion on the identified directions; `-inf` when nothing is identified.
    pub value: f64,
    /// `lambda_min(Sigma)` as `fit_lin` reports it (0 when `N < p`, rounding-level when
    /// rank-deficient).
    pub lambda_min: f64,
    /// `lambda_max(Sigma)`.
    pub lambda_max: f64,
}

impl Score {
    /// The worst possible score (nothing identified), for starting a search.
    pub fn worst(unknowns: usize) -> Self {
        Score { rank: 0, unknowns, value: f64::NEG_INFINITY, lambda_min: 0.0, lambda_max: 0.0 }
    }

    /// Total order of scores: rank, then value (NaN below everything).
    pub fn cmp_better(&self, other: &Score) -> Ordering {
        self.rank.cmp(&other.rank).then_with(|| {
            let (a, b) = (self.value, other.value);
            match (a.is_nan(), b.is_nan()) {
                (true, true) => Ordering::Equal,
                (true, false) => Ordering::Less,
                (false, true) => Ordering::Greater,
                _ => a.partial_cmp(&b).unwrap_or(Ordering::Equal),
            }
        })
    }
}

/// Scores the stacked equations' design matrix with `criterion`, counting singular values
/// `<= rcond * s_max` as zero (use the fit's `rcond`, default `1e-10`).
/// [`Criterion::Snr`] and [`Criterion::SnrLogDet`] need the rows' noise: use
/// [`snr_score`] / [`snr_logdet_score`]; [`Criterion::Policy`] needs the policy's second
/// moment: use [`policy_score`].
pub fn score(eq: &Equations, criterion: Criterion, rcond: f64) -> Result<Score, FitError> {
    let x = design(eq, rcond)?;
    let (n, p) = (x.nrows(), x.ncols());
    if criterion.needs_noise() {
        return Err(FitError::Length { what: "noise covariance (snr and snr-logdet need snr_score / snr_logdet_score)", expected: p * p, got: 0 });
    }
    if criterion == Criterion::Policy {
        return Err(FitError::Length { what: "policy second moment (policy needs policy_score)", expected: p * p, got: 0 });
    }
    singular_score(&x, n, criterion, rcond)
}

/// The checked design matrix `X` of `eq` (`rows x unknowns_per_row`), built once per score.
fn design(eq: &Equations, rcond: f64) -> Result<Mat<f64>, FitError> {
    checked_matrix(eq.design_matrix(), eq.unknowns_per_row(), eq.rows(), rcond)
}

/// The row-major `xs` (`p` columns) as a matrix, standing for a design of `equations`
/// rows, after the checks every score makes: `rcond` in [0, 1), at least one equation.
fn checked_matrix(xs: &[f64], p: usize, equations: usize, rcond: f64) -> Result<Mat<f64>, FitError> {
    if !(rcond >= 0.0 && rcond < 1.0) {
        return Err(FitError::InvalidRcond { rcond });
    }
    if equations == 0 {
        return Err(FitError::NoEquations);
    }
    Ok(Mat::<f64>::from_fn(xs.len() / p, p, |i, j| xs[i * p + j]))
}

/// [`score_singular_values`] of `x` itself, as the design matrix of `n` equations (`x` may
/// be a compressed stand-in with the same `x^T x`, see [`CompressedDesign`]).
fn singular_score(x: &Mat<f64>, n: usize, criterion: Criterion, rcond: f64) -> Result<Score, FitError> {
    let p = x.ncols();
    let s = x.singular_values().map_err(|_| FitError::SvdNoConvergence { rows: x.nrows(), cols: p })?;
    Ok(score_singular_values(&s, n, p, criterion, rcond))
}

/// [`score`] from the singular values `s` (largest first) of an `n x p` design matrix.
pub fn score_singular_values(s: &[f64], n: usize, p: usize, criterion: Criterion, rcond: f64) -> Score {
    let nf = n as f64;
    let s_max = s.first().copied().unwrap_or(0.0);
    let rank = s.iter().take_while(|&&v| v > rcond * s_max && v > 0.0).count();
    let lambda = |v: f64| v * v / nf;
    let value = if rank == 0 {
        f64::NEG_INFINITY
    } else {
        match criterion {
            // Snr without noise: the noise-free limit, which is lambda_min.
            Criterion::MinEig | Criterion::Snr => lambda(s[rank - 1]),
            // SnrLogDet without noise (Omega = I): ln det(I + Sigma) on the identified directions.
            Criterion::SnrLogDet => s[..rank].iter().map(|&v| lambda(v).ln_1p()).sum(),
            Criterion::LogDet => s[..rank].iter().map(|&v| lambda(v).ln()).sum(),
            // Policy without its moment: C = I, the A-optimal 1 / tr(Sigma^+).
            Criterion::Policy => 1.0 / s[..rank].iter().map(|&v| 1.0 / lambda(v)).sum::<f64>(),
        }
    };
    // The fit's convention: lambda_min is 0 for an underdetermined design. (A compressed
    // matrix has at least p rows whenever its n equations do, so `s.len()` agrees.)
    let lambda_min = if n < p || s.len() < p { 0.0 } else { lambda(s[p - 1]) };
    Score { rank, unknowns: p, value, lambda_min, lambda_max: lambda(s_max) }
}

/// A row-major `p x p` matrix argument: its length, and every value finite.
fn check_square(what: &'static str, m: &[f64], p: usize) -> Result<(), FitError> {
    if m.len() != p * p {
        return Err(FitError::Length { what, expected: p * p, got: m.len() });
    }
    match m.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(FitError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// [`Criterion::Snr`]: the smallest generalised eigenvalue of `(Sigma, Omega)`, with
/// `Sigma = X^T X / N` of `eq` and `noise` the row-major `p x p` covariance `Omega` of one
/// design row's per-rollout noise (averaged over rows).
///
/// `Omega` is floored at `rcond * trace(Omega) / p` on its eigenvalues, because noise-free
/// coordinates (the affine column `h`, or a component constant over rollouts) make it
/// singular: they count as well identified, not infinitely so. `rank` and `lambda_min` /
/// `lambda_max` are those of `Sigma`, as in [`score`], so scores stay comparable by rank.
pub fn snr_score(eq: &Equations, noise: &[f64], rcond: f64) -> Result<Score, FitError> {
    noise_score(eq, Criterion::Snr, noise, rcond)
}

/// [`Criterion::SnrLogDet`]: `sum_i ln(1 + g_i)` over the generalised eigenvalues `g_i` of
/// `(Sigma, Omega)` that [`snr_score`] takes the smallest of, with the same `Omega` floor
/// and the same identified directions (`-inf` when none is identified).
///
/// It is the Bayesian D-optimal criterion in noise-whitened coordinates: `ln det(I +
/// Omega^{-1/2} Sigma Omega^{-1/2})`. A direction whose signal is far below one rollout's
/// noise adds about `g_i`, one far above it `ln g_i`, so, unlike the worst-direction
/// [`snr_score`], no single unliftable direction decides the score.
pub fn snr_logdet_score(eq: &Equations, noise: &[f64], rcond: f64) -> Result<Score, FitError> {
    noise_score(eq, Criterion::SnrLogDet, noise, rcond)
}

/// The score of a criterion that [`needs_noise`](Criterion::needs_noise) from the
/// generalised eigenvalues of `(Sigma, Omega)`: [`snr_score`] or [`snr_logdet_score`] by
/// `criterion`. Any other criterion is an error (use [`score`] or [`policy_score`]).
pub fn noise_score(eq: &Equations, criterion: Criterion, noise: &[f64], rcond: f64) -> Result<Score, FitError> {
    if !criterion.needs_noise() {
        return Err(FitError::Length { what: "criterion without noise (use score / policy_score)", expected: 0, got: noise.len() });
    }
    let x = design(eq, rcond)?;
    let n = x.nrows();
    noise_value(&x, n, criterion, noise, rcond)
}

/// [`noise_score`] of the design matrix `x` of `n` equations.
fn noise_value(x: &Mat<f64>, n: usize, criterion: Criterion, noise: &[f64], rcond: f64) -> Result<Score, FitError> {
    let (base, ev) = generalised_eigenvalues(x, n, noise, rcond)?;
    let value = match (criterion, ev.first()) {
        (_, None) => f64::NEG_INFINITY,
        (Criterion::Snr, Some(&worst)) => worst,
        _ => ev.iter().map(|g| g.max(0.0).ln_1p()).sum(),
    };
    Ok(Score { value, ..base })
}

/// The base score of `Sigma` and the generalised eigenvalues of `(Sigma, Omega)` on its
/// identified directions, ascending.
fn generalised_eigenvalues(x: &Mat<f64>, n: usize, noise: &[f64], rcond: f64) -> Result<(Score, Vec<f64>), FitError> {
    let p = x.ncols();
    check_square("noise", noise, p)?;
    let base = singular_score(x, n, Criterion::MinEig, rcond)?;
    let sigma = x.transpose() * x.as_ref() * (1.0 / n as f64);
    let omega = Mat::<f64>::from_fn(p, p, |i, j| 0.5 * (noise[i * p + j] + noise[j * p + i]));
    let evd = omega.self_adjoint_eigen(faer::Side::Lower).map_err(|_| FitError::SvdNoConvergence { rows: p, cols: p })?;
    let d: Vec<f64> = evd.S().column_vector().iter().copied().collect();
    let trace: f64 = d.iter().map(|v| v.max(0.0)).sum();
    let floor = (rcond.max(1e-12) * trace / p as f64).max(f64::MIN_POSITIVE);
    // Whitening W = Q D^{-1/2}: W^T Sigma W has the generalised eigenvalues.
    let q = evd.U();
    let w = Mat::<f64>::from_fn(p, p, |i, j| q[(i, j)] / d[j].max(floor).sqrt());
    let c = w.transpose() * sigma.as_ref() * w.as_ref();
    let c = Mat::<f64>::from_fn(p, p, |i, j| 0.5 * (c[(i, j)] + c[(j, i)]));
    let ev = c.self_adjoint_eigenvalues(faer::Side::Lower).map_err(|_| FitError::SvdNoConvergence { rows: p, cols: p })?;
    // Sorted ascending; a rank-deficient Sigma's first p - rank are its unidentified directions.
    let skip = p - base.rank.min(p);
    Ok((base, ev.get(skip..).map(<[f64]>::to_vec).unwrap_or_default()))
}

/// [`Criterion::Policy`]: `1 / tr(C Sigma^+)` with `Sigma = X^T X / N` of `eq` and `moment`
/// the row-major `p x p` second moment `C` of a design row's single-state counterpart
/// (`(phi_S, 1)` in affine mode) over the source policy's states.
///
/// `Sigma^+` is taken over the identified directions only (singular values above
/// `rcond * s_max`), as the fit takes it; a design that leaves a direction unidentified
/// already ranks below every full-rank one. `moment` must be symmetric positive
/// semi-definite (it is symmetrised here; a negative quadratic form is an error).
/// `rank` and `lambda_min` / `lambda_max` are those of `Sigma`, as in [`score`].
pub fn policy_score(eq: &Equations, moment: &[f64], rcond: f64) -> Result<Score, FitError> {
    let x = design(eq, rcond)?;
    let n = x.nrows();
    policy_value(&x, n, moment, rcond)
}

/// [`policy_score`] of the design matrix `x` of `n` equations.
fn policy_value(x: &Mat<f64>, n: usize, moment: &[f64], rcond: f64) -> Result<Score, FitError> {
    let p = x.ncols();
    check_square("policy second moment", moment, p)?;
    // One SVD gives both the base score (its singular values) and the directions v_k.
    let svd = x.thin_svd().map_err(|_| FitError::SvdNoConvergence { rows: x.nrows(), cols: p })?;
    let s: Vec<f64> = svd.S().column_vector().iter().copied().collect();
    let base = score_singular_values(&s, n, p, Criterion::MinEig, rcond);
    if base.rank == 0 {
        return Ok(Score { value: f64::NEG_INFINITY, ..base });
    }
    let v = svd.V();
    let c = Mat::<f64>::from_fn(p, p, |i, j| 0.5 * (moment[i * p + j] + moment[j * p + i]));
    let tolerance = -1e-12 * moment.iter().map(|m| m.abs()).sum::<f64>();
    let mut trace = 0.0;
    for k in 0..base.rank {
        // v_k^T C v_k, weighted by the variance N / s_k^2 of the fit along v_k.
        let mut q = 0.0;
        for i in 0..p {
            for j in 0..p {
                q += v[(i, k)] * c[(i, j)] * v[(j, k)];
            }
        }
        if q < tolerance {
            return Err(FitError::InvalidVariance { what: "policy second moment along identified direction", index: k, value: q });
        }
        trace += q.max(0.0) * n as f64 / (s[k] * s[k]);
    }
    // A moment with no weight on any identified direction cannot tell designs apart.
    let value = if trace > 0.0 { 1.0 / trace } else { f64::INFINITY };
    Ok(Score { value, ..base })
}

/// A stack of equations kept as a compressed design matrix: any row-major `Xc` with
/// `Xc^T Xc = X^T X` for the design matrix `X` of `equations` rows. Every criterion here
/// depends on `X` only through `X^T X` and the row count, so a greedy search over hundreds
/// of sequences can score "the chosen ones plus this candidate" from a `p x p` QR factor
/// with the candidate's rows stacked under it, at the cost of one small SVD instead of one
/// over every row chosen so far. Unlike forming `X^T X`, the factor keeps the singular
/// values to the precision of the SVD of `X` itself, so the rank cut is the fit's.
#[derive(Clone, Debug, PartialEq)]
pub struct CompressedDesign {
    x: Vec<f64>,
    p: usize,
    equations: usize,
}

impl CompressedDesign {
    /// No equations yet, `p` unknowns per row.
    pub fn empty(p: usize) -> Self {
        CompressedDesign { x: Vec::new(), p, equations: 0 }
    }

    /// The row-major design rows themselves (`rows.len() / p` equations), e.g.
    /// [`Equations::design_matrix`].
    pub fn from_rows(rows: &[f64], p: usize) -> Result<Self, FitError> {
        if p == 0 || !rows.len().is_multiple_of(p) {
            return Err(FitError::Length { what: "compressed design rows", expected: p.max(1) * (rows.len() / p.max(1)), got: rows.len() });
        }
        if let Some(index) = rows.iter().position(|v| !v.is_finite()) {
            return Err(FitError::NonFinite { what: "compressed design rows", index });
        }
        Ok(CompressedDesign { x: rows.to_vec(), p, equations: rows.len() / p })
    }

    /// Equations of the design this stands for.
    pub fn equations(&self) -> usize {
        self.equations
    }

    /// This design with `other`'s equations stacked under it (uncompressed: the rows of
    /// both, so scoring it is exact).
    pub fn stacked(&self, other: &CompressedDesign) -> Result<Self, FitError> {
        if other.p != self.p {
            return Err(FitError::Length { what: "stacked design unknowns", expected: self.p, got: other.p });
        }
        let mut x = Vec::with_capacity(self.x.len() + other.x.len());
        x.extend_from_slice(&self.x);
        x.extend_from_slice(&other.x);
        Ok(CompressedDesign { x, p: self.p, equations: self.equations + other.equations })
    }

    /// Replaces the rows by the `p x p` factor `R` of their QR decomposition when there
    /// are more than `p` of them (`R^T R = X^T X`); the scores do not change.
    pub fn compress(&mut self) {
        let p = self.p;
        let rows = self.x.len() / p;
        if rows <= p {
            return;
        }
        let m = Mat::<f64>::from_fn(rows, p, |i, j| self.x[i * p + j]);
        let r = m.qr().thin_R().to_owned();
        self.x = (0..p).flat_map(|i| (0..p).map(move |j| (i, j))).map(|(i, j)| r[(i, j)]).collect();
    }

    /// The design's score under `criterion`: `noise` (the `p x p` per-row noise
    /// covariance `Omega`, as [`noise_score`] takes it) for the noise criteria, `moment`
    /// (as [`policy_score`] takes it) for [`Criterion::Policy`]; the same value as scoring
    /// the full equations, to rounding.
    pub fn score(&self, criterion: Criterion, noise: Option<&[f64]>, moment: Option<&[f64]>, rcond: f64) -> Result<Score, FitError> {
        let (p, n) = (self.p, self.equations);
        let x = checked_matrix(&self.x, p, n, rcond)?;
        match (criterion, noise, moment) {
            (c, Some(noise), _) if c.needs_noise() => noise_value(&x, n, c, noise, rcond),
            (c, None, _) if c.needs_noise() => Err(FitError::Length { what: "noise covariance (snr and snr-logdet)", expected: p * p, got: 0 }),
            (Criterion::Policy, _, Some(m)) => policy_value(&x, n, m, rcond),
            (Criterion::Policy, _, None) => Err(FitError::Length { what: "policy second moment", expected: p * p, got: 0 }),
            (c, _, _) => singular_score(&x, n, c, rcond),
        }
    }
}

/// The second moment `C` that [`policy_score`] weighs with, from per-component means and
/// variances of the source policy's states (e.g. the observation-normalisation statistics
/// it was trained with): `C = diag(var) + mean mean^T`, bordered by `(mean, 1)` in affine
/// mode. Cross-covariances are not in such statistics and are taken as zero.
pub fn moment_from_mean_var(mean: &[f64], var: &[f64], affine: bool) -> Result<Vec<f64>, FitError> {
    if mean.len() != var.len() {
        return Err(FitError::Length { what: "policy state variances", expected: mean.len(), got: var.len() });
    }
    if let Some(index) = mean.iter().chain(var).position(|v| !v.is_finite()) {
        return Err(FitError::NonFinite { what: "policy state statistics", index });
    }
    if let Some((index, &value)) = var.iter().enumerate().find(|(_, v)| **v < 0.0) {
        return Err(FitError::InvalidVariance { what: "policy state variance", index, value });
    }
    let d = mean.len();
    let p = d + usize::from(affine);
    let mut c = vec![0.0; p * p];
    for i in 0..d {
        for j in 0..d {
            c[i * p + j] = mean[i] * mean[j] + if i == j { var[i] } else { 0.0 };
        }
        if affine {
            c[i * p + d] = mean[i];
            c[d * p + i] = mean[i];
        }
    }
    if affine {
        c[d * p + d] = 1.0;
    }
    Ok(c)
}
