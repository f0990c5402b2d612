//! [`Trainer`]: the online LUMOS trainer (Algorithm 2, eq. 9).

use std::time::{Duration, Instant};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use lumos_stats::fit::{fit_lin, Equations, LinFitOptions};
use lumos_stats::map_file::{MlpExtrapolation, MlpLayer, MlpSkip, MlpTraining, MlpUndoMap, Normalisation};

use crate::buffer::{claim, InsertOutcome, ReplayBuffer};
use crate::config::{Activation, Arch, LossForm, LossWeights, TrainerConfig};
use crate::MlpError;

/// How much [`Trainer::step_some`] may do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepBudget {
    /// At most this many gradient steps.
    pub max_steps: u64,
    /// Stop starting new steps after this long (at least one step is taken when any is
    /// due); `None` = steps only, which makes the result independent of timing.
    pub max_time: Option<Duration>,
}

impl StepBudget {
    /// Exactly `n` steps (fewer only when training is done), whatever they take.
    pub fn steps(n: u64) -> Self {
        Self { max_steps: n, max_time: None }
    }

    /// As many steps as fit in `t` (at least one when one is due).
    pub fn time(t: Duration) -> Self {
        Self { max_steps: u64::MAX, max_time: Some(t) }
    }
}

/// What one [`Trainer::step_some`] call did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepReport {
    /// Gradient steps taken.
    pub steps: u64,
    /// Loss of the last step's minibatch (before its update); `None` without a step.
    pub last_loss: Option<f64>,
}

/// The frozen normalisation of inputs and outputs (`None` sides are identity).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Norms {
    /// Input `(mean, std)`.
    pub input: Option<(Vec<f32>, Vec<f32>)>,
    /// Output `(mean, std)`.
    pub output: Option<(Vec<f32>, Vec<f32>)>,
}

/// Counters and schedule state (serialised into checkpoints as is).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainState {
    /// Gradient steps taken.
    pub steps: u64,
    /// Epochs trained (fractional with minibatches).
    pub epochs: f64,
    /// Epochs started (seeds the permutation of each).
    pub epoch_index: u64,
    /// The current epoch's sequence order (minibatch mode).
    pub epoch_order: Vec<usize>,
    /// Position in `epoch_order`.
    pub epoch_pos: usize,
    /// [`Trainer::finish_ingest`] was called.
    pub ingest_finished: bool,
    /// `epochs` at that moment.
    pub epochs_at_finish: f64,
    /// Loss of every step's minibatch, in order.
    #[serde(deserialize_with = "nonfinite::nan_f32s")]
    pub losses: Vec<f32>,
    /// `epochs` after every step.
    pub loss_epochs: Vec<f32>,
    /// Seconds spent in gradient steps.
    pub train_seconds: f64,
    /// The held-out loss at every evaluation: `(epochs, loss)`.
    #[serde(default, deserialize_with = "nonfinite::nan_curve")]
    pub holdout_curve: Vec<(f64, f64)>,
    /// The best held-out evaluation so far; its weights are the ones exported.
    #[serde(default)]
    pub best: Option<BestWeights>,
    /// Epochs at which the next held-out evaluation is due.
    #[serde(default)]
    pub next_holdout_epoch: f64,
    /// The held-out loss stopped improving for `patience` epochs.
    #[serde(default)]
    pub stopped_early: bool,
    /// The closed-form start of the residual architecture, once computed.
    #[serde(default)]
    pub residual_init: Option<ResidualInit>,
}

/// Where the lowest held-out loss was seen.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BestWeights {
    /// Epochs trained at that point (0 = the starting weights).
    pub epochs: f64,
    /// Gradient steps taken at that point.
    pub steps: u64,
    /// The held-out loss (the configured loss form, mean over held-out sequences).
    #[serde(deserialize_with = "nonfinite::nan_f64")]
    pub loss: f64,
}

/// serde_json writes a non-finite float as `null` and refuses `null` for a float when
/// reading. These read it back, so that a checkpoint, which holds the expensive sampled
/// data, always loads: as +inf for a condition number (a rank-deficient design, e.g. the
/// Ants' 82 identified of 106 unknowns), as NaN for a loss.
mod nonfinite {
    use serde::{Deserialize, Deserializer};

    pub fn inf_f64<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }

    pub fn nan_f64<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }

    pub fn nan_f32s<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        Ok(Vec::<Option<f32>>::deserialize(d)?.into_iter().map(|x| x.unwrap_or(f32::NAN)).collect())
    }

    pub fn nan_curve<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<(f64, f64)>, D::Error> {
        Ok(Vec::<(f64, Option<f64>)>::deserialize(d)?.into_iter().map(|(e, l)| (e, l.unwrap_or(f64::NAN))).collect())
    }
}

/// The closed-form affine fit the residual architecture starts from (LUMOS-LIN on the
/// same buffered data and loss form, solved by `lumos_stats::fit::fit_lin`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResidualInit {
    /// Equations (rows of the design matrix).
    pub equations: usize,
    /// Condition number of the design's second-moment matrix (infinite for a
    /// rank-deficient design, which the JSON header holds as `null`).
    #[serde(deserialize_with = "nonfinite::inf_f64")]
    pub condition_number: f64,
    /// Rank of the design (`d_t + 1` when every direction is identified).
    pub rank: usize,
    /// Row-major `d_s x d_t` matrix `A` of the fit (raw units).
    pub a: Vec<f64>,
    /// Its per-step bias `b`.
    pub b: Vec<f64>,
}

/// Source-side statistics: per job, the sums and sums of squares of each step's
/// observations over its committed source rollouts (f64), from which
/// `psi^S_h = sum_{t<h} sum_t / n` follows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceMeta {
    /// Committed source rollouts per job.
    pub rollouts: Vec<u64>,
    /// Committed source rollout ranges per job.
    pub committed: Vec<Vec<(u64, u64)>>,
}

/// Summary of a loss curve for reports.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LossSummary {
    /// Steps taken.
    pub steps: u64,
    /// Loss of the first step.
    pub first: f64,
    /// Loss at 10 %, 50 % and 90 % of the steps.
    pub at_10: f64,
    /// See `at_10`.
    pub at_50: f64,
    /// See `at_10`.
    pub at_90: f64,
    /// Loss of the last step.
    pub last: f64,
    /// Smallest step loss.
    pub min: f64,
}

/// The online LUMOS trainer.
///
/// Feed it committed chunks ([`add_target_chunk`](Self::add_target_chunk),
/// [`add_source_chunk`](Self::add_source_chunk)) in any order, call
/// [`step_some`](Self::step_some) whenever there is time (gradient steps start as soon as
/// `warmup_sequences` sequences are ready and use all data ingested so far), then
/// [`finish_ingest`](Self::finish_ingest) and [`train_to_end`](Self::train_to_end).
///
/// The loss of a minibatch `B` of sequences is eq. 9:
/// `(1/|B|) sum_{j in B} sum_{h=1..H} || psi^S_{j,h} - sum_{t<h} (1/k_j) sum_{i kept} U_theta(x^{j,i}_t) ||^2`,
/// minimised by Adam with L2 weight decay, exactly as `torch.optim.Adam` computes it.
pub struct Trainer {
    pub(crate) cfg: TrainerConfig,
    pub(crate) device: Device,
    pub(crate) buffer: ReplayBuffer,
    pub(crate) src_sum: Vec<f64>,
    pub(crate) src_sumsq: Vec<f64>,
    pub(crate) src: SourceMeta,
    /// `[S, H, d_s]` f32: `psi^S` of every job (zero until its first source chunk).
    pub(crate) psi: Tensor,
    pub(crate) norms: Option<Norms>,
    norm_t: Option<NormTensors>,
    pub(crate) params: Vec<Tensor>,
    pub(crate) adam_m: Vec<Tensor>,
    pub(crate) adam_v: Vec<Tensor>,
    pub(crate) state: TrainState,
    /// The caller's description of the run (task, seed, plan), carried by checkpoints.
    pub(crate) run_meta: serde_json::Value,
    /// Seconds per sequence of one gradient step (moving average), to size online steps.
    sec_per_seq: Option<f64>,
    /// `[S, H, d_s]` f32: per-step source means `psi^S_{t+1} - psi^S_t` (per-step loss).
    pub(crate) src_step: Tensor,
    /// Which sequences are held out of the gradient (fixed by the seed).
    holdout: Vec<bool>,
    /// The weights at [`TrainState::best`] (same layout as `params`).
    pub(crate) best_params: Option<Vec<Tensor>>,
    /// The extrapolation rule of the exported weights, cached by the step count it was
    /// computed at.
    extrapolation: std::cell::RefCell<Option<(u64, Option<MlpExtrapolation>)>>,
    /// `[1, d_t]` on the device: 1 for the branch's inputs (`TrainerConfig::branch_inputs`),
    /// 0 elsewhere; built once, applied to the first layer's gradient every step.
    branch_mask: Option<Tensor>,
    /// `[d_s, 1]` on the device: 1 for the branch's outputs
    /// (`TrainerConfig::branch_outputs`), 0 elsewhere; applied to the last layer's
    /// gradient every step.
    output_mask: Option<Tensor>,
    /// `[1, H, d_s]` on the device: the per-step loss's noise weights
    /// (`LossWeights::Noise`), cached until the source statistics change.
    step_weights: std::cell::RefCell<Option<Tensor>>,
}

/// The most kept target observations the non-linearity scores are computed on
/// ([`Trainer::nonlinearity_scores`]); above it, an evenly strided subset. Larger than
/// every committed PolarHalfCheetah and PixelCartPole plan (85,000 and 100,000 rows), so
/// their scores are unchanged.
const SCORE_ROWS: i64 = 131_072;

/// What a loss is evaluated for: the trainer's own network at some weights (which
/// [`Trainer::mean_lift`] can average before the last layer), or any map.
#[derive(Clone, Copy)]
enum Lift<'a> {
    Params(&'a [Tensor]),
    Map(&'a dyn Fn(&Tensor) -> Tensor),
}

struct NormTensors {
    in_mean: Option<Tensor>,
    in_std: Option<Tensor>,
    out_mean: Option<Tensor>,
    out_std: Option<Tensor>,
}

/// Layer shapes `(out, in)` of the network.
pub(crate) fn layer_shapes(cfg: &TrainerConfig) -> Vec<(usize, usize)> {
    let mut dims = vec![cfg.d_t];
    dims.extend(&cfg.hidden);
    dims.push(cfg.d_s);
    dims.windows(2).map(|w| (w[1], w[0])).collect()
}

/// PyTorch's `nn.Linear` initialisation, `U(-1/sqrt(fan_in), 1/sqrt(fan_in))` for weights
/// and biases, drawn from a seeded ChaCha stream so it is the same on every device.
///
/// The residual architecture draws the same values, then zeroes its last layer and adds
/// a zero skip matrix: until the closed-form start is set, it is the zero map, and
/// afterwards exactly the linear fit (a zero last layer hides the hidden layer).
pub(crate) fn init_params(cfg: &TrainerConfig) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x1A11_0F00_D5EE_D000 ^ cfg.member.wrapping_mul(0xD1B5_4A32_D192_ED03));
    let mut out: Vec<Vec<f32>> = Vec::new();
    for (o, i) in layer_shapes(cfg) {
        let bound = 1.0 / (i as f32).sqrt();
        out.push((0..o * i).map(|_| rng.random_range(-bound..bound)).collect());
        out.push((0..o).map(|_| rng.random_range(-bound..bound)).collect());
    }
    if let Some(keep) = &cfg.branch_inputs {
        let d_t = cfg.d_t;
        for (e, w) in out[0].iter_mut().enumerate() {
            if !keep.contains(&(e % d_t)) {
                *w = 0.0;
            }
        }
    }
    if cfg.arch == Arch::Residual {
        let n = out.len();
        out[n - 2].iter_mut().for_each(|w| *w = 0.0);
        out[n - 1].iter_mut().for_each(|b| *b = 0.0);
        out.push(vec![0.0; cfg.d_s * cfg.d_t]);
    }
    out
}

/// `[1, d_t]` on `device`: `1` for the target components in `keep`, `0` elsewhere.
fn branch_mask(d_t: usize, keep: &[usize], device: Device) -> Tensor {
    let m: Vec<f32> = (0..d_t).map(|j| if keep.contains(&j) { 1.0 } else { 0.0 }).collect();
    Tensor::from_slice(&m).to_device(device).view([1, d_t as i64])
}

/// The gradient masks of `cfg`'s branch: its inputs `[1, d_t]` and outputs `[d_s, 1]`.
fn branch_masks(cfg: &TrainerConfig, device: Device) -> (Option<Tensor>, Option<Tensor>) {
    (
        cfg.branch_inputs.as_ref().map(|k| branch_mask(cfg.d_t, k, device)),
        cfg.branch_outputs.as_ref().map(|k| branch_mask(cfg.d_s, k, device).view([cfg.d_s as i64, 1])),
    )
}

/// Shapes of the parameter tensors: `[w0, b0, w1, b1, ...]`, then the skip matrix
/// `[d_s, d_t]` in the residual architecture.
pub(crate) fn param_shapes(cfg: &TrainerConfig) -> Vec<Vec<i64>> {
    let mut v: Vec<Vec<i64>> = layer_shapes(cfg).into_iter().flat_map(|(o, i)| [vec![o as i64, i as i64], vec![o as i64]]).collect();
    if cfg.arch == Arch::Residual {
        v.push(vec![cfg.d_s as i64, cfg.d_t as i64]);
    }
    v
}

/// Which sequences are held out: a seeded permutation's first
/// [`TrainerConfig::holdout_sequences`], so the split depends on the seed only.
fn holdout_mask(cfg: &TrainerConfig) -> Vec<bool> {
    let n = cfg.holdout_sequences();
    let mut mask = vec![false; cfg.sequences];
    if n == 0 {
        return mask;
    }
    let mut order: Vec<usize> = (0..cfg.sequences).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x401D_0000_5EED_0000);
    order.shuffle(&mut rng);
    for &j in &order[..n] {
        mask[j] = true;
    }
    mask
}

fn norm_tensors(n: &Norms, device: Device) -> NormTensors {
    let t = |v: &[f32]| Tensor::from_slice(v).to_device(device);
    NormTensors {
        in_mean: n.input.as_ref().map(|(m, _)| t(m)),
        in_std: n.input.as_ref().map(|(_, s)| t(s)),
        out_mean: n.output.as_ref().map(|(m, _)| t(m)),
        out_std: n.output.as_ref().map(|(_, s)| t(s)),
    }
}

/// Floors a standard deviation so constant components do not blow up: below
/// `1e-3 * max std` (or `1e-6`) a component is scaled as if it had that std.
fn floor_std(std: &mut [f32]) {
    let max = std.iter().copied().fold(0.0f32, f32::max);
    let floor = (1e-3 * max).max(1e-6);
    for s in std {
        if !(*s >= floor) {
            *s = floor;
        }
    }
}

impl Trainer {
    /// A fresh trainer: empty buffer, initial weights from `cfg.seed`.
    pub fn new(cfg: TrainerConfig, device: Device) -> Result<Self, MlpError> {
        cfg.validate()?;
        let buffer = ReplayBuffer::new(cfg.buffer_bytes, cfg.sequences, cfg.horizon, cfg.d_t, cfg.rollouts_per_sequence, cfg.seed, device)?;
        let init = init_params(&cfg);
        let shapes = param_shapes(&cfg);
        let params: Vec<Tensor> =
            init.iter().zip(&shapes).map(|(v, s)| Tensor::from_slice(v).view(s.as_slice()).to_device(device).set_requires_grad(true)).collect();
        let adam_m = params.iter().map(|p| p.zeros_like()).collect();
        let adam_v = params.iter().map(|p| p.zeros_like()).collect();
        let (s, h, ds) = (cfg.sequences, cfg.horizon, cfg.d_s);
        let psi = Tensor::f_zeros([s as i64, h as i64, ds as i64], (Kind::Float, device))?;
        let src_step = Tensor::f_zeros([s as i64, h as i64, ds as i64], (Kind::Float, device))?;
        let (branch_mask, output_mask) = branch_masks(&cfg, device);
        Ok(Self {
            src_step,
            holdout: holdout_mask(&cfg),
            best_params: None,
            extrapolation: std::cell::RefCell::new(None),
            branch_mask,
            output_mask,
            step_weights: std::cell::RefCell::new(None),
            src_sum: vec![0.0; s * h * ds],
            src_sumsq: vec![0.0; s * h * ds],
            src: SourceMeta { rollouts: vec![0; s], committed: vec![Vec::new(); s] },
            psi,
            norms: None,
            norm_t: None,
            params,
            adam_m,
            adam_v,
            state: TrainState {
                steps: 0,
                epochs: 0.0,
                epoch_index: 0,
                epoch_order: Vec::new(),
                epoch_pos: 0,
                ingest_finished: false,
                epochs_at_finish: 0.0,
                losses: Vec::new(),
                loss_epochs: Vec::new(),
                train_seconds: 0.0,
                holdout_curve: Vec::new(),
                best: None,
                next_holdout_epoch: 0.0,
                stopped_early: false,
                residual_init: None,
            },
            buffer,
            cfg,
            device,
            run_meta: serde_json::Value::Null,
            sec_per_seq: None,
        })
    }

    /// Rebuilds a trainer from checkpointed parts (see [`crate::checkpoint`]).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_parts(
        cfg: TrainerConfig,
        device: Device,
        buffer: ReplayBuffer,
        src_sum: Vec<f64>,
        src_sumsq: Vec<f64>,
        src: SourceMeta,
        norms: Option<Norms>,
        params: Vec<Tensor>,
        adam_m: Vec<Tensor>,
        adam_v: Vec<Tensor>,
        best_params: Option<Vec<Tensor>>,
        state: TrainState,
    ) -> Result<Self, MlpError> {
        let (s, h, ds) = (cfg.sequences, cfg.horizon, cfg.d_s);
        let psi = Tensor::f_zeros([s as i64, h as i64, ds as i64], (Kind::Float, device))?;
        let src_step = Tensor::f_zeros([s as i64, h as i64, ds as i64], (Kind::Float, device))?;
        let norm_t = norms.as_ref().map(|n| norm_tensors(n, device));
        let holdout = holdout_mask(&cfg);
        let (branch_mask, output_mask) = branch_masks(&cfg, device);
        let mut t = Self {
            cfg,
            device,
            buffer,
            src_sum,
            src_sumsq,
            src,
            psi,
            norms,
            norm_t,
            params,
            adam_m,
            adam_v,
            state,
            run_meta: serde_json::Value::Null,
            sec_per_seq: None,
            src_step,
            holdout,
            best_params,
            extrapolation: std::cell::RefCell::new(None),
            branch_mask,
            output_mask,
            step_weights: std::cell::RefCell::new(None),
        };
        for job in 0..s {
            if t.src.rollouts[job] > 0 {
                t.update_psi(job)?;
            }
        }
        Ok(t)
    }

    /// The caller's run description stored in checkpoints.
    pub fn run_meta(&self) -> &serde_json::Value {
        &self.run_meta
    }

    /// Sets the run description stored in checkpoints (task, seed, plan, ...).
    pub fn set_run_meta(&mut self, meta: serde_json::Value) {
        self.run_meta = meta;
    }

    /// The configuration.
    pub fn config(&self) -> &TrainerConfig {
        &self.cfg
    }

    /// The training device.
    pub fn device(&self) -> Device {
        self.device
    }

    /// The replay buffer.
    pub fn buffer(&self) -> &ReplayBuffer {
        &self.buffer
    }

    /// Counters and the loss curve.
    pub fn state(&self) -> &TrainState {
        &self.state
    }

    /// The frozen normalisation, once training has started.
    pub fn norms(&self) -> Option<&Norms> {
        self.norms.as_ref()
    }

    /// Committed source rollout ranges of `job`.
    pub fn source_committed(&self, job: usize) -> &[(u64, u64)] {
        &self.src.committed[job]
    }

    /// Committed source rollouts over all jobs.
    pub fn source_rollouts(&self) -> u64 {
        self.src.rollouts.iter().sum()
    }

    /// Target observations committed (kept or dropped by the cap): rollouts x horizon.
    pub fn target_samples(&self) -> u64 {
        self.buffer.committed_total() * self.cfg.horizon as u64
    }

    /// Sequences with source statistics and at least one kept target rollout.
    pub fn ready(&self) -> Vec<usize> {
        (0..self.cfg.sequences).filter(|&j| self.src.rollouts[j] > 0 && self.buffer.kept(j) > 0).collect()
    }

    /// The ready sequences the gradient uses (not held out).
    pub fn train_ready(&self) -> Vec<usize> {
        self.ready().into_iter().filter(|&j| !self.holdout[j]).collect()
    }

    /// The ready held-out sequences (model selection only).
    pub fn holdout_ready(&self) -> Vec<usize> {
        self.ready().into_iter().filter(|&j| self.holdout[j]).collect()
    }

    /// Whether sequence `job` is held out of the gradient.
    pub fn is_held_out(&self, job: usize) -> bool {
        self.holdout.get(job).copied().unwrap_or(false)
    }

    /// Ingests a committed target chunk: rollouts `rollout_begin..+worlds` of `job`,
    /// step-major `[horizon][worlds][d_t]`.
    pub fn add_target_chunk(&mut self, job: usize, rollout_begin: u64, worlds: usize, obs: &[f32]) -> Result<InsertOutcome, MlpError> {
        self.buffer.insert_chunk(job, rollout_begin, worlds, obs)
    }

    /// Ingests a committed source chunk, laid out as a target chunk with `d_s`: only its
    /// per-step sums are kept, since `psi^S` is linear in the observations.
    pub fn add_source_chunk(&mut self, job: usize, rollout_begin: u64, worlds: usize, obs: &[f32]) -> Result<(), MlpError> {
        let (h, ds, s) = (self.cfg.horizon, self.cfg.d_s, self.cfg.sequences);
        if job >= s {
            return Err(MlpError::JobOutOfRange { job, sequences: s });
        }
        let expected = h * worlds * ds;
        if obs.len() != expected {
            return Err(MlpError::Shape {
                what: format!("source chunk of job {job} ({worlds} rollouts x horizon {h} x d_S {ds})"),
                expected,
                got: obs.len(),
            });
        }
        let end = rollout_begin + worlds as u64;
        if let Some(index) = obs.iter().position(|x| !x.is_finite()) {
            return Err(MlpError::NonFinite { role: "source", job, begin: rollout_begin, end, index });
        }
        if !claim(&mut self.src.committed[job], rollout_begin, end) {
            return Err(MlpError::Duplicate { role: "source", job, begin: rollout_begin, end });
        }
        let base = job * h * ds;
        for t in 0..h {
            let sum = &mut self.src_sum[base + t * ds..base + (t + 1) * ds];
            let sq = &mut self.src_sumsq[base + t * ds..base + (t + 1) * ds];
            for row in obs[t * worlds * ds..(t + 1) * worlds * ds].chunks_exact(ds) {
                for c in 0..ds {
                    let v = f64::from(row[c]);
                    sum[c] += v;
                    sq[c] += v * v;
                }
            }
        }
        self.src.rollouts[job] += worlds as u64;
        self.update_psi(job)
    }

    fn update_psi(&mut self, job: usize) -> Result<(), MlpError> {
        let (h, ds) = (self.cfg.horizon, self.cfg.d_s);
        let n = self.src.rollouts[job] as f64;
        let base = job * h * ds;
        let mut acc = vec![0.0f64; ds];
        let mut row = Vec::with_capacity(h * ds);
        let mut step = Vec::with_capacity(h * ds);
        for t in 0..h {
            for c in 0..ds {
                let m = self.src_sum[base + t * ds + c] / n;
                acc[c] += m;
                step.push(m as f32);
            }
            row.extend(acc.iter().map(|&x| x as f32));
        }
        let src = Tensor::from_slice(&row).view([h as i64, ds as i64]).to_device(self.device);
        self.psi.get(job as i64).f_copy_(&src)?;
        let src = Tensor::from_slice(&step).view([h as i64, ds as i64]).to_device(self.device);
        self.src_step.get(job as i64).f_copy_(&src)?;
        *self.step_weights.borrow_mut() = None;
        Ok(())
    }

    /// The per-step loss's weights `[1, H, d_s]` (`None` for uniform weights): the inverse
    /// of the source's per-step variance of each component, pooled over the sequences with
    /// at least two source rollouts, plus a floor of 1e-3 of that component's mean
    /// variance (a step with no spread is not infinitely exact), capped at 1e3 times the
    /// median weight (a component that never moves would otherwise swamp the rest) and
    /// scaled so that the weighted noise floor `sum w v` equals the uniform one `sum v`,
    /// which keeps the loss, and so the weight decay's relative strength, on its usual
    /// scale.
    fn noise_weights(&self) -> Result<Option<Tensor>, MlpError> {
        if self.cfg.loss_weights != LossWeights::Noise {
            return Ok(None);
        }
        if let Some(w) = self.step_weights.borrow().as_ref() {
            return Ok(Some(w.shallow_clone()));
        }
        let w = self.noise_weight_values()?;
        let (h, ds) = (self.cfg.horizon as i64, self.cfg.d_s as i64);
        let t = Tensor::from_slice(&w).view([1, h, ds]).to_device(self.device);
        *self.step_weights.borrow_mut() = Some(t.shallow_clone());
        Ok(Some(t))
    }

    /// The values behind [`noise_weights`](Self::noise_weights), row-major `H x d_s`.
    fn noise_weight_values(&self) -> Result<Vec<f32>, MlpError> {
        let (s, h, ds) = (self.cfg.sequences, self.cfg.horizon, self.cfg.d_s);
        let mut var = vec![0.0f64; h * ds];
        let mut jobs = 0usize;
        for job in 0..s {
            let n = self.src.rollouts[job] as f64;
            if n < 2.0 {
                continue;
            }
            jobs += 1;
            let base = job * h * ds;
            for (e, v) in var.iter_mut().enumerate() {
                let m = self.src_sum[base + e] / n;
                *v += ((self.src_sumsq[base + e] - n * m * m) / (n - 1.0)).max(0.0);
            }
        }
        if jobs == 0 {
            return Err(MlpError::Config("--loss-weights noise needs at least 2 source rollouts of a sequence to estimate the noise".into()));
        }
        var.iter_mut().for_each(|v| *v /= jobs as f64);
        let mut w = vec![0.0f64; h * ds];
        for c in 0..ds {
            let mean = (0..h).map(|t| var[t * ds + c]).sum::<f64>() / h as f64;
            let floor = 1e-3 * mean + f64::MIN_POSITIVE;
            for t in 0..h {
                w[t * ds + c] = 1.0 / (var[t * ds + c] + floor);
            }
        }
        let mut sorted = w.clone();
        sorted.sort_by(f64::total_cmp);
        let cap = 1e3 * sorted[sorted.len() / 2];
        w.iter_mut().for_each(|x| *x = x.min(cap));
        let (num, den): (f64, f64) = var.iter().zip(&w).fold((0.0, 0.0), |(a, b), (v, x)| (a + v, b + x * v));
        let scale = if den > 0.0 && num > 0.0 { num / den } else { 1.0 };
        Ok(w.into_iter().map(|x| (x * scale) as f32).collect())
    }

    /// The smallest and largest per-step loss weight (`None` for uniform weights or
    /// before the source statistics allow them).
    pub fn loss_weight_range(&self) -> Option<(f64, f64)> {
        let w = self.noise_weights().ok()??;
        Some((w.min().double_value(&[]), w.max().double_value(&[])))
    }

    /// `psi^S` of `job`, row-major `horizon x d_s` (rows `h = 1..=H`).
    pub fn source_psi(&self, job: usize) -> Vec<f32> {
        Vec::<f32>::try_from(self.psi.get(job as i64).flatten(0, -1).to_device(Device::Cpu)).unwrap_or_default()
    }

    /// Changes the schedule's length (e.g. a resumed run asked for more epochs); the
    /// weights, optimiser and data are untouched.
    pub fn set_schedule(&mut self, epochs: u64, final_epochs: u64) -> Result<(), MlpError> {
        if epochs == 0 {
            return Err(MlpError::Config("--epochs must be at least 1".into()));
        }
        self.cfg.epochs = epochs;
        self.cfg.final_epochs = final_epochs;
        Ok(())
    }

    /// Switches the loss evaluation (`TrainerConfig::fast_loss`); the loss itself is the
    /// same in exact arithmetic, so a resumed run may change it (its later steps then differ
    /// from a straight run's by float rounding).
    pub fn set_fast_loss(&mut self, fast: bool) -> Result<(), MlpError> {
        let mut cfg = self.cfg.clone();
        cfg.fast_loss = fast;
        cfg.validate()?;
        self.cfg.fast_loss = fast;
        Ok(())
    }

    /// No more chunks will come: from now on at least `final_epochs` are trained.
    pub fn finish_ingest(&mut self) {
        if !self.state.ingest_finished {
            self.state.ingest_finished = true;
            self.state.epochs_at_finish = self.state.epochs;
        }
    }

    /// Whether the schedule is complete (ingestion finished, `epochs` reached, and
    /// `final_epochs` trained since ingestion finished).
    pub fn is_done(&self) -> bool {
        let s = &self.state;
        if s.ingest_finished && s.stopped_early {
            return true;
        }
        s.ingest_finished
            && s.epochs + 1e-9 >= self.cfg.epochs as f64
            && s.epochs - s.epochs_at_finish + 1e-9 >= self.cfg.final_epochs.min(self.cfg.epochs) as f64
    }

    /// Freezes the normalisation from the data ingested so far.
    fn freeze_norms(&mut self, ready: &[usize]) -> Result<(), MlpError> {
        let (d_t, d_s, h) = (self.cfg.d_t, self.cfg.d_s, self.cfg.horizon);
        let input = if self.cfg.input_norm {
            let mask = self.buffer.mask().view([-1]);
            let filled = mask.nonzero().view([-1]);
            let x = self.buffer.obs().index_select(0, &filled).view([-1, d_t as i64]).to_kind(Kind::Double);
            let mean = x.mean_dim(0, false, Kind::Double);
            let std = (x - &mean).square().mean_dim(0, false, Kind::Double).sqrt();
            let to_vec = |t: Tensor| Vec::<f64>::try_from(t.to_device(Device::Cpu)).map(|v| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>());
            let mean = to_vec(mean)?;
            let mut std = to_vec(std)?;
            floor_std(&mut std);
            Some((mean, std))
        } else {
            None
        };
        let output = if self.cfg.output_norm {
            let mut n = 0.0f64;
            let mut sum = vec![0.0f64; d_s];
            let mut sq = vec![0.0f64; d_s];
            for &j in ready {
                n += (self.src.rollouts[j] * h as u64) as f64;
                for t in 0..h {
                    let base = (j * h + t) * d_s;
                    for c in 0..d_s {
                        sum[c] += self.src_sum[base + c];
                        sq[c] += self.src_sumsq[base + c];
                    }
                }
            }
            let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
            let mut std: Vec<f32> = sq.iter().zip(&mean).map(|(q, m)| ((q / n - m * m).max(0.0)).sqrt() as f32).collect();
            floor_std(&mut std);
            Some((mean.into_iter().map(|x| x as f32).collect(), std))
        } else {
            None
        };
        let norms = Norms { input, output };
        self.norm_t = Some(norm_tensors(&norms, self.device));
        self.norms = Some(norms);
        Ok(())
    }

    /// `U_theta` on a `[N, d_t]` tensor (on the training device), at the current weights.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.forward_with(&self.params, x)
    }

    /// `U` with the weights `params` (layout of [`params_host`](Self::params_host)).
    fn forward_with(&self, params: &[Tensor], x: &Tensor) -> Tensor {
        let mut h = self.normalise_input(x.shallow_clone());
        let residual = self.cfg.arch == Arch::Residual;
        let h0 = if residual { Some(h.shallow_clone()) } else { None };
        let layers = (params.len() - usize::from(residual)) / 2;
        for l in 0..layers {
            h = h.linear(&params[2 * l], Some(&params[2 * l + 1]));
            if l + 1 < layers {
                h = self.activate(h);
            }
        }
        if let Some(h0) = h0 {
            h = h + h0.linear::<&Tensor>(&params[2 * layers], None);
        }
        if let Some(n) = &self.norm_t {
            if let (Some(m), Some(s)) = (&n.out_mean, &n.out_std) {
                h = h * s + m;
            }
        }
        h
    }

    /// `(x - mean) / std` with the frozen input normalisation (`x` itself without one).
    fn normalise_input(&self, x: Tensor) -> Tensor {
        match self.norm_t.as_ref().and_then(|n| n.in_mean.as_ref().zip(n.in_std.as_ref())) {
            Some((m, s)) => (x - m) / s,
            None => x,
        }
    }

    /// The hidden layers' activation (`TrainerConfig::activation`).
    fn activate(&self, h: Tensor) -> Tensor {
        match self.cfg.activation {
            Activation::Relu => h.relu(),
            Activation::Tanh => h.tanh(),
        }
    }

    /// `sum_k w_k U(x_k)` per sequence and step: the weighted mean of the kept rollouts'
    /// lifted observations, `[b, h, d_s]` from `x` `[b, k, h, d_t]` and `weight` `[b, k]`,
    /// with the weights `params` (`TrainerConfig::fast_loss`).
    ///
    /// Why: the last layer, the skip and the normalisations are affine, so the mean can be
    /// taken before them, on the hidden activations and the raw inputs. Only the hidden
    /// layers run per rollout, and with `branch_inputs` the first of them reads only the
    /// branch's columns. The same value as averaging [`forward_with`](Self::forward_with)
    /// in exact arithmetic; the float rounding differs.
    fn mean_lift(&self, params: &[Tensor], x: &Tensor, weight: &Tensor) -> Tensor {
        let (b, k) = (weight.size()[0], weight.size()[1]);
        let w4 = weight.view([b, k, 1, 1]);
        // 1 where a sequence has kept rollouts, else 0: the affine parts' constants.
        let sw = weight.sum_dim_intlist(1, false, Kind::Float).view([b, 1, 1]);
        let residual = self.cfg.arch == Arch::Residual;
        let layers = (params.len() - usize::from(residual)) / 2;
        let norm_in = self.norm_t.as_ref().and_then(|n| n.in_mean.as_ref().zip(n.in_std.as_ref()));
        let keep = self.cfg.branch_inputs.as_ref().map(|keep| Tensor::from_slice(&keep.iter().map(|&j| j as i64).collect::<Vec<_>>()).to_device(self.device));
        let (mut hdn, w0) = match &keep {
            Some(ix) => (x.index_select(3, ix), params[0].index_select(1, ix)),
            None => (x.shallow_clone(), params[0].shallow_clone()),
        };
        if let Some((m, s)) = norm_in {
            hdn = match &keep {
                Some(ix) => (hdn - m.index_select(0, ix)) / s.index_select(0, ix),
                None => (hdn - m) / s,
            };
        }
        let weight_of = |l: usize| if l == 0 { &w0 } else { &params[2 * l] };
        for l in 0..layers - 1 {
            hdn = self.activate(hdn.linear(weight_of(l), Some(&params[2 * l + 1])));
        }
        let last = layers - 1;
        let hbar = (hdn * &w4).sum_dim_intlist(1, false, Kind::Float);
        let mut out = hbar.linear::<&Tensor>(weight_of(last), None) + &params[2 * last + 1] * &sw;
        if residual {
            let mut xbar = (x * &w4).sum_dim_intlist(1, false, Kind::Float);
            if let Some((m, s)) = norm_in {
                xbar = (xbar - m * &sw) / s;
            }
            out = out + xbar.linear::<&Tensor>(&params[2 * layers], None);
        }
        if let Some(n) = &self.norm_t {
            if let (Some(m), Some(s)) = (&n.out_mean, &n.out_std) {
                out = out * s + m * &sw;
            }
        }
        out
    }

    /// The weights a map is exported with: the best held-out ones when sequences are
    /// held out (and an evaluation happened), else the current ones.
    pub fn export_params(&self) -> &[Tensor] {
        self.best_params.as_deref().unwrap_or(&self.params)
    }

    /// `U` of observations `[n][d_t]` on the host, as the exported map computes it: the
    /// exported weights ([`export_params`](Self::export_params)) and, when configured, the
    /// linear tail beyond the training data's box ([`extrapolation`](Self::extrapolation)).
    pub fn lift(&self, obs: &[f32]) -> Result<Vec<f32>, MlpError> {
        let d_t = self.cfg.d_t;
        if obs.len() % d_t != 0 {
            return Err(MlpError::Shape { what: format!("observations of dimension d_T {d_t}"), expected: obs.len() / d_t * d_t, got: obs.len() });
        }
        let x = Tensor::from_slice(obs).view([-1, d_t as i64]).to_device(self.device);
        let extra = self.extrapolation()?;
        let y = tch::no_grad(|| match &extra {
            None => self.forward_with(self.export_params(), &x),
            Some(e) => {
                let t = |v: &[f64]| Tensor::from_slice(&v.iter().map(|&x| x as f32).collect::<Vec<f32>>()).to_device(self.device);
                let (lo, hi) = (t(&e.lo), t(&e.hi));
                let slope = t(&e.slope.concat()).view([self.cfg.d_s as i64, d_t as i64]);
                let c = x.maximum(&lo).minimum(&hi);
                self.forward_with(self.export_params(), &c) + (&x - &c).linear::<&Tensor>(&slope, None)
            }
        });
        Ok(Vec::<f32>::try_from(y.flatten(0, -1).to_device(Device::Cpu))?)
    }

    /// The linear tail of the exported map (`None` unless `extrapolate` is configured and
    /// training has started): the box is the per-component range of the kept target
    /// observations, the slope the exported network's mean Jacobian `dU/dx` over them.
    pub fn extrapolation(&self) -> Result<Option<MlpExtrapolation>, MlpError> {
        if !self.cfg.extrapolate || self.norms.is_none() {
            return Ok(None);
        }
        if let Some((steps, e)) = &*self.extrapolation.borrow() {
            if *steps == self.state.steps {
                return Ok(e.clone());
            }
        }
        let e = self.compute_extrapolation()?;
        *self.extrapolation.borrow_mut() = Some((self.state.steps, e.clone()));
        Ok(e)
    }

    fn compute_extrapolation(&self) -> Result<Option<MlpExtrapolation>, MlpError> {
        let Some(x) = self.kept_obs() else { return Ok(None) };
        let to_vec = |t: Tensor| -> Result<Vec<f64>, MlpError> { Ok(Vec::<f64>::try_from(t.to_kind(Kind::Double).to_device(Device::Cpu))?) };
        let lo = to_vec(x.amin(0, false))?;
        let hi = to_vec(x.amax(0, false))?;
        let slope = match self.mean_jacobian(&x)? {
            Some(j) => j,
            None => self.mean_jacobian_autograd(&x)?,
        };
        Ok(Some(MlpExtrapolation { lo, hi, slope }))
    }

    /// The exported map's mean Jacobian `dU/dx` `[d_s][d_t]` over the kept target
    /// observations, in closed form: the extrapolation slope as the map stores it. `None`
    /// before any observation is kept, or for networks deeper than two hidden layers
    /// (whose slope takes [`mean_jacobian_backward`](Self::mean_jacobian_backward)).
    pub fn mean_jacobian_closed_form(&self) -> Result<Option<Vec<Vec<f64>>>, MlpError> {
        match self.kept_obs() {
            Some(x) => self.mean_jacobian(&x),
            None => Ok(None),
        }
    }

    /// The same mean Jacobian by `d_s` backward passes over the kept observations, the
    /// reference [`mean_jacobian_closed_form`](Self::mean_jacobian_closed_form) is checked
    /// and benchmarked against (`bench_train --slopes`). `None` before any is kept.
    pub fn mean_jacobian_backward(&self) -> Result<Option<Vec<Vec<f64>>>, MlpError> {
        self.kept_obs().map(|x| self.mean_jacobian_autograd(&x)).transpose()
    }

    /// The exported map's mean Jacobian over the rows `x` by `d_s` backward passes: any
    /// depth, but PolarAnt's 525k rows x 105 outputs took 3 min per member.
    fn mean_jacobian_autograd(&self, x: &Tensor) -> Result<Vec<Vec<f64>>, MlpError> {
        let n = x.size()[0] as f64;
        let mut slope = Vec::with_capacity(self.cfg.d_s);
        self.output_gradients(x, |_, g| {
            slope.push(Vec::<f64>::try_from((g.sum_dim_intlist(0, false, Kind::Double) / n).to_device(Device::Cpu))?);
            Ok(())
        })?;
        Ok(slope)
    }

    /// The exported map's mean Jacobian `[d_s][d_t]` over the rows `x` in closed form, for
    /// networks of at most two hidden layers (`None` for deeper ones).
    ///
    /// Why: the Jacobian at `x` is `S_out (W_3 D_2(x) W_2 D_1(x) W_1 + P) S_in^-1` with
    /// `D_l(x)` the diagonal of the activation's derivative, so its mean needs only the
    /// means of `D_1` (one hidden layer) or of the outer products `d_2 d_1^T` (two): one
    /// forward pass instead of `d_s` backward passes. The pre-activations are computed by
    /// the same f32 operations as [`forward_with`](Self::forward_with) (its
    /// [`normalise_input`](Self::normalise_input) and layers), so the ReLU's
    /// active sets are the lift's own; the sums and products run in f64.
    fn mean_jacobian(&self, x: &Tensor) -> Result<Option<Vec<Vec<f64>>>, MlpError> {
        let params = self.export_params();
        let residual = self.cfg.arch == Arch::Residual;
        let layers = (params.len() - usize::from(residual)) / 2;
        if layers > 3 {
            return Ok(None);
        }
        let dbl = |t: &Tensor| t.detach().to_kind(Kind::Double);
        let deriv = |z: &Tensor| match self.cfg.activation {
            Activation::Relu => z.gt(0.0).to_kind(Kind::Double),
            Activation::Tanh => 1.0 - z.to_kind(Kind::Double).tanh().square(),
        };
        let n = x.size()[0];
        // Rows per chunk: bounds the hidden activations held at once.
        const CHUNK: i64 = 1 << 15;
        let w = |l: usize| dbl(&params[2 * l]);
        let core = tch::no_grad(|| {
            let mut acc: Option<Tensor> = None;
            if layers > 1 {
                for start in (0..n).step_by(CHUNK as usize) {
                    let h = self.normalise_input(x.slice(0, start, (start + CHUNK).min(n), 1));
                    let z1 = h.linear(&params[0], Some(&params[1]));
                    let d1 = deriv(&z1);
                    let part = if layers == 2 {
                        d1.sum_dim_intlist(0, false, Kind::Double)
                    } else {
                        let z2 = self.activate(z1).linear(&params[2], Some(&params[3]));
                        deriv(&z2).tr().matmul(&d1)
                    };
                    acc = Some(match acc {
                        None => part,
                        Some(a) => a + part,
                    });
                }
            }
            let mut core = match (layers, acc) {
                (1, _) => w(0),
                (2, Some(p)) => w(1).matmul(&(w(0) * (p / n as f64).unsqueeze(1))),
                (3, Some(m)) => w(2).matmul(&(w(1) * (m / n as f64))).matmul(&w(0)),
                // No rows were summed: leave it to the backward passes.
                _ => return None,
            };
            if residual {
                core = core + dbl(&params[2 * layers]);
            }
            if let Some(nt) = &self.norm_t {
                if let Some(s) = &nt.out_std {
                    core = core * dbl(s).unsqueeze(1);
                }
                if let Some(s) = &nt.in_std {
                    core = core / dbl(s).unsqueeze(0);
                }
            }
            Some(core)
        });
        let Some(core) = core else { return Ok(None) };
        let d_t = self.cfg.d_t;
        let flat = Vec::<f64>::try_from(core.to_device(Device::Cpu).contiguous().view([-1]))?;
        Ok(Some(flat.chunks(d_t).map(<[f64]>::to_vec).collect()))
    }

    /// The kept target observations, `[N, d_t]` on the training device; `None` when the
    /// buffer holds none.
    fn kept_obs(&self) -> Option<Tensor> {
        let filled = self.buffer.mask().view([-1]).nonzero().view([-1]);
        (filled.size()[0] > 0).then(|| self.buffer.obs().index_select(0, &filled).view([-1, self.cfg.d_t as i64]))
    }

    /// The exported map's Jacobian at the rows `x` (`[N, d_t]`), one output at a time:
    /// `f(c, dU_c/dx)` with the gradient `[N, d_t]` (raw units).
    fn output_gradients(&self, x: &Tensor, mut f: impl FnMut(usize, &Tensor) -> Result<(), MlpError>) -> Result<(), MlpError> {
        let d_s = self.cfg.d_s;
        // Detached copies: the Jacobian is taken with respect to the inputs only.
        let params: Vec<Tensor> = self.export_params().iter().map(|p| p.detach()).collect();
        let xg = x.detach().set_requires_grad(true);
        let y = self.forward_with(&params, &xg);
        for c in 0..d_s {
            let yc = y.select(1, c as i64).sum(Kind::Float);
            let g = Tensor::f_run_backward(&[yc], &[&xg], c + 1 < d_s, false)?;
            f(c, &g[0])?;
        }
        Ok(())
    }

    /// Per target component `j`, how non-linearly the exported map depends on it:
    /// `sqrt(sum_i Var_x(s_j dU_i/dx_j / s_i))` over the kept target observations, with
    /// `s` the input and output scales (1 without normalisation). A component the map
    /// uses only linearly scores 0 however large its slope, so the score tells which
    /// inputs a non-linear branch needs (`TrainerConfig::branch_inputs`). Empty before
    /// training has started.
    pub fn nonlinearity_scores(&self) -> Result<Vec<f64>, MlpError> {
        let m = self.nonlinearity_matrix()?;
        let d_t = self.cfg.d_t;
        Ok(if m.is_empty() { Vec::new() } else { (0..d_t).map(|j| m.iter().map(|row| row[j]).sum::<f64>().sqrt()).collect() })
    }

    /// Per source component `i`, how non-linearly the exported map computes it:
    /// `sqrt(sum_j Var_x(s_j dU_i/dx_j / s_i))`, the output-side twin of
    /// [`nonlinearity_scores`](Self::nonlinearity_scores): an output the map computes
    /// affinely scores 0 (`TrainerConfig::branch_outputs`). Empty before training has
    /// started.
    pub fn output_nonlinearity_scores(&self) -> Result<Vec<f64>, MlpError> {
        Ok(self.nonlinearity_matrix()?.iter().map(|row| row.iter().sum::<f64>().sqrt()).collect())
    }

    /// `[d_s][d_t]`: `Var_x(s_j dU_i/dx_j / s_i)` over the kept target observations (every
    /// k-th of them where more than [`SCORE_ROWS`] are kept).
    fn nonlinearity_matrix(&self) -> Result<Vec<Vec<f64>>, MlpError> {
        let (d_t, d_s) = (self.cfg.d_t, self.cfg.d_s);
        let Some(norms) = &self.norms else { return Ok(Vec::new()) };
        let Some(mut x) = self.kept_obs() else { return Ok(Vec::new()) };
        let n = x.size()[0];
        if n > SCORE_ROWS {
            // A variance needs no more rows, and the Jacobian costs d_s backward passes
            // over them (PolarAnt's 525k rows x 105 outputs took minutes): every
            // `stride`-th row, so the subset is fixed by the data alone.
            let stride = (n + SCORE_ROWS - 1) / SCORE_ROWS;
            x = x.slice(0, 0, n, stride);
        }
        let s_in = norms.input.as_ref().map_or(vec![1.0; d_t], |(_, s)| s.clone());
        let s_out = norms.output.as_ref().map_or(vec![1.0; d_s], |(_, s)| s.clone());
        let mut m = Vec::with_capacity(d_s);
        self.output_gradients(&x, |c, g| {
            let var: Vec<f64> = Vec::<f64>::try_from(g.to_kind(Kind::Double).var_dim(0, false, false).to_device(Device::Cpu))?;
            m.push(
                var.iter()
                    .enumerate()
                    .map(|(j, v)| {
                        let k = f64::from(s_in[j]) / f64::from(s_out[c]);
                        v * k * k
                    })
                    .collect(),
            );
            Ok(())
        })?;
        Ok(m)
    }

    /// The loss over the sequences `idx` at the current weights (a graph for backward
    /// unless in no_grad).
    fn loss_on(&self, idx: &[usize]) -> Result<Tensor, MlpError> {
        self.loss_with(&self.params, idx, self.cfg.loss)
    }

    /// The loss of form `form` over the sequences `idx` with the weights `params`: eq. 9
    /// (cumulative) or its per-step form (see [`LossForm`]).
    fn loss_with(&self, params: &[Tensor], idx: &[usize], form: LossForm) -> Result<Tensor, MlpError> {
        Ok(self.loss_per_sequence(Lift::Params(params), idx, form)?.mean(Kind::Float))
    }

    /// The loss of form `form` of the map `undo` (e.g. a merged ensemble) on this
    /// trainer's data: the training sequences, or (`holdout`) the held-out ones.
    pub fn loss_of_undo(&self, undo: &crate::TchUndo, form: LossForm, holdout: bool) -> Result<f64, MlpError> {
        let idx = if holdout { self.holdout_ready() } else { self.train_ready() };
        if idx.is_empty() {
            return Err(MlpError::NoData);
        }
        let l = tch::no_grad(|| self.loss_per_sequence(Lift::Map(&|x| undo.forward(x)), &idx, form).map(|l| l.mean(Kind::Float)))?;
        Ok(l.double_value(&[]))
    }

    /// Per held-out sequence, the configured loss at the exported weights (in the order
    /// of [`holdout_ready`](Self::holdout_ready)); their mean is the held-out loss. For
    /// paired comparisons of networks trained on the same data.
    pub fn holdout_losses(&self) -> Result<Vec<f64>, MlpError> {
        let idx = self.holdout_ready();
        if idx.is_empty() {
            return Err(MlpError::NoData);
        }
        let params = self.export_params();
        let l = tch::no_grad(|| self.loss_per_sequence(Lift::Params(params), &idx, self.cfg.loss))?;
        Ok(Vec::<f64>::try_from(l.to_kind(Kind::Double).to_device(Device::Cpu))?)
    }

    /// The loss of form `form` of the map `lift` for each of the sequences `idx` (`[len]`).
    fn loss_per_sequence(&self, lift: Lift<'_>, idx: &[usize], form: LossForm) -> Result<Tensor, MlpError> {
        let (s, k, h, d_t, d_s) = (self.cfg.sequences as i64, self.buffer.quota_per_sequence() as i64, self.cfg.horizon as i64, self.cfg.d_t as i64, self.cfg.d_s as i64);
        let all = idx.len() == self.cfg.sequences;
        let obs = self.buffer.obs().view([s, k, h, d_t]);
        let target = match form {
            LossForm::Cumulative => &self.psi,
            LossForm::PerStep => &self.src_step,
        };
        let (x, mask, target) = if all {
            (obs, self.buffer.mask().shallow_clone(), target.shallow_clone())
        } else {
            let it = Tensor::from_slice(&idx.iter().map(|&j| j as i64).collect::<Vec<_>>()).to_device(self.device);
            (obs.f_index_select(0, &it)?, self.buffer.mask().f_index_select(0, &it)?, target.f_index_select(0, &it)?)
        };
        let b = idx.len() as i64;
        let n = mask.sum_dim_intlist(1, true, Kind::Float).clamp_min(1.0);
        let weight = &mask / &n;
        let (m, y) = match lift {
            Lift::Params(params) if self.cfg.fast_loss => (self.mean_lift(params, &x, &weight), None),
            _ => {
                let y = match lift {
                    Lift::Params(params) => self.forward_with(params, &x.view([-1, d_t])),
                    Lift::Map(f) => f(&x.view([-1, d_t])),
                }
                .view([b, k, h, d_s]);
                ((&y * weight.view([b, k, 1, 1])).sum_dim_intlist(1, false, Kind::Float), Some(y))
            }
        };
        let undone = match form {
            LossForm::Cumulative => m.cumsum(1, Kind::Float),
            LossForm::PerStep => m,
        };
        let weights = self.noise_weights()?;
        let weigh = |t: Tensor| match &weights {
            Some(w) => t * w,
            None => t,
        };
        let mut loss = weigh((target - &undone).square()).sum_dim_intlist([1i64, 2].as_slice(), false, Kind::Float);
        if self.cfg.debias {
            let Some(y) = y else {
                return Err(MlpError::Config("--fast-loss cannot be combined with --debias (the debiased loss needs every rollout's lifted observation)".into()));
            };
            // Per rollout, what the loss compares: each step's lifted observation, or their
            // running sum (whose mean is the running sum of the means, `undone`).
            let z = match form {
                LossForm::Cumulative => y.cumsum(2, Kind::Float),
                LossForm::PerStep => y,
            };
            // E||psi - mean||^2 = ||psi - E z||^2 + tr Cov(z) / n: subtract the unbiased
            // estimate s^2 / n of the second term, where a sequence has two kept rollouts.
            let dev = (&z - undone.unsqueeze(1)) * mask.view([b, k, 1, 1]);
            let ss = weigh(dev.square()).sum_dim_intlist([1i64, 2, 3].as_slice(), false, Kind::Float);
            let n = n.view([b]);
            let two = n.ge(2.0).to_kind(Kind::Float);
            loss = loss - ss / ((&n - 1.0).clamp_min(1.0) * &n) * two;
        }
        Ok(loss)
    }

    /// The configured loss over the training sequences (ready, not held out) at the
    /// exported weights ([`export_params`](Self::export_params)).
    pub fn full_loss(&self) -> Result<f64, MlpError> {
        self.loss_of(self.cfg.loss, false)
    }

    /// The loss of form `form` at the exported weights, over the training sequences or
    /// (`holdout`) the held-out ones; for reports (e.g. eq. 9 of a per-step run).
    pub fn loss_of(&self, form: LossForm, holdout: bool) -> Result<f64, MlpError> {
        let idx = if holdout { self.holdout_ready() } else { self.train_ready() };
        if idx.is_empty() {
            return Err(MlpError::NoData);
        }
        let l = tch::no_grad(|| self.loss_with(self.export_params(), &idx, form))?;
        Ok(l.double_value(&[]))
    }

    /// The configured loss over the held-out sequences at the current weights; `None`
    /// without held-out sequences.
    pub fn holdout_loss(&self) -> Result<Option<f64>, MlpError> {
        let idx = self.holdout_ready();
        if idx.is_empty() {
            return Ok(None);
        }
        let l = tch::no_grad(|| self.loss_on(&idx))?;
        Ok(Some(l.double_value(&[])))
    }

    /// Evaluates the held-out loss now and keeps these weights if it is the lowest so
    /// far; sets `stopped_early` once `patience` epochs passed without improvement.
    fn evaluate_holdout(&mut self) -> Result<(), MlpError> {
        let Some(loss) = self.holdout_loss()? else { return Ok(()) };
        let st = &mut self.state;
        st.holdout_curve.push((st.epochs, loss));
        // On a grid of `holdout_every`, so a run resumed after a final evaluation off the
        // grid keeps the straight run's schedule.
        st.next_holdout_epoch = ((st.epochs + 1e-9) / self.cfg.holdout_every).floor() * self.cfg.holdout_every + self.cfg.holdout_every;
        if st.best.as_ref().is_none_or(|b| loss < b.loss) {
            st.best = Some(BestWeights { epochs: st.epochs, steps: st.steps, loss });
            self.best_params = Some(self.params.iter().map(|p| p.detach().copy()).collect());
            *self.extrapolation.borrow_mut() = None;
        } else if self.cfg.patience > 0 && st.best.as_ref().is_some_and(|b| st.epochs - b.epochs >= self.cfg.patience as f64) {
            st.stopped_early = true;
        }
        Ok(())
    }

    /// The closed-form start of the residual architecture: LUMOS-LIN's affine least
    /// squares on the training sequences, in the configured loss form (per-step means,
    /// or eq. 9's cumulative sums with the bias column `h`), mapped into the network's
    /// normalised coordinates as the skip matrix and the last layer's bias.
    fn residual_start(&mut self) -> Result<(), MlpError> {
        let (h, d_t, d_s) = (self.cfg.horizon, self.cfg.d_t, self.cfg.d_s);
        let (s, k) = (self.cfg.sequences as i64, self.buffer.quota_per_sequence() as i64);
        let train = self.train_ready();
        if train.is_empty() {
            return Err(MlpError::NoData);
        }
        // Per-sequence, per-step means of the kept target rollouts, in f64.
        let mask = self.buffer.mask().to_kind(Kind::Double);
        let weight = &mask / mask.sum_dim_intlist(1, true, Kind::Double).clamp_min(1.0);
        let obs = self.buffer.obs().view([s, k, h as i64, d_t as i64]).to_kind(Kind::Double);
        let means = (obs * weight.view([s, k, 1, 1])).sum_dim_intlist(1, false, Kind::Double);
        let means: Vec<f64> = Vec::<f64>::try_from(means.flatten(0, -1).to_device(Device::Cpu))?;
        let fit_err = |e: lumos_stats::fit::FitError| MlpError::Config(format!("residual start (closed-form affine fit): {e}"));
        let mut eq = Equations::new(d_s, d_t, true);
        for &j in &train {
            let n = self.src.rollouts[j] as f64;
            let src: Vec<f64> = self.src_sum[j * h * d_s..(j + 1) * h * d_s].iter().map(|v| v / n).collect();
            let tgt = &means[j * h * d_t..(j + 1) * h * d_t];
            match self.cfg.loss {
                // One equation per step, each its own "job" so the bias column is 1.
                LossForm::PerStep => {
                    for t in 0..h {
                        eq.push_job(&src[t * d_s..(t + 1) * d_s], &tgt[t * d_t..(t + 1) * d_t]).map_err(fit_err)?;
                    }
                }
                LossForm::Cumulative => {
                    let cum = |v: &[f64], d: usize| {
                        let mut acc = vec![0.0; d];
                        v.chunks(d).flat_map(|r| {
                            acc.iter_mut().zip(r).for_each(|(a, x)| *a += x);
                            acc.clone()
                        }).collect::<Vec<f64>>()
                    };
                    eq.push_job(&cum(&src, d_s), &cum(tgt, d_t)).map_err(fit_err)?;
                }
            }
        }
        let fit = fit_lin(&eq, &LinFitOptions { affine: true, ..LinFitOptions::default() }).map_err(fit_err)?;
        let b = fit.b.clone().unwrap_or_else(|| vec![0.0; d_s]);
        // Normalised coordinates: y = m_o + s_o z, h0 = (x - m_i) / s_i, so
        // z = A' h0 + c with A' = diag(1/s_o) A diag(s_i), c = (A m_i + b - m_o) / s_o.
        let (mi, si) = match self.norms.as_ref().and_then(|n| n.input.clone()) {
            Some((m, sd)) => (m, sd),
            None => (vec![0.0; d_t], vec![1.0; d_t]),
        };
        let (mo, so) = match self.norms.as_ref().and_then(|n| n.output.clone()) {
            Some((m, sd)) => (m, sd),
            None => (vec![0.0; d_s], vec![1.0; d_s]),
        };
        let mut skip = vec![0.0f32; d_s * d_t];
        let mut bias = vec![0.0f32; d_s];
        for i in 0..d_s {
            let mut c = b[i] - f64::from(mo[i]);
            for j in 0..d_t {
                let a = fit.a[i * d_t + j];
                skip[i * d_t + j] = (a * f64::from(si[j]) / f64::from(so[i])) as f32;
                c += a * f64::from(mi[j]);
            }
            bias[i] = (c / f64::from(so[i])) as f32;
        }
        let mut values = self.params_host()?;
        let n = values.len();
        values[n - 1] = skip;
        values[n - 2] = bias;
        values[n - 3].iter_mut().for_each(|w| *w = 0.0);
        self.set_params(&values)?;
        self.state.residual_init = Some(ResidualInit {
            equations: fit.diagnostics.equations,
            condition_number: fit.diagnostics.condition_number,
            rank: fit.diagnostics.rank,
            a: fit.a,
            b,
        });
        Ok(())
    }

    /// The next minibatch, advancing the epoch counter; `None` if nothing is ready.
    fn next_batch(&mut self, cap: Option<usize>) -> Option<Vec<usize>> {
        let ready = self.train_ready();
        if ready.is_empty() {
            return None;
        }
        let b = match (self.cfg.batch_sequences, cap) {
            (0, Some(c)) => c.max(1),
            (b, Some(c)) => b.min(c.max(1)),
            (b, None) => b,
        };
        if b == 0 || b >= ready.len() {
            self.state.epochs += 1.0;
            self.state.epoch_index += 1;
            return Some(ready);
        }
        if self.state.epoch_pos >= self.state.epoch_order.len() {
            let mut order = ready;
            let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed ^ 0xE90C_4000_0000_0000 ^ self.state.epoch_index.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ self.cfg.member.wrapping_mul(0x8CB9_2BA7_2F3D_8DD7));
            order.shuffle(&mut rng);
            self.state.epoch_order = order;
            self.state.epoch_pos = 0;
            self.state.epoch_index += 1;
        }
        let n = self.state.epoch_order.len();
        let end = (self.state.epoch_pos + b).min(n);
        let batch = self.state.epoch_order[self.state.epoch_pos..end].to_vec();
        self.state.epochs += batch.len() as f64 / n as f64;
        self.state.epoch_pos = end;
        Some(batch)
    }

    /// One gradient step; `None` when nothing is ready yet or the warm-up is not met.
    pub fn step(&mut self) -> Result<Option<f64>, MlpError> {
        self.step_capped(None)
    }

    /// Starts training if it has not started: freezes the normalisation and, in the
    /// residual architecture, sets the closed-form start. `false` while too little data
    /// is ready (fewer than `warmup_sequences`, or, for the residual architecture, before
    /// [`finish_ingest`](Self::finish_ingest): its start needs all the data). The first
    /// gradient step calls it; call it directly to inspect the starting point.
    pub fn start(&mut self) -> Result<bool, MlpError> {
        if self.norms.is_some() {
            return Ok(true);
        }
        let residual = self.cfg.arch == Arch::Residual;
        if residual && !self.state.ingest_finished {
            return Ok(false);
        }
        let ready = self.train_ready();
        let warm = self.cfg.warmup_sequences.min(self.cfg.sequences);
        if ready.is_empty() || (ready.len() < warm && !self.state.ingest_finished) {
            return Ok(false);
        }
        self.freeze_norms(&ready)?;
        if residual {
            if let Err(e) = self.residual_start() {
                // Not started: a later call tries again rather than train from zero.
                self.norms = None;
                self.norm_t = None;
                return Err(e);
            }
        }
        Ok(true)
    }

    /// [`step`](Self::step) on at most `cap` sequences (`None`: the configured batch).
    fn step_capped(&mut self, cap: Option<usize>) -> Result<Option<f64>, MlpError> {
        if !self.start()? {
            return Ok(None);
        }
        if self.state.ingest_finished && self.state.epochs + 1e-9 >= self.state.next_holdout_epoch {
            // Before the step: the first evaluation sees the starting weights (for the
            // residual architecture, the linear fit), so the export is never worse on
            // held-out data than where training started.
            self.evaluate_holdout()?;
            if self.is_done() {
                return Ok(None);
            }
        }
        let t0 = Instant::now();
        let Some(batch) = self.next_batch(cap) else { return Ok(None) };
        for p in &mut self.params {
            p.zero_grad();
        }
        let loss = self.loss_on(&batch)?;
        loss.f_backward()?;
        let value = loss.double_value(&[]);
        self.adam_update()?;
        self.state.steps += 1;
        self.state.losses.push(value as f32);
        self.state.loss_epochs.push(self.state.epochs as f32);
        let dt = t0.elapsed().as_secs_f64();
        self.state.train_seconds += dt;
        let per = dt / batch.len() as f64;
        self.sec_per_seq = Some(self.sec_per_seq.map_or(per, |e| 0.8 * e + 0.2 * per));
        Ok(Some(value))
    }

    /// `torch.optim.Adam` (L2 weight decay, bias-corrected moments), in place.
    fn adam_update(&mut self) -> Result<(), MlpError> {
        let cfg = &self.cfg;
        let t = (self.state.steps + 1) as i32;
        let bc1 = 1.0 - cfg.beta1.powi(t);
        let bc2_sqrt = (1.0 - cfg.beta2.powi(t)).sqrt();
        let step_size = cfg.lr / bc1;
        let mask = &self.branch_mask;
        // The last layer's weight: `[w0, b0, ..., w_last, b_last, skip]`.
        let last_w = self.params.len().saturating_sub(3);
        let out_mask = &self.output_mask;
        tch::no_grad(|| -> Result<(), MlpError> {
            for (k, ((p, m), v)) in self.params.iter_mut().zip(&mut self.adam_m).zip(&mut self.adam_v).enumerate() {
                let mut g = p.grad();
                if !g.defined() {
                    continue;
                }
                if let (0, Some(mask)) = (k, mask) {
                    // The first layer's masked columns start at zero (init_params) and,
                    // with a zero gradient, stay exactly zero under Adam and decay.
                    g = g * mask;
                }
                if let Some(om) = out_mask.as_ref().filter(|_| k == last_w) {
                    // The residual start zeroes the last layer, so the masked output rows
                    // stay zero: those outputs are the skip's and the bias's alone.
                    g = g * om;
                }
                if cfg.weight_decay != 0.0 {
                    g = g + &*p * cfg.weight_decay;
                }
                let _ = m.f_lerp_(&g, 1.0 - cfg.beta1)?;
                let _ = v.f_mul_scalar_(cfg.beta2)?;
                let _ = v.f_add_(&(&g * &g * (1.0 - cfg.beta2)))?;
                let denom = v.sqrt() / bc2_sqrt + cfg.adam_eps;
                let _ = p.f_sub_(&(&*m / denom * step_size))?;
            }
            Ok(())
        })
    }

    /// Gradient steps within `budget`; the call to make while waiting for batches.
    /// Does nothing once [`is_done`](Self::is_done).
    ///
    /// With a time budget while ingestion is still running, a step whose full batch would
    /// overrun the budget is taken on a random minibatch of the ready sequences sized to
    /// fit it (from the measured cost per sequence), so a call stays within a few
    /// milliseconds and the simulators are not kept waiting; after
    /// [`finish_ingest`](Self::finish_ingest) the configured batch is always used.
    pub fn step_some(&mut self, budget: StepBudget) -> Result<StepReport, MlpError> {
        let t0 = Instant::now();
        let mut report = StepReport::default();
        while report.steps < budget.max_steps && !self.is_done() {
            if let Some(t) = budget.max_time {
                if report.steps > 0 && t0.elapsed() >= t {
                    break;
                }
            }
            let cap = match (budget.max_time, self.sec_per_seq, self.state.ingest_finished) {
                (Some(t), Some(per), false) if per > 0.0 => Some(((t.as_secs_f64() / per) as usize).max(1)),
                _ => None,
            };
            match self.step_capped(cap)? {
                Some(l) => {
                    report.steps += 1;
                    report.last_loss = Some(l);
                }
                None => break,
            }
        }
        Ok(report)
    }

    /// Finishes ingestion and trains until [`is_done`](Self::is_done); `on_step` sees the
    /// trainer after every `every` steps (progress, checkpoints) and may stop early by
    /// returning `false`.
    pub fn train_to_end(&mut self, every: u64, mut on_step: impl FnMut(&Trainer) -> Result<bool, MlpError>) -> Result<(), MlpError> {
        self.finish_ingest();
        if self.ready().is_empty() {
            return Err(MlpError::NoData);
        }
        let every = every.max(1);
        while !self.is_done() {
            let r = self.step_some(StepBudget::steps(every))?;
            if r.steps == 0 {
                if self.is_done() {
                    break; // stopped early at a held-out evaluation
                }
                return Err(MlpError::NoData);
            }
            if !on_step(self)? {
                break;
            }
        }
        // The last weights compete too.
        if self.state.holdout_curve.last().is_none_or(|&(e, _)| e < self.state.epochs) {
            self.evaluate_holdout()?;
        }
        Ok(())
    }

    /// Summary of the loss curve.
    pub fn loss_summary(&self) -> LossSummary {
        let l = &self.state.losses;
        if l.is_empty() {
            return LossSummary::default();
        }
        let at = |f: f64| f64::from(l[((l.len() - 1) as f64 * f).round() as usize]);
        LossSummary {
            steps: l.len() as u64,
            first: f64::from(l[0]),
            at_10: at(0.1),
            at_50: at(0.5),
            at_90: at(0.9),
            last: f64::from(l[l.len() - 1]),
            min: l.iter().copied().fold(f64::INFINITY, |m, x| m.min(f64::from(x))),
        }
    }

    /// The current weights as host vectors, `[w0, b0, w1, b1, ...]` (row-major `w`), then
    /// the skip matrix `[d_s][d_t]` in the residual architecture.
    pub fn params_host(&self) -> Result<Vec<Vec<f32>>, MlpError> {
        self.params.iter().map(|p| Ok(Vec::<f32>::try_from(p.detach().flatten(0, -1).to_device(Device::Cpu))?)).collect()
    }

    /// A fresh network on a copy of this trainer's data, as [`retrain`](Self::retrain)
    /// but leaving this trainer as it is (ensemble members).
    pub fn fork(&self, cfg: TrainerConfig) -> Result<Trainer, MlpError> {
        let copy = Trainer {
            cfg: self.cfg.clone(),
            device: self.device,
            buffer: self.buffer.deep_copy(),
            src_sum: self.src_sum.clone(),
            src_sumsq: self.src_sumsq.clone(),
            src: self.src.clone(),
            psi: self.psi.copy(),
            norms: None,
            norm_t: None,
            params: Vec::new(),
            adam_m: Vec::new(),
            adam_v: Vec::new(),
            state: self.state.clone(),
            run_meta: self.run_meta.clone(),
            sec_per_seq: None,
            src_step: self.src_step.copy(),
            holdout: self.holdout.clone(),
            best_params: None,
            extrapolation: std::cell::RefCell::new(None),
            branch_mask: self.branch_mask.as_ref().map(Tensor::shallow_clone),
            output_mask: self.output_mask.as_ref().map(Tensor::shallow_clone),
            step_weights: std::cell::RefCell::new(None),
        };
        copy.retrain(cfg)
    }

    /// A fresh network on this trainer's data: the buffer and source statistics are kept,
    /// the weights, optimiser, normalisation and schedule start over under `cfg`, which
    /// must describe the same data (dimensions, plan, buffer cap and seed). For retraining
    /// a sampled checkpoint with other network settings.
    pub fn retrain(self, cfg: TrainerConfig) -> Result<Trainer, MlpError> {
        let o = &self.cfg;
        let same = o.d_t == cfg.d_t && o.d_s == cfg.d_s && o.horizon == cfg.horizon && o.sequences == cfg.sequences && o.rollouts_per_sequence == cfg.rollouts_per_sequence && o.buffer_bytes == cfg.buffer_bytes && o.seed == cfg.seed;
        if !same {
            return Err(MlpError::Config(format!(
                "retraining needs the data's own plan: d_T {}, d_S {}, horizon {}, sequences {}, rollouts {}, buffer {} bytes, seed {}",
                o.d_t, o.d_s, o.horizon, o.sequences, o.rollouts_per_sequence, o.buffer_bytes, o.seed
            )));
        }
        let mut t = Trainer::new(cfg, self.device)?;
        t.buffer = self.buffer;
        t.src_sum = self.src_sum;
        t.src_sumsq = self.src_sumsq;
        t.src = self.src;
        t.psi = self.psi;
        t.src_step = self.src_step;
        t.run_meta = self.run_meta;
        Ok(t)
    }

    /// Replaces the network and its schedule state wholesale (a restored network file).
    pub(crate) fn install_network(&mut self, norms: Option<Norms>, params: Vec<Tensor>, adam_m: Vec<Tensor>, adam_v: Vec<Tensor>, best: Option<Vec<Tensor>>, state: TrainState) {
        self.norm_t = norms.as_ref().map(|n| norm_tensors(n, self.device));
        self.norms = norms;
        self.params = params;
        self.adam_m = adam_m;
        self.adam_v = adam_v;
        self.best_params = best;
        self.state = state;
        self.sec_per_seq = None;
        *self.extrapolation.borrow_mut() = None;
        *self.step_weights.borrow_mut() = None;
    }

    /// Replaces the weights (and resets Adam's moments), e.g. to start from given ones;
    /// layout as [`params_host`](Self::params_host).
    pub fn set_params(&mut self, values: &[Vec<f32>]) -> Result<(), MlpError> {
        let shapes = param_shapes(&self.cfg);
        if values.len() != shapes.len() {
            return Err(MlpError::Shape { what: "parameter list".into(), expected: shapes.len(), got: values.len() });
        }
        for (i, (v, s)) in values.iter().zip(&shapes).enumerate() {
            let n: i64 = s.iter().product();
            if v.len() as i64 != n {
                return Err(MlpError::Shape { what: format!("parameter {i}"), expected: n as usize, got: v.len() });
            }
        }
        self.params = values.iter().zip(&shapes).map(|(v, s)| Tensor::from_slice(v).view(s.as_slice()).to_device(self.device).set_requires_grad(true)).collect();
        self.adam_m = self.params.iter().map(|p| p.zeros_like()).collect();
        self.adam_v = self.params.iter().map(|p| p.zeros_like()).collect();
        *self.extrapolation.borrow_mut() = None;
        Ok(())
    }

    /// The trained map in the plain map-file format: the exported weights
    /// ([`export_params`](Self::export_params)), the skip matrix of the residual
    /// architecture and, when configured, the linear tail ([`extrapolation`](Self::extrapolation)).
    pub fn to_map(&self, task: &str, source: &str, metadata: serde_json::Value) -> Result<MlpUndoMap, MlpError> {
        let host: Vec<Vec<f32>> = self.export_params().iter().map(|p| Ok(Vec::<f32>::try_from(p.detach().flatten(0, -1).to_device(Device::Cpu))?)).collect::<Result<_, MlpError>>()?;
        let shapes = layer_shapes(&self.cfg);
        let layers = shapes
            .iter()
            .enumerate()
            .map(|(l, &(_, i))| MlpLayer {
                w: host[2 * l].chunks(i).map(|r| r.iter().map(|&x| f64::from(x)).collect()).collect(),
                b: host[2 * l + 1].iter().map(|&x| f64::from(x)).collect(),
            })
            .collect();
        let conv = |p: &Option<(Vec<f32>, Vec<f32>)>| {
            p.as_ref().map(|(m, s)| Normalisation { mean: m.iter().map(|&x| f64::from(x)).collect(), std: s.iter().map(|&x| f64::from(x)).collect() })
        };
        let (input_norm, output_norm) = match &self.norms {
            Some(n) => (conv(&n.input), conv(&n.output)),
            None => (None, None),
        };
        let final_loss = self.full_loss().unwrap_or(f64::NAN);
        let training = MlpTraining {
            epochs: self.state.epochs,
            steps: self.state.steps,
            sequences: self.train_ready().len(),
            final_loss,
            lr: self.cfg.lr,
            weight_decay: self.cfg.weight_decay,
        };
        let skip = (self.cfg.arch == Arch::Residual).then(|| {
            let w = &host[host.len() - 1];
            MlpSkip { w: w.chunks(self.cfg.d_t).map(|r| r.iter().map(|&x| f64::from(x)).collect()).collect() }
        });
        let map = MlpUndoMap::new(task, source, self.cfg.activation.name(), input_norm, output_norm, layers, training, self.target_samples(), metadata)
            .with_skip(skip)
            .with_extrapolation(self.extrapolation()?);
        map.validate()?;
        Ok(map)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    /// A trainer on seeded random data with `k` rollouts per sequence, sequence 0 holding
    /// only 2 of them (a partly filled mask), after `steps` steps (norms frozen, the
    /// residual start done, a non-zero last layer).
    fn trainer(mut cfg: TrainerConfig, steps: u64) -> Trainer {
        let (s, k, h, d_t, d_s) = (cfg.sequences, cfg.rollouts_per_sequence as usize, cfg.horizon, cfg.d_t, cfg.d_s);
        cfg.buffer_bytes = (s * k * h * d_t * 4) as u64;
        cfg.warmup_sequences = 2;
        let mut t = Trainer::new(cfg, Device::Cpu).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for j in 0..s {
            let w = if j == 0 { 2 } else { k };
            let x: Vec<f32> = (0..h * w * d_t).map(|_| rng.random_range(-2.0..2.0)).collect();
            t.add_target_chunk(j, 0, w, &x).unwrap();
            let y: Vec<f32> = (0..h * d_s).map(|_| rng.random_range(-1.0..1.0) + 3.0).collect();
            t.add_source_chunk(j, 0, 1, &y).unwrap();
        }
        t.finish_ingest();
        t.step_some(StepBudget::steps(steps)).unwrap();
        t
    }

    /// The loss and the gradient Adam uses at the current weights, per rollout or fast.
    fn loss_and_grads(t: &mut Trainer, fast: bool, idx: &[usize], form: LossForm) -> (f64, Vec<Vec<f32>>) {
        t.cfg.fast_loss = fast;
        for p in &mut t.params {
            p.zero_grad();
        }
        let loss = t.loss_per_sequence(Lift::Params(&t.params), idx, form).unwrap().mean(Kind::Float);
        loss.backward();
        // The per-rollout path leaves a raw gradient on the masked first-layer columns
        // (adam_update masks it); the fast path never reads those columns.
        let grads = t
            .params
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let g = match (i, &t.branch_mask) {
                    (0, Some(m)) => p.grad() * m,
                    _ => p.grad(),
                };
                Vec::<f32>::try_from(g.view([-1])).unwrap()
            })
            .collect();
        (loss.double_value(&[]), grads)
    }

    /// A residual network of two hidden layers whose branch reads inputs 1, 3 and writes
    /// outputs 0, 2.
    fn residual_branch() -> TrainerConfig {
        let mut cfg = TrainerConfig::paper(5, 4, 6, 7, 4, 16);
        cfg.arch = Arch::Residual;
        cfg.hidden = vec![16, 8];
        cfg.branch_inputs = Some(vec![1, 3]);
        cfg.branch_outputs = Some(vec![0, 2]);
        cfg
    }

    /// A plain tanh network on raw (unnormalised) inputs.
    fn tanh_raw() -> TrainerConfig {
        let mut cfg = TrainerConfig::paper(5, 4, 6, 7, 4, 16);
        cfg.activation = Activation::Tanh;
        cfg.input_norm = false;
        cfg
    }

    #[test]
    fn the_fast_loss_equals_the_per_rollout_loss_and_gradient() {
        let (residual, tanh) = (residual_branch(), tanh_raw());
        let mut all_in = residual.clone();
        all_in.branch_inputs = None;
        all_in.branch_outputs = None;
        for (name, cfg) in [("plain", TrainerConfig::paper(5, 4, 6, 7, 4, 16)), ("plain tanh, raw inputs", tanh), ("residual, branch", residual), ("residual, all inputs", all_in)] {
            let mut t = trainer(cfg, 3);
            for form in [LossForm::Cumulative, LossForm::PerStep] {
                for idx in [t.ready(), vec![0, 4, 5]] {
                    let (a, ga) = loss_and_grads(&mut t, false, &idx, form);
                    let (b, gb) = loss_and_grads(&mut t, true, &idx, form);
                    assert!((a - b).abs() <= 1e-5 * a.abs(), "{name} {form:?}: loss {a} per rollout, {b} fast");
                    for (p, (x, y)) in ga.iter().zip(&gb).enumerate() {
                        // f32 sums in another order, through a loss that subtracts nearly
                        // equal cumulative sums: agreement to 1e-3 of the largest entry.
                        let scale = x.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
                        let worst = x.iter().zip(y).map(|(u, v)| (u - v).abs()).fold(0.0f32, f32::max);
                        assert!(worst <= 1e-3 * scale, "{name} {form:?}: gradient of parameter {p} differs by {worst} (scale {scale})");
                    }
                }
            }
        }
    }

    #[test]
    fn the_closed_form_mean_jacobian_equals_the_backward_passes() {
        let residual = residual_branch();
        let mut tanh = tanh_raw();
        tanh.hidden = vec![12, 9];
        let mut one = residual.clone();
        one.hidden = vec![16];
        one.branch_inputs = None;
        one.branch_outputs = None;
        let mut deep = TrainerConfig::paper(5, 4, 6, 7, 4, 16);
        deep.hidden = vec![8, 8, 8];
        for (name, cfg) in [("plain", TrainerConfig::paper(5, 4, 6, 7, 4, 16)), ("tanh, two layers, raw inputs", tanh), ("residual, two layers, branch", residual), ("residual, one layer", one)] {
            let t = trainer(cfg, 5);
            let x = t.kept_obs().unwrap();
            let want = t.mean_jacobian_autograd(&x).unwrap();
            let got = t.mean_jacobian(&x).unwrap().expect("at most two hidden layers");
            let scale = want.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
            let worst = want.iter().flatten().zip(got.iter().flatten()).map(|(a, b)| (a - b).abs()).fold(0.0f64, f64::max);
            assert!(scale > 1e-2 && worst <= 1e-5 * scale, "{name}: worst difference {worst} (scale {scale})");
            assert_eq!((got.len(), got[0].len()), (4, 5), "{name}: [d_s][d_t]");
            // The exported tail is the closed form.
            assert_eq!(t.compute_extrapolation().unwrap().unwrap().slope, got, "{name}");
        }
        // Deeper networks keep the backward passes.
        let t = trainer(deep, 2);
        assert!(t.mean_jacobian(&t.kept_obs().unwrap()).unwrap().is_none());
    }

    #[test]
    fn a_rank_deficient_residual_start_checkpoints_and_loads() {
        // A target component that never moves: the closed-form start identifies 4 of 5
        // unknowns per output, and its condition number is infinite (`null` in JSON).
        let mut cfg = TrainerConfig::paper(4, 3, 5, 6, 3, 8);
        cfg.arch = Arch::Residual;
        cfg.buffer_bytes = 1 << 20;
        cfg.warmup_sequences = 2;
        let mut t = Trainer::new(cfg, Device::Cpu).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for j in 0..6 {
            let x: Vec<f32> = (0..5 * 3 * 4).map(|i| if i % 4 == 3 { 0.0 } else { rng.random_range(-1.0..1.0) }).collect();
            t.add_target_chunk(j, 0, 3, &x).unwrap();
            let y: Vec<f32> = (0..5 * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
            t.add_source_chunk(j, 0, 1, &y).unwrap();
        }
        t.finish_ingest();
        t.step_some(StepBudget::steps(4)).unwrap();
        let init = t.state().residual_init.clone().unwrap();
        assert!(init.condition_number.is_infinite() && init.rank < 5, "{init:?}");
        let dir = std::env::temp_dir().join(format!("lumos-rank-deficient-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("ck.bin");
        crate::checkpoint::save(&t, &path).unwrap();
        let mut back = crate::checkpoint::load(&path, Device::Cpu).unwrap();
        assert!(back.state().residual_init.as_ref().unwrap().condition_number.is_infinite());
        assert_eq!(back.state().losses, t.state().losses);
        // And it trains on exactly as the original does.
        t.step_some(StepBudget::steps(2)).unwrap();
        back.step_some(StepBudget::steps(2)).unwrap();
        assert_eq!(back.state().losses, t.state().losses);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_fast_loss_refuses_the_debiased_loss() {
        let mut cfg = TrainerConfig::paper(5, 4, 6, 7, 4, 16);
        cfg.fast_loss = true;
        cfg.debias = true;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("--fast-loss cannot be combined with --debias"), "{e}");
        // Nor may a resumed debiased run switch to it.
        cfg.fast_loss = false;
        let mut t = trainer(cfg, 1);
        let e = t.set_fast_loss(true).unwrap_err().to_string();
        assert!(e.contains("--debias") && !t.config().fast_loss, "{e}");
        t.set_fast_loss(false).unwrap();
    }
}
