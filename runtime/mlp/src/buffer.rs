//! The bounded store of per-rollout target observations.
//!
//! # Why per rollout, and why bounded
//!
//! LUMOS's loss needs `mean_i U_theta(phi_T(s^{j,i}_t))` for the current `theta`; since
//! `U_theta` is non-linear this cannot be computed from sums of observations, so every
//! kept target rollout is stored whole (`horizon x d_t` f32). At the paper's PixelCartPole
//! budget (500 sequences x 500 rollouts x 5 steps x 2400 pixels) that is 12 GB, so the
//! store has a byte cap.
//!
//! # The estimator under a cap
//!
//! Each sequence `j` keeps at most `k = min(n, cap / (S * H * d_T * 4))` of its `n`
//! target rollouts, chosen by **bottom-k sampling**: rollout `i` of job `j` gets a fixed
//! pseudo-random priority `hash(seed, j, i)`, and the `k` smallest priorities are kept.
//! The kept set is therefore a uniformly random `k`-subset of the rollouts, independent of
//! the order in which chunks arrive (so a run, a re-run and a resumed run keep the same
//! rollouts). Rollouts are i.i.d. given the action sequence, so
//! `m_k = (1/k) sum_{kept} U(x_t)` is an unbiased estimate of `E[U(x_t)]`, with `n/k`
//! times the variance of the full mean. The squared loss is not linear in `m`:
//! `E ||psi^S_h - sum_{t<h} m_t||^2 = ||psi^S_h - E[...]||^2 + tr Cov(sum_{t<h} m_t)`, and
//! the covariance term, `tr Cov(sum_{t<h} U(x_t)) / k`, depends on `theta`: it pulls
//! `U_theta` towards maps whose outputs vary less across rollouts (a shrinkage bias). The
//! paper's estimator has the same term with `n` for `k`; the cap multiplies it by `n/k`.
//! Dropped rollouts are counted ([`ReplayBuffer::dropped_rollouts`]), never silently lost.
//!
//! # Layout
//!
//! One tensor `obs [S * k, H, d_T]` on the training device (slot `j * k + s` holds a
//! rollout of job `j`) and a mask `[S, k]` of filled slots; the loss weighs slot `s` of
//! job `j` by `mask / kept_j`. The host keeps only the bookkeeping (priorities, rollout
//! indices, committed ranges).

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::MlpError;

/// Bookkeeping of one filled slot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Slot {
    /// Bottom-k priority (smaller is kept).
    pub priority: u64,
    /// Rollout index within the job.
    pub rollout: u64,
}

/// Host-side state of a [`ReplayBuffer`] (what a checkpoint stores besides the tensors).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BufferMeta {
    /// Slots per sequence.
    pub quota: usize,
    /// Whether every planned rollout fits (`quota >= rollouts`): rollout `i` then lives in
    /// slot `i`, so the layout does not depend on arrival order either.
    pub direct: bool,
    /// The slots of each sequence (`quota` entries, `None` = empty).
    pub slots: Vec<Vec<Option<Slot>>>,
    /// Committed rollout ranges `[begin, end)` per sequence.
    pub committed: Vec<Vec<(u64, u64)>>,
    /// Rollouts committed but not kept (or evicted) because of the cap.
    pub dropped: u64,
    /// Seed of the priorities.
    pub seed: u64,
}

/// What [`ReplayBuffer::insert_chunk`] did with a chunk's rollouts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct InsertOutcome {
    /// Rollouts of the chunk now in the buffer.
    pub kept: u64,
    /// Rollouts not kept, or kept ones they evicted (the cap).
    pub dropped: u64,
}

/// splitmix64, the finaliser the priorities are hashed with.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn priority(seed: u64, job: usize, rollout: u64) -> u64 {
    mix(mix(mix(seed) ^ job as u64) ^ rollout)
}

/// Records `[begin, end)` in a job's committed ranges; fails if it overlaps one.
pub(crate) fn claim(ranges: &mut Vec<(u64, u64)>, begin: u64, end: u64) -> bool {
    if ranges.iter().any(|&(b, e)| begin < e && b < end) {
        return false;
    }
    let at = ranges.partition_point(|&(b, _)| b < begin);
    ranges.insert(at, (begin, end));
    true
}

/// The per-rollout target-observation store (see the module docs).
pub struct ReplayBuffer {
    sequences: usize,
    horizon: usize,
    d_t: usize,
    meta: BufferMeta,
    /// `[S * k, H, d_T]` f32.
    obs: Tensor,
    /// `[S, k]` f32, 1 where a slot is filled.
    mask: Tensor,
}

impl ReplayBuffer {
    /// Rollouts per sequence that `cap_bytes` holds for this plan (at most `rollouts`).
    pub fn quota(cap_bytes: u64, sequences: usize, horizon: usize, d_t: usize, rollouts: u64) -> Result<usize, MlpError> {
        let per = (sequences as u64).saturating_mul(horizon as u64).saturating_mul(d_t as u64).saturating_mul(4);
        let k = cap_bytes / per.max(1);
        if k == 0 {
            return Err(MlpError::BufferTooSmall {
                cap_bytes,
                need_bytes: per,
                need_mb: per.div_ceil(1 << 20),
                sequences,
                horizon,
                d_t,
            });
        }
        Ok(k.min(rollouts) as usize)
    }

    /// An empty buffer on `device`.
    pub fn new(cap_bytes: u64, sequences: usize, horizon: usize, d_t: usize, rollouts: u64, seed: u64, device: Device) -> Result<Self, MlpError> {
        let quota = Self::quota(cap_bytes, sequences, horizon, d_t, rollouts)?;
        let meta = BufferMeta {
            quota,
            direct: quota as u64 >= rollouts,
            slots: vec![vec![None; quota]; sequences],
            committed: vec![Vec::new(); sequences],
            dropped: 0,
            seed,
        };
        let obs = Tensor::f_zeros([(sequences * quota) as i64, horizon as i64, d_t as i64], (Kind::Float, device))?;
        let mask = Tensor::f_zeros([sequences as i64, quota as i64], (Kind::Float, device))?;
        Ok(Self { sequences, horizon, d_t, meta, obs, mask })
    }

    /// Rebuilds a buffer from checkpointed parts (shapes already checked by the caller).
    pub(crate) fn from_parts(sequences: usize, horizon: usize, d_t: usize, meta: BufferMeta, obs: Tensor, mask: Tensor) -> Self {
        Self { sequences, horizon, d_t, meta, obs, mask }
    }

    /// Slots per sequence (`k`).
    pub fn quota_per_sequence(&self) -> usize {
        self.meta.quota
    }

    /// Bytes of the observation tensor (the part the cap bounds).
    pub fn bytes(&self) -> u64 {
        (self.sequences * self.meta.quota * self.horizon * self.d_t * 4) as u64
    }

    /// Kept rollouts of job `j`.
    pub fn kept(&self, job: usize) -> usize {
        self.meta.slots[job].iter().flatten().count()
    }

    /// Rollout indices kept for `job`, ascending.
    pub fn kept_rollouts(&self, job: usize) -> Vec<u64> {
        let mut v: Vec<u64> = self.meta.slots[job].iter().flatten().map(|s| s.rollout).collect();
        v.sort_unstable();
        v
    }

    /// Kept rollouts over all jobs.
    pub fn kept_total(&self) -> u64 {
        self.meta.slots.iter().map(|s| s.iter().flatten().count() as u64).sum()
    }

    /// Rollouts committed over all jobs (kept or dropped).
    pub fn committed_total(&self) -> u64 {
        self.meta.committed.iter().flatten().map(|(b, e)| e - b).sum()
    }

    /// Rollouts committed but not kept because of the cap.
    pub fn dropped_rollouts(&self) -> u64 {
        self.meta.dropped
    }

    /// Committed target rollout ranges of `job`.
    pub fn committed(&self, job: usize) -> &[(u64, u64)] {
        &self.meta.committed[job]
    }

    /// An independent copy (tensors copied, not shared).
    pub(crate) fn deep_copy(&self) -> Self {
        Self { sequences: self.sequences, horizon: self.horizon, d_t: self.d_t, meta: self.meta.clone(), obs: self.obs.copy(), mask: self.mask.copy() }
    }

    pub(crate) fn meta(&self) -> &BufferMeta {
        &self.meta
    }

    pub(crate) fn obs(&self) -> &Tensor {
        &self.obs
    }

    pub(crate) fn mask(&self) -> &Tensor {
        &self.mask
    }

    /// Adds the rollouts `rollout_begin..rollout_begin + worlds` of `job`, observations
    /// laid out step-major `[horizon][worlds][d_t]` (the wire layout of a whole chunk).
    pub fn insert_chunk(&mut self, job: usize, rollout_begin: u64, worlds: usize, obs: &[f32]) -> Result<InsertOutcome, MlpError> {
        if job >= self.sequences {
            return Err(MlpError::JobOutOfRange { job, sequences: self.sequences });
        }
        let expected = self.horizon * worlds * self.d_t;
        if obs.len() != expected {
            return Err(MlpError::Shape {
                what: format!("target chunk of job {job} ({worlds} rollouts x horizon {} x d_T {})", self.horizon, self.d_t),
                expected,
                got: obs.len(),
            });
        }
        let end = rollout_begin + worlds as u64;
        if let Some(index) = obs.iter().position(|x| !x.is_finite()) {
            return Err(MlpError::NonFinite { role: "target", job, begin: rollout_begin, end, index });
        }
        if !claim(&mut self.meta.committed[job], rollout_begin, end) {
            return Err(MlpError::Duplicate { role: "target", job, begin: rollout_begin, end });
        }
        let k = self.meta.quota;
        let mut picks: Vec<(i64, i64)> = Vec::new(); // (world in chunk, global slot)
        let mut outcome = InsertOutcome::default();
        for w in 0..worlds {
            let rollout = rollout_begin + w as u64;
            let p = priority(self.meta.seed, job, rollout);
            let slots = &mut self.meta.slots[job];
            let new = Some(Slot { priority: p, rollout });
            let slot = if self.meta.direct && (rollout as usize) < k && slots[rollout as usize].is_none() {
                slots[rollout as usize] = new;
                Some(rollout as usize)
            } else if let Some(free) = slots.iter().position(Option::is_none).filter(|_| !self.meta.direct) {
                slots[free] = new;
                Some(free)
            } else {
                // Bottom-k: the kept rollouts are the k smallest priorities seen.
                let (worst, max_p) = slots.iter().enumerate().filter_map(|(i, s)| s.map(|s| (i, s.priority))).max_by_key(|(_, p)| *p).unwrap_or((0, u64::MAX));
                if p < max_p {
                    slots[worst] = new;
                    outcome.dropped += 1; // the evicted one
                    Some(worst)
                } else {
                    outcome.dropped += 1;
                    None
                }
            };
            if let Some(s) = slot {
                // A slot refilled within this chunk keeps only the later write.
                picks.retain(|&(_, g)| g != (job * k + s) as i64);
                picks.push((w as i64, (job * k + s) as i64));
            }
        }
        self.meta.dropped += outcome.dropped;
        outcome.kept = picks.len() as u64;
        if !picks.is_empty() {
            let device = self.obs.device();
            let chunk = Tensor::from_slice(obs).view([self.horizon as i64, worlds as i64, self.d_t as i64]);
            let ws = Tensor::from_slice(&picks.iter().map(|p| p.0).collect::<Vec<_>>());
            let gs = Tensor::from_slice(&picks.iter().map(|p| p.1).collect::<Vec<_>>()).to_device(device);
            let src = chunk.f_index_select(1, &ws)?.permute([1, 0, 2]).contiguous().to_device(device);
            let _ = self.obs.f_index_copy_(0, &gs, &src)?;
            let _ = self.mask.view([-1]).f_index_fill_(0, &gs, 1.0)?;
        }
        Ok(outcome)
    }
}
