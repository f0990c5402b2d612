//! The residual architecture, the per-step loss, held-out model selection and the linear
//! tail: the closed-form start is LUMOS-LIN's fit, held-out sequences never reach the
//! gradient, the export is the best held-out weights, the tail extends the map linearly,
//! and checkpoints resume all of it exactly.

use lumos_mlp::{checkpoint, Arch, LossForm, MlpError, StepBudget, TchUndo, Trainer, TrainerConfig};
use lumos_stats::fit::{fit_lin, Equations, LinFitOptions};
use lumos_stats::map_file::{AnyUndoMap, Undo};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Device;

/// An affine target task with independent source and target rollouts (so the per-step
/// means carry sampling noise on both sides, as in a real calibration):
/// `x_S = M x + c` for the state `x`, the target observing `x` itself.
struct Linear {
    d: usize,
    horizon: usize,
    sequences: usize,
    rollouts: usize,
    m: Vec<f32>,
    c: Vec<f32>,
    target: Vec<Vec<f32>>,
    source: Vec<Vec<f32>>,
}

fn rollouts(rng: &mut ChaCha8Rng, drift: &[f32], n: usize, h: usize) -> Vec<Vec<Vec<f32>>> {
    let d = drift.len();
    (0..n)
        .map(|_| {
            let mut st: Vec<f32> = (0..d).map(|_| rng.random_range(-0.5..0.5)).collect();
            (0..h)
                .map(|_| {
                    let out = st.clone();
                    for (c, v) in st.iter_mut().enumerate() {
                        *v = 0.8 * *v + drift[c] + rng.random_range(-0.2..0.2);
                    }
                    out
                })
                .collect()
        })
        .collect()
}

fn linear_task(sequences: usize, rollouts_n: usize, horizon: usize, seed: u64) -> Linear {
    let d = 3;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let m: Vec<f32> = vec![1.0, 0.5, 0.0, -0.3, 1.0, 0.2, 0.0, 0.4, -1.0];
    let c = vec![0.3, -0.2, 0.1];
    let (mut target, mut source) = (Vec::new(), Vec::new());
    for _ in 0..sequences {
        let drift: Vec<f32> = (0..d).map(|_| rng.random_range(-0.4..0.4)).collect();
        let tr = rollouts(&mut rng, &drift, rollouts_n, horizon);
        let sr = rollouts(&mut rng, &drift, rollouts_n, horizon);
        let mut t = vec![0.0f32; horizon * rollouts_n * d];
        let mut s = vec![0.0f32; horizon * rollouts_n * d];
        for h in 0..horizon {
            for r in 0..rollouts_n {
                let o = (h * rollouts_n + r) * d;
                t[o..o + d].copy_from_slice(&tr[r][h]);
                for i in 0..d {
                    s[o + i] = c[i] + (0..d).map(|j| m[i * d + j] * sr[r][h][j]).sum::<f32>();
                }
            }
        }
        target.push(t);
        source.push(s);
    }
    Linear { d, horizon, sequences, rollouts: rollouts_n, m, c, target, source }
}

fn config(l: &Linear) -> TrainerConfig {
    let mut cfg = TrainerConfig::paper(l.d, l.d, l.horizon, l.sequences, l.rollouts as u64, 16);
    cfg.arch = Arch::Residual;
    cfg.loss = LossForm::PerStep;
    cfg.holdout_fraction = 0.2;
    cfg.holdout_every = 2.0;
    cfg.extrapolate = true;
    cfg.batch_sequences = 8;
    cfg.epochs = 20;
    cfg.final_epochs = 20;
    cfg.buffer_bytes = 1 << 22;
    cfg.seed = 3;
    cfg
}

fn feed(t: &mut Trainer, l: &Linear) {
    for j in 0..l.sequences {
        t.add_target_chunk(j, 0, l.rollouts, &l.target[j]).unwrap();
        t.add_source_chunk(j, 0, l.rollouts, &l.source[j]).unwrap();
    }
    t.finish_ingest();
}

/// LUMOS-LIN (faer) on the training sequences' per-step means: `(A, b)`, row-major `A`.
fn faer_fit(t: &Trainer, l: &Linear) -> (Vec<f64>, Vec<f64>) {
    let (d, h, r) = (l.d, l.horizon, l.rollouts);
    let mut eq = Equations::new(d, d, true);
    for j in t.train_ready() {
        for step in 0..h {
            let mean = |v: &[f32]| (0..d).map(|i| (0..r).map(|k| f64::from(v[(step * r + k) * d + i])).sum::<f64>() / r as f64).collect::<Vec<f64>>();
            eq.push_job(&mean(&l.source[j]), &mean(&l.target[j])).unwrap();
        }
    }
    let fit = fit_lin(&eq, &LinFitOptions { affine: true, ..LinFitOptions::default() }).unwrap();
    (fit.a, fit.b.unwrap())
}

fn affine(a: &[f64], b: &[f64], x: &[f32]) -> Vec<f64> {
    let d = b.len();
    x.chunks(d).flat_map(|xi| (0..d).map(move |i| b[i] + (0..d).map(|j| a[i * d + j] * f64::from(xi[j])).sum::<f64>())).collect()
}

/// RMS of `y - want` over the RMS spread of `want`.
fn rel(y: &[f32], want: &[f64]) -> f64 {
    let mean = want.iter().sum::<f64>() / want.len() as f64;
    let e: f64 = y.iter().zip(want).map(|(a, b)| (f64::from(*a) - b).powi(2)).sum();
    let v: f64 = want.iter().map(|b| (b - mean).powi(2)).sum();
    (e / v).sqrt()
}

#[test]
fn residual_start_is_the_faer_lin_fit_and_stays_near_it_on_a_linear_task() {
    let l = linear_task(40, 8, 6, 1);
    let mut t = Trainer::new(config(&l), Device::Cpu).unwrap();
    feed(&mut t, &l);
    assert!(t.start().unwrap());
    let (a, b) = faer_fit(&t, &l);
    let init = t.state().residual_init.clone().unwrap();
    assert_eq!(init.rank, l.d + 1);
    for (x, y) in init.a.iter().zip(&a) {
        assert!((x - y).abs() < 1e-9, "start A {x} vs faer {y}");
    }
    // The fit recovers the map (noise only): within 0.1 per entry.
    for (x, y) in a.iter().zip(&l.m) {
        assert!((x - f64::from(*y)).abs() < 0.1, "A {x} vs true {y}");
    }
    for (x, y) in b.iter().zip(&l.c) {
        assert!((x - f64::from(*y)).abs() < 0.1, "b {x} vs true {y}");
    }
    // Before any step, the network is exactly the linear fit (up to f32): its hidden
    // layer is hidden behind a zero last layer.
    let x: Vec<f32> = l.target.iter().take(6).flatten().copied().collect();
    let want = affine(&a, &b, &x);
    let r0 = rel(&t.lift(&x).unwrap(), &want);
    assert!(r0 < 1e-5, "start vs faer LIN: relative RMS {r0}");
    // A few epochs later it is still within 5 % of the linear fit: a linear task leaves
    // the non-linear correction only noise to fit.
    t.train_to_end(20, |_| Ok(true)).unwrap();
    assert!(t.state().epochs >= 20.0);
    let r1 = rel(&t.lift(&x).unwrap(), &want);
    assert!(r1 < 0.05, "after {} epochs vs faer LIN: relative RMS {r1}", t.state().epochs);
    eprintln!("residual vs faer LIN, relative RMS of the lifted observations: {r0:.2e} at the start, {r1:.4} after {} epochs", t.state().epochs);
}

#[test]
fn at_its_start_the_tail_slope_is_the_linear_fit_so_the_map_stays_affine_outside_the_box() {
    let l = linear_task(30, 6, 5, 2);
    let mut t = Trainer::new(config(&l), Device::Cpu).unwrap();
    feed(&mut t, &l);
    t.start().unwrap();
    let (a, b) = faer_fit(&t, &l);
    let e = t.extrapolation().unwrap().expect("configured");
    for i in 0..l.d {
        for j in 0..l.d {
            assert!((e.slope[i][j] - a[i * l.d + j]).abs() < 1e-4, "slope[{i}][{j}] {} vs A {}", e.slope[i][j], a[i * l.d + j]);
        }
    }
    // The box is the data's range; far outside it, the map is the same affine function.
    let all: Vec<f32> = l.target.iter().flatten().copied().collect();
    for j in 0..l.d {
        let (lo, hi) = all.iter().skip(j).step_by(l.d).fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        assert_eq!((e.lo[j], e.hi[j]), (f64::from(lo), f64::from(hi)));
    }
    let far = [10.0f32, -7.0, 3.0, -20.0, 0.0, 15.0];
    let r = rel(&t.lift(&far).unwrap(), &affine(&a, &b, &far));
    assert!(r < 1e-5, "outside the box: relative RMS {r}");
}

#[test]
fn held_out_sequences_never_reach_the_gradient() {
    let l = linear_task(20, 4, 5, 3);
    let run = |scramble: bool| {
        let mut l2 = linear_task(20, 4, 5, 3);
        let mut t = Trainer::new(config(&l), Device::Cpu).unwrap();
        if scramble {
            for j in (0..l.sequences).filter(|&j| t.is_held_out(j)) {
                l2.source[j].iter_mut().for_each(|v| *v = -3.0 * *v + 1.0);
            }
        }
        feed(&mut t, &l2);
        assert_eq!(t.step_some(StepBudget::steps(12)).unwrap().steps, 12);
        (t.params_host().unwrap(), t.holdout_loss().unwrap().unwrap(), t.holdout_ready().len(), t.train_ready().len())
    };
    let (pa, la, ha, ta) = run(false);
    let (pb, lb, hb, tb) = run(true);
    assert_eq!((ha, ta, hb, tb), (4, 16, 4, 16), "20 % of 20 sequences held out");
    assert_eq!(pa, pb, "held-out labels must not change the trained weights");
    assert!(lb > 10.0 * la, "the held-out loss sees them: {la} vs {lb}");
}

#[test]
fn the_export_is_the_best_held_out_weights_and_patience_stops_early() {
    let l = linear_task(20, 4, 5, 4);
    let mut cfg = config(&l);
    // A learning rate that can only make things worse: the start (the linear fit) wins.
    cfg.lr = 0.5;
    cfg.patience = 4;
    cfg.holdout_every = 1.0;
    cfg.epochs = 200;
    cfg.final_epochs = 200;
    let mut t = Trainer::new(cfg, Device::Cpu).unwrap();
    feed(&mut t, &l);
    t.start().unwrap();
    let x: Vec<f32> = l.target[0].clone();
    let start = t.lift(&x).unwrap();
    t.train_to_end(5, |_| Ok(true)).unwrap();
    let st = t.state();
    assert!(st.stopped_early && st.epochs < 20.0, "stopped at {} epochs", st.epochs);
    let best = st.best.clone().unwrap();
    let min = st.holdout_curve.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    assert_eq!(best.loss, min);
    assert_eq!(best.epochs, 0.0, "curve {:?}", st.holdout_curve);
    assert_eq!(t.lift(&x).unwrap(), start, "the exported map is the best (here: starting) weights");
    assert_ne!(t.params_host().unwrap(), t.export_params().iter().map(|p| Vec::<f32>::try_from(p.flatten(0, -1)).unwrap()).collect::<Vec<_>>());
}

#[test]
fn residual_map_with_tail_round_trips_and_three_evaluators_agree() {
    let l = linear_task(16, 4, 5, 5);
    let mut t = Trainer::new(config(&l), Device::Cpu).unwrap();
    feed(&mut t, &l);
    t.train_to_end(10, |_| Ok(true)).unwrap();
    let map = t.to_map("synthetic", "synthetic-source", serde_json::json!({})).unwrap();
    assert!(map.skip.is_some() && map.extrapolation.is_some());
    let dir = std::env::temp_dir().join(format!("lumos-mlp-residual-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("u.json");
    map.save(&path).unwrap();
    let any = AnyUndoMap::load(&path).unwrap();
    let AnyUndoMap::Mlp(loaded) = &any else { panic!("kind") };
    assert_eq!(loaded, &map);
    // Inside and far outside the box.
    let mut x: Vec<f32> = l.target[1].clone();
    x.extend_from_slice(&[5.0, -4.0, 9.0, -6.0, 0.1, -8.0]);
    let y_train = t.lift(&x).unwrap();
    let y_tch = TchUndo::from_map(loaded, Device::Cpu).unwrap().lift_batch(&x).unwrap();
    let mut worst = 0.0f64;
    for (i, xi) in x.chunks(3).enumerate() {
        let xi64: Vec<f64> = xi.iter().map(|&v| f64::from(v)).collect();
        let y_native = any.lift(&xi64).unwrap();
        for c in 0..3 {
            worst = worst.max((y_native[c] - f64::from(y_train[3 * i + c])).abs() / (1.0 + y_native[c].abs()));
            worst = worst.max(f64::from((y_tch[3 * i + c] - y_train[3 * i + c]).abs()) / (1.0 + y_native[c].abs()));
        }
    }
    assert!(worst < 1e-5, "evaluators disagree by {worst}");
}

#[test]
fn residual_training_with_holdout_resumes_exactly() {
    let l = linear_task(12, 4, 4, 6);
    let mut cfg = config(&l);
    cfg.batch_sequences = 3;
    cfg.holdout_every = 1.5;
    let mut a = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
    feed(&mut a, &l);
    assert_eq!(a.step_some(StepBudget::steps(25)).unwrap().steps, 25);
    let mut b = Trainer::new(cfg, Device::Cpu).unwrap();
    feed(&mut b, &l);
    assert_eq!(b.step_some(StepBudget::steps(11)).unwrap().steps, 11);
    let path = std::env::temp_dir().join(format!("lumos-mlp-residual-ck-{}.bin", std::process::id()));
    checkpoint::save(&b, &path).unwrap();
    drop(b);
    let mut c = checkpoint::load(&path, Device::Cpu).unwrap();
    assert_eq!(c.step_some(StepBudget::steps(14)).unwrap().steps, 14);
    assert_eq!(a.params_host().unwrap(), c.params_host().unwrap());
    let host = |t: &Trainer| t.export_params().iter().map(|p| Vec::<f32>::try_from(p.flatten(0, -1)).unwrap()).collect::<Vec<_>>();
    assert_eq!(host(&a), host(&c), "the best held-out weights resume too");
    let strip = |t: &Trainer| {
        let mut s = t.state().clone();
        s.train_seconds = 0.0;
        s
    };
    assert_eq!(strip(&a), strip(&c));
    assert!(a.state().holdout_curve.len() > 3 && a.state().best.is_some());
    let _ = std::fs::remove_file(&path);
}

#[test]
fn retrain_keeps_the_data_and_refuses_another_plan() {
    let l = linear_task(10, 4, 4, 7);
    let mut cfg = config(&l);
    cfg.arch = Arch::Plain;
    cfg.loss = LossForm::Cumulative;
    cfg.holdout_fraction = 0.0;
    let mut t = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
    feed(&mut t, &l);
    t.step_some(StepBudget::steps(3)).unwrap();
    let samples = t.target_samples();
    let mut other = cfg.clone();
    other.horizon = 5;
    let e = match Trainer::new(cfg.clone(), Device::Cpu).unwrap().retrain(other) {
        Err(e) => e,
        Ok(_) => panic!("another plan accepted"),
    };
    assert!(matches!(e, MlpError::Config(_)) && e.to_string().contains("horizon 4"), "{e}");
    let mut fresh = cfg;
    fresh.arch = Arch::Residual;
    fresh.loss = LossForm::PerStep;
    fresh.holdout_fraction = 0.2;
    let mut r = t.retrain(fresh).unwrap();
    assert_eq!(r.target_samples(), samples);
    assert_eq!((r.state().steps, r.ready().len()), (0, 10));
    r.finish_ingest();
    r.train_to_end(10, |_| Ok(true)).unwrap();
    assert!(r.state().residual_init.is_some() && r.state().best.is_some());
}
