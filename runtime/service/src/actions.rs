//! Open-loop action sequences for calibration jobs.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// How the action sequences of a calibration are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionPlan {
    /// Seeded uniform-random actions within the action bounds.
    Random,
    /// One rollout of the source policy in the source task (source-anchored, the paper's
    /// choice for LUMOS-LIN); needs a shipped source policy.
    Source,
    /// Searched on the source task for a well-conditioned LUMOS-LIN design
    /// ([`crate::design`]); LUMOS-LIN only.
    Design,
}

impl ActionPlan {
    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            ActionPlan::Random => "random",
            ActionPlan::Source => "source",
            ActionPlan::Design => "design",
        }
    }
}

/// `count` sequences of `horizon` uniform-random actions in `[low, high]`, row-major
/// `horizon × act_dim` f32 each. Sequence `j` depends only on `(seed, j)`, so adding
/// sequences never changes the earlier ones.
pub fn random_sequences(seed: u64, count: usize, horizon: usize, low: &[f32], high: &[f32]) -> Vec<Vec<f32>> {
    (0..count)
        .map(|j| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_AC71_0000_0000 ^ (j as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let mut seq = Vec::with_capacity(horizon * low.len());
            for _ in 0..horizon {
                for (l, h) in low.iter().zip(high) {
                    seq.push(rng.random_range(*l..=*h));
                }
            }
            seq
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn within_bounds_and_reproducible() {
        let a = random_sequences(7, 3, 20, &[-1.0, 0.0], &[1.0, 0.5]);
        let b = random_sequences(7, 2, 20, &[-1.0, 0.0], &[1.0, 0.5]);
        assert_eq!(a[..2], b[..]);
        assert_ne!(a[0], a[1]);
        for s in &a {
            for r in s.chunks(2) {
                assert!((-1.0..=1.0).contains(&r[0]) && (0.0..=0.5).contains(&r[1]));
            }
        }
    }
}
