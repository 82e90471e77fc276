//! Bakes the view-dependent neural Gaussians into one standard 3DGS PLY.
//!
//! Scaffold-GS decodes opacity, colour, scale and rotation per view. For a viewer we decode
//! once per training camera and, per neural Gaussian: mean (view-independent), opacity =
//! mean of the positive tanh outputs over the views (logit stored), scale = mean linear
//! scale (log stored), rotation = mean of the unit quaternions aligned to the first (sign
//! fixed), colour = least-squares SH of degree 1 fitted to the decoded colours over the
//! training directions (a small ridge keeps it defined with few views), instance feature
//! (view-independent). Gaussians whose mean opacity is below 1/255 are dropped.

use super::trainer::{Stage1Trainer, TrainView};
use crate::{Gaussians, Result};

const SH_C1: f64 = 0.488_602_511_902_919_9;

/// Bakes `t` over the cameras of `views`.
pub fn bake(t: &mut Stage1Trainer, views: &[TrainView<'_>]) -> Result<Gaussians> {
    let d = t.config().ins_dim;
    let mut sum_op: Vec<f64> = Vec::new();
    let mut sum_sc: Vec<f64> = Vec::new();
    let mut sum_q: Vec<f64> = Vec::new();
    let mut first_q: Vec<f32> = Vec::new();
    // Normal equations of the degree-1 fit per Gaussian: AᵀA (4×4) and Aᵀc (4×3).
    let mut ata: Vec<[f64; 16]> = Vec::new();
    let mut atc: Vec<[f64; 12]> = Vec::new();
    let mut means = Vec::new();
    let mut feats = Vec::new();
    let mut shown: Vec<f32> = Vec::new();
    for (vi, v) in views.iter().enumerate() {
        let w = t.blend_weights(v.camera)?;
        // The weights' render left this view's decode on the device: read it, not again.
        let (mu, sc, q, op, col, f) = t.read_decoded()?;
        let m = op.len();
        if vi == 0 {
            shown = vec![0.0; m];
            sum_op = vec![0.0; m];
            sum_sc = vec![0.0; m * 3];
            sum_q = vec![0.0; m * 4];
            first_q = q.clone();
            ata = vec![[0.0; 16]; m];
            atc = vec![[0.0; 12]; m];
            means = mu.clone();
            feats = f;
        }
        let c = v.camera.center();
        for g in 0..m {
            shown[g] = shown[g].max(w[g]);
            sum_op[g] += op[g].max(0.0) as f64;
            for j in 0..3 {
                sum_sc[g * 3 + j] += sc[g * 3 + j] as f64;
            }
            let qn = (0..4)
                .map(|j| q[g * 4 + j] * q[g * 4 + j])
                .sum::<f32>()
                .sqrt()
                .max(1e-12);
            let dot: f32 = (0..4).map(|j| q[g * 4 + j] * first_q[g * 4 + j]).sum();
            let s = if dot < 0.0 { -1.0 } else { 1.0 } / qn;
            for j in 0..4 {
                sum_q[g * 4 + j] += (q[g * 4 + j] * s) as f64;
            }
            // 3DGS's SH basis on the direction camera → Gaussian.
            let dir = [mu[g * 3] - c.x, mu[g * 3 + 1] - c.y, mu[g * 3 + 2] - c.z];
            let len = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2])
                .sqrt()
                .max(1e-12);
            let (x, y, z) = (
                (dir[0] / len) as f64,
                (dir[1] / len) as f64,
                (dir[2] / len) as f64,
            );
            let basis = [
                crate::gaussians::SH_C0 as f64,
                -SH_C1 * y,
                SH_C1 * z,
                -SH_C1 * x,
            ];
            for r in 0..4 {
                for cc in 0..4 {
                    ata[g][r * 4 + cc] += basis[r] * basis[cc];
                }
                for ch in 0..3 {
                    atc[g][r * 3 + ch] += basis[r] * (col[g * 3 + ch] as f64 - 0.5);
                }
            }
        }
    }
    let nv = views.len().max(1) as f64;
    let mut out = Gaussians {
        sh_degree: 1,
        feature_dim: d as u32,
        ..Default::default()
    };
    for g in 0..sum_op.len() {
        let o = sum_op[g] / nv;
        if o < 1.0 / 255.0 || shown[g] < 1.0 / 255.0 {
            continue;
        }
        out.means
            .push([means[g * 3], means[g * 3 + 1], means[g * 3 + 2]]);
        let o = o.min(0.999);
        out.opacity_logits.push((o / (1.0 - o)).ln() as f32);
        out.log_scales.push([
            (sum_sc[g * 3] / nv).max(1e-12).ln() as f32,
            (sum_sc[g * 3 + 1] / nv).max(1e-12).ln() as f32,
            (sum_sc[g * 3 + 2] / nv).max(1e-12).ln() as f32,
        ]);
        out.rotations.push([
            sum_q[g * 4] as f32,
            sum_q[g * 4 + 1] as f32,
            sum_q[g * 4 + 2] as f32,
            sum_q[g * 4 + 3] as f32,
        ]);
        let coef = solve4(&ata[g], &atc[g]);
        out.sh.extend(coef.iter().map(|&v| v as f32));
        out.features.extend_from_slice(&feats[g * d..(g + 1) * d]);
    }
    Ok(out)
}

/// Solves `(A + λI) X = B` for a 4×4 `A` and 4×3 `B` (Gaussian elimination with partial
/// pivoting; λ = 1e-3·trace/4 + 1e-9 keeps it well posed). Returns `X` row-major `[4][3]`,
/// the SH layout `[k][c]`.
fn solve4(a: &[f64; 16], b: &[f64; 12]) -> [f64; 12] {
    let tr = (0..4).map(|i| a[i * 5]).sum::<f64>();
    let lam = 1e-3 * tr / 4.0 + 1e-9;
    let mut m = [[0.0f64; 7]; 4];
    for r in 0..4 {
        for c in 0..4 {
            m[r][c] = a[r * 4 + c] + if r == c { lam } else { 0.0 };
        }
        for c in 0..3 {
            m[r][4 + c] = b[r * 3 + c];
        }
    }
    for col in 0..4 {
        let piv = (col..4)
            .max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))
            .unwrap_or(col);
        m.swap(col, piv);
        let p = m[col][col];
        if p.abs() < 1e-300 {
            continue;
        }
        for c in col..7 {
            m[col][c] /= p;
        }
        for r in 0..4 {
            if r != col {
                let f = m[r][col];
                for c in col..7 {
                    m[r][c] -= f * m[col][c];
                }
            }
        }
    }
    let mut x = [0.0; 12];
    for r in 0..4 {
        for c in 0..3 {
            x[r * 3 + c] = m[r][4 + c];
        }
    }
    x
}
