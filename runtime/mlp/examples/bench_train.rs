//! Training throughput of the LUMOS trainer (epochs/s, rollouts/s), on synthetic data of a
//! task's shape or on a checkpoint's real data.
//!
//! ```text
//! bench_train --shape S,K,H,DT,DS,HIDDEN [--epochs N] [--device cpu|cuda|auto] [--threads T]
//!             [--batch B] [--residual] [--branch-inputs I,J,..] [--fast-loss] [--default-malloc]
//! bench_train --checkpoint ck.bin [--epochs N] [--device ...] [--map out.json --task T --source S]
//! bench_train --checkpoint ck.bin --scores   (the non-linearity scores `auto` ranks by)
//! bench_train --checkpoint ck.bin|--shape ... --slopes [--repeats R]   (the extrapolation slope: closed form vs backward passes)
//! bench_train --checkpoint ck.bin --retrain [--arch plain|residual] [--loss per-step|cumulative]
//!             [--holdout F] [--batch B] [--extrapolate linear|none] [--patience P] --epochs N --map out.json ...
//! ```
//! Prints one JSON line: shape, device, epochs, seconds, epochs_per_s, rollouts_per_s,
//! obs_per_s, first/last loss. `--checkpoint` continues the checkpoint's training for
//! `--epochs` more epochs (e.g. a CPU-sampled paper-budget run trained on a GPU) and can
//! write the resulting map; with `--retrain` it trains a fresh network on the checkpoint's
//! data instead (what `lumos calibrate --resume ck.bin --retrain` does), `--epochs` in all.
use std::time::Instant;

use lumos_mlp::tch::{self, Device};
use lumos_mlp::{checkpoint, Arch, DeviceChoice, LossForm, StepBudget, Trainer, TrainerConfig};
use rand::{Rng, SeedableRng};

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned())
}

fn main() {
    if let Err(e) = run() {
        eprintln!("bench_train: error: {e}");
        std::process::exit(2);
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let device = match arg(&args, "--device").as_deref() {
        Some("cpu") => DeviceChoice::Cpu,
        Some("cuda") => DeviceChoice::Cuda,
        _ => DeviceChoice::Auto,
    }
    .resolve()?;
    if let Some(t) = arg(&args, "--threads") {
        tch::set_num_threads(t.parse()?);
    }
    if !args.iter().any(|a| a == "--default-malloc") {
        lumos_mlp::keep_freed_memory();
    }
    let epochs: u64 = arg(&args, "--epochs").map(|s| s.parse()).transpose()?.unwrap_or(20);
    if args.iter().any(|a| a == "--retrain") {
        return retrain(&args, device, epochs);
    }
    let (mut trainer, shape) = if let Some(ck) = arg(&args, "--checkpoint") {
        let t = checkpoint::load(std::path::Path::new(&ck), device)?;
        let c = t.config().clone();
        let shape = format!("{},{},{},{},{},{:?}", c.sequences, t.buffer().quota_per_sequence(), c.horizon, c.d_t, c.d_s, c.hidden);
        (t, shape)
    } else {
        let s = arg(&args, "--shape").unwrap_or_else(|| "500,10,17,17,17,128".into());
        let v: Vec<usize> = s.split(',').map(|x| x.parse()).collect::<Result<_, _>>()?;
        let [seqs, k, h, d_t, d_s, hidden] = v[..] else { return Err("--shape needs S,K,H,DT,DS,HIDDEN".into()) };
        let mut cfg = TrainerConfig::paper(d_t, d_s, h, seqs, k as u64, hidden);
        cfg.buffer_bytes = (seqs * k * h * d_t * 4) as u64;
        cfg.epochs = 1_000_000;
        cfg.fast_loss = args.iter().any(|a| a == "--fast-loss");
        cfg.batch_sequences = arg(&args, "--batch").map(|s| s.parse()).transpose()?.unwrap_or(0);
        if args.iter().any(|a| a == "--residual") {
            cfg.arch = lumos_mlp::Arch::Residual;
        }
        cfg.branch_inputs = arg(&args, "--branch-inputs").map(|s| s.split(',').map(|x| x.parse()).collect::<Result<_, _>>()).transpose()?;
        let mut t = Trainer::new(cfg, device)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for j in 0..seqs {
            let x: Vec<f32> = (0..h * k * d_t).map(|_| rng.random_range(-1.0..1.0)).collect();
            t.add_target_chunk(j, 0, k, &x)?;
            let y: Vec<f32> = (0..h * d_s).map(|_| rng.random_range(-1.0..1.0)).collect();
            t.add_source_chunk(j, 0, 1, &y)?;
        }
        t.finish_ingest();
        (t, s)
    };
    if args.iter().any(|a| a == "--scores") {
        // The non-linearity scores `--branch-inputs auto` ranks by, of the checkpoint's
        // exported weights (a diagnostic: which components a search will try first).
        let scores = trainer.nonlinearity_scores()?;
        let mut order: Vec<usize> = (0..scores.len()).collect();
        order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
        println!("{}", serde_json::json!({ "shape": shape, "scores": scores, "ranked": order }));
        return Ok(());
    }
    if args.iter().any(|a| a == "--slopes") {
        return slopes(&args, &mut trainer, &shape, device);
    }
    // One step to freeze the normalisation and warm up kernels (and CUDA), not timed.
    trainer.step_some(StepBudget::steps(1))?;
    let target = trainer.state().epochs + epochs as f64;
    let cfg = trainer.config().clone();
    trainer.set_schedule(cfg.epochs.max(target.ceil() as u64), 0)?;
    trainer.finish_ingest();
    let (e0, s0, c0) = (trainer.state().epochs, trainer.state().steps, trainer.state().train_seconds);
    let t0 = Instant::now();
    while trainer.state().epochs < target {
        trainer.step_some(StepBudget::steps(1))?;
    }
    if let Device::Cuda(_) = device {
        tch::Cuda::synchronize(0);
    }
    let secs = t0.elapsed().as_secs_f64();
    let done = trainer.state().epochs - e0;
    let kept = trainer.buffer().kept_total() as f64;
    let losses = &trainer.state().losses;
    let out = serde_json::json!({
        "shape": shape,
        "fast_loss": cfg.fast_loss,
        "arch": cfg.arch.name(),
        "branch_inputs": cfg.branch_inputs,
        "device": format!("{device:?}"),
        "threads": tch::get_num_threads(),
        "epochs": done,
        "steps": trainer.state().steps - s0,
        "seconds": secs,
        "train_seconds": trainer.state().train_seconds - c0,
        "epochs_per_s": done / secs,
        "rollouts_per_s": kept * done / secs,
        "obs_per_s": kept * done * cfg.horizon as f64 / secs,
        "first_loss": losses.first(),
        "last_loss": losses.last(),
        "total_epochs": trainer.state().epochs,
    });
    if let Some(path) = arg(&args, "--map") {
        let task = arg(&args, "--task").unwrap_or_default();
        let source = arg(&args, "--source").unwrap_or_default();
        trainer.to_map(&task, &source, out.clone())?.save(&path)?;
    }
    if let Some(path) = arg(&args, "--save-checkpoint") {
        checkpoint::save(&trainer, std::path::Path::new(&path))?;
    }
    println!("{out}");
    Ok(())
}

/// `--slopes`: the extrapolation slope (the map's mean Jacobian over the kept rows) in
/// closed form against the d_S backward passes it replaced (session 20), timed on the same
/// weights: medians of `--repeats` runs (default 3) and the largest difference.
fn slopes(args: &[String], trainer: &mut Trainer, shape: &str, device: Device) -> Result<(), Box<dyn std::error::Error>> {
    if trainer.state().steps == 0 {
        // A synthetic network: a few steps, so the weights are not the initial ones.
        trainer.step_some(StepBudget::steps(3))?;
    }
    let repeats: usize = arg(args, "--repeats").map(|s| s.parse()).transpose()?.unwrap_or(3).max(1);
    let sync = || {
        if let Device::Cuda(_) = device {
            tch::Cuda::synchronize(0);
        }
    };
    let time = |f: &dyn Fn() -> Result<Option<Vec<Vec<f64>>>, lumos_mlp::MlpError>| -> Result<(f64, Vec<Vec<f64>>), Box<dyn std::error::Error>> {
        let mut secs = Vec::new();
        let mut last = Vec::new();
        for _ in 0..repeats {
            let t0 = Instant::now();
            last = f()?.ok_or("no kept rows, or more than two hidden layers")?;
            sync();
            secs.push(t0.elapsed().as_secs_f64());
        }
        secs.sort_by(f64::total_cmp);
        Ok((secs[repeats / 2], last))
    };
    let (closed_s, a) = time(&|| trainer.mean_jacobian_closed_form())?;
    let (backward_s, b) = time(&|| trainer.mean_jacobian_backward())?;
    let scale = b.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    let worst = a.iter().flatten().zip(b.iter().flatten()).map(|(x, y)| (x - y).abs()).fold(0.0f64, f64::max);
    println!(
        "{}",
        serde_json::json!({
            "shape": shape, "rows": trainer.buffer().kept_total() as usize * trainer.config().horizon,
            "device": format!("{device:?}"), "threads": tch::get_num_threads(), "repeats": repeats,
            "closed_form_s": closed_s, "backward_s": backward_s, "speedup": backward_s / closed_s,
            "max_abs_diff": worst, "max_abs_slope": scale,
        })
    );
    Ok(())
}

/// `--retrain`: a fresh network on a checkpoint's data, trained to the end of its schedule
/// (held-out selection and extrapolation included), then the map.
fn retrain(args: &[String], device: Device, epochs: u64) -> Result<(), Box<dyn std::error::Error>> {
    let ck = arg(args, "--checkpoint").ok_or("--retrain needs --checkpoint")?;
    let t = checkpoint::load(std::path::Path::new(&ck), device)?;
    let mut cfg = t.config().clone();
    cfg.arch = match arg(args, "--arch").as_deref() {
        Some("plain") => Arch::Plain,
        _ => Arch::Residual,
    };
    cfg.loss = match arg(args, "--loss").as_deref() {
        Some("cumulative") => LossForm::Cumulative,
        _ => LossForm::PerStep,
    };
    cfg.holdout_fraction = arg(args, "--holdout").map(|s| s.parse()).transpose()?.unwrap_or(0.1);
    cfg.batch_sequences = arg(args, "--batch").map(|s| s.parse()).transpose()?.unwrap_or(25);
    cfg.patience = arg(args, "--patience").map(|s| s.parse()).transpose()?.unwrap_or(0);
    cfg.extrapolate = arg(args, "--extrapolate").as_deref() != Some("none");
    cfg.epochs = epochs;
    cfg.final_epochs = epochs;
    let mut t = t.retrain(cfg)?;
    let t0 = Instant::now();
    t.train_to_end(50, |_| Ok(true))?;
    if let Device::Cuda(_) = device {
        tch::Cuda::synchronize(0);
    }
    let secs = t0.elapsed().as_secs_f64();
    let out = serde_json::json!({
        "checkpoint": ck,
        "device": format!("{device:?}"),
        "arch": t.config().arch.name(),
        "loss": t.config().loss.name(),
        "epochs": t.state().epochs,
        "steps": t.state().steps,
        "seconds": secs,
        "best": t.state().best,
        "holdout_curve": t.state().holdout_curve,
        "final_loss": t.full_loss()?,
        "final_loss_eq9": t.loss_of(LossForm::Cumulative, false)?,
    });
    if let Some(path) = arg(args, "--map") {
        let task = arg(args, "--task").unwrap_or_default();
        let source = arg(args, "--source").unwrap_or_default();
        t.to_map(&task, &source, out.clone())?.save(&path)?;
    }
    println!("{out}");
    Ok(())
}
