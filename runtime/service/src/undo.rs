//! Undo maps at deployment time: one trait, [`Undo`], for every kind of fitted map.
//!
//! - [`LinearUndo`]: `φ_S = A φ_T + b`, packed once into a [`lumos_kernels::Linear`] (SIMD
//!   gemv, no allocation per step): the fast path of the deployment loop.
//! - [`IdentityUndo`]: the source row of a deployment and the "no undo" row.
//! - [`MlpUndo`]: a map of kind `mlp` (LUMOS), evaluated natively with the same kernels.
//!
//! [`load_undo`] reads a map file of either kind and refuses one fitted for another task or
//! of other dimensions, naming the file, the field, expected and found.

use std::path::Path;

use lumos_kernels::{Activation, Linear};
use lumos_stats::map_file::{AnyUndoMap, MlpUndoMap, UndoMap};

/// Errors of loading an undo map for deployment.
#[derive(Debug, thiserror::Error)]
pub enum UndoError {
    /// The file cannot be read or is not a valid map.
    #[error("{0}")]
    File(String),
    /// The map is for another task or has other dimensions.
    #[error("undo map {path}: {message}")]
    Incompatible {
        /// Map file.
        path: String,
        /// What differs (field, expected, found).
        message: String,
    },
    /// The map's numbers do not fit the kernels (shape).
    #[error("undo map {path}: {message}")]
    Shape {
        /// Map file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// A map from target observations to source observations, applied row by row.
pub trait Undo: Send {
    /// Input (target) dimension.
    fn d_t(&self) -> usize;
    /// Output (source) dimension.
    fn d_s(&self) -> usize;
    /// Lifts `n` row-major target observations `x` (`n × d_t`) into `y` (`n × d_s`).
    /// No allocation.
    fn lift(&mut self, x: &[f32], n: usize, y: &mut [f32]);
    /// Short description for reports (`linear 17x17 avx2`, `identity`, …).
    fn describe(&self) -> String;
}

/// `y = x`.
pub struct IdentityUndo {
    d: usize,
}

impl IdentityUndo {
    /// The identity on `d` dimensions.
    pub fn new(d: usize) -> Self {
        IdentityUndo { d }
    }
}

impl Undo for IdentityUndo {
    fn d_t(&self) -> usize {
        self.d
    }
    fn d_s(&self) -> usize {
        self.d
    }
    fn lift(&mut self, x: &[f32], n: usize, y: &mut [f32]) {
        y[..n * self.d].copy_from_slice(&x[..n * self.d]);
    }
    fn describe(&self) -> String {
        format!("identity {}", self.d)
    }
}

/// `φ_S = A φ_T + b` with `A` packed for the SIMD kernels.
pub struct LinearUndo {
    lin: Linear,
}

impl LinearUndo {
    /// From a linear map file's matrix and bias.
    pub fn from_map(map: &UndoMap) -> Self {
        let zero = vec![0.0; map.d_s];
        let b = map.b.as_deref().unwrap_or(&zero);
        LinearUndo { lin: Linear::from_fn(map.d_s, map.d_t, |i, j| map.a[i][j] as f32, |i| b[i] as f32) }
    }
    /// From a row-major `d_s × d_t` matrix and a bias.
    pub fn new(d_s: usize, d_t: usize, a: &[f32], b: &[f32]) -> Result<Self, lumos_kernels::ShapeError> {
        Ok(LinearUndo { lin: Linear::new(d_s, d_t, a, b)? })
    }
}

impl Undo for LinearUndo {
    fn d_t(&self) -> usize {
        self.lin.cols()
    }
    fn d_s(&self) -> usize {
        self.lin.rows()
    }
    fn lift(&mut self, x: &[f32], n: usize, y: &mut [f32]) {
        // Shapes were checked when the loop was set up; a mismatch here is a bug.
        self.lin.apply_batch(x, n, y, Activation::Identity).expect("lift shapes checked at setup");
    }
    fn describe(&self) -> String {
        format!("linear {}x{} ({:?})", self.lin.rows(), self.lin.cols(), self.lin.isa())
    }
}

/// A one-or-more hidden layer MLP map, evaluated with the SIMD kernels.
pub struct MlpUndo {
    layers: Vec<(Linear, Activation)>,
    scratch: Vec<Vec<f32>>,
    extra: Option<MlpExtra>,
}

/// The optional parts of a map file beyond the layers, in raw units: the skip connection,
/// and the box the network is evaluated in with the linear tail beyond it.
pub struct MlpExtra {
    /// `y += S c` (raw skip, its offset folded into the last layer's bias).
    pub skip: Option<Linear>,
    /// The box and the slope beyond it; `None` = no clamping.
    pub tail: Option<LinearTail>,
    clamped: Vec<f32>,
    outside: Vec<f32>,
    add: Vec<f32>,
}

/// An extrapolating map's box `[lo, hi]` (`d_t` each): the network sees `c = clamp(x, lo,
/// hi)` and the output gains `L (x - c)`, linear beyond the box instead of the network's
/// guess.
pub struct LinearTail {
    /// Lower box edges.
    pub lo: Vec<f32>,
    /// Upper box edges.
    pub hi: Vec<f32>,
    /// `L`, `d_s × d_t`.
    pub slope: Linear,
}

impl MlpExtra {
    /// From its parts (`d_t` inputs, `d_s` outputs).
    pub fn new(d_t: usize, d_s: usize, skip: Option<Linear>, tail: Option<LinearTail>) -> Self {
        MlpExtra { skip, tail, clamped: vec![0.0; d_t], outside: vec![0.0; d_t], add: vec![0.0; d_s] }
    }
}

impl MlpUndo {
    /// From layers `(weights row-major out × in, bias, activation after the layer)`.
    pub fn new(layers: Vec<(Linear, Activation)>) -> Self {
        Self::with_extra(layers, None)
    }

    /// As [`new`](Self::new), with the box, skip and slope of a residual or
    /// extrapolating map.
    pub fn with_extra(layers: Vec<(Linear, Activation)>, extra: Option<MlpExtra>) -> Self {
        let hidden = layers.len().saturating_sub(1);
        let scratch = layers.iter().take(hidden).map(|(l, _)| vec![0.0; l.rows()]).collect();
        MlpUndo { layers, scratch, extra }
    }
}

impl Undo for MlpUndo {
    fn d_t(&self) -> usize {
        self.layers.first().map(|(l, _)| l.cols()).unwrap_or(0)
    }
    fn d_s(&self) -> usize {
        self.layers.last().map(|(l, _)| l.rows()).unwrap_or(0)
    }
    fn lift(&mut self, x: &[f32], n: usize, y: &mut [f32]) {
        let (dt, ds) = (self.d_t(), self.d_s());
        let last = self.layers.len() - 1;
        for r in 0..n {
            let mut xr = &x[r * dt..(r + 1) * dt];
            if let Some(e) = &mut self.extra {
                match &e.tail {
                    Some(LinearTail { lo, hi, .. }) => {
                        for j in 0..dt {
                            e.clamped[j] = xr[j].clamp(lo[j], hi[j]);
                            e.outside[j] = xr[j] - e.clamped[j];
                        }
                    }
                    None => e.clamped.copy_from_slice(xr),
                }
                xr = &e.clamped;
            }
            for (k, (lin, act)) in self.layers.iter().enumerate() {
                // Layer k reads scratch[k - 1] (or the input) and writes scratch[k] (or the output).
                let (before, from_k) = self.scratch.split_at_mut(k);
                let input: &[f32] = if k == 0 { xr } else { &before[k - 1] };
                let res = if k == last {
                    lin.apply_act(input, &mut y[r * ds..(r + 1) * ds], *act)
                } else {
                    lin.apply_act(input, &mut from_k[0], *act)
                };
                res.expect("lift shapes checked at setup");
            }
            if let Some(e) = &mut self.extra {
                let yr = &mut y[r * ds..(r + 1) * ds];
                if let Some(skip) = &e.skip {
                    skip.apply_act(&e.clamped, &mut e.add, Activation::Identity).expect("lift shapes checked at setup");
                    yr.iter_mut().zip(&e.add).for_each(|(o, a)| *o += a);
                }
                if let Some(LinearTail { slope, .. }) = &e.tail {
                    slope.apply_act(&e.outside, &mut e.add, Activation::Identity).expect("lift shapes checked at setup");
                    yr.iter_mut().zip(&e.add).for_each(|(o, a)| *o += a);
                }
            }
        }
    }
    fn describe(&self) -> String {
        let dims: Vec<String> = std::iter::once(self.d_t().to_string()).chain(self.layers.iter().map(|(l, _)| l.rows().to_string())).collect();
        let mut d = format!("mlp {}", dims.join("->"));
        if let Some(e) = &self.extra {
            if e.skip.is_some() {
                d.push_str(" +skip");
            }
            if e.tail.is_some() {
                d.push_str(" +linear tail");
            }
        }
        d
    }
}

/// The native evaluation of an `mlp` map file: the input and output normalisations are
/// folded into the first and last layers, so a lift is the layers' gemvs and nothing else.
pub fn mlp_from_map(map: &MlpUndoMap) -> Result<MlpUndo, String> {
    let act = match map.activation.as_str() {
        "relu" => Activation::Relu,
        "tanh" => Activation::Tanh,
        other => return Err(format!("field `activation` is \"{other}\", expected \"relu\" or \"tanh\"")),
    };
    let n = map.layers.len();
    if n == 0 {
        return Err("field `layers` is empty".into());
    }
    let skip_raw = raw_skip(map)?;
    let mut out = Vec::with_capacity(n);
    for (k, layer) in map.layers.iter().enumerate() {
        let rows = layer.w.len();
        let cols = layer.w.first().map_or(0, Vec::len);
        if layer.b.len() != rows || layer.w.iter().any(|r| r.len() != cols) {
            return Err(format!("field `layers[{k}]` is not a {rows}x{cols} matrix with {rows} biases"));
        }
        let mut w: Vec<f64> = layer.w.iter().flatten().copied().collect();
        let mut b = layer.b.clone();
        if k == 0 {
            if let Some(nm) = &map.input_norm {
                // W ((x - m) / s) + b = (W / s) x + (b - W (m / s))
                for i in 0..rows {
                    for j in 0..cols {
                        let wij = w[i * cols + j] / nm.std[j];
                        b[i] -= wij * nm.mean[j];
                        w[i * cols + j] = wij;
                    }
                }
            }
        }
        if k == n - 1 {
            if let Some(nm) = &map.output_norm {
                // m + s (W h + b)
                for i in 0..rows {
                    for j in 0..cols {
                        w[i * cols + j] *= nm.std[i];
                    }
                    b[i] = nm.mean[i] + nm.std[i] * b[i];
                }
            }
        }
        if k == n - 1 {
            if let Some(skip) = &skip_raw {
                // The raw skip S c replaces sigma_o W_s (c - m) / s: its offset -S m joins b.
                for i in 0..rows {
                    b[i] += skip.1[i];
                }
            }
        }
        let lin = Linear::from_fn(rows, cols, |i, j| w[i * cols + j] as f32, |i| b[i] as f32);
        out.push((lin, if k == n - 1 { Activation::Identity } else { act }));
    }
    if map.skip.is_none() && map.extrapolation.is_none() {
        return Ok(MlpUndo::new(out));
    }
    let (dt, ds) = (map.d_t, map.d_s);
    let skip = skip_raw.map(|(s, _)| Linear::from_fn(ds, dt, |i, j| s[i * dt + j] as f32, |_| 0.0));
    let tail = map.extrapolation.as_ref().map(|e| LinearTail {
        lo: e.lo.iter().map(|&v| v as f32).collect(),
        hi: e.hi.iter().map(|&v| v as f32).collect(),
        slope: Linear::from_fn(ds, dt, |i, j| e.slope[i][j] as f32, |_| 0.0),
    });
    Ok(MlpUndo::with_extra(out, Some(MlpExtra::new(dt, ds, skip, tail))))
}

/// The skip connection of `map` in raw units: `(S, offset)` with `S` row-major `d_s x d_t`
/// and `offset = -S m`, so that `S c + offset = sigma_o W_s (c - m) / s`.
fn raw_skip(map: &MlpUndoMap) -> Result<Option<(Vec<f64>, Vec<f64>)>, String> {
    let Some(skip) = &map.skip else { return Ok(None) };
    let (dt, ds) = (map.d_t, map.d_s);
    if skip.w.len() != ds || skip.w.iter().any(|r| r.len() != dt) {
        return Err(format!("field `skip.w` is not a {ds}x{dt} matrix"));
    }
    let mut s = vec![0.0; ds * dt];
    let mut offset = vec![0.0; ds];
    for i in 0..ds {
        let so = map.output_norm.as_ref().map_or(1.0, |n| n.std[i]);
        for j in 0..dt {
            let (m, sd) = map.input_norm.as_ref().map_or((0.0, 1.0), |n| (n.mean[j], n.std[j]));
            let v = so * skip.w[i][j] / sd;
            s[i * dt + j] = v;
            offset[i] -= v * m;
        }
    }
    Ok(Some((s, offset)))
}

/// Loads `path` (either kind) for deployment on `task` (`d_t → d_s`); `task = None` skips
/// the name check (a user's own target, whose label the caller checks itself).
pub fn load_undo(path: &Path, task: Option<&str>, d_t: usize, d_s: usize) -> Result<Box<dyn Undo>, UndoError> {
    let p = path.display().to_string();
    let any = AnyUndoMap::load(path).map_err(|e| UndoError::File(e.to_string()))?;
    let (m_task, m_dt, m_ds) = {
        let u = any.as_undo();
        (u.task().to_string(), u.d_t(), u.d_s())
    };
    if let Some(t) = task {
        if m_task != t {
            return Err(UndoError::Incompatible { path: p, message: format!("field `task` is \"{m_task}\", expected \"{t}\" (calibrate this task first: lumos calibrate --task {t})") });
        }
    }
    if m_dt != d_t {
        return Err(UndoError::Incompatible { path: p, message: format!("field `d_t` is {m_dt}, expected {d_t} (the target's observation dimension)") });
    }
    if m_ds != d_s {
        return Err(UndoError::Incompatible { path: p, message: format!("field `d_s` is {m_ds}, expected {d_s} (the source policy's observation dimension)") });
    }
    Ok(match &any {
        AnyUndoMap::Linear(m) => Box::new(LinearUndo::from_map(m)),
        AnyUndoMap::Mlp(m) => Box::new(mlp_from_map(m).map_err(|message| UndoError::Shape { path: p, message })?),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use lumos_stats::map_file::{MlpExtrapolation, MlpLayer, MlpSkip, MlpTraining, Normalisation, Undo as MapUndo};

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }

    #[test]
    fn native_mlp_lift_equals_the_map_files_own_f64_evaluation() {
        // The folded-normalisation fast path must compute what the map file documents.
        let mut seed = 7u64;
        let (dt, h, ds) = (17usize, 32usize, 17usize);
        let layer = |o: usize, i: usize, seed: &mut u64| MlpLayer { w: (0..o).map(|_| (0..i).map(|_| lcg(seed) * 0.3).collect()).collect(), b: (0..o).map(|_| lcg(seed) * 0.1).collect() };
        let layers = vec![layer(h, dt, &mut seed), layer(ds, h, &mut seed)];
        let norm = |d: usize, seed: &mut u64| Normalisation { mean: (0..d).map(|_| lcg(seed)).collect(), std: (0..d).map(|_| 0.5 + lcg(seed).abs()).collect() };
        let mat = |seed: &mut u64| (0..ds).map(|_| (0..dt).map(|_| lcg(seed) * 0.2).collect()).collect::<Vec<Vec<f64>>>();
        let skip = MlpSkip { w: mat(&mut seed) };
        // A box narrower than the inputs (|x| < 3), so rows hit both edges.
        let extra = MlpExtrapolation { lo: (0..dt).map(|_| -1.0 - lcg(&mut seed).abs()).collect(), hi: (0..dt).map(|_| 1.0 + lcg(&mut seed).abs()).collect(), slope: mat(&mut seed) };
        let variants = [("relu", false, false), ("tanh", false, false), ("relu", true, false), ("relu", false, true), ("tanh", true, true)];
        for (act, with_skip, with_extra) in variants {
            let training = MlpTraining { epochs: 1.0, steps: 1, sequences: 1, final_loss: 0.0, lr: 1e-3, weight_decay: 0.0 };
            let map = MlpUndoMap::new("t", "s", act, Some(norm(dt, &mut seed)), Some(norm(ds, &mut seed)), layers.clone(), training, 0, serde_json::Value::Null)
                .with_skip(with_skip.then(|| skip.clone()))
                .with_extrapolation(with_extra.then(|| extra.clone()));
            let mut fast = mlp_from_map(&map).unwrap();
            let n = 5;
            let x: Vec<f32> = (0..n * dt).map(|_| (lcg(&mut seed) * 3.0) as f32).collect();
            let mut y = vec![0f32; n * ds];
            fast.lift(&x, n, &mut y);
            for r in 0..n {
                let xr: Vec<f64> = x[r * dt..(r + 1) * dt].iter().map(|v| *v as f64).collect();
                let want = MapUndo::lift(&map, &xr).unwrap();
                for j in 0..ds {
                    assert!((y[r * ds + j] as f64 - want[j]).abs() < 1e-4 * (1.0 + want[j].abs()), "{act} skip {with_skip} extra {with_extra} row {r} comp {j}: {} vs {}", y[r * ds + j], want[j]);
                }
            }
        }
    }

    #[test]
    fn linear_lift_equals_matvec() {
        let mut seed = 3u64;
        let (ds, dt) = (8usize, 80usize);
        let a: Vec<f32> = (0..ds * dt).map(|_| lcg(&mut seed) as f32).collect();
        let b: Vec<f32> = (0..ds).map(|_| lcg(&mut seed) as f32).collect();
        let mut u = LinearUndo::new(ds, dt, &a, &b).unwrap();
        let x: Vec<f32> = (0..2 * dt).map(|_| lcg(&mut seed) as f32).collect();
        let mut y = vec![0f32; 2 * ds];
        u.lift(&x, 2, &mut y);
        for r in 0..2 {
            for i in 0..ds {
                let want: f64 = b[i] as f64 + (0..dt).map(|j| a[i * dt + j] as f64 * x[r * dt + j] as f64).sum::<f64>();
                assert!((y[r * ds + i] as f64 - want).abs() < 1e-4, "{} vs {want}", y[r * ds + i]);
            }
        }
    }
}
