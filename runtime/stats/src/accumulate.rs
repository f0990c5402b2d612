//! Streaming per-step statistics of observations, and the feature sums built from them.
//!
//! A [`StepAccumulator`] belongs to one job (one open-loop action sequence of length
//! `horizon`). It receives batches of `f32` observations laid out
//! `[num_steps][num_worlds][dim]` for the steps `step_begin..step_begin + num_steps`, from
//! any number of rollouts, in any order, and keeps per step `t`:
//!
//! * `count_t`: number of observations accepted for step `t`,
//! * `sum_t`: their elementwise sum (f64),
//! * `sumsq_t`: the elementwise sum of their squares (f64).
//!
//! From these it derives the empirical feature sums `psihat_h = sum_{t<h} mean_t` that
//! LUMOS-LIN regresses on, and a variance estimate for confidence bounds.

use serde::{Deserialize, Serialize};

/// Why [`StepAccumulator::add_batch`] refused a well-formed batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RejectReason {
    /// The batch holds a NaN or an infinity; `first_index` is its position in `data`
    /// (step-major, then world, then component).
    NonFinite {
        /// Index into the batch's `data` slice of the first non-finite value.
        first_index: usize,
    },
}

/// Result of offering a well-shaped batch to [`StepAccumulator::add_batch`].
///
/// A rejected batch is an expected event (a diverged simulation), not an error: the
/// caller counts it and carries on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BatchOutcome {
    /// The batch was added.
    Accepted {
        /// Observations added: `num_steps * num_worlds`.
        samples: u64,
    },
    /// The batch was dropped whole and the accumulator is unchanged.
    Rejected {
        /// Why it was dropped.
        reason: RejectReason,
    },
}

/// Errors of [`StepAccumulator`] operations: malformed batches, missing data, or
/// accumulators (or checkpoints) whose shapes do not agree.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AccumulateError {
    /// `data.len()` is not `num_steps * num_worlds * dim`.
    #[error(
        "batch data has {got} values, expected num_steps ({num_steps}) x num_worlds \
         ({num_worlds}) x dim ({dim}) = {expected}"
    )]
    DataLength {
        /// Length of the `data` slice.
        got: usize,
        /// `num_steps * num_worlds * dim`.
        expected: usize,
        /// Declared number of steps.
        num_steps: usize,
        /// Declared number of worlds.
        num_worlds: usize,
        /// The accumulator's observation dimension.
        dim: usize,
    },
    /// `num_steps * num_worlds * dim` does not fit in `usize`.
    #[error("batch shape num_steps ({num_steps}) x num_worlds ({num_worlds}) x dim ({dim}) overflows usize")]
    ShapeOverflow {
        /// Declared number of steps.
        num_steps: usize,
        /// Declared number of worlds.
        num_worlds: usize,
        /// The accumulator's observation dimension.
        dim: usize,
    },
    /// The batch covers steps beyond the horizon.
    #[error("batch covers steps {step_begin}..{step_begin}+{num_steps}, beyond horizon {horizon}")]
    StepRange {
        /// First step of the batch.
        step_begin: usize,
        /// Number of steps in the batch.
        num_steps: usize,
        /// The accumulator's horizon.
        horizon: usize,
    },
    /// A step index passed to an accessor is not below the horizon.
    #[error("step {step} is out of range, horizon is {horizon}")]
    StepOutOfRange {
        /// The step asked for.
        step: usize,
        /// The accumulator's horizon.
        horizon: usize,
    },
    /// A statistic needs a step that has no accepted observation yet.
    #[error("step {step} has no accepted observations")]
    EmptyStep {
        /// The first step without data.
        step: usize,
    },
    /// A per-step count would exceed `u64::MAX`.
    #[error("observation count of step {step} would overflow u64")]
    CountOverflow {
        /// The step whose count overflows.
        step: usize,
    },
    /// Two accumulators (or an accumulator and a checkpoint) disagree in a dimension.
    #[error("accumulator field `{field}` is {got}, expected {expected}")]
    Mismatch {
        /// Which quantity disagrees (`horizon`, `dim`, `counts`, `sums`, `sumsq`).
        field: &'static str,
        /// The value required.
        expected: usize,
        /// The value found.
        got: usize,
    },
}

/// Per-step count, sum and sum of squares of the observations of one job.
///
/// Batches may arrive in any order and cut into any step slices: the statistics are sums,
/// so the result is the same up to f64 rounding (bit-identical whenever the partial sums
/// are exactly representable, e.g. for f32 inputs of moderate dynamic range).
///
/// Serializes (serde) to its raw sums, so a checkpoint restores it bit for bit (with
/// serde_json, whose `float_roundtrip` feature this crate enables); the deserializer
/// checks that the vector lengths agree with `horizon` and `dim`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "StepAccumulatorRepr")]
pub struct StepAccumulator {
    horizon: usize,
    dim: usize,
    counts: Vec<u64>,
    /// Row-major `horizon x dim`.
    sums: Vec<f64>,
    /// Row-major `horizon x dim`.
    sumsq: Vec<f64>,
}

/// Unvalidated wire form, so a corrupt checkpoint becomes an error instead of an
/// accumulator whose slices would be indexed out of bounds later.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StepAccumulatorRepr {
    horizon: usize,
    dim: usize,
    counts: Vec<u64>,
    sums: Vec<f64>,
    sumsq: Vec<f64>,
}

impl TryFrom<StepAccumulatorRepr> for StepAccumulator {
    type Error = AccumulateError;

    fn try_from(r: StepAccumulatorRepr) -> Result<Self, Self::Error> {
        // Saturating: an overflowing product cannot equal a real length, so it reports
        // as a mismatch.
        let cells = r.horizon.saturating_mul(r.dim);
        let expected = [
            ("counts", r.horizon, r.counts.len()),
            ("sums", cells, r.sums.len()),
            ("sumsq", cells, r.sumsq.len()),
        ];
        for (field, expected, got) in expected {
            if got != expected {
                return Err(AccumulateError::Mismatch {
                    field,
                    expected,
                    got,
                });
            }
        }
        Ok(Self {
            horizon: r.horizon,
            dim: r.dim,
            counts: r.counts,
            sums: r.sums,
            sumsq: r.sumsq,
        })
    }
}

/// Position of the first NaN/Inf, if any.
///
/// The branch-free fold over fixed-size chunks lets the compiler vectorise the common
/// all-finite case; only a chunk known to be bad is searched element by element.
fn first_non_finite(data: &[f32]) -> Option<usize> {
    const CHUNK: usize = 64;
    for (ci, chunk) in data.chunks(CHUNK).enumerate() {
        let bad = chunk.iter().fold(false, |acc, x| acc | !x.is_finite());
        if bad {
            return chunk
                .iter()
                .position(|x| !x.is_finite())
                .map(|i| ci * CHUNK + i);
        }
    }
    None
}

/// Lanes of one register-resident block of partial sums.
const LANES: usize = 8;

/// Adds the sums and sums of squares of the rows of `block` (`[worlds][dim]`) to `sum`
/// and `sq`.
///
/// Summing straight into `sum` would store and reload every element once per world
/// (the compiler cannot keep a runtime-length slice in registers); instead each block of
/// `LANES` components is summed over all worlds in fixed-size locals, which stay in
/// vector registers, and written back once.
fn accumulate_step(block: &[f32], dim: usize, sum: &mut [f64], sq: &mut [f64]) {
    let mut k0 = 0;
    while k0 < dim {
        let width = (dim - k0).min(LANES);
        let mut s = [0.0f64; LANES];
        let mut q = [0.0f64; LANES];
        if width == LANES {
            for row in block.chunks_exact(dim) {
                let x = &row[k0..k0 + LANES];
                for i in 0..LANES {
                    let v = f64::from(x[i]);
                    s[i] += v;
                    q[i] += v * v;
                }
            }
        } else {
            for row in block.chunks_exact(dim) {
                for (i, &x) in row[k0..k0 + width].iter().enumerate() {
                    let v = f64::from(x);
                    s[i] += v;
                    q[i] += v * v;
                }
            }
        }
        for i in 0..width {
            sum[k0 + i] += s[i];
            sq[k0 + i] += q[i];
        }
        k0 += width;
    }
}

impl StepAccumulator {
    /// An empty accumulator for a job of `horizon` steps with observations of `dim`
    /// components.
    pub fn new(horizon: usize, dim: usize) -> Self {
        let cells = horizon.saturating_mul(dim);
        Self {
            horizon,
            dim,
            counts: vec![0; horizon],
            sums: vec![0.0; cells],
            sumsq: vec![0.0; cells],
        }
    }

    /// Number of steps of the job.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Number of components of one observation.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Adds a batch laid out `[num_steps][num_worlds][dim]` for the steps
    /// `step_begin..step_begin + num_steps`.
    ///
    /// The shape is checked first (an error leaves the state untouched); then a batch with
    /// any non-finite value is dropped whole and reported as
    /// [`BatchOutcome::Rejected`]. Accepted values are summed in f64. Does not allocate.
    pub fn add_batch(
        &mut self,
        step_begin: usize,
        num_steps: usize,
        num_worlds: usize,
        data: &[f32],
    ) -> Result<BatchOutcome, AccumulateError> {
        let dim = self.dim;
        let overflow = AccumulateError::ShapeOverflow {
            num_steps,
            num_worlds,
            dim,
        };
        let per_step = num_worlds.checked_mul(dim).ok_or(overflow.clone())?;
        let expected = num_steps.checked_mul(per_step).ok_or(overflow)?;
        if data.len() != expected {
            return Err(AccumulateError::DataLength {
                got: data.len(),
                expected,
                num_steps,
                num_worlds,
                dim,
            });
        }
        let step_end = step_begin
            .checked_add(num_steps)
            .filter(|&end| end <= self.horizon)
            .ok_or(AccumulateError::StepRange {
                step_begin,
                num_steps,
                horizon: self.horizon,
            })?;
        let worlds = num_worlds as u64;
        // Checked before any write so that an overflow cannot leave a half-added batch.
        for step in step_begin..step_end {
            if self.counts[step].checked_add(worlds).is_none() {
                return Err(AccumulateError::CountOverflow { step });
            }
        }
        if let Some(first_index) = first_non_finite(data) {
            return Ok(BatchOutcome::Rejected {
                reason: RejectReason::NonFinite { first_index },
            });
        }

        if per_step > 0 {
            for (s, block) in data.chunks_exact(per_step).enumerate() {
                let t = step_begin + s;
                accumulate_step(
                    block,
                    dim,
                    &mut self.sums[t * dim..(t + 1) * dim],
                    &mut self.sumsq[t * dim..(t + 1) * dim],
                );
            }
        }
        for count in &mut self.counts[step_begin..step_end] {
            *count += worlds;
        }
        Ok(BatchOutcome::Accepted {
            samples: worlds.saturating_mul(num_steps as u64),
        })
    }

    /// Accepted observations per step (length `horizon`).
    pub fn counts(&self) -> &[u64] {
        &self.counts
    }

    /// Total accepted observations (the sum of [`counts`](Self::counts)).
    pub fn samples(&self) -> u64 {
        self.counts
            .iter()
            .fold(0u64, |acc, &c| acc.saturating_add(c))
    }

    fn check_step(&self, step: usize) -> Result<u64, AccumulateError> {
        if step >= self.horizon {
            return Err(AccumulateError::StepOutOfRange {
                step,
                horizon: self.horizon,
            });
        }
        match self.counts[step] {
            0 => Err(AccumulateError::EmptyStep { step }),
            n => Ok(n),
        }
    }

    /// Elementwise mean of the observations of step `t`.
    pub fn mean(&self, t: usize) -> Result<Vec<f64>, AccumulateError> {
        let n = self.check_step(t)? as f64;
        Ok(self.sums[t * self.dim..(t + 1) * self.dim]
            .iter()
            .map(|s| s / n)
            .collect())
    }

    /// Elementwise unbiased sample variance of the observations of step `t`; infinite
    /// where the step has a single observation, since then nothing bounds it.
    ///
    /// Computed from the raw sums as `(sumsq - sum^2/n) / (n - 1)`, clamped at 0: the
    /// cancellation loses relative precision of order `1e-16 * mean^2 / variance`, which
    /// is irrelevant for the confidence bounds this feeds.
    pub fn variance(&self, t: usize) -> Result<Vec<f64>, AccumulateError> {
        let n = self.check_step(t)?;
        let range = t * self.dim..(t + 1) * self.dim;
        if n == 1 {
            return Ok(vec![f64::INFINITY; self.dim]);
        }
        let n = n as f64;
        Ok(self.sums[range.clone()]
            .iter()
            .zip(&self.sumsq[range])
            .map(|(s, q)| ((q - s * s / n) / (n - 1.0)).max(0.0))
            .collect())
    }

    /// The empirical feature sums: a row-major `horizon x dim` matrix whose row `h - 1`
    /// is `psihat_h = sum_{t<h} mean_t`, for `h = 1..=horizon`.
    ///
    /// Fails with [`AccumulateError::EmptyStep`] if any step has no observation, since a
    /// partial sum with a missing term would be silently biased.
    pub fn feature_sums(&self) -> Result<Vec<f64>, AccumulateError> {
        self.prefix_sums(|t| self.mean(t))
    }

    /// Per `h` and component, an estimate of `Var(psihat_h)`: row `h - 1` is
    /// `sum_{t<h} s_t^2 / n_t` with `s_t^2` the sample variance of step `t` (see
    /// [`variance`](Self::variance)); layout as [`feature_sums`](Self::feature_sums).
    ///
    /// Approximation: the steps' means are treated as independent. That is exact when each
    /// step's observations come from different rollouts; when the same rollouts cover all
    /// steps, the covariances between steps of one rollout are ignored, so the estimate is
    /// too small for positively correlated steps (the usual case for smooth dynamics) and
    /// too large for negatively correlated ones. A step with one observation makes every
    /// later entry infinite.
    pub fn feature_sum_variance(&self) -> Result<Vec<f64>, AccumulateError> {
        self.prefix_sums(|t| {
            let n = self.counts.get(t).copied().unwrap_or(0) as f64;
            self.variance(t)
                .map(|v| v.into_iter().map(|x| x / n).collect())
        })
    }

    /// Per step and component, the variance of the step's mean, `s_t^2 / n_t`: a
    /// row-major `horizon x dim` matrix, row `t` for step `t` (not cumulative; what
    /// [`crate::fit::Equations::push_job_with_noise`] takes). Infinite where a step has a
    /// single observation.
    pub fn mean_variance(&self) -> Result<Vec<f64>, AccumulateError> {
        let mut out = Vec::with_capacity(self.horizon * self.dim);
        for t in 0..self.horizon {
            let n = self.check_step(t)? as f64;
            out.extend(self.variance(t)?.into_iter().map(|x| x / n));
        }
        Ok(out)
    }

    fn prefix_sums(
        &self,
        term: impl Fn(usize) -> Result<Vec<f64>, AccumulateError>,
    ) -> Result<Vec<f64>, AccumulateError> {
        let dim = self.dim;
        let mut out = vec![0.0; self.horizon * dim];
        let mut acc = vec![0.0; dim];
        for t in 0..self.horizon {
            for (a, x) in acc.iter_mut().zip(term(t)?) {
                *a += x;
            }
            out[t * dim..(t + 1) * dim].copy_from_slice(&acc);
        }
        Ok(out)
    }

    /// Adds the statistics of `other` (same job, e.g. another worker or a restored
    /// checkpoint) into `self`. On error `self` is unchanged.
    pub fn merge(&mut self, other: &StepAccumulator) -> Result<(), AccumulateError> {
        if other.horizon != self.horizon {
            return Err(AccumulateError::Mismatch {
                field: "horizon",
                expected: self.horizon,
                got: other.horizon,
            });
        }
        if other.dim != self.dim {
            return Err(AccumulateError::Mismatch {
                field: "dim",
                expected: self.dim,
                got: other.dim,
            });
        }
        for (step, (a, b)) in self.counts.iter().zip(&other.counts).enumerate() {
            if a.checked_add(*b).is_none() {
                return Err(AccumulateError::CountOverflow { step });
            }
        }
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        for (a, b) in self.sums.iter_mut().zip(&other.sums) {
            *a += b;
        }
        for (a, b) in self.sumsq.iter_mut().zip(&other.sumsq) {
            *a += b;
        }
        Ok(())
    }
}
