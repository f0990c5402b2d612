//! The jackknife bound: quantiles against tables, coverage on a simulated calibration
//! whose noise is correlated along each rollout (as in MuJoCo), and a seeded golden value.

use super::util::Rng;
use crate::bound::{incomplete_beta, jackknife_max_bound, student_t_quantile, student_t_upper, BoundError};
use crate::fit::{fit_lin, undo_error_max, Equations, LinFit, LinFitOptions};
use crate::StepAccumulator;

#[test]
fn t_quantiles_match_tables() {
    // Standard t-table values; the 1e-5 tail at 29 df was checked by integrating the density
    // numerically (P(T > 5.0855047) = 1.000e-5).
    let cases = [
        (0.975, 1.0, 12.706_204_736),
        (0.975, 9.0, 2.262_157_163),
        (0.995, 19.0, 2.860_934_606),
        (0.9995, 19.0, 3.883_405_852),
        (0.999_99, 29.0, 5.085_504_702),
        (0.975, 1e7, 1.959_964_1),
    ];
    for (p, df, want) in cases {
        let got = student_t_quantile(p, df);
        assert!((got - want).abs() < 2e-6 * want, "t({p}, {df}) = {got}, want {want}");
        // The tail at the quantile is the level asked for (the huge-df case is only
        // checked against the normal quantile: its continued fraction converges slowly).
        if df < 1e6 {
            let tail = student_t_upper(got, df);
            assert!((tail - (1.0 - p)).abs() < 1e-6 * (1.0 - p), "tail {tail} at t({p}, {df})");
        }
    }
    assert_eq!(student_t_quantile(0.5, 3.0), 0.0);
    assert!(student_t_quantile(1.0, 3.0).is_nan());
    assert!(student_t_quantile(0.3, 3.0).is_nan());
    assert!(student_t_quantile(0.9, 0.0).is_nan());
    // I_x(1, 1) = x, I_x(a, b) = 1 - I_{1-x}(b, a).
    assert!((incomplete_beta(1.0, 1.0, 0.3) - 0.3).abs() < 1e-14);
    assert!((incomplete_beta(2.5, 0.5, 0.7) + incomplete_beta(0.5, 2.5, 0.3) - 1.0).abs() < 1e-13);
}

const D: usize = 3;
const H: usize = 12;
const CHUNK: usize = 5;

/// Source `x_{t+1} = 0.8 x_t + drive_t + e_t`, `e` AR(1) along the rollout (correlated
/// steps); the target sees `R x + c`. Returns per-group accumulators, rollouts dealt to
/// groups by chunk of `CHUNK` rollouts, chunk `i` to group `i mod k`.
fn simulate(rng: &mut Rng, k: usize, rollouts: usize, source_rollouts: usize, r: &[[f64; D]; D], c: &[f64; D]) -> Vec<(StepAccumulator, StepAccumulator)> {
    let drive: Vec<[f64; D]> = {
        let mut g = Rng::new(7); // one fixed action sequence for every repetition
        (0..H).map(|_| [g.sym(), g.sym(), g.sym()]).collect()
    };
    let mut groups: Vec<(StepAccumulator, StepAccumulator)> = (0..k).map(|_| (StepAccumulator::new(H, D), StepAccumulator::new(H, D))).collect();
    for (role_target, n) in [(true, rollouts), (false, source_rollouts)] {
        for i in 0..n {
            let g = (i / CHUNK) % k;
            let (mut x, mut e) = ([0.3 * rng.normal(), 0.3 * rng.normal(), 0.3 * rng.normal()], [0.0; D]);
            let mut obs = Vec::with_capacity(H * D);
            for dr in drive.iter() {
                let o: Vec<f64> = if role_target { (0..D).map(|a| (0..D).map(|b| r[a][b] * x[b]).sum::<f64>() + c[a]).collect() } else { x.to_vec() };
                obs.extend(o.iter().map(|v| *v as f32));
                for a in 0..D {
                    e[a] = 0.9 * e[a] + 0.3 * rng.normal();
                    x[a] = 0.8 * x[a] + dr[a] + e[a];
                }
            }
            let acc = if role_target { &mut groups[g].0 } else { &mut groups[g].1 };
            for t in 0..H {
                acc.add_batch(t, 1, 1, &obs[t * D..(t + 1) * D]).expect("well-shaped");
            }
        }
    }
    groups
}

fn fit_of(groups: &[(StepAccumulator, StepAccumulator)], skip: Option<usize>) -> LinFit {
    let (mut t, mut s) = (StepAccumulator::new(H, D), StepAccumulator::new(H, D));
    for (i, (gt, gs)) in groups.iter().enumerate() {
        if Some(i) != skip {
            t.merge(gt).unwrap();
            s.merge(gs).unwrap();
        }
    }
    let mut eq = Equations::new(D, D, true);
    eq.push_job(&s.feature_sums().unwrap(), &t.feature_sums().unwrap()).unwrap();
    fit_lin(&eq, &LinFitOptions { affine: true, ..LinFitOptions::default() }).unwrap()
}

/// (true error, bound) of one simulated calibration.
fn one_run(seed: u64, k: usize, rollouts: usize) -> (f64, f64) {
    let th = 0.6f64;
    let r = [[th.cos(), -th.sin(), 0.0], [th.sin(), th.cos(), 0.0], [0.0, 0.0, 1.0]];
    let c = [0.5, -0.2, 0.1];
    // Ground truth: A* = R^T, b* = -R^T c.
    let a_star: Vec<f64> = (0..D).flat_map(|i| (0..D).map(move |j| r[j][i])).collect();
    let b_star: Vec<f64> = (0..D).map(|i| -(0..D).map(|j| r[j][i] * c[j]).sum::<f64>()).collect();
    let mut rng = Rng::new(seed);
    let groups = simulate(&mut rng, k, rollouts, 10 * rollouts, &r, &c);
    let full = fit_of(&groups, None);
    let loo: Vec<LinFit> = (0..k).map(|g| fit_of(&groups, Some(g))).collect();
    let bound = jackknife_max_bound(&full, &loo, 0.05).unwrap();
    let err = undo_error_max(&full.a, full.b.as_deref(), &a_star, Some(&b_star), &full).unwrap();
    (err.max_abs_identifiable, bound.bound)
}

#[test]
fn bound_covers_the_true_error_on_correlated_rollouts() {
    let runs = 100;
    let mut covered = 0;
    let mut ratio_sum = 0.0;
    for seed in 0..runs {
        let (err, bound) = one_run(1000 + seed, 20, 400);
        covered += usize::from(err <= bound);
        ratio_sum += bound / err;
    }
    assert!(covered >= 95, "bound covered the true error in {covered} of {runs} runs");
    // Not vacuous: a bound 100x the error would cover everything and stop nothing.
    let mean_ratio = ratio_sum / runs as f64;
    assert!(mean_ratio < 20.0, "bound is {mean_ratio:.1}x the true error on average");
}

#[test]
fn bound_shrinks_with_more_rollouts() {
    let (_, small) = one_run(5, 20, 200);
    let (_, large) = one_run(5, 20, 3200);
    // 16x the rollouts: about 4x smaller.
    assert!(large < small / 2.5 && large > small / 8.0, "bound {small} at 200 rollouts, {large} at 3200");
}

#[test]
fn seeded_golden_bound() {
    let (err, bound) = one_run(42, 10, 200);
    // Regenerate with `cargo test -p lumos-stats seeded_golden_bound -- --nocapture`.
    println!("golden: err {err:.17e} bound {bound:.17e}");
    assert!((err - GOLDEN_ERR).abs() <= 1e-9 * GOLDEN_ERR, "err {err:.17e}");
    assert!((bound - GOLDEN_BOUND).abs() <= 1e-9 * GOLDEN_BOUND, "bound {bound:.17e}");
}
const GOLDEN_ERR: f64 = 1.315_322_871_221_707_7e-1;
const GOLDEN_BOUND: f64 = 4.387_346_471_462_443_3e-1;

#[test]
fn bad_inputs_are_errors() {
    let mut rng = Rng::new(1);
    let r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let groups = simulate(&mut rng, 3, 30, 30, &r, &[0.0; D]);
    let full = fit_of(&groups, None);
    assert_eq!(jackknife_max_bound(&full, &[full.clone()], 0.05), Err(BoundError::TooFewGroups { groups: 1 }));
    for delta in [0.0, 1.0, f64::NAN, -0.1] {
        assert!(matches!(jackknife_max_bound(&full, &[full.clone(), full.clone()], delta), Err(BoundError::InvalidDelta { .. })));
    }
    let mut other = full.clone();
    other.b = None;
    assert!(matches!(jackknife_max_bound(&full, &[full.clone(), other], 0.05), Err(BoundError::ShapeMismatch { index: 1, .. })));
    // Identical leave-one-out fits: no spread, a zero bound.
    let b = jackknife_max_bound(&full, &[full.clone(), full.clone()], 0.05).unwrap();
    assert_eq!(b.bound, 0.0);
    assert_eq!(b.entries, D * (D + 1));
}
