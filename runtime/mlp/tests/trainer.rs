//! Trainer behaviour on synthetic data: learning, online interleaving, determinism,
//! exact resume, the map file, bad input, the buffer cap.

mod common;

use common::{config, feed, synthetic, true_map};
use lumos_mlp::{checkpoint, MlpError, StepBudget, TchUndo, Trainer};
use lumos_stats::map_file::{AnyUndoMap, Undo};
use tch::Device;

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("lumos-mlp-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn learns_a_nonlinear_map_from_feature_sums_only() {
    let s = synthetic(40, 8, 6, 1);
    let mut cfg = config(&s);
    cfg.epochs = 1500;
    let mut t = Trainer::new(cfg, Device::Cpu).unwrap();
    feed(&mut t, &s, &(0..s.sequences).collect::<Vec<_>>());
    t.train_to_end(100, |_| Ok(true)).unwrap();
    let sum = t.loss_summary();
    assert!(sum.last < sum.first / 50.0, "loss {sum:?}");
    // The lifted observations approach the true map on the training distribution.
    let x: Vec<f32> = s.target[3].clone();
    let y = t.lift(&x).unwrap();
    let mut err2 = 0.0f64;
    let mut var2 = 0.0f64;
    for (xi, yi) in x.chunks(3).zip(y.chunks(2)) {
        let u = true_map(xi);
        for c in 0..2 {
            err2 += f64::from(yi[c] - u[c]).powi(2);
            var2 += f64::from(u[c]).powi(2);
        }
    }
    let rel = (err2 / var2).sqrt();
    assert!(rel < 0.15, "relative lifted error {rel}");
}

#[test]
fn steps_start_while_data_still_arrives_and_use_it() {
    let s = synthetic(12, 4, 5, 2);
    let mut t = Trainer::new(config(&s), Device::Cpu).unwrap();
    // Not ready: no step.
    assert_eq!(t.step_some(StepBudget::steps(5)).unwrap().steps, 0);
    feed(&mut t, &s, &[0]);
    // Below the warm-up of 2 sequences: still no step.
    assert_eq!(t.step_some(StepBudget::steps(5)).unwrap().steps, 0);
    feed(&mut t, &s, &[1]);
    assert_eq!(t.step_some(StepBudget::steps(5)).unwrap().steps, 5);
    assert_eq!(t.ready(), vec![0, 1]);
    feed(&mut t, &s, &(2..12).collect::<Vec<_>>());
    assert_eq!(t.step_some(StepBudget::steps(3)).unwrap().steps, 3);
    assert_eq!(t.ready().len(), 12);
    assert!(!t.is_done());
    t.train_to_end(50, |_| Ok(true)).unwrap();
    assert!(t.is_done());
    assert!(t.state().epochs >= 200.0);
    // A time budget takes at least one step when one is due, and stops afterwards.
    assert_eq!(t.step_some(StepBudget::time(std::time::Duration::ZERO)).unwrap().steps, 0, "done: nothing more");
}

#[test]
fn minibatches_count_fractional_epochs() {
    let s = synthetic(10, 3, 4, 3);
    let mut cfg = config(&s);
    cfg.batch_sequences = 4;
    cfg.epochs = 3;
    cfg.final_epochs = 0;
    let mut t = Trainer::new(cfg, Device::Cpu).unwrap();
    feed(&mut t, &s, &(0..10).collect::<Vec<_>>());
    t.train_to_end(1, |_| Ok(true)).unwrap();
    // 3 epochs of 10 sequences in batches of 4, 4, 2.
    assert_eq!(t.state().steps, 9);
    assert!((t.state().epochs - 3.0).abs() < 1e-9);
}

fn run_steps(t: &mut Trainer, n: u64) {
    assert_eq!(t.step_some(StepBudget::steps(n)).unwrap().steps, n);
}

#[test]
fn seeded_runs_are_identical_and_resume_continues_exactly() {
    let s = synthetic(8, 4, 5, 4);
    let mut cfg = config(&s);
    cfg.batch_sequences = 3; // exercises the checkpointed epoch order too
    let make = || {
        let mut t = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        feed(&mut t, &s, &[0, 1, 2, 3, 4]);
        t
    };
    let mut a = make();
    run_steps(&mut a, 7);
    feed(&mut a, &s, &[5, 6, 7]);
    run_steps(&mut a, 13);

    let mut b = make();
    run_steps(&mut b, 7);
    let dir = tmp("resume");
    let path = dir.join("ck.bin");
    checkpoint::save(&b, &path).unwrap();
    drop(b);
    let mut c = checkpoint::load(&path, Device::Cpu).unwrap();
    feed(&mut c, &s, &[5, 6, 7]);
    run_steps(&mut c, 13);
    assert_eq!(a.params_host().unwrap(), c.params_host().unwrap(), "resumed run must match bit for bit");
    let strip = |t: &Trainer| {
        let mut s = t.state().clone();
        s.train_seconds = 0.0;
        s
    };
    assert_eq!(strip(&a), strip(&c));
    // A second save of the resumed trainer round-trips too.
    checkpoint::save(&c, &path).unwrap();
    let d = checkpoint::load(&path, Device::Cpu).unwrap();
    assert_eq!(d.params_host().unwrap(), c.params_host().unwrap());
    assert_eq!(d.buffer().kept_total(), c.buffer().kept_total());
    assert_eq!(d.source_psi(6), c.source_psi(6));
}

#[test]
fn corrupt_and_truncated_checkpoints_fail_in_one_line() {
    let s = synthetic(4, 2, 3, 5);
    let mut t = Trainer::new(config(&s), Device::Cpu).unwrap();
    feed(&mut t, &s, &[0, 1, 2, 3]);
    run_steps(&mut t, 2);
    let dir = tmp("corrupt");
    let good = dir.join("good.bin");
    checkpoint::save(&t, &good).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("truncated.bin", bytes[..bytes.len() - 100].to_vec(), "truncated"),
        ("cut-header.bin", bytes[..40].to_vec(), "truncated"),
        ("flipped.bin", {
            let mut b = bytes.clone();
            let i = b.len() - 50;
            b[i] ^= 0x40;
            b
        }, "corrupt: checksum mismatch"),
        ("garbage.bin", b"{\"not\": \"a checkpoint\"}".to_vec(), "not a lumos MLP checkpoint"),
        ("empty.bin", Vec::new(), "not a lumos MLP checkpoint"),
    ];
    for (name, content, want) in cases {
        let p = dir.join(name);
        std::fs::write(&p, content).unwrap();
        let err = checkpoint::load(&p, Device::Cpu).err().expect("must fail").to_string();
        assert!(err.contains(want) && err.contains(name) && !err.contains('\n'), "{name}: {err}");
    }
    let err = checkpoint::load(&dir.join("missing.bin"), Device::Cpu).err().unwrap().to_string();
    assert!(err.contains("cannot read") && err.contains("missing.bin"), "{err}");
}

#[test]
fn bad_input_is_refused_and_state_unchanged() {
    let s = synthetic(3, 2, 3, 6);
    let mut t = Trainer::new(config(&s), Device::Cpu).unwrap();
    let short = &s.target[0][..s.target[0].len() - 1];
    let e = t.add_target_chunk(0, 0, 2, short).unwrap_err();
    assert!(matches!(e, MlpError::Shape { .. }), "{e}");
    assert!(e.to_string().contains("expected 18"), "{e}");
    let mut nan = s.target[0].clone();
    nan[4] = f32::NAN;
    let e = t.add_target_chunk(0, 0, 2, &nan).unwrap_err();
    assert!(e.to_string().contains("value 4 is not finite"), "{e}");
    let mut inf = s.source[0].clone();
    inf[1] = f32::INFINITY;
    assert!(matches!(t.add_source_chunk(0, 0, 2, &inf).unwrap_err(), MlpError::NonFinite { .. }));
    assert!(matches!(t.add_target_chunk(9, 0, 2, &s.target[0]).unwrap_err(), MlpError::JobOutOfRange { .. }));
    // Nothing was ingested by the failed calls.
    assert_eq!(t.buffer().committed_total(), 0);
    assert_eq!(t.source_rollouts(), 0);
    t.add_target_chunk(0, 0, 2, &s.target[0]).unwrap();
    let e = t.add_target_chunk(0, 1, 2, &s.target[0]).unwrap_err();
    assert!(matches!(e, MlpError::Duplicate { .. }), "{e}");
    assert_eq!(t.target_samples(), 2 * 3);
}

#[test]
fn capped_buffer_keeps_the_same_uniform_subset_in_any_order() {
    let s = synthetic(2, 16, 3, 7);
    let mut cfg = config(&s);
    // Room for 5 rollouts per sequence.
    cfg.buffer_bytes = (2 * 3 * 3 * 4 * 5) as u64 + 7;
    let chunks: Vec<(usize, u64)> = (0..2).flat_map(|j| (0..4).map(move |c| (j, c * 4))).collect();
    let slice = |j: usize, b: u64| -> Vec<f32> {
        // step-major [H][R][d] -> the 4 rollouts b..b+4.
        let mut out = Vec::new();
        for h in 0..3 {
            let o = (h * 16 + b as usize) * 3;
            out.extend_from_slice(&s.target[j][o..o + 12]);
        }
        out
    };
    let kept = |order: &[(usize, u64)]| {
        let mut t = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        for &(j, b) in order {
            t.add_target_chunk(j, b, 4, &slice(j, b)).unwrap();
        }
        assert_eq!(t.buffer().quota_per_sequence(), 5);
        assert_eq!(t.buffer().kept_total(), 10);
        assert_eq!(t.buffer().dropped_rollouts(), 22);
        assert_eq!(t.target_samples(), 32 * 3);
        for j in 0..2 {
            t.add_source_chunk(j, 0, 16, &s.source[j]).unwrap();
        }
        let loss = t.full_loss().unwrap();
        ((0..2).map(|j| t.buffer().kept_rollouts(j)).collect::<Vec<_>>(), loss)
    };
    let mut rev = chunks.clone();
    rev.reverse();
    let (a, la) = kept(&chunks);
    let (b, lb) = kept(&rev);
    assert_eq!(a, b, "kept subset must not depend on arrival order");
    assert!((la - lb).abs() <= 1e-5 * la.abs(), "{la} vs {lb}");
    assert_ne!(a[0], (0..5).collect::<Vec<u64>>(), "a random subset, not the first five");
    let e = match Trainer::new({ let mut c = cfg.clone(); c.buffer_bytes = 10; c }, Device::Cpu) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("tiny cap accepted"),
    };
    assert!(e.contains("raise --buffer-mb"), "{e}");
}

#[test]
fn map_file_round_trip_and_three_evaluators_agree() {
    let s = synthetic(6, 4, 4, 8);
    let mut t = Trainer::new(config(&s), Device::Cpu).unwrap();
    feed(&mut t, &s, &(0..6).collect::<Vec<_>>());
    run_steps(&mut t, 30);
    let map = t.to_map("synthetic", "synthetic-source", serde_json::json!({"test": true})).unwrap();
    let dir = tmp("map");
    let path = dir.join("u.json");
    map.save(&path).unwrap();
    let any = AnyUndoMap::load(&path).unwrap();
    assert_eq!(any.kind(), "mlp");
    assert_eq!((any.d_t(), any.d_s()), (3, 2));
    let AnyUndoMap::Mlp(loaded) = &any else { panic!("kind") };
    assert_eq!(loaded, &map);
    let x = &s.target[2];
    let y_train = t.lift(x).unwrap();
    let y_tch = TchUndo::from_map(loaded, Device::Cpu).unwrap().lift_batch(x).unwrap();
    let mut worst = 0.0f64;
    for (i, xi) in x.chunks(3).enumerate() {
        let xi64: Vec<f64> = xi.iter().map(|&v| f64::from(v)).collect();
        let y_native = any.lift(&xi64).unwrap();
        for c in 0..2 {
            worst = worst.max((y_native[c] - f64::from(y_train[2 * i + c])).abs());
            worst = worst.max(f64::from((y_tch[2 * i + c] - y_train[2 * i + c]).abs()));
        }
    }
    assert!(worst < 1e-5, "evaluators disagree by {worst}");
    let e = any.lift(&[1.0, 2.0]).unwrap_err().to_string();
    assert!(e.contains("expected 3"), "{e}");
}

#[test]
fn a_network_file_restores_a_trained_fork_exactly_and_refuses_others() {
    let s = synthetic(8, 4, 5, 11);
    let mut cfg = config(&s);
    cfg.batch_sequences = 3;
    cfg.epochs = 30;
    cfg.final_epochs = 5;
    cfg.holdout_fraction = 0.25;
    let mut base = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
    feed(&mut base, &s, &(0..8).collect::<Vec<_>>());
    base.finish_ingest();
    let data = checkpoint::data_fingerprint(&base).unwrap();
    let mut other = cfg.clone();
    other.member = 1;
    let fresh = || {
        let mut f = base.fork(other.clone()).unwrap();
        f.finish_ingest();
        f
    };
    // Half-trained, saved, restored onto a fresh fork: training on continues bit for bit.
    let mut a = fresh();
    run_steps(&mut a, 20);
    let dir = tmp("network");
    let path = dir.join("member-1.net");
    checkpoint::save_network(&a, data, &path).unwrap();
    assert!(std::fs::metadata(&path).unwrap().len() < 200_000, "a network file carries no data");
    let mut b = fresh();
    checkpoint::load_network(&mut b, data, &path).unwrap();
    assert_eq!(a.params_host().unwrap(), b.params_host().unwrap());
    a.train_to_end(7, |_| Ok(true)).unwrap();
    b.train_to_end(7, |_| Ok(true)).unwrap();
    assert_eq!(a.params_host().unwrap(), b.params_host().unwrap(), "restored network must continue bit for bit");
    assert_eq!(a.holdout_losses().unwrap(), b.holdout_losses().unwrap());
    assert!(a.state().best.is_some());
    assert_eq!(a.export_params().iter().map(|p| Vec::<f32>::try_from(p.flatten(0, -1)).unwrap()).collect::<Vec<_>>(),
               b.export_params().iter().map(|p| Vec::<f32>::try_from(p.flatten(0, -1)).unwrap()).collect::<Vec<_>>());

    // Other data, another configuration, a corrupt file: one-line errors, `onto` untouched.
    let mut c = fresh();
    let before = c.params_host().unwrap();
    let e = checkpoint::load_network(&mut c, data ^ 1, &path).unwrap_err().to_string();
    assert!(e.contains("trained on other data") && e.contains("member-1.net") && !e.contains('\n'), "{e}");
    let mut d = base.fork(cfg.clone()).unwrap();
    let e = checkpoint::load_network(&mut d, data, &path).unwrap_err().to_string();
    assert!(e.contains("another configuration"), "{e}");
    let mut bytes = std::fs::read(&path).unwrap();
    let i = bytes.len() - 30;
    bytes[i] ^= 0x10;
    let bad = dir.join("flipped.net");
    std::fs::write(&bad, bytes).unwrap();
    let e = checkpoint::load_network(&mut c, data, &bad).unwrap_err().to_string();
    assert!(e.contains("checksum mismatch"), "{e}");
    // A full checkpoint is not a network file, and the reverse.
    let ck = dir.join("full.ck");
    checkpoint::save(&a, &ck).unwrap();
    let e = checkpoint::load_network(&mut c, data, &ck).unwrap_err().to_string();
    assert!(e.contains("not a network file"), "{e}");
    assert!(checkpoint::load(&path, Device::Cpu).is_err());
    assert_eq!(c.params_host().unwrap(), before);
    // Another trainer's data has another fingerprint.
    let s2 = synthetic(8, 4, 5, 12);
    let mut t2 = Trainer::new(cfg, Device::Cpu).unwrap();
    feed(&mut t2, &s2, &(0..8).collect::<Vec<_>>());
    assert_ne!(checkpoint::data_fingerprint(&t2).unwrap(), data);
}
