//! Front-to-back alpha compositing of C colour and D feature channels, expected depth and
//! alpha over binned splats, tile by tile in parallel.

use super::bin::TileBins;
use super::project::Splat;
use super::Real;
use crate::raster::{ALPHA_MAX, ALPHA_MIN, TILE_SIZE, T_MIN};
use rayon::prelude::*;

/// What the compositor reads, besides the bins.
#[derive(Clone, Copy, Debug)]
pub struct RasterInputs<'a, T> {
    /// Projected splats `[N]`.
    pub splats: &'a [Splat<T>],
    /// Colours `[N][channels]`.
    pub colors: &'a [T],
    /// Colour channels C (3 for RGB).
    pub channels: usize,
    /// Features `[N][feature_dim]` (empty when `feature_dim == 0`).
    pub features: &'a [T],
    /// Feature channels D, at most [`crate::raster::MAX_FEATURE_DIM`].
    pub feature_dim: usize,
    /// Colour behind everything `[channels]`; features composite over zero.
    pub background: &'a [T],
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

/// Rendered images, row-major `[H][W][…]`, and the per-pixel state the backward needs.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RenderOutput<T> {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Colour channels C.
    pub channels: usize,
    /// Feature channels D.
    pub feature_dim: usize,
    /// `Σ wᵢ·cᵢ + T·background`, `[H][W][C]`.
    pub color: Vec<T>,
    /// `Σ wᵢ·fᵢ`, `[H][W][D]`.
    pub features: Vec<T>,
    /// Expected depth `Σ wᵢ·zᵢ / alpha` (0 where alpha is 0), `[H][W]`.
    pub depth: Vec<T>,
    /// `1 − T`, `[H][W]`.
    pub alpha: Vec<T>,
    /// Final transmittance T, `[H][W]`.
    pub final_t: Vec<T>,
    /// Per pixel, one past the position (within its tile's range) of the last splat
    /// composited; the backward walks back from there. `[H][W]`.
    pub n_contrib: Vec<u32>,
}

/// Tile-local copies of the splats of one tile, structure of arrays.
pub(crate) struct TileSplats<T> {
    pub mx: Vec<T>,
    pub my: Vec<T>,
    pub ca: Vec<T>,
    pub cb: Vec<T>,
    pub cc: Vec<T>,
    pub op: Vec<T>,
    /// `ln(o/ALPHA_MIN) + 1e-3`: beyond this σ the alpha is surely below 1/255, so the
    /// `exp` can be skipped without changing any decision (the margin covers rounding).
    pub sig_max: Vec<T>,
    pub z: Vec<T>,
    pub col: Vec<T>,
    pub feat: Vec<T>,
}

impl<T: Real> TileSplats<T> {
    pub fn gather(inp: &RasterInputs<'_, T>, ids: &[u32]) -> Self {
        let (c, d) = (inp.channels, inp.feature_dim);
        let mut t = TileSplats {
            mx: Vec::with_capacity(ids.len()),
            my: Vec::with_capacity(ids.len()),
            ca: Vec::with_capacity(ids.len()),
            cb: Vec::with_capacity(ids.len()),
            cc: Vec::with_capacity(ids.len()),
            op: Vec::with_capacity(ids.len()),
            sig_max: Vec::with_capacity(ids.len()),
            z: Vec::with_capacity(ids.len()),
            col: Vec::with_capacity(ids.len() * c),
            feat: Vec::with_capacity(ids.len() * d),
        };
        for &g in ids {
            let g = g as usize;
            let s = &inp.splats[g];
            t.mx.push(s.mean2d[0]);
            t.my.push(s.mean2d[1]);
            t.ca.push(s.conic[0]);
            t.cb.push(s.conic[1]);
            t.cc.push(s.conic[2]);
            t.op.push(s.opacity);
            t.sig_max
                .push((s.opacity / T::c(ALPHA_MIN as f64)).ln() + T::c(1e-3));
            t.z.push(s.depth);
            t.col.extend_from_slice(&inp.colors[g * c..(g + 1) * c]);
            t.feat.extend_from_slice(&inp.features[g * d..(g + 1) * d]);
        }
        t
    }

    /// Alpha of splat `k` at pixel centre `(px, py)` with the offsets and the Gaussian
    /// falloff, or `None` where it is skipped (the same test forward and backward).
    #[inline(always)]
    pub fn alpha(&self, k: usize, px: T, py: T) -> Option<(T, T, T, T)> {
        let dx = self.mx[k] - px;
        let dy = self.my[k] - py;
        let sigma =
            T::c(0.5) * (self.ca[k] * dx * dx + self.cc[k] * dy * dy) + self.cb[k] * dx * dy;
        if sigma < T::zero() || sigma > self.sig_max[k] {
            return None;
        }
        let g = (-sigma).exp();
        let a = (self.op[k] * g).min(T::c(ALPHA_MAX as f64));
        if a < T::c(ALPHA_MIN as f64) {
            return None;
        }
        Some((a, g, dx, dy))
    }
}

/// The pixels of tile `tile`: `(x0, y0, w, h)`.
#[inline]
pub(crate) fn tile_pixels(
    tile: usize,
    tiles_x: u32,
    width: u32,
    height: u32,
) -> (u32, u32, u32, u32) {
    let tx = tile as u32 % tiles_x;
    let ty = tile as u32 / tiles_x;
    let x0 = tx * TILE_SIZE;
    let y0 = ty * TILE_SIZE;
    (
        x0,
        y0,
        TILE_SIZE.min(width - x0),
        TILE_SIZE.min(height - y0),
    )
}

struct TileOut<T> {
    color: Vec<T>,
    feat: Vec<T>,
    depth: Vec<T>,
    alpha: Vec<T>,
    t: Vec<T>,
    n: Vec<u32>,
}

/// Composites all tiles. Per pixel: `alphaᵢ = min(0.99, oᵢ·exp(−σᵢ))`, skipped below 1/255,
/// stopping before the splat that would take T below 1e-4.
pub fn rasterize<T: Real>(inp: &RasterInputs<'_, T>, bins: &TileBins) -> RenderOutput<T> {
    let (c, d) = (inp.channels, inp.feature_dim);
    let (w, h) = (inp.width, inp.height);
    let n_tiles = (bins.tiles_x * bins.tiles_y) as usize;
    let tiles: Vec<TileOut<T>> = (0..n_tiles)
        .into_par_iter()
        .map(|tile| {
            let [s, e] = bins.tile_ranges[tile];
            let ts = TileSplats::gather(inp, &bins.gaussian_ids[s as usize..e as usize]);
            let (x0, y0, tw, th) = tile_pixels(tile, bins.tiles_x, w, h);
            let np = (tw * th) as usize;
            let mut out = TileOut {
                color: vec![T::zero(); np * c],
                feat: vec![T::zero(); np * d],
                depth: vec![T::zero(); np],
                alpha: vec![T::zero(); np],
                t: vec![T::zero(); np],
                n: vec![0; np],
            };
            let mut acc_c = vec![T::zero(); c];
            let mut acc_f = vec![T::zero(); d];
            for ly in 0..th {
                for lx in 0..tw {
                    let p = (ly * tw + lx) as usize;
                    let px = T::c((x0 + lx) as f64 + 0.5);
                    let py = T::c((y0 + ly) as f64 + 0.5);
                    acc_c.iter_mut().for_each(|v| *v = T::zero());
                    acc_f.iter_mut().for_each(|v| *v = T::zero());
                    let mut acc_z = T::zero();
                    let mut tr = T::one();
                    let mut last = 0u32;
                    for k in 0..ts.mx.len() {
                        let Some((a, _, _, _)) = ts.alpha(k, px, py) else {
                            continue;
                        };
                        let next_t = tr * (T::one() - a);
                        if next_t < T::c(T_MIN as f64) {
                            break;
                        }
                        let wgt = a * tr;
                        for ch in 0..c {
                            acc_c[ch] += wgt * ts.col[k * c + ch];
                        }
                        for ch in 0..d {
                            acc_f[ch] += wgt * ts.feat[k * d + ch];
                        }
                        acc_z += wgt * ts.z[k];
                        tr = next_t;
                        last = k as u32 + 1;
                    }
                    for ch in 0..c {
                        out.color[p * c + ch] = acc_c[ch] + tr * inp.background[ch];
                    }
                    out.feat[p * d..(p + 1) * d].copy_from_slice(&acc_f);
                    let al = T::one() - tr;
                    out.alpha[p] = al;
                    out.depth[p] = if al > T::zero() {
                        acc_z / al
                    } else {
                        T::zero()
                    };
                    out.t[p] = tr;
                    out.n[p] = last;
                }
            }
            out
        })
        .collect();
    let np = (w * h) as usize;
    let mut o = RenderOutput {
        width: w,
        height: h,
        channels: c,
        feature_dim: d,
        color: vec![T::zero(); np * c],
        features: vec![T::zero(); np * d],
        depth: vec![T::zero(); np],
        alpha: vec![T::zero(); np],
        final_t: vec![T::zero(); np],
        n_contrib: vec![0; np],
    };
    for (tile, to) in tiles.iter().enumerate() {
        let (x0, y0, tw, th) = tile_pixels(tile, bins.tiles_x, w, h);
        for ly in 0..th {
            let src = (ly * tw) as usize;
            let dst = ((y0 + ly) * w + x0) as usize;
            let n = tw as usize;
            o.color[dst * c..(dst + n) * c].copy_from_slice(&to.color[src * c..(src + n) * c]);
            o.features[dst * d..(dst + n) * d].copy_from_slice(&to.feat[src * d..(src + n) * d]);
            o.depth[dst..dst + n].copy_from_slice(&to.depth[src..src + n]);
            o.alpha[dst..dst + n].copy_from_slice(&to.alpha[src..src + n]);
            o.final_t[dst..dst + n].copy_from_slice(&to.t[src..src + n]);
            o.n_contrib[dst..dst + n].copy_from_slice(&to.n[src..src + n]);
        }
    }
    o
}
