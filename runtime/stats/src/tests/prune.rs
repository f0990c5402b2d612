//! Significance pruning on simulated calibrations whose rollouts are dealt into groups as
//! the runtime deals them.

use super::util::{max_abs_diff, Rng};
use crate::fit::{fit_lin, Equations, LinFit, LinFitOptions, Regress};
use crate::prune::{prune_fit, PruneError};

/// `groups x per_group` target rollouts of one open-loop sequence of `h_len` steps. Target
/// component `j` at step `t` is `1 + signal[j] * sin(f_j t + phase_j)` plus per-rollout
/// noise of std `noise[j]`; the source observation is the target's (`A = I`, `b = 0`),
/// measured without noise. Keeps each group's per-step sums.
struct Sim {
    d: usize,
    h_len: usize,
    per_group: usize,
    group_sums: Vec<Vec<f64>>,
    source_means: Vec<f64>,
}

fn simulate(seed: u64, groups: usize, per_group: usize, h_len: usize, signal: &[f64], noise: &[f64]) -> Sim {
    let d = signal.len();
    let mut rng = Rng::new(seed);
    let phase: Vec<f64> = (0..d).map(|_| rng.uniform() * std::f64::consts::TAU).collect();
    let mean = |t: usize, j: usize| 1.0 + signal[j] * ((0.3 + 0.17 * j as f64) * t as f64 + phase[j]).sin();
    let source_means = (0..h_len * d).map(|i| mean(i / d, i % d)).collect();
    let group_sums = (0..groups)
        .map(|_| {
            let mut s = vec![0.0; h_len * d];
            for _ in 0..per_group {
                for (i, v) in s.iter_mut().enumerate() {
                    *v += mean(i / d, i % d) + noise[i % d] * rng.normal();
                }
            }
            s
        })
        .collect();
    Sim { d, h_len, per_group, group_sums, source_means }
}

impl Sim {
    fn equations(&self, skip: Option<usize>) -> Equations {
        let (d, h) = (self.d, self.h_len);
        let mut sum = vec![0.0; h * d];
        let mut n = 0usize;
        for (_, s) in self.group_sums.iter().enumerate().filter(|(g, _)| Some(*g) != skip) {
            sum.iter_mut().zip(s).for_each(|(a, b)| *a += b);
            n += self.per_group;
        }
        let cum = |means: &[f64]| {
            let mut out = means.to_vec();
            for i in d..h * d {
                out[i] += out[i - d];
            }
            out
        };
        let target: Vec<f64> = sum.iter().map(|s| s / n as f64).collect();
        let mut eq = Equations::new(d, d, true);
        eq.push_job(&cum(&self.source_means), &cum(&target)).unwrap();
        eq
    }

    /// The full fit, its equations, and the leave-one-group-out fits and equations.
    fn fits(&self, o: &LinFitOptions) -> (Equations, LinFit, Vec<LinFit>, Vec<Equations>) {
        let eq = self.equations(None);
        let full = fit_lin(&eq, o).unwrap();
        let loo_eq: Vec<Equations> = (0..self.group_sums.len()).map(|k| self.equations(Some(k))).collect();
        let loo = loo_eq.iter().map(|e| fit_lin(e, o).unwrap()).collect();
        (eq, full, loo, loo_eq)
    }
}

fn opts() -> LinFitOptions {
    LinFitOptions { affine: true, ..LinFitOptions::default() }
}

fn col_max(f: &LinFit, j: usize) -> f64 {
    (0..f.d_s).map(|i| f.a[i * f.d_t + j].abs()).fold(0.0, f64::max)
}

#[test]
fn a_barely_excited_noisy_component_is_pruned_and_the_rest_kept() {
    // Component 2 hardly moves open loop (signal 1e-3) but is as noisy as the others: its
    // step means are noise, so least squares gives its column a coefficient the data do not
    // determine (the truth is 1 on the diagonal, which no open-loop data here can tell).
    let sim = simulate(11, 10, 20, 40, &[1.0, 0.7, 1e-3], &[0.2, 0.2, 0.2]);
    let (eq, full, loo, loo_eq) = sim.fits(&opts());
    let (pruned, rep) = prune_fit(&eq, &full, &loo, &loo_eq, 0.01).unwrap();
    assert!(col_max(&full, 2) > 0.3, "unpruned column 2: {}", col_max(&full, 2));
    assert!(col_max(&pruned, 2) < 0.1 * col_max(&full, 2), "{} vs {}", col_max(&pruned, 2), col_max(&full, 2));
    // The well-excited block of A stays near the identity.
    for i in 0..2 {
        for j in 0..2 {
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((pruned.a[i * 3 + j] - want).abs() < 0.1, "A[{i}][{j}] = {}", pruned.a[i * 3 + j]);
        }
    }
    assert!(rep.kept < rep.coefficients && rep.kept > 0, "{rep:?}");
    assert!(rep.noise_directions >= 1 && rep.noise_directions < rep.rank, "{rep:?}");
    assert_eq!(rep.coefficients, full.row_space.rank() * 3);
    assert_eq!(rep.groups, 10);
    assert!((rep.quantile - 3.2498).abs() < 1e-3, "t_9(0.995) = {}", rep.quantile);
    // Residuals are those of the pruned map, and pruning cannot fit the equations better.
    assert!(pruned.diagnostics.residual_rms >= full.diagnostics.residual_rms - 1e-12);
    assert_eq!(rep.residual_rms_unpruned, full.diagnostics.residual_rms);
}

#[test]
fn a_well_excited_design_is_left_exactly_as_it_is() {
    // Noisy enough that some coefficients would fail a t-test, but every direction is
    // excited far above its noise: nothing is tested, nothing changes.
    let sim = simulate(12, 10, 20, 40, &[1.0, 0.7, 0.9], &[0.3, 0.3, 0.3]);
    let (eq, full, loo, loo_eq) = sim.fits(&opts());
    let (pruned, rep) = prune_fit(&eq, &full, &loo, &loo_eq, 0.01).unwrap();
    assert_eq!(rep.noise_directions, 0, "{rep:?}");
    assert_eq!(pruned.a, full.a);
    assert_eq!(pruned.b, full.b);
    assert_eq!((rep.kept, rep.directions_kept), (rep.coefficients, rep.rank));
    assert_eq!(pruned.diagnostics.residual_rms, full.diagnostics.residual_rms);
}

#[test]
fn a_larger_level_keeps_at_least_as_much() {
    let sim = simulate(5, 8, 10, 40, &[1.0, 0.4, 3e-3], &[0.3, 0.3, 0.3]);
    let (eq, full, loo, loo_eq) = sim.fits(&opts());
    let kept = |delta: f64| prune_fit(&eq, &full, &loo, &loo_eq, delta).unwrap().1.kept;
    assert!(kept(0.001) <= kept(0.01) && kept(0.01) <= kept(0.2), "{} {} {}", kept(0.001), kept(0.01), kept(0.2));
}

#[test]
fn only_the_identified_part_is_pruned_target_on_source() {
    // The forward-inverted map need not lie in X's row space; what lies outside stays.
    let sim = simulate(7, 6, 15, 30, &[1.0, 0.5, 2e-3], &[0.2, 0.2, 0.2]);
    let o = LinFitOptions { regress: Regress::TargetOnSource, ..opts() };
    let (eq, full, loo, loo_eq) = sim.fits(&o);
    let (pruned, _) = prune_fit(&eq, &full, &loo, &loo_eq, 0.01).unwrap();
    for i in 0..3 {
        let mut row: Vec<f64> = (0..3).map(|j| pruned.a[i * 3 + j] - full.a[i * 3 + j]).collect();
        row.push(pruned.b.as_ref().unwrap()[i] - full.b.as_ref().unwrap()[i]);
        let inside = full.row_space.project(&row).unwrap();
        assert!(max_abs_diff(&row, &inside) < 1e-9, "row {i}: {row:?} vs {inside:?}");
    }
}

#[test]
fn golden_counts_on_a_seeded_calibration() {
    let sim = simulate(2026, 10, 15, 36, &[1.0, 0.6, 2e-3], &[0.25, 0.25, 0.25]);
    let (eq, full, loo, loo_eq) = sim.fits(&opts());
    let (pruned, rep) = prune_fit(&eq, &full, &loo, &loo_eq, 0.01).unwrap();
    assert_eq!((rep.kept, rep.directions_kept, rep.noise_directions), GOLDEN_KEPT, "{rep:?}");
    assert!((pruned.a[0] - GOLDEN_A00).abs() < 1e-9, "A[0][0] = {:.12}", pruned.a[0]);
}
const GOLDEN_KEPT: (usize, usize, usize) = (9, 4, 1);
const GOLDEN_A00: f64 = 0.997708049462;

#[test]
fn errors_are_named() {
    let sim = simulate(1, 3, 5, 12, &[1.0, 0.5], &[0.1, 0.1]);
    let (eq, full, loo, loo_eq) = sim.fits(&opts());
    assert_eq!(prune_fit(&eq, &full, &loo[..1], &loo_eq[..1], 0.01).unwrap_err(), PruneError::TooFewGroups { groups: 1 });
    for delta in [0.0, 1.0, f64::NAN] {
        assert!(matches!(prune_fit(&eq, &full, &loo, &loo_eq, delta), Err(PruneError::InvalidDelta { .. })));
    }
    let other = fit_lin(&simulate(1, 3, 5, 12, &[1.0, 0.5, 0.2], &[0.1; 3]).equations(None), &opts()).unwrap();
    let e = prune_fit(&eq, &full, &[loo[0].clone(), other], &loo_eq[..2], 0.01).unwrap_err();
    assert_eq!(e.to_string(), "leave-one-out fit 1 is 3x3 affine, the full fit is 2x2 affine");
    let e = prune_fit(&Equations::new(2, 2, false), &full, &loo, &loo_eq, 0.01).unwrap_err();
    assert_eq!(e.to_string(), "the equations is 2x2 (0 rows), the full fit is 2x2 affine (12 rows)");
    let e = prune_fit(&eq, &full, &loo, &loo_eq[..2], 0.01).unwrap_err();
    assert_eq!(e.to_string(), "the leave-one-out equations is 2 groups, the full fit is 3 groups");
}
