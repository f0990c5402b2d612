//! Synthetic data for the trainer tests: target rollouts from a seeded linear-Gaussian
//! process, and source chunks equal to a known map applied to the *same* rollouts, so
//! the eq. 9 optimum is that map (up to what the data identifies).
#![allow(dead_code)]

use lumos_mlp::{Trainer, TrainerConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub struct Synthetic {
    pub d_t: usize,
    pub d_s: usize,
    pub horizon: usize,
    pub sequences: usize,
    pub rollouts: usize,
    /// Per job: target chunk step-major `[H][R][d_t]`.
    pub target: Vec<Vec<f32>>,
    /// Per job: source chunk step-major `[H][R][d_s]` (= map(target)).
    pub source: Vec<Vec<f32>>,
}

/// `y = tanh(x0 + 0.5 x1), x1 * x2 - x0` style non-linear map from d_t = 3 to d_s = 2.
pub fn true_map(x: &[f32]) -> [f32; 2] {
    [(x[0] + 0.5 * x[1]).tanh(), 0.5 * x[1] * x[2] - x[0]]
}

pub fn synthetic(sequences: usize, rollouts: usize, horizon: usize, seed: u64) -> Synthetic {
    let (d_t, d_s) = (3, 2);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut target = Vec::new();
    let mut source = Vec::new();
    for _ in 0..sequences {
        let drift: Vec<f32> = (0..d_t).map(|_| rng.random_range(-0.3..0.3)).collect();
        let mut states: Vec<Vec<f32>> = (0..rollouts).map(|_| (0..d_t).map(|_| rng.random_range(-0.5..0.5)).collect()).collect();
        let mut t = vec![0.0f32; horizon * rollouts * d_t];
        let mut s = vec![0.0f32; horizon * rollouts * d_s];
        for h in 0..horizon {
            for (r, st) in states.iter_mut().enumerate() {
                let o = (h * rollouts + r) * d_t;
                t[o..o + d_t].copy_from_slice(st);
                let y = true_map(st);
                let o = (h * rollouts + r) * d_s;
                s[o..o + d_s].copy_from_slice(&y);
                for (c, v) in st.iter_mut().enumerate() {
                    *v = 0.9 * *v + drift[c] + rng.random_range(-0.1..0.1);
                }
            }
        }
        target.push(t);
        source.push(s);
    }
    Synthetic { d_t, d_s, horizon, sequences, rollouts, target, source }
}

pub fn config(s: &Synthetic) -> TrainerConfig {
    let mut cfg = TrainerConfig::paper(s.d_t, s.d_s, s.horizon, s.sequences, s.rollouts as u64, 32);
    cfg.epochs = 200;
    cfg.final_epochs = 10;
    cfg.warmup_sequences = 2;
    cfg.buffer_bytes = 1 << 24;
    cfg.seed = 5;
    cfg
}

/// Feeds every chunk (target then source) of jobs in `order`, as one chunk per role.
pub fn feed(t: &mut Trainer, s: &Synthetic, order: &[usize]) {
    for &j in order {
        t.add_target_chunk(j, 0, s.rollouts, &s.target[j]).unwrap();
        t.add_source_chunk(j, 0, s.rollouts, &s.source[j]).unwrap();
    }
}
