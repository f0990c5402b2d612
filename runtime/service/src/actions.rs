//! Open-loop action sequences for calibration jobs.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// How the action sequences of a calibration are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionPlan {
    /// Seeded uniform-random actions within the action bounds.
    Random,
    /// Seeded random corners of the action box: each component at its low or its high
    /// bound with probability 1/2 (bang-bang). Drives the system harder than uniform
    /// actions, so the calibration sees the large velocities a trained policy reaches
    /// (HalfCheetah: bang-bang sequences of 17 steps cover the policy's joint speeds,
    /// uniform ones reach only their median; docs/MLP.md).
    Extreme,
    /// Even-numbered sequences as `Random`, odd-numbered ones as `Extreme`: both the
    /// gentle and the hard part of the state space.
    Mixed,
    /// One rollout of the source policy in the source task (source-anchored, the paper's
    /// choice for LUMOS-LIN); needs a shipped source policy.
    Source,
    /// Searched on the source task for a well-conditioned LUMOS-LIN design
    /// ([`crate::design`]); LUMOS-LIN only.
    Design,
    /// Read from an action-plan file (`--actions-from PATH`, [`crate::actions_file`]), e.g.
    /// a design saved by an earlier run with `--save-actions`.
    File,
}

impl ActionPlan {
    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            ActionPlan::Random => "random",
            ActionPlan::Extreme => "extreme",
            ActionPlan::Mixed => "mixed",
            ActionPlan::Source => "source",
            ActionPlan::Design => "design",
            ActionPlan::File => "file",
        }
    }

    /// Every plan, in the order the command line lists them.
    pub const ALL: [ActionPlan; 6] = [ActionPlan::Random, ActionPlan::Extreme, ActionPlan::Mixed, ActionPlan::Source, ActionPlan::Design, ActionPlan::File];

    /// The plan of a command-line or config name.
    pub fn parse(name: &str) -> Option<ActionPlan> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }

    /// Whether the sequences are drawn from the seed alone (no simulator involved), so a
    /// resumed run can regenerate and check them.
    pub fn is_seeded(self) -> bool {
        matches!(self, ActionPlan::Random | ActionPlan::Extreme | ActionPlan::Mixed)
    }
}

/// The sequences of a seeded plan ([`ActionPlan::is_seeded`]); `None` for the others.
/// Sequence `j` depends only on `(seed, j)` and the plan.
pub fn seeded_sequences(plan: ActionPlan, seed: u64, count: usize, horizon: usize, low: &[f32], high: &[f32]) -> Option<Vec<Vec<f32>>> {
    let extreme = |j: usize| match plan {
        ActionPlan::Random => false,
        ActionPlan::Extreme => true,
        _ => j % 2 == 1,
    };
    plan.is_seeded().then(|| {
        (0..count)
            .map(|j| {
                let mut rng = sequence_rng(seed, j);
                let corners = extreme(j);
                let mut seq = Vec::with_capacity(horizon * low.len());
                for _ in 0..horizon {
                    for (l, h) in low.iter().zip(high) {
                        seq.push(if corners {
                            if rng.random_bool(0.5) { *h } else { *l }
                        } else {
                            rng.random_range(*l..=*h)
                        });
                    }
                }
                seq
            })
            .collect()
    })
}

fn sequence_rng(seed: u64, j: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_AC71_0000_0000 ^ (j as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// `count` sequences of `horizon` uniform-random actions in `[low, high]`, row-major
/// `horizon × act_dim` f32 each. Sequence `j` depends only on `(seed, j)`, so adding
/// sequences never changes the earlier ones.
pub fn random_sequences(seed: u64, count: usize, horizon: usize, low: &[f32], high: &[f32]) -> Vec<Vec<f32>> {
    seeded_sequences(ActionPlan::Random, seed, count, horizon, low, high).expect("random is a seeded plan")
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

    #[test]
    fn extreme_sits_on_the_corners_and_mixed_alternates() {
        let (lo, hi) = ([-1.0f32, 0.0], [1.0f32, 0.5]);
        let ext = seeded_sequences(ActionPlan::Extreme, 7, 4, 50, &lo, &hi).unwrap();
        let on_corner = |s: &Vec<f32>| s.chunks(2).all(|r| (r[0] == lo[0] || r[0] == hi[0]) && (r[1] == lo[1] || r[1] == hi[1]));
        assert!(ext.iter().all(on_corner));
        // both bounds of both components occur (not a constant sequence)
        for c in 0..2 {
            let v: Vec<f32> = ext[0].chunks(2).map(|r| r[c]).collect();
            assert!(v.contains(&lo[c]) && v.contains(&hi[c]), "component {c}: {v:?}");
        }
        let mixed = seeded_sequences(ActionPlan::Mixed, 7, 4, 50, &lo, &hi).unwrap();
        let random = random_sequences(7, 4, 50, &lo, &hi);
        assert_eq!(mixed[0], random[0]);
        assert_eq!(mixed[2], random[2]);
        assert!(on_corner(&mixed[1]) && on_corner(&mixed[3]) && !on_corner(&mixed[0]));
        assert_eq!(ext, seeded_sequences(ActionPlan::Extreme, 7, 4, 50, &lo, &hi).unwrap());
        assert_ne!(ext, seeded_sequences(ActionPlan::Extreme, 8, 4, 50, &lo, &hi).unwrap());
        assert!(seeded_sequences(ActionPlan::Source, 7, 4, 50, &lo, &hi).is_none());
    }

    #[test]
    fn names_round_trip() {
        for p in ActionPlan::ALL {
            assert_eq!(ActionPlan::parse(p.name()), Some(p));
        }
        assert_eq!(ActionPlan::parse("bang"), None);
    }
}
