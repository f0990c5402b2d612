//! Keeping only what the calibration identifies: significance pruning of a LUMOS-LIN fit.
//!
//! Write the fit in the basis of the design's right singular vectors: `W = V_r C (+ W_perp)`,
//! `C = V_r^T W` (`rank x d_s`), one coefficient per (direction, source component). The
//! rollouts are dealt into `K` groups, and the delete-one-group jackknife (as in
//! [`crate::bound`]) gives two things:
//!
//! - per direction `i`, the noise energy of the design along it, `N_i`: the jackknife
//!   variance of the column `X v_i`, summed over the equations. Its excitation is
//!   `s_i^2 = ||X v_i||^2`. A direction with `s_i^2 < N_i` (signal-to-noise below 1) is one
//!   the open-loop actions do not excite above the rollout noise: what least squares puts
//!   there is mostly amplified noise.
//! - per coefficient, a standard error `se_ij`.
//!
//! If the design has a noise-dominated direction, every coefficient is kept only if it is
//! significantly non-zero, `|C_ij| > t_{K-1}(1 - delta / 2) * se_ij` (a two-sided test at
//! level `delta`); the others are set to 0. If every direction is excited above its noise,
//! the fit is left exactly as it is. `W_perp` (non-zero only for `Regress::TargetOnSource`)
//! is kept as it is.
//!
//! Why the gate on the whole design (measured, docs/CALIBRATION.md): on a well-excited
//! design least squares is the better estimator, and the tests only drop small but real
//! coefficients (RotatedHalfCheetah, two sequences, every direction 14x above its noise:
//! 0.777 of the source return pruned against 1.03 unpruned). Where some directions are
//! noise (RotatedAnt, FusionAnt: 61 of 82 below it), their noise leaks into the
//! coefficients of the others through the closed loop as well, and testing only the
//! noise-dominated directions recovers less (0.92 against 1.01 on one RotatedAnt draw).
//!
//! Per coefficient, not family-wise: a Bonferroni level over the `rank * d_s` coefficients
//! (threshold ~6 for Ant at `K = 10`) also drops many coefficients that are small but real,
//! and that costs more than the few noise coefficients a per-coefficient level lets through
//! (measured on RotatedAnt and RotatedWalker2d, docs/CALIBRATION.md: thresholds near 6
//! deploy at 0.81 and 0.55 of the source return, near 3 at 1.01 and 0.98).
//!
//! Why: directions of the design that open-loop actions barely excite (in Ant, contact
//! forces of bodies that rarely touch the ground) carry least-squares coefficients that are
//! mostly amplified noise, with standard errors as large as the coefficients. A policy's
//! closed-loop states do move along them, and the noise becomes a lifted error. A ridge
//! also removes them but needs a penalty chosen somehow; the jackknife sees per coefficient
//! whether the data determine it, from the calibration alone (no target episode, no ground
//! truth). Per coefficient, not per direction: one direction may be well determined for
//! some source components and noise for others.
//!
//! The price: a true coefficient that is non-zero but smaller than the threshold times its
//! standard error is dropped (a bias, not a variance).

use serde::{Deserialize, Serialize};

use crate::bound::student_t_quantile;
use crate::fit::{Equations, LinFit};

/// Errors of [`prune_fit`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PruneError {
    /// Fewer than two leave-one-group-out fits.
    #[error("pruning needs at least 2 groups, got {groups}")]
    TooFewGroups {
        /// Groups given.
        groups: usize,
    },
    /// `delta` is not in `(0, 1)`.
    #[error("the pruning level must be in (0, 1), got {delta}")]
    InvalidDelta {
        /// The value given.
        delta: f64,
    },
    /// A leave-one-out fit, or the equations, have other dimensions than the full fit.
    #[error("{what} is {got}, the full fit is {expected}")]
    ShapeMismatch {
        /// Which input.
        what: String,
        /// Shape of the full fit.
        expected: String,
        /// Shape of the input.
        got: String,
    },
}

/// What pruning kept (`prune` in the calibration report).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PruneReport {
    /// Level `delta` of each coefficient's test.
    pub delta: f64,
    /// Groups `K` of the jackknife.
    pub groups: usize,
    /// The threshold on `|C_ij| / se_ij`: `t_{K-1}(1 - delta / 2)`.
    pub quantile: f64,
    /// Coefficients in all, `rank * d_s`.
    pub coefficients: usize,
    /// Directions whose excitation is below their noise (`s_i^2 < N_i`); with none, nothing
    /// is tested and the fit is kept whole.
    pub noise_directions: usize,
    /// Coefficients kept.
    pub kept: usize,
    /// Directions (of `rank`) with at least one coefficient kept.
    pub directions_kept: usize,
    /// Rank of the design (directions tested).
    pub rank: usize,
    /// RMS residual of the equations before pruning (after: the fit's diagnostics).
    pub residual_rms_unpruned: f64,
}

/// `C = V_r^T W` in `full`'s basis, as `rows[j]` of the fit gives it: `c[k][j]` for
/// direction `k` and source component `j`.
fn coefficients(basis: &[f64], rank: usize, rows: &[Vec<f64>]) -> Vec<Vec<f64>> {
    (0..rank)
        .map(|k| rows.iter().map(|r| r.iter().enumerate().map(|(i, w)| basis[i * rank + k] * w).sum()).collect())
        .collect()
}

/// Prunes `full` (fitted on all groups of `eq`) with the fits `leave_out[k]` that leave
/// group `k` out and their equations `leave_out_eq[k]`, each coefficient tested at level
/// `delta`; see the [module docs](self). The pruned fit's residuals are recomputed on `eq`;
/// its conditioning and row space are `full`'s.
pub fn prune_fit(eq: &Equations, full: &LinFit, leave_out: &[LinFit], leave_out_eq: &[Equations], delta: f64) -> Result<(LinFit, PruneReport), PruneError> {
    let k = leave_out.len();
    if k < 2 {
        return Err(PruneError::TooFewGroups { groups: k });
    }
    if !(delta > 0.0 && delta < 1.0) {
        return Err(PruneError::InvalidDelta { delta });
    }
    for (index, f) in leave_out.iter().enumerate() {
        if !f.same_shape(full) {
            return Err(PruneError::ShapeMismatch { what: format!("leave-one-out fit {index}"), expected: full.shape(), got: f.shape() });
        }
    }
    if leave_out_eq.len() != k {
        return Err(PruneError::ShapeMismatch { what: "the leave-one-out equations".into(), expected: format!("{k} groups"), got: format!("{} groups", leave_out_eq.len()) });
    }
    for (what, e) in std::iter::once(("the equations".to_string(), eq)).chain(leave_out_eq.iter().enumerate().map(|(i, e)| (format!("leave-one-out equations {i}"), e))) {
        if e.d_s() != full.d_s || e.d_t() != full.d_t || e.affine() != full.b.is_some() || e.rows() != full.diagnostics.equations {
            return Err(PruneError::ShapeMismatch {
                what,
                expected: format!("{} ({} rows)", full.shape(), full.diagnostics.equations),
                got: format!("{}x{}{} ({} rows)", e.d_s(), e.d_t(), if e.affine() { " affine" } else { "" }, e.rows()),
            });
        }
    }
    let (d_s, d_t) = (full.d_s, full.d_t);
    let rank = full.row_space.rank();
    let basis = full.row_space.basis();
    let rows = full.rows();
    let c = coefficients(basis, rank, &rows);
    let loo: Vec<Vec<Vec<f64>>> = leave_out.iter().map(|f| coefficients(basis, rank, &f.rows())).collect();
    let m = rank * d_s;
    let quantile = student_t_quantile(1.0 - delta / 2.0, (k - 1) as f64);
    let kf = k as f64;
    let noisy = noise_dominated(eq, leave_out_eq, basis, rank);
    let test = noisy.iter().any(|n| *n);
    let mut directions = vec![false; rank];
    // drop[k][j]: the part of C to remove.
    let mut drop = vec![vec![0.0; d_s]; rank];
    let mut kept = 0usize;
    for dir in 0..rank {
        for j in 0..d_s {
            let significant = !test || {
                let mean = loo.iter().map(|l| l[dir][j]).sum::<f64>() / kf;
                let se = ((kf - 1.0) / kf * loo.iter().map(|l| (l[dir][j] - mean).powi(2)).sum::<f64>()).sqrt();
                c[dir][j].abs() > quantile * se
            };
            if significant {
                kept += 1;
                directions[dir] = true;
            } else {
                drop[dir][j] = c[dir][j];
            }
        }
    }
    let report = PruneReport {
        delta,
        groups: k,
        quantile,
        coefficients: m,
        noise_directions: noisy.iter().filter(|n| **n).count(),
        kept,
        directions_kept: directions.iter().filter(|d| **d).count(),
        rank,
        residual_rms_unpruned: full.diagnostics.residual_rms,
    };
    if kept == m {
        // Nothing dropped: the fit itself, not a recomputation of it.
        return Ok((full.clone(), report));
    }
    // W' = W - V_r drop: the complement of the row space is left as it is.
    let mut pruned = rows;
    for (j, row) in pruned.iter_mut().enumerate() {
        for (i, w) in row.iter_mut().enumerate() {
            *w -= (0..rank).map(|dir| basis[i * rank + dir] * drop[dir][j]).sum::<f64>();
        }
    }
    let mut out = full.clone();
    for (j, row) in pruned.iter().enumerate() {
        out.a[j * d_t..(j + 1) * d_t].copy_from_slice(&row[..d_t]);
        if let Some(b) = out.b.as_mut() {
            b[j] = row[d_t];
        }
    }
    let (residual_rms, residual_max) = residuals(eq, &pruned);
    out.diagnostics.residual_rms = residual_rms;
    out.diagnostics.residual_max = residual_max;
    Ok((out, report))
}

/// Per direction `v_i` of `basis`: is `||X v_i||^2` below the jackknife noise energy of the
/// column `X v_i` (over the leave-one-out designs)?
fn noise_dominated(eq: &Equations, leave_out_eq: &[Equations], basis: &[f64], rank: usize) -> Vec<bool> {
    let p = eq.unknowns_per_row();
    let n = eq.rows();
    let project = |x: &[f64]| -> Vec<f64> {
        // n x rank, row-major: X V_r
        let mut out = vec![0.0; n * rank];
        for (r, xr) in x.chunks_exact(p).enumerate() {
            for (i, &xi) in xr.iter().enumerate() {
                for kk in 0..rank {
                    out[r * rank + kk] += xi * basis[i * rank + kk];
                }
            }
        }
        out
    };
    let full = project(eq.design_matrix());
    let loo: Vec<Vec<f64>> = leave_out_eq.iter().map(|e| project(e.design_matrix())).collect();
    let kf = loo.len() as f64;
    (0..rank)
        .map(|kk| {
            let signal: f64 = (0..n).map(|r| full[r * rank + kk].powi(2)).sum();
            let noise: f64 = (0..n)
                .map(|r| {
                    let mean = loo.iter().map(|l| l[r * rank + kk]).sum::<f64>() / kf;
                    (kf - 1.0) / kf * loo.iter().map(|l| (l[r * rank + kk] - mean).powi(2)).sum::<f64>()
                })
                .sum();
            signal < noise
        })
        .collect()
}

/// `(rms, max)` of the entries of `Y - X W`, `W` as [`LinFit::rows`] lays it out.
fn residuals(eq: &Equations, rows: &[Vec<f64>]) -> (f64, f64) {
    let (d_s, p) = (eq.d_s(), eq.unknowns_per_row());
    let (x, y) = (eq.design_matrix(), eq.right_hand_sides());
    let (mut sq, mut max) = (0.0f64, 0.0f64);
    for (xr, yr) in x.chunks_exact(p).zip(y.chunks_exact(d_s)) {
        for (&yj, row) in yr.iter().zip(rows) {
            let r = yj - xr.iter().zip(row).map(|(xk, wk)| xk * wk).sum::<f64>();
            sq += r * r;
            max = max.max(r.abs());
        }
    }
    let n = (eq.rows() * d_s).max(1) as f64;
    ((sq / n).sqrt(), max)
}
