//! `fit --ply`: GALA's instance field on a reconstruction the user already has.
//!
//! The geometry and colours of a 3DGS PLY stay frozen; every Gaussian gets a free
//! `d`-dim instance feature, rendered by the rasterizer on that (detached) geometry and
//! trained with the same SAM-mask contrast loss as stage 1 (`train::instance`). Without
//! stage 1's decoder the features are the parameters themselves, so they take a learning
//! rate of the order of 3DGS's colour features (0.0025) rather than Scaffold-GS's 5e-5
//! for the decoder's input.

use crate::gpu::Context;
use crate::raster::pipeline::{GpuRasterizer, GpuScene};
use crate::raster::reference::OutputGrads;
use crate::rng::Rng;
use crate::train::head::Adam;
use crate::train::instance::instance_image_grad;
use crate::train::stage1::trainer::TrainView;
use crate::{Error, Gaussians, Result};

/// Settings of the feature training.
#[derive(Clone, Debug)]
pub struct PlyFeatureConfig {
    /// Feature width d.
    pub dim: u32,
    /// Adam learning rate of the features.
    pub lr: f32,
    /// SAM pixels sampled per step.
    pub pixels: u32,
    /// Share them equally between masks (`Stage1Config::instance_mask_balance`).
    pub mask_balance: bool,
    /// Seed of the initialisation, the view order and the pixel sampler.
    pub seed: u64,
}

/// Trains the features of a frozen reconstruction on the GPU.
pub struct PlyFeatureTrainer {
    gpu: GpuRasterizer,
    scene: GpuScene,
    gaussians: Gaussians,
    adam: Adam,
    cfg: PlyFeatureConfig,
    step: u32,
    order: Vec<usize>,
}

impl PlyFeatureTrainer {
    /// Starts from `g` (its features, if any, are replaced by random unit vectors).
    pub fn new(ctx: Context, mut g: Gaussians, cfg: PlyFeatureConfig) -> Result<Self> {
        if g.is_empty() {
            return Err(Error::invalid("the PLY has no Gaussians"));
        }
        let d = cfg.dim as usize;
        let mut rng = Rng::fork(cfg.seed, 0xf1);
        g.feature_dim = cfg.dim;
        g.features = (0..g.len())
            .flat_map(|_| {
                let v: Vec<f32> = (0..d).map(|_| rng.normal()).collect();
                let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
                v.into_iter().map(move |x| x / n)
            })
            .collect();
        let gpu = GpuRasterizer::new(ctx);
        let scene = gpu.upload(&g)?;
        let adam = Adam::new(g.features.len(), cfg.lr);
        Ok(PlyFeatureTrainer {
            gpu,
            scene,
            gaussians: g,
            adam,
            cfg,
            step: 0,
            order: Vec::new(),
        })
    }

    /// One step on the next training view (a fresh random order every epoch); returns the instance loss (0 for a view
    /// without masks).
    pub fn train_step(&mut self, views: &[TrainView<'_>], background: [f32; 3]) -> Result<f32> {
        if views.is_empty() {
            return Err(Error::invalid("no training views"));
        }
        if self.order.is_empty() {
            let mut rng = Rng::fork(self.cfg.seed, 0x0d ^ self.step as u64);
            self.order = (0..views.len()).collect();
            for i in (1..self.order.len()).rev() {
                self.order.swap(i, rng.below(i + 1));
            }
        }
        let v = views[self.order.pop().unwrap_or(0)];
        self.step += 1;
        let Some(sam) = v.sam else {
            return Ok(0.0);
        };
        let cam = v.camera;
        let d = self.cfg.dim as usize;
        self.gpu.forward(&self.scene, cam, background)?;
        let image = self
            .gpu
            .read_features(cam.width, cam.height, self.cfg.dim)?;
        let mut rng = Rng::fork(self.cfg.seed, 0x1a5 ^ self.step as u64);
        let (loss, dimg) = instance_image_grad(
            &image,
            sam,
            d,
            self.cfg.pixels as usize,
            self.cfg.mask_balance,
            &mut rng,
        );
        if !loss.is_finite() {
            return Err(Error::invalid(format!(
                "fit --ply: the instance loss became {loss} at step {}",
                self.step
            )));
        }
        let grads = OutputGrads {
            color: &[],
            features: &dimg,
            depth: &[],
            alpha: &[],
        };
        let g = self.gpu.backward(&self.scene, &grads, true)?;
        self.adam.step(&mut self.gaussians.features, &g.features);
        self.scene
            .write_features(self.gpu.ctx(), &self.gaussians.features)?;
        Ok(loss)
    }

    /// Steps taken.
    pub fn step(&self) -> u32 {
        self.step
    }

    /// The Gaussians with their current features.
    pub fn gaussians(&self) -> &Gaussians {
        &self.gaussians
    }

    /// The rasterizer and the scene on the device (for renders of the trained field).
    pub fn renderer(&mut self) -> (&mut GpuRasterizer, &GpuScene) {
        (&mut self.gpu, &self.scene)
    }

    /// Gives the Vulkan context back.
    pub fn into_context(self) -> Context {
        self.gpu.into_context()
    }
}
