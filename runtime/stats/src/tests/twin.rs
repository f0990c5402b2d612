//! The source twin's ridge transfer: exact for rotations and for the Fusion sensors'
//! scaled isometry, and the smoothed choice.

use super::util::{matmul, max_abs_diff, transpose, Rng};
use crate::fit::{fit_lin, Equations, LinFitOptions};
use crate::twin::{choose, feature_energy, ridge_scale, TwinError, DEFAULT_TWIN_RIDGES};

/// A random `h x d` design of cumulative sums (rows grow with `h` like feature sums) and
/// right-hand sides `Y = X Wᵀ + noise`.
fn twin_design(seed: u64, h: usize, d: usize) -> (Vec<f64>, Vec<f64>) {
    let mut rng = Rng::new(seed);
    let mut x = vec![0.0; h * d];
    for t in 0..h {
        for j in 0..d {
            // Component j is excited with strength 2^-j: the later ones barely move.
            let step = 1.0 + rng.sym() * 0.5f64.powi(j as i32);
            x[t * d + j] = step + if t > 0 { x[(t - 1) * d + j] } else { 0.0 };
        }
    }
    let y: Vec<f64> = x.iter().map(|v| v + 0.01 * rng.normal()).collect();
    (x, y)
}

/// An orthogonal `d x d` matrix: a product of plane rotations.
fn rotation(seed: u64, d: usize) -> Vec<f64> {
    let mut rng = Rng::new(seed);
    let mut r: Vec<f64> = (0..d * d).map(|i| if i / d == i % d { 1.0 } else { 0.0 }).collect();
    for _ in 0..3 * d {
        let (i, j) = (rng.below(d as u64) as usize, rng.below(d as u64) as usize);
        if i == j {
            continue;
        }
        let a = rng.sym() * 3.0;
        let mut g: Vec<f64> = (0..d * d).map(|k| if k / d == k % d { 1.0 } else { 0.0 }).collect();
        g[i * d + i] = a.cos();
        g[j * d + j] = a.cos();
        g[i * d + j] = -a.sin();
        g[j * d + i] = a.sin();
        r = matmul(&g, &r, d, d, d);
    }
    r
}

/// Target feature sums `X Fᵀ + h oᵀ` of a target `φ_T = F φ_S + o` (`F` is `d_t x d`).
fn transformed(x: &[f64], h: usize, d: usize, f: &[f64], d_t: usize, offset: &[f64]) -> Vec<f64> {
    let mut out = matmul(x, &transpose(f, d_t, d), h, d, d_t);
    for t in 0..h {
        for j in 0..d_t {
            out[t * d_t + j] += (t + 1) as f64 * offset[j];
        }
    }
    out
}

fn equations(y: &[f64], x: &[f64], d_s: usize, d_t: usize, affine: bool) -> Equations {
    let mut eq = Equations::new(d_s, d_t, affine);
    eq.push_job(y, x).unwrap();
    eq
}

/// The Fusion layout: target index `k i + j` sees `w_j x_i` (`F = I ⊗ w`).
fn fusion(d: usize, w: &[f64]) -> Vec<f64> {
    let k = w.len();
    let mut f = vec![0.0; d * k * d];
    for i in 0..d {
        for (j, wj) in w.iter().enumerate() {
            f[(k * i + j) * d + i] = *wj;
        }
    }
    f
}

#[test]
fn rotation_scale_is_one_and_offsets_do_not_count() {
    let (h, d) = (40, 6);
    let (x, y) = twin_design(1, h, d);
    let r = rotation(2, d);
    let offset = [0.0, 0.785, 0.0, -0.3, 0.0, 2.0];
    let twin = equations(&y, &x, d, d, true);
    let target = equations(&y, &transformed(&x, h, d, &r, d, &offset), d, d, true);
    let c = ridge_scale(&target, &twin).unwrap();
    assert!((c - 1.0).abs() < 1e-12, "scale {c}");
}

#[test]
fn fusion_scale_is_the_sum_of_squared_weights() {
    let (h, d) = (40, 5);
    let (x, y) = twin_design(3, h, d);
    let w = [0.05, 0.2, 0.1, 0.3, 0.15, 0.2];
    let f = fusion(d, &w);
    let offset: Vec<f64> = (0..d * w.len()).map(|i| [0.4, -0.7, 0.1, 0.9, -0.5, -0.2][i % w.len()]).collect();
    let twin = equations(&y, &x, d, d, true);
    let target = equations(&y, &transformed(&x, h, d, &f, d * w.len(), &offset), d, d * w.len(), true);
    let c = ridge_scale(&target, &twin).unwrap();
    let ww: f64 = w.iter().map(|v| v * v).sum();
    assert!((c / ww - 1.0).abs() < 1e-10, "scale {c}, sum w^2 {ww}");
}

/// The point of the scale: the target fitted with ridge `c λ` is the twin's fit with
/// ridge `λ` seen through `F` (`Â_T F = Â_twin`), for every `λ` of the grid.
#[test]
fn scaled_ridge_reproduces_the_twin_fit_through_the_transformation() {
    let (h, d) = (30, 4);
    let (x, y) = twin_design(4, h, d);
    let w = [0.3, 0.1, 0.25, 0.35];
    let k = w.len();
    let f = fusion(d, &w);
    let twin = equations(&y, &x, d, d, false);
    let target = equations(&y, &transformed(&x, h, d, &f, d * k, &vec![0.0; d * k]), d, d * k, false);
    let c = ridge_scale(&target, &twin).unwrap();
    for &ridge in &DEFAULT_TWIN_RIDGES {
        let opts = |r: f64| LinFitOptions { affine: false, ridge: r, ..LinFitOptions::default() };
        let fw = fit_lin(&twin, &opts(ridge)).unwrap();
        let ft = fit_lin(&target, &opts(c * ridge)).unwrap();
        let through = matmul(&ft.a, &f, d, d * k, d);
        let diff = max_abs_diff(&through, &fw.a);
        assert!(diff < 1e-7, "ridge {ridge}: |A_T F - A_twin|_max = {diff}");
    }
}

#[test]
fn rotation_fit_is_equivariant_with_an_affine_column() {
    let (h, d) = (40, 6);
    let (x, y) = twin_design(5, h, d);
    let r = rotation(6, d);
    let twin = equations(&y, &x, d, d, true);
    let target = equations(&y, &transformed(&x, h, d, &r, d, &vec![0.0; d]), d, d, true);
    let c = ridge_scale(&target, &twin).unwrap();
    for ridge in [0.0, 1e-3, 0.1, 10.0] {
        let opts = |r: f64| LinFitOptions { affine: true, ridge: r, ..LinFitOptions::default() };
        let fw = fit_lin(&twin, &opts(ridge)).unwrap();
        let ft = fit_lin(&target, &opts(c * ridge)).unwrap();
        let diff = max_abs_diff(&matmul(&ft.a, &r, d, d, d), &fw.a);
        assert!(diff < 1e-8, "ridge {ridge}: {diff}");
        assert!(max_abs_diff(ft.b.as_ref().unwrap(), fw.b.as_ref().unwrap()) < 1e-8);
    }
}

#[test]
fn scale_refuses_mismatched_or_empty_designs() {
    let (x, y) = twin_design(7, 20, 3);
    let a = equations(&y, &x, 3, 3, true);
    let b = equations(&y[..30], &x[..30], 3, 3, true);
    assert!(matches!(ridge_scale(&a, &b), Err(TwinError::Mismatch(_))));
    // Every feature sum proportional to h: nothing left once h is projected out.
    let flat: Vec<f64> = (0..20 * 3).map(|i| (i / 3 + 1) as f64 * 0.5).collect();
    let z = equations(&y, &flat, 3, 3, true);
    assert!(feature_energy(&z) < 1e-9);
    assert_eq!(ridge_scale(&z, &a), Err(TwinError::NoEnergy { which: "target" }));
    assert_eq!(ridge_scale(&a, &z), Err(TwinError::NoEnergy { which: "twin" }));
}

#[test]
fn choose_smooths_over_neighbours() {
    // A lone spike loses to a broad plateau.
    let scores = [0.70, 0.72, 1.30, 0.60, 0.95, 1.00, 0.98, 0.80];
    let (best, smoothed) = choose(&scores).unwrap();
    assert_eq!(best, 5, "smoothed {smoothed:?}");
    assert!((smoothed[0] - 0.71).abs() < 1e-12);
    assert!((smoothed[7] - 0.89).abs() < 1e-12);
    // Ties go to the smaller ridge.
    assert_eq!(choose(&[1.0, 1.0, 1.0]).unwrap().0, 0);
    assert_eq!(choose(&[0.5]).unwrap().0, 0);
    assert!(matches!(choose(&[]), Err(TwinError::Scores(_))));
    assert!(matches!(choose(&[1.0, f64::NAN]), Err(TwinError::Scores(_))));
}

/// With the angle offsets of the rotated tasks, a penalised bias breaks the twin's
/// equivalence (the target's bias `-A o` is shrunk, the twin's is ~0); leaving the bias
/// out of the penalty restores it exactly: `Â_T R = Â_twin`, `b̂_T + Â_T o = b̂_twin`.
#[test]
fn free_bias_keeps_the_twin_exact_under_offsets() {
    let (h, d) = (40, 6);
    let (x, y) = twin_design(8, h, d);
    let r = rotation(9, d);
    let offset = [0.0, 0.785, 0.0, -0.3, 0.0, 2.0];
    let twin = equations(&y, &x, d, d, true);
    let target = equations(&y, &transformed(&x, h, d, &r, d, &offset), d, d, true);
    let c = ridge_scale(&target, &twin).unwrap();
    let gap = |free_bias: bool, ridge: f64| {
        let opts = |r: f64| LinFitOptions { affine: true, ridge: r, free_bias, ..LinFitOptions::default() };
        let fw = fit_lin(&twin, &opts(ridge)).unwrap();
        let ft = fit_lin(&target, &opts(c * ridge)).unwrap();
        let a_gap = max_abs_diff(&matmul(&ft.a, &r, d, d, d), &fw.a);
        let through_b: Vec<f64> = (0..d).map(|i| ft.b.as_ref().unwrap()[i] + (0..d).map(|j| ft.a[i * d + j] * offset[j]).sum::<f64>()).collect();
        a_gap.max(max_abs_diff(&through_b, fw.b.as_ref().unwrap()))
    };
    for ridge in [1e-3, 0.1, 10.0] {
        let g = gap(true, ridge);
        assert!(g < 1e-8, "free bias, ridge {ridge}: {g}");
    }
    // The mechanism the flag exists for: a penalised bias is visibly off.
    let g = gap(false, 10.0);
    assert!(g > 1e-3, "penalised bias, ridge 10: {g}");
}
