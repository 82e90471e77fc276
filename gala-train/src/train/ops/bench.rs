//! Timing of the MLP ops against their CPU twin (`gala-train bench mlp`; a benchmark, not a
//! test: it prints one line with the ratio).

use super::mlp::{Activation, Mlp, MlpWorkspace};
use super::reference;
use crate::gpu::Context;
use crate::Result;
use std::time::Instant;

/// Milliseconds of one MLP forward + backward (weights, biases and `dx`).
#[derive(Clone, Copy, Debug)]
pub struct MlpTiming {
    /// Rows.
    pub batch: u32,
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
/// `batch` random rows, `iters` times each (best kept), on `ctx` and on the f32 twin, and
/// prints one line with the ratio.
pub fn bench_mlp(ctx: &Context, dims: &[u32], batch: u32, iters: u32) -> Result<MlpTiming> {
    let mut acts = vec![Activation::Relu; dims.len().saturating_sub(1)];
    if let Some(a) = acts.last_mut() {
        *a = Activation::Identity;
    }
    let mlp = Mlp::new(dims, &acts, 0)?;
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
    let ws = MlpWorkspace::new(ctx, &mlp, batch)?;
    let (mut gpu_ms, mut gpu_wall_ms, mut cpu_ms) = (f64::MAX, f64::MAX, f64::MAX);
    let (mut gpu_fwd_ms, mut gpu_bwd_ms) = (f64::NAN, f64::NAN);
    for _ in 0..iters.max(1) {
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
        gpu_wall_ms = gpu_wall_ms.min(t0.elapsed().as_secs_f64() * 1e3);
        if let (Some(ms), Some(f), Some(b)) = (
            t.between("start", "end"),
            t.between("start", "forward"),
            t.between("forward", "end"),
        ) {
            if ms < gpu_ms {
                (gpu_ms, gpu_fwd_ms, gpu_bwd_ms) = (ms, f, b);
            }
        }
        let t0 = Instant::now();
        let a = reference::mlp_forward(&mlp, &params, &x, b);
        let mut grads = vec![0f32; params.len()];
        let dx = reference::mlp_backward(&mlp, &params, &x, &a, &dy, b, &mut grads);
        std::hint::black_box((&dx, &grads));
        cpu_ms = cpu_ms.min(t0.elapsed().as_secs_f64() * 1e3);
    }
    if gpu_ms == f64::MAX {
        gpu_ms = gpu_wall_ms;
    }
    eprintln!(
        "mlp {dims:?} B={batch}: GPU {gpu_ms:.2} ms (forward {gpu_fwd_ms:.2} + backward \
         {gpu_bwd_ms:.2}; wall {gpu_wall_ms:.2}), CPU twin {cpu_ms:.2} ms, GPU/CPU {:.2}",
        gpu_ms / cpu_ms
    );
    Ok(MlpTiming {
        batch,
        gpu_ms,
        gpu_forward_ms: gpu_fwd_ms,
        gpu_backward_ms: gpu_bwd_ms,
        gpu_wall_ms,
        cpu_ms,
    })
}
