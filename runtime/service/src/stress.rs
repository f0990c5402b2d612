//! `lumos stress`: calibrations back to back for a fixed time, with exact sample
//! accounting, memory, shared-memory and latency figures at the end.
//!
//! - [`StressConfig`] → [`stress`] → [`StressReport`].
//! - Each round is a full [`crate::calibrate::calibrate_probed`] (simulators spawned,
//!   handshake, sampling, fit, map file, simulators shut down), on its own run id
//!   `stress<pid>-<round>`, so process and shared-memory churn is part of the load and
//!   the leak check can list exactly this stress run's iceoryx2 services afterwards.
//! - [`LatencyProbe`]: per-batch ingest time (batch received → accumulated) and per-chunk
//!   round trip (job published → chunk complete, physics included), recorded by the
//!   calibration's sink.
//! - A monitor thread samples `/proc` every 100 ms for the simulator processes (children
//!   of this process running `lumos_bridge.sim`) and keeps their peak RSS (`VmHWM`).
//!
//! - With `deploy` on, a second thread runs the closed loop ([`crate::deploy::deploy`]: a
//!   simulator, the runtime's Û and a policy process, polite waits) on the first round's
//!   map, episode after episode, for as long as the calibrations run.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::actions::ActionPlan;
use crate::calibrate::{calibrate_probed, CalibrateConfig, CalibrateError, NoProgress};
use crate::deploy::{deploy, DeployConfig, Engine, Rows, WaitMode};
use crate::project::Project;
use crate::sampler::{Accounting, Rejected};
use crate::transport::services_with_prefix;

/// What to run.
#[derive(Debug, Clone)]
pub struct StressConfig {
    /// Simulator processes per calibration.
    pub sims: usize,
    /// Keep starting calibrations until this much time has passed (the last one finishes).
    pub duration: Duration,
    /// Built-in target task.
    pub task: String,
    /// Target (and source) rollouts per calibration.
    pub rollouts: u64,
    /// Observations per rollout (`None`: d_T + 1).
    pub horizon: Option<usize>,
    /// Rollouts per chunk (`None`: chosen from the observation size).
    pub chunk_worlds: Option<usize>,
    /// MuJoCo threads per simulator.
    pub threads_per_sim: usize,
    /// Seed of the first round; round k uses `seed + k`.
    pub seed: u64,
    /// Directory for the rounds' maps.
    pub out_dir: PathBuf,
    /// Run the deployment loop at the same time.
    pub deploy: bool,
}

/// Errors of [`stress`].
#[derive(Debug, thiserror::Error)]
pub enum StressError {
    /// A setting is out of range.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// The first calibration failed: the setup is broken, not the run under load.
    #[error("first calibration failed: {0}")]
    First(#[source] CalibrateError),
}

/// Latency samples recorded by a calibration's sink.
#[derive(Debug, Default)]
pub struct LatencyProbe {
    inner: Mutex<LatencyLog>,
}

#[derive(Debug, Default)]
struct LatencyLog {
    ingest_ns: Vec<u64>,
    chunk_ns: Vec<u64>,
}

impl LatencyProbe {
    /// One batch took `d` from receipt to accumulated.
    pub fn ingest(&self, d: Duration) {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).ingest_ns.push(d.as_nanos() as u64);
    }
    /// One chunk took `d` from its job being published to its completion.
    pub fn chunk(&self, d: Duration) {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).chunk_ns.push(d.as_nanos() as u64);
    }
}

/// Percentiles of a latency distribution.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Percentiles {
    /// Samples.
    pub count: usize,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest.
    pub max: f64,
}

fn percentiles(mut v: Vec<u64>, scale: f64) -> Percentiles {
    if v.is_empty() {
        return Percentiles::default();
    }
    v.sort_unstable();
    let at = |q: f64| v[((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)] as f64 * scale;
    Percentiles { count: v.len(), p50: at(0.5), p90: at(0.9), p99: at(0.99), p999: at(0.999), max: *v.last().expect("non-empty") as f64 * scale }
}

/// Totals of one role over all rounds, and the derived checks.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RoleTotals {
    /// Summed accounting of the role.
    pub accounting: Accounting,
    /// `sent - accumulated - rejected.nonfinite`: samples of completed chunks that never
    /// reached the statistics (must be 0).
    pub dropped: i64,
}

/// Memory in KiB.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Memory {
    /// Peak RSS of the runtime (this process, `VmHWM`).
    pub runtime_peak_rss_kib: u64,
    /// Runtime RSS after the first round.
    pub runtime_rss_after_first_kib: u64,
    /// Runtime RSS after the last round.
    pub runtime_rss_end_kib: u64,
    /// Runtime RSS after each round (a leak shows as a steady climb, allocator warm-up as
    /// a plateau).
    pub runtime_rss_by_round_kib: Vec<u64>,
    /// Largest peak RSS of any simulator process.
    pub sim_peak_rss_kib: u64,
    /// Mean over simulator processes of their peak RSS.
    pub sim_mean_peak_rss_kib: u64,
    /// Simulator processes seen.
    pub sim_processes: usize,
}

/// Shared-memory and process hygiene.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SharedMemory {
    /// Entries `iox2_*` in /dev/shm before the first round (all users of the machine).
    pub dev_shm_before: usize,
    /// The same after the last round.
    pub dev_shm_after: usize,
    /// iceoryx2 services of this stress run still present at the end (must be empty).
    pub leftover_services: Vec<String>,
    /// Simulator processes of this stress run still alive at the end (must be 0).
    pub leftover_sims: usize,
    /// Dead nodes of earlier crashed runs removed at the rounds' starts.
    pub stale_nodes_cleaned: u64,
}

/// Everything [`stress`] measured.
#[derive(Debug, Clone, Serialize)]
pub struct StressReport {
    /// Task.
    pub task: String,
    /// Simulators per round.
    pub sims: usize,
    /// Cores of the machine.
    pub cores: usize,
    /// Seconds requested.
    pub duration_s: f64,
    /// Seconds run.
    pub elapsed_s: f64,
    /// Calibrations completed.
    pub calibrations: u64,
    /// Calibrations that failed, with their one-line errors (must be empty).
    pub failures: Vec<String>,
    /// Target totals.
    pub target: RoleTotals,
    /// Source totals.
    pub source: RoleTotals,
    /// Samples sent, both roles.
    pub sent: u64,
    /// Samples received, both roles.
    pub received: u64,
    /// Samples accumulated, both roles.
    pub accumulated: u64,
    /// Samples rejected by reason, both roles.
    pub rejected: Rejected,
    /// Samples dropped, both roles (must be 0).
    pub dropped: i64,
    /// Environment steps accumulated per second of wall time (simulator start-up included).
    pub env_steps_per_s: f64,
    /// Batch ingest latency (received → accumulated), µs.
    pub batch_ingest_us: Percentiles,
    /// Chunk round trip (job published → chunk complete, physics included), ms.
    pub chunk_roundtrip_ms: Percentiles,
    /// Memory.
    pub memory: Memory,
    /// Shared memory and processes.
    pub shared_memory: SharedMemory,
    /// Largest `undo_error_max` of a round (at the default budget H = d_T + 1 the Rotated
    /// maps are exactly determined and poor, see docs/CALIBRATION.md; the figure is here to
    /// show the fits ran, not their quality).
    pub worst_undo_error_max: Option<f64>,
    /// The deployment loop run alongside (`None` when off).
    pub deploy: Option<DeployLoad>,
}

/// What the deployment loop did while the calibrations ran.
#[derive(Debug, Clone, Default, Serialize)]
pub struct DeployLoad {
    /// `lumos deploy` runs completed (each: a simulator and a policy process started, two
    /// episodes stepped, both shut down).
    pub runs: u64,
    /// Runs that failed, with their one-line errors (must be empty).
    pub failures: Vec<String>,
    /// Episodes completed.
    pub episodes: u64,
    /// Closed-loop steps completed.
    pub steps: u64,
    /// Mean episode return of π_S∘Û over all episodes.
    pub return_mean: f64,
    /// Runtime hop (observation in → lifted out), median over runs of each run's p50, µs.
    pub runtime_hop_p50_us: f64,
    /// Runtime hop, worst run's p99, µs.
    pub runtime_hop_p99_us: f64,
    /// Whole loop (sim → runtime → policy → sim), median over runs of each run's p50, µs.
    pub loop_p50_us: f64,
    /// Whole loop, worst run's p99, µs.
    pub loop_p99_us: f64,
    /// Whole loop, largest step, µs.
    pub loop_max_us: f64,
    /// Peak RSS of a policy process, KiB.
    pub policy_peak_rss_kib: u64,
}

fn status_kib(pid: &str, key: &str) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = text.lines().find(|l| l.starts_with(key))?;
    line[key.len()..].trim().trim_end_matches("kB").trim().parse().ok()
}

/// Simulator processes that are children of this process.
fn child_sims() -> Vec<u32> {
    children_matching("lumos_bridge.sim")
}

/// Children of this process whose command line contains `needle`.
fn children_matching(needle: &str) -> Vec<u32> {
    let me = std::process::id().to_string();
    let mut out = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in dir.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Ok(pid) = name.parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // Field 4 (ppid) follows the parenthesised command, which may contain spaces.
        let ppid = stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(1).map(str::to_string));
        if ppid.as_deref() != Some(me.as_str()) {
            continue;
        }
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        if String::from_utf8_lossy(&cmd).contains(needle) {
            out.push(pid);
        }
    }
    out
}

fn dev_shm_count() -> usize {
    std::fs::read_dir("/dev/shm").map(|d| d.flatten().filter(|e| e.file_name().to_string_lossy().starts_with("iox2_")).count()).unwrap_or(0)
}

/// Runs calibrations back to back for `cfg.duration` and reports.
pub fn stress(project: &Project, cfg: &StressConfig, progress: &dyn Fn(&str)) -> Result<StressReport, StressError> {
    if !(1..=64).contains(&cfg.sims) {
        return Err(StressError::Config(format!("--sims must be in 1..=64, got {}", cfg.sims)));
    }
    if cfg.duration.is_zero() || cfg.duration > Duration::from_secs(7 * 86_400) {
        return Err(StressError::Config(format!("--duration must be in (0 s, 7 d], got {:?}", cfg.duration)));
    }
    let tag = format!("stress{}-", std::process::id());
    let shm_before = dev_shm_count();

    // Peak RSS of every simulator process seen, sampled from /proc.
    let stop = Arc::new(AtomicBool::new(false));
    let sim_peaks: Arc<Mutex<HashMap<u32, u64>>> = Arc::default();
    let policy_peak = Arc::new(Mutex::new(0u64));
    let monitor = {
        let (stop, peaks, policy_peak) = (Arc::clone(&stop), Arc::clone(&sim_peaks), Arc::clone(&policy_peak));
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                for pid in child_sims() {
                    if let Some(hwm) = status_kib(&pid.to_string(), "VmHWM:") {
                        let mut p = peaks.lock().unwrap_or_else(|e| e.into_inner());
                        let e = p.entry(pid).or_insert(0);
                        *e = (*e).max(hwm);
                    }
                }
                for pid in children_matching("serve") {
                    if let Some(hwm) = status_kib(&pid.to_string(), "VmHWM:") {
                        let mut p = policy_peak.lock().unwrap_or_else(|e| e.into_inner());
                        *p = (*p).max(hwm);
                    }
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    let deploy_stop = Arc::new(AtomicBool::new(false));
    let mut deploy_thread: Option<std::thread::JoinHandle<DeployAcc>> = None;

    let probe = LatencyProbe::default();
    let t0 = Instant::now();
    let mut report_target = Accounting::default();
    let mut report_source = Accounting::default();
    let mut failures = Vec::new();
    let mut calibrations = 0u64;
    let mut rss_after_first = 0;
    let mut rss_by_round = Vec::new();
    let mut stale = 0;
    let mut worst: Option<f64> = None;
    let mut round = 0u64;
    while t0.elapsed() < cfg.duration {
        let c = CalibrateConfig {
            task: cfg.task.clone(),
            target_env: None,
            source: None,
            rollouts: cfg.rollouts,
            source_rollouts: cfg.rollouts,
            sequences: 1,
            horizon: cfg.horizon,
            sims: cfg.sims,
            threads_per_sim: cfg.threads_per_sim,
            backend: "cpu".into(),
            seed: cfg.seed + round,
            actions: ActionPlan::Random,
            design: crate::design::DesignConfig::default(),
            actions_from: None,
            save_actions: None,
            affine: true,
            ridge: 0.0,
            twin: None,
            regress: lumos_stats::fit::Regress::SourceOnTarget,
            free_bias: false,
            weights: lumos_stats::fit::Weights::Uniform,
            chunk_worlds: cfg.chunk_worlds,
            out: cfg.out_dir.join(format!("round{}.json", round % 2)),
            stall_timeout: Duration::from_secs(120),
            run_id: Some(format!("{tag}{round}")),
            checkpoint: None,
            checkpoint_every: None,
            checkpoint_interval: Duration::from_secs(30),
            resume: None,
            anytime: None,
            prune: None,
        };
        match calibrate_probed(project, &c, &NoProgress, Some(&probe)) {
            Ok(r) => {
                calibrations += 1;
                report_target.add(&r.target);
                report_source.add(&r.source_accounting);
                stale += r.stale_nodes_cleaned;
                if let Some(e) = r.undo_error_max {
                    worst = Some(worst.map_or(e, |w: f64| w.max(e)));
                }
                progress(&format!("round {round}: {} target samples in {:.1} s ({:.0} s elapsed)", r.target_samples, r.sampling_s, t0.elapsed().as_secs_f64()));
            }
            Err(e) if round == 0 => {
                stop.store(true, Ordering::Relaxed);
                let _ = monitor.join();
                return Err(StressError::First(e));
            }
            Err(e) => {
                progress(&format!("round {round} failed: {e}"));
                failures.push(format!("round {round}: {e}"));
            }
        }
        rss_by_round.push(status_kib("self", "VmRSS:").unwrap_or(0));
        if round == 0 {
            rss_after_first = status_kib("self", "VmRSS:").unwrap_or(0);
            if cfg.deploy {
                // The loop runs on a copy of the first map: later rounds replace theirs.
                let map = cfg.out_dir.join("deploy-map.json");
                let copied = std::fs::copy(&c.out, &map);
                let (project, stop, task) = (project.clone(), Arc::clone(&deploy_stop), cfg.task.clone());
                deploy_thread = Some(std::thread::spawn(move || match copied {
                    Ok(_) => deploy_loop(&project, &task, map, &stop),
                    Err(e) => DeployAcc { failures: vec![format!("cannot copy the first map to {}: {e}", map.display())], ..DeployAcc::default() },
                }));
            }
        }
        round += 1;
    }
    deploy_stop.store(true, Ordering::Relaxed);
    let deploy_acc = deploy_thread.map(|t| t.join().unwrap_or_else(|_| DeployAcc { failures: vec!["deployment thread panicked".into()], ..DeployAcc::default() }));
    let elapsed = t0.elapsed().as_secs_f64();
    // Simulators exit on their shutdown job; give stragglers a moment before counting.
    let mut leftover_sims = child_sims().len();
    for _ in 0..50 {
        if leftover_sims == 0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
        leftover_sims = child_sims().len();
    }
    stop.store(true, Ordering::Relaxed);
    let _ = monitor.join();
    let peaks = sim_peaks.lock().unwrap_or_else(|e| e.into_inner()).clone();
    let leftover_services = services_with_prefix(&format!("lumos/{tag}")).unwrap_or_else(|e| vec![format!("(cannot list: {e})")]);

    let log = std::mem::take(&mut *probe.inner.lock().unwrap_or_else(|e| e.into_inner()));
    let totals = |a: &Accounting| RoleTotals { dropped: a.sent as i64 - a.accumulated as i64 - a.rejected.nonfinite as i64, accounting: a.clone() };
    let (t, s) = (totals(&report_target), totals(&report_source));
    let mut rejected = report_target.rejected.clone();
    let rs = &report_source.rejected;
    rejected.nonfinite += rs.nonfinite;
    rejected.malformed += rs.malformed;
    rejected.foreign += rs.foreign;
    rejected.duplicate += rs.duplicate;
    rejected.unknown_chunk += rs.unknown_chunk;
    let accumulated = report_target.accumulated + report_source.accumulated;
    Ok(StressReport {
        task: cfg.task.clone(),
        sims: cfg.sims,
        cores: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        duration_s: cfg.duration.as_secs_f64(),
        elapsed_s: elapsed,
        calibrations,
        failures,
        sent: report_target.sent + report_source.sent,
        received: report_target.received + report_source.received,
        accumulated,
        rejected,
        dropped: t.dropped + s.dropped,
        target: t,
        source: s,
        env_steps_per_s: accumulated as f64 / elapsed,
        batch_ingest_us: percentiles(log.ingest_ns, 1e-3),
        chunk_roundtrip_ms: percentiles(log.chunk_ns, 1e-6),
        memory: Memory {
            runtime_peak_rss_kib: status_kib("self", "VmHWM:").unwrap_or(0),
            runtime_rss_after_first_kib: rss_after_first,
            runtime_rss_end_kib: status_kib("self", "VmRSS:").unwrap_or(0),
            runtime_rss_by_round_kib: rss_by_round,
            sim_peak_rss_kib: peaks.values().copied().max().unwrap_or(0),
            sim_mean_peak_rss_kib: if peaks.is_empty() { 0 } else { peaks.values().sum::<u64>() / peaks.len() as u64 },
            sim_processes: peaks.len(),
        },
        shared_memory: SharedMemory { dev_shm_before: shm_before, dev_shm_after: dev_shm_count(), leftover_services, leftover_sims, stale_nodes_cleaned: stale },
        worst_undo_error_max: worst,
        deploy: deploy_acc.map(|a| a.finish(*policy_peak.lock().unwrap_or_else(|e| e.into_inner()))),
    })
}

#[derive(Debug, Default)]
struct DeployAcc {
    runs: u64,
    failures: Vec<String>,
    episodes: u64,
    steps: u64,
    return_sum: f64,
    hop_p50: Vec<f64>,
    hop_p99: f64,
    loop_p50: Vec<f64>,
    loop_p99: f64,
    loop_max: f64,
}

impl DeployAcc {
    fn finish(mut self, policy_peak_rss_kib: u64) -> DeployLoad {
        let median = |v: &mut Vec<f64>| {
            if v.is_empty() {
                return 0.0;
            }
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        DeployLoad {
            runs: self.runs,
            failures: self.failures,
            episodes: self.episodes,
            steps: self.steps,
            return_mean: if self.episodes > 0 { self.return_sum / self.episodes as f64 } else { 0.0 },
            runtime_hop_p50_us: median(&mut self.hop_p50),
            runtime_hop_p99_us: self.hop_p99,
            loop_p50_us: median(&mut self.loop_p50),
            loop_p99_us: self.loop_p99,
            loop_max_us: self.loop_max,
            policy_peak_rss_kib,
        }
    }
}

/// Deployment runs of π_S∘Û on `task` with `map`, back to back until `stop`.
fn deploy_loop(project: &Project, task: &str, map: PathBuf, stop: &AtomicBool) -> DeployAcc {
    let cfg = DeployConfig {
        task: task.to_string(),
        target_env: None,
        source: None,
        undo: Some(map),
        episodes: 2,
        worlds: 1,
        seed: 0,
        // Polite: on 2 cores a spinning loop would take a core from the calibrations.
        wait: WaitMode::Polite,
        pin: false,
        engine: Engine::Native,
        rows: Rows { source: false, lifted: true, raw: false },
        threads: 1,
        max_episode_steps: 0,
        stall_timeout: Duration::from_secs(60),
        drift: None,
    };
    let mut acc = DeployAcc::default();
    let mut seed = 0;
    // At least one run, however short the stress: the loop is part of what is measured.
    loop {
        let run = DeployConfig { seed, ..cfg.clone() };
        seed += 1;
        match deploy(project, &run) {
            Ok(r) => {
                acc.runs += 1;
                for row in &r.rows {
                    acc.episodes += row.episodes as u64;
                    acc.steps += row.steps;
                    acc.return_sum += row.returns.iter().sum::<f64>();
                    acc.hop_p50.push(row.runtime_hop.p50_us);
                    acc.hop_p99 = acc.hop_p99.max(row.runtime_hop.p99_us);
                    acc.loop_p50.push(row.whole_loop.p50_us);
                    acc.loop_p99 = acc.loop_p99.max(row.whole_loop.p99_us);
                    acc.loop_max = acc.loop_max.max(row.whole_loop.max_us);
                }
            }
            Err(e) => {
                acc.failures.push(format!("deploy run {}: {e}", seed - 1));
                if acc.failures.len() >= 3 && acc.runs == 0 {
                    break; // the loop cannot run on this setup; reported, not retried forever
                }
            }
        }
        if stop.load(Ordering::Relaxed) {
            break;
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_distribution() {
        let p = percentiles((1..=1000).collect(), 1.0);
        assert_eq!((p.count, p.p50, p.p99, p.max), (1000, 501.0, 990.0, 1000.0));
        assert_eq!(percentiles(vec![], 1.0).count, 0);
    }

    #[test]
    fn this_process_has_a_peak_rss() {
        assert!(status_kib("self", "VmHWM:").unwrap() > 0);
    }
}
