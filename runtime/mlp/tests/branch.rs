//! The residual network's branch inputs (`TrainerConfig::branch_inputs`) and the
//! non-linearity scores that choose them: on a task whose map bends in one input only,
//! the scores rank that input first and call a linear map linear, and a masked branch
//! never reads the other inputs, however long it trains; a branch restricted to some
//! outputs never writes the others. And the debiased loss
//! (`TrainerConfig::debias`): with independent source and target rollouts the plain loss
//! shrinks the linear part of the map (errors in variables); the debiased one does not.

use lumos_mlp::{Arch, LossForm, Trainer, TrainerConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Device;

const D: usize = 3;

/// Source observation of a state: the identity, but component 2 also bends with x0.
fn source_of(x: &[f32]) -> [f32; D] {
    [x[0], x[1] - 0.5 * x[0], x[2] + 1.5 * (2.0 * x[0]).sin()]
}

/// Per sequence, `(target, source)` chunks of `rollouts` independent rollouts, step-major.
fn bent_task(sequences: usize, rollouts: usize, horizon: usize, seed: u64) -> Vec<(Vec<f32>, Vec<f32>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let run = |drift: &[f32], rng: &mut ChaCha8Rng, map: bool| {
        let mut out = vec![0.0f32; horizon * rollouts * D];
        for r in 0..rollouts {
            let mut st: Vec<f32> = (0..D).map(|_| rng.random_range(-1.0..1.0)).collect();
            for h in 0..horizon {
                let o = (h * rollouts + r) * D;
                let obs = if map { source_of(&st) } else { [st[0], st[1], st[2]] };
                out[o..o + D].copy_from_slice(&obs);
                for (c, v) in st.iter_mut().enumerate() {
                    *v = 0.7 * *v + drift[c] + rng.random_range(-0.3..0.3);
                }
            }
        }
        out
    };
    (0..sequences)
        .map(|_| {
            let drift: Vec<f32> = (0..D).map(|_| rng.random_range(-0.6..0.6)).collect();
            let t = run(&drift, &mut rng, false);
            let s = run(&drift, &mut rng, true);
            (t, s)
        })
        .collect()
}

fn config(sequences: usize, rollouts: usize, horizon: usize) -> TrainerConfig {
    let mut cfg = TrainerConfig::paper(D, D, horizon, sequences, rollouts as u64, 32);
    cfg.arch = Arch::Residual;
    cfg.loss = LossForm::PerStep;
    cfg.holdout_fraction = 0.2;
    cfg.holdout_every = 5.0;
    cfg.batch_sequences = 10;
    cfg.epochs = 300;
    cfg.final_epochs = 300;
    cfg.buffer_bytes = 1 << 22;
    cfg.seed = 5;
    cfg
}

fn trained(cfg: TrainerConfig, data: &[(Vec<f32>, Vec<f32>)], rollouts: usize) -> Trainer {
    let mut t = Trainer::new(cfg, Device::Cpu).unwrap();
    for (j, (tg, sr)) in data.iter().enumerate() {
        t.add_target_chunk(j, 0, rollouts, tg).unwrap();
        t.add_source_chunk(j, 0, rollouts, sr).unwrap();
    }
    t.finish_ingest();
    t
}

#[test]
fn scores_call_the_linear_start_linear_and_rank_the_bending_input_first() {
    let (s, r, h) = (100, 8, 6);
    let data = bent_task(s, r, h, 1);
    let mut t = trained(config(s, r, h), &data, r);
    assert!(t.nonlinearity_scores().unwrap().is_empty(), "no scores before training starts");
    t.start().unwrap();
    // The closed-form start is affine: its Jacobian is the same everywhere.
    let s0 = t.nonlinearity_scores().unwrap();
    assert!(s0.iter().all(|v| *v < 1e-4), "the linear start scores {s0:?}");
    t.train_to_end(50, |_| Ok(true)).unwrap();
    let s1 = t.nonlinearity_scores().unwrap();
    eprintln!("non-linearity scores after training: {s1:?}");
    assert!(s1[0] > 3.0 * s1[1].max(s1[2]), "x0 is the only input the map bends on: {s1:?}");
}

#[test]
fn a_masked_branch_never_reads_the_other_inputs_and_still_fits_the_bend() {
    let (s, r, h) = (100, 8, 6);
    let data = bent_task(s, r, h, 2);
    let mut cfg = config(s, r, h);
    cfg.branch_inputs = Some(vec![0]);
    let mut t = trained(cfg, &data, r);
    t.train_to_end(50, |_| Ok(true)).unwrap();
    let map = t.to_map("bent", "bent", serde_json::Value::Null).unwrap();
    for (i, row) in map.layers[0].w.iter().enumerate() {
        assert_eq!((row[1], row[2]), (0.0, 0.0), "hidden unit {i} reads a masked input");
        assert!(row[0] != 0.0 || i > 0, "the branch reads x0");
    }
    // The masked map beats the linear start on held-out sequences: the bend is in x0.
    let init_loss = t.state().holdout_curve.first().unwrap().1;
    let best = t.state().best.as_ref().unwrap().loss;
    eprintln!("masked branch: held-out loss {best} vs the linear start's {init_loss}");
    assert!(best < 0.7 * init_loss, "held-out loss {best} vs the linear start's {init_loss}");
}

#[test]
fn a_branch_restricted_to_the_bending_output_leaves_the_others_affine() {
    let (s, r, h) = (100, 8, 6);
    let data = bent_task(s, r, h, 3);
    let mut cfg = config(s, r, h);
    cfg.branch_inputs = Some(vec![0]);
    cfg.branch_outputs = Some(vec![2]);
    let mut t = trained(cfg, &data, r);
    t.train_to_end(50, |_| Ok(true)).unwrap();
    let map = t.to_map("bent", "bent", serde_json::Value::Null).unwrap();
    let last = map.layers.last().unwrap();
    assert!(last.w[0].iter().chain(&last.w[1]).all(|w| *w == 0.0), "the branch writes a linear output");
    assert!(last.w[2].iter().any(|w| *w != 0.0), "the branch writes the bending output");
    let best = t.state().best.as_ref().unwrap().loss;
    let init_loss = t.state().holdout_curve.first().unwrap().1;
    eprintln!("output-masked branch: held-out loss {best} vs the linear start's {init_loss}");
    assert!(best < 0.8 * init_loss, "held-out loss {best} vs the linear start's {init_loss}");
}

#[test]
fn branch_inputs_are_checked() {
    let base = config(10, 2, 3);
    for (keep, arch, why) in [
        (vec![0, 3], Arch::Residual, "0..3"),
        (vec![1, 0], Arch::Residual, "increasing"),
        (vec![], Arch::Residual, "distinct"),
        (vec![0], Arch::Plain, "--mlp-arch residual"),
    ] {
        let mut cfg = base.clone();
        cfg.branch_inputs = Some(keep.clone());
        cfg.arch = arch;
        let e = Trainer::new(cfg, Device::Cpu).err().unwrap_or_else(|| panic!("{keep:?} with {arch:?} accepted")).to_string();
        assert!(e.contains(why) && !e.contains('\n'), "{keep:?}: {e}");
        let mut cfg = base.clone();
        cfg.branch_outputs = Some(keep.clone());
        cfg.arch = arch;
        let e = Trainer::new(cfg, Device::Cpu).err().unwrap_or_else(|| panic!("outputs {keep:?} with {arch:?} accepted")).to_string();
        assert!(e.contains(why) && e.contains("--branch-outputs") && !e.contains('\n'), "outputs {keep:?}: {e}");
    }
}

/// The exported map's mean Jacobian entries on the two linear rows (true values 1, 1, -0.5).
fn linear_slopes(t: &Trainer) -> [f64; 3] {
    let e = t.extrapolation().unwrap().expect("configured");
    [e.slope[0][0], e.slope[1][1], e.slope[1][0]]
}

#[test]
fn the_debiased_loss_removes_the_shrinkage_of_noisy_mean_observations() {
    // Few rollouts per sequence: noisy means, so the shrinkage is visible.
    let (s, r, h) = (300, 3, 6);
    let data = bent_task(s, r, h, 4);
    let mut cfg = config(s, r, h);
    cfg.extrapolate = true;
    cfg.branch_inputs = Some(vec![0]);
    cfg.epochs = 200;
    cfg.final_epochs = 200;
    let mut plain = trained(cfg.clone(), &data, r);
    plain.train_to_end(50, |_| Ok(true)).unwrap();
    cfg.debias = true;
    let mut debiased = trained(cfg, &data, r);
    debiased.train_to_end(50, |_| Ok(true)).unwrap();
    let (p, d) = (linear_slopes(&plain), linear_slopes(&debiased));
    eprintln!("linear slopes (true 1, 1, -0.5): plain {p:?}, debiased {d:?}");
    let err = |v: [f64; 3]| (v[0] - 1.0).abs() + (v[1] - 1.0).abs() + (v[2] + 0.5).abs();
    assert!(p[0] < 0.97 && p[1] < 0.97, "the plain loss shrinks the identity rows: {p:?}");
    assert!(err(d) < 0.5 * err(p), "debiased {d:?} vs plain {p:?}");
}
