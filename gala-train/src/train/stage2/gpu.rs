//! Stage 2's attention head trained on the GPU: forward, exact backward and Adam per step,
//! parameters and Adam moments resident on the device. The CPU twin is
//! [`crate::train::head`] (same flat parameter vector, [`HeadLayout`]); `tests/stage2_gpu.rs`
//! compares every output and gradient with it.
//!
//! # Data path
//! The pixel pool (rendered instance features of the masked pixels, `[P, d]`), one table
//! row id per pool pixel (`[P]`) and the CLIP table (`[N, d_lang]`, rows normalised on
//! upload) are uploaded once ([`GpuHead::set_data`]); a step uploads only the `B` pool
//! indices and gathers `m` and the target rows on the device. [`GpuHead::step`] takes
//! host `ms [B, d]` and `targets [B, d_lang]` instead (tests, full-map batches).
//!
//! # One step (one submission)
//! 1. `head_codes`: `K = LN_k(C_ins)`, `V = LN_v(C_lang)` (and `K̂`, `V̂`, `1/σ`).
//! 2. Per micro-batch of at most [`GpuHead::micro_batch`] samples (all recorded into the
//!    same command buffer; the batch reductions accumulate across micro-batches):
//!    `head_attention` (gather, q-projection, `LN_q`, softmax attention, residual by
//!    variant, entropy, argmax) → the lifting MLP ([`Mlp`], `16→128→256→512`) →
//!    `head_loss` (`1 − cos`, `dh`) → the MLP backward → `head_attention_backward`
//!    (per-sample `ds`, `dq`, `dz_q`) → the batch sums `dK = Σ dsᵀq`, `dV = Σ Pᵀda`,
//!    `dW_q, db_q = Σ dz_qᵀ m` (the ops' two-pass [`record_linear_backward`]) and the
//!    `LN_q` affine gradients (`head_affine_grad`). No float atomics: every reduction sums
//!    in a fixed order, so a step is deterministic.
//! 3. `head_codes_backward` (codebook rows and the k/v affine gradients), `head_usage`
//!    (argmax counts), Adam over the whole flat vector ([`AdamState`]).
//!
//! Micro-batches exist because the ops' weight-gradient scratch grows with the batch
//! (`⌈B/64⌉` chunks × the largest layer): 19 200 rows of the 256→512 layer would need a
//! 158 MB binding, past lavapipe's 128 MiB `maxStorageBufferRange`.
//!
//! # Layout mapping
//! The twin stores every linear weight PyTorch-ordered `[out, in]`, and the lifting
//! layers as `W0, b0, W1, b1, …` contiguously — exactly the ops' [`Mlp`] layout, so the
//! MLP is an [`Mlp`] at offset `layout.lift[0][0].start` of the same flat buffer, and
//! `q_proj` is a [`Linear`] `d → d` at `layout.w_q` / `layout.b_q`. No conversion
//! happens anywhere: the device vector *is* the [`HeadLayout`] vector
//! ([`GpuHead::new`] checks the offsets agree).

use std::ops::Range;

use super::config::{HeadVariant, Stage2Config};
use super::Stage2View;
use crate::gpu::{self, Buffer, Context, Recorder};
use crate::train::head::HeadLayout;
use crate::train::ops::{
    record_linear_backward, Activation, AdamConfig, AdamState, Linear, LinearBackward,
    LinearKernels, Mlp, MlpWorkspace,
};
use crate::{Error, Result};

/// Largest d_ins the per-sample kernels hold in registers (`MAXD` in
/// `shaders/include/head_common.wgsl`).
pub const MAX_D: usize = 32;

/// Largest micro-batch (samples recorded per pass of the per-sample kernels).
const MAX_MICRO: u32 = 8192;

const WG: u32 = 64;

/// Push constants of the head kernels (`Params` in `shaders/include/head_common.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct HeadParams {
    batch: u32,
    d: u32,
    n_c: u32,
    d_lang: u32,
    variant: u32,
    lambda_ent: f32,
    inv_b: f32,
    base: u32,
    w_q: u32,
    b_q: u32,
    q_g: u32,
    q_b: u32,
    k_g: u32,
    k_b: u32,
    v_g: u32,
    v_b: u32,
    c_ins: u32,
    c_lang: u32,
    rows_per_chunk: u32,
    chunks: u32,
    pool_f16: u32,
}

/// Push constants of `shaders/head_affine_grad.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct AffineParams {
    batch: u32,
    width: u32,
    rows_per_chunk: u32,
    chunks: u32,
    g_off: u32,
    b_off: u32,
    accumulate: u32,
    pad: u32,
}

/// Training settings of a [`GpuHead`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GpuHeadOptions {
    /// Adam learning rate.
    pub lr: f32,
    /// Configured entropy weight λ_ent; the applied one is `variant.lambda_ent(lambda_ent)`.
    pub lambda_ent: f64,
    /// Head variant (the paper's ablation).
    pub variant: HeadVariant,
    /// Adam constants (default: β 0.9/0.999, ε 1e-15, like the twin's [`crate::train::head::Adam`]).
    pub adam: AdamConfig,
}

impl Default for GpuHeadOptions {
    fn default() -> Self {
        GpuHeadOptions::from_config(&Stage2Config::default())
    }
}

impl GpuHeadOptions {
    /// The settings of a stage-2 configuration (lr, λ_ent, variant).
    pub fn from_config(cfg: &Stage2Config) -> Self {
        GpuHeadOptions {
            lr: cfg.lr,
            lambda_ent: cfg.lambda_ent,
            variant: cfg.head,
            adam: AdamConfig::default(),
        }
    }
}

/// Loss of one batch, read back from the device (f32 sums, widened).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeadStats {
    /// `mean(1 − cos) + λ_ent·mean(entropy)` — what the twin's `head_loss_grad` returns.
    pub loss: f64,
    /// `mean(1 − cos(l, t))`.
    pub cos_loss: f64,
    /// `mean(entropy(P))` (nats; computed for every variant, weighted only where it trains).
    pub entropy: f64,
}

/// Pool, pixel → table row map and table on the device.
struct Data {
    /// `[P][d]` f32 bits, or f16 pairs packed two to a word (`f16`).
    pool: Buffer<u32>,
    f16: bool,
    pixel_row: Buffer<u32>,
    table: Buffer<f32>,
    pixels: usize,
}

/// Grow-only per-micro-batch buffers.
struct Batch {
    rows: u32,
    m: Buffer<f32>,
    q: Buffer<f32>,
    q_hat: Buffer<f32>,
    scal: Buffer<f32>,
    probs: Buffer<f32>,
    a: Buffer<f32>,
    top: Buffer<u32>,
    dh: Buffer<f32>,
    per: Buffer<f32>,
    da: Buffer<f32>,
    ds: Buffer<f32>,
    dq: Buffer<f32>,
    dzq: Buffer<f32>,
    scratch: Buffer<f32>,
    affine: Buffer<f32>,
    ws: MlpWorkspace,
}

impl Batch {
    fn new(ctx: &Context, l: &HeadLayout, mlp: &Mlp, rows: u32) -> Result<Batch> {
        let b = rows.max(1) as usize;
        let (d, n, dl) = (l.d, l.n_c, l.d_lang());
        let f = |len: usize| ctx.buffer_uninit::<f32>(len.max(1));
        let small = [q_linear(l), code_linear(l, 0), code_linear(l, 1)];
        let scratch = small
            .iter()
            .map(|s| s.scratch_len(rows.max(1)))
            .max()
            .unwrap_or(1);
        Ok(Batch {
            rows: b as u32,
            m: f(b * d)?,
            q: f(b * d)?,
            q_hat: f(b * d)?,
            scal: f(b * 2)?,
            probs: f(b * n)?,
            a: f(b * d)?,
            top: ctx.buffer_uninit::<u32>(b)?,
            dh: f(b * dl)?,
            per: f(b * 2)?,
            da: f(b * d)?,
            ds: f(b * n)?,
            dq: f(b * d)?,
            dzq: f(b * d)?,
            scratch: f(scratch)?,
            affine: f(2 * d * b.div_ceil(affine_rows(b as u32) as usize))?,
            ws: MlpWorkspace::new(ctx, mlp, b as u32)?,
        })
    }
}

/// Rows per chunk of the `LN_q` affine reduction (at most ~1024 chunks).
fn affine_rows(batch: u32) -> u32 {
    batch.div_ceil(1024).max(64)
}

/// `q_proj` as an ops layer (`W_q [d][d]`, `b_q [d]` in the flat vector).
fn q_linear(l: &HeadLayout) -> Linear {
    Linear {
        inputs: l.d as u32,
        outputs: l.d as u32,
        act: Activation::Identity,
        w_off: l.w_q.start as u32,
        b_off: l.b_q.start as u32,
        kernels: LinearKernels::Auto,
    }
}

/// The batch sum `dK = Σ_b ds_bᵀ q_b` (`t = 0`) or `dV = Σ_b P_bᵀ da_b` (`t = 1`) as the
/// weight gradient of a `d → n_c` layer written into the `dkv` buffer
/// (`[dK | Σds | dV | ΣP]`; the bias columns are unused).
fn code_linear(l: &HeadLayout, t: u32) -> Linear {
    let (d, n) = (l.d as u32, l.n_c as u32);
    let at = t * (n * d + n);
    Linear {
        inputs: d,
        outputs: n,
        act: Activation::Identity,
        w_off: at,
        b_off: at + n * d,
        kernels: LinearKernels::Auto,
    }
}

/// Stage 2's attention head with its parameters, gradients and Adam moments on the device.
pub struct GpuHead {
    layout: HeadLayout,
    mlp: Mlp,
    opts: GpuHeadOptions,
    params: Buffer<f32>,
    grads: Buffer<f32>,
    adam: AdamState,
    codes: Buffer<f32>,
    dkv: Buffer<f32>,
    stats: Buffer<f32>,
    usage: Buffer<u32>,
    index: Buffer<u32>,
    data: Option<Data>,
    direct: Option<Data>,
    batch: Option<Batch>,
    micro: u32,
    max_micro: u32,
    step: u32,
    device_ms: Option<f64>,
    timings: gpu::Timings,
}

impl GpuHead {
    /// A head of `layout` with initial parameters `params [layout.len]` (e.g.
    /// [`HeadLayout::init`]), zero Adam moments, on `ctx`. Needs `d ≤ MAX_D` and MLP
    /// widths ≤ 1024.
    pub fn new(
        ctx: &Context,
        layout: &HeadLayout,
        params: &[f32],
        opts: GpuHeadOptions,
    ) -> Result<GpuHead> {
        let l = layout;
        if params.len() != l.len {
            return Err(Error::invalid(format!(
                "GPU head: {} parameters given, the layout holds {}",
                params.len(),
                l.len
            )));
        }
        if l.d > MAX_D || l.n_c > 4096 || l.len > u32::MAX as usize / 2 {
            return Err(Error::invalid(format!(
                "GPU head: d_ins {} (at most {MAX_D}) or {} codes (at most 4096) unsupported",
                l.d, l.n_c
            )));
        }
        let dims: Vec<u32> = l.widths.iter().map(|&w| w as u32).collect();
        let mut acts = vec![Activation::Relu; dims.len() - 1];
        acts[dims.len() - 2] = Activation::Identity;
        let mlp = Mlp::new(&dims, &acts, l.lift[0][0].start as u32)?;
        // The one place the two layouts meet: the twin's lift tensors must be where the
        // ops' Mlp reads its layers (W [out][in] then b, layer after layer).
        for (layer, r) in mlp.layers().iter().zip(&l.lift) {
            if layer.w_off as usize != r[0].start || layer.b_off as usize != r[1].start {
                return Err(Error::invalid(
                    "GPU head: lift layout differs from the MLP's",
                ));
            }
        }
        // The largest micro-batch whose weight-gradient scratch fits one binding.
        let widest = mlp
            .layers()
            .iter()
            .map(|x| x.param_count())
            .max()
            .unwrap_or(1) as u64;
        let limit = ctx.info().max_storage_buffer_range;
        let chunks = (limit / (4 * widest)).clamp(1, 1024);
        let micro = ((chunks * 64) as u32).min(MAX_MICRO);
        let (n, d) = (l.n_c, l.d);
        Ok(GpuHead {
            layout: l.clone(),
            mlp,
            opts,
            params: ctx.upload(params)?,
            grads: ctx.buffer(l.len)?,
            adam: AdamState::new(ctx, l.len)?,
            codes: ctx.buffer(4 * n * d + 2 * n)?,
            dkv: ctx.buffer(2 * (n * d + n))?,
            stats: ctx.buffer(4)?,
            usage: ctx.buffer(n)?,
            index: ctx.buffer(1)?,
            data: None,
            direct: None,
            batch: None,
            micro,
            max_micro: micro,
            step: 0,
            device_ms: None,
            timings: gpu::Timings::default(),
        })
    }

    /// The parameter layout.
    pub fn layout(&self) -> &HeadLayout {
        &self.layout
    }

    /// The training settings.
    pub fn options(&self) -> &GpuHeadOptions {
        &self.opts
    }

    /// Changes the learning rate (e.g. a schedule).
    pub fn set_lr(&mut self, lr: f32) {
        self.opts.lr = lr;
    }

    /// Sets the configured entropy weight (a warm-up ramps it); the variant still decides
    /// whether it applies.
    pub fn set_lambda_ent(&mut self, lambda_ent: f64) {
        self.opts.lambda_ent = lambda_ent;
    }

    /// Adam steps taken so far (bias corrections use `step + 1` next).
    pub fn steps(&self) -> u32 {
        self.step
    }

    /// Samples per pass of the per-sample kernels; larger batches run as several passes in
    /// one submission (same result up to f32 summation order).
    pub fn micro_batch(&self) -> u32 {
        self.micro
    }

    /// Caps the micro-batch at `rows` (at least 1; never above the largest that fits a
    /// binding): splits batches into more passes, e.g. to test the accumulation.
    pub fn set_micro_batch(&mut self, rows: u32) {
        self.micro = rows.clamp(1, self.max_micro);
    }

    /// Device time of the last step's submission in milliseconds (timestamps; `None`
    /// without timestamp support).
    pub fn last_device_ms(&self) -> Option<f64> {
        self.device_ms
    }

    /// Device time per phase of the last submission, summed over micro-batches:
    /// `(phase, ms)` for codes, attention, mlp forward, loss, mlp backward, attention
    /// backward, reductions, codes backward, adam (empty without timestamp support).
    pub fn last_phases(&self) -> Vec<(String, f64)> {
        let mut out: Vec<(String, f64)> = Vec::new();
        for w in self.timings.marks.windows(2) {
            let ms = w[1].1 - w[0].1;
            match out.iter_mut().find(|(n, _)| *n == w[1].0) {
                Some(e) => e.1 += ms,
                None => out.push((w[1].0.clone(), ms)),
            }
        }
        out
    }

    /// Downloads the flat parameter vector `[layout.len]` (the [`HeadLayout`] order).
    pub fn params(&self, ctx: &Context) -> Result<Vec<f32>> {
        self.params.read_range(ctx, 0, self.layout.len)
    }

    /// Uploads a modified parameter vector `[layout.len]` (Adam moments are kept; see
    /// [`GpuHead::reset_adam_rows`]).
    pub fn set_params(&mut self, ctx: &Context, params: &[f32]) -> Result<()> {
        if params.len() != self.layout.len {
            return Err(Error::invalid(format!(
                "GPU head: {} parameters given, the layout holds {}",
                params.len(),
                self.layout.len
            )));
        }
        self.params.write(ctx, params)
    }

    /// Downloads the gradient of the last [`GpuHead::loss_grad`]/[`GpuHead::step`]
    /// (`[layout.len]`, the [`HeadLayout`] order).
    pub fn grads(&self, ctx: &Context) -> Result<Vec<f32>> {
        self.grads.read_range(ctx, 0, self.layout.len)
    }

    /// Adam's first and second moments `[layout.len]` each.
    pub fn adam_moments(&self, ctx: &Context) -> Result<(Vec<f32>, Vec<f32>)> {
        Ok((
            self.adam.m().read_range(ctx, 0, self.layout.len)?,
            self.adam.v().read_range(ctx, 0, self.layout.len)?,
        ))
    }

    /// Zeroes Adam's moments on the given ranges of the flat vector (e.g. codebook rows
    /// `codebook_ins.start + j·d .. + d` re-initialised on the host); the step counter and
    /// the other moments are unchanged.
    pub fn reset_adam_rows(&mut self, ctx: &Context, ranges: &[Range<usize>]) -> Result<()> {
        for r in ranges {
            if r.start > r.end || r.end > self.layout.len {
                return Err(Error::invalid(format!(
                    "GPU head: Adam reset range {r:?} outside 0..{}",
                    self.layout.len
                )));
            }
            let z = vec![0f32; r.len()];
            self.adam.m().write_at(ctx, r.start, &z)?;
            self.adam.v().write_at(ctx, r.start, &z)?;
        }
        Ok(())
    }

    /// How often each code was the argmax of P, summed over every sample since the last
    /// [`GpuHead::reset_usage`] (`[n_c]`).
    pub fn usage(&self, ctx: &Context) -> Result<Vec<u32>> {
        self.usage.read_range(ctx, 0, self.layout.n_c)
    }

    /// Zeroes the usage counts.
    pub fn reset_usage(&mut self, ctx: &Context) -> Result<()> {
        self.usage.zero(ctx)
    }

    /// Uploads the sampling pool once: `pool [P, d]` instance features of the masked
    /// pixels (stored as f32), `pixel_row [P]` the table row of each, `table [N, d_lang]`
    /// CLIP features (each row normalised here; zero rows stay zero).
    pub fn set_data(
        &mut self,
        ctx: &Context,
        pool: &[f32],
        pixel_row: &[u32],
        table: &[f32],
    ) -> Result<()> {
        self.set_data_with(ctx, pool, pixel_row, table, false)
    }

    /// [`GpuHead::set_data`] with the pool stored as f16 when `as_f16` (even `d` only): half
    /// the memory (a binding holds 4.2M pixels of 16 features instead of 2.1M on lavapipe),
    /// features rounded to f16 — the twin then sees the rounded values
    /// ([`half::f16`] round-to-nearest-even, as `unpack2x16float` reads them back).
    pub fn set_data_with(
        &mut self,
        ctx: &Context,
        pool: &[f32],
        pixel_row: &[u32],
        table: &[f32],
        as_f16: bool,
    ) -> Result<()> {
        let (d, dl) = (self.layout.d, self.layout.d_lang());
        let p = pixel_row.len();
        if pool.len() != p * d || p == 0 || table.is_empty() || !table.len().is_multiple_of(dl) {
            return Err(Error::invalid(format!(
                "GPU head: pool of {} floats for {p} pixels of {d}, or a table of {} floats \
                 not [N, {dl}]",
                pool.len(),
                table.len()
            )));
        }
        let rows = table.len() / dl;
        if let Some(bad) = pixel_row.iter().find(|&&r| r as usize >= rows) {
            return Err(Error::invalid(format!(
                "GPU head: pixel table row {bad} ≥ {rows} rows"
            )));
        }
        let mut t = table.to_vec();
        for row in t.chunks_mut(dl) {
            let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
            if n > 0.0 {
                row.iter_mut().for_each(|x| *x /= n);
            }
        }
        if as_f16 && d % 2 != 0 {
            return Err(Error::invalid(format!(
                "GPU head: an f16 pool needs an even d_ins (got {d})"
            )));
        }
        let words: Vec<u32> = if as_f16 {
            pool.chunks(2)
                .map(|w| {
                    let lo = half::f16::from_f32(w[0]).to_bits() as u32;
                    let hi = half::f16::from_f32(w[1]).to_bits() as u32;
                    lo | hi << 16
                })
                .collect()
        } else {
            pool.iter().map(|x| x.to_bits()).collect()
        };
        let limit = ctx.info().max_storage_buffer_range;
        if words.len() as u64 * 4 > limit {
            return Err(Error::invalid(format!(
                "GPU head: a pool of {p} pixels × {d} {} is {} MiB, past this device's \
                 {} MiB binding limit{}",
                if as_f16 { "f16" } else { "f32" },
                (words.len() * 4) >> 20,
                limit >> 20,
                if as_f16 {
                    ""
                } else {
                    "; store it as f16 (set_data_with)"
                }
            )));
        }
        self.data = Some(Data {
            pool: ctx.upload(&words)?,
            f16: as_f16,
            pixel_row: ctx.upload(pixel_row)?,
            table: ctx.upload(&t)?,
            pixels: p,
        });
        Ok(())
    }

    /// Pixels in the pool uploaded by [`GpuHead::set_data`] (0 before).
    pub fn pool_len(&self) -> usize {
        self.data.as_ref().map_or(0, |d| d.pixels)
    }

    /// Loss and gradient (kept on the device, [`GpuHead::grads`]) of the pool samples
    /// `indices [B]` (rows of the pool); no Adam step.
    pub fn loss_grad_pool(&mut self, ctx: &Context, indices: &[u32]) -> Result<HeadStats> {
        self.run_pool(ctx, indices, false)
    }

    /// One training step on the pool samples `indices [B]`: forward, backward, Adam.
    pub fn step_pool(&mut self, ctx: &Context, indices: &[u32]) -> Result<HeadStats> {
        self.run_pool(ctx, indices, true)
    }

    /// Loss and gradient of host samples `ms [B, d]`, `targets [B, d_lang]` (used as given,
    /// like the twin: pass unit rows); no Adam step.
    pub fn loss_grad(&mut self, ctx: &Context, ms: &[f32], targets: &[f32]) -> Result<HeadStats> {
        self.run_direct(ctx, ms, targets, false)
    }

    /// One training step on host samples `ms [B, d]`, `targets [B, d_lang]`.
    pub fn step(&mut self, ctx: &Context, ms: &[f32], targets: &[f32]) -> Result<HeadStats> {
        self.run_direct(ctx, ms, targets, true)
    }

    fn run_pool(&mut self, ctx: &Context, indices: &[u32], adam: bool) -> Result<HeadStats> {
        let p = self.pool_len();
        if p == 0 {
            return Err(Error::invalid("GPU head: no pool uploaded (set_data)"));
        }
        if let Some(bad) = indices.iter().find(|&&i| i as usize >= p) {
            return Err(Error::invalid(format!(
                "GPU head: pool index {bad} ≥ {p} pixels"
            )));
        }
        self.upload_index(ctx, indices)?;
        self.run(ctx, indices.len() as u32, false, adam)
    }

    fn run_direct(
        &mut self,
        ctx: &Context,
        ms: &[f32],
        targets: &[f32],
        adam: bool,
    ) -> Result<HeadStats> {
        let (d, dl) = (self.layout.d, self.layout.d_lang());
        let b = ms.len() / d;
        if ms.len() != b * d || targets.len() != b * dl {
            return Err(Error::invalid(format!(
                "GPU head: ms must be [B, {d}] and targets [B, {dl}] (got {} and {} floats)",
                ms.len(),
                targets.len()
            )));
        }
        let grow = self.direct.as_ref().is_none_or(|x| x.pixels < b);
        if grow {
            let cap = b.max(self.direct.as_ref().map_or(0, |x| x.pixels * 3 / 2));
            let ident: Vec<u32> = (0..cap as u32).collect();
            self.direct = Some(Data {
                pool: ctx.buffer_uninit(cap * d)?,
                f16: false,
                pixel_row: ctx.upload(&ident)?,
                table: ctx.buffer_uninit(cap * dl)?,
                pixels: cap,
            });
        }
        let x = self.direct.as_ref().expect("direct buffers");
        x.pool.write(ctx, bytemuck::cast_slice(ms))?;
        x.table.write(ctx, targets)?;
        let ident: Vec<u32> = (0..b as u32).collect();
        self.upload_index(ctx, &ident)?;
        self.run(ctx, b as u32, true, adam)
    }

    fn upload_index(&mut self, ctx: &Context, indices: &[u32]) -> Result<()> {
        if self.index.len() < indices.len() {
            self.index = ctx.buffer_uninit(indices.len().max(self.index.len() * 3 / 2))?;
        }
        self.index.write(ctx, indices)
    }

    fn params_for(&self, batch: u32, base: u32, micro: u32) -> HeadParams {
        let l = &self.layout;
        let u = |r: &Range<usize>| r.start as u32;
        let variant = match self.opts.variant {
            HeadVariant::Full | HeadVariant::NoEntropy => 0,
            HeadVariant::MlpOnly => 1,
            HeadVariant::AttnNoResidual => 2,
        };
        HeadParams {
            batch: micro,
            d: l.d as u32,
            n_c: l.n_c as u32,
            d_lang: l.d_lang() as u32,
            variant,
            lambda_ent: self.opts.variant.lambda_ent(self.opts.lambda_ent) as f32,
            inv_b: (1.0 / batch.max(1) as f64) as f32,
            base,
            w_q: u(&l.w_q),
            b_q: u(&l.b_q),
            q_g: u(&l.q_norm[0]),
            q_b: u(&l.q_norm[1]),
            k_g: u(&l.k_norm[0]),
            k_b: u(&l.k_norm[1]),
            v_g: u(&l.v_norm[0]),
            v_b: u(&l.v_norm[1]),
            c_ins: u(&l.codebook_ins),
            c_lang: u(&l.codebook_lang),
            rows_per_chunk: 0,
            chunks: 0,
            pool_f16: 0,
        }
    }

    fn run(&mut self, ctx: &Context, batch: u32, direct: bool, adam: bool) -> Result<HeadStats> {
        if batch == 0 {
            return Err(Error::invalid("GPU head: empty batch"));
        }
        let rows = batch.min(self.micro);
        if self.batch.as_ref().is_none_or(|b| b.rows < rows) {
            let grown = self.batch.as_ref().map_or(0, |b| b.rows * 3 / 2);
            self.batch = None;
            self.batch = Some(Batch::new(
                ctx,
                &self.layout,
                &self.mlp,
                rows.max(grown).min(self.micro),
            )?);
        }
        let mut rec = ctx.record()?;
        rec.timestamp("start");
        self.record(&mut rec, batch, direct, adam.then_some(self.step + 1))?;
        rec.timestamp("end");
        self.timings = rec.submit_wait()?;
        if adam {
            self.step += 1;
        }
        self.device_ms = self.timings.between("start", "end");
        let s = self.stats.read_range(ctx, 0, 3)?;
        Ok(HeadStats {
            loss: s[0] as f64,
            cos_loss: s[1] as f64,
            entropy: s[2] as f64,
        })
    }

    fn record<'a>(
        &'a self,
        rec: &mut Recorder<'a>,
        batch: u32,
        direct: bool,
        adam_step: Option<u32>,
    ) -> Result<()> {
        let l = &self.layout;
        let bt = self.batch.as_ref().expect("batch buffers");
        let data = if direct { &self.direct } else { &self.data };
        let data = data.as_ref().expect("data buffers");
        let (n, d) = (l.n_c as u32, l.d as u32);
        let ctx = rec.ctx();
        let k = |name: &str, spirv: &'static [u32], bindings: u32| {
            ctx.kernel::<HeadParams>(spirv, name, bindings)
        };
        let codes = k("main", gpu::shaders::HEAD_CODES, 2)?;
        let attn = k("main", gpu::shaders::HEAD_ATTENTION, 11)?;
        let loss = k("main", gpu::shaders::HEAD_LOSS, 8)?;
        let total = k("total", gpu::shaders::HEAD_LOSS, 8)?;
        let attn_bwd = k("main", gpu::shaders::HEAD_ATTENTION_BACKWARD, 9)?;
        let rows_bwd = k("rows", gpu::shaders::HEAD_CODES_BACKWARD, 4)?;
        let aff_bwd = k("affine", gpu::shaders::HEAD_CODES_BACKWARD, 4)?;
        let usage = k("main", gpu::shaders::HEAD_USAGE, 2)?;
        let aff_p = ctx.kernel::<AffineParams>(gpu::shaders::HEAD_AFFINE_GRAD, "partials", 4)?;
        let aff_r = ctx.kernel::<AffineParams>(gpu::shaders::HEAD_AFFINE_GRAD, "reduce", 4)?;
        let attend = self.opts.variant != HeadVariant::MlpOnly;

        let p0 = HeadParams {
            pool_f16: data.f16 as u32,
            ..self.params_for(batch, 0, batch)
        };
        rec.dispatch(
            &codes,
            &[self.params.bind(), self.codes.bind()],
            &p0,
            gpu::groups_for(2 * n, WG),
        )?;
        if !attend {
            rec.fill(&self.dkv, 0);
        }
        rec.timestamp("codes");
        // Per-phase marks only while they fit the recorder's 256 timestamps.
        let marks = batch.div_ceil(self.micro) <= 16;
        let mut base = 0u32;
        while base < batch {
            let micro = (batch - base).min(self.micro);
            let acc = base > 0;
            let p = HeadParams {
                pool_f16: data.f16 as u32,
                ..self.params_for(batch, base, micro)
            };
            rec.dispatch(
                &attn,
                &[
                    self.params.bind(),
                    self.codes.bind(),
                    data.pool.bind(),
                    self.index.bind(),
                    bt.m.bind(),
                    bt.q.bind(),
                    bt.q_hat.bind(),
                    bt.scal.bind(),
                    bt.probs.bind(),
                    bt.a.bind(),
                    bt.top.bind(),
                ],
                &p,
                gpu::groups_for(micro, WG),
            )?;
            if marks {
                rec.timestamp("attention");
            }
            self.mlp
                .record_forward(rec, &self.params, &bt.a, &bt.ws, micro)?;
            if marks {
                rec.timestamp("mlp forward");
            }
            let lbind = [
                bt.ws.output().bind(),
                data.table.bind(),
                data.pixel_row.bind(),
                self.index.bind(),
                bt.scal.bind(),
                bt.dh.bind(),
                bt.per.bind(),
                self.stats.bind(),
            ];
            rec.dispatch(&loss, &lbind, &p, gpu::groups_for(micro, WG))?;
            rec.dispatch(&total, &lbind, &p, [1, 1, 1])?;
            if marks {
                rec.timestamp("loss");
            }
            if acc {
                // The MLP backward adds into dx when accumulating.
                rec.fill(&bt.da, 0);
            }
            self.mlp.record_backward(
                rec,
                &self.params,
                &bt.a,
                &bt.dh,
                Some(&bt.da),
                &self.grads,
                &bt.ws,
                micro,
                acc,
            )?;
            if marks {
                rec.timestamp("mlp backward");
            }
            rec.dispatch(
                &attn_bwd,
                &[
                    self.params.bind(),
                    self.codes.bind(),
                    bt.q_hat.bind(),
                    bt.scal.bind(),
                    bt.probs.bind(),
                    bt.da.bind(),
                    bt.ds.bind(),
                    bt.dq.bind(),
                    bt.dzq.bind(),
                ],
                &p,
                gpu::groups_for(micro, WG),
            )?;
            if marks {
                rec.timestamp("attention backward");
            }
            if attend {
                for (t, x, dy) in [(0, &bt.q, &bt.ds), (1, &bt.da, &bt.probs)] {
                    let layer = code_linear(l, t);
                    let bufs = LinearBackward {
                        params: &self.dkv,
                        x,
                        y: dy,
                        dy,
                        dx: None,
                        grads: &self.dkv,
                        scratch: &bt.scratch,
                    };
                    record_linear_backward(rec, &layer, &bufs, micro, acc)?;
                }
            }
            let bufs = LinearBackward {
                params: &self.params,
                x: &bt.m,
                y: &bt.dzq,
                dy: &bt.dzq,
                dx: None,
                grads: &self.grads,
                scratch: &bt.scratch,
            };
            record_linear_backward(rec, &q_linear(l), &bufs, micro, acc)?;
            let rows = affine_rows(micro);
            let ap = AffineParams {
                batch: micro,
                width: d,
                rows_per_chunk: rows,
                chunks: micro.div_ceil(rows),
                g_off: l.q_norm[0].start as u32,
                b_off: l.q_norm[1].start as u32,
                accumulate: acc as u32,
                pad: 0,
            };
            let abind = [
                bt.dq.bind(),
                bt.q_hat.bind(),
                bt.affine.bind(),
                self.grads.bind(),
            ];
            rec.dispatch(&aff_p, &abind, &ap, gpu::groups_for(ap.chunks * d, WG))?;
            rec.dispatch(&aff_r, &abind, &ap, gpu::groups_for(2 * d, WG))?;
            rec.dispatch(
                &usage,
                &[bt.top.bind(), self.usage.bind()],
                &p,
                gpu::groups_for(n, WG),
            )?;
            if marks {
                rec.timestamp("reductions");
            }
            base += micro;
        }
        let cbind = [
            self.params.bind(),
            self.codes.bind(),
            self.dkv.bind(),
            self.grads.bind(),
        ];
        rec.dispatch(&rows_bwd, &cbind, &p0, gpu::groups_for(2 * n, WG))?;
        rec.dispatch(&aff_bwd, &cbind, &p0, gpu::groups_for(2 * d, WG))?;
        rec.timestamp("codes backward");
        if let Some(step) = adam_step {
            self.adam.record_step(
                rec,
                &self.params,
                &self.grads,
                0,
                l.len as u32,
                self.opts.lr,
                step,
                &self.opts.adam,
            )?;
            rec.timestamp("adam");
        }
        Ok(())
    }
}

/// The stage-2 sampling pool of `views`: every masked pixel's instance feature
/// (`[P, d]`, views in order, pixels row-major) and its table row (`[P]`), for
/// [`GpuHead::set_data`]. Errors on inconsistent shapes.
pub fn pool_from_views(views: &[Stage2View], d: usize) -> Result<(Vec<f32>, Vec<u32>)> {
    let (mut pool, mut rows) = (Vec::new(), Vec::new());
    for (vi, v) in views.iter().enumerate() {
        let px = v.width as usize * v.height as usize;
        if v.features.len() != px * d || v.mask_ids.len() != px {
            return Err(Error::invalid(format!(
                "stage 2: view {vi} has inconsistent shapes"
            )));
        }
        for (i, &id) in v.mask_ids.iter().enumerate() {
            if id >= 0 {
                pool.extend_from_slice(&v.features[i * d..(i + 1) * d]);
                rows.push(id as u32);
            }
        }
    }
    Ok((pool, rows))
}

/// Milliseconds of one stage-2 training step (forward + backward + Adam), GPU vs twin.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct Stage2Timing {
    /// Samples per step.
    pub batch: u32,
    /// GPU wall-clock time of [`GpuHead::step_pool`] (index upload, record, submit, wait,
    /// loss readback), median of the iterations.
    pub gpu_ms: f64,
    /// GPU device time of the submission (timestamps), median; NaN without timestamps.
    pub gpu_device_ms: f64,
    /// Twin `head_loss_grad_variant` + `Adam::step` (f32, all rayon threads), median.
    pub cpu_ms: f64,
    /// `head_loss_grad_batched` + `Adam::step` (the CPU backend: GEMMs, all rayon
    /// threads), median.
    pub cpu_batched_ms: f64,
    /// Device memory after the GPU steps: live and peak bytes.
    pub memory: (u64, u64),
}

/// Times training steps of the default head (16→128→256→512, 64 codes, full variant) on
/// `ctx` and on the twin for each batch size, `iters` times each after one warm-up step
/// (medians), sampling from a random pool of 50k pixels / 500 table rows uploaded once;
/// prints one line per batch.
pub fn bench_stage2(ctx: &Context, batches: &[u32], iters: u32) -> Result<Vec<Stage2Timing>> {
    use crate::train::head::{head_loss_grad_variant, Adam, HeadLoss};
    use crate::train::head_batched::head_loss_grad_batched;
    use std::time::Instant;
    let l = HeadLayout::new(16, 64, &[16, 128, 256, 512])?;
    let (d, dl, pixels, rows) = (16usize, 512usize, 50_000usize, 500usize);
    let mut rng = crate::rng::Rng::new(3);
    let pool: Vec<f32> = (0..pixels * d).map(|_| rng.normal()).collect();
    let pixel_row: Vec<u32> = (0..pixels).map(|_| rng.below(rows) as u32).collect();
    let mut table: Vec<f32> = (0..rows * dl).map(|_| rng.normal()).collect();
    for row in table.chunks_mut(dl) {
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        row.iter_mut().for_each(|x| *x /= n);
    }
    let opts = GpuHeadOptions::default();
    let loss = HeadLoss {
        lambda_ent: opts.lambda_ent,
    };
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let mut out = Vec::new();
    for &b in batches {
        let p0 = l.init(1);
        ctx.reset_memory_peak();
        let mut head = GpuHead::new(ctx, &l, &p0, opts)?;
        head.set_data(ctx, &pool, &pixel_row, &table)?;
        let (mut cpu, mut fast) = (p0.clone(), p0.clone());
        let (mut adam, mut adam_fast) = (Adam::new(l.len, opts.lr), Adam::new(l.len, opts.lr));
        let (mut g_ms, mut g_dev, mut c_ms, mut f_ms) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for it in 0..=iters.max(1) {
            let idx: Vec<u32> = (0..b).map(|_| rng.below(pixels) as u32).collect();
            let t0 = Instant::now();
            head.step_pool(ctx, &idx)?;
            let gpu_ms = t0.elapsed().as_secs_f64() * 1e3;
            let mut ms = Vec::with_capacity(b as usize * d);
            let mut ts = Vec::with_capacity(b as usize * dl);
            for &i in &idx {
                let i = i as usize;
                ms.extend_from_slice(&pool[i * d..(i + 1) * d]);
                let r = pixel_row[i] as usize;
                ts.extend_from_slice(&table[r * dl..(r + 1) * dl]);
            }
            let t0 = Instant::now();
            let (_, g) = head_loss_grad_variant(&l, &cpu, &ms, &ts, loss, opts.variant);
            adam.step(&mut cpu, &g);
            let cpu_ms = t0.elapsed().as_secs_f64() * 1e3;
            let t0 = Instant::now();
            let (_, g) = head_loss_grad_batched(&l, &fast, &ms, &ts, loss, opts.variant);
            adam_fast.step(&mut fast, &g);
            let fast_ms = t0.elapsed().as_secs_f64() * 1e3;
            if it > 0 {
                g_ms.push(gpu_ms);
                g_dev.push(head.last_device_ms().unwrap_or(f64::NAN));
                c_ms.push(cpu_ms);
                f_ms.push(fast_ms);
            }
        }
        let t = Stage2Timing {
            batch: b,
            gpu_ms: median(&mut g_ms),
            gpu_device_ms: median(&mut g_dev),
            cpu_ms: median(&mut c_ms),
            cpu_batched_ms: median(&mut f_ms),
            memory: ctx.memory_used(),
        };
        eprintln!(
            "stage-2 step, head 16→128→256→512 / 64 codes, B={b}: GPU {:.1} ms (device {:.1}), \
             CPU twin {:.1} ms, CPU batched (the CPU backend) {:.1} ms ({} threads), \
             twin/batched {:.2}, batched/GPU {:.2}; device memory {:.1} MiB live, \
             {:.1} MiB peak",
            t.gpu_ms,
            t.gpu_device_ms,
            t.cpu_ms,
            t.cpu_batched_ms,
            rayon::current_num_threads(),
            t.cpu_ms / t.cpu_batched_ms,
            t.cpu_batched_ms / t.gpu_ms,
            t.memory.0 as f64 / 1048576.0,
            t.memory.1 as f64 / 1048576.0
        );
        let phases: Vec<String> = head
            .last_phases()
            .iter()
            .map(|(n, ms)| format!("{n} {ms:.1}"))
            .collect();
        eprintln!("  GPU phases of the last step (ms): {}", phases.join(", "));
        out.push(t);
    }
    Ok(out)
}
