//! Identifiability criteria of a LUMOS-LIN design, for choosing action sequences.
//!
//! [`fit_lin`](crate::fit::fit_lin) inverts `Sigma = X^T X / N`, where the rows of `X` are
//! the feature sums `psihat_h` (plus the column `h` in affine mode) of every job. Its
//! estimation error grows like `1 / lambda_min(Sigma)` in the worst direction, so a design
//! search scores candidate sequences by a function of `Sigma`'s spectrum:
//!
//! * [`Criterion::MinEig`] (E-optimal): `lambda_min(Sigma)`, the quantity the fit reports;
//! * [`Criterion::LogDet`] (D-optimal): `sum_i ln lambda_i(Sigma)`, which rewards all
//!   directions and is smoother to search over.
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

/// What a design search maximises.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Criterion {
    /// `lambda_min(Sigma)` over the identified directions (E-optimal design).
    MinEig,
    /// `ln det Sigma` over the identified directions (D-optimal design).
    LogDet,
}

impl Criterion {
    /// The name used on the command line and in reports (`min-eig`, `logdet`).
    pub fn name(self) -> &'static str {
        match self {
            Criterion::MinEig => "min-eig",
            Criterion::LogDet => "logdet",
        }
    }

    /// Parses [`name`](Self::name).
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "min-eig" => Some(Criterion::MinEig),
            "logdet" => Some(Criterion::LogDet),
            _ => None,
        }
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
pub fn score(eq: &Equations, criterion: Criterion, rcond: f64) -> Result<Score, FitError> {
    if !(rcond >= 0.0 && rcond < 1.0) {
        return Err(FitError::InvalidRcond { rcond });
    }
    let (n, p) = (eq.rows(), eq.unknowns_per_row());
    if n == 0 {
        return Err(FitError::NoEquations);
    }
    let xs = eq.design_matrix();
    let x = Mat::<f64>::from_fn(n, p, |i, j| xs[i * p + j]);
    let s = x.singular_values().map_err(|_| FitError::SvdNoConvergence { rows: n, cols: p })?;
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
            Criterion::MinEig => lambda(s[rank - 1]),
            Criterion::LogDet => s[..rank].iter().map(|&v| lambda(v).ln()).sum(),
        }
    };
    // The fit's convention: lambda_min is 0 for an underdetermined design.
    let lambda_min = if n < p || s.len() < p { 0.0 } else { lambda(s[p - 1]) };
    Score { rank, unknowns: p, value, lambda_min, lambda_max: lambda(s_max) }
}
