use super::util::Rng;
use crate::criterion::{noise_score, score, snr_logdet_score, snr_score, Criterion};
use crate::fit::{fit_lin, Equations, FitError, LinFitOptions};

/// Equations whose design matrix is exactly `x` (rows of `d_t`), one job, no bias column.
fn equations_of(x: &[f64], d_t: usize) -> Equations {
    let rows = x.len() / d_t;
    let mut eq = Equations::new(1, d_t, false);
    eq.push_job(&vec![0.0; rows], x).unwrap();
    eq
}

#[test]
fn diagonal_design_by_hand() {
    // X = diag(1, 3) stacked: Sigma = X^T X / 2 = diag(0.5, 4.5).
    let eq = equations_of(&[1.0, 0.0, 0.0, 3.0], 2);
    let e = score(&eq, Criterion::MinEig, 1e-10).unwrap();
    assert_eq!((e.rank, e.unknowns), (2, 2));
    assert!((e.value - 0.5).abs() < 1e-14, "{e:?}");
    assert!((e.lambda_min - 0.5).abs() < 1e-14 && (e.lambda_max - 4.5).abs() < 1e-13);
    let d = score(&eq, Criterion::LogDet, 1e-10).unwrap();
    assert!((d.value - (0.5f64 * 4.5).ln()).abs() < 1e-13, "{d:?}");
}

#[test]
fn affine_column_is_part_of_the_design() {
    // One job of H = 2 with d_t = 1: X = [[psi_1, 1], [psi_2, 2]].
    let mut eq = Equations::new(1, 1, true);
    eq.push_job(&[0.0, 0.0], &[2.0, 1.0]).unwrap();
    // X^T X / 2 = [[5, 4], [4, 5]] / 2: eigenvalues 0.5 and 4.5, det 2.25.
    let e = score(&eq, Criterion::MinEig, 1e-10).unwrap();
    assert!((e.value - 0.5).abs() < 1e-13, "{e:?}");
    let d = score(&eq, Criterion::LogDet, 1e-10).unwrap();
    assert!((d.value - 2.25f64.ln()).abs() < 1e-13, "{d:?}");
}

/// det of a symmetric 3 x 3 matrix (row-major).
fn det3(m: &[f64; 9]) -> f64 {
    m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) + m[2] * (m[3] * m[7] - m[4] * m[6])
}

/// Smallest eigenvalue of a symmetric 3 x 3 matrix (row-major), by Smith (1961).
fn min_eig3(m: &[f64; 9]) -> f64 {
    let q = (m[0] + m[4] + m[8]) / 3.0;
    let p1 = m[1] * m[1] + m[2] * m[2] + m[5] * m[5];
    let p2 = (m[0] - q).powi(2) + (m[4] - q).powi(2) + (m[8] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    let mut b = *m;
    for i in 0..3 {
        b[i * 3 + i] -= q;
    }
    let r = (det3(&b) / (p * p * p) / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos()
}

#[test]
fn seeded_golden_matches_the_fit_and_the_determinant() {
    let mut rng = Rng::new(20261213);
    let (rows, d_t) = (7, 3);
    let x = rng.sym_vec(rows * d_t);
    let mut eq = Equations::new(2, d_t, false);
    let y = rng.sym_vec(rows * 2);
    eq.push_job(&y, &x).unwrap();

    let mut sigma = [0.0; 9];
    for r in 0..rows {
        for i in 0..3 {
            for j in 0..3 {
                sigma[i * 3 + j] += x[r * 3 + i] * x[r * 3 + j] / rows as f64;
            }
        }
    }
    let d = score(&eq, Criterion::LogDet, 1e-10).unwrap();
    assert!((d.value - det3(&sigma).ln()).abs() < 1e-12, "{} vs {}", d.value, det3(&sigma).ln());

    // The fit inverts the same Sigma: its reported lambda_min is the E-criterion.
    let fit = fit_lin(&eq, &LinFitOptions::default()).unwrap();
    let e = score(&eq, Criterion::MinEig, 1e-10).unwrap();
    assert!((e.value - fit.diagnostics.lambda_min).abs() <= 1e-14 * fit.diagnostics.lambda_max, "{e:?} vs {:?}", fit.diagnostics);
    assert!((e.lambda_max - fit.diagnostics.lambda_max).abs() <= 1e-12 * e.lambda_max);
    // Independent of faer: the smallest root of the characteristic cubic (Smith's
    // trigonometric formula for a symmetric 3 x 3 matrix).
    assert!((e.value - min_eig3(&sigma)).abs() < 1e-12, "{} vs {}", e.value, min_eig3(&sigma));
    // Golden value of this seeded draw (guards the convention Sigma = X^T X / N, not N - 1).
    assert!((e.value - 0.197_254_451_579).abs() < 1e-10, "lambda_min {}", e.value);
}

#[test]
fn rank_deficient_design_ranks_below_a_full_one() {
    // Second column is twice the first: rank 1 of 2, however large its one eigenvalue.
    let deficient = score(&equations_of(&[10.0, 20.0, 30.0, 60.0], 2), Criterion::LogDet, 1e-10).unwrap();
    let full = score(&equations_of(&[0.1, 0.0, 0.0, 0.1], 2), Criterion::LogDet, 1e-10).unwrap();
    assert!(deficient.rank == 1 && deficient.lambda_min < 1e-20, "{deficient:?}");
    assert_eq!(full.rank, 2);
    assert_eq!(full.cmp_better(&deficient), std::cmp::Ordering::Greater);
    // More rows than needed but N < p: lambda_min is 0 by the fit's convention.
    let under = score(&equations_of(&[1.0, 2.0, 3.0], 3), Criterion::MinEig, 1e-10).unwrap();
    assert_eq!((under.rank, under.lambda_min), (1, 0.0));
}

#[test]
fn bad_inputs_are_errors() {
    let eq = Equations::new(1, 2, false);
    assert_eq!(score(&eq, Criterion::MinEig, 1e-10), Err(FitError::NoEquations));
    let eq = equations_of(&[1.0, 0.0], 2);
    assert!(matches!(score(&eq, Criterion::MinEig, 1.5), Err(FitError::InvalidRcond { .. })));
    assert_eq!(Criterion::parse("logdet"), Some(Criterion::LogDet));
    assert_eq!(Criterion::parse("min-eig").map(Criterion::name), Some("min-eig"));
    assert_eq!(Criterion::parse("det"), None);
}

/// The rows of `x` (3 columns) in the coordinates `G` maps to: `X G^T`.
fn rows_times_gt(x: &[f64], g: &[f64]) -> Vec<f64> {
    x.chunks(3).flat_map(|r| (0..3).map(move |i| (0..3).map(|k| r[k] * g[i * 3 + k]).sum::<f64>())).collect()
}

/// `G M G^T` of 3 x 3 row-major matrices: how a second moment of the rows transforms.
fn congruence(g: &[f64], m: &[f64]) -> Vec<f64> {
    (0..9).map(|ij| (ij / 3, ij % 3)).map(|(i, j)| (0..9).map(|ab| g[i * 3 + ab / 3] * m[ab] * g[j * 3 + ab % 3]).sum()).collect()
}

/// A seeded positive definite 3 x 3 noise covariance, `L L^T + 0.1 I`, row-major.
fn seeded_covariance(rng: &mut Rng) -> [f64; 9] {
    let l = rng.sym_vec(9);
    let mut omega = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            omega[i * 3 + j] = (0..3).map(|k| l[i * 3 + k] * l[j * 3 + k]).sum::<f64>() + if i == j { 0.1 } else { 0.0 };
        }
    }
    omega
}

#[test]
fn snr_is_the_generalised_eigenvalue_and_invariant_under_a_change_of_coordinates() {
    // Sigma = diag(0.5, 4.5) (as above), Omega = diag(0.25, 9): ratios 2 and 0.5.
    let eq = equations_of(&[1.0, 0.0, 0.0, 3.0], 2);
    let s = snr_score(&eq, &[0.25, 0.0, 0.0, 9.0], 1e-10).unwrap();
    assert!((s.value - 0.5).abs() < 1e-12, "{s:?}");
    assert!((s.lambda_min - 0.5).abs() < 1e-12 && s.rank == 2);

    // Seeded: X -> X G^T and Omega -> G Omega G^T leave the value unchanged.
    let mut rng = Rng::new(7);
    let x = rng.sym_vec(12 * 3);
    let omega = seeded_covariance(&mut rng);
    let g = rng.sym_vec(9);
    let (xg, og) = (rows_times_gt(&x, &g), congruence(&g, &omega));
    let before = snr_score(&equations_of(&x, 3), &omega, 1e-10).unwrap();
    let after = snr_score(&equations_of(&xg, 3), &og, 1e-10).unwrap();
    assert!((before.value - after.value).abs() < 1e-9 * before.value, "{before:?} vs {after:?}");
    // ...which lambda_min is not.
    assert!((before.lambda_min - after.lambda_min).abs() > 1e-3 * before.lambda_min);
    assert!(score(&equations_of(&x, 3), Criterion::Snr, 1e-10).is_err());
    assert!(snr_score(&equations_of(&x, 3), &omega[..4], 1e-10).is_err());
}

#[test]
fn policy_score_by_hand_and_invariant_under_a_change_of_coordinates() {
    use crate::criterion::{moment_from_mean_var, policy_score};
    // Sigma = diag(0.5, 4.5); C = diag(1, 0): tr(C Sigma^-1) = 2, value 0.5. C = diag(0, 9):
    // 9 / 4.5 = 2 as well; C = I: 2 + 2/9.
    let eq = equations_of(&[1.0, 0.0, 0.0, 3.0], 2);
    let a = policy_score(&eq, &[1.0, 0.0, 0.0, 0.0], 1e-10).unwrap();
    assert!((a.value - 0.5).abs() < 1e-12 && a.rank == 2, "{a:?}");
    let b = policy_score(&eq, &[0.0, 0.0, 0.0, 9.0], 1e-10).unwrap();
    assert!((b.value - 0.5).abs() < 1e-12, "{b:?}");
    let i = policy_score(&eq, &[1.0, 0.0, 0.0, 1.0], 1e-10).unwrap();
    assert!((i.value - 1.0 / (2.0 + 2.0 / 9.0)).abs() < 1e-12, "{i:?}");
    // Without a moment, score() is the C = I limit.
    let s = crate::criterion::score_singular_values(&[3.0, 1.0], 2, 2, Criterion::Policy, 1e-10);
    assert!((s.value - i.value).abs() < 1e-12, "{s:?}");
    assert!(score(&eq, Criterion::Policy, 1e-10).is_err());
    assert!(policy_score(&eq, &[1.0, 0.0, 0.0], 1e-10).is_err());
    assert!(policy_score(&eq, &[-1.0, 0.0, 0.0, -1.0], 1e-10).is_err());
    assert_eq!(Criterion::parse("policy").map(Criterion::name), Some("policy"));

    // Seeded: X -> X G^T and C -> G C G^T leave the value unchanged, as does the fit's
    // own affine design with a moment built from means and variances.
    let mut rng = Rng::new(11);
    let x = rng.sym_vec(12 * 3);
    let mean = [0.3, -1.0];
    let var = [0.5, 2.0];
    let c = moment_from_mean_var(&mean, &var, true).unwrap();
    assert_eq!(c, vec![0.59, -0.3, 0.3, -0.3, 3.0, -1.0, 0.3, -1.0, 1.0]);
    let g = rng.sym_vec(9);
    let (xg, cg) = (rows_times_gt(&x, &g), congruence(&g, &c));
    let before = policy_score(&equations_of(&x, 3), &c, 1e-10).unwrap();
    let after = policy_score(&equations_of(&xg, 3), &cg, 1e-10).unwrap();
    assert!((before.value - after.value).abs() < 1e-9 * before.value, "{before:?} vs {after:?}");
    assert!(moment_from_mean_var(&mean, &[0.5, -1.0], false).is_err());
    assert!(moment_from_mean_var(&mean, &[0.5], false).is_err());
}

#[test]
fn snr_logdet_sums_ln_1p_of_the_generalised_eigenvalues_and_ignores_a_direction_below_the_noise() {
    // Sigma = diag(0.5, 4.5), Omega = diag(0.25, 9): generalised eigenvalues 2 and 0.5.
    let eq = equations_of(&[1.0, 0.0, 0.0, 3.0], 2);
    let s = snr_logdet_score(&eq, &[0.25, 0.0, 0.0, 9.0], 1e-10).unwrap();
    assert!((s.value - (3.0f64.ln() + 1.5f64.ln())).abs() < 1e-12, "{s:?}");
    assert_eq!(s.rank, 2);
    assert!((snr_score(&eq, &[0.25, 0.0, 0.0, 9.0], 1e-10).unwrap().value - 0.5).abs() < 1e-12);

    // Two designs that differ only in a direction far below its noise (g = 1e-6 vs 4e-6):
    // snr (the worst direction) prefers the second by 4x, snr-logdet sees ~3e-6 of
    // difference, while a 2x gain in the well-excited direction dominates it.
    let omega = [1.0, 0.0, 0.0, 1.0];
    let a = equations_of(&[4.0, 0.0, 0.0, 1e-3 * 2f64.sqrt()], 2); // g = (8, 1e-6)
    let b = equations_of(&[4.0, 0.0, 0.0, 2e-3 * 2f64.sqrt()], 2); // g = (8, 4e-6)
    let c = equations_of(&[4.0 * 2f64.sqrt(), 0.0, 0.0, 1e-3 * 2f64.sqrt()], 2); // g = (16, 1e-6)
    let (sa, sb, sc) = (snr_score(&a, &omega, 1e-10).unwrap(), snr_score(&b, &omega, 1e-10).unwrap(), snr_score(&c, &omega, 1e-10).unwrap());
    assert!((sb.value / sa.value - 4.0).abs() < 1e-6 && (sc.value / sa.value - 1.0).abs() < 1e-6, "{sa:?} {sb:?} {sc:?}");
    let (la, lb, lc) = (snr_logdet_score(&a, &omega, 1e-10).unwrap(), snr_logdet_score(&b, &omega, 1e-10).unwrap(), snr_logdet_score(&c, &omega, 1e-10).unwrap());
    assert!((lb.value - la.value - 3e-6).abs() < 1e-9, "{la:?} {lb:?}");
    assert!((lc.value - la.value - (17.0f64 / 9.0).ln()).abs() < 1e-9, "{la:?} {lc:?}");

    // Invariant under X -> X G^T, Omega -> G Omega G^T, like snr.
    let mut rng = Rng::new(11);
    let x = rng.sym_vec(12 * 3);
    let om = seeded_covariance(&mut rng);
    let g = rng.sym_vec(9);
    let before = snr_logdet_score(&equations_of(&x, 3), &om, 1e-10).unwrap();
    let after = snr_logdet_score(&equations_of(&rows_times_gt(&x, &g), 3), &congruence(&g, &om), 1e-10).unwrap();
    assert!((before.value - after.value).abs() < 1e-9 * before.value.abs().max(1.0), "{before:?} vs {after:?}");
    // Without noise it is refused by `score`, as snr is.
    assert!(score(&equations_of(&x, 3), Criterion::SnrLogDet, 1e-10).is_err());
    // noise_score dispatches to the same values, and refuses a criterion without noise.
    assert_eq!(noise_score(&equations_of(&x, 3), Criterion::SnrLogDet, &om, 1e-10).unwrap(), before);
    assert_eq!(noise_score(&equations_of(&x, 3), Criterion::Snr, &om, 1e-10).unwrap(), snr_score(&equations_of(&x, 3), &om, 1e-10).unwrap());
    assert!(noise_score(&equations_of(&x, 3), Criterion::LogDet, &om, 1e-10).is_err());
    assert_eq!(Criterion::parse("snr-logdet"), Some(Criterion::SnrLogDet));
    assert_eq!(Criterion::SnrLogDet.name(), "snr-logdet");
    assert!(Criterion::SnrLogDet.needs_noise() && Criterion::Snr.needs_noise() && !Criterion::Policy.needs_noise());
}

#[test]
fn a_compressed_stack_scores_as_the_full_equations_for_every_criterion() {
    use crate::criterion::{policy_score, CompressedDesign};
    let mut rng = Rng::new(20261221);
    let d_t = 3;
    // Five jobs of 4 rows; the last column of the first two jobs is zero, so the first
    // stacks are rank-deficient and the rank must come out as the full equations' rank.
    let jobs: Vec<Vec<f64>> = (0..5)
        .map(|j| (0..4 * d_t).map(|k| if j < 2 && k % d_t == d_t - 1 { 0.0 } else { rng.sym() }).collect())
        .collect();
    let noise = seeded_covariance(&mut rng);
    let moment = seeded_covariance(&mut rng);
    let mut stack = CompressedDesign::empty(d_t);
    let mut all: Vec<f64> = Vec::new();
    for (j, x) in jobs.iter().enumerate() {
        let rows = CompressedDesign::from_rows(x, d_t).unwrap();
        stack = stack.stacked(&rows).unwrap();
        all.extend_from_slice(x);
        let eq = equations_of(&all, d_t);
        assert_eq!(stack.equations(), eq.rows());
        for c in [Criterion::MinEig, Criterion::LogDet, Criterion::Snr, Criterion::SnrLogDet, Criterion::Policy] {
            let full = match c {
                Criterion::Snr | Criterion::SnrLogDet => noise_score(&eq, c, &noise, 1e-10).unwrap(),
                Criterion::Policy => policy_score(&eq, &moment, 1e-10).unwrap(),
                _ => score(&eq, c, 1e-10).unwrap(),
            };
            let got = stack.score(c, Some(&noise), Some(&moment), 1e-10).unwrap();
            assert_eq!((got.rank, got.unknowns), (full.rank, full.unknowns), "job {j} {c:?}");
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-10 * (1.0 + b.abs());
            assert!(close(got.value, full.value) && close(got.lambda_max, full.lambda_max), "job {j} {c:?}: {got:?} vs {full:?}");
            assert!(close(got.lambda_min, full.lambda_min) || full.rank < d_t, "job {j} {c:?}: {got:?} vs {full:?}");
        }
        // Compressing changes the rows kept, not the design.
        let before = stack.score(Criterion::LogDet, None, None, 1e-10).unwrap();
        stack.compress();
        let after = stack.score(Criterion::LogDet, None, None, 1e-10).unwrap();
        assert_eq!(before.rank, after.rank, "job {j}");
        assert!((before.value - after.value).abs() <= 1e-10 * (1.0 + before.value.abs()), "job {j}: {before:?} vs {after:?}");
    }
    assert_eq!(stack.equations(), 20);
    // The ranks seen: 2 after the first two jobs, 3 after the third.
    assert_eq!(CompressedDesign::from_rows(&all[..8 * d_t], d_t).unwrap().score(Criterion::MinEig, None, None, 1e-10).unwrap().rank, 2);
    assert_eq!(stack.score(Criterion::MinEig, None, None, 1e-10).unwrap().rank, 3);
    // Misuse is an error, not a score.
    assert!(stack.score(Criterion::Snr, None, None, 1e-10).is_err());
    assert!(stack.score(Criterion::Policy, None, None, 1e-10).is_err());
    assert!(CompressedDesign::empty(3).score(Criterion::MinEig, None, None, 1e-10).is_err());
    assert!(CompressedDesign::from_rows(&[1.0, 2.0], 3).is_err());
    assert!(CompressedDesign::from_rows(&[1.0, f64::NAN, 0.0], 3).is_err());
    assert!(stack.stacked(&CompressedDesign::empty(2)).is_err());
}
