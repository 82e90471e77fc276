//! Portable blocked kernels. Every activation buffer is "lane-major": `[rows][BLOCK]`, one
//! lane per item, so each inner loop runs over `BLOCK` independent items and LLVM turns it
//! into vector code without any target feature (SSE2 on x86_64, NEON on aarch64).

use crate::BLOCK;

/// Weights of one matrix-times-block product, `[n_out][n_in]` row-major.
#[derive(Clone, Copy)]
pub(crate) enum Weights<'a> {
    /// f32 weights.
    F32(&'a [f32]),
    /// int8 weights (stored as bytes) with one f32 scale per output row.
    I8 { q: &'a [u8], scale: &'a [f32] },
}

/// What each output starts from before the product is added.
#[derive(Clone, Copy)]
pub(crate) enum Init<'a> {
    /// Zero.
    Zero,
    /// A per-row bias `[n_out]`.
    Bias(&'a [f32]),
    /// A full lane-major matrix `[n_out][BLOCK]` (the residual).
    Full(&'a [f32]),
}

impl Init<'_> {
    #[inline(always)]
    pub(crate) fn at(&self, o: usize, p: usize) -> f32 {
        match self {
            Init::Zero => 0.0,
            Init::Bias(b) => b[o],
            Init::Full(f) => f[o * BLOCK + p],
        }
    }
}

const ROWS: usize = 4;

#[inline(always)]
fn lanes(x: &[f32]) -> &[f32; BLOCK] {
    x.try_into().unwrap_or(&[0.0; BLOCK])
}

/// `out[o][p] = scale_o · Σ_i w[o][i] · x[i][p] + init(o, p)`, then ReLU if asked.
/// `x: [n_in][BLOCK]`, `out: [n_out][BLOCK]`.
pub(crate) fn matmul(
    w: Weights<'_>,
    n_out: usize,
    n_in: usize,
    x: &[f32],
    init: Init<'_>,
    out: &mut [f32],
    relu: bool,
) {
    match w {
        Weights::F32(w) => matmul_by(
            |o, i| w[o * n_in + i],
            |_| 1.0,
            n_out,
            n_in,
            x,
            init,
            out,
            relu,
        ),
        Weights::I8 { q, scale } => matmul_by(
            |o, i| q[o * n_in + i] as i8 as f32,
            |o| scale[o],
            n_out,
            n_in,
            x,
            init,
            out,
            relu,
        ),
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn matmul_by(
    w: impl Fn(usize, usize) -> f32,
    scale: impl Fn(usize) -> f32,
    n_out: usize,
    n_in: usize,
    x: &[f32],
    init: Init<'_>,
    out: &mut [f32],
    relu: bool,
) {
    let x = &x[..n_in * BLOCK];
    let out = &mut out[..n_out * BLOCK];
    let mut o = 0;
    // Four output rows share every lane vector of x: four multiply-adds per load.
    while o + ROWS <= n_out {
        let mut acc = [[0f32; BLOCK]; ROWS];
        for (i, xi) in x.chunks_exact(BLOCK).enumerate() {
            let xi = lanes(xi);
            for (r, a) in acc.iter_mut().enumerate() {
                let wv = w(o + r, i);
                for p in 0..BLOCK {
                    a[p] += wv * xi[p];
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            finish(
                a,
                scale(o + r),
                o + r,
                init,
                &mut out[(o + r) * BLOCK..][..BLOCK],
                relu,
            );
        }
        o += ROWS;
    }
    while o < n_out {
        let mut a = [0f32; BLOCK];
        for (i, xi) in x.chunks_exact(BLOCK).enumerate() {
            let xi = lanes(xi);
            let wv = w(o, i);
            for p in 0..BLOCK {
                a[p] += wv * xi[p];
            }
        }
        finish(&a, scale(o), o, init, &mut out[o * BLOCK..][..BLOCK], relu);
        o += 1;
    }
}

#[inline(always)]
pub(crate) fn finish(
    a: &[f32; BLOCK],
    s: f32,
    o: usize,
    init: Init<'_>,
    out: &mut [f32],
    relu: bool,
) {
    for p in 0..BLOCK {
        let v = a[p] * s + init.at(o, p);
        out[p] = if relu { v.max(0.0) } else { v };
    }
}

/// LayerNorm over the rows of a lane-major `[d][BLOCK]` buffer, in place, with affine
/// `gamma`, `beta` (eps 1e-5, biased variance as PyTorch).
pub(crate) fn layer_norm_lanes(x: &mut [f32], d: usize, gamma: &[f32], beta: &[f32]) {
    let x = &mut x[..d * BLOCK];
    let mut mean = [0f32; BLOCK];
    for row in x.chunks_exact(BLOCK) {
        for p in 0..BLOCK {
            mean[p] += row[p];
        }
    }
    let inv_d = 1.0 / d as f32;
    for m in &mut mean {
        *m *= inv_d;
    }
    let mut var = [0f32; BLOCK];
    for row in x.chunks_exact(BLOCK) {
        for p in 0..BLOCK {
            let c = row[p] - mean[p];
            var[p] += c * c;
        }
    }
    let mut inv = [0f32; BLOCK];
    for p in 0..BLOCK {
        inv[p] = 1.0 / libm::sqrtf(var[p] * inv_d + crate::LN_EPS);
    }
    for (j, row) in x.chunks_exact_mut(BLOCK).enumerate() {
        let (g, b) = (gamma[j], beta[j]);
        for p in 0..BLOCK {
            row[p] = (row[p] - mean[p]) * inv[p] * g + b;
        }
    }
}

/// LayerNorm of one vector in place (used when preparing codebooks).
pub(crate) fn layer_norm_vec(x: &mut [f32], gamma: &[f32], beta: &[f32]) {
    let d = x.len() as f32;
    let mean = x.iter().sum::<f32>() / d;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d;
    let inv = 1.0 / libm::sqrtf(var + crate::LN_EPS);
    for (j, v) in x.iter_mut().enumerate() {
        *v = (*v - mean) * inv * gamma[j] + beta[j];
    }
}

/// Scales a vector to unit length (left as is when its norm is zero).
pub(crate) fn normalize(x: &mut [f32]) {
    let n = libm::sqrtf(x.iter().map(|v| v * v).sum::<f32>());
    if n > 0.0 {
        let inv = 1.0 / n;
        for v in x {
            *v *= inv;
        }
    }
}

/// `e^x` for `x ≤ 0` (softmax arguments), vectorisable: range reduction by powers of two
/// and a degree-6 Taylor polynomial; relative error below 3e-7 on [-87, 0] (checked in a
/// test against `libm::expf`), clamped to `e^-87` below.
#[inline(always)]
pub(crate) fn exp_neg(x: f32) -> f32 {
    let x = x.clamp(-87.0, 0.0);
    // Round x·log2(e) to the nearest integer without `as i32` (saturating casts block
    // vectorisation): adding 1.5·2^23 leaves the integer in the mantissa.
    let t = x * core::f32::consts::LOG2_E;
    let kf = (t + 12_582_912.0) - 12_582_912.0;
    // Cody–Waite split of ln 2 keeps r exact to ~1 ulp.
    let r = x - kf * 0.693_359_4 + kf * 2.121_944_4e-4;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // 2^kf by building the exponent field: kf + 127 in [1, 127] sits in the low mantissa
    // bits of (kf + 127 + 2^23).
    let biased = (kf + (127.0 + 8_388_608.0)).to_bits() & 0x007F_FFFF;
    p * f32::from_bits(biased << 23)
}

/// Softmax of the `scale`d scores per lane of a `[n][BLOCK]` buffer, in place.
pub(crate) fn softmax_lanes(s: &mut [f32], n: usize) {
    let s = &mut s[..n * BLOCK];
    let mut max = [f32::NEG_INFINITY; BLOCK];
    for row in s.chunks_exact(BLOCK) {
        for p in 0..BLOCK {
            max[p] = max[p].max(row[p]);
        }
    }
    let mut sum = [0f32; BLOCK];
    for row in s.chunks_exact_mut(BLOCK) {
        for p in 0..BLOCK {
            let e = exp_neg(row[p] - max[p]);
            row[p] = e;
            sum[p] += e;
        }
    }
    let mut inv = [0f32; BLOCK];
    for p in 0..BLOCK {
        inv[p] = 1.0 / sum[p];
    }
    for row in s.chunks_exact_mut(BLOCK) {
        for p in 0..BLOCK {
            row[p] *= inv[p];
        }
    }
}

/// Index of the largest score per lane (first one on ties; NaN never wins).
pub(crate) fn argmax_lanes(s: &[f32], n: usize, out: &mut [u16; BLOCK]) {
    let mut best = [f32::NEG_INFINITY; BLOCK];
    let mut idx = [0u16; BLOCK];
    for (k, row) in s[..n * BLOCK].chunks_exact(BLOCK).enumerate() {
        for p in 0..BLOCK {
            let better = row[p] > best[p];
            best[p] = if better { row[p] } else { best[p] };
            idx[p] = if better { k as u16 } else { idx[p] };
        }
    }
    *out = idx;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_neg_relative_error_below_3e7() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x <= 0.0 {
            let want = libm::exp(x as f64);
            let got = exp_neg(x) as f64;
            worst = worst.max(((got - want) / want).abs());
            x += 0.000_73;
        }
        assert!(worst < 3e-7, "{worst}");
        assert_eq!(exp_neg(0.0), 1.0);
        assert!(exp_neg(-1e9) > 0.0 && exp_neg(-1e9) < 2e-38);
    }

    #[test]
    fn softmax_and_argmax_per_lane() {
        let n = 3;
        let mut s = [0f32; 3 * BLOCK];
        for p in 0..BLOCK {
            s[p] = p as f32;
            s[BLOCK + p] = 5.0;
            s[2 * BLOCK + p] = -(p as f32);
        }
        let mut idx = [0u16; BLOCK];
        argmax_lanes(&s, n, &mut idx);
        for (p, &i) in idx.iter().enumerate() {
            // Lane 5 ties codes 0 and 1: the first wins.
            assert_eq!(i, if p >= 5 { 0 } else { 1 }, "lane {p}");
        }
        softmax_lanes(&mut s, n);
        for p in 0..BLOCK {
            let z = libm::exp(p as f64) + libm::exp(5.0) + libm::exp(-(p as f64));
            assert!((s[BLOCK + p] as f64 - libm::exp(5.0) / z).abs() < 1e-6);
            let sum: f32 = (0..n).map(|k| s[k * BLOCK + p]).sum();
            assert!((sum - 1.0).abs() < 1e-6);
        }
    }
}
