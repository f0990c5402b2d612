//! Low-latency dense `f32` kernels for the deployment loop.
//!
//! # Overview
//!
//! * [`PackedMatrix`]: a `rows x cols` matrix repacked **once** into panels of
//!   [`PANEL`] = 8 rows stored column by column (`data[(p * cols + j) * 8 + l] = W[8p + l, j]`,
//!   the last panel zero-padded), 32-byte aligned. With this layout one column step of
//!   `y = W x` is a single 8-lane fused multiply-add per panel and no horizontal sums,
//!   and every panel is read as one contiguous stream.
//! * [`gemv`] / [`gemv_act`]: `y = act(W x + b)` into a caller-provided `y`; no allocation.
//! * [`Linear`]: weights + bias, `y = W x + b` ([`Linear::apply`]) or with a fused
//!   [`Activation`] ([`Linear::apply_act`]). This is the type of the linear undo map
//!   (`dS x dT` up to `105 x 1050`) and of each layer of the native MLP policy.
//! * [`Isa`]: which implementation runs. [`Isa::detect`] picks AVX2+FMA at run time when
//!   the CPU has it (`is_x86_feature_detected!`), else the portable code (plain Rust over
//!   the same packed layout, which the compiler vectorises with the baseline SSE2).
//!   Every matrix records its `Isa`; [`PackedMatrix::with_isa`] forces one (tests and
//!   benchmarks use it to run both paths on the same data).
//!
//! ```
//! use lumos_kernels::{Activation, Linear};
//! // y = [[1, 2], [3, 4], [5, 6]] x + [0.5, 0, -100]
//! let lin = Linear::new(3, 2, &[1., 2., 3., 4., 5., 6.], &[0.5, 0., -100.])?;
//! let mut y = [0f32; 3];
//! lin.apply(&[1., -1.], &mut y)?;
//! assert_eq!(y, [-0.5, -1., -101.]);
//! lin.apply_act(&[1., -1.], &mut y, Activation::Relu)?;
//! assert_eq!(y, [0., 0., 0.]);
//! # Ok::<(), lumos_kernels::ShapeError>(())
//! ```
//!
//! # Numerics
//!
//! Sums are accumulated in `f32` with FMA (AVX2 path) or multiply-then-add (portable), in
//! an order that differs from a naive loop, so results agree with an exact (`f64`)
//! reference to the usual `n * eps * sum |w_ij x_j|` bound, not bit for bit. `tanh` on the
//! AVX2 path is a Cephes-style rational/exponential evaluation accurate to a few ulp
//! (the portable path calls `f32::tanh`). NaN in `x` propagates to `y`, as in torch
//! (`relu(NaN) = NaN`).
#![deny(missing_docs)]

#[cfg(target_arch = "x86_64")]
mod avx2;
mod portable;

/// Rows per panel of the packed layout (one 256-bit register of `f32`).
pub const PANEL: usize = 8;

/// Element-wise function applied after the bias, fused into the kernel's store.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Activation {
    /// `y = W x + b`.
    Identity,
    /// `max(0, W x + b)`; NaN stays NaN.
    Relu,
    /// `tanh(W x + b)`.
    Tanh,
}

/// An implementation of the kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Isa {
    /// Plain Rust over the packed layout; runs everywhere.
    Portable,
    /// 256-bit AVX2 with fused multiply-add (x86-64 only, checked at run time).
    Avx2Fma,
}

impl Isa {
    /// The fastest implementation this CPU supports.
    pub fn detect() -> Isa {
        if Isa::Avx2Fma.is_available() {
            Isa::Avx2Fma
        } else {
            Isa::Portable
        }
    }

    /// Whether this CPU can run `self`.
    pub fn is_available(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            Isa::Avx2Fma => false,
        }
    }

    /// Every implementation this CPU can run, portable first.
    pub fn available() -> Vec<Isa> {
        [Isa::Portable, Isa::Avx2Fma]
            .into_iter()
            .filter(|i| i.is_available())
            .collect()
    }
}

/// A slice of the wrong length, or an implementation this CPU lacks.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ShapeError {
    /// A slice does not have the length the matrix implies.
    #[error("{what}: expected {expected} f32, got {got}")]
    Length {
        /// Which argument, e.g. `x (cols)`.
        what: &'static str,
        /// The length the matrix implies.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// [`PackedMatrix::with_isa`] asked for an implementation this CPU cannot run.
    #[error("kernel implementation {0:?} is not supported by this CPU")]
    IsaUnavailable(Isa),
}

fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), ShapeError> {
    if expected == got {
        Ok(())
    } else {
        Err(ShapeError::Length {
            what,
            expected,
            got,
        })
    }
}

/// A `rows x cols` matrix in the panel layout described in the crate docs, plus the
/// implementation chosen for it. Built once; read-only afterwards.
pub struct PackedMatrix {
    rows: usize,
    cols: usize,
    /// `panels * cols * PANEL` values start at `buf[off]`, which is 32-byte aligned.
    buf: Vec<f32>,
    off: usize,
    isa: Isa,
}

impl std::fmt::Debug for PackedMatrix {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PackedMatrix")
            .field("rows", &self.rows)
            .field("cols", &self.cols)
            .field("isa", &self.isa)
            .finish_non_exhaustive()
    }
}

impl Clone for PackedMatrix {
    fn clone(&self) -> Self {
        // A plain Vec clone may land on another alignment: re-pack from the panels.
        let mut m = PackedMatrix::zeroed(self.rows, self.cols, self.isa);
        m.data_mut().copy_from_slice(self.data());
        m
    }
}

impl PackedMatrix {
    fn zeroed(rows: usize, cols: usize, isa: Isa) -> PackedMatrix {
        let n = rows.div_ceil(PANEL) * cols * PANEL;
        // 7 spare values so that some start within the buffer is 32-byte aligned; the Vec
        // is never grown, so its heap block (and the alignment) never moves.
        let buf = vec![0f32; n + PANEL - 1];
        let misalign = (buf.as_ptr() as usize % 32) / 4;
        let off = (PANEL - misalign) % PANEL;
        PackedMatrix {
            rows,
            cols,
            buf,
            off,
            isa,
        }
    }

    /// Packs `w(i, j)` for `i < rows`, `j < cols`. The implementation is [`Isa::detect`]'s.
    pub fn from_fn(rows: usize, cols: usize, mut w: impl FnMut(usize, usize) -> f32) -> Self {
        let mut m = PackedMatrix::zeroed(rows, cols, Isa::detect());
        let data = m.data_mut();
        for i in 0..rows {
            let (p, l) = (i / PANEL, i % PANEL);
            for j in 0..cols {
                data[(p * cols + j) * PANEL + l] = w(i, j);
            }
        }
        m
    }

    /// Packs a row-major `rows x cols` matrix (`w[i * cols + j] = W[i, j]`).
    pub fn from_row_major(rows: usize, cols: usize, w: &[f32]) -> Result<Self, ShapeError> {
        check_len("weights (rows * cols, row-major)", rows * cols, w.len())?;
        Ok(PackedMatrix::from_fn(rows, cols, |i, j| w[i * cols + j]))
    }

    /// The same matrix run by `isa`; an error if this CPU cannot run it.
    pub fn with_isa(mut self, isa: Isa) -> Result<Self, ShapeError> {
        if !isa.is_available() {
            return Err(ShapeError::IsaUnavailable(isa));
        }
        self.isa = isa;
        Ok(self)
    }

    /// Number of rows (length of `y`).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns (length of `x`).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// The implementation that [`gemv`] uses for this matrix.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Element `(i, j)`; panics when out of range.
    pub fn get(&self, i: usize, j: usize) -> f32 {
        assert!(i < self.rows && j < self.cols, "({i}, {j}) out of range");
        self.data()[((i / PANEL) * self.cols + j) * PANEL + i % PANEL]
    }

    fn panels(&self) -> usize {
        self.rows.div_ceil(PANEL)
    }

    fn data(&self) -> &[f32] {
        let n = self.panels() * self.cols * PANEL;
        &self.buf[self.off..self.off + n]
    }

    fn data_mut(&mut self) -> &mut [f32] {
        let n = self.panels() * self.cols * PANEL;
        &mut self.buf[self.off..self.off + n]
    }
}

/// `y = W x + b` (`b` optional, `len == rows`), written into `y` (`len == rows`).
pub fn gemv(
    y: &mut [f32],
    w: &PackedMatrix,
    x: &[f32],
    b: Option<&[f32]>,
) -> Result<(), ShapeError> {
    gemv_act(y, w, x, b, Activation::Identity)
}

/// `y = act(W x + b)`, the bias and the activation fused into the kernel's store.
pub fn gemv_act(
    y: &mut [f32],
    w: &PackedMatrix,
    x: &[f32],
    b: Option<&[f32]>,
    act: Activation,
) -> Result<(), ShapeError> {
    check_len("x (cols)", w.cols, x.len())?;
    check_len("y (rows)", w.rows, y.len())?;
    if let Some(b) = b {
        check_len("bias (rows)", w.rows, b.len())?;
    }
    match w.isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `isa` is Avx2Fma only when `Isa::is_available` said so (`from_fn` uses
        // `Isa::detect`, `with_isa` checks), and the lengths were checked above.
        Isa::Avx2Fma => unsafe { avx2::gemv(w, x, b, act, y) },
        _ => portable::gemv(w, x, b, act, y),
    }
    Ok(())
}

/// A dense affine map `y = W x + b` with `W` packed once, e.g. a linear undo map
/// (`rows = dS`, `cols = dT`) or one layer of an MLP.
#[derive(Clone, Debug)]
pub struct Linear {
    w: PackedMatrix,
    bias: Vec<f32>,
}

impl Linear {
    /// From a row-major weight matrix (`weights[i * cols + j] = W[i, j]`) and a bias of
    /// length `rows`.
    pub fn new(
        rows: usize,
        cols: usize,
        weights: &[f32],
        bias: &[f32],
    ) -> Result<Linear, ShapeError> {
        check_len("bias (rows)", rows, bias.len())?;
        Ok(Linear {
            w: PackedMatrix::from_row_major(rows, cols, weights)?,
            bias: bias.to_vec(),
        })
    }

    /// From element functions, e.g. to convert an `f64` matrix without a copy:
    /// `Linear::from_fn(r, c, |i, j| a[(i, j)] as f32, |i| b[i] as f32)`.
    pub fn from_fn(
        rows: usize,
        cols: usize,
        w: impl FnMut(usize, usize) -> f32,
        bias: impl FnMut(usize) -> f32,
    ) -> Linear {
        Linear {
            w: PackedMatrix::from_fn(rows, cols, w),
            bias: (0..rows).map(bias).collect(),
        }
    }

    /// The same map run by `isa`; an error if this CPU cannot run it.
    pub fn with_isa(self, isa: Isa) -> Result<Linear, ShapeError> {
        Ok(Linear {
            w: self.w.with_isa(isa)?,
            bias: self.bias,
        })
    }

    /// Output dimension.
    pub fn rows(&self) -> usize {
        self.w.rows
    }

    /// Input dimension.
    pub fn cols(&self) -> usize {
        self.w.cols
    }

    /// The implementation in use.
    pub fn isa(&self) -> Isa {
        self.w.isa
    }

    /// The packed weights.
    pub fn weights(&self) -> &PackedMatrix {
        &self.w
    }

    /// The bias (`rows` values).
    pub fn bias(&self) -> &[f32] {
        &self.bias
    }

    /// `y = W x + b`. `x.len() == cols`, `y.len() == rows`, else a [`ShapeError`] and `y`
    /// untouched. No allocation.
    pub fn apply(&self, x: &[f32], y: &mut [f32]) -> Result<(), ShapeError> {
        gemv_act(y, &self.w, x, Some(&self.bias), Activation::Identity)
    }

    /// `y = act(W x + b)`. No allocation.
    pub fn apply_act(&self, x: &[f32], y: &mut [f32], act: Activation) -> Result<(), ShapeError> {
        gemv_act(y, &self.w, x, Some(&self.bias), act)
    }

    /// Applies the map to `n` row-major inputs (`x.len() == n * cols`) into `y`
    /// (`n * rows`), one [`Linear::apply_act`] per row.
    pub fn apply_batch(
        &self,
        x: &[f32],
        n: usize,
        y: &mut [f32],
        act: Activation,
    ) -> Result<(), ShapeError> {
        check_len("x (n * cols)", n * self.cols(), x.len())?;
        check_len("y (n * rows)", n * self.rows(), y.len())?;
        if self.rows() == 0 {
            return Ok(());
        }
        if self.cols() == 0 {
            for yr in y.chunks_exact_mut(self.rows()) {
                gemv_act(yr, &self.w, &[], Some(&self.bias), act)?;
            }
            return Ok(());
        }
        for (xr, yr) in x
            .chunks_exact(self.cols())
            .zip(y.chunks_exact_mut(self.rows()))
        {
            gemv_act(yr, &self.w, xr, Some(&self.bias), act)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
