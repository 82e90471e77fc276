//! CPU twin of the photometric loss (see [`super::photometric`] for the formulas), generic
//! over [`Real`]: `f32` mirrors the GPU kernels pass by pass (same tap order, same
//! separable passes), `f64` is checked against central finite differences.
//!
//! Sums of the terms are accumulated in `f64` whatever `T` is, so the f32 twin's L1 and
//! SSIM are the (nearly) exact means of its f32 per-element values.

use crate::raster::reference::Real;
use crate::{Error, Result};

/// Radius of the SSIM window: 11 taps.
pub const RADIUS: usize = 5;
/// Standard deviation of the SSIM window, pixels.
pub const SIGMA: f64 = 1.5;
/// SSIM's C1 = (0.01·L)², L = 1.
pub const C1: f64 = 0.01 * 0.01;
/// SSIM's C2 = (0.03·L)², L = 1.
pub const C2: f64 = 0.03 * 0.03;

/// The normalised 1-D Gaussian window `[11]` (σ = 1.5), computed in `f64` and converted
/// to `T` (for `f32` exactly [`super::photometric::WINDOW`], the kernels' constants).
pub fn window<T: Real>() -> [T; 11] {
    let g: Vec<f64> = (0..11)
        .map(|k| {
            let d = k as f64 - RADIUS as f64;
            (-(d * d) / (2.0 * SIGMA * SIGMA)).exp()
        })
        .collect();
    let s: f64 = g.iter().sum();
    std::array::from_fn(|k| T::c(g[k] / s))
}

/// The scalar terms of the loss.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossTerms<T> {
    /// Mean |x − y| over the `H·W·3` elements.
    pub l1: T,
    /// Mean SSIM map over the `H·W·3` elements (1 for identical images).
    pub ssim: T,
    /// `(1 − λ)·l1 + λ·(1 − ssim)`.
    pub total: T,
}

/// Checks the shapes shared by the twin and the GPU wrapper: `width, height ≥ 1`,
/// `3·W·H < 2³¹`, images of exactly `3·W·H` values and a mask of `W·H` values.
pub fn check_shapes(
    len_rendered: usize,
    len_target: usize,
    len_mask: Option<usize>,
    width: usize,
    height: usize,
) -> Result<usize> {
    if width == 0 || height == 0 {
        return Err(Error::invalid("photometric loss: empty image"));
    }
    let n = width
        .checked_mul(height)
        .and_then(|p| p.checked_mul(3))
        .filter(|&n| n < (1usize << 31))
        .ok_or_else(|| Error::invalid("photometric loss: image too large"))?;
    if len_rendered < n || len_target < n {
        return Err(Error::invalid(format!(
            "photometric loss: images need {n} values ({width}x{height}x3), got {len_rendered} and {len_target}"
        )));
    }
    if let Some(m) = len_mask {
        if m < n / 3 {
            return Err(Error::invalid(format!(
                "photometric loss: mask needs {} values, got {m}",
                n / 3
            )));
        }
    }
    Ok(n)
}

/// Zero-padded "same" 11-tap blur along rows (`step` = 3) or columns (`step` = 3·W) of
/// `[H][W][3]` maps, taps in the kernels' order.
fn blur<T: Real>(src: &[&[T]], width: usize, height: usize, vertical: bool) -> Vec<Vec<T>> {
    let g = window::<T>();
    let n = width * height * 3;
    let mut out: Vec<Vec<T>> = src.iter().map(|_| vec![T::zero(); n]).collect();
    for i in 0..n {
        let p = i / 3;
        let (row, col) = (p / width, p % width);
        let (pos, len, step) = if vertical {
            (row, height, 3 * width)
        } else {
            (col, width, 3)
        };
        for (m, o) in src.iter().zip(out.iter_mut()) {
            let mut acc = T::zero();
            for (k, &gk) in g.iter().enumerate() {
                let q = pos as isize + k as isize - RADIUS as isize;
                if q >= 0 && (q as usize) < len {
                    let j = (i as isize + (k as isize - RADIUS as isize) * step as isize) as usize;
                    acc += gk * m[j];
                }
            }
            o[i] = acc;
        }
    }
    out
}

/// The loss and `∂L/∂rendered` `[H][W][3]`.
///
/// `rendered`, `target`: `[H][W][3]` row-major interleaved; `mask`: optional `[H][W]` in
/// {0, 1} (both images are multiplied by it first, the gradient is multiplied by it too);
/// `lambda`: SSIM weight (3DGS: 0.2). Errors (one line) on mismatched lengths.
pub fn photometric_loss<T: Real>(
    rendered: &[T],
    target: &[T],
    mask: Option<&[T]>,
    width: usize,
    height: usize,
    lambda: T,
) -> Result<(LossTerms<T>, Vec<T>)> {
    let n = check_shapes(
        rendered.len(),
        target.len(),
        mask.map(|m| m.len()),
        width,
        height,
    )?;
    if !lambda.is_finite() {
        return Err(Error::invalid("photometric loss: lambda is not finite"));
    }
    let mv = |i: usize| mask.map_or(T::one(), |m| m[i / 3]);
    let x: Vec<T> = (0..n).map(|i| rendered[i] * mv(i)).collect();
    let y: Vec<T> = (0..n).map(|i| target[i] * mv(i)).collect();
    let xx: Vec<T> = x.iter().map(|&v| v * v).collect();
    let yy: Vec<T> = y.iter().map(|&v| v * v).collect();
    let xy: Vec<T> = x.iter().zip(&y).map(|(&a, &b)| a * b).collect();
    let h = blur(&[&x, &y, &xx, &yy, &xy], width, height, false);
    let hr: Vec<&[T]> = h.iter().map(|v| v.as_slice()).collect();
    let e = blur(&hr, width, height, true);
    let (c1, c2, two) = (T::c(C1), T::c(C2), T::c(2.0));
    let mut d_mu = vec![T::zero(); n];
    let mut d_xx = vec![T::zero(); n];
    let mut d_xy = vec![T::zero(); n];
    let (mut sum_s, mut sum_a) = (0f64, 0f64);
    for i in 0..n {
        let (mx, my, exx, eyy, exy) = (e[0][i], e[1][i], e[2][i], e[3][i], e[4][i]);
        let mx2 = mx * mx;
        let my2 = my * my;
        let mxy = mx * my;
        let a1 = two * mxy + c1;
        let a2 = two * (exy - mxy) + c2;
        let b1 = mx2 + my2 + c1;
        let b2 = (exx - mx2) + (eyy - my2) + c2;
        let den = b1 * b2;
        let s = (a1 * a2) / den;
        d_mu[i] = (two * my * (a2 - a1)) / den - two * mx * s * (T::one() / b1 - T::one() / b2);
        d_xx[i] = -s / b2;
        d_xy[i] = (two * a1) / den;
        sum_s += s.to_f64();
        sum_a += (x[i] - y[i]).abs().to_f64();
    }
    let hb = blur(&[&d_mu, &d_xx, &d_xy], width, height, false);
    let hbr: Vec<&[T]> = hb.iter().map(|v| v.as_slice()).collect();
    let vb = blur(&hbr, width, height, true);
    let nf = T::c(n as f64);
    let k1 = (T::one() - lambda) / nf;
    let k2 = -lambda / nf;
    let grad = (0..n)
        .map(|i| {
            let d = x[i] - y[i];
            let sg = if d > T::zero() {
                T::one()
            } else if d < T::zero() {
                -T::one()
            } else {
                T::zero()
            };
            mv(i) * (k1 * sg + k2 * (vb[0][i] + two * x[i] * vb[1][i] + y[i] * vb[2][i]))
        })
        .collect();
    let l1 = sum_a / n as f64;
    let ssim = sum_s / n as f64;
    let lam = lambda.to_f64();
    let terms = LossTerms {
        l1: T::c(l1),
        ssim: T::c(ssim),
        total: T::c((1.0 - lam) * l1 + lam * (1.0 - ssim)),
    };
    Ok((terms, grad))
}
