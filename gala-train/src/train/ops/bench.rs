//! Timing of the MLP ops against their CPU twin (`gala-train bench mlp`; a benchmark, not a
//! test: it prints one line with the ratio).

use super::mlp::{Activation, LinearKernels, Mlp, MlpWorkspace};
use super::reference;
use crate::gpu::Context;
use crate::Result;
use std::time::Instant;

/// Milliseconds of one MLP forward + backward (weights, biases and `dx`).
#[derive(Clone, Copy, Debug)]
pub struct MlpTiming {
    /// Rows.
    pub batch: u32,
    /// The kernels timed (resolved for the device).
    pub kernels: LinearKernels,
    /// GPU, best of the iterations, from the recorder's timestamps (device time).
    pub gpu_ms: f64,
    /// GPU forward part of the best run (timestamps; NaN without timestamp support).
    pub gpu_forward_ms: f64,
    /// GPU backward part of the best run (timestamps; NaN without timestamp support).
    pub gpu_backward_ms: f64,
    /// GPU, best wall-clock time of record + submit + wait.
    pub gpu_wall_ms: f64,
    /// CPU twin (f32, one thread), best of the iterations.
    pub cpu_ms: f64,
}

/// Times forward + backward of an MLP `dims` (ReLU hidden layers, identity output) over
/// `batch` random rows, `iters` times each (best kept), on `ctx` with
/// [`LinearKernels::Uniform`] (the baseline) and [`LinearKernels::Shuffle`] (where the
/// device's subgroups allow it, else Uniform again), interleaved in the same run, and on
/// the f32 twin; prints one line per kernel family with the ratios (the device's default,
/// [`LinearKernels::Auto`], is one of the two). Returns `[uniform, shuffle]`.
pub fn bench_mlp(ctx: &Context, dims: &[u32], batch: u32, iters: u32) -> Result<[MlpTiming; 2]> {
    let mut acts = vec![Activation::Relu; dims.len().saturating_sub(1)];
    if let Some(a) = acts.last_mut() {
        *a = Activation::Identity;
    }
    let mut mlps = [Mlp::new(dims, &acts, 0)?, Mlp::new(dims, &acts, 0)?];
    mlps[0].set_kernels(LinearKernels::Uniform);
    mlps[1].set_kernels(LinearKernels::Shuffle);
    let mlp = &mlps[1];
    let mut params = vec![0f32; mlp.param_count()];
    mlp.init(&mut params, 7)?;
    let mut rng = crate::rng::Rng::new(11);
    let b = batch as usize;
    let x: Vec<f32> = (0..b * mlp.inputs() as usize)
        .map(|_| rng.range(-1.0, 1.0))
        .collect();
    let dy: Vec<f32> = (0..b * mlp.outputs() as usize)
        .map(|_| rng.range(-1.0, 1.0))
        .collect();
    let pbuf = ctx.upload(&params)?;
    let gbuf = ctx.buffer::<f32>(params.len())?;
    let xbuf = ctx.upload(&x)?;
    let dybuf = ctx.upload(&dy)?;
    let dxbuf = ctx.buffer::<f32>(x.len().max(1))?;
    let ws = MlpWorkspace::new(ctx, mlp, batch)?;
    let mut out = mlps.each_ref().map(|m| MlpTiming {
        batch,
        kernels: m.layers()[0].kernels.resolve(ctx.info()),
        gpu_ms: f64::MAX,
        gpu_forward_ms: f64::NAN,
        gpu_backward_ms: f64::NAN,
        gpu_wall_ms: f64::MAX,
        cpu_ms: f64::MAX,
    });
    let mut cpu_ms = f64::MAX;
    for _ in 0..iters.max(1) {
        for (mlp, t_out) in mlps.iter().zip(&mut out) {
            let t0 = Instant::now();
            let mut rec = ctx.record()?;
            rec.timestamp("start");
            mlp.record_forward(&mut rec, &pbuf, &xbuf, &ws, batch)?;
            rec.timestamp("forward");
            mlp.record_backward(
                &mut rec,
                &pbuf,
                &xbuf,
                &dybuf,
                Some(&dxbuf),
                &gbuf,
                &ws,
                batch,
                false,
            )?;
            rec.timestamp("end");
            let t = rec.submit_wait()?;
            t_out.gpu_wall_ms = t_out.gpu_wall_ms.min(t0.elapsed().as_secs_f64() * 1e3);
            if let (Some(ms), Some(f), Some(b)) = (
                t.between("start", "end"),
                t.between("start", "forward"),
                t.between("forward", "end"),
            ) {
                if ms < t_out.gpu_ms {
                    (t_out.gpu_ms, t_out.gpu_forward_ms, t_out.gpu_backward_ms) = (ms, f, b);
                }
            }
        }
        let t0 = Instant::now();
        let a = reference::mlp_forward(mlp, &params, &x, b);
        let mut grads = vec![0f32; params.len()];
        let dx = reference::mlp_backward(mlp, &params, &x, &a, &dy, b, &mut grads);
        std::hint::black_box((&dx, &grads));
        cpu_ms = cpu_ms.min(t0.elapsed().as_secs_f64() * 1e3);
    }
    for t in &mut out {
        t.cpu_ms = cpu_ms;
        if t.gpu_ms == f64::MAX {
            t.gpu_ms = t.gpu_wall_ms;
        }
    }
    let base_ms = out[0].gpu_ms;
    for t in &out {
        eprintln!(
            "mlp {dims:?} B={batch} {:?}: GPU {:.2} ms (forward {:.2} + backward {:.2}; wall \
             {:.2}), CPU twin {cpu_ms:.2} ms, GPU/CPU {:.2}, baseline/this {:.2}x",
            t.kernels,
            t.gpu_ms,
            t.gpu_forward_ms,
            t.gpu_backward_ms,
            t.gpu_wall_ms,
            t.gpu_ms / cpu_ms,
            base_ms / t.gpu_ms
        );
    }
    Ok(out)
}
