//! The source twin: choosing the ridge of a LUMOS-LIN fit without target episodes.
//!
//! The ridge that transfers best depends on how weakly the calibration's open-loop actions
//! excite each direction and on how much the policy's own states move along it, which no
//! residual of the target calibration shows (docs/CALIBRATION.md). The source task itself
//! shows it: calibrated against itself with the same action sequences and the same number
//! of rollouts (the *twin*, free samples), its undo map's truth is the identity, and
//! π_S∘Û can be run on it for every candidate ridge. For a target that is an isometry of
//! the source (a rotation) the twin's equations have exactly the target's distribution
//! and the penalty is the same; for a scaled isometry (the Fusion sensors, `FᵀF = c I`)
//! the twin's ridge `λ` corresponds to the target's `c λ`, and `c` is the ratio of the two
//! designs' feature energies ([`ridge_scale`]). Nothing here reads a ground truth.
//!
//! * [`ridge_scale`]: `c`, from the two sets of equations.
//! * [`choose`]: the candidate whose score, averaged with its neighbours on the ridge grid,
//!   is largest.
//! * [`DEFAULT_TWIN_RIDGES`]: the grid (half decades, and 0).

use crate::fit::Equations;

/// Candidate ridges of the twin, in the twin's (source) units: 0, then half decades from
/// 1e-4 to 10, which brackets every ridge that transferred best on the built-in tasks
/// (0 to 1).
pub const DEFAULT_TWIN_RIDGES: [f64; 12] = [0.0, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0];

/// Errors of [`ridge_scale`] and [`choose`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TwinError {
    /// The two sets of equations do not describe the same design.
    #[error("twin equations do not match the target's: {0}")]
    Mismatch(String),
    /// A design has no feature energy left once the bias column is projected out.
    #[error("the {which} design has no feature energy (all feature sums are proportional to h)")]
    NoEnergy {
        /// `target` or `twin`.
        which: &'static str,
    },
    /// No candidates, or a score is not finite.
    #[error("twin scores: {0}")]
    Scores(String),
}

/// `‖P⊥ X_feat‖_F²`: the energy of the design's feature columns after the bias column `h`
/// (affine mode) is projected out of them. Offsets of the target's sensors (`h c`) lie in
/// the span of that column, so they do not count.
pub fn feature_energy(eq: &Equations) -> f64 {
    let (n, p, d) = (eq.rows(), eq.unknowns_per_row(), eq.d_t());
    let x = eq.design_matrix();
    let h: Option<Vec<f64>> = eq.affine().then(|| (0..n).map(|i| x[i * p + d]).collect());
    let hh: f64 = h.as_ref().map_or(0.0, |h| h.iter().map(|v| v * v).sum());
    let mut energy = 0.0;
    for j in 0..d {
        let mut col_sq = 0.0;
        let mut dot = 0.0;
        for i in 0..n {
            let v = x[i * p + j];
            col_sq += v * v;
            if let Some(h) = &h {
                dot += v * h[i];
            }
        }
        energy += if hh > 0.0 { col_sq - dot * dot / hh } else { col_sq };
    }
    energy.max(0.0)
}

/// The factor `c` that turns a ridge chosen on the twin into the target's ridge:
/// `feature_energy(target) / feature_energy(twin)`. Exact in distribution for targets
/// `φ_T = F φ_S + o` with `FᵀF = c I` (rotations: 1; the Fusion sensors: `Σ w_j²`), an
/// approximation otherwise.
pub fn ridge_scale(target: &Equations, twin: &Equations) -> Result<f64, TwinError> {
    if target.d_s() != twin.d_s() || target.rows() != twin.rows() || target.affine() != twin.affine() || target.jobs() != twin.jobs() {
        return Err(TwinError::Mismatch(format!(
            "target {} rows x d_s {} (affine {}, {} jobs), twin {} rows x d_s {} (affine {}, {} jobs)",
            target.rows(),
            target.d_s(),
            target.affine(),
            target.jobs(),
            twin.rows(),
            twin.d_s(),
            twin.affine(),
            twin.jobs()
        )));
    }
    let (et, ew) = (feature_energy(target), feature_energy(twin));
    if !(et.is_finite() && et > 0.0) {
        return Err(TwinError::NoEnergy { which: "target" });
    }
    if !(ew.is_finite() && ew > 0.0) {
        return Err(TwinError::NoEnergy { which: "twin" });
    }
    Ok(et / ew)
}

/// The index of the candidate to use and every candidate's smoothed score: each score
/// averaged with its neighbours on the grid (the grid's order), since one candidate's
/// closed-loop return is a noisy estimate of a curve that is smooth in `log λ`. Ties go
/// to the earlier (smaller) candidate.
pub fn choose(scores: &[f64]) -> Result<(usize, Vec<f64>), TwinError> {
    if scores.is_empty() {
        return Err(TwinError::Scores("no candidates".into()));
    }
    if let Some((i, s)) = scores.iter().enumerate().find(|(_, s)| !s.is_finite()) {
        return Err(TwinError::Scores(format!("candidate {i} scored {s}")));
    }
    let n = scores.len();
    let smoothed: Vec<f64> = (0..n)
        .map(|i| {
            let lo = i.saturating_sub(1);
            let hi = (i + 1).min(n - 1);
            scores[lo..=hi].iter().sum::<f64>() / (hi - lo + 1) as f64
        })
        .collect();
    let mut best = 0;
    for (i, &s) in smoothed.iter().enumerate() {
        if s > smoothed[best] {
            best = i;
        }
    }
    Ok((best, smoothed))
}
