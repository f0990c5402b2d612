//! Informative latency of [`Policy::act`] (one observation, one libtorch thread) and of a
//! 256-observation [`Policy::act_batch`], on `models/swimmer/` (and `models/halfcheetah/`
//! when present). Ignored by default; run with
//! `cargo test --release -p lumos-policy --test latency -- --ignored --nocapture`.

use std::path::Path;
use std::time::Instant;

use lumos_policy::Policy;

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn bench(task: &str) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../models")
        .join(task);
    if !dir.join("policy.pt").exists() {
        eprintln!("{task}: no {}, skipped", dir.display());
        return;
    }
    let p = Policy::load(&dir).unwrap();
    let (d, a) = (p.obs_dim(), p.act_dim());
    let obs: Vec<f32> = (0..d).map(|i| (i as f32 * 0.37).sin()).collect();
    let mut out = vec![0f32; a];
    for _ in 0..2000 {
        p.act(&obs, &mut out).unwrap();
    }
    let iters = 20_000;
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters {
        let s = Instant::now();
        p.act(&obs, &mut out).unwrap();
        t.push(s.elapsed().as_secs_f64() * 1e6);
    }
    t.sort_by(|x, y| x.partial_cmp(y).unwrap());
    let (p50, p99, p999) = (
        percentile(&t, 0.5),
        percentile(&t, 0.99),
        percentile(&t, 0.999),
    );
    let n = 256;
    let bobs: Vec<f32> = (0..n * d).map(|i| (i as f32 * 0.11).cos()).collect();
    let mut bout = vec![0f32; n * a];
    let mut tb = Vec::new();
    for _ in 0..500 {
        let s = Instant::now();
        p.act_batch(&bobs, n, &mut bout).unwrap();
        tb.push(s.elapsed().as_secs_f64() * 1e6);
    }
    tb.sort_by(|x, y| x.partial_cmp(y).unwrap());
    println!(
        "{task} ({d}->{a}): act p50 {p50:.1} us, p99 {p99:.1} us, p99.9 {p999:.1} us ({iters} calls); \
         act_batch(256) p50 {:.1} us, p99 {:.1} us",
        percentile(&tb, 0.5),
        percentile(&tb, 0.99)
    );
}

#[test]
#[ignore = "informative timing; run with --ignored --nocapture"]
fn act_latency() {
    tch::set_num_threads(1);
    for task in ["swimmer", "halfcheetah"] {
        bench(task);
    }
}
