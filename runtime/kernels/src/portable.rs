//! Plain Rust over the packed layout. Eight-lane arrays so that the compiler vectorises
//! the inner loop with whatever the baseline target offers (SSE2 on x86-64).

use crate::{Activation, PackedMatrix, PANEL};

#[inline]
pub(crate) fn activate(v: f32, act: Activation) -> f32 {
    match act {
        Activation::Identity => v,
        // A comparison, not f32::max: relu(NaN) must stay NaN, as in torch.
        Activation::Relu => {
            if v < 0.0 {
                0.0
            } else {
                v
            }
        }
        Activation::Tanh => v.tanh(),
    }
}

pub(crate) fn gemv(m: &PackedMatrix, x: &[f32], b: Option<&[f32]>, act: Activation, y: &mut [f32]) {
    let cols = m.cols;
    let data = m.data();
    for p in 0..m.panels() {
        let mut acc = [0f32; PANEL];
        let panel = &data[p * cols * PANEL..(p + 1) * cols * PANEL];
        for (wj, &xj) in panel.chunks_exact(PANEL).zip(x) {
            for l in 0..PANEL {
                acc[l] += wj[l] * xj;
            }
        }
        let r0 = p * PANEL;
        let n = PANEL.min(m.rows - r0);
        for l in 0..n {
            let v = acc[l] + b.map_or(0.0, |b| b[r0 + l]);
            y[r0 + l] = activate(v, act);
        }
    }
}
