//! CPU twin of the Scaffold-GS decoding kernels (`shaders/scaffold_*.wgsl`), generic over
//! [`Real`]: `f32` to check the GPU, `f64` to be checked by finite differences.
//!
//! Shapes (N anchors, K neural Gaussians each, F geometry-feature width, D instance width):
//! anchors `[N][3]`, offsets `[N][K][3]`, log-scaling `[N][6]`, the covariance MLP's output
//! `cov [N][K][7]`, the instance MLP's output `ins [N][K][D]`; neural Gaussian `g = a·K + k`.

use crate::raster::reference::Real;

/// Sizes of one decoding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DecodeDims {
    /// Anchors N.
    pub n: usize,
    /// Neural Gaussians per anchor K.
    pub k: usize,
    /// Geometry feature width F (the decoder input is `F + 4`).
    pub feat_dim: usize,
    /// Instance feature width D.
    pub ins_dim: usize,
}

impl DecodeDims {
    /// Width of the decoder input `[f_g, direction, distance]`.
    pub fn input_dim(&self) -> usize {
        self.feat_dim + 4
    }
    /// Neural Gaussians N·K.
    pub fn gaussians(&self) -> usize {
        self.n * self.k
    }
}

fn sigmoid<T: Real>(x: T) -> T {
    T::one() / (T::one() + (-x).exp())
}

/// Decoder input per anchor: `[f_g, (a − c)/‖a − c‖, ‖a − c‖]`, `[N][F + 4]`.
pub fn decode_inputs<T: Real>(
    dims: &DecodeDims,
    anchors: &[T],
    feats: &[T],
    center: [T; 3],
) -> Vec<T> {
    let (f, s) = (dims.feat_dim, dims.input_dim());
    let mut out = vec![T::zero(); dims.n * s];
    for a in 0..dims.n {
        out[a * s..a * s + f].copy_from_slice(&feats[a * f..a * f + f]);
        let v = [
            anchors[a * 3] - center[0],
            anchors[a * 3 + 1] - center[1],
            anchors[a * 3 + 2] - center[2],
        ];
        let dist = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        for c in 0..3 {
            out[a * s + f + c] = if dist > T::zero() {
                v[c] / dist
            } else {
                T::zero()
            };
        }
        out[a * s + f + 3] = dist;
    }
    out
}

/// The neural Gaussians the rasterizer reads (linear scales, raw wxyz quaternions).
#[derive(Clone, Debug, PartialEq)]
pub struct Assembled<T> {
    /// Means `[N·K][3]`.
    pub means: Vec<T>,
    /// Linear scales `[N·K][3]`.
    pub scales: Vec<T>,
    /// Quaternions `[N·K][4]`, wxyz, unnormalised.
    pub quats: Vec<T>,
    /// Instance features `[N·K][D]`.
    pub features: Vec<T>,
}

/// `mean = anchor + offset ⊙ e^{ls[0..3]}`, `scale = e^{ls[3..6]} ⊙ σ(cov[0..3])`,
/// `quat = cov[3..7]`, `feature = ins`.
pub fn assemble<T: Real>(
    dims: &DecodeDims,
    anchors: &[T],
    offsets: &[T],
    log_scaling: &[T],
    cov: &[T],
    ins: &[T],
) -> Assembled<T> {
    let m = dims.gaussians();
    let mut out = Assembled {
        means: vec![T::zero(); m * 3],
        scales: vec![T::zero(); m * 3],
        quats: vec![T::zero(); m * 4],
        features: ins[..m * dims.ins_dim].to_vec(),
    };
    for a in 0..dims.n {
        for k in 0..dims.k {
            let g = a * dims.k + k;
            for c in 0..3 {
                out.means[g * 3 + c] =
                    anchors[a * 3 + c] + offsets[g * 3 + c] * log_scaling[a * 6 + c].exp();
                out.scales[g * 3 + c] = log_scaling[a * 6 + 3 + c].exp() * sigmoid(cov[g * 7 + c]);
            }
            out.quats[g * 4..g * 4 + 4].copy_from_slice(&cov[g * 7 + 3..g * 7 + 7]);
        }
    }
    out
}

/// Gradients of [`assemble`]'s inputs (and the MLP outputs the rasterizer reads directly).
#[derive(Clone, Debug, PartialEq)]
pub struct AssembleGrads<T> {
    /// ∂L/∂offsets `[N][K][3]`.
    pub offsets: Vec<T>,
    /// ∂L/∂log-scaling `[N][6]`.
    pub log_scaling: Vec<T>,
    /// ∂L/∂cov `[N][K][7]`.
    pub cov: Vec<T>,
    /// ∂L/∂colour `[N·K][3]` (copied from the compositor's record).
    pub color: Vec<T>,
    /// ∂L/∂instance feature `[N·K][D]` (copied from the record).
    pub ins: Vec<T>,
}

/// VJP of [`assemble`] plus the volume regulariser `reg_scale · Σ_{g: opacity_g > 0} Π scale_g`.
/// `record` is the compositor's gradient record `[N·K][stride]` (colour at slot 9, features
/// after it); `g_means`, `g_scales`, `g_quats` the projection's parameter gradients.
#[allow(clippy::too_many_arguments)]
pub fn assemble_backward<T: Real>(
    dims: &DecodeDims,
    offsets: &[T],
    log_scaling: &[T],
    cov: &[T],
    opacity: &[T],
    g_means: &[T],
    g_scales: &[T],
    g_quats: &[T],
    record: &[T],
    stride: usize,
    reg_scale: T,
) -> AssembleGrads<T> {
    let (n, kk, d) = (dims.n, dims.k, dims.ins_dim);
    let m = n * kk;
    let mut out = AssembleGrads {
        offsets: vec![T::zero(); m * 3],
        log_scaling: vec![T::zero(); n * 6],
        cov: vec![T::zero(); m * 7],
        color: vec![T::zero(); m * 3],
        ins: vec![T::zero(); m * d],
    };
    let color_slot = crate::raster::backward::slot::COLOR;
    for a in 0..n {
        let s0: Vec<T> = (0..3).map(|c| log_scaling[a * 6 + c].exp()).collect();
        let s1: Vec<T> = (0..3).map(|c| log_scaling[a * 6 + 3 + c].exp()).collect();
        for k in 0..kk {
            let g = a * kk + k;
            let sg: Vec<T> = (0..3).map(|c| sigmoid(cov[g * 7 + c])).collect();
            let sc: Vec<T> = (0..3).map(|c| s1[c] * sg[c]).collect();
            let mut gs: Vec<T> = (0..3).map(|c| g_scales[g * 3 + c]).collect();
            if opacity[g] > T::zero() {
                gs[0] += reg_scale * sc[1] * sc[2];
                gs[1] += reg_scale * sc[0] * sc[2];
                gs[2] += reg_scale * sc[0] * sc[1];
            }
            for c in 0..3 {
                let gm = g_means[g * 3 + c];
                out.offsets[g * 3 + c] = gm * s0[c];
                out.log_scaling[a * 6 + c] += gm * offsets[g * 3 + c] * s0[c];
                out.cov[g * 7 + c] = gs[c] * s1[c] * sg[c] * (T::one() - sg[c]);
                out.log_scaling[a * 6 + 3 + c] += gs[c] * sc[c];
                out.color[g * 3 + c] = record[g * stride + color_slot + c];
            }
            out.cov[g * 7 + 3..g * 7 + 7].copy_from_slice(&g_quats[g * 4..g * 4 + 4]);
            for j in 0..d {
                out.ins[g * d + j] = record[g * stride + color_slot + 3 + j];
            }
        }
    }
    out
}

/// VJP of [`decode_inputs`] summed over the geometry MLPs: `∂L/∂f_g [N][F]` from their input
/// gradients `[N][F + 4]` each.
pub fn inputs_backward<T: Real>(dims: &DecodeDims, d_inputs: &[&[T]]) -> Vec<T> {
    let (f, s) = (dims.feat_dim, dims.input_dim());
    let mut out = vec![T::zero(); dims.n * f];
    for a in 0..dims.n {
        for j in 0..f {
            let mut v = T::zero();
            for d in d_inputs {
                v += d[a * s + j];
            }
            out[a * f + j] = v;
        }
    }
    out
}

/// Densification statistics of one view (see `shaders/scaffold_stats.wgsl`), accumulated
/// into `grad_accum`/`grad_count` `[N·K]` and `opacity_accum`/`anchor_count` `[N]`; the
/// gradient is read from record slot `slot` (0: ∂L/∂mean2d, 7: its per-pixel |·| sum).
#[allow(clippy::too_many_arguments)]
pub fn accumulate_stats(
    dims: &DecodeDims,
    cam: &crate::Camera,
    anchors: &[f32],
    radii: &[[i32; 2]],
    opacity: &[f32],
    record: &[f32],
    stride: usize,
    slot: usize,
    grad_accum: &mut [f32],
    grad_count: &mut [f32],
    opacity_accum: &mut [f32],
    anchor_count: &mut [f32],
) {
    let m = crate::raster::reference::CameraModel::<f32>::new(cam);
    for a in 0..dims.n {
        let p = [anchors[a * 3], anchors[a * 3 + 1], anchors[a * 3 + 2]];
        let c: Vec<f32> = (0..3)
            .map(|r| m.rot[r][0] * p[0] + m.rot[r][1] * p[1] + m.rot[r][2] * p[2] + m.trans[r])
            .collect();
        if c[2] <= crate::raster::NEAR_PLANE {
            continue;
        }
        let u = m.fx * c[0] / c[2] + m.cx;
        let v = m.fy * c[1] / c[2] + m.cy;
        if !(u >= 0.0 && u < cam.width as f32 && v >= 0.0 && v < cam.height as f32) {
            continue;
        }
        let mut osum = 0.0;
        for k in 0..dims.k {
            let g = a * dims.k + k;
            osum += opacity[g].max(0.0);
            if opacity[g] > 0.0 && (radii[g][0] > 0 || radii[g][1] > 0) {
                let gx = record[g * stride + slot] * 0.5 * cam.width as f32;
                let gy = record[g * stride + slot + 1] * 0.5 * cam.height as f32;
                grad_accum[g] += (gx * gx + gy * gy).sqrt();
                grad_count[g] += 1.0;
            }
        }
        opacity_accum[a] += osum;
        anchor_count[a] += 1.0;
    }
}

/// Frustum culling of anchors (twin of `shaders/scaffold_cull.wgsl`, same operations): the
/// anchors, in ascending order, of which at least one neural Gaussian could pass the
/// projection's culling for `cam` whatever the decoders output. Per Gaussian, mean
/// `m = x + offset ⊙ e^{ls[0..3]}` at camera depth `z` with `NEAR ≤ z ≤ 1e10`, and half
/// extents `r_x = 3.33·√(s²·(f_x/z)²·(1 + (x_c/z)²) + 0.3)·1.001 + 1` (`s = e^{max ls[3..6]}`,
/// the largest linear scale any sigmoid allows; 3.33 ≥ √(2·ln 255), the extent factor at
/// opacity ≤ 1; the projection's clamped Jacobian is never larger), likewise `r_y`: kept
/// when the box `m2d ± r` overlaps the image. The projection draws a Gaussian only inside
/// its own (smaller) box, so a culled anchor cannot contribute to any pixel.
pub fn cull_anchors(
    dims: &DecodeDims,
    cam: &crate::Camera,
    anchors: &[f32],
    offsets: &[f32],
    log_scaling: &[f32],
) -> Vec<u32> {
    const EXTEND: f32 = 3.33;
    let m = crate::raster::reference::CameraModel::<f32>::new(cam);
    let (wf, hf) = (cam.width as f32, cam.height as f32);
    let mut kept = Vec::new();
    for a in 0..dims.n {
        let ls = &log_scaling[a * 6..a * 6 + 6];
        let s0 = [ls[0].exp(), ls[1].exp(), ls[2].exp()];
        let smax = ls[3].max(ls[4]).max(ls[5]).exp();
        let visible = (0..dims.k).any(|k| {
            let g = a * dims.k + k;
            let mean: [f32; 3] =
                std::array::from_fn(|c| anchors[a * 3 + c] + offsets[g * 3 + c] * s0[c]);
            let c: [f32; 3] = std::array::from_fn(|r| {
                m.rot[r][0] * mean[0] + m.rot[r][1] * mean[1] + m.rot[r][2] * mean[2] + m.trans[r]
            });
            if !(c[2] >= crate::raster::NEAR_PLANE && c[2] <= 1e10) {
                return false;
            }
            let rz = 1.0 / c[2];
            let (ux, uy) = (c[0] * rz, c[1] * rz);
            let (jx, jy) = (m.fx * rz, m.fy * rz);
            let s2 = smax * smax;
            let rx = EXTEND * (s2 * (jx * jx) * (1.0 + ux * ux) + 0.3).sqrt() * 1.001 + 1.0;
            let ry = EXTEND * (s2 * (jy * jy) * (1.0 + uy * uy) + 0.3).sqrt() * 1.001 + 1.0;
            let (mx, my) = (m.fx * ux + m.cx, m.fy * uy + m.cy);
            mx + rx > 0.0 && mx - rx < wf && my + ry > 0.0 && my - ry < hf
        });
        if visible {
            kept.push(a as u32);
        }
    }
    kept
}
