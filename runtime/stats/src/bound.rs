//! A confidence bound on the error of a LUMOS-LIN fit, from the fit's own data.
//!
//! The fit `W = (A | b)` is a smooth function of the per-step means of the target and
//! source observations. The independent units are rollouts (the steps of one rollout are
//! correlated), so the variance is estimated from rollout-to-rollout variation: the
//! rollouts are dealt into `K` groups (by chunk, see the runtime's anytime sampler), and
//! the delete-one-group jackknife
//!
//! `se_ij^2 = (K - 1) / K * sum_k (W_(-k),ij - mean_k W_(-k),ij)^2`
//!
//! estimates `Var(W_ij)` with `K - 1` degrees of freedom. That covers the
//! errors-in-variables nature of the regression (the noise sits in the regressor
//! `psihat^T`) without a model of it, to first order.
//!
//! The bound is on the max norm `||W_hat - W*||_max` over the directions the data
//! identifies (the quantity the calibration report verifies, and the norm of the paper's
//! Lemma 1): with `m` entries and confidence `1 - delta`, Bonferroni over the entries gives
//! `B = t_{K-1}(1 - delta / (2 m)) * max_ij se_ij`. The Student-t quantile, not the normal
//! one, because `se` itself is estimated from only `K` groups. What it leaves out: the
//! errors-in-variables bias of `W_hat`, of order `se^2`, negligible once `se` is small
//! enough to stop on (the coverage runs in docs/ANYTIME.md measure the net effect).

use crate::fit::{FitError, LinFit};
use serde::{Deserialize, Serialize};

/// Errors of [`jackknife_max_bound`] and the quantile functions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BoundError {
    /// Fewer than two leave-one-group-out fits.
    #[error("a jackknife needs at least 2 groups, got {groups}")]
    TooFewGroups {
        /// Groups given.
        groups: usize,
    },
    /// `delta` is not in `(0, 1)`.
    #[error("delta must be in (0, 1), got {delta}")]
    InvalidDelta {
        /// The value given.
        delta: f64,
    },
    /// A leave-one-out fit has other dimensions than the full fit.
    #[error("leave-one-out fit {index} is {got}, the full fit is {expected}")]
    ShapeMismatch {
        /// Index of the offending fit.
        index: usize,
        /// Shape of the full fit.
        expected: String,
        /// Shape of fit `index`.
        got: String,
    },
    /// Projecting onto the identified directions failed.
    #[error(transparent)]
    Fit(#[from] FitError),
}

/// A simultaneous confidence bound on every entry of `W_hat - W*`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaxErrorBound {
    /// `max_ij t * se_ij`: with probability `>= 1 - delta` (asymptotically in the group
    /// size), `||W_hat - W*||_max <= bound` on the identified directions.
    pub bound: f64,
    /// Largest jackknife standard error of an entry.
    pub se_max: f64,
    /// The Student-t quantile used (`t_{K-1}(1 - delta / (2 m))`).
    pub quantile: f64,
    /// Entries `m` the Bonferroni correction runs over (`d_s * unknowns_per_row`).
    pub entries: usize,
    /// Groups `K`.
    pub groups: usize,
    /// Failure probability `delta`.
    pub delta: f64,
}

/// The delete-one-group jackknife bound of [module docs](self): `full` is the fit on all
/// groups, `leave_out[k]` the fit without group `k`.
///
/// The leave-one-out differences are projected onto `full`'s identified row space, so in
/// a rank-deficient design (the Fusion tasks) only the identified part of the error is
/// bounded, as `undo_error_max` reports it.
pub fn jackknife_max_bound(full: &LinFit, leave_out: &[LinFit], delta: f64) -> Result<MaxErrorBound, BoundError> {
    let k = leave_out.len();
    if k < 2 {
        return Err(BoundError::TooFewGroups { groups: k });
    }
    if !(delta > 0.0 && delta < 1.0) {
        return Err(BoundError::InvalidDelta { delta });
    }
    for (index, f) in leave_out.iter().enumerate() {
        if !f.same_shape(full) {
            return Err(BoundError::ShapeMismatch { index, expected: full.shape(), got: f.shape() });
        }
    }
    let w = full.rows();
    let p = w.first().map_or(0, Vec::len);
    // diffs[k][i][j] = P (W_(-k) - W)_i, j
    let mut diffs = Vec::with_capacity(k);
    for f in leave_out {
        let mut d = Vec::with_capacity(full.d_s);
        for (row, w_row) in f.rows().iter().zip(&w) {
            let delta_row: Vec<f64> = row.iter().zip(w_row).map(|(a, b)| a - b).collect();
            d.push(full.row_space.project(&delta_row)?);
        }
        diffs.push(d);
    }
    let entries = full.d_s * p;
    let quantile = student_t_quantile(1.0 - delta / (2.0 * entries.max(1) as f64), (k - 1) as f64);
    let kf = k as f64;
    let mut se_max = 0.0f64;
    for i in 0..full.d_s {
        for j in 0..p {
            let mean = diffs.iter().map(|d| d[i][j]).sum::<f64>() / kf;
            let ss: f64 = diffs.iter().map(|d| (d[i][j] - mean).powi(2)).sum();
            se_max = se_max.max(((kf - 1.0) / kf * ss).sqrt());
        }
    }
    Ok(MaxErrorBound { bound: quantile * se_max, se_max, quantile, entries, groups: k, delta })
}

/// `ln Gamma(x)` for `x > 0` (Lanczos, g = 7, 9 terms: ~1e-15 relative).
fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection keeps the series in its accurate range.
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (i, g) in G.iter().enumerate().skip(1) {
        a += g / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// Continued fraction of the incomplete beta function (modified Lentz).
fn beta_cf(a: f64, b: f64, x: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..=300 {
        let m = m as f64;
        let m2 = 2.0 * m;
        let aa = m * (b - m) * x / ((qam + m2) * (a + m2));
        d = 1.0 + aa * d;
        d = if d.abs() < TINY { TINY } else { d };
        c = 1.0 + aa / c;
        c = if c.abs() < TINY { TINY } else { c };
        d = 1.0 / d;
        h *= d * c;
        let aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2));
        d = 1.0 + aa * d;
        d = if d.abs() < TINY { TINY } else { d };
        c = 1.0 + aa / c;
        c = if c.abs() < TINY { TINY } else { c };
        d = 1.0 / d;
        let del = d * c;
        h *= del;
        if (del - 1.0).abs() < 1e-16 {
            break;
        }
    }
    h
}

/// The regularised incomplete beta function `I_x(a, b)`, `a, b > 0`, `x` in `[0, 1]`.
pub fn incomplete_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    let front = ln_front.exp();
    // The continued fraction converges fast only on this side of the mean.
    if x < (a + 1.0) / (a + b + 2.0) {
        front * beta_cf(a, b, x) / a
    } else {
        1.0 - front * beta_cf(b, a, 1.0 - x) / b
    }
}

/// Upper tail `P(T > t)` of Student's t with `df` degrees of freedom, for `t >= 0`.
pub fn student_t_upper(t: f64, df: f64) -> f64 {
    0.5 * incomplete_beta(df / 2.0, 0.5, df / (df + t * t))
}

/// The `p`-quantile of Student's t with `df > 0` degrees of freedom, `p` in `[0.5, 1)`;
/// NaN outside that range.
pub fn student_t_quantile(p: f64, df: f64) -> f64 {
    if !(0.5..1.0).contains(&p) || !(df > 0.0) {
        return f64::NAN;
    }
    let tail = 1.0 - p;
    if tail == 0.5 {
        return 0.0;
    }
    // The upper tail is monotone in t: bisection in log space is slow but cannot fail.
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    while student_t_upper(hi, df) > tail {
        hi *= 2.0;
        if hi > 1e300 {
            return f64::INFINITY;
        }
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if student_t_upper(mid, df) > tail {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}
