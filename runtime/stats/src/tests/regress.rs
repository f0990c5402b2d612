//! `Regress::TargetOnSource`: the same equations solved the other way round.
//!
//! On exact data both directions give the same map; with noise on the target side only
//! (few target rollouts, many free source ones) the paper's direction is biased towards
//! zero (errors in variables) and the reverse one is not; on a Fusion design the reverse
//! one needs d_s + 1 equations instead of d_t + 1.

use super::util::{matmul, random_feature_sums as sums, transpose, Rng};
use crate::fit::{fit_lin, undo_error_max, Equations, FitDiagnostics, LinFitOptions, Regress};

fn opts(affine: bool, regress: Regress) -> LinFitOptions {
    LinFitOptions { affine, regress, ..LinFitOptions::default() }
}


/// A random well-conditioned d x d forward map (identity plus a perturbation) and offset.
fn forward_map(rng: &mut Rng, d_t: usize, d_s: usize) -> (Vec<f64>, Vec<f64>) {
    let mut m: Vec<f64> = rng.sym_vec(d_t * d_s).iter().map(|v| 0.4 * v).collect();
    for i in 0..d_s.min(d_t) {
        m[i * d_s + i] += 1.0;
    }
    (m, rng.sym_vec(d_t).iter().map(|v| 0.3 * v).collect())
}

/// psi^T_h = M psi^S_h + h c for every row h of psi_s (H x d_s).
fn target_sums(psi_s: &[f64], m: &[f64], c: &[f64], d_s: usize, d_t: usize) -> Vec<f64> {
    let h_len = psi_s.len() / d_s;
    let mut t = matmul(psi_s, &transpose(m, d_t, d_s), h_len, d_s, d_t);
    for h in 0..h_len {
        for k in 0..d_t {
            t[h * d_t + k] += (h + 1) as f64 * c[k];
        }
    }
    t
}

/// Noise-free equations of `jobs` random jobs of `h_len` steps seen through the forward map
/// `(m, c)` (d_t x d_s): the source sums and their exact target images.
fn exact_equations(rng: &mut Rng, m: &[f64], c: &[f64], d_s: usize, d_t: usize, jobs: usize, h_len: usize) -> Equations {
    let mut eq = Equations::new(d_s, d_t, true);
    for _ in 0..jobs {
        let s = sums(rng, h_len, d_s);
        eq.push_job(&s, &target_sums(&s, m, c, d_s, d_t)).unwrap();
    }
    eq
}

#[test]
fn both_directions_agree_on_exact_data() {
    let mut rng = Rng::new(11);
    let d = 4;
    let (m, c) = forward_map(&mut rng, d, d);
    let eq = exact_equations(&mut rng, &m, &c, d, d, 3, 8);
    let fwd = fit_lin(&eq, &opts(true, Regress::SourceOnTarget)).unwrap();
    let rev = fit_lin(&eq, &opts(true, Regress::TargetOnSource)).unwrap();
    for (x, y) in fwd.a.iter().zip(&rev.a) {
        assert!((x - y).abs() < 1e-9, "A: {x} vs {y}");
    }
    for (x, y) in fwd.b.as_ref().unwrap().iter().zip(rev.b.as_ref().unwrap()) {
        assert!((x - y).abs() < 1e-9, "b: {x} vs {y}");
    }
    // A M = I: the map undoes the forward transform.
    let am = matmul(&rev.a, &m, d, d, d);
    for i in 0..d {
        for j in 0..d {
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((am[i * d + j] - want).abs() < 1e-9);
        }
    }
    let dg = &rev.diagnostics;
    assert_eq!((dg.unknowns_per_row, dg.rank, dg.forward_rank), (d + 1, d + 1, Some(d)));
    assert!(dg.residual_rms < 1e-9, "undo-equation residual {}", dg.residual_rms);
    assert_eq!(fwd.diagnostics.forward_rank, None);
}

#[test]
fn noise_on_the_target_side_biases_only_the_papers_direction() {
    // 30 seeded trials: exact source sums, target sums with independent noise of about
    // the signal's per-step size. The paper's direction shrinks A towards zero
    // (attenuation); the reverse one stays centred on the truth.
    let d = 3;
    let (mut err_fwd, mut err_rev) = (0.0, 0.0);
    for trial in 0..30 {
        let mut rng = Rng::new(100 + trial);
        let (m, c) = forward_map(&mut rng, d, d);
        let truth = fit_lin(&exact_equations(&mut rng, &m, &c, d, d, 2, 10), &opts(true, Regress::SourceOnTarget)).unwrap();
        let mut eq = Equations::new(d, d, true);
        for _ in 0..20 {
            let s = sums(&mut rng, 10, d);
            let mut t = target_sums(&s, &m, &c, d, d);
            t.iter_mut().for_each(|v| *v += 1.5 * rng.normal());
            eq.push_job(&s, &t).unwrap();
        }
        for (regress, err) in [(Regress::SourceOnTarget, &mut err_fwd), (Regress::TargetOnSource, &mut err_rev)] {
            let f = fit_lin(&eq, &opts(true, regress)).unwrap();
            *err += undo_error_max(&f.a, f.b.as_deref(), &truth.a, truth.b.as_deref(), &f).unwrap().max_abs / 30.0;
        }
    }
    assert!(err_rev < 0.6 * err_fwd, "mean max-entry error: reverse {err_rev}, paper's {err_fwd}");
}

#[test]
fn fusion_needs_only_d_s_plus_one_equations() {
    // d_t = 4 d_s sensors of d_s coordinates: 10 equations identify the forward map
    // (d_s + 1 = 6 unknowns per target row), while the paper's direction has d_t + 1 = 21
    // unknowns per source row and is underdetermined.
    let (d_s, d_t) = (5, 20);
    let mut rng = Rng::new(7);
    let (m, c) = forward_map(&mut rng, d_t, d_s);
    let eq = exact_equations(&mut rng, &m, &c, d_s, d_t, 1, 10);
    let rev = fit_lin(&eq, &opts(true, Regress::TargetOnSource)).unwrap();
    assert!(!rev.diagnostics.underdetermined && rev.diagnostics.forward_rank == Some(d_s));
    assert!(fit_lin(&eq, &opts(true, Regress::SourceOnTarget)).unwrap().diagnostics.underdetermined);
    // Any feasible target observation M phi + c lifts back to phi.
    for _ in 0..5 {
        let phi = rng.sym_vec(d_s);
        let mut t = matmul(&m, &phi, d_t, d_s, 1);
        t.iter_mut().zip(&c).for_each(|(x, ci)| *x += ci);
        let back = rev.lift(&t).unwrap();
        for (x, y) in back.iter().zip(&phi) {
            assert!((x - y).abs() < 1e-8, "lifted {x} vs {y}");
        }
    }
}

#[test]
fn a_forward_map_that_loses_a_coordinate_reports_its_rank() {
    // The target sees only the sum of two source coordinates: no undo exists, and the fit
    // says so through forward_rank < d_s instead of failing.
    let (d_s, d_t) = (2, 2);
    let m = vec![1.0, 1.0, 1.0, 1.0];
    let mut rng = Rng::new(3);
    let eq = exact_equations(&mut rng, &m, &[0.0, 0.0], d_s, d_t, 1, 6);
    let rev = fit_lin(&eq, &opts(true, Regress::TargetOnSource)).unwrap();
    assert_eq!(rev.diagnostics.forward_rank, Some(1));
    assert!(rev.a.iter().all(|v| v.is_finite()));
}

#[test]
fn options_and_diagnostics_without_the_new_fields_still_load() {
    let o: LinFitOptions = serde_json::from_str(r#"{"affine": true, "ridge": 0.0, "rcond": 1e-10}"#).unwrap();
    assert_eq!(o.regress, Regress::SourceOnTarget);
    let o: LinFitOptions = serde_json::from_str(r#"{"affine": true, "ridge": 0.0, "rcond": 1e-10, "regress": "target-on-source"}"#).unwrap();
    assert_eq!(o.regress, Regress::TargetOnSource);
    let mut rng = Rng::new(5);
    let (m, c) = forward_map(&mut rng, 2, 2);
    let eq = exact_equations(&mut rng, &m, &c, 2, 2, 1, 6);
    for regress in [Regress::SourceOnTarget, Regress::TargetOnSource] {
        let d = fit_lin(&eq, &opts(true, regress)).unwrap().diagnostics;
        let json = serde_json::to_string(&d).unwrap();
        assert_eq!(json.contains("forward_rank"), regress == Regress::TargetOnSource);
        let back: FitDiagnostics = serde_json::from_str(&json).unwrap();
        assert_eq!(back, d);
    }
    assert_eq!(Regress::parse("target-on-source"), Some(Regress::TargetOnSource));
    assert_eq!(Regress::parse(Regress::SourceOnTarget.name()), Some(Regress::SourceOnTarget));
    assert_eq!(Regress::parse("reverse"), None);
}

#[test]
fn a_target_on_source_map_file_round_trips_and_is_checked() {
    use super::util::TempDir;
    use crate::map_file::UndoMap;
    let (d_s, d_t) = (3, 9);
    let mut rng = Rng::new(21);
    let (m, c) = forward_map(&mut rng, d_t, d_s);
    let eq = exact_equations(&mut rng, &m, &c, d_s, d_t, 1, 6);
    let fit = fit_lin(&eq, &opts(true, Regress::TargetOnSource)).unwrap();
    let map = UndoMap::from_fit("fusion-x", "X-v5", &fit, 60, serde_json::json!({}));
    let dir = TempDir::new("regress");
    let path = dir.path().join("m.json");
    map.save(&path).unwrap();
    let back = UndoMap::load(&path).unwrap();
    assert_eq!(back, map);
    assert_eq!(back.diagnostics.forward_rank, Some(d_s));
    assert_eq!(back.diagnostics.unknowns_per_row, d_s + 1);
    // a forward rank above d_s is named
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    v["diagnostics"]["forward_rank"] = serde_json::json!(d_s + 1);
    std::fs::write(&path, serde_json::to_vec(&v).unwrap()).unwrap();
    let e = UndoMap::load(&path).unwrap_err().to_string();
    assert!(e.contains("diagnostics.forward_rank"), "{e}");
}
