//! [`TchUndo`]: a stored MLP map evaluated in batches with tch.

use lumos_stats::map_file::MlpUndoMap;
use tch::{Device, Kind, Tensor};

use crate::MlpError;

/// An [`MlpUndoMap`] as tch tensors on a device.
pub struct TchUndo {
    d_t: usize,
    d_s: usize,
    tanh: bool,
    layers: Vec<(Tensor, Tensor)>,
    input: Option<(Tensor, Tensor)>,
    output: Option<(Tensor, Tensor)>,
    /// `[d_s, d_t]` skip matrix (normalised input to raw output `z`).
    skip: Option<Tensor>,
    /// Box `(lo, hi)` and `[d_s, d_t]` slope beyond it.
    extrapolation: Option<(Tensor, Tensor, Tensor)>,
    device: Device,
}

fn t32(v: impl Iterator<Item = f64>, device: Device) -> Tensor {
    let v: Vec<f32> = v.map(|x| x as f32).collect();
    Tensor::from_slice(&v).to_device(device)
}

impl TchUndo {
    /// Builds the evaluator (the map is validated first).
    pub fn from_map(map: &MlpUndoMap, device: Device) -> Result<Self, MlpError> {
        map.validate()?;
        let layers = map
            .layers
            .iter()
            .map(|l| {
                let (o, i) = (l.w.len() as i64, l.w[0].len() as i64);
                (t32(l.w.iter().flatten().copied(), device).view([o, i]), t32(l.b.iter().copied(), device))
            })
            .collect();
        let norm = |n: &Option<lumos_stats::Normalisation>| n.as_ref().map(|n| (t32(n.mean.iter().copied(), device), t32(n.std.iter().copied(), device)));
        let (ds, dt) = (map.d_s as i64, map.d_t as i64);
        let skip = map.skip.as_ref().map(|s| t32(s.w.iter().flatten().copied(), device).view([ds, dt]));
        let extrapolation = map.extrapolation.as_ref().map(|e| {
            (t32(e.lo.iter().copied(), device), t32(e.hi.iter().copied(), device), t32(e.slope.iter().flatten().copied(), device).view([ds, dt]))
        });
        Ok(Self { d_t: map.d_t, d_s: map.d_s, tanh: map.activation == "tanh", layers, input: norm(&map.input_norm), output: norm(&map.output_norm), skip, extrapolation, device })
    }

    /// Input dimension.
    pub fn d_t(&self) -> usize {
        self.d_t
    }

    /// Output dimension.
    pub fn d_s(&self) -> usize {
        self.d_s
    }

    /// `U(x)` of observations `[n][d_t]` (f32, host) into `[n][d_s]`.
    pub fn lift_batch(&self, obs: &[f32]) -> Result<Vec<f32>, MlpError> {
        if obs.len() % self.d_t != 0 {
            return Err(MlpError::Shape { what: format!("observations of dimension d_T {}", self.d_t), expected: obs.len() / self.d_t * self.d_t, got: obs.len() });
        }
        let x = Tensor::from_slice(obs).view([-1, self.d_t as i64]).to_device(self.device);
        let y = tch::no_grad(|| self.forward(&x));
        Ok(Vec::<f32>::try_from(y.flatten(0, -1).to_device(Device::Cpu))?)
    }

    /// `U(x)` of a `[N, d_t]` f32 tensor on this evaluator's device (differentiable;
    /// wrap in `tch::no_grad` for plain evaluation).
    pub fn forward(&self, x: &Tensor) -> Tensor {
        // The evaluation documented on `MlpUndoMap`.
        let c = match &self.extrapolation {
            Some((lo, hi, _)) => x.maximum(lo).minimum(hi),
            None => x.shallow_clone(),
        };
        let mut h = c.shallow_clone();
        if let Some((m, s)) = &self.input {
            h = (h - m) / s;
        }
        let h0 = h.shallow_clone();
        let last = self.layers.len() - 1;
        for (l, (w, b)) in self.layers.iter().enumerate() {
            h = h.linear(w, Some(b));
            if l < last {
                h = if self.tanh { h.tanh() } else { h.relu() };
            }
        }
        if let Some(w) = &self.skip {
            h = h + h0.linear::<&Tensor>(w, None);
        }
        if let Some((m, s)) = &self.output {
            h = h * s + m;
        }
        if let Some((_, _, slope)) = &self.extrapolation {
            h = h + (x - &c).linear::<&Tensor>(slope, None);
        }
        h.to_kind(Kind::Float)
    }
}
