//! GPU backward compositing (modules `rasterize_backward`, or its compare-and-swap twin
//! `rasterize_backward_cas` on devices without float atomics, both from
//! `shaders/templates/rasterize_backward.wgsl.in`); CPU twin
//! [`super::reference::backward::rasterize_backward`].
//!
//! Output: one gradient record per Gaussian, `[N][grad_stride(C, D)]` floats, accumulated
//! with atomics (zero it first): `mean2d.xy, conic abc, opacity, depth, |mean2d| abs-sum
//! xy, colour[C], feature[D]`, the order of the twin's per-intersection slots.

use super::forward::{ImageBuffers, RasterBuffers, RasterParams, RasterVariant};
use super::project::SplatBuffers;
use crate::gpu::{Buffer, Recorder};
use crate::Result;

/// `flags` bit: a colour loss is present (`grads.color` is read).
pub const HAS_COLOR_GRAD: u32 = 1 << 17;
/// `flags` bit: a feature loss is present.
pub const HAS_FEATURE_GRAD: u32 = 1 << 18;
/// `flags` bit: an expected-depth loss is present.
pub const HAS_DEPTH_GRAD: u32 = 1 << 19;
/// `flags` bit: an alpha loss is present.
pub const HAS_ALPHA_GRAD: u32 = 1 << 20;
/// `flags` bit (stacked backward kernels): run the whole feature pass even when it adds
/// only zeros — no feature gradient given, or the blend-weight recursion of detached
/// features. The step path's baseline variant (issue 9) sets it; the result is the same.
pub const FULL_FEATURE_PASS: u32 = 1 << 21;

/// Offsets into a Gaussian's gradient record.
pub mod slot {
    /// ∂L/∂mean2d x, y.
    pub const MEAN2D: usize = 0;
    /// ∂L/∂conic a, b, c.
    pub const CONIC: usize = 2;
    /// ∂L/∂opacity (linear).
    pub const OPACITY: usize = 5;
    /// ∂L/∂depth.
    pub const DEPTH: usize = 6;
    /// Σ |∂L_pixel/∂mean2d| x, y (densification).
    pub const MEAN2D_ABS: usize = 7;
    /// ∂L/∂colour, C values.
    pub const COLOR: usize = 9;
}

/// Floats per Gaussian in the gradient record for C colour and D feature channels.
pub fn grad_stride(channels: u32, feature_dim: u32) -> u32 {
    9 + channels + feature_dim
}

/// ∂L/∂(rendered images), `[H][W][…]`; which ones are read is set by the `HAS_*` flags
/// (an absent one may be any one-element buffer).
#[derive(Clone, Copy)]
pub struct ImageGradBuffers<'a> {
    /// ∂L/∂colour `[H][W][C]`.
    pub color: &'a Buffer<f32>,
    /// ∂L/∂features `[H][W][D]`.
    pub features: &'a Buffer<f32>,
    /// ∂L/∂expected depth `[H][W]`.
    pub depth: &'a Buffer<f32>,
    /// ∂L/∂alpha `[H][W]`.
    pub alpha: &'a Buffer<f32>,
}

/// Records the backward compositing: adds into `grads` (`[N][grad_stride]`, f32 bits,
/// zeroed by the caller). `p.flags` as in the forward plus `HAS_*` and
/// [`super::forward::DETACH_FEATURE_GEOMETRY`].
pub fn record_backward<'a>(
    rec: &mut Recorder<'a>,
    p: &RasterParams,
    splats: &SplatBuffers<'a>,
    inp: &RasterBuffers<'a>,
    fwd: &ImageBuffers<'a>,
    grads_in: &ImageGradBuffers<'a>,
    grads: &'a Buffer<f32>,
) -> Result<()> {
    let info = rec.ctx().info();
    let (cas, v) = (
        !info.float_atomic_add,
        RasterVariant::backward_for(info, p.flags),
    );
    record_backward_variant(rec, p, splats, inp, fwd, grads_in, grads, cas, v)
}

/// [`record_backward`] with the atomic flavour and the kernel variant chosen by the
/// caller: `cas = true` forces the compare-and-swap kernel (tests run it on devices that
/// have float atomics too).
#[allow(clippy::too_many_arguments)]
pub fn record_backward_variant<'a>(
    rec: &mut Recorder<'a>,
    p: &RasterParams,
    splats: &SplatBuffers<'a>,
    inp: &RasterBuffers<'a>,
    fwd: &ImageBuffers<'a>,
    grads_in: &ImageGradBuffers<'a>,
    grads: &'a Buffer<f32>,
    cas: bool,
    variant: RasterVariant,
) -> Result<()> {
    p.validate()?;
    super::forward::check_images(p, inp, fwd)?;
    let np = p.width as usize * p.height as usize;
    let need = |flag: u32, len: usize, per: usize| p.flags & flag == 0 || len >= np * per;
    if !need(HAS_COLOR_GRAD, grads_in.color.len(), p.channels as usize)
        || !need(
            HAS_FEATURE_GRAD,
            grads_in.features.len(),
            p.feature_dim as usize,
        )
        || !need(HAS_DEPTH_GRAD, grads_in.depth.len(), 1)
        || !need(HAS_ALPHA_GRAD, grads_in.alpha.len(), 1)
    {
        return Err(crate::Error::invalid(
            "rasterizer backward: image gradient buffers shorter than the image",
        ));
    }
    let ctx = rec.ctx();
    if !cas && !ctx.info().float_atomic_add {
        return Err(crate::Error::Gpu(
            "float atomic add is not supported on this device".into(),
        ));
    }
    let spirv = backward_spirv(variant, cas, p.feature_dim)?;
    let k = ctx.kernel::<RasterParams>(spirv, "main", 15)?;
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
            fwd.depth.bind(),
            fwd.final_t.bind(),
            fwd.n_contrib.bind(),
            grads_in.color.bind(),
            grads_in.features.bind(),
            grads_in.depth.bind(),
            grads_in.alpha.bind(),
            grads.bind(),
        ],
        p,
        [p.tiles_x, tiles_y, 1],
    )
}

/// The backward kernel of `variant` for `feature_dim` features, with compare-and-swap
/// atomics when `cas`.
pub fn backward_spirv(
    variant: RasterVariant,
    cas: bool,
    feature_dim: u32,
) -> Result<&'static [u32]> {
    variant.module("backward", if cas { "_cas" } else { "" }, feature_dim)
}
