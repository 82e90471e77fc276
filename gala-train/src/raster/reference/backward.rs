//! VJP of the compositor: per-pixel back-to-front walk from the final transmittance,
//! producing per-splat gradients of mean2d, conic, opacity, depth, colour and features.

use super::bin::TileBins;
use super::forward::{tile_pixels, RasterInputs, RenderOutput, TileSplats};
use super::project::SplatGrad;
use super::Real;
use crate::raster::ALPHA_MAX;
use rayon::prelude::*;

/// ∂L/∂(rendered outputs). An empty slice means "no loss on this output".
#[derive(Clone, Copy, Debug)]
pub struct OutputGrads<'a, T> {
    /// ∂L/∂colour `[H][W][C]`.
    pub color: &'a [T],
    /// ∂L/∂features `[H][W][D]`.
    pub features: &'a [T],
    /// ∂L/∂expected depth `[H][W]`.
    pub depth: &'a [T],
    /// ∂L/∂alpha `[H][W]`.
    pub alpha: &'a [T],
}

/// Per-Gaussian gradients of the compositor's inputs.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RasterGrads<T> {
    /// ∂L/∂(mean2d, conic, depth, opacity) per Gaussian `[N]`.
    pub splats: Vec<SplatGrad<T>>,
    /// ∂L/∂colour `[N][C]`.
    pub colors: Vec<T>,
    /// ∂L/∂features `[N][D]`.
    pub features: Vec<T>,
    /// Σ over pixels of |∂L_pixel/∂mean2d| per component (gsplat's `absgrad`), `[N][2]`,
    /// pixel units; the densification statistic.
    pub mean2d_abs: Vec<[T; 2]>,
}

/// Gradient slots per intersection: mean2d(2) conic(3) opacity depth abs(2), then C + D.
const FIXED: usize = 9;
/// Tiles processed between two scatters (bounds the intersection buffers).
const TILE_CHUNK: usize = 64;

/// Backward of [`super::forward::rasterize`]. With `detach_feature_geometry` the feature
/// loss reaches the features only: no splat geometry or opacity gradient comes from it.
pub fn rasterize_backward<T: Real>(
    inp: &RasterInputs<'_, T>,
    bins: &TileBins,
    out: &RenderOutput<T>,
    grads: &OutputGrads<'_, T>,
    detach_feature_geometry: bool,
) -> RasterGrads<T> {
    let (c, d) = (inp.channels, inp.feature_dim);
    let (w, h) = (inp.width, inp.height);
    let n = inp.splats.len();
    let stride = FIXED + c + d;
    let mut res = RasterGrads {
        splats: vec![SplatGrad::default(); n],
        colors: vec![T::zero(); n * c],
        features: vec![T::zero(); n * d],
        mean2d_abs: vec![[T::zero(); 2]; n],
    };
    let n_tiles = (bins.tiles_x * bins.tiles_y) as usize;
    let tiles: Vec<usize> = (0..n_tiles).collect();
    for chunk in tiles.chunks(TILE_CHUNK) {
        let per_tile: Vec<Vec<T>> = chunk
            .par_iter()
            .map(|&tile| {
                let [s, e] = bins.tile_ranges[tile];
                let ts = TileSplats::gather(inp, &bins.gaussian_ids[s as usize..e as usize]);
                let mut g = vec![T::zero(); ts.mx.len() * stride];
                let (x0, y0, tw, th) = tile_pixels(tile, bins.tiles_x, w, h);
                let mut v_c = vec![T::zero(); c];
                let mut v_f = vec![T::zero(); d];
                let mut s_c = vec![T::zero(); c];
                let mut s_f = vec![T::zero(); d];
                for ly in 0..th {
                    for lx in 0..tw {
                        let pix = ((y0 + ly) * w + x0 + lx) as usize;
                        let last = out.n_contrib[pix] as usize;
                        if last == 0 {
                            continue;
                        }
                        let px = T::c((x0 + lx) as f64 + 0.5);
                        let py = T::c((y0 + ly) as f64 + 0.5);
                        let t_final = out.final_t[pix];
                        let al = out.alpha[pix];
                        for ch in 0..c {
                            v_c[ch] = grads.color.get(pix * c + ch).copied().unwrap_or_default();
                            s_c[ch] = t_final * inp.background[ch];
                        }
                        for ch in 0..d {
                            v_f[ch] = grads
                                .features
                                .get(pix * d + ch)
                                .copied()
                                .unwrap_or_default();
                            s_f[ch] = T::zero();
                        }
                        // Expected depth E = D/A: ∂L/∂D = g/A, ∂L/∂A −= g·E/A.
                        let mut v_a = grads.alpha.get(pix).copied().unwrap_or_default();
                        let mut v_dacc = T::zero();
                        if let Some(&ge) = grads.depth.get(pix) {
                            if al > T::zero() {
                                v_dacc = ge / al;
                                v_a -= ge * out.depth[pix] / al;
                            }
                        }
                        let mut s_z = T::zero();
                        let mut tr = t_final;
                        for k in (0..last).rev() {
                            let Some((a, gs, dx, dy)) = ts.alpha(k, px, py) else {
                                continue;
                            };
                            let ra = T::one() / (T::one() - a);
                            tr *= ra;
                            let wgt = a * tr;
                            let gk = &mut g[k * stride..(k + 1) * stride];
                            let mut v_alpha = v_a * t_final * ra;
                            for ch in 0..c {
                                let col = ts.col[k * c + ch];
                                gk[FIXED + ch] += wgt * v_c[ch];
                                v_alpha += (col * tr - s_c[ch] * ra) * v_c[ch];
                                s_c[ch] += wgt * col;
                            }
                            let mut v_alpha_f = T::zero();
                            for ch in 0..d {
                                let f = ts.feat[k * d + ch];
                                gk[FIXED + c + ch] += wgt * v_f[ch];
                                v_alpha_f += (f * tr - s_f[ch] * ra) * v_f[ch];
                                s_f[ch] += wgt * f;
                            }
                            if !detach_feature_geometry {
                                v_alpha += v_alpha_f;
                            }
                            let z = ts.z[k];
                            gk[6] += wgt * v_dacc;
                            v_alpha += (z * tr - s_z * ra) * v_dacc;
                            s_z += wgt * z;
                            let o = ts.op[k];
                            if o * gs <= T::c(ALPHA_MAX as f64) {
                                // alpha = o·exp(−σ)
                                gk[5] += gs * v_alpha;
                                let v_sigma = -o * gs * v_alpha;
                                let half = T::c(0.5);
                                gk[2] += half * dx * dx * v_sigma;
                                gk[3] += dx * dy * v_sigma;
                                gk[4] += half * dy * dy * v_sigma;
                                let gx = (ts.ca[k] * dx + ts.cb[k] * dy) * v_sigma;
                                let gy = (ts.cb[k] * dx + ts.cc[k] * dy) * v_sigma;
                                gk[0] += gx;
                                gk[1] += gy;
                                gk[7] += gx.abs();
                                gk[8] += gy.abs();
                            }
                        }
                    }
                }
                g
            })
            .collect();
        for (&tile, g) in chunk.iter().zip(&per_tile) {
            let [s, e] = bins.tile_ranges[tile];
            for (k, &gid) in bins.gaussian_ids[s as usize..e as usize].iter().enumerate() {
                let gid = gid as usize;
                let gk = &g[k * stride..(k + 1) * stride];
                let sg = &mut res.splats[gid];
                sg.mean2d[0] += gk[0];
                sg.mean2d[1] += gk[1];
                sg.conic[0] += gk[2];
                sg.conic[1] += gk[3];
                sg.conic[2] += gk[4];
                sg.opacity += gk[5];
                sg.depth += gk[6];
                res.mean2d_abs[gid][0] += gk[7];
                res.mean2d_abs[gid][1] += gk[8];
                for ch in 0..c {
                    res.colors[gid * c + ch] += gk[FIXED + ch];
                }
                for ch in 0..d {
                    res.features[gid * d + ch] += gk[FIXED + c + ch];
                }
            }
        }
    }
    res
}
