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
use lumos_stats::map_file::UndoMap;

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
}

impl MlpUndo {
    /// From layers `(weights row-major out × in, bias, activation after the layer)`.
    pub fn new(layers: Vec<(Linear, Activation)>) -> Self {
        let hidden = layers.len().saturating_sub(1);
        let scratch = layers.iter().take(hidden).map(|(l, _)| vec![0.0; l.rows()]).collect();
        MlpUndo { layers, scratch }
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
            let xr = &x[r * dt..(r + 1) * dt];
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
        }
    }
    fn describe(&self) -> String {
        let dims: Vec<String> = std::iter::once(self.d_t().to_string()).chain(self.layers.iter().map(|(l, _)| l.rows().to_string())).collect();
        format!("mlp {}", dims.join("->"))
    }
}

/// Loads `path` for deployment on `task` (`d_t → d_s`); `task = None` skips the name check
/// (a user's own target, whose label the caller checks itself).
pub fn load_undo(path: &Path, task: Option<&str>, d_t: usize, d_s: usize) -> Result<Box<dyn Undo>, UndoError> {
    let p = path.display().to_string();
    let map = UndoMap::load(path).map_err(|e| UndoError::File(e.to_string()))?;
    if let Some(t) = task {
        if map.task != t {
            return Err(UndoError::Incompatible { path: p, message: format!("field `task` is \"{}\", expected \"{t}\" (calibrate this task first: lumos calibrate --task {t})", map.task) });
        }
    }
    if map.d_t != d_t {
        return Err(UndoError::Incompatible { path: p, message: format!("field `d_t` is {}, expected {d_t} (the target's observation dimension)", map.d_t) });
    }
    if map.d_s != d_s {
        return Err(UndoError::Incompatible { path: p, message: format!("field `d_s` is {}, expected {d_s} (the source policy's observation dimension)", map.d_s) });
    }
    Ok(Box::new(LinearUndo::from_map(&map)))
}
