//! Adam over flat parameter ranges (`shaders/adam.wgsl`) and the row gather
//! (`shaders/gather_rows.wgsl`) that resizes per-row state; CPU twins in
//! [`super::reference`].

use crate::gpu::{self, Buffer, Context, Recorder};
use crate::{Error, Result};

const WG: u32 = 64;

/// Adam's constants (shared by all parameter groups).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    /// First-moment decay β1 (0.9).
    pub beta1: f32,
    /// Second-moment decay β2 (0.999).
    pub beta2: f32,
    /// Denominator epsilon (Scaffold-GS: 1e-15).
    pub eps: f32,
}

impl Default for AdamConfig {
    /// β1 0.9, β2 0.999, eps 1e-15 (Scaffold-GS).
    fn default() -> Self {
        AdamConfig {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
        }
    }
}

impl AdamConfig {
    /// `(lr / (1 − β1^step), 1 / √(1 − β2^step))` computed in f64, for a 1-based `step`
    /// (`step = 0` is treated as 1).
    pub fn corrections(&self, lr: f32, step: u32) -> (f32, f32) {
        let t = step.max(1) as i32;
        let bc1 = 1.0 - (self.beta1 as f64).powi(t);
        let bc2 = 1.0 - (self.beta2 as f64).powi(t);
        ((lr as f64 / bc1) as f32, (1.0 / bc2.sqrt()) as f32)
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct AdamParams {
    offset: u32,
    len: u32,
    step_size: f32,
    inv_sqrt_bc2: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    row_width: u32,
}

/// Adam's moments `m`, `v` for one flat parameter buffer (same length and layout).
pub struct AdamState {
    m: Buffer<f32>,
    v: Buffer<f32>,
    len: usize,
}

impl AdamState {
    /// Zero moments for a parameter buffer of `len` floats.
    pub fn new(ctx: &Context, len: usize) -> Result<AdamState> {
        Ok(AdamState {
            m: ctx.buffer(len.max(1))?,
            v: ctx.buffer(len.max(1))?,
            len,
        })
    }

    /// Floats of parameter state held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// No state held.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// First moments `[len]`.
    pub fn m(&self) -> &Buffer<f32> {
        &self.m
    }

    /// Second moments `[len]`.
    pub fn v(&self) -> &Buffer<f32> {
        &self.v
    }

    /// Records one Adam step of the group `params[offset..offset + len]` with gradients at
    /// the same positions of `grads`, learning rate `lr` and 1-based `step` (bias
    /// corrections `1 − β^step`). One dispatch; `len = 0` records nothing. Updates
    /// `params`, `m`, `v` in place.
    #[allow(clippy::too_many_arguments)]
    pub fn record_step<'a>(
        &'a self,
        rec: &mut Recorder<'a>,
        params: &'a Buffer<f32>,
        grads: &'a Buffer<f32>,
        offset: u32,
        len: u32,
        lr: f32,
        step: u32,
        cfg: &AdamConfig,
    ) -> Result<()> {
        self.record(rec, params, grads, offset, len, lr, step, cfg, None)
    }

    /// [`AdamState::record_step`] on a group of rows of `row_width` floats where only rows
    /// `r` with `keep[r] != 0` are stepped; the others keep their parameters and moments
    /// (sparse Adam: 3DGS's `SparseGaussianAdam`, Scaffold-GS's visible-anchor masks).
    /// `len` must be whole rows and `keep` hold `len / row_width` flags.
    #[allow(clippy::too_many_arguments)]
    pub fn record_step_masked<'a>(
        &'a self,
        rec: &mut Recorder<'a>,
        params: &'a Buffer<f32>,
        grads: &'a Buffer<f32>,
        offset: u32,
        len: u32,
        lr: f32,
        step: u32,
        cfg: &AdamConfig,
        keep: &'a Buffer<u32>,
        row_width: u32,
    ) -> Result<()> {
        if row_width == 0
            || !len.is_multiple_of(row_width)
            || keep.len() < (len / row_width) as usize
        {
            return Err(Error::invalid(format!(
                "masked Adam: {len} floats in rows of {row_width} need as many flags (have {})",
                keep.len()
            )));
        }
        let mask = Some((keep, row_width));
        self.record(rec, params, grads, offset, len, lr, step, cfg, mask)
    }

    #[allow(clippy::too_many_arguments)]
    fn record<'a>(
        &'a self,
        rec: &mut Recorder<'a>,
        params: &'a Buffer<f32>,
        grads: &'a Buffer<f32>,
        offset: u32,
        len: u32,
        lr: f32,
        step: u32,
        cfg: &AdamConfig,
        mask: Option<(&'a Buffer<u32>, u32)>,
    ) -> Result<()> {
        let end = offset as u64 + len as u64;
        if end > self.len as u64 || end > params.len() as u64 || end > grads.len() as u64 {
            return Err(Error::invalid(format!(
                "Adam: group [{offset}, {end}) past the parameters ({}), gradients ({}) or \
                 state ({})",
                params.len(),
                grads.len(),
                self.len
            )));
        }
        if len == 0 {
            return Ok(());
        }
        let (step_size, inv_sqrt_bc2) = cfg.corrections(lr, step);
        let p = AdamParams {
            offset,
            len,
            step_size,
            inv_sqrt_bc2,
            beta1: cfg.beta1,
            beta2: cfg.beta2,
            eps: cfg.eps,
            row_width: mask.map_or(0, |m| m.1),
        };
        let ctx = rec.ctx();
        let mut bind = vec![params.bind(), grads.bind(), self.m.bind(), self.v.bind()];
        let k = match mask {
            None => ctx.kernel::<AdamParams>(gpu::shaders::ADAM, "main", 4)?,
            Some((keep, _)) => {
                bind.push(keep.bind());
                ctx.kernel::<AdamParams>(gpu::shaders::ADAM, "masked", 5)?
            }
        };
        rec.dispatch(&k, &bind, &p, gpu::groups_for(len, WG))
    }

    /// Resizes the state when rows of a per-row parameter buffer (`[rows][row_width]`,
    /// the whole state) are kept, reordered, dropped or added: new row `r` takes old row
    /// `keep[r]`, or zero moments where `keep[r] == u32::MAX` (a new row). Runs its own
    /// submission (a GPU gather) and waits.
    pub fn remap_rows(&mut self, ctx: &Context, keep: &[u32], row_width: u32) -> Result<()> {
        if row_width == 0 || !self.len.is_multiple_of(row_width as usize) {
            return Err(Error::invalid(format!(
                "Adam remap: state of {} floats is not whole rows of {row_width}",
                self.len
            )));
        }
        let old_rows = self.len / row_width as usize;
        if let Some(bad) = keep
            .iter()
            .find(|&&k| k != u32::MAX && k as usize >= old_rows)
        {
            return Err(Error::invalid(format!(
                "Adam remap: row {bad} kept but only {old_rows} rows exist"
            )));
        }
        let new_len = keep.len() * row_width as usize;
        let m = ctx.buffer_uninit::<f32>(new_len.max(1))?;
        let v = ctx.buffer_uninit::<f32>(new_len.max(1))?;
        let index = ctx.upload(if keep.is_empty() { &[u32::MAX] } else { keep })?;
        let mut rec = ctx.record()?;
        record_gather_rows(&mut rec, &self.m, &m, &index, keep.len() as u32, row_width)?;
        record_gather_rows(&mut rec, &self.v, &v, &index, keep.len() as u32, row_width)?;
        rec.submit_wait()?;
        self.m = m;
        self.v = v;
        self.len = new_len;
        Ok(())
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct GatherParams {
    rows: u32,
    width: u32,
    src_rows: u32,
    pad: u32,
}

/// Records `dst[r][j] = src[index[r]][j]` for `r < rows`, `j < width` (row-major, `width`
/// floats per row); `index[r]` at or past `src`'s rows (`src.len() / width`; `u32::MAX`
/// marks a new row) writes a zero row. `dst` is overwritten in its first `rows·width`
/// floats; `rows = 0` records nothing.
pub fn record_gather_rows<'a>(
    rec: &mut Recorder<'a>,
    src: &'a Buffer<f32>,
    dst: &'a Buffer<f32>,
    index: &'a Buffer<u32>,
    rows: u32,
    width: u32,
) -> Result<()> {
    if width == 0 {
        return Err(Error::invalid("gather rows: row width 0"));
    }
    let total = rows as u64 * width as u64;
    if total > u32::MAX as u64 || (src.len() as u64) > u32::MAX as u64 {
        return Err(Error::invalid("gather rows: too large for 32-bit indexing"));
    }
    if index.len() < rows as usize || (dst.len() as u64) < total {
        return Err(Error::invalid(format!(
            "gather rows: {rows} rows of {width} need an index of {rows} and a destination \
             of {total} floats (have {} and {})",
            index.len(),
            dst.len()
        )));
    }
    if rows == 0 {
        return Ok(());
    }
    let p = GatherParams {
        rows,
        width,
        src_rows: (src.len() / width as usize) as u32,
        pad: 0,
    };
    let k = rec
        .ctx()
        .kernel::<GatherParams>(gpu::shaders::GATHER_ROWS, "main", 3)?;
    rec.dispatch(
        &k,
        &[src.bind(), index.bind(), dst.bind()],
        &p,
        gpu::groups_for(total as u32, WG),
    )
}
