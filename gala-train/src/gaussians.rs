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
    /// Per Gaussian: does it carry a non-finite value (position, rotation, scale, opacity,
    /// colour or feature) or a degenerate one (a zero quaternion, or a log scale above 80,
    /// whose scale overflows f32 once squared)? Such a Gaussian cannot be drawn.
    pub fn invalid_mask(&self) -> Vec<bool> {
        let (k, d) = (self.sh_coeffs() * 3, self.feature_dim as usize);
        (0..self.len())
            .map(|i| {
                let fin = |v: &[f32]| v.iter().all(|x| x.is_finite());
                let q = self.rotations.get(i).copied().unwrap_or([0.0; 4]);
                let s = self.log_scales.get(i).copied().unwrap_or([f32::NAN; 3]);
                !(fin(&self.means[i])
                    && fin(&q)
                    && fin(&s)
                    && self.opacity_logits.get(i).is_some_and(|o| o.is_finite())
                    && self.sh.get(i * k..(i + 1) * k).is_some_and(fin)
                    && self.features.get(i * d..(i + 1) * d).is_some_and(fin))
                    || q.iter().map(|v| v * v).sum::<f32>() == 0.0
                    || s.iter().any(|v| *v > 80.0)
            })
            .collect()
    }

    /// How many Gaussians [`Gaussians::invalid_mask`] refuses.
    pub fn count_invalid(&self) -> usize {
        self.invalid_mask().iter().filter(|b| **b).count()
    }

    /// The Gaussians without those [`Gaussians::invalid_mask`] refuses, and how many went.
    pub fn without_invalid(&self) -> (Gaussians, usize) {
        let bad = self.invalid_mask();
        let dropped = bad.iter().filter(|b| **b).count();
        if dropped == 0 {
            return (self.clone(), 0);
        }
        let (k, d) = (self.sh_coeffs() * 3, self.feature_dim as usize);
        let mut g = Gaussians {
            sh_degree: self.sh_degree,
            feature_dim: self.feature_dim,
            ..Default::default()
        };
        for (i, _) in bad.iter().enumerate().filter(|(_, b)| !**b) {
            g.means.push(self.means[i]);
            g.rotations.push(self.rotations[i]);
            g.log_scales.push(self.log_scales[i]);
            g.opacity_logits.push(self.opacity_logits[i]);
            g.sh.extend_from_slice(&self.sh[i * k..(i + 1) * k]);
            g.features
                .extend_from_slice(&self.features[i * d..(i + 1) * d]);
        }
        (g, dropped)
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
