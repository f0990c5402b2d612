//! Seeded golden test of the online trainer on a tiny recorded batch set
//! (`fixtures/golden.json`: real rotated-swimmer rollouts), against an independent PyTorch
//! implementation of the same schedule (`fixtures/make_golden.py`): every step's eq. 9
//! loss, the frozen normalisation and the final weights.

use lumos_mlp::{StepBudget, Trainer, TrainerConfig};
use serde::Deserialize;
use tch::Device;

#[derive(Deserialize)]
struct Job {
    target: Vec<f32>,
    source: Vec<f32>,
}

#[derive(Deserialize)]
struct Fixture {
    d_t: usize,
    d_s: usize,
    horizon: usize,
    sequences: usize,
    rollouts: usize,
    source_rollouts: usize,
    hidden: usize,
    lr: f64,
    weight_decay: f64,
    schedule: Vec<(Vec<usize>, u64)>,
    jobs: Vec<Job>,
    init: Vec<Vec<f32>>,
    norms: Vec<Vec<f32>>,
    losses: Vec<f64>,
    #[serde(rename = "final")]
    final_params: Vec<Vec<f32>>,
}

fn fixture() -> Fixture {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/golden.json");
    serde_json::from_slice(&std::fs::read(path).expect("fixture")).expect("fixture JSON")
}

fn run(f: &Fixture) -> (Trainer, Vec<f64>) {
    let mut cfg = TrainerConfig::paper(f.d_t, f.d_s, f.horizon, f.sequences, f.rollouts as u64, f.hidden);
    cfg.lr = f.lr;
    cfg.weight_decay = f.weight_decay;
    cfg.warmup_sequences = f.schedule[0].0.len();
    let mut t = Trainer::new(cfg, Device::Cpu).unwrap();
    t.set_params(&f.init).unwrap();
    let mut losses = Vec::new();
    for (jobs, steps) in &f.schedule {
        for &j in jobs {
            t.add_target_chunk(j, 0, f.rollouts, &f.jobs[j].target).unwrap();
            t.add_source_chunk(j, 0, f.source_rollouts, &f.jobs[j].source).unwrap();
        }
        for _ in 0..*steps {
            losses.push(t.step_some(StepBudget::steps(1)).unwrap().last_loss.expect("a step"));
        }
    }
    (t, losses)
}

#[test]
fn online_trainer_matches_the_pytorch_reference() {
    let f = fixture();
    let (t, losses) = run(&f);
    assert_eq!(losses.len(), f.losses.len());
    for (i, (a, b)) in losses.iter().zip(&f.losses).enumerate() {
        assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "step {i}: loss {a} vs PyTorch {b}");
    }
    let n = t.norms().expect("frozen");
    let (im, is) = n.input.as_ref().unwrap();
    let (om, os) = n.output.as_ref().unwrap();
    for (got, want) in [im, is, om, os].into_iter().zip(&f.norms) {
        for (a, b) in got.iter().zip(want) {
            assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "normalisation {a} vs {b}");
        }
    }
    let params = t.params_host().unwrap();
    let mut worst = 0.0f32;
    for (p, q) in params.iter().zip(&f.final_params) {
        for (a, b) in p.iter().zip(q) {
            worst = worst.max((a - b).abs());
        }
    }
    assert!(worst < 2e-5, "final weights differ from PyTorch's by {worst}");
}

#[test]
fn online_trainer_is_deterministic() {
    let f = fixture();
    let (a, la) = run(&f);
    let (b, lb) = run(&f);
    assert_eq!(la, lb);
    assert_eq!(a.params_host().unwrap(), b.params_host().unwrap());
}
