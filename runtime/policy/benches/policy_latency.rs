//! Deployment kernels, all in one run: the HalfCheetah policy (17 -> 256 -> 256 -> 6, ReLU)
//! through tch `CModule` against the native path (AVX2+FMA and portable kernels) and a
//! naive row-major triple loop; then `lumos_kernels::Linear` at the undo-map sizes
//! 17x17, 105x105 and 105x1050 against a naive loop.
//!
//! `cargo bench -p lumos-policy --bench policy_latency` (needs `models/halfcheetah/`, or
//! `LUMOS_MODELS=<dir>` for a binary run elsewhere).
//! Every policy call is a whole `act`: normalisation, forward, clipping, one observation,
//! one libtorch thread. Medians land in `target/criterion/<group>/<bench>/new/estimates.json`.

use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use lumos_policy::lumos_kernels::{Activation, Isa, Linear};
use lumos_policy::{NativePolicy, Policy};

/// 64 observations around the policy's statistics, cycled through so that no call sees
/// the same input twice in a row.
fn observations(p: &NativePolicy) -> Vec<f32> {
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p.dir().join("obs_norm.json")).unwrap())
            .unwrap();
    let (mean, var) = (
        stats["mean"].as_array().unwrap(),
        stats["var"].as_array().unwrap(),
    );
    let mut s = 1u64;
    let mut out = Vec::new();
    for _ in 0..64 {
        for j in 0..p.obs_dim() {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (s >> 40) as f64 / (1u64 << 24) as f64 * 2.0 - 1.0;
            let (m, v) = (mean[j].as_f64().unwrap(), var[j].as_f64().unwrap());
            out.push((m + 2.0 * u * v.sqrt()) as f32);
        }
    }
    out
}

/// One layer of [`NaiveMlp`]: rows, cols, row-major weights, bias, activation.
type NaiveLayer = (usize, usize, Vec<f32>, Vec<f32>, Activation);

/// The forward a researcher would write first: row-major weights, a dot product per row.
struct NaiveMlp {
    layers: Vec<NaiveLayer>,
    mean: Vec<f32>,
    inv_std: Vec<f32>,
}

impl NaiveMlp {
    fn from(p: &NativePolicy) -> NaiveMlp {
        let layers = p
            .mlp()
            .layers()
            .iter()
            .map(|l| {
                let (r, c) = (l.linear.rows(), l.linear.cols());
                let w = (0..r * c)
                    .map(|k| l.linear.weights().get(k / c, k % c))
                    .collect();
                (r, c, w, l.linear.bias().to_vec(), l.activation)
            })
            .collect();
        let stats: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p.dir().join("obs_norm.json")).unwrap())
                .unwrap();
        let f = |k: &str| -> Vec<f64> {
            stats[k]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        };
        let (m, v) = (f("mean"), f("var"));
        NaiveMlp {
            layers,
            mean: m.iter().map(|&x| x as f32).collect(),
            inv_std: v
                .iter()
                .map(|&x| (1.0 / (x + 1e-8).sqrt()) as f32)
                .collect(),
        }
    }

    fn act(&self, obs: &[f32], out: &mut [f32]) {
        let mut x: Vec<f32> = obs
            .iter()
            .zip(&self.mean)
            .zip(&self.inv_std)
            .map(|((o, m), s)| ((o - m) * s).clamp(-10.0, 10.0))
            .collect();
        for (r, c, w, b, act) in &self.layers {
            let mut y = vec![0f32; *r];
            naive_gemv(w, b, &x, &mut y, *c);
            for v in &mut y {
                *v = match act {
                    Activation::Identity => *v,
                    Activation::Relu => v.max(0.0),
                    Activation::Tanh => v.tanh(),
                };
            }
            x = y;
        }
        for (o, v) in out.iter_mut().zip(&x) {
            *o = v.clamp(-1.0, 1.0);
        }
    }
}

fn naive_gemv(w: &[f32], b: &[f32], x: &[f32], y: &mut [f32], cols: usize) {
    for (i, yi) in y.iter_mut().enumerate() {
        let mut s = b[i];
        for j in 0..cols {
            s += w[i * cols + j] * x[j];
        }
        *yi = s;
    }
}

fn policy_forward(c: &mut Criterion) {
    // LUMOS_MODELS: the models/ directory when the binary runs away from its build tree.
    let models = std::env::var_os("LUMOS_MODELS")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models"));
    let dir = models.join("halfcheetah");
    tch::set_num_threads(1);
    let tch_policy = Policy::load(&dir).unwrap();
    let mut native = tch_policy.native().unwrap();
    assert_eq!(native.mlp().describe(), "17 -> 256 relu -> 256 relu -> 6");
    let mut portable = native.clone().with_isa(Isa::Portable).unwrap();
    let naive = NaiveMlp::from(&native);
    let obs = observations(&native);
    let d = native.obs_dim();
    let mut out = [0f32; 6];

    let mut g = c.benchmark_group("policy_halfcheetah_17x256x256x6");
    let mut k = 0usize;
    let mut next = move || {
        k = (k + 1) % 64;
        k * d
    };
    g.bench_function("tch_cmodule", |b| {
        b.iter(|| {
            let i = next();
            tch_policy.act(black_box(&obs[i..i + d]), &mut out).unwrap();
            black_box(&out);
        })
    });
    if Isa::Avx2Fma.is_available() {
        assert_eq!(native.isa(), Isa::Avx2Fma);
        g.bench_function("native_avx2", |b| {
            b.iter(|| {
                let i = next();
                native.act(black_box(&obs[i..i + d]), &mut out).unwrap();
                black_box(&out);
            })
        });
    }
    g.bench_function("native_portable", |b| {
        b.iter(|| {
            let i = next();
            portable.act(black_box(&obs[i..i + d]), &mut out).unwrap();
            black_box(&out);
        })
    });
    g.bench_function("naive_loop", |b| {
        b.iter(|| {
            let i = next();
            naive.act(black_box(&obs[i..i + d]), &mut out);
            black_box(&out);
        })
    });
    g.finish();
}

fn linear(c: &mut Criterion) {
    for (rows, cols) in [(17usize, 17usize), (105, 105), (105, 1050)] {
        let mut s = 7u64;
        let mut r = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        };
        let w: Vec<f32> = (0..rows * cols).map(|_| r()).collect();
        let bias: Vec<f32> = (0..rows).map(|_| r()).collect();
        let x: Vec<f32> = (0..cols).map(|_| r()).collect();
        let lin = Linear::new(rows, cols, &w, &bias).unwrap();
        let lin_portable = lin.clone().with_isa(Isa::Portable).unwrap();
        let mut y = vec![0f32; rows];

        let mut g = c.benchmark_group(format!("linear_{rows}x{cols}"));
        if Isa::Avx2Fma.is_available() {
            g.bench_function("avx2", |b| {
                b.iter(|| lin.apply(black_box(&x), black_box(&mut y)).unwrap())
            });
        }
        g.bench_function("portable", |b| {
            b.iter(|| {
                lin_portable
                    .apply(black_box(&x), black_box(&mut y))
                    .unwrap()
            })
        });
        g.bench_function("naive_loop", |b| {
            b.iter(|| naive_gemv(black_box(&w), &bias, black_box(&x), black_box(&mut y), cols))
        });
        g.finish();
    }
}

fn config() -> Criterion {
    Criterion::default()
        .sample_size(60)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3))
}

criterion_group! {
    name = benches;
    config = config();
    targets = policy_forward, linear
}
criterion_main!(benches);
