//! The noise-weighted per-step loss (`TrainerConfig::loss_weights`): on a linear task
//! whose rollouts start from a per-sequence state known almost exactly and then spread,
//! weighing each step by its inverse sampling variance recovers the map better than the
//! paper's uniform weights, which let the noisy late steps (noisy regressors: errors in
//! variables) shrink the fit. And the flag's checks.

use lumos_mlp::{Arch, LossForm, LossWeights, Trainer, TrainerConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Device;

const D: usize = 3;
/// The true undo map, `y = M x + B`, row-major.
const M: [[f32; D]; D] = [[1.0, 0.0, 0.0], [-0.5, 1.0, 0.0], [0.3, 0.0, 0.8]];
const B: [f32; D] = [0.2, 0.0, -0.1];

/// Per sequence, `(target, source)` chunks of `rollouts` independent rollouts each,
/// step-major. A sequence's rollouts all start at its own state (spread 0.01) and the
/// per-step noise grows with the step, as open-loop rollouts from a narrow reset spread.
fn spreading_task(sequences: usize, rollouts: usize, horizon: usize, seed: u64) -> Vec<(Vec<f32>, Vec<f32>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let run = |start: &[f32], drift: &[f32], rng: &mut ChaCha8Rng, source: bool| {
        let mut out = vec![0.0f32; horizon * rollouts * D];
        for r in 0..rollouts {
            let mut st: Vec<f32> = start.iter().map(|s| s + rng.random_range(-0.01..0.01)).collect();
            for h in 0..horizon {
                let o = (h * rollouts + r) * D;
                for c in 0..D {
                    out[o + c] = if source { (0..D).map(|j| M[c][j] * st[j]).sum::<f32>() + B[c] } else { st[c] };
                }
                let spread = 0.6 * (h + 1) as f32;
                for (c, v) in st.iter_mut().enumerate() {
                    *v = 0.7 * *v + drift[c] + rng.random_range(-spread..spread);
                }
            }
        }
        out
    };
    (0..sequences)
        .map(|_| {
            let start: Vec<f32> = (0..D).map(|_| rng.random_range(-1.5..1.5)).collect();
            let drift: Vec<f32> = (0..D).map(|_| rng.random_range(-0.5..0.5)).collect();
            (run(&start, &drift, &mut rng, false), run(&start, &drift, &mut rng, true))
        })
        .collect()
}

fn config(sequences: usize, rollouts: usize, horizon: usize) -> TrainerConfig {
    let mut cfg = TrainerConfig::paper(D, D, horizon, sequences, rollouts as u64, 16);
    cfg.arch = Arch::Residual;
    cfg.loss = LossForm::PerStep;
    cfg.holdout_fraction = 0.2;
    cfg.holdout_every = 5.0;
    cfg.batch_sequences = 10;
    cfg.epochs = 100;
    cfg.final_epochs = 100;
    cfg.buffer_bytes = 1 << 22;
    cfg.seed = 3;
    cfg.extrapolate = true;
    cfg
}

fn trained(cfg: TrainerConfig, data: &[(Vec<f32>, Vec<f32>)], rollouts: usize) -> Trainer {
    let mut t = Trainer::new(cfg, Device::Cpu).unwrap();
    for (j, (tg, sr)) in data.iter().enumerate() {
        t.add_target_chunk(j, 0, rollouts, tg).unwrap();
        t.add_source_chunk(j, 0, rollouts, sr).unwrap();
    }
    t.finish_ingest();
    t.train_to_end(50, |_| Ok(true)).unwrap();
    t
}

/// Largest error of the exported map's mean Jacobian against `M`.
fn slope_error(t: &Trainer) -> f64 {
    let e = t.extrapolation().unwrap().expect("configured");
    let mut worst = 0.0f64;
    for c in 0..D {
        for j in 0..D {
            worst = worst.max((e.slope[c][j] - f64::from(M[c][j])).abs());
        }
    }
    worst
}

#[test]
fn noise_weights_recover_the_map_better_than_uniform_weights() {
    let (s, r, h) = (80, 6, 6);
    let data = spreading_task(s, r, h, 11);
    let uniform = trained(config(s, r, h), &data, r);
    assert_eq!(uniform.loss_weight_range(), None, "uniform weights report no range");
    let mut cfg = config(s, r, h);
    cfg.loss_weights = LossWeights::Noise;
    let weighted = trained(cfg, &data, r);
    let (lo, hi) = weighted.loss_weight_range().expect("noise weights");
    // The first step is known to 0.01, the last to a spread of 3.6: orders of magnitude.
    assert!(hi / lo > 100.0, "weight range {lo} .. {hi}");
    let (eu, ew) = (slope_error(&uniform), slope_error(&weighted));
    eprintln!("max slope error: uniform {eu:.4}, noise weights {ew:.4}");
    assert!(ew < 0.5 * eu, "noise weights {ew} vs uniform {eu}");
}

#[test]
fn noise_weights_need_the_per_step_loss() {
    let mut cfg = config(10, 2, 3);
    cfg.loss_weights = LossWeights::Noise;
    cfg.loss = LossForm::Cumulative;
    let e = Trainer::new(cfg, Device::Cpu).err().expect("cumulative + noise accepted").to_string();
    assert!(e.contains("--mlp-loss per-step") && !e.contains('\n'), "{e}");
}

#[test]
fn noise_weights_need_two_source_rollouts() {
    // One source rollout per sequence: no variance to weigh by. The error comes at the
    // first loss evaluation, a clear message and no panic (the CLI refuses it earlier).
    let (s, h) = (10, 3);
    let data = spreading_task(s, 1, h, 2);
    let mut cfg = config(s, 1, h);
    cfg.loss_weights = LossWeights::Noise;
    cfg.holdout_fraction = 0.0;
    let mut t = Trainer::new(cfg, Device::Cpu).unwrap();
    for (j, (tg, sr)) in data.iter().enumerate() {
        t.add_target_chunk(j, 0, 1, tg).unwrap();
        t.add_source_chunk(j, 0, 1, sr).unwrap();
    }
    t.finish_ingest();
    let e = t.train_to_end(50, |_| Ok(true)).err().expect("trained without a noise estimate").to_string();
    assert!(e.contains("2 source rollouts"), "{e}");
}
