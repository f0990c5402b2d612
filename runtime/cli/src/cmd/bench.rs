//! `lumos bench`: the benchmark suite's entry point. `fit` runs in process; the others run
//! the project's benchmark scripts (each measures lumos against its baseline in the same run).

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use lumos_service::project::Project;
use lumos_stats::fit::{fit_lin, Equations, LinFitOptions};

/// `lumos bench` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum Cmd {
    /// LUMOS-LIN fit time (faer thin SVD) at several d_T, against numpy.linalg.lstsq on the same sizes.
    Fit(FitArgs),
    /// Calibration throughput against raw mujoco.rollout and Gymnasium vector envs (sim_bridge/scripts/bench_calibrate.py).
    Calibrate(ScriptArgs),
    /// Deployment-loop latency against a Unix-socket loop (sim_bridge/scripts/bench_deploy.py).
    Deploy(ScriptArgs),
    /// Batched pixel rendering against mujoco.Renderer loops (sim_bridge/scripts/bench_render.py).
    Render(ScriptArgs),
    /// Runtime ingest alone (Rust publisher → iceoryx2 → accumulators), GB/s and fraction of memcpy.
    Ingest(super::bench_ingest::IngestArgs),
}

/// Flags of `lumos bench fit`.
#[derive(Debug, clap::Args)]
pub struct FitArgs {
    /// Target dimensions d_T to time (d_S = d_T / 10 for d_T > 105, else d_T).
    #[arg(long, value_delimiter = ',', default_value = "17,105,1050")]
    pub dims: Vec<usize>,
    /// Equations per unknown (H = ratio × (d_T + 1)).
    #[arg(long, default_value_t = 2)]
    pub ratio: usize,
    /// Repeats (medians are reported).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Python interpreter for the numpy baseline (default: .venv/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Arguments passed through to a benchmark script (`lumos bench deploy -- --repeats 5`).
#[derive(Debug, clap::Args)]
pub struct ScriptArgs {
    /// Arguments of the script (see its `--help`).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    pub args: Vec<String>,
    /// Python interpreter (default: .venv/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Deterministic pseudo-random numbers in [-1, 1) (splitmix64), so every run times the same problem.
fn fill(seed: u64, n: usize) -> Vec<f64> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        })
        .collect()
}

fn run_fit(a: FitArgs) -> anyhow::Result<()> {
    if a.repeats == 0 || a.ratio == 0 || a.dims.contains(&0) {
        anyhow::bail!("--repeats, --ratio and every --dims entry must be at least 1");
    }
    let project = Project::discover(a.python.as_deref()).context("failed to locate the project")?;
    let mut rows = Vec::new();
    for &d_t in &a.dims {
        let d_s = if d_t > 105 { (d_t / 10).max(1) } else { d_t };
        let h = a.ratio * (d_t + 1);
        // ψ^T: cumulative sums of random per-step features, as real feature sums are.
        let steps = fill(d_t as u64, h * d_t);
        let mut pt = vec![0.0; h * d_t];
        for t in 0..h {
            for j in 0..d_t {
                pt[t * d_t + j] = steps[t * d_t + j] + if t > 0 { pt[(t - 1) * d_t + j] } else { 0.0 };
            }
        }
        let truth = fill(7 + d_t as u64, d_s * d_t);
        let mut ps = vec![0.0; h * d_s];
        for t in 0..h {
            for i in 0..d_s {
                ps[t * d_s + i] = (0..d_t).map(|j| truth[i * d_t + j] * pt[t * d_t + j]).sum::<f64>() + (t + 1) as f64 * 0.1;
            }
        }
        let mut times = Vec::new();
        for _ in 0..a.repeats {
            let t0 = Instant::now();
            let mut eq = Equations::new(d_s, d_t, true);
            eq.push_job(&ps, &pt).context("failed to build the benchmark equations")?;
            let fit = fit_lin(&eq, &LinFitOptions { affine: true, ..LinFitOptions::default() }).context("failed to fit")?;
            times.push(t0.elapsed().as_secs_f64());
            std::hint::black_box(fit);
        }
        // The baseline a researcher would write: numpy.linalg.lstsq of the same stacked system.
        let script = format!(
            "import numpy as np, time\nh, dt, ds = {h}, {dt}, {ds}\nrng = np.random.default_rng(0)\nX = np.cumsum(rng.uniform(-1, 1, (h, dt)), 0)\nX = np.hstack([X, np.arange(1, h + 1)[:, None]])\nY = X[:, :dt] @ rng.uniform(-1, 1, (dt, ds))\nts = []\nfor _ in range({r}):\n    t0 = time.perf_counter(); np.linalg.lstsq(X, Y, rcond=None); ts.append(time.perf_counter() - t0)\nprint(sorted(ts)[len(ts) // 2])\n",
            h = h, dt = d_t, ds = d_s, r = a.repeats
        );
        let out = Command::new(&project.python).args(["-c", &script]).env("OMP_NUM_THREADS", "1").env("OPENBLAS_NUM_THREADS", "1").output().with_context(|| format!("failed to run the numpy baseline with {}", project.python.display()))?;
        let numpy_s: Option<f64> = String::from_utf8_lossy(&out.stdout).trim().parse().ok();
        let lumos_s = median(times);
        rows.push(serde_json::json!({"d_t": d_t, "d_s": d_s, "equations": h, "lumos_fit_ms": lumos_s * 1e3, "numpy_lstsq_ms": numpy_s.map(|s| s * 1e3), "ratio_numpy_over_lumos": numpy_s.map(|s| s / lumos_s)}));
    }
    if a.json {
        println!("{}", serde_json::json!({"bench": "fit", "repeats": a.repeats, "rows": rows}));
    } else {
        println!("{:>6} {:>5} {:>9} {:>14} {:>16} {:>8}", "d_T", "d_S", "equations", "lumos fit ms", "numpy lstsq ms", "ratio");
        for r in &rows {
            println!(
                "{:>6} {:>5} {:>9} {:>14.3} {:>16} {:>8}",
                r["d_t"].as_u64().unwrap_or(0), r["d_s"].as_u64().unwrap_or(0), r["equations"].as_u64().unwrap_or(0), r["lumos_fit_ms"].as_f64().unwrap_or(f64::NAN),
                r["numpy_lstsq_ms"].as_f64().map(|v| format!("{v:.3}")).unwrap_or_else(|| "n/a".into()),
                r["ratio_numpy_over_lumos"].as_f64().map(|v| format!("{v:.2}x")).unwrap_or_else(|| "n/a".into())
            );
        }
        println!("(lumos: build the equations + faer thin-SVD fit with diagnostics; numpy: lstsq alone, one BLAS thread; medians of {} repeats)", a.repeats);
    }
    Ok(())
}

fn run_script(name: &str, a: ScriptArgs) -> anyhow::Result<()> {
    let project = Project::discover(a.python.as_deref()).context("failed to locate the project")?;
    let script = project.root.join("sim_bridge/scripts").join(name);
    let status = Command::new(&project.python)
        .arg(&script)
        .args(&a.args)
        .env("PYTHONPATH", project.python_path())
        .current_dir(&project.root)
        .status()
        .with_context(|| format!("failed to run {}", script.display()))?;
    if !status.success() {
        anyhow::bail!("{} exited with {status}", script.display());
    }
    Ok(())
}

/// Runs `lumos bench …`.
pub fn run(cmd: Cmd) -> anyhow::Result<()> {
    match cmd {
        Cmd::Fit(a) => run_fit(a),
        Cmd::Calibrate(a) => run_script("bench_calibrate.py", a),
        Cmd::Deploy(a) => run_script("bench_deploy.py", a),
        Cmd::Render(a) => run_script("bench_render.py", a),
        Cmd::Ingest(a) => super::bench_ingest::run(a),
    }
}
