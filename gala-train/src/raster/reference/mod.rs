//! The plain-Rust CPU twin of every raster kernel, generic over the scalar: `f32` is what
//! the GPU kernels are compared against, `f64` is what the finite-difference checks of the
//! backward pass use. Multithreaded with rayon (by Gaussian for projection, by tile for
//! compositing).
//!
//! Stages, each with its VJP: [`project`] (3D → screen ellipses, opacity-aware culling),
//! [`sh`] (view-dependent colour), [`bin`] (16×16 tiles, sort by tile then depth),
//! [`forward`] (compositing), [`backward`]. [`render`] and [`render_backward`] chain them
//! for Gaussians in the 3DGS parameterisation (log scales, logit opacity, SH).

pub mod backward;
pub mod bin;
pub mod camera_math;
pub mod forward;
pub mod project;
mod real;
pub mod sh;

pub use backward::{rasterize_backward, OutputGrads, RasterGrads};
pub use bin::{bin, TileBins};
pub use camera_math::CameraModel;
pub use forward::{rasterize, RasterInputs, RenderOutput};
pub use project::{project, project_one, project_one_vjp, Splat, SplatGrad};
pub use real::Real;

use crate::{Camera, Gaussians};
use rayon::prelude::*;

/// Gaussians in the 3DGS parameterisation, in scalar type `T` (see [`Gaussians`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GaussianParams<T> {
    /// Centres `[N][3]`.
    pub means: Vec<[T; 3]>,
    /// Unnormalised `wxyz` quaternions `[N][4]`.
    pub rotations: Vec<[T; 4]>,
    /// Natural-log scales `[N][3]`.
    pub log_scales: Vec<[T; 3]>,
    /// Opacity logits `[N]`.
    pub opacity_logits: Vec<T>,
    /// SH degree 0..=3.
    pub sh_degree: u32,
    /// SH `[N][(deg+1)²][3]`, coefficient-major.
    pub sh: Vec<T>,
    /// Features `[N][feature_dim]`.
    pub features: Vec<T>,
    /// Feature channels D.
    pub feature_dim: usize,
}

impl<T: Real> GaussianParams<T> {
    /// Converts from the host type.
    pub fn from_gaussians(g: &Gaussians) -> Self {
        let c = |x: f32| T::c(x as f64);
        GaussianParams {
            means: g.means.iter().map(|v| v.map(c)).collect(),
            rotations: g.rotations.iter().map(|v| v.map(c)).collect(),
            log_scales: g.log_scales.iter().map(|v| v.map(c)).collect(),
            opacity_logits: g.opacity_logits.iter().map(|&v| c(v)).collect(),
            sh_degree: g.sh_degree,
            sh: g.sh.iter().map(|&v| c(v)).collect(),
            features: g.features.iter().map(|&v| c(v)).collect(),
            feature_dim: g.feature_dim as usize,
        }
    }

    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.means.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }
}

/// Everything the forward pass produced; the backward pass reuses it.
#[derive(Clone, Debug, Default)]
pub struct Forward<T> {
    /// Projected splats `[N]` (culled ones have zero radius).
    pub splats: Vec<Splat<T>>,
    /// Activated RGB colours `[N][3]`.
    pub colors: Vec<T>,
    /// Tile bins.
    pub bins: TileBins,
    /// The images.
    pub output: RenderOutput<T>,
}

#[inline]
fn sigmoid<T: Real>(x: T) -> T {
    T::one() / (T::one() + (-x).exp())
}

/// Renders colour (SH, RGB), features, expected depth and alpha over `background`.
/// Gaussians with any non-finite parameter are culled, never propagated.
pub fn render<T: Real>(
    p: &GaussianParams<T>,
    cam: &CameraModel<T>,
    background: [T; 3],
) -> Forward<T> {
    let n = p.len();
    let d = p.feature_dim;
    let scales: Vec<[T; 3]> = p.log_scales.iter().map(|s| s.map(|v| v.exp())).collect();
    let opac: Vec<T> = p.opacity_logits.iter().map(|&l| sigmoid(l)).collect();
    let mut splats = project(cam, &p.means, &p.rotations, &scales, &opac);
    let colors = sh::colors_from_sh(p.sh_degree, &p.sh, &p.means, cam.center);
    splats
        .par_iter_mut()
        .enumerate()
        .with_min_len(1024)
        .for_each(|(i, s)| {
            let k = sh::num_coeffs(p.sh_degree) * 3;
            let ok = p.log_scales[i].iter().all(|v| v.is_finite())
                && p.opacity_logits[i].is_finite()
                && p.sh[i * k..(i + 1) * k].iter().all(|v| v.is_finite())
                && colors[i * 3..i * 3 + 3].iter().all(|v| v.is_finite())
                && p.features[i * d..(i + 1) * d].iter().all(|v| v.is_finite());
            if !ok {
                *s = Splat::default();
            }
        });
    debug_assert_eq!(colors.len(), n * 3);
    let bins = bin(&splats, cam.width, cam.height);
    let inp = RasterInputs {
        splats: &splats,
        colors: &colors,
        channels: 3,
        features: &p.features,
        feature_dim: d,
        background: &background,
        width: cam.width,
        height: cam.height,
    };
    let output = rasterize(&inp, &bins);
    Forward {
        splats,
        colors,
        bins,
        output,
    }
}

/// Gradients for [`GaussianParams`], plus the densification statistics.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ParamGrads<T> {
    /// ∂L/∂means `[N][3]`.
    pub means: Vec<[T; 3]>,
    /// ∂L/∂rotations (unnormalised quaternions) `[N][4]`.
    pub rotations: Vec<[T; 4]>,
    /// ∂L/∂log-scales `[N][3]`.
    pub log_scales: Vec<[T; 3]>,
    /// ∂L/∂opacity logits `[N]`.
    pub opacity_logits: Vec<T>,
    /// ∂L/∂SH `[N][(deg+1)²][3]`.
    pub sh: Vec<T>,
    /// ∂L/∂features `[N][D]`.
    pub features: Vec<T>,
    /// ∂L/∂mean2d `[N][2]`, pixels (INRIA's densification gradient, in pixel units).
    pub mean2d: Vec<[T; 2]>,
    /// Σ over pixels of |∂L_pixel/∂mean2d| `[N][2]` (gsplat's `absgrad`).
    pub mean2d_abs: Vec<[T; 2]>,
}

/// Backward of [`render`]. `detach_feature_geometry`: the feature loss moves features
/// only (GALA renders instance features on detached geometry).
pub fn render_backward<T: Real>(
    p: &GaussianParams<T>,
    cam: &CameraModel<T>,
    background: [T; 3],
    fwd: &Forward<T>,
    grads: &OutputGrads<'_, T>,
    detach_feature_geometry: bool,
) -> ParamGrads<T> {
    let n = p.len();
    let inp = RasterInputs {
        splats: &fwd.splats,
        colors: &fwd.colors,
        channels: 3,
        features: &p.features,
        feature_dim: p.feature_dim,
        background: &background,
        width: cam.width,
        height: cam.height,
    };
    let rg = rasterize_backward(&inp, &fwd.bins, &fwd.output, grads, detach_feature_geometry);
    type PerGaussian<T> = ([T; 3], [T; 4], [T; 3], T);
    let per: Vec<PerGaussian<T>> = (0..n)
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| {
            let s = &fwd.splats[i];
            if !s.visible() {
                return ([T::zero(); 3], [T::zero(); 4], [T::zero(); 3], T::zero());
            }
            let scale = p.log_scales[i].map(|v| v.exp());
            let (vm, vq, vs) =
                project_one_vjp(cam, p.means[i], p.rotations[i], scale, &rg.splats[i]);
            let o = s.opacity;
            let vl = rg.splats[i].opacity * o * (T::one() - o);
            (
                vm,
                vq,
                [vs[0] * scale[0], vs[1] * scale[1], vs[2] * scale[2]],
                vl,
            )
        })
        .collect();
    let mut means: Vec<[T; 3]> = per.iter().map(|x| x.0).collect();
    let mut v_sh = vec![T::zero(); p.sh.len()];
    sh::colors_from_sh_vjp(
        p.sh_degree,
        &p.sh,
        &p.means,
        cam.center,
        &rg.colors,
        &mut v_sh,
        &mut means,
    );
    ParamGrads {
        means,
        rotations: per.iter().map(|x| x.1).collect(),
        log_scales: per.iter().map(|x| x.2).collect(),
        opacity_logits: per.iter().map(|x| x.3).collect(),
        sh: v_sh,
        features: rg.features,
        mean2d: rg.splats.iter().map(|s| s.mean2d).collect(),
        mean2d_abs: rg.mean2d_abs,
    }
}

/// Renders host [`Gaussians`] through the `f32` reference: the CPU twin of the GPU path.
pub fn render_gaussians(
    g: &Gaussians,
    cam: &Camera,
    background: [f32; 3],
) -> crate::Result<RenderOutput<f32>> {
    g.check()?;
    let p = GaussianParams::<f32>::from_gaussians(g);
    Ok(render(&p, &CameraModel::new(cam), background).output)
}
