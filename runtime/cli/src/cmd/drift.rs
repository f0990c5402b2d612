//! `lumos deploy --on-drift`: the drift monitor's flags, its report line, and the exit
//! status after an alarm.

use lumos_service::deploy::{DeployConfig, DeployReport};
use lumos_service::drift::{DriftConfig, DriftReport, OnDrift};

/// Exit status of `lumos deploy --on-drift stop` after an alarm.
pub const EXIT_DRIFT_STOPPED: i32 = 3;
/// Exit status of `lumos deploy --on-drift recalibrate` after an alarm.
pub const EXIT_DRIFT_RECALIBRATE: i32 = 4;

/// Drift-monitor flags of `lumos deploy`.
#[derive(Debug, clap::Args)]
pub struct DriftArgs {
    /// Check the lifted row's observations U^(phi_T) against the source row's statistics
    /// and act on an alarm: `warn` (one line on stderr, the run goes on), `stop` (stop the
    /// loop, exit status 3), `recalibrate` (stop, print the calibrate command, exit status 4).
    /// Needs the rows source and lifted.
    #[arg(long, value_parser = ["warn", "stop", "recalibrate"])]
    pub on_drift: Option<String>,
    /// Loop steps per window of the drift monitor [default: 50].
    #[arg(long)]
    pub drift_window: Option<usize>,
    /// Alarm level: a window mean this many reference spreads from the source's mean
    /// [default: 5].
    #[arg(long)]
    pub drift_threshold: Option<f64>,
    /// Windows in a row above the level that raise the alarm [default: 2].
    #[arg(long)]
    pub drift_consecutive: Option<usize>,
}

impl DriftArgs {
    /// The monitor's configuration, `None` without `--on-drift`.
    pub fn config(&self) -> anyhow::Result<Option<DriftConfig>> {
        let Some(on) = &self.on_drift else {
            if self.drift_window.is_some() || self.drift_threshold.is_some() || self.drift_consecutive.is_some() {
                anyhow::bail!("invalid configuration: --drift-window, --drift-threshold and --drift-consecutive need --on-drift");
            }
            return Ok(None);
        };
        let on_drift = match on.as_str() {
            "stop" => OnDrift::Stop,
            "recalibrate" => OnDrift::Recalibrate,
            _ => OnDrift::Warn,
        };
        Ok(Some(DriftConfig {
            window: self.drift_window.unwrap_or(50),
            threshold: self.drift_threshold.unwrap_or(5.0),
            consecutive: self.drift_consecutive.unwrap_or(2),
            on_drift,
        }))
    }
}

/// One line for the report table.
pub fn summary(d: &DriftReport) -> String {
    let c = &d.config;
    let what = match &d.alarm {
        Some(a) => format!("ALARM at step {} (window {}, component {}, {:.1} spreads){}", a.step, a.window, a.component, a.statistic, if d.stopped { ", loop stopped" } else { "" }),
        None => "no alarm".into(),
    };
    format!(
        "drift    {what}; {} windows of {} steps checked, {} above {} (max {:.2}), {} reference windows",
        d.windows_checked, c.window, d.windows_above, c.threshold, d.max_statistic, d.reference_windows
    )
}

/// The exit status after a deployment whose monitor raised the alarm with a stopping
/// action (`None`: exit normally), after telling the user what to do.
pub fn after_deploy(args: &super::deploy::Args, cfg: &DeployConfig, r: &DeployReport) -> Option<i32> {
    let d = r.drift.as_ref()?;
    d.alarm.as_ref()?;
    match d.config.on_drift {
        OnDrift::Warn => None,
        OnDrift::Stop => {
            eprintln!("lumos: deployment stopped at the drift alarm (--on-drift stop)");
            Some(EXIT_DRIFT_STOPPED)
        }
        OnDrift::Recalibrate => {
            let target = match (&cfg.target_env, &cfg.source) {
                (Some(t), Some(s)) => format!("--target-env {t} --source {s}"),
                _ => format!("--task {}", cfg.task),
            };
            let out = r.undo_path.clone().unwrap_or_default();
            let python = args.python.as_ref().map(|p| format!(" --python {}", p.display())).unwrap_or_default();
            eprintln!("lumos: deployment stopped at the drift alarm; recalibrate the map with: lumos calibrate {target} --out {out}{python} --tolerance 0.1");
            Some(EXIT_DRIFT_RECALIBRATE)
        }
    }
}
