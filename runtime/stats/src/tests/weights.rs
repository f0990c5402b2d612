//! `Weights::Noise`: feasible weighted least squares on the per-step equations.

use super::util::{max_abs_diff, Rng};
use crate::fit::{fit_lin, Equations, FitError, LinFitOptions, Regress, Weights, NOISE_PER_COMPONENT_MAX_UNKNOWNS};

fn noise(affine: bool) -> LinFitOptions {
    LinFitOptions { affine, weights: Weights::Noise, ..LinFitOptions::default() }
}

/// One job of `h_len` steps of a smooth target trajectory seen through `x_T = M x_S + c`
/// (so the undo map is `A = M^-1`-like, here given directly as `a`, `b`): per-step means
/// with noise of standard deviation `sd[t]` on the target side, exact on the source side.
/// Returns cumulative sums (what `push_job_with_noise` takes) and per-step variances.
struct Job {
    psi_s: Vec<f64>,
    psi_t: Vec<f64>,
    var_s: Vec<f64>,
    var_t: Vec<f64>,
}

fn job(rng: &mut Rng, a: &[f64], b: &[f64], d_s: usize, d_t: usize, sd: &[f64]) -> Job {
    let h_len = sd.len();
    let (mut psi_s, mut psi_t) = (vec![0.0; h_len * d_s], vec![0.0; h_len * d_t]);
    let (mut cs, mut ct) = (vec![0.0; d_s], vec![0.0; d_t]);
    let phase: Vec<f64> = (0..d_t).map(|_| 6.0 * rng.uniform()).collect();
    let freq: Vec<f64> = (0..d_t).map(|_| 0.05 + 0.5 * rng.uniform()).collect();
    for t in 0..h_len {
        // the true target step mean, then its noisy estimate
        let m_t: Vec<f64> = (0..d_t).map(|j| (phase[j] + freq[j] * t as f64).sin() + 0.3 * rng.sym()).collect();
        for i in 0..d_s {
            cs[i] += b[i] + (0..d_t).map(|j| a[i * d_t + j] * m_t[j]).sum::<f64>();
        }
        for j in 0..d_t {
            ct[j] += m_t[j] + sd[t] * rng.normal();
        }
        psi_s[t * d_s..(t + 1) * d_s].copy_from_slice(&cs);
        psi_t[t * d_t..(t + 1) * d_t].copy_from_slice(&ct);
    }
    let var_t = sd.iter().flat_map(|s| std::iter::repeat(s * s).take(d_t)).collect();
    Job { psi_s, psi_t, var_s: vec![0.0; h_len * d_s], var_t }
}

fn ab(rng: &mut Rng, d_s: usize, d_t: usize) -> (Vec<f64>, Vec<f64>) {
    (rng.sym_vec(d_s * d_t), rng.sym_vec(d_s))
}

fn fit_err(eq: &Equations, opts: &LinFitOptions, a: &[f64], b: &[f64]) -> f64 {
    let f = fit_lin(eq, opts).unwrap();
    max_abs_diff(&f.a, a).max(max_abs_diff(f.b.as_ref().unwrap(), b))
}

#[test]
fn noise_weights_recover_an_exact_affine_map() {
    let (d_s, d_t) = (3, 4);
    let mut rng = Rng::new(11);
    let (a, b) = ab(&mut rng, d_s, d_t);
    let mut eq = Equations::new(d_s, d_t, true);
    for _ in 0..2 {
        // noise-free data, but variances that differ by orders of magnitude over the steps
        let sd: Vec<f64> = (0..12).map(|t| 1e-3 * 10f64.powf(t as f64 / 4.0)).collect();
        let mut j = job(&mut rng, &a, &b, d_s, d_t, &vec![0.0; 12]);
        j.var_t = sd.iter().flat_map(|s| std::iter::repeat(s * s).take(d_t)).collect();
        eq.push_job_with_noise(&j.psi_s, &j.psi_t, &j.var_s, &j.var_t).unwrap();
    }
    assert!(eq.has_noise());
    let f = fit_lin(&eq, &noise(true)).unwrap();
    assert!(max_abs_diff(&f.a, &a) < 1e-8 && max_abs_diff(f.b.as_ref().unwrap(), &b) < 1e-8);
    assert_eq!(f.diagnostics.weights, Weights::Noise);
    // the diagnostics still describe the unweighted cumulative design
    let u = fit_lin(&eq, &LinFitOptions { affine: true, ..LinFitOptions::default() }).unwrap();
    assert_eq!((f.diagnostics.rank, f.diagnostics.lambda_min), (u.diagnostics.rank, u.diagnostics.lambda_min));
    assert_eq!(u.diagnostics.weights, Weights::Uniform);
}

#[test]
fn noise_weights_beat_uniform_where_the_steps_spread() {
    // The rollouts' situation: nearly exact first steps, noisy late ones (sd 1e-3 -> 0.3).
    let (d_s, d_t, h_len) = (4, 4, 60);
    let sd: Vec<f64> = (0..h_len).map(|t| 1e-3 + 0.3 * (t as f64 / h_len as f64).powi(2)).collect();
    let (mut wins, mut ratio_sum) = (0, 0.0);
    for seed in 0..10 {
        let mut rng = Rng::new(100 + seed);
        let (a, b) = ab(&mut rng, d_s, d_t);
        let mut eq = Equations::new(d_s, d_t, true);
        for _ in 0..2 {
            let j = job(&mut rng, &a, &b, d_s, d_t, &sd);
            eq.push_job_with_noise(&j.psi_s, &j.psi_t, &j.var_s, &j.var_t).unwrap();
        }
        let e_w = fit_err(&eq, &noise(true), &a, &b);
        let e_u = fit_err(&eq, &LinFitOptions { affine: true, ..LinFitOptions::default() }, &a, &b);
        wins += usize::from(e_w < e_u);
        ratio_sum += e_w / e_u;
    }
    assert!(wins >= 9, "noise weights won {wins} of 10");
    assert!(ratio_sum / 10.0 < 0.3, "mean error ratio {}", ratio_sum / 10.0);
}

#[test]
fn an_infinite_variance_takes_the_equation_out() {
    // A step seen by one rollout has no variance estimate (+inf): its equation, here
    // garbage, must not move the fit.
    let (d_s, d_t) = (2, 3);
    let mut rng = Rng::new(5);
    let (a, b) = ab(&mut rng, d_s, d_t);
    let mut j = job(&mut rng, &a, &b, d_s, d_t, &vec![0.0; 10]);
    let mut j2 = job(&mut rng, &a, &b, d_s, d_t, &vec![0.0; 10]);
    for v in &mut j2.var_t[9 * d_t..] {
        *v = f64::INFINITY;
    }
    for v in &mut j2.psi_s[9 * d_s..] {
        *v += 50.0;
    }
    j.var_t.iter_mut().chain(j2.var_t.iter_mut().take(9 * d_t)).for_each(|v| *v = 1e-4);
    let mut eq = Equations::new(d_s, d_t, true);
    eq.push_job_with_noise(&j.psi_s, &j.psi_t, &j.var_s, &j.var_t).unwrap();
    eq.push_job_with_noise(&j2.psi_s, &j2.psi_t, &j2.var_s, &j2.var_t).unwrap();
    assert!(fit_err(&eq, &noise(true), &a, &b) < 1e-8);
    assert!(fit_err(&eq, &LinFitOptions { affine: true, ..LinFitOptions::default() }, &a, &b) > 0.1);
}

#[test]
fn many_unknowns_share_one_weight_per_equation() {
    // Past NOISE_PER_COMPONENT_MAX_UNKNOWNS the weights are shared (one SVD); exact data
    // is still recovered exactly.
    let (d_s, d_t) = (2, NOISE_PER_COMPONENT_MAX_UNKNOWNS + 4);
    let mut rng = Rng::new(9);
    let (a, b) = ab(&mut rng, d_s, d_t);
    let mut eq = Equations::new(d_s, d_t, true);
    let h_len = d_t + 10;
    let mut j = job(&mut rng, &a, &b, d_s, d_t, &vec![0.0; h_len]);
    j.var_t = (0..h_len * d_t).map(|k| 1e-4 * (1.0 + (k / d_t) as f64)).collect();
    eq.push_job_with_noise(&j.psi_s, &j.psi_t, &j.var_s, &j.var_t).unwrap();
    assert!(fit_err(&eq, &noise(true), &a, &b) < 1e-7);
}

#[test]
fn noise_weights_refuse_what_they_cannot_do() {
    let (d_s, d_t) = (2, 2);
    let mut rng = Rng::new(3);
    let (a, b) = ab(&mut rng, d_s, d_t);
    let j = job(&mut rng, &a, &b, d_s, d_t, &vec![0.01; 8]);
    // pushed without variances
    let mut plain = Equations::new(d_s, d_t, true);
    plain.push_job(&j.psi_s, &j.psi_t).unwrap();
    assert!(!plain.has_noise());
    assert_eq!(fit_lin(&plain, &noise(true)).unwrap_err(), FitError::MissingNoise { noisy: 0, jobs: 1 });
    // a later job without them makes the whole set unusable, and says how many had them
    let mut mixed = Equations::new(d_s, d_t, true);
    mixed.push_job_with_noise(&j.psi_s, &j.psi_t, &j.var_s, &j.var_t).unwrap();
    mixed.push_job(&j.psi_s, &j.psi_t).unwrap();
    let e = fit_lin(&mixed, &noise(true)).unwrap_err();
    assert_eq!(e, FitError::MissingNoise { noisy: 1, jobs: 2 });
    assert_eq!(e.to_string(), "noise weights need per-step variances for every job (1 of 2 jobs have them)");
    let mut eq = Equations::new(d_s, d_t, true);
    eq.push_job_with_noise(&j.psi_s, &j.psi_t, &j.var_s, &j.var_t).unwrap();
    let tos = LinFitOptions { regress: Regress::TargetOnSource, ..noise(true) };
    assert_eq!(fit_lin(&eq, &tos).unwrap_err(), FitError::WeightsUnsupported { what: "--regress target-on-source" });
    let fb = LinFitOptions { free_bias: true, ridge: 0.1, ..noise(true) };
    assert_eq!(fit_lin(&eq, &fb).unwrap_err(), FitError::WeightsUnsupported { what: "--free-bias" });
    // bad variances are refused and nothing is appended
    let mut bad = j.var_t.clone();
    bad[3] = f64::NAN;
    let e = eq.push_job_with_noise(&j.psi_s, &j.psi_t, &j.var_s, &bad).unwrap_err();
    assert!(matches!(e, FitError::InvalidVariance { what: "target_var", index: 3, .. }), "{e:?}");
    bad[3] = -1.0;
    assert!(eq.push_job_with_noise(&j.psi_s, &j.psi_t, &j.var_s, &bad).is_err());
    let short = &j.var_s[1..];
    assert!(matches!(eq.push_job_with_noise(&j.psi_s, &j.psi_t, short, &j.var_t).unwrap_err(), FitError::Length { what: "source_var", .. }));
    assert_eq!((eq.jobs(), eq.rows()), (1, 8));
    assert!(eq.has_noise());
}

#[test]
fn weights_parse_and_name_round_trip() {
    for w in [Weights::Uniform, Weights::Noise] {
        assert_eq!(Weights::parse(w.name()), Some(w));
    }
    assert_eq!(Weights::parse("heavy"), None);
    assert_eq!(Weights::default(), Weights::Uniform);
}

#[test]
fn a_rank_deficient_design_keeps_to_the_directions_it_identifies() {
    // Fusion-like: every source coordinate seen by 3 sensors w_k x + c_k, plus a rounding
    // error far below rcond (the f32 observations averaged over many rollouts). The sensor
    // columns are dependent up to it; the weighted fit must stay on the directions the
    // design identifies and lift fresh sensor readings exactly. (The real-data regression,
    // where the weights did lift f32 rounding into ||A|| ~ 1e8, is in
    // tests/test_e2e_weights.py.)
    let (d_s, sensors) = (2, 3);
    let d_t = d_s * sensors;
    let (w, c) = ([0.5, 0.3, 0.2], [0.1, -0.3, 0.2]);
    let mut rng = Rng::new(21);
    let mut round = Rng::new(22);
    let mut sense = |x: &[f64]| -> Vec<f64> {
        (0..d_t).map(|k| w[k % sensors] * x[k / sensors] + c[k % sensors] + 1e-13 * round.sym()).collect()
    };
    let mut eq = Equations::new(d_s, d_t, true);
    for _ in 0..2 {
        let h_len = 30;
        let (mut psi_s, mut psi_t) = (vec![0.0; h_len * d_s], vec![0.0; h_len * d_t]);
        let (mut cs, mut ct) = (vec![0.0; d_s], vec![0.0; d_t]);
        for t in 0..h_len {
            let x: Vec<f64> = (0..d_s).map(|i| (0.3 * t as f64 + i as f64).sin() + 0.5 * rng.sym()).collect();
            for (a, v) in cs.iter_mut().zip(&x) {
                *a += v;
            }
            for (a, v) in ct.iter_mut().zip(sense(&x)) {
                *a += v;
            }
            psi_s[t * d_s..(t + 1) * d_s].copy_from_slice(&cs);
            psi_t[t * d_t..(t + 1) * d_t].copy_from_slice(&ct);
        }
        // first steps nearly exact, late ones noisy: weights over 4 orders of magnitude
        let var_t: Vec<f64> = (0..h_len * d_t).map(|k| 1e-9 * 10f64.powf(8.0 * (k / d_t) as f64 / h_len as f64)).collect();
        eq.push_job_with_noise(&psi_s, &psi_t, &vec![0.0; h_len * d_s], &var_t).unwrap();
    }
    for opts in [noise(true), LinFitOptions { affine: true, ..LinFitOptions::default() }] {
        let f = fit_lin(&eq, &opts).unwrap();
        assert!(f.diagnostics.rank < d_t + 1, "rank {}", f.diagnostics.rank);
        let norm = f.a.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(norm < 10.0, "{:?}: ||A|| = {norm}", opts.weights);
        // fresh states, the same sensors: the lifted observation is the source one
        for _ in 0..20 {
            let x: Vec<f64> = (0..d_s).map(|_| 2.0 * rng.sym()).collect();
            let lifted = f.lift(&sense(&x)).unwrap();
            assert!(max_abs_diff(&lifted, &x) < 1e-4, "{:?}: {lifted:?} vs {x:?}", opts.weights);
        }
    }
}
