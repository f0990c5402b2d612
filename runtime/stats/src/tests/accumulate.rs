use super::util::Rng;
use crate::accumulate::{AccumulateError, BatchOutcome, RejectReason, StepAccumulator};

/// Observations of `worlds` rollouts laid out `[horizon][worlds][dim]`; multiples of 1/16
/// in [-4, 4], so that every f64 sum below is exact and order cannot change a bit.
fn dyadic_rollouts(rng: &mut Rng, horizon: usize, worlds: usize, dim: usize) -> Vec<f32> {
    (0..horizon * worlds * dim)
        .map(|_| (rng.below(129) as f32 - 64.0) / 16.0)
        .collect()
}

/// Steps `begin..end` of a `[horizon][worlds][dim]` block, contiguous.
fn steps(data: &[f32], worlds: usize, dim: usize, begin: usize, end: usize) -> &[f32] {
    &data[begin * worlds * dim..end * worlds * dim]
}

fn accepted(outcome: Result<BatchOutcome, AccumulateError>) -> u64 {
    match outcome {
        Ok(BatchOutcome::Accepted { samples }) => samples,
        other => panic!("expected an accepted batch, got {other:?}"),
    }
}

#[test]
fn feature_sums_of_a_hand_made_example() {
    // horizon 3, dim 2, two worlds:
    //   step 0: (1, 2), (3, 4)   -> mean (2, 3)
    //   step 1: (0, 0), (2, -2)  -> mean (1, -1)
    //   step 2: (5, 1), (5, 1)   -> mean (5, 1)
    let mut acc = StepAccumulator::new(3, 2);
    let data = [1.0, 2.0, 3.0, 4.0, 0.0, 0.0, 2.0, -2.0, 5.0, 1.0, 5.0, 1.0];
    assert_eq!(accepted(acc.add_batch(0, 3, 2, &data)), 6);
    assert_eq!(acc.counts(), &[2, 2, 2]);
    assert_eq!(acc.samples(), 6);
    assert_eq!(acc.mean(1).unwrap(), vec![1.0, -1.0]);
    assert_eq!(
        acc.feature_sums().unwrap(),
        vec![2.0, 3.0, 3.0, 2.0, 8.0, 3.0]
    );

    // Sample variances (n - 1 = 1): step 0 (2, 2), step 1 (2, 2), step 2 (0, 0); each
    // divided by n = 2 and summed over t < h.
    assert_eq!(acc.variance(0).unwrap(), vec![2.0, 2.0]);
    assert_eq!(
        acc.feature_sum_variance().unwrap(),
        vec![1.0, 1.0, 2.0, 2.0, 2.0, 2.0]
    );
}

#[test]
fn matches_naive_sums_for_every_lane_width() {
    let mut rng = Rng::new(16);
    for dim in [1, 7, 8, 9, 16, 17, 25] {
        let (horizon, worlds) = (3, 11);
        let data = dyadic_rollouts(&mut rng, horizon, worlds, dim);
        let mut acc = StepAccumulator::new(horizon, dim);
        accepted(acc.add_batch(0, horizon, worlds, &data));
        for t in 0..horizon {
            let mut sum = vec![0.0f64; dim];
            let mut sumsq = vec![0.0f64; dim];
            for w in 0..worlds {
                for k in 0..dim {
                    let x = f64::from(data[(t * worlds + w) * dim + k]);
                    sum[k] += x;
                    sumsq[k] += x * x;
                }
            }
            let n = worlds as f64;
            let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
            let var: Vec<f64> = (0..dim)
                .map(|k| ((sumsq[k] - sum[k] * sum[k] / n) / (n - 1.0)).max(0.0))
                .collect();
            assert_eq!(acc.mean(t).unwrap(), mean, "dim {dim} step {t}");
            assert_eq!(acc.variance(t).unwrap(), var, "dim {dim} step {t}");
        }
    }
}

#[test]
fn single_observation_gives_infinite_variance() {
    let mut acc = StepAccumulator::new(2, 1);
    accepted(acc.add_batch(0, 2, 1, &[1.0, 2.0]));
    assert_eq!(acc.variance(0).unwrap(), vec![f64::INFINITY]);
    assert!(acc
        .feature_sum_variance()
        .unwrap()
        .iter()
        .all(|v| v.is_infinite()));
}

#[test]
fn order_and_step_slicing_do_not_change_the_result() {
    let (horizon, worlds, dim) = (7, 5, 3);
    let mut rng = Rng::new(11);
    let groups: Vec<Vec<f32>> = (0..4)
        .map(|_| dyadic_rollouts(&mut rng, horizon, worlds, dim))
        .collect();

    let mut whole = StepAccumulator::new(horizon, dim);
    for g in &groups {
        accepted(whole.add_batch(0, horizon, worlds, g));
    }

    // Reversed groups, each cut into step slices offered last-slice first.
    let cuts = [(4, 7), (3, 4), (0, 3)];
    let mut sliced = StepAccumulator::new(horizon, dim);
    for g in groups.iter().rev() {
        for &(b, e) in &cuts {
            accepted(sliced.add_batch(b, e - b, worlds, steps(g, worlds, dim, b, e)));
        }
    }
    assert_eq!(sliced, whole);
    assert_eq!(
        sliced.feature_sums().unwrap(),
        whole.feature_sums().unwrap()
    );

    // One step at a time, steps interleaved across groups.
    let mut stepwise = StepAccumulator::new(horizon, dim);
    for t in (0..horizon).rev() {
        for g in &groups {
            accepted(stepwise.add_batch(t, 1, worlds, steps(g, worlds, dim, t, t + 1)));
        }
    }
    assert_eq!(stepwise, whole);

    // Two partial accumulators merged.
    let mut left = StepAccumulator::new(horizon, dim);
    let mut right = StepAccumulator::new(horizon, dim);
    for (i, g) in groups.iter().enumerate() {
        let target = if i % 2 == 0 { &mut left } else { &mut right };
        accepted(target.add_batch(0, horizon, worlds, g));
    }
    left.merge(&right).unwrap();
    assert_eq!(left, whole);
    assert_eq!(whole.samples(), (4 * worlds * horizon) as u64);
}

#[test]
fn arbitrary_values_agree_across_orders_to_rounding() {
    let (horizon, worlds, dim) = (5, 8, 4);
    let mut rng = Rng::new(12);
    let groups: Vec<Vec<f32>> = (0..3)
        .map(|_| {
            (0..horizon * worlds * dim)
                .map(|_| (rng.normal() * 3.0) as f32)
                .collect()
        })
        .collect();
    let mut forward = StepAccumulator::new(horizon, dim);
    let mut backward = StepAccumulator::new(horizon, dim);
    for g in &groups {
        accepted(forward.add_batch(0, horizon, worlds, g));
    }
    for g in groups.iter().rev() {
        accepted(backward.add_batch(2, 3, worlds, steps(g, worlds, dim, 2, 5)));
        accepted(backward.add_batch(0, 2, worlds, steps(g, worlds, dim, 0, 2)));
    }
    let (f, b) = (
        forward.feature_sums().unwrap(),
        backward.feature_sums().unwrap(),
    );
    assert!(super::util::max_abs_diff(&f, &b) < 1e-12);
}

#[test]
fn non_finite_batch_is_rejected_whole() {
    let (horizon, worlds, dim) = (4, 3, 2);
    let mut rng = Rng::new(13);
    let mut acc = StepAccumulator::new(horizon, dim);
    accepted(acc.add_batch(
        0,
        horizon,
        worlds,
        &dyadic_rollouts(&mut rng, horizon, worlds, dim),
    ));
    let before = acc.clone();

    for (bad, index) in [(f32::NAN, 7), (f32::INFINITY, 0), (f32::NEG_INFINITY, 11)] {
        let mut data = dyadic_rollouts(&mut rng, 2, worlds, dim);
        data[index] = bad;
        // A second bad value later must not change which one is reported.
        let later = (index + 1).max(11).min(data.len() - 1);
        data[later] = f32::NAN;
        let outcome = acc.add_batch(1, 2, worlds, &data).unwrap();
        assert_eq!(
            outcome,
            BatchOutcome::Rejected {
                reason: RejectReason::NonFinite { first_index: index }
            }
        );
        assert_eq!(acc, before);
    }

    // Past the vectorised chunk boundary too.
    let mut long = vec![0.5f32; 4 * 40 * dim];
    long[200] = f32::NAN;
    let outcome = acc.add_batch(0, 4, 40, &long).unwrap();
    assert_eq!(
        outcome,
        BatchOutcome::Rejected {
            reason: RejectReason::NonFinite { first_index: 200 }
        }
    );
    assert_eq!(acc, before);
}

#[test]
fn shape_errors_leave_state_unchanged() {
    let mut acc = StepAccumulator::new(5, 3);
    accepted(acc.add_batch(0, 5, 1, &[1.0; 15]));
    let before = acc.clone();

    let err = acc.add_batch(0, 2, 2, &[0.0; 11]).unwrap_err();
    assert_eq!(
        err,
        AccumulateError::DataLength {
            got: 11,
            expected: 12,
            num_steps: 2,
            num_worlds: 2,
            dim: 3
        }
    );
    assert_eq!(
        err.to_string(),
        "batch data has 11 values, expected num_steps (2) x num_worlds (2) x dim (3) = 12"
    );

    let err = acc.add_batch(4, 2, 1, &[0.0; 6]).unwrap_err();
    assert_eq!(
        err,
        AccumulateError::StepRange {
            step_begin: 4,
            num_steps: 2,
            horizon: 5
        }
    );
    assert_eq!(
        err.to_string(),
        "batch covers steps 4..4+2, beyond horizon 5"
    );

    assert!(matches!(
        acc.add_batch(usize::MAX, 1, 0, &[]),
        Err(AccumulateError::StepRange { .. })
    ));
    assert!(matches!(
        acc.add_batch(0, usize::MAX, 2, &[]),
        Err(AccumulateError::ShapeOverflow { .. })
    ));
    // Shape is checked before values: a wrongly sized NaN batch is an error, not a rejection.
    assert!(matches!(
        acc.add_batch(0, 1, 1, &[f32::NAN; 2]),
        Err(AccumulateError::DataLength { .. })
    ));
    assert_eq!(acc, before);

    assert_eq!(
        acc.mean(5).unwrap_err(),
        AccumulateError::StepOutOfRange {
            step: 5,
            horizon: 5
        }
    );

    // An empty batch is legal and changes nothing.
    assert_eq!(accepted(acc.add_batch(5, 0, 3, &[])), 0);
    assert_eq!(acc, before);
}

#[test]
fn feature_sums_need_every_step() {
    let mut acc = StepAccumulator::new(4, 2);
    accepted(acc.add_batch(0, 2, 1, &[1.0; 4]));
    let err = acc.feature_sums().unwrap_err();
    assert_eq!(err, AccumulateError::EmptyStep { step: 2 });
    assert_eq!(err.to_string(), "step 2 has no accepted observations");
    assert_eq!(
        acc.feature_sum_variance().unwrap_err(),
        AccumulateError::EmptyStep { step: 2 }
    );
}

#[test]
fn merge_rejects_other_shapes_and_count_overflow() {
    let mut a = StepAccumulator::new(3, 2);
    accepted(a.add_batch(0, 3, 1, &[1.0; 6]));
    let before = a.clone();
    let err = a.merge(&StepAccumulator::new(4, 2)).unwrap_err();
    assert_eq!(
        err.to_string(),
        "accumulator field `horizon` is 4, expected 3"
    );
    assert!(matches!(
        a.merge(&StepAccumulator::new(3, 1)),
        Err(AccumulateError::Mismatch { field: "dim", .. })
    ));

    let mut huge: StepAccumulator =
        serde_json::from_str(&serde_json::to_string(&a).unwrap().replace(
            "\"counts\":[1,1,1]",
            &format!("\"counts\":[1,{},1]", u64::MAX),
        ))
        .unwrap();
    assert_eq!(
        a.merge(&huge).unwrap_err(),
        AccumulateError::CountOverflow { step: 1 }
    );
    assert_eq!(a, before);
    assert_eq!(
        huge.add_batch(1, 1, 1, &[0.0, 0.0]).unwrap_err(),
        AccumulateError::CountOverflow { step: 1 }
    );
}

#[test]
fn serde_round_trip_is_exact() {
    let (horizon, worlds, dim) = (6, 7, 5);
    let mut rng = Rng::new(14);
    let mut acc = StepAccumulator::new(horizon, dim);
    for _ in 0..3 {
        let data: Vec<f32> = (0..horizon * worlds * dim)
            .map(|_| (rng.normal() * 1e3) as f32 / 7.0)
            .collect();
        accepted(acc.add_batch(0, horizon, worlds, &data));
    }
    let json = serde_json::to_string(&acc).unwrap();
    let back: StepAccumulator = serde_json::from_str(&json).unwrap();
    assert_eq!(back, acc);
    let bits = |a: &StepAccumulator| {
        a.feature_sums()
            .unwrap()
            .iter()
            .map(|x| x.to_bits())
            .collect::<Vec<_>>()
    };
    assert_eq!(bits(&back), bits(&acc));
    // Restored state keeps accumulating like the original.
    let (mut x, mut y) = (acc.clone(), back);
    let more: Vec<f32> = (0..worlds * dim).map(|i| i as f32 * 0.1).collect();
    accepted(x.add_batch(3, 1, worlds, &more));
    accepted(y.add_batch(3, 1, worlds, &more));
    assert_eq!(x, y);
}

#[test]
fn corrupt_checkpoint_is_an_error() {
    let json = r#"{"horizon":2,"dim":2,"counts":[1,1],"sums":[0,0,0],"sumsq":[0,0,0,0]}"#;
    let err = serde_json::from_str::<StepAccumulator>(json)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("accumulator field `sums` is 3, expected 4"),
        "{err}"
    );
    let json = r#"{"horizon":1,"dim":1,"counts":[1],"sums":[0],"sumsq":[0],"extra":1}"#;
    assert!(serde_json::from_str::<StepAccumulator>(json).is_err());
}

#[test]
fn zero_dimension_is_harmless() {
    let mut acc = StepAccumulator::new(2, 0);
    assert_eq!(accepted(acc.add_batch(0, 2, 3, &[])), 6);
    assert_eq!(acc.counts(), &[3, 3]);
    assert_eq!(acc.feature_sums().unwrap(), Vec::<f64>::new());
}

/// `CARGO_PROFILE_DEV_OPT_LEVEL=3 cargo test -p lumos-stats -- --ignored --nocapture bench_add_batch`
/// (optimises this crate without rebuilding the dependencies; `--release` works too).
/// On the shared 2-core dev box (x86-64 baseline, SSE2): about 50 us per 17 x 256 x 17
/// batch, 5-6 GB/s of f32 input.
#[test]
#[ignore = "micro benchmark; run in release mode"]
fn bench_add_batch() {
    let (horizon, worlds, dim) = (17, 256, 17);
    let mut rng = Rng::new(15);
    let data: Vec<f32> = (0..horizon * worlds * dim)
        .map(|_| rng.normal() as f32)
        .collect();
    let mut acc = StepAccumulator::new(horizon, dim);
    let reps = 2000;
    let start = std::time::Instant::now();
    for _ in 0..reps {
        accepted(acc.add_batch(0, horizon, worlds, std::hint::black_box(&data)));
    }
    let secs = start.elapsed().as_secs_f64();
    let bytes = (reps * data.len() * 4) as f64;
    println!(
        "add_batch {horizon}x{worlds}x{dim}: {:.1} us/batch, {:.2} GB/s",
        secs / reps as f64 * 1e6,
        bytes / secs / 1e9
    );
}
