//! The differentiable Gaussian rasterizer: projection, binning, sort, forward, backward; GPU kernels and their CPU twins.
//!
//! Conventions (gsplat's, see `docs/rasterizer.md`): world→camera view matrices in OpenCV
//! axes, pixel centres at `(i + 0.5, j + 0.5)`, 2D covariance `J·W·Σ·Wᵀ·Jᵀ + 0.3·I`,
//! `alpha = min(0.99, o·exp(−½·dᵀΣ⁻¹d))`, contributions below 1/255 skipped, a pixel stops
//! before the Gaussian that would take its transmittance below 1e-4.

pub mod backward;
pub mod bench;
pub mod depth_bin;
pub mod forward;
pub mod pipeline;
pub mod points;
pub mod project;
pub mod reference;
pub mod sort;

/// Tile edge in pixels; tiles are `TILE_SIZE × TILE_SIZE`.
pub const TILE_SIZE: u32 = 16;
/// Contributions with alpha below this are skipped (and define the culling extent).
pub const ALPHA_MIN: f32 = 1.0 / 255.0;
/// Alpha clamp (INRIA's; what standard PLYs were trained with).
pub const ALPHA_MAX: f32 = 0.99;
/// A pixel stops before the Gaussian that would take its transmittance below this.
pub const T_MIN: f32 = 1e-4;
/// Gaussians with camera-space depth below this are culled.
pub const NEAR_PLANE: f32 = 0.01;
/// Gaussians with camera-space depth above this are culled.
pub const FAR_PLANE: f32 = 1e10;
/// Isotropic screen-space dilation added to every 2D covariance, pixels².
pub const COV2D_BLUR: f32 = 0.3;
/// The projection Jacobian's `x/z`, `y/z` are clamped to the image's extent plus this
/// fraction of the half field of view on each side (1.3× half-FOV for a centred camera).
pub const FOV_MARGIN: f32 = 0.3;
/// Most feature channels one rasterization carries.
pub const MAX_FEATURE_DIM: usize = 32;
