//! The photometric loss of 3DGS / Scaffold-GS, fused forward + backward on the GPU.
//!
//! # Shapes
//! `rendered`, `target`: `[H][W][3]` f32, row-major interleaved (the rasterizer's colour
//! layout), values ~[0, 1]; `mask` (optional): `[H][W]` f32 in {0, 1}. Outputs:
//! `∂L/∂rendered` `[H][W][3]` f32 and the terms `[L1, SSIM, total]` ([`TERMS_LEN`] f32),
//! both left on the device (no host round trip; [`read_terms`] reads the terms back).
//!
//! # Formulas (as 3DGS's `utils/loss_utils.py`)
//! `L = (1 − λ)·L1 + λ·(1 − SSIM)`, λ = [`DEFAULT_LAMBDA`] = 0.2 unless given.
//! `L1 = mean |x − y|` over the `n = 3·H·W` elements. SSIM per channel with the 11×11
//! window `G = g gᵀ`, `g` the normalised 1-D Gaussian of σ = 1.5 ([`WINDOW`]), zero padding
//! 5 ("same" size): `μ = G*x`, `σx² = G*(x²) − μx²`, `σxy = G*(xy) − μxμy`, `C1 = 0.01²`,
//! `C2 = 0.03²`, `S = (2μxμy + C1)(2σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))`,
//! `SSIM = mean S` over all pixels and channels. `G*` runs as a horizontal then a vertical
//! 11-tap pass (separable; equal to the 2-D window up to rounding).
//!
//! # Gradient
//! With `A1 = 2μxμy + C1`, `A2 = 2σxy + C2`, `B1 = μx² + μy² + C1`, `B2 = σx² + σy² + C2`,
//! `D = B1·B2`, and S a function of `μx`, `Exx = G*(x²)`, `Exy = G*(xy)`:
//! `∂S/∂μx = 2μy(A2 − A1)/D − 2μx·S·(1/B1 − 1/B2)`, `∂S/∂Exx = −S/B2`, `∂S/∂Exy = 2A1/D`.
//! The adjoint of a zero-padded "same" convolution with a symmetric kernel is the same
//! convolution, so `∂L/∂x = k1·sign(x − y) + k2·(G*∂S/∂μx + 2x·G*∂S/∂Exx + y·G*∂S/∂Exy)`
//! with `k1 = (1 − λ)/n`, `k2 = −λ/n` (sign(0) = 0, as torch).
//!
//! # Mask
//! Both images are multiplied by the mask before the loss, so a masked pixel contributes
//! zero L1 error and an SSIM computed on zeros; the means still divide by `n = 3·H·W`
//! (the loss of an image with holes is the loss of the image with the holes black in both).
//! The gradient is `mask · ∂L/∂x'` (zero at masked pixels).
//!
//! # Kernels (workgroups of 256, `gpu::groups_for` grids)
//! The four blur passes run one lane per run of [`BLUR_RUN`] = 8 pixels along the blurred
//! direction: the lane loads the 8 + 10 taps its outputs' windows cover once into
//! registers, then sums each output's 11 taps in the same order as one lane per element
//! would (an out-of-image tap adds an exact zero): 18 instead of 88 loads per map and run.
//! Lavapipe's time follows the number of storage loads: `bench loss` at 320×240 under
//! `GALA_GPU_TRACE=1`, the four passes took 26–40 ms against 49–70 ms one lane per
//! element (docs/gpu.md). `photometric_sum` and `photometric_reduce` are unchanged.
//! 1. `photometric_blur5`: horizontal blur of x, y, x², y², xy → a vec4 map (x, y, x², y²)
//!    and a scalar map (xy). Lavapipe's time follows the number of storage loads: vec4
//!    maps cut passes 2–4 from 55/33/33 loads per element to 22/11/11.
//! 2. `photometric_ssim`: vertical blur → μx, μy, Exx, Eyy, Exy; the map S and the three
//!    partials (a vec4 map).
//! 3. `photometric_blur3`: horizontal blur of the partials (into pass 1's vec4 map).
//! 4. `photometric_grad`: vertical blur and the gradient.
//! 5. `photometric_sum`: [`SUM_LANES`] lanes, lane `l` sums S and |x − y| over elements
//!    `l, l + SUM_LANES, …` in order (no barriers: a workgroup tree reduction with barriers
//!    made pass 2 five times slower on lavapipe).
//! 6. `photometric_reduce`: one workgroup sums the lanes' partials in a fixed order → terms.
//!
//! All sums are in a fixed order (no float atomics): results are bit-reproducible on a
//! device. Scratch: `10·n` f32 (two vec4 maps, two scalar maps) plus `2·SUM_LANES` f32,
//! grow-only
//! ([`PhotometricLoss::prepare`]).
//!
//! # Measured (lavapipe, Mesa 25.0.7, 2-core EPYC shared with other jobs)
//! [`bench`] (forward + backward, best of 5; `gala-train bench loss`): 320×240 GPU 33 ms vs the f32 CPU twin (one thread) 38 ms;
//! 640×480 GPU 130 ms vs 150 ms. History at 320×240: 58 ms with a workgroup tree reduction
//! in pass 2, 39 ms with the barrier-free summing pass, 33 ms with vec4 maps.
//!
//! # Tolerances (tests/train_loss.rs)
//! GPU vs the f32 twin ([`super::reference`], same passes and tap order): terms
//! `|Δ| ≤ 1e-5·max(1, |t|)`; gradient `|Δ| ≤ 1e-4·max|g|` (observed ≤ 3e-6·max|g| on
//! lavapipe up to 333×197). The f64 twin vs central finite differences (step 1e-6):
//! `|Δ| ≤ 1e-6·max|g| + 1e-12` (observed ≤ 2e-7·max|g|); its SSIM equals a direct 2-D
//! 11×11 evaluation to 1e-12. Identical images: L1 = 0, |SSIM − 1| < 1e-6,
//! `|g| ≤ 1e-3·λ/n`.

use super::reference::check_shapes;
use crate::gpu::{self, Buffer, Context, Recorder};
use crate::{Error, Result};

/// 3DGS's SSIM weight λ.
pub const DEFAULT_LAMBDA: f32 = 0.2;

/// Length of the terms buffer: `[L1, SSIM, total]`.
pub const TERMS_LEN: usize = 3;

/// The kernels' 11-tap window (σ = 1.5, normalised in f64, rounded to f32); equal to
/// `reference::window::<f32>()` (checked by a test).
pub const WINDOW: [f32; 11] = [
    0.0010283801,
    0.007598758,
    0.036000773,
    0.10936069,
    0.21300554,
    0.26601171,
    0.21300554,
    0.10936069,
    0.036000773,
    0.007598758,
    0.0010283801,
];

const WG: u32 = 256;

/// Lanes of the summing pass (`LANES` in `shaders/photometric_sum.wgsl`).
pub const SUM_LANES: usize = 4096;

/// Push constants of every photometric kernel (`Params` in
/// `shaders/include/photometric_common.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    width: u32,
    height: u32,
    n: u32,
    flags: u32,
    k1: f32,
    k2: f32,
    lambda: f32,
    m: u32,
}

/// The photometric loss with its device scratch (grow-only, reused across frames).
///
/// Use: [`PhotometricLoss::prepare`] for the frame size (allocates when it grows), then
/// [`PhotometricLoss::record`] into a recorder; after `submit_wait` the gradient and the
/// terms are in the caller's buffers.
pub struct PhotometricLoss {
    /// `[n]` vec4: pass 1's row blurs of (x, y, x², y²), then pass 3's of the partials.
    map4_a: Buffer<[f32; 4]>,
    /// `[n]`: pass 1's row blur of xy.
    map_xy: Buffer<f32>,
    /// `[n]` vec4: pass 2's partials (∂S/∂μx, ∂S/∂E[x²], ∂S/∂E[xy], 0).
    map4_b: Buffer<[f32; 4]>,
    /// `[n]`: the SSIM map.
    map_s: Buffer<f32>,
    /// The summing lanes' partial sums `[SUM_LANES][2]`.
    partials: Buffer<f32>,
    /// A one-element stand-in bound where no mask is given.
    dummy_mask: Buffer<f32>,
    /// Elements the scratch maps hold.
    capacity: usize,
}

/// Pixels per lane of the blur passes (`RUN` in `shaders/include/photometric_common.wgsl`).
const BLUR_RUN: usize = 8;

fn grid(n: usize) -> [u32; 3] {
    gpu::groups_for(n as u32, WG)
}

impl PhotometricLoss {
    /// Empty scratch (one element each); [`Self::prepare`] sizes it.
    pub fn new(ctx: &Context) -> Result<Self> {
        Ok(PhotometricLoss {
            map4_a: ctx.buffer(1)?,
            map_xy: ctx.buffer(1)?,
            map4_b: ctx.buffer(1)?,
            map_s: ctx.buffer(1)?,
            partials: ctx.buffer(2 * SUM_LANES)?,
            dummy_mask: ctx.buffer(1)?,
            capacity: 1,
        })
    }

    /// Grows the scratch to hold a `width × height` frame (by 1.5× when it grows, so a
    /// sequence of slightly larger frames reallocates rarely). Call before recording.
    pub fn prepare(&mut self, ctx: &Context, width: u32, height: u32) -> Result<()> {
        let n = check_shapes(
            usize::MAX,
            usize::MAX,
            None,
            width as usize,
            height as usize,
        )?;
        if n <= self.capacity {
            return Ok(());
        }
        let cap = n.max(self.capacity + self.capacity / 2);
        self.map4_a = ctx.buffer_uninit(cap)?;
        self.map_xy = ctx.buffer_uninit(cap)?;
        self.map4_b = ctx.buffer_uninit(cap)?;
        self.map_s = ctx.buffer_uninit(cap)?;
        self.capacity = cap;
        Ok(())
    }

    /// Elements (`3·W·H`) the scratch currently holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Records the loss of `rendered` against `target` (`[height][width][3]` f32 each,
    /// optional `mask` `[height][width]` in {0, 1}) with SSIM weight `lambda`: writes
    /// `∂L/∂rendered` `[height][width][3]` into `grad_out` and `[L1, SSIM, total]` into
    /// `terms_out[0..3]`. Six dispatches; nothing is read back. Errors (one line) when a
    /// buffer is too short, the frame exceeds what [`Self::prepare`] sized, or `lambda` is
    /// not finite.
    #[allow(clippy::too_many_arguments)]
    pub fn record<'a>(
        &'a self,
        rec: &mut Recorder<'a>,
        rendered: &'a Buffer<f32>,
        target: &'a Buffer<f32>,
        mask: Option<&'a Buffer<f32>>,
        width: u32,
        height: u32,
        lambda: f32,
        grad_out: &'a Buffer<f32>,
        terms_out: &'a Buffer<f32>,
    ) -> Result<()> {
        let n = check_shapes(
            rendered.len(),
            target.len(),
            mask.map(|m| m.len()),
            width as usize,
            height as usize,
        )?;
        if !lambda.is_finite() {
            return Err(Error::invalid("photometric loss: lambda is not finite"));
        }
        if grad_out.len() < n || terms_out.len() < TERMS_LEN {
            return Err(Error::invalid(format!(
                "photometric loss: gradient needs {n} values (got {}), terms {TERMS_LEN} (got {})",
                grad_out.len(),
                terms_out.len()
            )));
        }
        if n > self.capacity {
            return Err(Error::invalid(format!(
                "photometric loss: scratch holds {} values, frame needs {n} (call prepare)",
                self.capacity
            )));
        }
        // The blur passes run one lane per RUN pixels along the blurred direction
        // (`RUN` of `shaders/include/photometric_common.wgsl`): per row and channel
        // (horizontal) or per element column (vertical).
        let (w, h) = (width as usize, height as usize);
        let rows_grid = grid(3 * h * w.div_ceil(BLUR_RUN));
        let cols_grid = grid(3 * w * h.div_ceil(BLUR_RUN));
        let nf = n as f32;
        let p = Params {
            width,
            height,
            n: n as u32,
            flags: mask.is_some() as u32,
            k1: (1.0 - lambda) / nf,
            k2: -lambda / nf,
            lambda,
            m: SUM_LANES as u32,
        };
        let mk = mask.unwrap_or(&self.dummy_mask);
        let (a4, axy, b4, sm) = (&self.map4_a, &self.map_xy, &self.map4_b, &self.map_s);
        let ctx = rec.ctx();

        let k = ctx.kernel::<Params>(gpu::shaders::PHOTOMETRIC_BLUR5, "main", 5)?;
        rec.dispatch(
            &k,
            &[
                rendered.bind(),
                target.bind(),
                mk.bind(),
                a4.bind(),
                axy.bind(),
            ],
            &p,
            rows_grid,
        )?;
        let k = ctx.kernel::<Params>(gpu::shaders::PHOTOMETRIC_SSIM, "main", 4)?;
        rec.dispatch(
            &k,
            &[a4.bind(), axy.bind(), b4.bind(), sm.bind()],
            &p,
            cols_grid,
        )?;
        let k = ctx.kernel::<Params>(gpu::shaders::PHOTOMETRIC_BLUR3, "main", 2)?;
        rec.dispatch(&k, &[b4.bind(), a4.bind()], &p, rows_grid)?;
        let k = ctx.kernel::<Params>(gpu::shaders::PHOTOMETRIC_GRAD, "main", 5)?;
        rec.dispatch(
            &k,
            &[
                a4.bind(),
                rendered.bind(),
                target.bind(),
                mk.bind(),
                grad_out.bind(),
            ],
            &p,
            cols_grid,
        )?;
        let k = ctx.kernel::<Params>(gpu::shaders::PHOTOMETRIC_SUM, "main", 5)?;
        rec.dispatch(
            &k,
            &[
                sm.bind(),
                rendered.bind(),
                target.bind(),
                mk.bind(),
                self.partials.bind(),
            ],
            &p,
            [(SUM_LANES / 64) as u32, 1, 1],
        )?;
        let k = ctx.kernel::<Params>(gpu::shaders::PHOTOMETRIC_REDUCE, "main", 2)?;
        rec.dispatch(&k, &[self.partials.bind(), terms_out.bind()], &p, [1, 1, 1])
    }

    /// One-shot helper: uploads the images (and mask), runs [`Self::record`], and returns
    /// the terms and `∂L/∂rendered` on the host (tests, tools; the trainer records instead).
    #[allow(clippy::too_many_arguments)]
    pub fn compute(
        &mut self,
        ctx: &Context,
        rendered: &[f32],
        target: &[f32],
        mask: Option<&[f32]>,
        width: u32,
        height: u32,
        lambda: f32,
    ) -> Result<(super::LossTerms<f32>, Vec<f32>)> {
        let n = check_shapes(
            rendered.len(),
            target.len(),
            mask.map(|m| m.len()),
            width as usize,
            height as usize,
        )?;
        self.prepare(ctx, width, height)?;
        let rb = ctx.upload(&rendered[..n])?;
        let tb = ctx.upload(&target[..n])?;
        let mb = match mask {
            Some(m) => Some(ctx.upload(&m[..n / 3])?),
            None => None,
        };
        let grad = ctx.buffer_uninit::<f32>(n)?;
        let terms = ctx.buffer_uninit::<f32>(TERMS_LEN)?;
        let mut rec = ctx.record()?;
        self.record(
            &mut rec,
            &rb,
            &tb,
            mb.as_ref(),
            width,
            height,
            lambda,
            &grad,
            &terms,
        )?;
        rec.submit_wait()?;
        Ok((read_terms(ctx, &terms)?, grad.read(ctx)?))
    }
}

/// Reads `[L1, SSIM, total]` back from a terms buffer written by [`PhotometricLoss::record`]
/// (after the recording was submitted).
pub fn read_terms(ctx: &Context, terms: &Buffer<f32>) -> Result<super::LossTerms<f32>> {
    if terms.len() < TERMS_LEN {
        return Err(Error::invalid(
            "photometric loss: terms buffer shorter than 3",
        ));
    }
    let t = terms.read_range(ctx, 0, TERMS_LEN)?;
    Ok(super::LossTerms {
        l1: t[0],
        ssim: t[1],
        total: t[2],
    })
}

/// Timings of [`bench`], milliseconds.
#[derive(Clone, Copy, Debug)]
pub struct BenchResult {
    /// Best wall time of one recorded + submitted forward + backward on the device
    /// (record, submit, wait; images already resident).
    pub gpu_ms: f64,
    /// Best wall time of the f32 CPU twin ([`super::reference::photometric_loss`], one thread).
    pub cpu_ms: f64,
}

/// Times forward + backward on a `width × height` pair of synthetic images, best of
/// `iters` (≥ 1), on the device and with the CPU twin.
pub fn bench(ctx: &Context, width: u32, height: u32, iters: usize) -> Result<BenchResult> {
    let n = check_shapes(
        usize::MAX,
        usize::MAX,
        None,
        width as usize,
        height as usize,
    )?;
    let x: Vec<f32> = (0..n)
        .map(|i| 0.5 + 0.4 * ((i as f32) * 0.37).sin())
        .collect();
    let y: Vec<f32> = (0..n)
        .map(|i| 0.5 + 0.4 * ((i as f32) * 0.37 + 0.3).sin())
        .collect();
    let mut loss = PhotometricLoss::new(ctx)?;
    loss.prepare(ctx, width, height)?;
    let rb = ctx.upload(&x)?;
    let tb = ctx.upload(&y)?;
    let grad = ctx.buffer_uninit::<f32>(n)?;
    let terms = ctx.buffer_uninit::<f32>(TERMS_LEN)?;
    let (mut gpu_ms, mut cpu_ms) = (f64::INFINITY, f64::INFINITY);
    // One warm-up submission (pipeline creation, JIT).
    for it in 0..iters.max(1) + 1 {
        let t0 = std::time::Instant::now();
        let mut rec = ctx.record()?;
        loss.record(
            &mut rec,
            &rb,
            &tb,
            None,
            width,
            height,
            DEFAULT_LAMBDA,
            &grad,
            &terms,
        )?;
        rec.submit_wait()?;
        if it > 0 {
            gpu_ms = gpu_ms.min(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    for _ in 0..iters.max(1) {
        let t0 = std::time::Instant::now();
        let r = super::reference::photometric_loss(
            &x,
            &y,
            None,
            width as usize,
            height as usize,
            DEFAULT_LAMBDA,
        )?;
        std::hint::black_box(r);
        cpu_ms = cpu_ms.min(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok(BenchResult { gpu_ms, cpu_ms })
}
