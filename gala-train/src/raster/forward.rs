//! GPU forward compositing (`shaders/rasterize_forward.wgsl`); CPU twin
//! [`super::reference::forward::rasterize`].

use super::project::SplatBuffers;
use crate::gpu::{self, Buffer, Recorder};
use crate::{Error, Result};

/// Feature counts with kernels specialised at compile time (loops unrolled, arrays in
/// registers; `shaders/raster_templates/gen.py`); other counts use the generic kernels.
pub const FIXED_FEATURE_DIMS: [u32; 2] = [0, 16];

/// The forward kernel for `feature_dim` features.
pub fn forward_spirv(feature_dim: u32) -> &'static [u32] {
    match feature_dim {
        0 => gpu::shaders::RASTERIZE_FORWARD_D0,
        16 => gpu::shaders::RASTERIZE_FORWARD_D16,
        _ => gpu::shaders::RASTERIZE_FORWARD,
    }
}

/// Most colour channels the GPU kernels carry.
pub const MAX_CHANNELS: u32 = 4;

/// Push constants of the compositing kernels (layout of `Params` in the shaders).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RasterParams {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Tiles across.
    pub tiles_x: u32,
    /// Colour channels C ≤ [`MAX_CHANNELS`].
    pub channels: u32,
    /// Feature channels D ≤ [`crate::raster::MAX_FEATURE_DIM`].
    pub feature_dim: u32,
    /// [`super::project::FEATURES_F16`] or 0; bit 16: detach feature geometry (backward).
    pub flags: u32,
    /// Padding.
    pub pad: [u32; 2],
    /// Background colour (first C used); features composite over zero.
    pub background: [f32; 4],
}

/// `flags` bit of [`RasterParams`]: the feature loss moves no geometry (backward only).
pub const DETACH_FEATURE_GEOMETRY: u32 = 1 << 16;

impl RasterParams {
    /// Checks the channel counts.
    pub fn validate(&self) -> Result<()> {
        if self.channels > MAX_CHANNELS
            || self.feature_dim as usize > crate::raster::MAX_FEATURE_DIM
        {
            return Err(Error::invalid(format!(
                "rasterizer carries at most {MAX_CHANNELS} colour and {} feature channels, got {} and {}",
                crate::raster::MAX_FEATURE_DIM,
                self.channels,
                self.feature_dim
            )));
        }
        Ok(())
    }
}

/// What the compositor reads besides the splats.
#[derive(Clone, Copy)]
pub struct RasterBuffers<'a> {
    /// Per tile `[start, end)` into `ids` (`[tiles_y·tiles_x]`).
    pub ranges: &'a Buffer<[u32; 2]>,
    /// Sorted splat ids.
    pub ids: &'a Buffer<u32>,
    /// Colours `[N][C]`.
    pub colors: &'a Buffer<f32>,
    /// Features, f32 bits `[N][D]` or f16 pairs `[N][⌈D/2⌉]`.
    pub features: &'a Buffer<u32>,
}

/// Rendered images (row-major `[H][W][…]`) and the per-pixel state of the backward.
#[derive(Clone, Copy)]
pub struct ImageBuffers<'a> {
    /// `[H][W][C]`.
    pub color: &'a Buffer<f32>,
    /// `[H][W][D]` (at least one element).
    pub features: &'a Buffer<f32>,
    /// Expected depth `[H][W]`.
    pub depth: &'a Buffer<f32>,
    /// Alpha `[H][W]`.
    pub alpha: &'a Buffer<f32>,
    /// Final transmittance `[H][W]`.
    pub final_t: &'a Buffer<f32>,
    /// Per pixel, one past the last composited position in its tile's range `[H][W]`.
    pub n_contrib: &'a Buffer<u32>,
}

/// Checks that the per-pixel and per-tile buffers hold what `p` says (kernels do no bounds
/// checks; per-splat buffers are indexed through the bins and may carry headroom).
pub(crate) fn check_images(
    p: &RasterParams,
    inp: &RasterBuffers<'_>,
    out: &ImageBuffers<'_>,
) -> Result<()> {
    let np = p.width as usize * p.height as usize;
    let tiles = p.tiles_x as usize * p.height.div_ceil(crate::raster::TILE_SIZE) as usize;
    let (c, d) = (p.channels as usize, p.feature_dim as usize);
    let ok = p.tiles_x == p.width.div_ceil(crate::raster::TILE_SIZE)
        && inp.ranges.len() >= tiles
        && out.color.len() >= np * c
        && out.features.len() >= np * d
        && [
            out.depth.len(),
            out.alpha.len(),
            out.final_t.len(),
            out.n_contrib.len(),
        ]
        .iter()
        .all(|&l| l >= np);
    if ok {
        Ok(())
    } else {
        Err(Error::invalid(
            "rasterizer buffers are shorter than the image or tile grid needs",
        ))
    }
}

/// Records the forward compositing of one image.
pub fn record_forward<'a>(
    rec: &mut Recorder<'a>,
    p: &RasterParams,
    splats: &SplatBuffers<'a>,
    inp: &RasterBuffers<'a>,
    out: &ImageBuffers<'a>,
) -> Result<()> {
    p.validate()?;
    check_images(p, inp, out)?;
    let k = rec
        .ctx()
        .kernel::<RasterParams>(forward_spirv(p.feature_dim), "main", 13)?;
    let tiles_y = p.height.div_ceil(crate::raster::TILE_SIZE);
    rec.dispatch(
        &k,
        &[
            inp.ranges.bind(),
            inp.ids.bind(),
            splats.means2d.bind(),
            splats.conic_opacity.bind(),
            splats.depths.bind(),
            inp.colors.bind(),
            inp.features.bind(),
            out.color.bind(),
            out.features.bind(),
            out.depth.bind(),
            out.alpha.bind(),
            out.final_t.bind(),
            out.n_contrib.bind(),
        ],
        p,
        [p.tiles_x, tiles_y, 1],
    )
}
