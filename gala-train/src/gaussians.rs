//! A set of 3D Gaussians in the standard 3DGS parameterisation (what PLY files hold).

/// 3D Gaussians, structure of arrays, in the parameterisation 3DGS trains and stores:
/// log scales, logit opacities, unnormalised wxyz quaternions, SH coefficients.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Gaussians {
    /// Centres, world units, `[N][3]`.
    pub means: Vec<[f32; 3]>,
    /// Rotations as quaternions `w, x, y, z` (not necessarily normalised), `[N][4]`.
    pub rotations: Vec<[f32; 4]>,
    /// Natural-log scales, `[N][3]`.
    pub log_scales: Vec<[f32; 3]>,
    /// Opacity logits (`sigmoid` gives opacity), `[N]`.
    pub opacity_logits: Vec<f32>,
    /// SH degree 0..=3.
    pub sh_degree: u32,
    /// SH coefficients, `[N][(deg+1)^2][3]` flattened, coefficient-major per Gaussian:
    /// index `(n * (deg+1)^2 + k) * 3 + c`. `k = 0` is the DC term (`f_dc_*`).
    pub sh: Vec<f32>,
    /// Optional per-Gaussian feature channels (GALA instance features), `[N][feature_dim]`.
    pub features: Vec<f32>,
    /// Number of feature channels per Gaussian (0 when none).
    pub feature_dim: u32,
}

/// The SH degree-0 basis constant: colour = 0.5 + SH_C0 · f_dc.
pub const SH_C0: f32 = 0.282_094_8;

impl Gaussians {
    /// Number of Gaussians.
    pub fn len(&self) -> usize {
        self.means.len()
    }
    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }
    /// Coefficients per colour channel: `(deg+1)^2`.
    pub fn sh_coeffs(&self) -> usize {
        ((self.sh_degree + 1) * (self.sh_degree + 1)) as usize
    }
    /// Checks that all arrays agree in length.
    pub fn check(&self) -> crate::Result<()> {
        let n = self.len();
        let ok = self.rotations.len() == n
            && self.log_scales.len() == n
            && self.opacity_logits.len() == n
            && self.sh_degree <= 3
            && self.sh.len() == n * self.sh_coeffs() * 3
            && self.features.len() == n * self.feature_dim as usize;
        if ok {
            Ok(())
        } else {
            Err(crate::Error::invalid("Gaussian arrays disagree in length"))
        }
    }
    /// Gaussians with degree-0 colour from linear RGB in [0,1]: `f_dc = (rgb − 0.5)/SH_C0`.
    pub fn push_rgb(
        &mut self,
        mean: [f32; 3],
        log_scale: [f32; 3],
        rotation: [f32; 4],
        opacity_logit: f32,
        rgb: [f32; 3],
    ) {
        assert_eq!(self.sh_degree, 0, "push_rgb only for degree-0 sets");
        self.means.push(mean);
        self.log_scales.push(log_scale);
        self.rotations.push(rotation);
        self.opacity_logits.push(opacity_logit);
        self.sh.extend(rgb.iter().map(|c| (c - 0.5) / SH_C0));
    }
}
