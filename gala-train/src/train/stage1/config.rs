//! Stage-1 configuration: one struct that is the CLI flags (`clap::Args`), the saved
//! `RUN/config.json` (serde) and the trainer's input. Defaults are Scaffold-GS's (30k
//! iterations) with GALA's choices (K = 3, 16-d features, λ_ins = 0.001).

use super::anchors::BackgroundDepth;
use super::densify::DensifyParams;

/// Stage-1 (Scaffold-GS + instance field) settings.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, clap::Args)]
#[serde(default)]
pub struct Stage1Config {
    /// Stage-1 iterations (one training view each).
    #[arg(long = "stage1-iters", default_value_t = 30_000)]
    pub iterations: u32,
    /// Voxel size of the anchor grid (default: median nearest-neighbour distance of the points).
    #[arg(long)]
    pub voxel: Option<f32>,
    /// Extra random anchors in the cameras' bounds, as a fraction of the SfM points.
    #[arg(long, default_value_t = 0.0)]
    pub random_anchors: f32,
    /// Extra anchors behind the SfM content on the training cameras' rays through image
    /// regions no SfM point projects into, as a fraction of the SfM points scaled by the
    /// empty fraction of the views (`anchors::background_points`; 0 = off).
    #[arg(long, default_value_t = 2.0)]
    pub background_anchors: f32,
    /// Depth of the background anchors on their rays (`shell`: one sphere around the scene
    /// shared by every view; `slab`: per-camera random depths in [d₉₀, 4·d₉₀]).
    #[arg(long, value_enum, default_value_t = BackgroundDepth::Slab)]
    pub background_depth: BackgroundDepth,
    /// Neural Gaussians per anchor K.
    #[arg(long = "offsets", default_value_t = 3)]
    pub k: usize,
    /// Geometry feature width F.
    #[arg(skip = 16usize)]
    pub feat_dim: usize,
    /// Segmentation feature width S (input of the instance decoder).
    #[arg(skip = 16usize)]
    pub seg_dim: usize,
    /// Instance feature width D (rendered; DESIGN §1: d_ins = 16).
    #[arg(skip = 16usize)]
    pub ins_dim: usize,
    /// Hidden width of the decoder MLPs.
    #[arg(skip = 16usize)]
    pub hidden: usize,
    /// SSIM weight λ in (1 − λ)·L1 + λ·(1 − SSIM).
    #[arg(skip = 0.2f32)]
    pub lambda_dssim: f32,
    /// Weight of the volume regulariser mean(Π scale).
    #[arg(skip = 0.01f32)]
    pub lambda_scale: f32,
    /// Weight of the instance loss.
    #[arg(long, default_value_t = 0.001)]
    pub lambda_ins: f32,
    /// Pixels sampled per step for the instance loss.
    #[arg(skip = 8192u32)]
    pub instance_pixels: u32,
    /// Share the instance loss's pixels equally between the view's masks (default) instead
    /// of drawing them uniformly (`false`: the paper), so every mask weighs the same in the
    /// loss and small objects get instance features of their own
    /// (`train::instance::sample_masked_pixels_balanced`; measured on the demo: 2D mIoU
    /// +0.12, codebook +0.15, 3D +0.15, docs/stage1.md).
    #[arg(long = "instance-mask-balance", default_value_t = true, action = clap::ArgAction::Set)]
    pub instance_mask_balance: bool,
    /// Learning rates (Scaffold-GS; offsets scaled by the scene extent).
    #[command(flatten)]
    #[serde(flatten)]
    pub lr: LearningRates,
    /// Densification timing in iterations of a 30k run; scaled by `iterations / 30000`.
    #[arg(skip = 500u32)]
    pub start_stat: u32,
    /// First growing step (30k-run units).
    #[arg(skip = 1500u32)]
    pub update_from: u32,
    /// Steps between growing (30k-run units).
    #[arg(skip = 100u32)]
    pub update_interval: u32,
    /// Last growing step (30k-run units).
    #[arg(skip = 15_000u32)]
    pub update_until: u32,
    /// Growing/pruning thresholds.
    #[command(flatten)]
    pub densify: DensifyParams,
    /// `fit --ply`: Adam learning rate of the per-Gaussian instance features (3DGS's
    /// colour-feature rate; the features are parameters themselves there).
    #[arg(long = "feature-lr", default_value_t = 0.0025)]
    pub ply_feature_lr: f32,
    /// Steps between checkpoints (0 = only at the end).
    #[arg(long, default_value_t = 1000)]
    pub checkpoint_every: u32,
    /// Steps between log lines / held-out evaluations.
    #[arg(long, default_value_t = 500)]
    pub eval_every: u32,
}

/// Learning rates: `*_init → *_final` exponentially over the run (3DGS's schedule).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, clap::Args)]
#[serde(default)]
pub struct LearningRates {
    /// Offsets, start (× scene extent).
    #[arg(skip = 0.01f32)]
    pub offset_init: f32,
    /// Offsets, end.
    #[arg(skip = 0.0001f32)]
    pub offset_final: f32,
    /// Geometry features.
    #[arg(skip = 0.0075f32)]
    pub feature: f32,
    /// Log-scaling.
    #[arg(skip = 0.007f32)]
    pub scaling: f32,
    /// Opacity MLP, start.
    #[arg(skip = 0.002f32)]
    pub mlp_opacity_init: f32,
    /// Opacity MLP, end.
    #[arg(skip = 0.00002f32)]
    pub mlp_opacity_final: f32,
    /// Covariance MLP (constant in Scaffold-GS).
    #[arg(skip = 0.004f32)]
    pub mlp_cov: f32,
    /// Colour MLP, start.
    #[arg(skip = 0.008f32)]
    pub mlp_color_init: f32,
    /// Colour MLP, end.
    #[arg(skip = 0.00005f32)]
    pub mlp_color_final: f32,
    /// Instance decoder MLP (GALA: 5e-4).
    #[arg(long = "lr-ins-mlp", default_value_t = 5e-4)]
    pub mlp_ins: f32,
    /// Segmentation features f_s (GALA: 5e-5).
    #[arg(long = "lr-seg", default_value_t = 5e-5)]
    pub seg: f32,
}

impl Default for LearningRates {
    fn default() -> Self {
        LearningRates {
            offset_init: 0.01,
            offset_final: 0.0001,
            feature: 0.0075,
            scaling: 0.007,
            mlp_opacity_init: 0.002,
            mlp_opacity_final: 0.00002,
            mlp_cov: 0.004,
            mlp_color_init: 0.008,
            mlp_color_final: 0.00005,
            mlp_ins: 5e-4,
            seg: 5e-5,
        }
    }
}

impl Default for Stage1Config {
    fn default() -> Self {
        Stage1Config {
            iterations: 30_000,
            voxel: None,
            random_anchors: 0.0,
            background_anchors: 2.0,
            background_depth: BackgroundDepth::Slab,
            k: 3,
            feat_dim: 16,
            seg_dim: 16,
            ins_dim: 16,
            hidden: 16,
            lambda_dssim: 0.2,
            lambda_scale: 0.01,
            lambda_ins: 0.001,
            instance_pixels: 8192,
            instance_mask_balance: true,
            lr: LearningRates::default(),
            start_stat: 500,
            update_from: 1500,
            update_interval: 100,
            update_until: 15_000,
            densify: DensifyParams::default(),
            ply_feature_lr: 0.0025,
            checkpoint_every: 1000,
            eval_every: 500,
        }
    }
}

/// The densification timing of a run, in its own iterations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Schedule {
    /// Statistics accumulate from this step.
    pub start_stat: u32,
    /// First refinement.
    pub update_from: u32,
    /// Steps between refinements (the statistics window).
    pub interval: u32,
    /// No refinement after this step.
    pub update_until: u32,
}

impl Stage1Config {
    /// Densification timing scaled from the 30k-iteration defaults to this run's length:
    /// the start of the statistics, the first and the last refinement times
    /// `iterations / 30000`; the interval (the statistics window) likewise but never
    /// shorter than `update_interval` steps.
    ///
    /// Why the floor: growing thresholds each Gaussian's gradient averaged over the
    /// window, and the count rules ask for a share of the window's steps, so a shorter
    /// window averages fewer views and more Gaussians cross the threshold on noise. Scaled
    /// down to 10 steps for a 3k run (the previous rule), the statue grew 15k anchors and
    /// scored 19.5 dB held out; with Scaffold-GS's 100-step window 6.7k and 20.0 dB
    /// (docs/stage1.md).
    pub fn schedule(&self) -> Schedule {
        let f = self.iterations as f64 / 30_000.0;
        let s = |v: u32| (v as f64 * f).round() as u32;
        Schedule {
            start_stat: s(self.start_stat),
            update_from: s(self.update_from),
            interval: s(self.update_interval).max(self.update_interval).max(1),
            update_until: s(self.update_until),
        }
    }

    /// Whether the instance loss runs at all (on views with SAM masks): `λ_ins > 0` and an
    /// instance feature to train.
    pub fn instance_loss_on(&self) -> bool {
        self.lambda_ins > 0.0 && self.ins_dim > 0
    }

    /// Checks ranges (one-line errors).
    pub fn validate(&self) -> crate::Result<()> {
        let bad = |m: String| Err(crate::Error::invalid(m));
        if self.iterations == 0 {
            return bad("--stage1-iters must be at least 1".into());
        }
        if !(self.ply_feature_lr.is_finite() && self.ply_feature_lr > 0.0) {
            return bad(format!(
                "--feature-lr must be positive, got {}",
                self.ply_feature_lr
            ));
        }
        if self.k == 0 || self.k > 64 {
            return bad(format!("--offsets must be in 1..=64, got {}", self.k));
        }
        for (name, v) in [
            ("--random-anchors", self.random_anchors),
            ("--background-anchors", self.background_anchors),
        ] {
            if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                return bad(format!("{name} must be in [0, 100], got {v}"));
            }
        }
        if let Some(v) = self.densify.grad_threshold {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("--grow-grad must be positive and finite, got {v}"));
            }
        }
        if let Some(v) = self.voxel {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("--voxel must be positive and finite, got {v}"));
            }
        }
        if self.ins_dim > crate::raster::MAX_FEATURE_DIM {
            return bad(format!(
                "instance width {} exceeds {}",
                self.ins_dim,
                crate::raster::MAX_FEATURE_DIM
            ));
        }
        for (name, v) in [
            ("lambda_ins", self.lambda_ins),
            ("lambda_dssim", self.lambda_dssim),
            ("lambda_scale", self.lambda_scale),
            ("lr-ins-mlp", self.lr.mlp_ins),
            ("lr-seg", self.lr.seg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("{name} must be finite and ≥ 0, got {v}"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The densification times scale with the run's length; the statistics window does
    /// not shrink below `update_interval` steps (and grows with runs longer than 30k).
    #[test]
    fn schedule_scales_times_but_not_the_window_below_its_floor() {
        let at = |iterations: u32, update_interval: u32| {
            Stage1Config {
                iterations,
                update_interval,
                ..Default::default()
            }
            .schedule()
        };
        let s = at(3000, 100);
        assert_eq!(
            (s.start_stat, s.update_from, s.interval, s.update_until),
            (50, 150, 100, 1500)
        );
        assert_eq!(at(30_000, 100).interval, 100);
        assert_eq!(at(60_000, 100).interval, 200);
        // A smaller configured window is honoured (tests/stage1_fit.rs densifies a
        // 120-step run with it).
        let s = at(120, 10);
        assert_eq!((s.update_from, s.interval), (6, 10));
    }
}
