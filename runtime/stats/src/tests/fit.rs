use super::util::{matmul, max_abs_diff, random_feature_sums, solve, transpose, Rng};
use crate::fit::{
    fit_lin, lift, lift_into, undo_error_max, Equations, FitDiagnostics, FitError, LinFit,
    LinFitOptions,
};

fn opts(affine: bool) -> LinFitOptions {
    LinFitOptions {
        affine,
        ..LinFitOptions::default()
    }
}

/// Source sums `psi_S = psi_T A^T (+ h b)` for target sums `psi_t` (H x d_t).
fn source_sums(psi_t: &[f64], a: &[f64], b: Option<&[f64]>, d_s: usize, d_t: usize) -> Vec<f64> {
    let h_len = psi_t.len() / d_t;
    let mut psi_s = matmul(psi_t, &transpose(a, d_s, d_t), h_len, d_t, d_s);
    if let Some(b) = b {
        for h in 0..h_len {
            for i in 0..d_s {
                psi_s[h * d_s + i] += (h + 1) as f64 * b[i];
            }
        }
    }
    psi_s
}


#[test]
fn recovers_a_linear_map_exactly() {
    let (d_s, d_t, h_len) = (4, 5, 12);
    let mut rng = Rng::new(1);
    let a = rng.sym_vec(d_s * d_t);
    let psi_t = random_feature_sums(&mut rng, h_len, d_t);
    let mut eq = Equations::new(d_s, d_t, false);
    eq.push_job(&source_sums(&psi_t, &a, None, d_s, d_t), &psi_t)
        .unwrap();
    let fit = fit_lin(&eq, &opts(false)).unwrap();
    assert!(max_abs_diff(&fit.a, &a) < 1e-9, "{:?}", fit.a);
    assert!(fit.b.is_none());
    let d = &fit.diagnostics;
    assert_eq!(
        (d.equations, d.jobs, d.unknowns_per_row, d.rank),
        (12, 1, 5, 5)
    );
    assert!(!d.underdetermined);
    assert!(d.condition_number.is_finite() && d.condition_number >= 1.0);
    assert!(d.residual_max < 1e-10 && d.residual_rms <= d.residual_max);
    let e = undo_error_max(&fit.a, None, &a, None, &fit).unwrap();
    assert!(e.max_abs < 1e-9);
    assert!((e.max_abs - e.max_abs_identifiable).abs() < 1e-12);
}

#[test]
fn recovers_an_affine_map_from_stacked_jobs() {
    // Per job H = 4 < d_t + 1: only the stacked system is determined.
    let (d_s, d_t, h_len, jobs) = (3, 5, 4, 3);
    let mut rng = Rng::new(2);
    let a = rng.sym_vec(d_s * d_t);
    let b = rng.sym_vec(d_s);
    let mut eq = Equations::new(d_s, d_t, true);
    for _ in 0..jobs {
        let psi_t = random_feature_sums(&mut rng, h_len, d_t);
        eq.push_job(&source_sums(&psi_t, &a, Some(&b), d_s, d_t), &psi_t)
            .unwrap();
    }
    assert_eq!((eq.rows(), eq.jobs(), eq.unknowns_per_row()), (12, 3, 6));
    let fit = fit_lin(&eq, &opts(true)).unwrap();
    assert!(max_abs_diff(&fit.a, &a) < 1e-9);
    assert!(max_abs_diff(fit.b.as_ref().unwrap(), &b) < 1e-9);
    assert_eq!(fit.diagnostics.rank, 6);
    let e = undo_error_max(&fit.a, fit.b.as_deref(), &a, Some(&b), &fit).unwrap();
    assert!(e.max_abs < 1e-9 && e.max_abs_identifiable < 1e-9);

    // The bias enters max_abs: compare against a truth without one.
    let e = undo_error_max(&fit.a, fit.b.as_deref(), &a, None, &fit).unwrap();
    let b_max = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!((e.max_abs - b_max).abs() < 1e-9);
    assert!(
        (e.max_abs - e.max_abs_identifiable).abs() < 1e-9,
        "full rank: P = I"
    );
}

#[test]
fn error_shrinks_like_one_over_sqrt_n() {
    let (d_s, d_t, h_len, sigma) = (3, 4, 30, 0.1);
    let mean_error = |n: f64| {
        let mut total = 0.0;
        let seeds = 200;
        for seed in 0..seeds {
            let mut rng = Rng::new(1000 + seed);
            let a = rng.sym_vec(d_s * d_t);
            // Independent rows keep X well conditioned, so the error stays in its linear regime.
            let psi_t = rng.sym_vec(h_len * d_t);
            let psi_s = source_sums(&psi_t, &a, None, d_s, d_t);
            // Independent noise for each n: a different stream for the same problem.
            let mut noise = Rng::new(seed * 7919 + n as u64);
            let noisy: Vec<f64> = psi_t
                .iter()
                .map(|x| x + sigma / n.sqrt() * noise.normal())
                .collect();
            let mut eq = Equations::new(d_s, d_t, false);
            eq.push_job(&psi_s, &noisy).unwrap();
            let fit = fit_lin(&eq, &opts(false)).unwrap();
            total += fit
                .a
                .iter()
                .zip(&a)
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f64>()
                .sqrt();
        }
        total / seeds as f64
    };
    let (e1, e16) = (mean_error(100.0), mean_error(1600.0));
    let ratio = e1 / e16;
    println!("mean error at n: {e1:.6e}, at 16n: {e16:.6e}, ratio {ratio:.3}");
    assert!(
        (3.2..5.0).contains(&ratio),
        "error at n: {e1}, at 16n: {e16}, ratio {ratio}"
    );
}

/// Fusion-like target: each of `d_s` source coordinates seen by 3 sensors
/// `x^(j) = w_j x + c_j` with `sum w = 1`, `sum c = 0`, so summing the sensors undoes it.
struct Fusion {
    d_s: usize,
    d_t: usize,
    w: Vec<f64>, // d_t x d_s
    c: Vec<f64>, // d_t
    a_star: Vec<f64>,
}

fn fusion(d_s: usize) -> Fusion {
    let (weights, offsets) = ([0.2, 0.3, 0.5], [0.4, -1.0, 0.6]);
    let d_t = 3 * d_s;
    let (mut w, mut c, mut a_star) = (vec![0.0; d_t * d_s], vec![0.0; d_t], vec![0.0; d_s * d_t]);
    for i in 0..d_s {
        for j in 0..3 {
            w[(3 * i + j) * d_s + i] = weights[j];
            c[3 * i + j] = offsets[j];
            a_star[i * d_t + 3 * i + j] = 1.0;
        }
    }
    Fusion {
        d_s,
        d_t,
        w,
        c,
        a_star,
    }
}

impl Fusion {
    fn target(&self, phi_s: &[f64], with_offset: bool) -> Vec<f64> {
        let mut t = matmul(&self.w, phi_s, self.d_t, self.d_s, 1);
        if with_offset {
            t.iter_mut().zip(&self.c).for_each(|(x, c)| *x += c);
        }
        t
    }

    /// (source sums, target sums) of one job of `h_len` random steps.
    fn job(&self, rng: &mut Rng, h_len: usize, with_offset: bool) -> (Vec<f64>, Vec<f64>) {
        let psi_s = random_feature_sums(rng, h_len, self.d_s);
        let mut psi_t = matmul(
            &psi_s,
            &transpose(&self.w, self.d_t, self.d_s),
            h_len,
            self.d_s,
            self.d_t,
        );
        if with_offset {
            for h in 0..h_len {
                for k in 0..self.d_t {
                    psi_t[h * self.d_t + k] += (h + 1) as f64 * self.c[k];
                }
            }
        }
        (psi_s, psi_t)
    }
}

fn check_rank_deficient(affine: bool) {
    let f = fusion(3);
    let mut rng = Rng::new(if affine { 4 } else { 3 });
    let mut eq = Equations::new(f.d_s, f.d_t, affine);
    let jobs: Vec<_> = (0..2).map(|_| f.job(&mut rng, 8, affine)).collect();
    for (s, t) in &jobs {
        eq.push_job(s, t).unwrap();
    }
    let fit = fit_lin(&eq, &opts(affine)).unwrap();
    let d = &fit.diagnostics;
    assert_eq!(
        d.rank,
        f.d_s + usize::from(affine),
        "{:?}",
        d.singular_values
    );
    assert!(d.condition_number.is_infinite());
    assert!(d.lambda_min < 1e-20 * d.lambda_max);
    assert!(d.residual_max < 1e-9);

    // Lifted outputs are exact on the data ...
    for (psi_s, psi_t) in &jobs {
        for (h, (row_s, row_t)) in psi_s.chunks(f.d_s).zip(psi_t.chunks(f.d_t)).enumerate() {
            let mut lifted = lift(&fit.a, None, row_t).unwrap();
            if let Some(b) = &fit.b {
                lifted
                    .iter_mut()
                    .zip(b)
                    .for_each(|(x, b)| *x += (h + 1) as f64 * b);
            }
            assert!(max_abs_diff(&lifted, row_s) < 1e-9);
        }
    }
    // ... and on fresh per-step observations from the same sensor model.
    for _ in 0..5 {
        let phi_s = rng.sym_vec(f.d_s);
        let lifted = fit.lift(&f.target(&phi_s, affine)).unwrap();
        assert!(max_abs_diff(&lifted, &phi_s) < 1e-9);
    }

    // The minimum-norm answer is not the sensor sum, but differs only where the data is blind.
    let b_star = affine.then(|| vec![0.0; f.d_s]);
    let e = undo_error_max(&fit.a, fit.b.as_deref(), &f.a_star, b_star.as_deref(), &fit).unwrap();
    assert!(e.max_abs > 0.2, "{e:?}");
    assert!(e.max_abs_identifiable < 1e-9, "{e:?}");
}

#[test]
fn rank_deficient_fusion_design_linear() {
    check_rank_deficient(false);
}

#[test]
fn rank_deficient_fusion_design_affine() {
    check_rank_deficient(true);
}

#[test]
fn row_space_projector_is_an_orthogonal_projector() {
    let f = fusion(2);
    let mut rng = Rng::new(5);
    let mut eq = Equations::new(f.d_s, f.d_t, false);
    let (s, t) = f.job(&mut rng, 6, false);
    eq.push_job(&s, &t).unwrap();
    let rs = fit_lin(&eq, &opts(false)).unwrap().row_space;
    assert_eq!((rs.dim(), rs.rank(), rs.basis().len()), (6, 2, 12));
    let p = rs.projector();
    assert!(max_abs_diff(&matmul(&p, &p, 6, 6, 6), &p) < 1e-12);
    assert!(max_abs_diff(&p, &transpose(&p, 6, 6)) < 1e-12);
    // A sensor-space vector orthogonal to every row of W^T is invisible.
    let blind = [0.3, -0.2, 0.0, 0.0, 0.0, 0.0];
    assert!(rs.project(&blind).unwrap().iter().all(|v| v.abs() < 1e-12));
    assert!(rs.project(&[1.0]).is_err());
}

#[test]
fn ridge_matches_regularised_normal_equations() {
    let (d_s, d_t, h_len, ridge) = (2, 4, 9, 0.7);
    let mut rng = Rng::new(6);
    let psi_t = random_feature_sums(&mut rng, h_len, d_t);
    let psi_s = rng.sym_vec(h_len * d_s);
    let mut eq = Equations::new(d_s, d_t, false);
    eq.push_job(&psi_s, &psi_t).unwrap();
    let fit = fit_lin(
        &eq,
        &LinFitOptions {
            ridge,
            ..opts(false)
        },
    )
    .unwrap();

    let xt = transpose(&psi_t, h_len, d_t);
    let mut gram = matmul(&xt, &psi_t, d_t, h_len, d_t);
    for i in 0..d_t {
        gram[i * d_t + i] += ridge;
    }
    let w = solve(&gram, &matmul(&xt, &psi_s, d_t, h_len, d_s), d_t, d_s);
    assert!(max_abs_diff(&fit.a, &transpose(&w, d_t, d_s)) < 1e-10);
    assert_eq!(fit.diagnostics.ridge, ridge);

    // Ridge on a rank-deficient design is fine too, and shrinks the solution.
    let f = fusion(2);
    let mut eq = Equations::new(f.d_s, f.d_t, false);
    let (s, t) = f.job(&mut rng, 5, false);
    eq.push_job(&s, &t).unwrap();
    let norm = |fit: &LinFit| fit.a.iter().map(|x| x * x).sum::<f64>();
    let plain = fit_lin(&eq, &opts(false)).unwrap();
    let ridged = fit_lin(
        &eq,
        &LinFitOptions {
            ridge: 1.0,
            ..opts(false)
        },
    )
    .unwrap();
    assert!(ridged.a.iter().all(|x| x.is_finite()));
    assert!(norm(&ridged) < norm(&plain));
}

/// `free_bias`: the normal equations with the bias's diagonal entry left at 0,
/// `(XᵀX + λ diag(1, …, 1, 0)) W = XᵀY`; a penalised bias differs.
#[test]
fn free_bias_matches_normal_equations_with_an_unpenalised_bias() {
    let (d_s, d_t, h_len, ridge) = (3, 4, 12, 2.5);
    let mut rng = Rng::new(16);
    let psi_t = random_feature_sums(&mut rng, h_len, d_t);
    // Source sums with a large per-step offset, as the rotated tasks' angles give.
    let psi_s: Vec<f64> = (0..h_len * d_s).map(|k| rng.sym() + 3.0 * (k / d_s + 1) as f64).collect();
    let mut eq = Equations::new(d_s, d_t, true);
    eq.push_job(&psi_s, &psi_t).unwrap();
    let p = d_t + 1;
    let x: Vec<f64> = (0..h_len).flat_map(|t| psi_t[t * d_t..(t + 1) * d_t].iter().copied().chain([(t + 1) as f64])).collect();
    let xt = transpose(&x, h_len, p);
    let normal = |bias_penalty: f64| {
        let mut gram = matmul(&xt, &x, p, h_len, p);
        for i in 0..d_t {
            gram[i * p + i] += ridge;
        }
        gram[d_t * p + d_t] += bias_penalty;
        solve(&gram, &matmul(&xt, &psi_s, p, h_len, d_s), p, d_s)
    };
    let as_w = |fit: &LinFit| -> Vec<f64> {
        (0..p).flat_map(|j| (0..d_s).map(move |i| (i, j))).map(|(i, j)| if j < d_t { fit.a[i * d_t + j] } else { fit.b.as_ref().unwrap()[i] }).collect()
    };
    let free = fit_lin(&eq, &LinFitOptions { ridge, free_bias: true, ..opts(true) }).unwrap();
    let diff = max_abs_diff(&as_w(&free), &normal(0.0));
    assert!(diff < 1e-8, "free bias vs normal equations: {diff}");
    let penalised = fit_lin(&eq, &LinFitOptions { ridge, ..opts(true) }).unwrap();
    assert!(max_abs_diff(&as_w(&penalised), &normal(ridge)) < 1e-8);
    assert!(max_abs_diff(&as_w(&penalised), &as_w(&free)) > 1e-3);
    // Without a ridge or a bias the flag changes nothing.
    let plain = fit_lin(&eq, &opts(true)).unwrap();
    let plain_free = fit_lin(&eq, &LinFitOptions { free_bias: true, ..opts(true) }).unwrap();
    assert_eq!(plain.a, plain_free.a);
}

#[test]
fn underdetermined_system_gives_the_minimum_norm_exact_fit() {
    let (d_s, d_t, h_len) = (2, 5, 3);
    let mut rng = Rng::new(7);
    let psi_t = random_feature_sums(&mut rng, h_len, d_t);
    let psi_s = rng.sym_vec(h_len * d_s);
    let mut eq = Equations::new(d_s, d_t, false);
    eq.push_job(&psi_s, &psi_t).unwrap();
    let fit = fit_lin(&eq, &opts(false)).unwrap();
    let d = &fit.diagnostics;
    assert!(d.underdetermined);
    assert_eq!((d.rank, d.singular_values.len(), d.lambda_min), (3, 3, 0.0));
    assert!(d.condition_number.is_infinite());
    assert!(d.residual_max < 1e-10);
    // Minimum norm: every row of A lies in the row space of X.
    for row in fit.a.chunks(d_t) {
        assert!(max_abs_diff(&fit.row_space.project(row).unwrap(), row) < 1e-12);
    }
}

#[test]
fn diagnostics_of_a_known_design() {
    // X = diag(3, 1), N = 2: Sigma = diag(4.5, 0.5).
    let mut eq = Equations::new(1, 2, false);
    eq.push_job(&[1.0, 2.0], &[3.0, 0.0, 0.0, 1.0]).unwrap();
    let fit = fit_lin(&eq, &opts(false)).unwrap();
    let d = &fit.diagnostics;
    assert!((d.lambda_max - 4.5).abs() < 1e-14 && (d.lambda_min - 0.5).abs() < 1e-14);
    assert!((d.condition_number - 9.0).abs() < 1e-12);
    assert!(max_abs_diff(&fit.a, &[1.0 / 3.0, 2.0]) < 1e-15);

    // rcond above 1/3 drops the second singular value.
    let cut = fit_lin(
        &eq,
        &LinFitOptions {
            rcond: 0.5,
            ..opts(false)
        },
    )
    .unwrap();
    assert_eq!(cut.diagnostics.rank, 1);
    assert!(max_abs_diff(&cut.a, &[1.0 / 3.0, 0.0]) < 1e-15);
}

#[test]
fn diagnostics_serde_keeps_infinite_condition_number() {
    let f = fusion(2);
    let mut eq = Equations::new(f.d_s, f.d_t, false);
    let (s, t) = f.job(&mut Rng::new(8), 5, false);
    eq.push_job(&s, &t).unwrap();
    let d = fit_lin(&eq, &opts(false)).unwrap().diagnostics;
    let json = serde_json::to_string(&d).unwrap();
    assert!(json.contains(r#""condition_number":"inf""#), "{json}");
    let back: FitDiagnostics = serde_json::from_str(&json).unwrap();
    assert_eq!(back, d);
    let bad = json.replace(
        r#""condition_number":"inf""#,
        r#""condition_number":"huge""#,
    );
    assert!(serde_json::from_str::<FitDiagnostics>(&bad).is_err());
}

/// Pins the numbers of one seeded, noisy affine problem: a change of algorithm (or of
/// faer's SVD beyond rounding) shows up here.
#[test]
fn golden_affine_fit() {
    let (d_s, d_t, h_len) = (2, 3, 7);
    let mut rng = Rng::new(20240611);
    let a = rng.sym_vec(d_s * d_t);
    let b = rng.sym_vec(d_s);
    let psi_t = random_feature_sums(&mut rng, h_len, d_t);
    let mut psi_s = source_sums(&psi_t, &a, Some(&b), d_s, d_t);
    psi_s.iter_mut().for_each(|x| *x += 0.01 * rng.normal());
    let mut eq = Equations::new(d_s, d_t, true);
    eq.push_job(&psi_s, &psi_t).unwrap();
    let fit = fit_lin(&eq, &opts(true)).unwrap();
    // The pinned answer must itself be near the truth, or pinning it proves nothing.
    assert!(max_abs_diff(&fit.a, &a) < 0.1 && max_abs_diff(fit.b.as_ref().unwrap(), &b) < 0.1);
    let d = &fit.diagnostics;
    let got: Vec<f64> = fit
        .a
        .iter()
        .chain(fit.b.as_ref().unwrap())
        .copied()
        .chain([d.lambda_min, d.lambda_max, d.residual_rms, d.residual_max])
        .collect();
    println!("golden: {got:?}");
    let expected = GOLDEN;
    assert_eq!(got.len(), expected.len());
    for (i, (g, e)) in got.iter().zip(expected).enumerate() {
        assert!(
            (g - e).abs() <= 1e-12 * e.abs().max(1.0),
            "entry {i}: got {g:.17e}, expected {e:.17e}"
        );
    }
}

/// A (2 x 3, row-major), b (2), lambda_min, lambda_max, residual_rms, residual_max.
const GOLDEN: [f64; 12] = [
    0.8395758304212574,
    0.011924381011691918,
    0.6206531012547448,
    0.5072543927986936,
    0.35005997512533427,
    0.36897251869092845,
    -0.22966021915311596,
    0.7284399007981486,
    0.07749656051947772,
    21.225102743636096,
    0.008252027713999657,
    0.0152965535547189,
];

#[test]
fn push_job_errors_leave_equations_unchanged() {
    let mut eq = Equations::new(2, 3, false);
    eq.push_job(&[1.0, 2.0], &[1.0, 0.0, 0.0]).unwrap();
    let before = eq.clone();
    let cases: Vec<(Vec<f64>, Vec<f64>, FitError)> = vec![
        (
            vec![1.0; 3],
            vec![1.0; 3],
            FitError::RaggedRows {
                what: "source_psi",
                len: 3,
                row_len: 2,
            },
        ),
        (
            vec![1.0; 2],
            vec![1.0; 4],
            FitError::RaggedRows {
                what: "target_psi",
                len: 4,
                row_len: 3,
            },
        ),
        (
            vec![1.0; 4],
            vec![1.0; 3],
            FitError::HorizonMismatch {
                source_rows: 2,
                target_rows: 1,
            },
        ),
        (vec![], vec![], FitError::EmptyJob),
        (
            vec![1.0, f64::NAN],
            vec![1.0; 3],
            FitError::NonFinite {
                what: "source_psi",
                index: 1,
            },
        ),
        (
            vec![1.0; 2],
            vec![1.0, 1.0, f64::INFINITY],
            FitError::NonFinite {
                what: "target_psi",
                index: 2,
            },
        ),
    ];
    for (s, t, expected) in cases {
        assert_eq!(eq.push_job(&s, &t).unwrap_err(), expected);
        assert_eq!(eq, before);
    }
    assert_eq!(
        FitError::HorizonMismatch {
            source_rows: 2,
            target_rows: 1
        }
        .to_string(),
        "source_psi has 2 rows but target_psi has 1"
    );
    assert_eq!(
        Equations::new(0, 3, false).push_job(&[], &[]).unwrap_err(),
        FitError::ZeroDimension { d_s: 0, d_t: 3 }
    );
}

#[test]
fn fit_option_errors() {
    let mut eq = Equations::new(1, 1, false);
    assert_eq!(
        fit_lin(&eq, &opts(false)).unwrap_err(),
        FitError::NoEquations
    );
    eq.push_job(&[1.0], &[1.0]).unwrap();
    assert_eq!(
        fit_lin(&eq, &opts(true)).unwrap_err(),
        FitError::AffineMismatch {
            options: true,
            equations: false
        }
    );
    for ridge in [-1e-3, f64::NAN, f64::INFINITY] {
        let err = fit_lin(
            &eq,
            &LinFitOptions {
                ridge,
                ..opts(false)
            },
        )
        .unwrap_err();
        assert!(matches!(err, FitError::InvalidRidge { .. }), "{err}");
    }
    for rcond in [-0.1, 1.0, f64::NAN] {
        let err = fit_lin(
            &eq,
            &LinFitOptions {
                rcond,
                ..opts(false)
            },
        )
        .unwrap_err();
        assert!(matches!(err, FitError::InvalidRcond { .. }), "{err}");
    }
    assert_eq!(
        fit_lin(
            &eq,
            &LinFitOptions {
                ridge: -1.0,
                ..opts(false)
            }
        )
        .unwrap_err()
        .to_string(),
        "ridge must be finite and >= 0, got -1"
    );
}

#[test]
fn lift_and_undo_error_shape_errors() {
    let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    assert_eq!(
        lift(&a, Some(&[1.0, -1.0]), &[1.0, 0.0, 1.0]).unwrap(),
        vec![5.0, 9.0]
    );
    let mut out = [0.0; 3];
    assert_eq!(lift_into(&a, None, &[1.0, 1.0], &mut out), Ok(()));
    assert_eq!(out, [3.0, 7.0, 11.0]);
    assert_eq!(
        lift(&a, None, &[1.0; 4]).unwrap_err(),
        FitError::RaggedRows {
            what: "a",
            len: 6,
            row_len: 4
        }
    );
    assert!(lift(&a, None, &[]).is_err());
    assert_eq!(
        lift(&a, Some(&[1.0]), &[1.0; 3]).unwrap_err().to_string(),
        "`b` has 1 values, expected 2"
    );

    let mut eq = Equations::new(2, 3, false);
    eq.push_job(&[1.0, 2.0, 3.0, 4.0], &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
        .unwrap();
    let fit = fit_lin(&eq, &opts(false)).unwrap();
    assert!(fit.lift(&[1.0, 2.0]).is_err());
    assert_eq!(
        undo_error_max(&a[..5], None, &a, None, &fit).unwrap_err(),
        FitError::Length {
            what: "a_hat",
            expected: 6,
            got: 5
        }
    );
    assert!(undo_error_max(&a, Some(&[0.0]), &a, None, &fit).is_err());
    // Linear fit, bias given: counted in full in both numbers.
    let e = undo_error_max(&a, None, &a, Some(&[0.5, -2.0]), &fit).unwrap();
    assert_eq!((e.max_abs, e.max_abs_identifiable), (2.0, 2.0));
}

#[test]
fn all_zero_design_is_rank_zero_not_a_panic() {
    let mut eq = Equations::new(2, 3, true);
    eq.push_job(&[1.0, 2.0, 3.0, 4.0], &[0.0; 6]).unwrap();
    // Linear: the design is all zeros, so nothing is identified.
    let mut lin = Equations::new(2, 3, false);
    lin.push_job(&[1.0, 2.0, 3.0, 4.0], &[0.0; 6]).unwrap();
    let fit = fit_lin(&lin, &opts(false)).unwrap();
    assert_eq!(fit.diagnostics.rank, 0);
    assert_eq!(fit.a, vec![0.0; 6]);
    assert!(fit.diagnostics.condition_number.is_infinite());
    assert_eq!(fit.row_space.rank(), 0);
    // Affine: only the bias is identified.
    let fit = fit_lin(&eq, &opts(true)).unwrap();
    assert_eq!(fit.diagnostics.rank, 1);
    assert!(fit.b.as_ref().unwrap().iter().all(|b| b.is_finite()));
}
