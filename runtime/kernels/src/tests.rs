//! Every implementation against a plain f64 reference, on odd sizes.

use super::*;

const SIZES: [usize; 6] = [1, 3, 17, 105, 256, 1050];
const ACTS: [Activation; 3] = [Activation::Identity, Activation::Relu, Activation::Tanh];

/// splitmix64: deterministic inputs without a dependency.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-1, 1).
    fn unif(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 23) as f32) - 1.0
    }
    fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.unif() * scale).collect()
    }
}

struct Case {
    rows: usize,
    cols: usize,
    w: Vec<f32>,
    b: Vec<f32>,
    x: Vec<f32>,
}

fn case(rows: usize, cols: usize, seed: u64) -> Case {
    let mut r = Rng(seed ^ ((rows as u64) << 32) ^ cols as u64);
    // Scaled like a trained layer, so that tanh sees both of its branches.
    let s = 2.0 / (cols.max(1) as f32).sqrt();
    Case {
        rows,
        cols,
        w: r.vec(rows * cols, s),
        b: r.vec(rows, 0.5),
        x: r.vec(cols, 1.0),
    }
}

/// Largest |got - ref| / bound over the outputs, with the f64 reference and the
/// worst-case float32 error bound of a sum of `cols + 1` products, `(cols + 2) eps
/// sum |w x| + |b|` (tanh, being 1-Lipschitz, keeps it; plus 4 ulp of its own).
fn error_ratio(c: &Case, w: &[f32], act: Activation, y: &[f32], with_bias: bool) -> f64 {
    let eps = f32::EPSILON as f64;
    let mut worst = 0f64;
    for i in 0..c.rows {
        let mut s = 0f64;
        let mut mag = 0f64;
        for j in 0..c.cols {
            let t = w[i * c.cols + j] as f64 * c.x[j] as f64;
            s += t;
            mag += t.abs();
        }
        if with_bias {
            s += c.b[i] as f64;
            mag += (c.b[i] as f64).abs();
        }
        let mut bound = (c.cols as f64 + 2.0) * eps * mag + f32::MIN_POSITIVE as f64;
        let r = match act {
            Activation::Identity => s,
            Activation::Relu => s.max(0.0),
            Activation::Tanh => {
                let t = s.tanh();
                bound += 4.0 * eps * t.abs();
                t
            }
        };
        worst = worst.max((y[i] as f64 - r).abs() / bound);
    }
    worst
}

#[test]
fn every_isa_matches_f64_reference_on_odd_sizes() {
    let isas = Isa::available();
    eprintln!("implementations on this CPU: {isas:?}");
    for &rows in &SIZES {
        for &cols in &SIZES {
            let c = case(rows, cols, 1);
            for &isa in &isas {
                let lin = Linear::new(rows, cols, &c.w, &c.b)
                    .unwrap()
                    .with_isa(isa)
                    .unwrap();
                assert_eq!(lin.isa(), isa);
                for act in ACTS {
                    let mut y = vec![f32::NAN; rows];
                    lin.apply_act(&c.x, &mut y, act).unwrap();
                    let r = error_ratio(&c, &c.w, act, &y, true);
                    assert!(r <= 1.0, "{isa:?} {rows}x{cols} {act:?}: error {r} x bound");
                }
                // Without bias, through the free function.
                let mut y = vec![f32::NAN; rows];
                gemv(&mut y, lin.weights(), &c.x, None).unwrap();
                let r = error_ratio(&c, &c.w, Activation::Identity, &y, false);
                assert!(r <= 1.0, "{isa:?} {rows}x{cols} no bias: error {r} x bound");
            }
        }
    }
}

#[test]
fn the_reference_check_catches_two_swapped_weights() {
    // The bound is loose by construction; an indexing bug of the smallest kind (two
    // weights of one row exchanged) must still exceed it.
    let c = case(105, 1050, 7);
    let mut wrong = c.w.clone();
    let (a, b) = (50 * 1050 + 3, 50 * 1050 + 900);
    wrong.swap(a, b);
    assert!((c.w[a] - c.w[b]).abs() > 0.01, "pick another pair");
    for isa in Isa::available() {
        let lin = Linear::new(105, 1050, &wrong, &c.b)
            .unwrap()
            .with_isa(isa)
            .unwrap();
        let mut y = vec![0f32; 105];
        lin.apply(&c.x, &mut y).unwrap();
        let r = error_ratio(&c, &c.w, Activation::Identity, &y, true);
        assert!(r > 1.0, "{isa:?}: a swapped pair went unnoticed ({r})");
    }
}

#[test]
fn isas_agree_closely_on_a_policy_sized_layer() {
    // Not bit-equal (FMA vs mul+add, another summation order), but close.
    let c = case(256, 256, 3);
    let isas = Isa::available();
    let ys: Vec<Vec<f32>> = isas
        .iter()
        .map(|&isa| {
            let lin = Linear::new(256, 256, &c.w, &c.b)
                .unwrap()
                .with_isa(isa)
                .unwrap();
            let mut y = vec![0f32; 256];
            lin.apply_act(&c.x, &mut y, Activation::Tanh).unwrap();
            y
        })
        .collect();
    for y in &ys[1..] {
        let d = y
            .iter()
            .zip(&ys[0])
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(d < 2e-6, "max |avx2 - portable| = {d}");
    }
}

#[test]
fn empty_dimensions() {
    for isa in Isa::available() {
        // cols = 0: y = act(b).
        let lin = Linear::new(3, 0, &[], &[1.0, -2.0, 0.5])
            .unwrap()
            .with_isa(isa)
            .unwrap();
        let mut y = [0f32; 3];
        lin.apply_act(&[], &mut y, Activation::Relu).unwrap();
        assert_eq!(y, [1.0, 0.0, 0.5]);
        let mut yb = [0f32; 6];
        lin.apply_batch(&[], 2, &mut yb, Activation::Identity)
            .unwrap();
        assert_eq!(yb, [1.0, -2.0, 0.5, 1.0, -2.0, 0.5]);
        // rows = 0: nothing to write.
        let lin = Linear::new(0, 4, &[], &[]).unwrap().with_isa(isa).unwrap();
        lin.apply(&[1.0; 4], &mut []).unwrap();
    }
}

#[test]
fn nan_propagates_through_every_activation() {
    for isa in Isa::available() {
        for &rows in &[3usize, 8, 17] {
            let c = case(rows, 5, 11);
            let lin = Linear::new(rows, 5, &c.w, &c.b)
                .unwrap()
                .with_isa(isa)
                .unwrap();
            let mut x = c.x.clone();
            x[2] = f32::NAN;
            for act in ACTS {
                let mut y = vec![0f32; rows];
                lin.apply_act(&x, &mut y, act).unwrap();
                assert!(y.iter().all(|v| v.is_nan()), "{isa:?} {act:?}: {y:?}");
            }
        }
    }
}

#[test]
fn relu_clamps_negatives_only() {
    for isa in Isa::available() {
        let lin = Linear::new(9, 1, &[1., -1., 2., -2., 0., 3., -3., 0.5, -0.5], &[0.0; 9])
            .unwrap()
            .with_isa(isa)
            .unwrap();
        let mut y = [9f32; 9];
        lin.apply_act(&[1.0], &mut y, Activation::Relu).unwrap();
        assert_eq!(y, [1., 0., 2., 0., 0., 3., 0., 0.5, 0.], "{isa:?}");
    }
}

#[cfg(target_arch = "x86_64")]
#[test]
fn avx2_tanh_within_4_ulp_of_f64() {
    if !Isa::Avx2Fma.is_available() {
        eprintln!("no AVX2+FMA on this CPU: skipped");
        return;
    }
    let mut xs: Vec<f32> = (-40_000..=40_000).map(|i| i as f32 * 5e-4).collect();
    xs.extend([
        0.625,
        -0.625,
        0.624_999_9,
        0.625_000_1,
        1e-3,
        1e-6,
        -1e-30,
        0.0,
        -0.0,
        9.0,
        9.1,
        20.0,
        44.0,
        89.0,
        1e30,
        -1e30,
        f32::MAX,
        f32::MIN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::MIN_POSITIVE,
        1e-40,
    ]);
    let mut t = xs.clone();
    avx2::tanh_slice(&mut t);
    let mut worst = 0f64;
    for (&x, &got) in xs.iter().zip(&t) {
        let r = (x as f64).tanh();
        let ulp =
            (f32::EPSILON as f64 * r.abs()).max(f32::MIN_POSITIVE as f64 * f32::EPSILON as f64);
        let e = (got as f64 - r).abs() / ulp;
        worst = worst.max(e);
        assert!(e <= 4.0, "tanh({x:e}) = {got:e}, f64 says {r:e} ({e} ulp)");
    }
    eprintln!("avx2 tanh: worst {worst:.2} ulp over {} points", xs.len());
    let mut n = [f32::NAN; 8];
    avx2::tanh_slice(&mut n);
    assert!(n.iter().all(|v| v.is_nan()));
}

#[test]
fn shape_errors_name_the_argument() {
    let lin = Linear::new(2, 3, &[0.0; 6], &[0.0; 2]).unwrap();
    let e = lin.apply(&[0.0; 4], &mut [0.0; 2]).unwrap_err();
    assert_eq!(
        e,
        ShapeError::Length {
            what: "x (cols)",
            expected: 3,
            got: 4
        }
    );
    assert_eq!(e.to_string(), "x (cols): expected 3 f32, got 4");
    let e = lin.apply(&[0.0; 3], &mut [0.0; 1]).unwrap_err();
    assert!(e.to_string().starts_with("y (rows)"), "{e}");
    let e = Linear::new(2, 3, &[0.0; 5], &[0.0; 2]).unwrap_err();
    assert!(e.to_string().contains("expected 6"), "{e}");
    let e = Linear::new(2, 3, &[0.0; 6], &[0.0; 3]).unwrap_err();
    assert!(e.to_string().starts_with("bias"), "{e}");
    let e = lin
        .apply_batch(&[0.0; 7], 2, &mut [0.0; 4], Activation::Identity)
        .unwrap_err();
    assert!(e.to_string().contains("expected 6"), "{e}");
}

#[test]
fn packing_round_trips_and_clone_keeps_alignment() {
    let c = case(17, 105, 5);
    let m = PackedMatrix::from_row_major(17, 105, &c.w).unwrap();
    for i in 0..17 {
        for j in 0..105 {
            assert_eq!(m.get(i, j), c.w[i * 105 + j]);
        }
    }
    for _ in 0..8 {
        let k = m.clone();
        assert_eq!(k.data().as_ptr() as usize % 32, 0);
        assert_eq!(k.data(), m.data());
        assert_eq!(k.isa(), m.isa());
    }
    assert_eq!(m.data().as_ptr() as usize % 32, 0);
}

#[test]
fn batch_equals_row_by_row() {
    let c = case(105, 17, 9);
    let lin = Linear::new(105, 17, &c.w, &c.b).unwrap();
    let mut r = Rng(99);
    let n = 5;
    let xs = r.vec(n * 17, 1.0);
    let mut yb = vec![0f32; n * 105];
    lin.apply_batch(&xs, n, &mut yb, Activation::Tanh).unwrap();
    for k in 0..n {
        let mut y = vec![0f32; 105];
        lin.apply_act(&xs[k * 17..(k + 1) * 17], &mut y, Activation::Tanh)
            .unwrap();
        assert_eq!(y, yb[k * 105..(k + 1) * 105]);
    }
}

#[test]
fn unavailable_isa_is_an_error() {
    let m = PackedMatrix::from_row_major(1, 1, &[1.0]).unwrap();
    if !Isa::Avx2Fma.is_available() {
        assert_eq!(
            m.with_isa(Isa::Avx2Fma).unwrap_err(),
            ShapeError::IsaUnavailable(Isa::Avx2Fma)
        );
    } else {
        assert_eq!(Isa::detect(), Isa::Avx2Fma);
        assert_eq!(m.with_isa(Isa::Portable).unwrap().isa(), Isa::Portable);
    }
}
