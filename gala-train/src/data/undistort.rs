//! Lens distortion (OpenCV's radial–tangential model) and image undistortion.
//!
//! The model acts on normalised image coordinates `(u, v) = ((x − cx)/fx, (y − cy)/fy)`:
//! with `r² = u² + v²`, `radial = 1 + k1·r² + k2·r⁴ + k3·r⁶ + k4·r⁸`,
//! `u' = u·radial + 2·p1·u·v + p2·(r² + 2u²)`, `v' = v·radial + p1·(r² + 2v²) + 2·p2·u·v`.
//! This covers COLMAP's SIMPLE_RADIAL (`k1`), RADIAL (`k1 k2`) and OPENCV (`k1 k2 p1 p2`),
//! and nerfstudio's OPENCV `transforms.json` (`k1 k2 k3 k4 p1 p2`, `k4` being its r⁸ term).
//!
//! [`undistort_image`] resamples a distorted photo to the pinhole camera with the same
//! `K` and the same size (OpenCV's `undistort` with `newCameraMatrix = K`): every output
//! pixel centre is back-projected with `K`, distorted forward, and the source is sampled
//! bilinearly (clamped to the edge pixels). Output pixels whose distorted position falls
//! outside the source image rectangle `[0, W] × [0, H]` are black and marked invalid.

use crate::Camera;

/// Distortion coefficients of the OpenCV radial–tangential model (all zero = pinhole).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Distortion {
    /// r² coefficient.
    pub k1: f64,
    /// r⁴ coefficient.
    pub k2: f64,
    /// r⁶ coefficient.
    pub k3: f64,
    /// r⁸ coefficient (nerfstudio's `k4`).
    pub k4: f64,
    /// First tangential coefficient.
    pub p1: f64,
    /// Second tangential coefficient.
    pub p2: f64,
}

impl Distortion {
    /// True when every coefficient is zero (the camera is a plain pinhole).
    pub fn is_identity(&self) -> bool {
        [self.k1, self.k2, self.k3, self.k4, self.p1, self.p2]
            .iter()
            .all(|&c| c == 0.0)
    }

    /// True when every coefficient is finite.
    pub fn is_finite(&self) -> bool {
        [self.k1, self.k2, self.k3, self.k4, self.p1, self.p2]
            .iter()
            .all(|c| c.is_finite())
    }

    /// Applies the model to normalised coordinates (undistorted → distorted).
    pub fn distort(&self, u: f64, v: f64) -> (f64, f64) {
        let (uu, vv, uv) = (u * u, v * v, u * v);
        let r2 = uu + vv;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * (self.k3 + r2 * self.k4)));
        (
            u * radial + 2.0 * self.p1 * uv + self.p2 * (r2 + 2.0 * uu),
            v * radial + self.p1 * (r2 + 2.0 * vv) + 2.0 * self.p2 * uv,
        )
    }

    /// Inverts [`Distortion::distort`] by Newton iterations (distorted → undistorted);
    /// `None` when it does not converge (far outside the model's monotonic range).
    pub fn undistort(&self, ud: f64, vd: f64) -> Option<(f64, f64)> {
        let (mut u, mut v) = (ud, vd);
        for _ in 0..50 {
            let (fu, fv) = self.distort(u, v);
            let (eu, ev) = (fu - ud, fv - vd);
            if eu.abs().max(ev.abs()) < 1e-12 {
                return Some((u, v));
            }
            // Numerical Jacobian (the model is smooth; step relative to the scale).
            let h = 1e-7 * (1.0 + u.abs().max(v.abs()));
            let (au, av) = self.distort(u + h, v);
            let (bu, bv) = self.distort(u, v + h);
            let (j00, j10, j01, j11) = ((au - fu) / h, (av - fv) / h, (bu - fu) / h, (bv - fv) / h);
            let det = j00 * j11 - j01 * j10;
            if !det.is_finite() || det.abs() < 1e-12 {
                return None;
            }
            u -= (j11 * eu - j01 * ev) / det;
            v -= (-j10 * eu + j00 * ev) / det;
            if !(u.is_finite() && v.is_finite()) {
                return None;
            }
        }
        let (fu, fv) = self.distort(u, v);
        ((fu - ud).abs().max((fv - vd).abs()) < 1e-9).then_some((u, v))
    }
}

/// Undistorts `rgb` (`[H][W][3]`, the size of `cam`) to the pinhole camera `cam` (same
/// `K`, same size). Returns the new image and the `[H][W]` validity mask (1 = the pixel
/// had a source inside the image). With an identity distortion the image is returned
/// unchanged and every pixel is valid.
pub fn undistort_image(cam: &Camera, d: &Distortion, rgb: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    if d.is_identity() || w == 0 || h == 0 || rgb.len() != w * h * 3 {
        return (rgb.to_vec(), vec![1.0; w * h]);
    }
    let (fx, fy, cx, cy) = (cam.fx as f64, cam.fy as f64, cam.cx as f64, cam.cy as f64);
    let mut out = vec![0f32; w * h * 3];
    let mut valid = vec![0f32; w * h];
    use rayon::prelude::*;
    out.par_chunks_mut(w * 3)
        .zip(valid.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, (orow, vrow))| {
            let v = (y as f64 + 0.5 - cy) / fy;
            for x in 0..w {
                let u = (x as f64 + 0.5 - cx) / fx;
                let (ud, vd) = d.distort(u, v);
                let (sx, sy) = (fx * ud + cx, fy * vd + cy);
                if !(sx >= 0.0 && sy >= 0.0 && sx <= w as f64 && sy <= h as f64) {
                    continue;
                }
                vrow[x] = 1.0;
                // Continuous pixel index (centres at integers), clamped to the edge pixels.
                let fxi = (sx - 0.5).clamp(0.0, (w - 1) as f64);
                let fyi = (sy - 0.5).clamp(0.0, (h - 1) as f64);
                let (x0, y0) = (fxi.floor() as usize, fyi.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                let (ax, ay) = ((fxi - x0 as f64) as f32, (fyi - y0 as f64) as f32);
                for c in 0..3 {
                    let p = |xx: usize, yy: usize| rgb[(yy * w + xx) * 3 + c];
                    let top = p(x0, y0) * (1.0 - ax) + p(x1, y0) * ax;
                    let bot = p(x0, y1) * (1.0 - ax) + p(x1, y1) * ax;
                    orow[x * 3 + c] = top * (1.0 - ay) + bot * ay;
                }
            }
        });
    (out, valid)
}
