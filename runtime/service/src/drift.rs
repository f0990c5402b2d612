//! Drift monitor of a deployment: does the map still undo the target's transformation?
//!
//! If `U^` undoes the transformation, `U^(phi_T)` of the target under pi_S∘U^ is
//! distributed as `phi_S` of the source under pi_S (the dynamics are the same, only the
//! observation differs). The source row (a) of `lumos deploy`, run first on the same seeds
//! and world count, is the reference: its per-component mean `mu`, and the spread `s` of
//! its window means (windows of `window` loop steps x all worlds). The spread is taken from
//! windows, not single steps, because consecutive steps of a closed loop are strongly
//! correlated: a window mean's variance is what a batch-means estimate measures directly.
//!
//! In the lifted row every full window gives `z = max_j |m_j - mu_j| / s_j`; `consecutive`
//! windows in a row with `z > threshold` raise the alarm. The false-alarm setting is
//! (`window`, `threshold`, `consecutive`); docs/DEPLOY.md measures detection delay and
//! false alarms for the defaults.

use serde::Serialize;

/// What `lumos deploy` does when the monitor raises the alarm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum OnDrift {
    /// One line on stderr and the alarm in the report; the row runs to its end.
    Warn,
    /// Stop the loop at the alarm; later rows are skipped; distinct exit status.
    Stop,
    /// As `Stop`, and the message names the `lumos calibrate` command that refits the map.
    Recalibrate,
}

impl OnDrift {
    /// Name on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            OnDrift::Warn => "warn",
            OnDrift::Stop => "stop",
            OnDrift::Recalibrate => "recalibrate",
        }
    }
}

/// Settings of the monitor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DriftConfig {
    /// Loop steps per window.
    pub window: usize,
    /// Alarm level of the standardised window-mean deviation.
    pub threshold: f64,
    /// Windows in a row above the threshold that raise the alarm.
    pub consecutive: usize,
    /// What happens at the alarm.
    pub on_drift: OnDrift,
}

/// Fewest reference windows for a usable spread estimate.
pub const MIN_REFERENCE_WINDOWS: usize = 8;

impl DriftConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=1_000_000).contains(&self.window) {
            return Err(format!("--drift-window must be in 1..=1000000, got {}", self.window));
        }
        if !(self.threshold.is_finite() && self.threshold > 0.0) {
            return Err(format!("--drift-threshold must be a positive number, got {}", self.threshold));
        }
        if !(1..=1000).contains(&self.consecutive) {
            return Err(format!("--drift-consecutive must be in 1..=1000, got {}", self.consecutive));
        }
        Ok(())
    }
}

/// Sums of one window of observations.
#[derive(Debug, Clone)]
struct Window {
    steps: usize,
    count: u64,
    sum: Vec<f64>,
}

impl Window {
    fn new(dim: usize) -> Self {
        Window { steps: 0, count: 0, sum: vec![0.0; dim] }
    }

    /// Adds one loop step (`worlds x dim`, row-major).
    fn add(&mut self, obs: &[f32], dim: usize) {
        for row in obs.chunks_exact(dim) {
            for (s, x) in self.sum.iter_mut().zip(row) {
                *s += f64::from(*x);
            }
            self.count += 1;
        }
        self.steps += 1;
    }

    fn mean(&self) -> Vec<f64> {
        let n = self.count.max(1) as f64;
        self.sum.iter().map(|s| s / n).collect()
    }

    fn clear(&mut self) {
        self.steps = 0;
        self.count = 0;
        self.sum.iter_mut().for_each(|s| *s = 0.0);
    }
}

/// Collects the reference statistics from the source row.
#[derive(Debug, Clone)]
pub struct ReferenceBuilder {
    dim: usize,
    window: usize,
    current: Window,
    means: Vec<Vec<f64>>,
}

/// The source row's statistics the lifted row is checked against.
#[derive(Debug, Clone, Serialize)]
pub struct Reference {
    /// Mean of the window means, per component.
    pub mean: Vec<f64>,
    /// Standard deviation of the window means, per component (floored, see [`Reference::spread`]).
    pub spread: Vec<f64>,
    /// Full windows it was built from.
    pub windows: usize,
}

impl ReferenceBuilder {
    /// An empty builder for observations of `dim` components and windows of `window` steps.
    pub fn new(dim: usize, window: usize) -> Self {
        ReferenceBuilder { dim, window, current: Window::new(dim), means: Vec::new() }
    }

    /// Adds one loop step of source observations (`worlds x dim`).
    pub fn add_step(&mut self, obs: &[f32]) {
        self.current.add(obs, self.dim);
        if self.current.steps == self.window {
            self.means.push(self.current.mean());
            self.current.clear();
        }
    }

    /// The reference; an error naming the problem when there are too few windows.
    pub fn finish(&self) -> Result<Reference, String> {
        let k = self.means.len();
        if k < MIN_REFERENCE_WINDOWS {
            return Err(format!(
                "drift monitor: the source row gave {k} windows of {} steps, at least {MIN_REFERENCE_WINDOWS} are needed (more --episodes or a smaller --drift-window)",
                self.window
            ));
        }
        let kf = k as f64;
        let mean: Vec<f64> = (0..self.dim).map(|j| self.means.iter().map(|m| m[j]).sum::<f64>() / kf).collect();
        let spread = (0..self.dim)
            .map(|j| {
                let v = self.means.iter().map(|m| (m[j] - mean[j]).powi(2)).sum::<f64>() / (kf - 1.0);
                // A component constant under pi_S (sd 0) would alarm on rounding noise:
                // floor the spread at a small fraction of the component's scale.
                v.sqrt().max(1e-6 + 1e-3 * mean[j].abs())
            })
            .collect();
        Ok(Reference { mean, spread, windows: k })
    }
}

/// An alarm, as reported.
#[derive(Debug, Clone, Serialize)]
pub struct DriftAlarm {
    /// Loop step at the end of the window that raised it.
    pub step: u64,
    /// Index of that window in the row.
    pub window: usize,
    /// Its statistic `z`.
    pub statistic: f64,
    /// The component with the largest deviation.
    pub component: usize,
}

/// What the monitor saw in one row (`drift` in the deploy report).
#[derive(Debug, Clone, Serialize)]
pub struct DriftReport {
    /// The settings.
    pub config: DriftConfig,
    /// Reference windows (source row).
    pub reference_windows: usize,
    /// Windows checked in the lifted row.
    pub windows_checked: usize,
    /// Windows above the threshold (alarm or not).
    pub windows_above: usize,
    /// Largest statistic seen.
    pub max_statistic: f64,
    /// The first alarm, if any.
    pub alarm: Option<DriftAlarm>,
    /// Whether the loop was stopped at the alarm.
    pub stopped: bool,
    /// Every window's statistic, in order (for measuring delay and false alarms).
    pub statistics: Vec<f64>,
}

/// The online monitor of the lifted row.
#[derive(Debug, Clone)]
pub struct DriftMonitor {
    reference: Reference,
    cfg: DriftConfig,
    current: Window,
    run: usize,
    report: DriftReport,
}

impl DriftMonitor {
    /// A monitor against `reference`.
    pub fn new(reference: Reference, cfg: DriftConfig) -> Self {
        let dim = reference.mean.len();
        let report = DriftReport { config: cfg, reference_windows: reference.windows, windows_checked: 0, windows_above: 0, max_statistic: 0.0, alarm: None, stopped: false, statistics: Vec::new() };
        DriftMonitor { reference, cfg, current: Window::new(dim), run: 0, report }
    }

    /// Adds one loop step of lifted observations (`worlds x dim`) at loop step `step`;
    /// returns the alarm when this step raises it (once per row).
    pub fn add_step(&mut self, step: u64, obs: &[f32]) -> Option<DriftAlarm> {
        let dim = self.reference.mean.len();
        self.current.add(obs, dim);
        if self.current.steps < self.cfg.window {
            return None;
        }
        let m = self.current.mean();
        self.current.clear();
        let (mut z, mut component) = (0.0f64, 0usize);
        for (j, ((mj, mu), s)) in m.iter().zip(&self.reference.mean).zip(&self.reference.spread).enumerate() {
            let zj = (mj - mu).abs() / s;
            // NaN (a diverged map) counts as the largest deviation.
            if zj > z || zj.is_nan() {
                z = if zj.is_nan() { f64::INFINITY } else { zj };
                component = j;
            }
        }
        let r = &mut self.report;
        let window = r.windows_checked;
        r.windows_checked += 1;
        r.statistics.push(z);
        r.max_statistic = r.max_statistic.max(z);
        if z > self.cfg.threshold {
            r.windows_above += 1;
            self.run += 1;
        } else {
            self.run = 0;
        }
        if self.run >= self.cfg.consecutive && r.alarm.is_none() {
            let alarm = DriftAlarm { step, window, statistic: z, component };
            r.alarm = Some(alarm.clone());
            return Some(alarm);
        }
        None
    }

    /// Marks the loop as stopped at the alarm.
    pub fn set_stopped(&mut self) {
        self.report.stopped = true;
    }

    /// The report so far.
    pub fn report(&self) -> &DriftReport {
        &self.report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(window: usize, threshold: f64, consecutive: usize) -> DriftConfig {
        DriftConfig { window, threshold, consecutive, on_drift: OnDrift::Warn }
    }

    /// A deterministic AR(1) stream of 2 worlds x 2 components, shifted by `shift` in
    /// component 1 from step `from` on.
    fn stream(steps: u64, seed: u64, shift: f64, from: u64) -> Vec<Vec<f32>> {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let mut x = [0.0f64; 4];
        (0..steps)
            .map(|t| {
                for v in x.iter_mut() {
                    *v = 0.95 * *v + next();
                }
                let s = if t >= from { shift } else { 0.0 };
                vec![x[0] as f32, (x[1] + 3.0 + s) as f32, x[2] as f32, (x[3] + 3.0 + s) as f32]
            })
            .collect()
    }

    fn reference(window: usize) -> Reference {
        let mut b = ReferenceBuilder::new(2, window);
        for s in stream(4000, 1, 0.0, 0) {
            b.add_step(&s);
        }
        b.finish().unwrap()
    }

    #[test]
    fn stationary_stream_raises_no_alarm_and_a_shift_does_after_it() {
        let c = cfg(50, 5.0, 2);
        let mut m = DriftMonitor::new(reference(50), c);
        for (t, s) in stream(4000, 2, 0.0, 0).iter().enumerate() {
            assert!(m.add_step(t as u64, s).is_none(), "false alarm at step {t}");
        }
        let mut m = DriftMonitor::new(reference(50), c);
        let mut fired = None;
        for (t, s) in stream(4000, 3, 2.0, 2000).iter().enumerate() {
            if let Some(a) = m.add_step(t as u64, s) {
                fired.get_or_insert(a);
            }
        }
        let a = fired.expect("a shift of many window spreads is detected");
        assert!(a.step >= 2000 && a.step < 2300, "alarm at step {}", a.step);
        assert_eq!(a.component, 1);
        assert!(m.report().alarm.is_some());
    }

    #[test]
    fn consecutive_windows_are_required() {
        let r = Reference { mean: vec![0.0], spread: vec![1.0], windows: 10 };
        let mut m = DriftMonitor::new(r, cfg(1, 3.0, 2));
        assert!(m.add_step(0, &[10.0]).is_none());
        assert!(m.add_step(1, &[0.0]).is_none());
        assert!(m.add_step(2, &[10.0]).is_none());
        let a = m.add_step(3, &[10.0]).expect("two in a row");
        assert_eq!((a.step, a.window), (3, 3));
        // Only the first alarm is returned.
        assert!(m.add_step(4, &[10.0]).is_none());
        assert_eq!(m.report().windows_above, 4);
        assert_eq!(m.report().statistics, vec![10.0, 0.0, 10.0, 10.0, 10.0]);
    }

    #[test]
    fn nan_counts_as_drift_and_few_windows_are_refused() {
        let r = Reference { mean: vec![0.0, 0.0], spread: vec![1.0, 1.0], windows: 10 };
        let mut m = DriftMonitor::new(r, cfg(1, 3.0, 1));
        let a = m.add_step(0, &[0.0, f32::NAN]).expect("NaN is drift");
        assert_eq!(a.component, 1);
        let mut b = ReferenceBuilder::new(1, 10);
        for _ in 0..75 {
            b.add_step(&[1.0]);
        }
        let e = b.finish().unwrap_err();
        assert!(e.contains("7 windows of 10 steps"), "{e}");
        assert!(cfg(0, 1.0, 1).validate().is_err());
        assert!(cfg(1, f64::NAN, 1).validate().is_err());
        assert!(cfg(1, 1.0, 0).validate().is_err());
    }
}
