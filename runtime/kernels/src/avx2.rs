//! AVX2 + FMA kernels. Callers must have checked `Isa::Avx2Fma.is_available()`.
//!
//! Panels are processed in groups of `G` with the columns split over `S` independent
//! accumulator sets, `G * S = 8`: an FMA has a latency of 4-5 cycles and one or two issue
//! per cycle, so fewer than ~8 independent chains would leave the FMA units waiting.

use core::arch::x86_64::*;

use crate::{Activation, PackedMatrix, PANEL};

#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn gemv(
    m: &PackedMatrix,
    x: &[f32],
    b: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
) {
    let np = m.panels();
    let mut p = 0;
    while p + 4 <= np {
        block::<4, 2>(m, x, b, act, y, p);
        p += 4;
    }
    if p + 2 <= np {
        block::<2, 4>(m, x, b, act, y, p);
        p += 2;
    }
    if p < np {
        block::<1, 8>(m, x, b, act, y, p);
    }
}

/// Panels `p0 .. p0 + G`. `m.data()` is 32-byte aligned and every panel column is 8
/// floats, so the aligned loads are valid.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn block<const G: usize, const S: usize>(
    m: &PackedMatrix,
    x: &[f32],
    b: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
    p0: usize,
) {
    let cols = m.cols;
    let w = m.data().as_ptr().add(p0 * cols * PANEL);
    let xp = x.as_ptr();
    let mut acc = [[_mm256_setzero_ps(); G]; S];
    let mut j = 0;
    while j + S <= cols {
        for (s, acc_s) in acc.iter_mut().enumerate() {
            let xv = _mm256_set1_ps(*xp.add(j + s));
            for (g, a) in acc_s.iter_mut().enumerate() {
                let wv = _mm256_load_ps(w.add((g * cols + j + s) * PANEL));
                *a = _mm256_fmadd_ps(wv, xv, *a);
            }
        }
        j += S;
    }
    while j < cols {
        let xv = _mm256_set1_ps(*xp.add(j));
        for (g, a) in acc[0].iter_mut().enumerate() {
            let wv = _mm256_load_ps(w.add((g * cols + j) * PANEL));
            *a = _mm256_fmadd_ps(wv, xv, *a);
        }
        j += 1;
    }
    for g in 0..G {
        let mut v = acc[0][g];
        for acc_s in acc.iter().skip(1) {
            v = _mm256_add_ps(v, acc_s[g]);
        }
        let r0 = (p0 + g) * PANEL;
        let n = PANEL.min(m.rows - r0);
        if n == PANEL {
            if let Some(b) = b {
                v = _mm256_add_ps(v, _mm256_loadu_ps(b.as_ptr().add(r0)));
            }
            _mm256_storeu_ps(y.as_mut_ptr().add(r0), activate(v, act));
        } else {
            // The last, partial panel: bias in and result out through a stack buffer, so
            // that nothing past `rows` is read or written.
            let mut tmp = [0f32; PANEL];
            if let Some(b) = b {
                tmp[..n].copy_from_slice(&b[r0..r0 + n]);
                v = _mm256_add_ps(v, _mm256_loadu_ps(tmp.as_ptr()));
            }
            _mm256_storeu_ps(tmp.as_mut_ptr(), activate(v, act));
            y[r0..r0 + n].copy_from_slice(&tmp[..n]);
        }
    }
}

#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn activate(v: __m256, act: Activation) -> __m256 {
    match act {
        Activation::Identity => v,
        // MAXPS returns its second operand when either is NaN: v second keeps NaN.
        Activation::Relu => _mm256_max_ps(_mm256_setzero_ps(), v),
        Activation::Tanh => tanh(v),
    }
}

/// `exp(a)` for `a` in `[0, 40]` (Cephes `expf`: `2^n * exp(r)`, `|r| <= ln2 / 2`,
/// degree-5 polynomial, `ln 2` split in two for an exact `r`).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn exp_0_40(a: __m256) -> __m256 {
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        a,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), a);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
    let mut p = _mm256_set1_ps(1.987_569_1e-4);
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.398_199_9e-3));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(8.333_452e-3));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(4.166_579_6e-2));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.666_666_5e-1));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(5e-1));
    let e_r = _mm256_fmadd_ps(
        p,
        _mm256_mul_ps(r, r),
        _mm256_add_ps(r, _mm256_set1_ps(1.0)),
    );
    let pow2n = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
        _mm256_cvtps_epi32(n),
        _mm256_set1_epi32(127),
    )));
    _mm256_mul_ps(e_r, pow2n)
}

/// Cephes `tanhf`: an odd polynomial below |x| = 0.625, `1 - 2 / (exp(2|x|) + 1)` above
/// (2|x| clamped to 40, where tanh is 1 in f32); NaN passes through.
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) unsafe fn tanh(x: __m256) -> __m256 {
    let sign_mask = _mm256_set1_ps(-0.0);
    let ax = _mm256_andnot_ps(sign_mask, x);
    let z = _mm256_mul_ps(x, x);
    let mut p = _mm256_set1_ps(-5.704_988_7e-3);
    p = _mm256_fmadd_ps(p, z, _mm256_set1_ps(2.063_909e-2));
    p = _mm256_fmadd_ps(p, z, _mm256_set1_ps(-5.373_971_6e-2));
    p = _mm256_fmadd_ps(p, z, _mm256_set1_ps(1.333_144_2e-1));
    p = _mm256_fmadd_ps(p, z, _mm256_set1_ps(-3.333_328e-1));
    let small = _mm256_fmadd_ps(_mm256_mul_ps(p, z), x, x);

    let a2 = _mm256_min_ps(_mm256_add_ps(ax, ax), _mm256_set1_ps(40.0));
    let e = exp_0_40(a2);
    let one = _mm256_set1_ps(1.0);
    let t = _mm256_sub_ps(
        one,
        _mm256_div_ps(_mm256_set1_ps(2.0), _mm256_add_ps(e, one)),
    );
    let large = _mm256_or_ps(t, _mm256_and_ps(x, sign_mask));

    let is_small = _mm256_cmp_ps::<_CMP_LT_OQ>(ax, _mm256_set1_ps(0.625));
    let r = _mm256_blendv_ps(large, small, is_small);
    let is_nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(x, x);
    _mm256_blendv_ps(r, x, is_nan)
}

/// Element-wise [`tanh`] over a slice (tests compare it with `f64::tanh`).
#[cfg(test)]
pub(crate) fn tanh_slice(v: &mut [f32]) {
    assert!(crate::Isa::Avx2Fma.is_available());
    for c in v.chunks_mut(PANEL) {
        let mut tmp = [0f32; PANEL];
        tmp[..c.len()].copy_from_slice(c);
        // SAFETY: AVX2 and FMA were checked above; tmp holds 8 floats.
        unsafe {
            let r = tanh(_mm256_loadu_ps(tmp.as_ptr()));
            _mm256_storeu_ps(tmp.as_mut_ptr(), r);
        }
        let n = c.len();
        c.copy_from_slice(&tmp[..n]);
    }
}
