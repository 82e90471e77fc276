//! Projection of 3D Gaussians to screen-space ellipses with opacity-aware culling, and its
//! VJP back to means, quaternions and scales.

use super::camera_math::{
    covariance, covariance_vjp, matmul, matvec, matvec_t, quat_to_rotmat, quat_to_rotmat_vjp,
    transpose, CameraModel, Mat3,
};
use super::Real;
use crate::raster::{ALPHA_MIN, COV2D_BLUR, FAR_PLANE, FOV_MARGIN, NEAR_PLANE, TILE_SIZE};
use rayon::prelude::*;

/// One projected Gaussian. A culled Gaussian has `radius == [0, 0]` and zeros elsewhere.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Splat<T> {
    /// Screen-space centre, pixels.
    pub mean2d: [T; 2],
    /// Inverse 2D covariance `[[a, b], [b, c]]` as `(a, b, c)`, 1/pixels².
    pub conic: [T; 3],
    /// Camera-space depth `z`, world units.
    pub depth: T,
    /// Opacity in `[0, 1]` (the input, passed through for the rasterizer).
    pub opacity: T,
    /// Half extents of the screen rectangle outside which alpha < 1/255, whole pixels.
    pub radius: [i32; 2],
}

impl<T: Real> Splat<T> {
    /// False for a culled Gaussian.
    #[inline]
    pub fn visible(&self) -> bool {
        self.radius[0] > 0 && self.radius[1] > 0
    }

    /// Tile rectangle `[x0, x1) × [y0, y1)` the splat touches on a `tiles_x × tiles_y` grid.
    pub fn tile_rect(&self, tiles_x: u32, tiles_y: u32) -> [u32; 4] {
        if !self.visible() {
            return [0; 4];
        }
        let ts = T::c(TILE_SIZE as f64);
        let clampt = |v: T, hi: u32| -> u32 {
            let v = v.to_f64();
            if v <= 0.0 {
                0
            } else if v >= hi as f64 {
                hi
            } else {
                v as u32
            }
        };
        let (mx, my) = (self.mean2d[0], self.mean2d[1]);
        let (rx, ry) = (T::c(self.radius[0] as f64), T::c(self.radius[1] as f64));
        [
            clampt(((mx - rx) / ts).floor(), tiles_x),
            clampt(((mx + rx) / ts).ceil(), tiles_x),
            clampt(((my - ry) / ts).floor(), tiles_y),
            clampt(((my + ry) / ts).ceil(), tiles_y),
        ]
    }
}

/// Limits of `x/z` (negative side, positive side) and `y/z` for the Jacobian's clamp.
#[inline]
fn fov_limits<T: Real>(cam: &CameraModel<T>) -> [T; 4] {
    let (w, h) = (T::c(cam.width as f64), T::c(cam.height as f64));
    let m = T::c(FOV_MARGIN as f64);
    let tanx = T::c(0.5) * w / cam.fx;
    let tany = T::c(0.5) * h / cam.fy;
    [
        cam.cx / cam.fx + m * tanx,
        (w - cam.cx) / cam.fx + m * tanx,
        cam.cy / cam.fy + m * tany,
        (h - cam.cy) / cam.fy + m * tany,
    ]
}

/// Projects one Gaussian (`scale` linear, `opacity` in [0,1]). Non-finite or degenerate
/// inputs, depth outside `[NEAR_PLANE, FAR_PLANE]`, opacity below 1/255 and splats wholly
/// off-screen give a culled (default) splat.
pub fn project_one<T: Real>(
    cam: &CameraModel<T>,
    mean: [T; 3],
    quat: [T; 4],
    scale: [T; 3],
    opacity: T,
) -> Splat<T> {
    let culled = Splat::default();
    if !(mean.iter().all(|v| v.is_finite())
        && scale.iter().all(|v| v.is_finite() && *v >= T::zero())
        && opacity.is_finite())
    {
        return culled;
    }
    if opacity < T::c(ALPHA_MIN as f64) {
        return culled;
    }
    let pc = {
        let p = matvec(&cam.rot, &mean);
        [
            p[0] + cam.trans[0],
            p[1] + cam.trans[1],
            p[2] + cam.trans[2],
        ]
    };
    let z = pc[2];
    if !(z >= T::c(NEAR_PLANE as f64) && z <= T::c(FAR_PLANE as f64)) {
        return culled;
    }
    let Some((r, _, _)) = quat_to_rotmat(quat) else {
        return culled;
    };
    let (sigma, _) = covariance(&r, scale);
    let sc = matmul(&matmul(&cam.rot, &sigma), &transpose(&cam.rot));
    let (j, _) = jacobian(cam, pc);
    let cov = cov2d(&j, &sc);
    let det = cov[0] * cov[2] - cov[1] * cov[1];
    if !(det.is_finite() && det > T::zero()) {
        return culled;
    }
    let conic = [cov[2] / det, -cov[1] / det, cov[0] / det];
    let rz = T::one() / z;
    let mean2d = [cam.fx * pc[0] * rz + cam.cx, cam.fy * pc[1] * rz + cam.cy];
    let extend = (T::c(2.0) * (opacity / T::c(ALPHA_MIN as f64)).ln()).sqrt();
    let rx = (extend * cov[0].sqrt()).ceil();
    let ry = (extend * cov[2].sqrt()).ceil();
    let all_finite = conic.iter().all(|v| v.is_finite())
        && mean2d.iter().all(|v| v.is_finite())
        && rx.is_finite()
        && ry.is_finite();
    if !all_finite || rx <= T::zero() || ry <= T::zero() {
        return culled;
    }
    let (w, h) = (T::c(cam.width as f64), T::c(cam.height as f64));
    if mean2d[0] + rx <= T::zero()
        || mean2d[0] - rx >= w
        || mean2d[1] + ry <= T::zero()
        || mean2d[1] - ry >= h
    {
        return culled;
    }
    // Past the off-screen test the extent may still be huge; a radius beyond the image
    // diagonal covers the same tiles, so it is capped to keep it an i32.
    let cap = T::c(((cam.width + cam.height) as f64 + 2.0 * TILE_SIZE as f64).min(1e9));
    Splat {
        mean2d,
        conic,
        depth: z,
        opacity,
        radius: [rx.min(cap).to_f64() as i32, ry.min(cap).to_f64() as i32],
    }
}

/// `J` (2×3, as rows) at camera-space point `pc`, and whether x/z, y/z were inside the clamp.
#[inline]
fn jacobian<T: Real>(cam: &CameraModel<T>, pc: [T; 3]) -> ([[T; 3]; 2], [bool; 2]) {
    let lim = fov_limits(cam);
    let rz = T::one() / pc[2];
    let xr = pc[0] * rz;
    let yr = pc[1] * rz;
    let ux = xr.max(-lim[0]).min(lim[1]);
    let uy = yr.max(-lim[2]).min(lim[3]);
    let inside = [xr >= -lim[0] && xr <= lim[1], yr >= -lim[2] && yr <= lim[3]];
    let z0 = T::zero();
    (
        [
            [cam.fx * rz, z0, -cam.fx * ux * rz],
            [z0, cam.fy * rz, -cam.fy * uy * rz],
        ],
        inside,
    )
}

/// `J·Σc·Jᵀ + blur·I` as `(xx, xy, yy)`.
#[inline]
fn cov2d<T: Real>(j: &[[T; 3]; 2], sc: &Mat3<T>) -> [T; 3] {
    let mut js = [[T::zero(); 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            js[a][b] = j[a][0] * sc[0][b] + j[a][1] * sc[1][b] + j[a][2] * sc[2][b];
        }
    }
    let d = |a: usize, c: usize| js[a][0] * j[c][0] + js[a][1] * j[c][1] + js[a][2] * j[c][2];
    let blur = T::c(COV2D_BLUR as f64);
    [d(0, 0) + blur, d(0, 1), d(1, 1) + blur]
}

/// Projects every Gaussian in parallel; `scales` linear, `opacities` in [0,1].
pub fn project<T: Real>(
    cam: &CameraModel<T>,
    means: &[[T; 3]],
    quats: &[[T; 4]],
    scales: &[[T; 3]],
    opacities: &[T],
) -> Vec<Splat<T>> {
    (0..means.len())
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| project_one(cam, means[i], quats[i], scales[i], opacities[i]))
        .collect()
}

/// Gradients of the loss with respect to one projected splat's differentiable outputs.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SplatGrad<T> {
    /// ∂L/∂mean2d, per pixel.
    pub mean2d: [T; 2],
    /// ∂L/∂(a, b, c) of the conic.
    pub conic: [T; 3],
    /// ∂L/∂depth.
    pub depth: T,
    /// ∂L/∂opacity.
    pub opacity: T,
}

/// VJP of [`project_one`] for a visible splat: returns (∂L/∂mean, ∂L/∂quat, ∂L/∂scale).
/// The extent is not differentiated (it never changes an image).
pub fn project_one_vjp<T: Real>(
    cam: &CameraModel<T>,
    mean: [T; 3],
    quat: [T; 4],
    scale: [T; 3],
    g: &SplatGrad<T>,
) -> ([T; 3], [T; 4], [T; 3]) {
    let zero3 = [T::zero(); 3];
    let pc = {
        let p = matvec(&cam.rot, &mean);
        [
            p[0] + cam.trans[0],
            p[1] + cam.trans[1],
            p[2] + cam.trans[2],
        ]
    };
    let Some((r, qn, qnorm)) = quat_to_rotmat(quat) else {
        return (zero3, [T::zero(); 4], zero3);
    };
    let (sigma, m) = covariance(&r, scale);
    let sc = matmul(&matmul(&cam.rot, &sigma), &transpose(&cam.rot));
    let (j, inside) = jacobian(cam, pc);
    let cov = cov2d(&j, &sc);
    let det = cov[0] * cov[2] - cov[1] * cov[1];
    let conic = [cov[2] / det, -cov[1] / det, cov[0] / det];

    // conic = cov⁻¹ ⇒ ∂L/∂cov = −C·G·C with G the full-matrix form of ∂L/∂conic.
    let half = T::c(0.5);
    let cm = [[conic[0], conic[1]], [conic[1], conic[2]]];
    let gm = [
        [g.conic[0], half * g.conic[1]],
        [half * g.conic[1], g.conic[2]],
    ];
    let mut cg = [[T::zero(); 2]; 2];
    for a in 0..2 {
        for b in 0..2 {
            cg[a][b] = cm[a][0] * gm[0][b] + cm[a][1] * gm[1][b];
        }
    }
    let mut vcov = [[T::zero(); 2]; 2];
    for a in 0..2 {
        for b in 0..2 {
            vcov[a][b] = -(cg[a][0] * cm[0][b] + cg[a][1] * cm[1][b]);
        }
    }
    // cov = J·Σc·Jᵀ: ∂L/∂Σc = Jᵀ·V·J, ∂L/∂J = 2·V·J·Σc (V, Σc symmetric).
    let mut vj_ = [[T::zero(); 3]; 2]; // V·J
    for a in 0..2 {
        for b in 0..3 {
            vj_[a][b] = vcov[a][0] * j[0][b] + vcov[a][1] * j[1][b];
        }
    }
    let mut v_sc = [[T::zero(); 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            v_sc[a][b] = j[0][a] * vj_[0][b] + j[1][a] * vj_[1][b];
        }
    }
    let two = T::c(2.0);
    let mut v_j = [[T::zero(); 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            v_j[a][b] = two * (vj_[a][0] * sc[0][b] + vj_[a][1] * sc[1][b] + vj_[a][2] * sc[2][b]);
        }
    }
    // Σc = W·Σ·Wᵀ ⇒ ∂L/∂Σ = Wᵀ·∂L/∂Σc·W.
    let v_sigma = matmul(&matmul(&transpose(&cam.rot), &v_sc), &cam.rot);
    let (v_r, v_s) = covariance_vjp(&r, scale, &m, &v_sigma);
    let v_q = quat_to_rotmat_vjp(qn, qnorm, &v_r);

    // Camera-space mean: through mean2d, depth and J.
    let (x, y, z) = (pc[0], pc[1], pc[2]);
    let rz = T::one() / z;
    let rz2 = rz * rz;
    let (fx, fy) = (cam.fx, cam.fy);
    let lim = fov_limits(cam);
    let ux = (x * rz).max(-lim[0]).min(lim[1]);
    let uy = (y * rz).max(-lim[2]).min(lim[3]);
    let mut v_pc = [
        g.mean2d[0] * fx * rz,
        g.mean2d[1] * fy * rz,
        -(g.mean2d[0] * fx * x + g.mean2d[1] * fy * y) * rz2 + g.depth,
    ];
    // J00 = fx/z, J11 = fy/z.
    v_pc[2] -= (v_j[0][0] * fx + v_j[1][1] * fy) * rz2;
    // J02 = −fx·ux/z, J12 = −fy·uy/z, ux = x/z unless clamped.
    v_pc[2] += v_j[0][2] * fx * ux * rz2 + v_j[1][2] * fy * uy * rz2;
    if inside[0] {
        v_pc[0] -= v_j[0][2] * fx * rz2;
        v_pc[2] += v_j[0][2] * fx * x * rz2 * rz;
    }
    if inside[1] {
        v_pc[1] -= v_j[1][2] * fy * rz2;
        v_pc[2] += v_j[1][2] * fy * y * rz2 * rz;
    }
    let v_mean = matvec_t(&cam.rot, &v_pc);
    (v_mean, v_q, v_s)
}
