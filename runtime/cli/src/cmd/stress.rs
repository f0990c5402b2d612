//! `lumos stress`: calibrations back to back under load, then the accounting, memory,
//! shared-memory and latency figures.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use lumos_service::project::Project;
use lumos_service::stress::{stress, StressConfig, StressReport};

/// Flags of `lumos stress`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Simulator processes per calibration (the stress uses at least 4).
    #[arg(long, default_value_t = 4)]
    sims: usize,
    /// How long to keep starting calibrations, e.g. `600s`, `10m`, `90` (seconds).
    #[arg(long, default_value = "60s", value_parser = parse_duration)]
    duration: Duration,
    /// Built-in target task.
    #[arg(long, default_value = "rotated-halfcheetah")]
    task: String,
    /// Target (and source) rollouts per calibration.
    #[arg(long, default_value_t = 512)]
    rollouts: u64,
    /// Observations per rollout (default: d_T + 1).
    #[arg(long)]
    horizon: Option<usize>,
    /// Rollouts per job chunk.
    #[arg(long)]
    chunk_worlds: Option<usize>,
    /// MuJoCo threads per simulator.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Seed of the first calibration (round k uses seed + k).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Directory for the rounds' maps (default: a temporary directory).
    #[arg(long)]
    out_dir: Option<PathBuf>,
    /// Do not run the deployment loop (π_S∘Û in the closed loop) alongside the calibrations.
    #[arg(long)]
    no_deploy: bool,
    /// Python interpreter for the simulators (default: .venv/bin/python).
    #[arg(long)]
    python: Option<PathBuf>,
    /// Print one JSON object on stdout instead of the table.
    #[arg(long)]
    json: bool,
}

fn parse_duration(s: &str) -> Result<Duration, String> {
    let (num, mul) = match s.strip_suffix('s') {
        Some(n) => (n, 1.0),
        None => match s.strip_suffix('m') {
            Some(n) => (n, 60.0),
            None => match s.strip_suffix('h') {
                Some(n) => (n, 3600.0),
                None => (s, 1.0),
            },
        },
    };
    let v: f64 = num.trim().parse().map_err(|_| format!("expected a duration like 600s, 10m or 90, got '{s}'"))?;
    let secs = v * mul;
    if !(secs > 0.0 && secs <= 7.0 * 86_400.0) {
        return Err(format!("duration must be in (0 s, 7 d], got '{s}'"));
    }
    Ok(Duration::from_secs_f64(secs))
}

fn print_table(r: &StressReport) {
    let ok = |b: bool| if b { "ok" } else { "FAILED" };
    let rows: Vec<(&str, String)> = vec![
        ("task", format!("{}, {} sims on {} cores", r.task, r.sims, r.cores)),
        ("time", format!("{:.0} s ({} calibrations, {} failed)", r.elapsed_s, r.calibrations, r.failures.len())),
        ("samples", format!("sent {}, received {}, accumulated {}", r.sent, r.received, r.accumulated)),
        ("rejected", format!("nonfinite {}, malformed {}, foreign {}, duplicate {}, unknown chunk {}", r.rejected.nonfinite, r.rejected.malformed, r.rejected.foreign, r.rejected.duplicate, r.rejected.unknown_chunk)),
        ("dropped", format!("{} ({})", r.dropped, ok(r.dropped == 0))),
        ("throughput", format!("{:.0} env steps/s (wall, start-up included)", r.env_steps_per_s)),
        ("batch ingest", format!("p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us ({} batches)", r.batch_ingest_us.p50, r.batch_ingest_us.p99, r.batch_ingest_us.p999, r.batch_ingest_us.max, r.batch_ingest_us.count)),
        ("chunk round trip", format!("p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms ({} chunks)", r.chunk_roundtrip_ms.p50, r.chunk_roundtrip_ms.p99, r.chunk_roundtrip_ms.max, r.chunk_roundtrip_ms.count)),
        ("runtime RSS", format!("peak {} KiB, after round 1 {} KiB, end {} KiB", r.memory.runtime_peak_rss_kib, r.memory.runtime_rss_after_first_kib, r.memory.runtime_rss_end_kib)),
        ("simulator RSS", format!("peak {} KiB, mean peak {} KiB ({} processes)", r.memory.sim_peak_rss_kib, r.memory.sim_mean_peak_rss_kib, r.memory.sim_processes)),
        ("/dev/shm iox2_*", format!("{} before, {} after (whole machine)", r.shared_memory.dev_shm_before, r.shared_memory.dev_shm_after)),
        ("leftovers", format!("{} services, {} simulators ({})", r.shared_memory.leftover_services.len(), r.shared_memory.leftover_sims, ok(r.shared_memory.leftover_services.is_empty() && r.shared_memory.leftover_sims == 0))),
        ("deploy loop", match &r.deploy {
            None => "off (--no-deploy)".into(),
            Some(d) => format!(
                "{} runs ({} failed), {} episodes, {} steps, return {:.0}; loop p50 {:.0} us, p99 {:.0} us, max {:.0} us; runtime hop p50 {:.1} us, p99 {:.0} us; policy RSS {} KiB",
                d.runs, d.failures.len(), d.episodes, d.steps, d.return_mean, d.loop_p50_us, d.loop_p99_us, d.loop_max_us, d.runtime_hop_p50_us, d.runtime_hop_p99_us, d.policy_peak_rss_kib
            ),
        }),
    ];
    for (k, v) in rows {
        println!("{k:>18}  {v}");
    }
}

/// Runs `lumos stress`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let project = Project::discover(args.python.as_deref()).context("failed to locate the project")?;
    let out_dir = args.out_dir.clone().unwrap_or_else(|| std::env::temp_dir().join(format!("lumos-stress-{}", std::process::id())));
    let cfg = StressConfig {
        sims: args.sims,
        duration: args.duration,
        task: args.task.clone(),
        rollouts: args.rollouts,
        horizon: args.horizon,
        chunk_worlds: args.chunk_worlds,
        threads_per_sim: args.threads,
        seed: args.seed,
        out_dir: out_dir.clone(),
        deploy: !args.no_deploy,
    };
    let quiet = args.json;
    let report = stress(&project, &cfg, &|line| {
        if !quiet {
            eprintln!("{line}");
        }
    })
    .context("stress run failed")?;
    if args.out_dir.is_none() {
        let _ = std::fs::remove_dir_all(&out_dir);
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report);
    }
    let deploy_failures = report.deploy.as_ref().map_or(0, |d| d.failures.len());
    let clean = report.failures.is_empty() && deploy_failures == 0 && report.dropped == 0 && report.shared_memory.leftover_services.is_empty() && report.shared_memory.leftover_sims == 0;
    if !clean {
        let first = report.failures.first().or(report.deploy.as_ref().and_then(|d| d.failures.first())).cloned().unwrap_or_default();
        anyhow::bail!(
            "stress run found problems: {} failed calibrations, {deploy_failures} failed deployments, {} dropped samples, {} leftover services, {} leftover simulators (first failure: {first})",
            report.failures.len(), report.dropped, report.shared_memory.leftover_services.len(), report.shared_memory.leftover_sims
        );
    }
    Ok(())
}
