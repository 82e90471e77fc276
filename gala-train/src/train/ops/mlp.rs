//! Fused linear layers and MLPs on the GPU (`shaders/linear_forward.wgsl`,
//! `shaders/linear_backward_input.wgsl`, `shaders/linear_backward_weight.wgsl`); CPU twins
//! in [`super::reference`].

use crate::gpu::{self, Buffer, Context, Recorder};
use crate::{Error, Result};

/// Largest `inputs` / `outputs` of one layer.
pub const MAX_WIDTH: u32 = 1024;

/// Invocations per workgroup of every linear kernel.
const WG: u32 = 64;

/// Values one invocation computes (`BLK` in `shaders/include/linear_common.wgsl`).
const BLK: u32 = 16;

/// Workgroups for `n` invocations (2-D grid in x/y) times ⌈`width`/`block`⌉ blocks in z.
fn blocked(n: u32, width: u32, block: u32) -> [u32; 3] {
    let mut g = gpu::groups_for(n, WG);
    g[2] = width.div_ceil(block);
    g
}

/// The nonlinearity applied after a layer's affine map.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// `y = z`.
    Identity,
    /// `y = max(z, 0)`; backward uses `y > 0`.
    Relu,
    /// `y = tanh(z)`; backward uses `1 − y²`.
    Tanh,
    /// `y = 1 / (1 + e^−z)`; backward uses `y(1 − y)`.
    Sigmoid,
}

impl Activation {
    fn code(self) -> u32 {
        match self {
            Activation::Identity => 0,
            Activation::Relu => 1,
            Activation::Tanh => 2,
            Activation::Sigmoid => 3,
        }
    }
}

/// Which kernels run a layer. Both compute the same sums in the same order per element
/// (bit-identical results; `tests/train_ops.rs` checks each against the twin).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LinearKernels {
    /// [`LinearKernels::Shuffle`] on CPU devices whose subgroups have at least 8 lanes,
    /// [`LinearKernels::Uniform`] elsewhere.
    #[default]
    Auto,
    /// One invocation per row (or per chunk and output for `dW`) loading every weight at a
    /// workgroup-uniform address (`linear_forward.wgsl`, `linear_backward_*.wgsl`): the
    /// kernels as issue 9 found them, fast where uniform loads are scalar loads (GPUs).
    Uniform,
    /// Lane `l` loads the `l`-th of a block of 8 weights (or `dz`) and the block is read by
    /// `subgroupShuffle` from uniform lanes (`*_shuffle.wgsl`): on lavapipe a uniform load
    /// costs about a per-lane load, so this does ~8× fewer loads. Needs subgroups of ≥ 8.
    Shuffle,
}

impl LinearKernels {
    /// The concrete kernels for `info` (resolves [`LinearKernels::Auto`]; a `Shuffle`
    /// request on a device with smaller subgroups falls back to `Uniform`).
    pub fn resolve(self, info: &gpu::DeviceInfo) -> LinearKernels {
        let shuffle_ok = info.subgroup_size_range.0 >= SHUFFLE_BLOCK;
        match self {
            LinearKernels::Auto if info.is_cpu() && shuffle_ok => LinearKernels::Shuffle,
            LinearKernels::Shuffle if shuffle_ok => LinearKernels::Shuffle,
            _ => LinearKernels::Uniform,
        }
    }
}

/// Values one shuffle block holds (`SB` in `shaders/include/linear_common.wgsl`).
const SHUFFLE_BLOCK: u32 = 8;

/// One fused layer `y = act(x·Wᵀ + b)`, its weights in a flat parameter buffer:
/// `W [outputs][inputs]` at float offset `w_off`, `b [outputs]` at `b_off`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Linear {
    /// Input width `in` (1..=[`MAX_WIDTH`]).
    pub inputs: u32,
    /// Output width `out` (1..=[`MAX_WIDTH`]).
    pub outputs: u32,
    /// Activation after the affine map.
    pub act: Activation,
    /// Offset of `W` in the flat parameter/gradient buffers, floats.
    pub w_off: u32,
    /// Offset of `b` in the flat parameter/gradient buffers, floats.
    pub b_off: u32,
    /// Which kernels record it.
    pub kernels: LinearKernels,
}

/// Push constants of the linear kernels (`Params` in `shaders/include/linear_common.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct LinearParams {
    batch: u32,
    inputs: u32,
    outputs: u32,
    act: u32,
    w_off: u32,
    b_off: u32,
    rows_per_chunk: u32,
    chunks: u32,
    accumulate: u32,
    pad: [u32; 3],
}

/// Rows per partial-sum chunk of the weight gradient for `batch` rows: at least 64 and
/// at most ~1024 chunks, so the second (serial-per-element) pass stays short.
fn rows_per_chunk(batch: u32) -> u32 {
    batch.div_ceil(1024).max(64)
}

impl Linear {
    /// Number of parameters, `outputs·(inputs + 1)`.
    pub fn param_count(&self) -> usize {
        self.outputs as usize * (self.inputs as usize + 1)
    }

    /// Floats of the scratch buffer [`record_linear_backward`] needs for `batch` rows.
    pub fn scratch_len(&self, batch: u32) -> usize {
        batch.div_ceil(rows_per_chunk(batch)) as usize * self.param_count()
    }

    fn check(&self, what: &str, params: usize, batch: u32) -> Result<LinearParams> {
        if self.inputs == 0
            || self.outputs == 0
            || self.inputs > MAX_WIDTH
            || self.outputs > MAX_WIDTH
        {
            return Err(Error::invalid(format!(
                "{what}: layer widths {}→{} outside 1..={MAX_WIDTH}",
                self.inputs, self.outputs
            )));
        }
        let w_end = self.w_off as u64 + self.outputs as u64 * self.inputs as u64;
        let b_end = self.b_off as u64 + self.outputs as u64;
        if w_end > params as u64 || b_end > params as u64 {
            return Err(Error::invalid(format!(
                "{what}: layer weights end at {} but the parameter buffer holds {params} floats",
                w_end.max(b_end)
            )));
        }
        let width = self.inputs.max(self.outputs) as u64 + 1;
        if batch as u64 * width > u32::MAX as u64 {
            return Err(Error::invalid(format!(
                "{what}: batch of {batch} rows too large for 32-bit indexing"
            )));
        }
        let rows = rows_per_chunk(batch);
        Ok(LinearParams {
            batch,
            inputs: self.inputs,
            outputs: self.outputs,
            act: self.act.code(),
            w_off: self.w_off,
            b_off: self.b_off,
            rows_per_chunk: rows,
            chunks: batch.div_ceil(rows),
            accumulate: 0,
            pad: [0; 3],
        })
    }
}

fn need(what: &str, name: &str, have: usize, want: usize) -> Result<()> {
    if have < want {
        return Err(Error::invalid(format!(
            "{what}: {name} holds {have} floats, needs {want}"
        )));
    }
    Ok(())
}

/// Records `y [batch][out] = act(x [batch][in] · Wᵀ + b)` with `W`, `b` at `layer`'s offsets
/// in `params`. `y` is overwritten; buffers may be longer than `batch` rows. `batch = 0`
/// records nothing.
pub fn record_linear_forward<'a>(
    rec: &mut Recorder<'a>,
    layer: &Linear,
    params: &'a Buffer<f32>,
    x: &'a Buffer<f32>,
    y: &'a Buffer<f32>,
    batch: u32,
) -> Result<()> {
    const WHAT: &str = "linear forward";
    let p = layer.check(WHAT, params.len(), batch)?;
    let (b, i, o) = (
        batch as usize,
        layer.inputs as usize,
        layer.outputs as usize,
    );
    need(WHAT, "x", x.len(), b * i)?;
    need(WHAT, "y", y.len(), b * o)?;
    if batch == 0 {
        return Ok(());
    }
    let (spirv, block) = match layer.kernels.resolve(rec.ctx().info()) {
        LinearKernels::Shuffle => (gpu::shaders::LINEAR_FORWARD_SHUFFLE, SHUFFLE_BLOCK),
        _ => (gpu::shaders::LINEAR_FORWARD, BLK),
    };
    let k = rec.ctx().kernel::<LinearParams>(spirv, "main", 3)?;
    rec.dispatch(
        &k,
        &[params.bind(), x.bind(), y.bind()],
        &p,
        blocked(batch, layer.outputs, block),
    )
}

/// Buffers of one layer's backward pass.
#[derive(Clone, Copy)]
pub struct LinearBackward<'a> {
    /// The flat parameter buffer (`W`, `b` at the layer's offsets).
    pub params: &'a Buffer<f32>,
    /// The layer's input `[batch][in]`.
    pub x: &'a Buffer<f32>,
    /// The layer's saved output (post-activation) `[batch][out]`.
    pub y: &'a Buffer<f32>,
    /// `∂L/∂y [batch][out]`.
    pub dy: &'a Buffer<f32>,
    /// `∂L/∂x [batch][in]`, or `None` when the input is not trainable (skipped).
    pub dx: Option<&'a Buffer<f32>>,
    /// The flat gradient buffer, same layout as `params`.
    pub grads: &'a Buffer<f32>,
    /// Scratch of at least [`Linear::scratch_len`]`(batch)` floats (partial sums).
    pub scratch: &'a Buffer<f32>,
}

/// Records the backward of [`record_linear_forward`]: with `dz = dy ⊙ act'(y)`,
/// `dW [out][in] = Σ_b dz[b]ᵀ x[b]` and `db = Σ_b dz[b]` into `grads` at the layer's offsets,
/// reduced over the batch on the GPU in a fixed order (per-chunk partial sums in
/// `scratch`, then a second pass; deterministic, no atomics), and `dx = dz·W` when `dx` is
/// given. `accumulate = false` overwrites `dW`, `db` and `dx`; `true` adds to them (e.g. an
/// input feeding several MLPs). `batch = 0`: `dx` is untouched and the weight gradients
/// become zero (overwrite) or stay (accumulate).
pub fn record_linear_backward<'a>(
    rec: &mut Recorder<'a>,
    layer: &Linear,
    bufs: &LinearBackward<'a>,
    batch: u32,
    accumulate: bool,
) -> Result<()> {
    const WHAT: &str = "linear backward";
    let mut p = layer.check(WHAT, bufs.params.len(), batch)?;
    p.accumulate = accumulate as u32;
    let (b, i, o) = (
        batch as usize,
        layer.inputs as usize,
        layer.outputs as usize,
    );
    need(WHAT, "gradient buffer", bufs.grads.len(), bufs.params.len())?;
    need(WHAT, "x", bufs.x.len(), b * i)?;
    need(WHAT, "y", bufs.y.len(), b * o)?;
    need(WHAT, "dy", bufs.dy.len(), b * o)?;
    need(
        WHAT,
        "scratch",
        bufs.scratch.len(),
        layer.scratch_len(batch),
    )?;
    if let Some(dx) = bufs.dx {
        need(WHAT, "dx", dx.len(), b * i)?;
    }
    if batch == 0 && accumulate {
        return Ok(());
    }
    let ctx = rec.ctx();
    let kernels = layer.kernels.resolve(ctx.info());
    let rk = ctx.kernel::<LinearParams>(gpu::shaders::LINEAR_BACKWARD_WEIGHT, "reduce", 5)?;
    let wbind = [
        bufs.x.bind(),
        bufs.y.bind(),
        bufs.dy.bind(),
        bufs.scratch.bind(),
        bufs.grads.bind(),
    ];
    let elems = layer.param_count() as u32;
    // chunks·elems ≤ scratch.len() (checked) fits u32 on any bindable buffer.
    if kernels == LinearKernels::Shuffle {
        let wk = ctx.kernel::<LinearParams>(
            gpu::shaders::LINEAR_BACKWARD_WEIGHT_SHUFFLE,
            "partials",
            4,
        )?;
        // x: groups of SHUFFLE_BLOCK lanes per chunk; y: column blocks (bias included);
        // z: output blocks.
        let groups = [
            (p.chunks * SHUFFLE_BLOCK).div_ceil(WG),
            (layer.inputs + 1).div_ceil(SHUFFLE_BLOCK),
            layer.outputs.div_ceil(SHUFFLE_BLOCK),
        ];
        rec.dispatch(&wk, &wbind[..4], &p, groups)?;
    } else {
        let wk = ctx.kernel::<LinearParams>(gpu::shaders::LINEAR_BACKWARD_WEIGHT, "partials", 5)?;
        rec.dispatch(
            &wk,
            &wbind,
            &p,
            // Blocks of input columns; the bias column is the last block's (see the shader).
            blocked(p.chunks * layer.outputs, layer.inputs.max(1), BLK),
        )?;
    }
    rec.dispatch(&rk, &wbind, &p, gpu::groups_for(elems, WG))?;
    if batch > 0 {
        record_linear_backward_input(rec, layer, bufs, batch, accumulate)?;
    }
    Ok(())
}

/// A chain of [`Linear`] layers whose parameters lie contiguously in a flat buffer from
/// `offset`: `W0 [d1][d0], b0 [d1], W1 [d2][d1], b1 [d2], …` (floats).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mlp {
    layers: Vec<Linear>,
    offset: u32,
}

impl Mlp {
    /// An MLP with widths `dims = [in, hidden…, out]` (at least two), one activation per
    /// layer (`acts.len() == dims.len() − 1`), parameters from float `offset` of the flat
    /// buffer.
    pub fn new(dims: &[u32], acts: &[Activation], offset: u32) -> Result<Mlp> {
        if dims.len() < 2 || acts.len() + 1 != dims.len() {
            return Err(Error::invalid(format!(
                "MLP: {} widths need {} activations, got {}",
                dims.len(),
                dims.len().saturating_sub(1),
                acts.len()
            )));
        }
        let mut at = offset as u64;
        let mut layers = Vec::with_capacity(acts.len());
        for (w, &act) in dims.windows(2).zip(acts) {
            let (i, o) = (w[0], w[1]);
            if i == 0 || o == 0 || i > MAX_WIDTH || o > MAX_WIDTH {
                return Err(Error::invalid(format!(
                    "MLP: layer widths {i}→{o} outside 1..={MAX_WIDTH}"
                )));
            }
            let w_off = at;
            let b_off = w_off + i as u64 * o as u64;
            at = b_off + o as u64;
            if at > u32::MAX as u64 {
                return Err(Error::invalid("MLP: parameters beyond 32-bit offsets"));
            }
            layers.push(Linear {
                inputs: i,
                outputs: o,
                act,
                w_off: w_off as u32,
                b_off: b_off as u32,
                kernels: LinearKernels::Auto,
            });
        }
        Ok(Mlp { layers, offset })
    }

    /// The layers, first to last.
    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    /// Records every layer with `kernels` (default [`LinearKernels::Auto`]).
    pub fn set_kernels(&mut self, kernels: LinearKernels) {
        for l in &mut self.layers {
            l.kernels = kernels;
        }
    }

    /// First float of this MLP's parameters in the flat buffer.
    pub fn offset(&self) -> u32 {
        self.offset
    }

    /// Float offset just past this MLP's parameters (where the next MLP may start).
    pub fn end(&self) -> u32 {
        self.offset + self.param_count() as u32
    }

    /// Number of parameters (floats) of all layers.
    pub fn param_count(&self) -> usize {
        self.layers.iter().map(Linear::param_count).sum()
    }

    /// Input width.
    pub fn inputs(&self) -> u32 {
        self.layers[0].inputs
    }

    /// Output width.
    pub fn outputs(&self) -> u32 {
        self.layers[self.layers.len() - 1].outputs
    }

    /// Writes PyTorch `nn.Linear`'s default initialisation into `params[offset..end]` of the
    /// flat host buffer: `W` and `b` uniform in `±1/√in` (Kaiming-uniform with `a = √5`),
    /// deterministic for `seed`.
    pub fn init(&self, params: &mut [f32], seed: u64) -> Result<()> {
        if params.len() < self.end() as usize {
            return Err(Error::invalid(format!(
                "MLP init: {} floats given, parameters end at {}",
                params.len(),
                self.end()
            )));
        }
        let mut rng = crate::rng::Rng::new(seed);
        for l in &self.layers {
            let bound = 1.0 / (l.inputs as f32).sqrt();
            let n = l.outputs as usize * l.inputs as usize;
            for p in &mut params[l.w_off as usize..l.w_off as usize + n] {
                *p = rng.range(-bound, bound);
            }
            for p in &mut params[l.b_off as usize..l.b_off as usize + l.outputs as usize] {
                *p = rng.range(-bound, bound);
            }
        }
        Ok(())
    }

    /// Records the forward over `batch` rows of `x [batch][inputs]`; every layer's output
    /// is kept in `ws` (the last, [`MlpWorkspace::output`], is the MLP's output).
    pub fn record_forward<'a>(
        &self,
        rec: &mut Recorder<'a>,
        params: &'a Buffer<f32>,
        x: &'a Buffer<f32>,
        ws: &'a MlpWorkspace,
        batch: u32,
    ) -> Result<()> {
        ws.check(self, batch)?;
        let mut input = x;
        for (l, y) in self.layers.iter().zip(&ws.acts) {
            record_linear_forward(rec, l, params, input, y, batch)?;
            input = y;
        }
        Ok(())
    }

    /// Records the backward of [`Mlp::record_forward`] (same `x`, `ws`, `batch`, recorded
    /// earlier) for `dy [batch][outputs]`: every layer's `dW`, `db` into `grads` at this
    /// MLP's offsets, and `dx [batch][inputs]` when given. `accumulate`: see
    /// [`record_linear_backward`] (applies to the weight gradients and `dx`; hidden
    /// gradients are always overwritten in `ws`).
    #[allow(clippy::too_many_arguments)]
    pub fn record_backward<'a>(
        &self,
        rec: &mut Recorder<'a>,
        params: &'a Buffer<f32>,
        x: &'a Buffer<f32>,
        dy: &'a Buffer<f32>,
        dx: Option<&'a Buffer<f32>>,
        grads: &'a Buffer<f32>,
        ws: &'a MlpWorkspace,
        batch: u32,
        accumulate: bool,
    ) -> Result<()> {
        ws.check(self, batch)?;
        let n = self.layers.len();
        let mut d_out = dy;
        for k in (0..n).rev() {
            let l = &self.layers[k];
            let (input, d_in, acc) = if k == 0 {
                (x, dx, accumulate)
            } else {
                (&ws.acts[k - 1], Some(&ws.hidden_grads[k % 2]), false)
            };
            let bufs = LinearBackward {
                params,
                x: input,
                y: &ws.acts[k],
                dy: d_out,
                dx: d_in,
                grads,
                scratch: &ws.scratch,
            };
            // Hidden dx always overwrites; weight grads follow `accumulate`.
            if acc == accumulate {
                record_linear_backward(rec, l, &bufs, batch, accumulate)?;
            } else {
                record_linear_backward(
                    rec,
                    l,
                    &LinearBackward { dx: None, ..bufs },
                    batch,
                    accumulate,
                )?;
                record_linear_backward_input(rec, l, &bufs, batch, false)?;
            }
            if let Some(d) = d_in {
                d_out = d;
            }
        }
        Ok(())
    }
}

/// Records only `dx = (dy ⊙ act'(y))·W` of [`record_linear_backward`] (`bufs.dx` required;
/// `grads` and `scratch` unused).
fn record_linear_backward_input<'a>(
    rec: &mut Recorder<'a>,
    layer: &Linear,
    bufs: &LinearBackward<'a>,
    batch: u32,
    accumulate: bool,
) -> Result<()> {
    let Some(dx) = bufs.dx else {
        return Ok(());
    };
    let mut p = layer.check("linear backward", bufs.params.len(), batch)?;
    p.accumulate = accumulate as u32;
    if batch == 0 {
        return Ok(());
    }
    let (spirv, block) = match layer.kernels.resolve(rec.ctx().info()) {
        LinearKernels::Shuffle => (gpu::shaders::LINEAR_BACKWARD_INPUT_SHUFFLE, SHUFFLE_BLOCK),
        _ => (gpu::shaders::LINEAR_BACKWARD_INPUT, BLK),
    };
    let k = rec.ctx().kernel::<LinearParams>(spirv, "main", 4)?;
    rec.dispatch(
        &k,
        &[bufs.params.bind(), bufs.y.bind(), bufs.dy.bind(), dx.bind()],
        &p,
        blocked(batch, layer.inputs, block),
    )
}

/// Grow-only device buffers of one [`Mlp`]'s forward and backward: every layer's output
/// `[capacity][out_l]`, two ping-pong hidden-gradient buffers and the partial-sum scratch.
/// Call [`MlpWorkspace::ensure`] before recording (it may reallocate); record with `&self`.
pub struct MlpWorkspace {
    acts: Vec<Buffer<f32>>,
    hidden_grads: [Buffer<f32>; 2],
    scratch: Buffer<f32>,
    dims: Vec<u32>,
    capacity: u32,
}

impl MlpWorkspace {
    /// A workspace for `mlp` over up to `batch` rows.
    pub fn new(ctx: &Context, mlp: &Mlp, batch: u32) -> Result<MlpWorkspace> {
        let mut ws = MlpWorkspace {
            acts: Vec::new(),
            hidden_grads: [ctx.buffer_uninit(1)?, ctx.buffer_uninit(1)?],
            scratch: ctx.buffer_uninit(1)?,
            dims: Vec::new(),
            capacity: 0,
        };
        ws.alloc(ctx, mlp, batch)?;
        Ok(ws)
    }

    fn dims_of(mlp: &Mlp) -> Vec<u32> {
        mlp.layers.iter().map(|l| l.outputs).collect()
    }

    fn alloc(&mut self, ctx: &Context, mlp: &Mlp, batch: u32) -> Result<()> {
        let b = batch.max(1) as usize;
        let mut acts = Vec::with_capacity(mlp.layers.len());
        for l in &mlp.layers {
            acts.push(ctx.buffer_uninit(b * l.outputs as usize)?);
        }
        let hidden = mlp.layers[1..]
            .iter()
            .map(|l| l.inputs as usize)
            .max()
            .unwrap_or(1);
        // Scratch for every batch up to `b`: a batch never has more than
        // min(1024, ⌈b/64⌉) chunks (see `rows_per_chunk`).
        let chunks = (b as u32).div_ceil(64).min(1024) as usize;
        let scratch = mlp
            .layers
            .iter()
            .map(|l| chunks * l.param_count())
            .max()
            .unwrap_or(1);
        self.hidden_grads = [
            ctx.buffer_uninit(b * hidden)?,
            ctx.buffer_uninit(b * hidden)?,
        ];
        self.scratch = ctx.buffer_uninit(scratch.max(1))?;
        self.acts = acts;
        self.dims = Self::dims_of(mlp);
        self.capacity = b as u32;
        Ok(())
    }

    /// Makes room for `batch` rows of `mlp` (grows by 1.5×; never shrinks). Contents are
    /// undefined after a reallocation.
    pub fn ensure(&mut self, ctx: &Context, mlp: &Mlp, batch: u32) -> Result<()> {
        if batch <= self.capacity && self.dims == Self::dims_of(mlp) {
            return Ok(());
        }
        let grown = (self.capacity as u64 * 3 / 2).min(u32::MAX as u64) as u32;
        self.alloc(ctx, mlp, batch.max(grown))
    }

    /// Rows the buffers hold.
    pub fn capacity(&self) -> u32 {
        self.capacity
    }

    /// Output of layer `layer` (post-activation), `[capacity][out_layer]`; `None` past the
    /// last layer.
    pub fn activation(&self, layer: usize) -> Option<&Buffer<f32>> {
        self.acts.get(layer)
    }

    /// The MLP's output `[capacity][outputs]` (the last layer's activation).
    pub fn output(&self) -> &Buffer<f32> {
        &self.acts[self.acts.len() - 1]
    }

    fn check(&self, mlp: &Mlp, batch: u32) -> Result<()> {
        if batch > self.capacity || self.dims != Self::dims_of(mlp) {
            return Err(Error::invalid(format!(
                "MLP workspace holds {} rows of another shape or fewer than the batch of {batch}; \
                 call ensure first",
                self.capacity
            )));
        }
        Ok(())
    }
}
