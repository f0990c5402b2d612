//! [`TrainerConfig`]: everything that shapes a training run (serde, so a checkpoint
//! carries it and a resume can check it).

use serde::{Deserialize, Serialize};

use crate::MlpError;

/// Hidden-layer activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// `max(0, x)`.
    Relu,
    /// `tanh(x)`.
    Tanh,
}

impl Activation {
    /// The name used in map files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Activation::Relu => "relu",
            Activation::Tanh => "tanh",
        }
    }
}

/// The network's architecture.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    /// The paper's MLP `U(x) = net(x)`.
    #[default]
    Plain,
    /// `U(x) = A x + b + net(x)`: a linear skip connection beside the MLP. `(A, b)` starts
    /// at the closed-form least-squares affine fit of the same loss on the same buffered
    /// data (LUMOS-LIN's solution) and the MLP's last layer at zero, so training starts
    /// from the linear solution and learns only the non-linear correction. Trains after
    /// sampling only (its start needs all the data).
    Residual,
}

impl Arch {
    /// The name used in reports and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Arch::Plain => "plain",
            Arch::Residual => "residual",
        }
    }
}

/// Which equations the loss sums over; both vanish (up to sampling noise) at the true
/// undo map, they differ in how they weigh the steps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossForm {
    /// The paper's eq. 9, on cumulative feature sums:
    /// `sum_h || psi^S_h - sum_{t<h} mean_i U(x_t) ||^2`.
    #[default]
    Cumulative,
    /// The same moment conditions step by step (eq. 9's differences):
    /// `sum_t || (psi^S_{t+1} - psi^S_t) - mean_i U(x_t) ||^2`. A cumulative sum carries
    /// the noise of every earlier step, so eq. 9 weighs early steps `H - t` times and its
    /// residuals are a random walk; per step, each equation carries its own noise only.
    PerStep,
}

impl LossForm {
    /// The name used in reports and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            LossForm::Cumulative => "cumulative",
            LossForm::PerStep => "per-step",
        }
    }
}

/// How the per-step loss weighs its equations (step `t`, source component `c`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossWeights {
    /// Every equation alike, in raw source units (the paper).
    #[default]
    Uniform,
    /// Each equation by the inverse of its sampling variance, feasible weighted least
    /// squares as LUMOS-LIN's `--weights noise`. The variance is the source's per-step
    /// variance of component `c`, pooled over the sequences: at the undo map the lifted
    /// target observations have the source's distribution, so the same variance describes
    /// both sides of the equation, and it needs no current map. Why: the rollouts start
    /// from a narrow initial-state distribution and spread as the open-loop actions act,
    /// so the first steps' means are nearly exact and the late ones noisy; uniform weights
    /// let the noisy steps (and the components with large raw units) dominate.
    Noise,
}

impl LossWeights {
    /// The name used in reports and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            LossWeights::Uniform => "uniform",
            LossWeights::Noise => "noise",
        }
    }
}

/// Where training runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// Always the CPU.
    Cpu,
    /// CUDA device 0; an error if tch sees none.
    Cuda,
    /// CUDA when tch sees a GPU, else the CPU.
    Auto,
}

impl DeviceChoice {
    /// Resolves to a tch device.
    pub fn resolve(self) -> Result<tch::Device, MlpError> {
        match self {
            DeviceChoice::Cpu => Ok(tch::Device::Cpu),
            DeviceChoice::Auto => Ok(tch::Device::cuda_if_available()),
            DeviceChoice::Cuda if tch::Cuda::is_available() => Ok(tch::Device::Cuda(0)),
            DeviceChoice::Cuda => Err(MlpError::Device("cuda".into())),
        }
    }
}

/// The shape of the data, the network and the optimisation of one LUMOS run.
///
/// The plan fields (`sequences`, `horizon`, `rollouts_per_sequence`) size the replay
/// buffer: with a cap of `buffer_bytes`, each sequence keeps
/// `k = min(rollouts_per_sequence, buffer_bytes / (sequences * horizon * d_t * 4))` target
/// rollouts (see [`crate::buffer`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainerConfig {
    /// Target observation dimension (network input).
    pub d_t: usize,
    /// Source observation dimension (network output).
    pub d_s: usize,
    /// Observations per rollout (`H†`).
    pub horizon: usize,
    /// Planned action sequences.
    pub sequences: usize,
    /// Planned target rollouts per sequence.
    pub rollouts_per_sequence: u64,
    /// Hidden layer widths (the paper: one layer; 128, 256 or 16).
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
    /// Adam learning rate.
    pub lr: f64,
    /// Adam's L2 weight decay (PyTorch `Adam(weight_decay=...)`: added to the gradient).
    pub weight_decay: f64,
    /// Adam beta1.
    pub beta1: f64,
    /// Adam beta2.
    pub beta2: f64,
    /// Adam epsilon.
    pub adam_eps: f64,
    /// Epochs (passes over the ready sequences) in all, counting those taken while
    /// batches still arrive.
    pub epochs: u64,
    /// Epochs at least, after the last batch arrived (so the final data is trained on
    /// even when `epochs` were spent during sampling).
    pub final_epochs: u64,
    /// Sequences per gradient step; 0 = all ready sequences (full batch).
    pub batch_sequences: usize,
    /// Memory cap of the target-observation buffer, bytes.
    pub buffer_bytes: u64,
    /// Seed of the initial weights, minibatch order and rollout subsampling.
    pub seed: u64,
    /// Standardise inputs with the buffered target observations' mean and std.
    pub input_norm: bool,
    /// Scale outputs with the source observations' mean and std.
    pub output_norm: bool,
    /// Ready sequences needed before the normalisation is frozen and training starts
    /// (fewer once ingestion has finished).
    pub warmup_sequences: usize,
    /// Network architecture (checkpoints from before it existed are `plain`).
    #[serde(default)]
    pub arch: Arch,
    /// Loss form (checkpoints from before it existed are `cumulative`, eq. 9).
    #[serde(default)]
    pub loss: LossForm,
    /// Fraction of the sequences held out of the gradient (chosen by `seed`); their loss
    /// selects the weights that are exported (the lowest one seen). 0 = none, the last
    /// weights are exported.
    #[serde(default)]
    pub holdout_fraction: f64,
    /// Epochs between held-out evaluations (after sampling).
    #[serde(default = "default_holdout_every")]
    pub holdout_every: f64,
    /// Stop once the held-out loss has not improved for this many epochs; 0 = train the
    /// whole schedule.
    #[serde(default)]
    pub patience: u64,
    /// Ensemble member index: perturbs only the initial weights and the minibatch order
    /// (the data, the held-out split and the buffer's subsample stay those of `seed`);
    /// member 0 is the single network.
    #[serde(default)]
    pub member: u64,
    /// Export the map with a linear tail beyond the box of the training data (see
    /// `lumos_stats::MlpExtrapolation`); otherwise the network is used everywhere.
    #[serde(default)]
    pub extrapolate: bool,
    /// Residual architecture only: the target components the non-linear branch reads
    /// (sorted, distinct, each `< d_t`); `None` = all. The skip still reads every
    /// component. Why: a branch that may read every input also fits spurious
    /// dependences that the data barely constrain (e.g. on a component whose true map is
    /// linear), and those extrapolate badly on states the calibration never reached.
    #[serde(default)]
    pub branch_inputs: Option<Vec<usize>>,
    /// Residual architecture only: the source components the non-linear branch writes
    /// (sorted, distinct, each `< d_s`); `None` = all. The others come from the skip and
    /// the bias alone, an affine map. Why: the output-side twin of `branch_inputs`; a
    /// component whose undo is linear gets no spurious bend from the branch.
    #[serde(default)]
    pub branch_outputs: Option<Vec<usize>>,
    /// Subtract from each sequence's loss the sampling variance of its mean lifted
    /// observation, `s^2 / n` from its `n >= 2` kept rollouts, so the loss is an unbiased
    /// estimate of the population loss. Why: the mean target observation the map is fed is
    /// noisy, and least squares on a noisy regressor shrinks the fit toward zero (errors in
    /// variables); the plain loss carries that shrinkage as an implicit ridge.
    #[serde(default)]
    pub debias: bool,
    /// How the per-step loss weighs its equations (`--loss-weights`).
    #[serde(default)]
    pub loss_weights: LossWeights,
    /// Average each sequence's kept rollouts on the hidden activations, before the affine
    /// last layer, skip and normalisations, instead of averaging every rollout's lifted
    /// observation (`--fast-loss`). The same loss in exact arithmetic, computed with 2-50x
    /// less work on wide outputs or a narrow branch; the float rounding differs, so it is
    /// off by default and maps trained without it are reproduced bit for bit.
    #[serde(default)]
    pub fast_loss: bool,
}

fn default_holdout_every() -> f64 {
    10.0
}

impl TrainerConfig {
    /// The paper's settings (Appendix D) for a plan, with hidden width `hidden`.
    pub fn paper(d_t: usize, d_s: usize, horizon: usize, sequences: usize, rollouts: u64, hidden: usize) -> Self {
        Self {
            d_t,
            d_s,
            horizon,
            sequences,
            rollouts_per_sequence: rollouts,
            hidden: vec![hidden],
            activation: Activation::Relu,
            lr: 1e-3,
            weight_decay: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            adam_eps: 1e-8,
            epochs: 10_000,
            final_epochs: 1_000,
            batch_sequences: 0,
            buffer_bytes: 1 << 30,
            seed: 0,
            input_norm: true,
            output_norm: true,
            warmup_sequences: sequences.min(10),
            arch: Arch::Plain,
            loss: LossForm::Cumulative,
            holdout_fraction: 0.0,
            holdout_every: default_holdout_every(),
            patience: 0,
            member: 0,
            extrapolate: false,
            branch_inputs: None,
            branch_outputs: None,
            debias: false,
            loss_weights: LossWeights::Uniform,
            fast_loss: false,
        }
    }

    /// Sequences held out of the gradient: `round(holdout_fraction * sequences)`, at most
    /// `sequences - 1`.
    pub fn holdout_sequences(&self) -> usize {
        ((self.holdout_fraction * self.sequences as f64).round() as usize).min(self.sequences.saturating_sub(1))
    }

    /// Checks ranges before anything is allocated.
    pub fn validate(&self) -> Result<(), MlpError> {
        let bad = |m: String| Err(MlpError::Config(m));
        for (name, v) in [("d_t", self.d_t), ("d_s", self.d_s), ("horizon", self.horizon), ("sequences", self.sequences)] {
            if v == 0 {
                return bad(format!("{name} must be at least 1"));
            }
        }
        if self.rollouts_per_sequence == 0 {
            return bad("rollouts per sequence must be at least 1".into());
        }
        if let Some(w) = self.hidden.iter().find(|w| **w == 0 || **w > 65_536) {
            return bad(format!("--hidden widths must be in 1..=65536, got {w}"));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!("--lr must be a finite number > 0, got {}", self.lr));
        }
        if !(self.weight_decay >= 0.0 && self.weight_decay.is_finite()) {
            return bad(format!("--weight-decay must be a finite number >= 0, got {}", self.weight_decay));
        }
        for (name, b) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            if !(0.0..1.0).contains(&b) {
                return bad(format!("Adam {name} must be in [0, 1), got {b}"));
            }
        }
        if !(self.adam_eps > 0.0 && self.adam_eps.is_finite()) {
            return bad(format!("Adam eps must be > 0, got {}", self.adam_eps));
        }
        if self.epochs == 0 {
            return bad("--epochs must be at least 1".into());
        }
        if self.warmup_sequences == 0 {
            return bad("warm-up sequences must be at least 1".into());
        }
        if !(0.0..0.9).contains(&self.holdout_fraction) {
            return bad(format!("--holdout must be in [0, 0.9), got {}", self.holdout_fraction));
        }
        if let Some(b) = &self.branch_inputs {
            if self.arch != Arch::Residual {
                return bad("--branch-inputs needs --mlp-arch residual (the plain network has no skip to carry the other components)".into());
            }
            if b.is_empty() || b.windows(2).any(|w| w[0] >= w[1]) || b.iter().any(|&j| j >= self.d_t) {
                return bad(format!("--branch-inputs must list distinct target components in 0..{} in increasing order, got {b:?}", self.d_t));
            }
        }
        if let Some(b) = &self.branch_outputs {
            if self.arch != Arch::Residual {
                return bad("--branch-outputs needs --mlp-arch residual (the plain network has no skip to carry the other components)".into());
            }
            if b.is_empty() || b.windows(2).any(|w| w[0] >= w[1]) || b.iter().any(|&j| j >= self.d_s) {
                return bad(format!("--branch-outputs must list distinct source components in 0..{} in increasing order, got {b:?}", self.d_s));
            }
        }
        if self.fast_loss && self.debias {
            return bad("--fast-loss cannot be combined with --debias (the debiased loss needs every rollout's lifted observation)".into());
        }
        if self.loss_weights == LossWeights::Noise && self.loss != LossForm::PerStep {
            return bad("--loss-weights noise needs --mlp-loss per-step (a cumulative sum mixes the noise of every earlier step)".into());
        }
        if !(self.holdout_every > 0.0 && self.holdout_every.is_finite()) {
            return bad(format!("held-out evaluation interval must be > 0 epochs, got {}", self.holdout_every));
        }
        Ok(())
    }
}
