//! Real spherical harmonics of degree 0–3 (the 3DGS basis and sign convention): view-
//! dependent colour `max(0, 0.5 + Σ_k sh_k·Y_k(dir))` along camera-centre→mean, and its VJP.

use super::Real;
use rayon::prelude::*;

/// `Y_0`.
pub const C0: f64 = 0.282_094_791_773_878_14;
/// Degree-1 constant.
pub const C1: f64 = 0.488_602_511_902_919_9;
/// Degree-2 constants.
pub const C2: [f64; 5] = [
    1.092_548_430_592_079_2,
    -1.092_548_430_592_079_2,
    0.315_391_565_252_520_05,
    -1.092_548_430_592_079_2,
    0.546_274_215_296_039_6,
];
/// Degree-3 constants.
pub const C3: [f64; 7] = [
    -0.590_043_589_926_643_5,
    2.890_611_442_640_554,
    -0.457_045_799_464_465_8,
    0.373_176_332_590_115_4,
    -0.457_045_799_464_465_8,
    1.445_305_721_320_277,
    -0.590_043_589_926_643_5,
];

/// Number of coefficients per channel for `degree`.
#[inline]
pub fn num_coeffs(degree: u32) -> usize {
    ((degree + 1) * (degree + 1)) as usize
}

/// The basis `Y_k(d)` for `k < (degree+1)²` of a unit direction, and optionally its
/// gradient `∂Y_k/∂d` (treating `d` as free, before normalisation).
pub fn basis<T: Real>(degree: u32, d: [T; 3], grad: Option<&mut [[T; 3]; 16]>) -> [T; 16] {
    let c = |x: f64| T::c(x);
    let z0 = T::zero();
    let [x, y, z] = d;
    let mut b = [z0; 16];
    b[0] = c(C0);
    let mut g = [[z0; 3]; 16];
    if degree >= 1 {
        b[1] = -c(C1) * y;
        b[2] = c(C1) * z;
        b[3] = -c(C1) * x;
        g[1] = [z0, -c(C1), z0];
        g[2] = [z0, z0, c(C1)];
        g[3] = [-c(C1), z0, z0];
    }
    if degree >= 2 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        b[4] = c(C2[0]) * x * y;
        b[5] = c(C2[1]) * y * z;
        b[6] = c(C2[2]) * (c(2.0) * zz - xx - yy);
        b[7] = c(C2[3]) * x * z;
        b[8] = c(C2[4]) * (xx - yy);
        g[4] = [c(C2[0]) * y, c(C2[0]) * x, z0];
        g[5] = [z0, c(C2[1]) * z, c(C2[1]) * y];
        g[6] = [
            c(C2[2]) * c(-2.0) * x,
            c(C2[2]) * c(-2.0) * y,
            c(C2[2]) * c(4.0) * z,
        ];
        g[7] = [c(C2[3]) * z, z0, c(C2[3]) * x];
        g[8] = [c(C2[4]) * c(2.0) * x, c(C2[4]) * c(-2.0) * y, z0];
    }
    if degree >= 3 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        let k = |i: usize| c(C3[i]);
        let (n2, n3, n4, n6, n8) = (c(2.0), c(3.0), c(4.0), c(6.0), c(8.0));
        b[9] = k(0) * y * (n3 * xx - yy);
        b[10] = k(1) * x * y * z;
        b[11] = k(2) * y * (n4 * zz - xx - yy);
        b[12] = k(3) * z * (n2 * zz - n3 * xx - n3 * yy);
        b[13] = k(4) * x * (n4 * zz - xx - yy);
        b[14] = k(5) * z * (xx - yy);
        b[15] = k(6) * x * (xx - n3 * yy);
        g[9] = [k(0) * n6 * x * y, k(0) * (n3 * xx - n3 * yy), z0];
        g[10] = [k(1) * y * z, k(1) * x * z, k(1) * x * y];
        g[11] = [
            k(2) * -n2 * x * y,
            k(2) * (n4 * zz - xx - n3 * yy),
            k(2) * n8 * y * z,
        ];
        g[12] = [
            k(3) * -n6 * x * z,
            k(3) * -n6 * y * z,
            k(3) * (n6 * zz - n3 * xx - n3 * yy),
        ];
        g[13] = [
            k(4) * (n4 * zz - n3 * xx - yy),
            k(4) * -n2 * x * y,
            k(4) * n8 * x * z,
        ];
        g[14] = [k(5) * n2 * x * z, k(5) * -n2 * y * z, k(5) * (xx - yy)];
        g[15] = [k(6) * (n3 * xx - n3 * yy), k(6) * -n6 * x * y, z0];
    }
    if let Some(out) = grad {
        *out = g;
    }
    b
}

/// Unit view direction camera-centre → mean and the distance; `None` when they coincide.
#[inline]
pub fn view_dir<T: Real>(mean: [T; 3], center: [T; 3]) -> Option<([T; 3], T)> {
    let v = [
        mean[0] - center[0],
        mean[1] - center[1],
        mean[2] - center[2],
    ];
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if !(n.is_finite() && n > T::c(1e-12)) {
        return None;
    }
    Some(([v[0] / n, v[1] / n, v[2] / n], n))
}

/// RGB colours `[N][3]` from SH `[N][(deg+1)²][3]` (coefficient-major per Gaussian) seen
/// from `center`. A Gaussian at the camera centre gets the DC colour.
pub fn colors_from_sh<T: Real>(degree: u32, sh: &[T], means: &[[T; 3]], center: [T; 3]) -> Vec<T> {
    let k = num_coeffs(degree);
    let mut out = vec![T::zero(); means.len() * 3];
    out.par_chunks_mut(3)
        .zip(means.par_iter())
        .zip(sh.par_chunks(k * 3))
        .with_min_len(1024)
        .for_each(|((o, mean), shn)| {
            let dir = view_dir(*mean, center)
                .map(|d| d.0)
                .unwrap_or([T::zero(); 3]);
            let b = basis(degree, dir, None);
            for (ch, oc) in o.iter_mut().enumerate() {
                let mut acc = T::c(0.5);
                for (kk, bk) in b.iter().enumerate().take(k) {
                    acc += *bk * shn[kk * 3 + ch];
                }
                *oc = acc.max(T::zero());
            }
        });
    out
}

/// VJP of [`colors_from_sh`]: from ∂L/∂colour `[N][3]`, adds ∂L/∂sh into `v_sh` and the
/// gradient through the view direction into `v_means`.
pub fn colors_from_sh_vjp<T: Real>(
    degree: u32,
    sh: &[T],
    means: &[[T; 3]],
    center: [T; 3],
    v_colors: &[T],
    v_sh: &mut [T],
    v_means: &mut [[T; 3]],
) {
    let k = num_coeffs(degree);
    v_sh.par_chunks_mut(k * 3)
        .zip(v_means.par_iter_mut())
        .zip(means.par_iter())
        .zip(sh.par_chunks(k * 3))
        .zip(v_colors.par_chunks(3))
        .with_min_len(1024)
        .for_each(|((((vsh, vmean), mean), shn), vcol)| {
            let vd = view_dir(*mean, center);
            let dir = vd.map(|d| d.0).unwrap_or([T::zero(); 3]);
            let mut g = [[T::zero(); 3]; 16];
            let b = basis(degree, dir, Some(&mut g));
            let mut v_dir = [T::zero(); 3];
            for ch in 0..3 {
                let mut acc = T::c(0.5);
                for (kk, bk) in b.iter().enumerate().take(k) {
                    acc += *bk * shn[kk * 3 + ch];
                }
                let vc = vcol[ch];
                // Clamped channels pass no gradient; culled Gaussians (vc = 0) may hold NaN.
                if acc < T::zero() || vc == T::zero() {
                    continue;
                }
                for kk in 0..k {
                    vsh[kk * 3 + ch] += vc * b[kk];
                    let s = vc * shn[kk * 3 + ch];
                    for a in 0..3 {
                        v_dir[a] += s * g[kk][a];
                    }
                }
            }
            if let (Some((d, len)), true) = (vd, degree > 0) {
                // d = v/|v| ⇒ ∂L/∂v = (g − d·(d·g))/|v|.
                let dot = d[0] * v_dir[0] + d[1] * v_dir[1] + d[2] * v_dir[2];
                for a in 0..3 {
                    vmean[a] += (v_dir[a] - d[a] * dot) / len;
                }
            }
        });
}
