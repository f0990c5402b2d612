//! `lumos calibrate --tolerance`: the anytime flags and their rows of the report table.

use lumos_service::anytime::{AnytimeConfig, AnytimeReport};

/// Anytime flags of `lumos calibrate` (LUMOS-LIN only).
#[derive(Debug, clap::Args)]
pub struct AnytimeArgs {
    /// Anytime calibration [lin]: sample target rollouts in looks and stop as soon as the
    /// confidence bound on ||U^ - U*||_max is at most T; --rollouts becomes the budget.
    /// 0 spends the whole budget and only reports the bound.
    #[arg(long, value_name = "T")]
    pub tolerance: Option<f64>,
    /// Confidence of the bound [with --tolerance; default 0.95].
    #[arg(long)]
    pub confidence: Option<f64>,
    /// Groups of rollouts for the jackknife variance (more: a tighter Student-t quantile,
    /// smaller chunks) [with --tolerance or
    /// --prune; default 20 with --tolerance, 10 with --prune].
    #[arg(long)]
    pub groups: Option<usize>,
    /// Target rollouts per sequence added between two looks [with --tolerance; default:
    /// --rollouts / 10, rounded down to a multiple of --groups].
    #[arg(long)]
    pub check_every: Option<u64>,
}

impl AnytimeArgs {
    /// The anytime configuration, `None` without `--tolerance`; companions without it are
    /// an error (`--groups` also serves `--prune`).
    pub fn config(&self, method: &str, prune: bool) -> anyhow::Result<Option<AnytimeConfig>> {
        let Some(tolerance) = self.tolerance else {
            if self.confidence.is_some() || self.check_every.is_some() {
                anyhow::bail!("invalid configuration: --confidence and --check-every need --tolerance");
            }
            if self.groups.is_some() && !prune {
                anyhow::bail!("invalid configuration: --groups needs --tolerance or --prune");
            }
            return Ok(None);
        };
        if method != "lin" {
            anyhow::bail!("invalid configuration: --tolerance is implemented for --method lin only, got --method {method}");
        }
        Ok(Some(AnytimeConfig { tolerance, confidence: self.confidence.unwrap_or(0.95), groups: self.groups.unwrap_or(20), check_every: self.check_every }))
    }
}

/// Rows of the report table.
pub fn table_rows(a: &AnytimeReport) -> Vec<(&'static str, String)> {
    let fmt = |v: Option<f64>| v.map(|x| format!("{x:.4e}")).unwrap_or_else(|| "n/a (no ground truth)".into());
    vec![
        ("target used", format!("{} of budget {} ({:.1}%), {} of {} looks", a.target_samples_used, a.target_samples_budget, 100.0 * a.target_samples_used as f64 / a.target_samples_budget.max(1) as f64, a.looks_made, a.looks_planned)),
        ("stopped early", format!("{} (tolerance {:.4e})", a.stopped_early, a.tolerance)),
        ("error bound", format!("{:.4e} at confidence {} ({} groups, t quantile {:.3})", a.bound, a.confidence, a.groups, a.quantile)),
        ("true error", format!("{}{}", fmt(a.true_error), a.covered.map(|c| if c { ", covered" } else { ", NOT covered" }).unwrap_or(""))),
    ]
}
