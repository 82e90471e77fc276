//! GPU projection + culling (`shaders/project.wgsl`) and its VJP
//! (`shaders/project_backward.wgsl`); CPU twins in [`super::reference::project`] and
//! [`super::reference::sh`].

use super::reference::CameraModel;
use crate::gpu::{self, Buffer, Recorder};
use crate::{Camera, Result};

/// `flags` bit: scales are linear (else natural-log, the 3DGS parameterisation).
pub const LINEAR_SCALES: u32 = 1;
/// `flags` bit: opacities are in [0, 1] (else logits).
pub const LINEAR_OPACITY: u32 = 2;
/// `flags` bit: colours `[N][3]` are given (else SH is evaluated into `colors`).
pub const COLORS_GIVEN: u32 = 4;
/// `flags` bit: features are stored as f16 pairs (`[N][⌈D/2⌉]` u32 words), else f32.
pub const FEATURES_F16: u32 = 8;

/// Push constants shared by the projection kernels (layout of `Params` in the shaders).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ProjectParams {
    /// World→camera rows, `w` = translation.
    pub rot: [[f32; 4]; 3],
    /// Camera centre (world), `w` unused.
    pub center: [f32; 4],
    /// `fx, fy, cx, cy`.
    pub intr: [f32; 4],
    /// Jacobian clamp limits: `x/z ≥ −lim[0]`, `x/z ≤ lim[1]`, `y/z ≥ −lim[2]`, `y/z ≤ lim[3]`.
    pub lim: [f32; 4],
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Number of Gaussians.
    pub n: u32,
    /// SH degree 0..=3 (ignored with [`COLORS_GIVEN`]).
    pub sh_degree: u32,
    /// [`LINEAR_SCALES`] | [`LINEAR_OPACITY`] | [`COLORS_GIVEN`] | [`FEATURES_F16`].
    pub flags: u32,
    /// Feature channels D.
    pub feature_dim: u32,
    /// Floats per Gaussian in the compositor's gradient record (backward only; see
    /// [`super::backward::grad_stride`]).
    pub grad_stride: u32,
    /// Padding to 16 bytes.
    pub pad: u32,
}

impl ProjectParams {
    /// Parameters for `cam` and `n` Gaussians.
    pub fn new(cam: &Camera, n: u32, sh_degree: u32, flags: u32, feature_dim: u32) -> Self {
        let m = CameraModel::<f32>::new(cam);
        let row = |r: usize| [m.rot[r][0], m.rot[r][1], m.rot[r][2], m.trans[r]];
        let (w, h) = (cam.width as f32, cam.height as f32);
        let margin = crate::raster::FOV_MARGIN;
        let tanx = 0.5 * w / m.fx;
        let tany = 0.5 * h / m.fy;
        ProjectParams {
            rot: [row(0), row(1), row(2)],
            center: [m.center[0], m.center[1], m.center[2], 0.0],
            intr: [m.fx, m.fy, m.cx, m.cy],
            lim: [
                m.cx / m.fx + margin * tanx,
                (w - m.cx) / m.fx + margin * tanx,
                m.cy / m.fy + margin * tany,
                (h - m.cy) / m.fy + margin * tany,
            ],
            width: cam.width,
            height: cam.height,
            n,
            sh_degree,
            flags,
            feature_dim,
            grad_stride: 0,
            pad: 0,
        }
    }
}

/// Per-Gaussian inputs of the projection (every buffer at least one element long).
#[derive(Clone, Copy)]
pub struct GaussianBuffers<'a> {
    /// Centres `[N][3]`.
    pub means: &'a Buffer<f32>,
    /// `wxyz` quaternions `[N]`.
    pub quats: &'a Buffer<[f32; 4]>,
    /// Scales `[N][3]`, log or linear per [`LINEAR_SCALES`].
    pub scales: &'a Buffer<f32>,
    /// Opacities `[N]`, logits or linear per [`LINEAR_OPACITY`].
    pub opacities: &'a Buffer<f32>,
    /// SH `[N][(deg+1)²][3]`, or colours `[N][3]` with [`COLORS_GIVEN`].
    pub sh: &'a Buffer<f32>,
    /// Features, f32 bits `[N][D]` or f16 pairs `[N][⌈D/2⌉]` per [`FEATURES_F16`].
    pub features: &'a Buffer<u32>,
}

/// Projected splats (structure of arrays; the binning kernels read the first three).
#[derive(Clone, Copy)]
pub struct SplatBuffers<'a> {
    /// Screen centres `[N]`, pixels.
    pub means2d: &'a Buffer<[f32; 2]>,
    /// Half extents `[N]`, whole pixels; `[0, 0]` = culled.
    pub radii: &'a Buffer<[i32; 2]>,
    /// Camera depths `[N]`.
    pub depths: &'a Buffer<f32>,
    /// Conic `(a, b, c)` and opacity `[N]`.
    pub conic_opacity: &'a Buffer<[f32; 4]>,
    /// RGB `[N][3]` evaluated from SH (untouched with [`COLORS_GIVEN`]).
    pub colors: &'a Buffer<f32>,
}

impl<'a> SplatBuffers<'a> {
    /// The view the binning kernels take.
    pub fn refs(&self) -> super::sort::SplatRefs<'a> {
        super::sort::SplatRefs {
            means2d: self.means2d,
            radii: self.radii,
            depths: self.depths,
        }
    }
}

fn check_gaussians(p: &ProjectParams, g: &GaussianBuffers<'_>) -> Result<()> {
    let n = p.n as usize;
    let k = ((p.sh_degree + 1) * (p.sh_degree + 1)) as usize;
    let sh = if p.flags & COLORS_GIVEN != 0 {
        3
    } else {
        3 * k
    };
    let d = p.feature_dim as usize;
    let fw = if p.flags & FEATURES_F16 != 0 {
        d.div_ceil(2)
    } else {
        d
    };
    if p.sh_degree > 3 || p.feature_dim as usize > crate::raster::MAX_FEATURE_DIM {
        return Err(crate::Error::invalid(
            "projection: SH degree > 3 or too many features",
        ));
    }
    if g.means.len() < n * 3
        || g.quats.len() < n
        || g.scales.len() < n * 3
        || g.opacities.len() < n
        || g.sh.len() < n * sh
        || g.features.len() < n * fw
    {
        return Err(crate::Error::invalid(
            "projection: Gaussian buffers shorter than n",
        ));
    }
    Ok(())
}

/// Records the projection of `p.n` Gaussians.
pub fn record_project<'a>(
    rec: &mut Recorder<'a>,
    p: &ProjectParams,
    g: &GaussianBuffers<'a>,
    out: &SplatBuffers<'a>,
) -> Result<()> {
    check_gaussians(p, g)?;
    let n = p.n as usize;
    if out.means2d.len() < n
        || out.radii.len() < n
        || out.depths.len() < n
        || out.conic_opacity.len() < n
        || (p.flags & COLORS_GIVEN == 0 && out.colors.len() < n * 3)
    {
        return Err(crate::Error::invalid(
            "projection: output buffers shorter than n",
        ));
    }
    let k = rec
        .ctx()
        .kernel::<ProjectParams>(gpu::shaders::PROJECT, "main", 11)?;
    rec.dispatch(
        &k,
        &[
            g.means.bind(),
            g.quats.bind(),
            g.scales.bind(),
            g.opacities.bind(),
            g.sh.bind(),
            g.features.bind(),
            out.means2d.bind(),
            out.radii.bind(),
            out.depths.bind(),
            out.conic_opacity.bind(),
            out.colors.bind(),
        ],
        p,
        gpu::groups_for(p.n, 64),
    )
}

/// Gradients of the Gaussians' parameters written by [`record_project_backward`] (in the
/// parameterisation the flags name; zeros for culled Gaussians).
#[derive(Clone, Copy)]
pub struct GaussianGradBuffers<'a> {
    /// ∂L/∂means `[N][3]`.
    pub means: &'a Buffer<f32>,
    /// ∂L/∂quaternions `[N]`.
    pub quats: &'a Buffer<[f32; 4]>,
    /// ∂L/∂(log-)scales `[N][3]`.
    pub scales: &'a Buffer<f32>,
    /// ∂L/∂opacities (logits unless [`LINEAR_OPACITY`]) `[N]`.
    pub opacities: &'a Buffer<f32>,
    /// ∂L/∂SH `[N][(deg+1)²][3]` (untouched with [`COLORS_GIVEN`]: the colour gradients
    /// are then in the raster gradient record).
    pub sh: &'a Buffer<f32>,
}

/// Records the VJP of the projection (and of SH colour): from the compositor's per-Gaussian
/// gradient record `raster_grads` (`[N][p.grad_stride]`, see [`super::backward`]) to the
/// parameters' gradients. `p` is the forward's [`ProjectParams`] with `grad_stride` set.
pub fn record_project_backward<'a>(
    rec: &mut Recorder<'a>,
    p: &ProjectParams,
    g: &GaussianBuffers<'a>,
    radii: &'a Buffer<[i32; 2]>,
    raster_grads: &'a Buffer<f32>,
    out: &GaussianGradBuffers<'a>,
) -> Result<()> {
    if p.grad_stride < 9 + 3 {
        return Err(crate::Error::invalid(
            "project backward: grad_stride not set",
        ));
    }
    check_gaussians(p, g)?;
    let n = p.n as usize;
    let k = ((p.sh_degree + 1) * (p.sh_degree + 1)) as usize;
    if radii.len() < n
        || raster_grads.len() < n * p.grad_stride as usize
        || out.means.len() < n * 3
        || out.quats.len() < n
        || out.scales.len() < n * 3
        || out.opacities.len() < n
        || (p.flags & COLORS_GIVEN == 0 && out.sh.len() < n * 3 * k)
    {
        return Err(crate::Error::invalid(
            "project backward: buffers shorter than n",
        ));
    }
    let k = rec
        .ctx()
        .kernel::<ProjectParams>(gpu::shaders::PROJECT_BACKWARD, "main", 12)?;
    rec.dispatch(
        &k,
        &[
            g.means.bind(),
            g.quats.bind(),
            g.scales.bind(),
            g.opacities.bind(),
            g.sh.bind(),
            radii.bind(),
            raster_grads.bind(),
            out.means.bind(),
            out.quats.bind(),
            out.scales.bind(),
            out.opacities.bind(),
            out.sh.bind(),
        ],
        p,
        gpu::groups_for(p.n, 64),
    )
}
