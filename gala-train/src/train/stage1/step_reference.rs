//! CPU twin of one [`Stage1Trainer::train_step`](super::trainer::Stage1Trainer::train_step)
//! without the instance loss and without densification, composed only of the ops' own
//! twins: frustum culling of the anchors ([`super::reference::cull_anchors`]) → decode of
//! the kept ones ([`super::reference`], [`crate::train::ops::reference`]) → project / bin /
//! rasterize ([`crate::raster::reference`], colours, linear opacities and linear scales
//! given, as the trainer's `GpuScene::decoded`) → L1 + D-SSIM
//! ([`crate::train::loss::reference`]) → rasterizer backward → assemble backward + volume
//! regulariser → the four MLP backwards → inputs backward → Adam with the trainer's groups
//! and learning rates ([`super::trainer::group_rates`]), dense (culled anchors' rows have
//! zero gradient). This is the trainer's default step path
//! ([`super::trainer::StepVariant::Fast`]).
//!
//! The state is the trainer's own [`TrainerState`] (read with
//! [`Stage1Trainer::state`](super::trainer::Stage1Trainer::state)), so a GPU step and a twin
//! step start from the same numbers. Multithreaded where the raster twins are (rayon, by
//! Gaussian and by tile); the MLP, assemble, loss and Adam twins run on one thread.

use super::config::Stage1Config;
use super::reference::{self as r, DecodeDims};
use super::trainer::{group_rates, Decoders, TrainView, TrainerState};
use crate::raster::backward::{grad_stride, slot};
use crate::raster::reference::{
    bin, project, project_one_vjp, rasterize, rasterize_backward, CameraModel, OutputGrads,
    RasterInputs,
};
use crate::train::loss::{photometric_loss, LossTerms};
use crate::train::ops::reference::{adam_step, mlp_backward, mlp_forward};
use crate::train::ops::AdamConfig;
use crate::{Error, Result};
use std::time::Instant;

/// Loss terms, gradients and timing of one twin step.
#[derive(Clone, Debug)]
pub struct TwinStep {
    /// L1, SSIM and `(1 − λ)·L1 + λ·(1 − SSIM)` (the volume regulariser is in the
    /// gradients only, as on the GPU).
    pub terms: LossTerms<f32>,
    /// Gradients in [`Stage1Trainer::gradients`](super::trainer::Stage1Trainer::gradients)'s
    /// order: decoders (flat), offsets `[N][K][3]`, `f_g [N][F]`, `f_s [N][S]`,
    /// log-scaling `[N][6]`.
    pub grads: [Vec<f32>; 5],
    /// Tile–Gaussian intersections of the forward.
    pub intersections: usize,
    /// Anchors frustum culling kept, ascending ([`r::cull_anchors`]).
    pub kept: Vec<u32>,
    /// Wall milliseconds in the trainer's phase order: decode, rasterize, photometric
    /// loss, instance loss (always 0 here), rasterizer backward, decoder backward, Adam.
    pub phase_ms: [f64; 7],
}

/// Forward and backward of view `view` at `state` (nothing updated): the loss terms and the
/// gradients of every group, with the phase timing (Adam's slot 0).
pub fn gradients_reference(
    cfg: &Stage1Config,
    decoders: &Decoders,
    state: &TrainerState,
    view: &TrainView<'_>,
    background: [f32; 3],
) -> Result<TwinStep> {
    let all = &state.anchors;
    let full = DecodeDims {
        n: all.len(),
        k: cfg.k,
        feat_dim: cfg.feat_dim,
        ins_dim: cfg.ins_dim,
    };
    if state.decoders.len() != decoders.param_count()
        || all.k != cfg.k
        || all.feat_dim != cfg.feat_dim
        || all.seg_dim != cfg.seg_dim
    {
        return Err(Error::invalid(
            "step twin: state does not match the configuration (sizes differ)",
        ));
    }
    let cam = view.camera;
    let model = CameraModel::<f32>::new(cam);
    let params = &state.decoders;
    let mut phase = [0f64; 7];
    let mut clock = Instant::now();
    let mut lap = |k: usize| {
        phase[k] = clock.elapsed().as_secs_f64() * 1e3;
        clock = Instant::now();
    };

    // Frustum culling, then the kept anchors' rows in anchor order (as the trainer's
    // gathers): everything below runs on those rows only.
    let mut kept = r::cull_anchors(&full, cam, &all.positions, &all.offsets, &all.log_scaling);
    if kept.is_empty() {
        // A view that shows no anchor decodes them all (as the trainer).
        kept = (0..full.n as u32).collect();
    }
    let a = Rows {
        positions: take_rows(&all.positions, &kept, 3),
        feats: take_rows(&all.feats, &kept, cfg.feat_dim),
        seg_feats: take_rows(&all.seg_feats, &kept, cfg.seg_dim),
        offsets: take_rows(&all.offsets, &kept, cfg.k * 3),
        log_scaling: take_rows(&all.log_scaling, &kept, 6),
    };
    let dims = DecodeDims {
        n: kept.len(),
        ..full
    };
    let (n, m, d) = (dims.n, dims.gaussians(), dims.ins_dim);

    // Decode: inputs → 4 MLPs → assemble.
    let inputs = r::decode_inputs(&dims, &a.positions, &a.feats, model.center);
    let acts = [
        mlp_forward(&decoders.opacity, params, &inputs, n),
        mlp_forward(&decoders.cov, params, &inputs, n),
        mlp_forward(&decoders.color, params, &inputs, n),
        mlp_forward(&decoders.ins, params, &a.seg_feats, n),
    ];
    let out = |i: usize| acts[i].last().map_or(&[][..], |v| v.as_slice());
    let (opacity, cov, color, ins) = (out(0), out(1), out(2), out(3));
    let g = r::assemble(&dims, &a.positions, &a.offsets, &a.log_scaling, cov, ins);
    lap(0);

    // Rasterize with colours, linear opacities and linear scales given.
    let means: &[[f32; 3]] = bytemuck::cast_slice(&g.means);
    let scales: &[[f32; 3]] = bytemuck::cast_slice(&g.scales);
    let quats: &[[f32; 4]] = bytemuck::cast_slice(&g.quats);
    let splats = project(&model, means, quats, scales, &opacity[..m]);
    let bins = bin(&splats, cam.width, cam.height);
    let inp = RasterInputs {
        splats: &splats,
        colors: &color[..m * 3],
        channels: 3,
        features: &g.features,
        feature_dim: d,
        background: &background,
        width: cam.width,
        height: cam.height,
    };
    let image = rasterize(&inp, &bins);
    lap(1);

    let (w, h) = (cam.width as usize, cam.height as usize);
    let (terms, d_color) =
        photometric_loss(&image.color, view.rgb, view.valid, w, h, cfg.lambda_dssim)?;
    if !terms.total.is_finite() {
        return Err(Error::invalid(format!(
            "step twin: non-finite loss at step {} (view {})",
            state.step, cam.name
        )));
    }
    lap(2);
    lap(3);

    // Rasterizer backward: compositor, then the projection's VJP per visible Gaussian
    // (linear opacity: ∂L/∂opacity is the record's; culled Gaussians get nothing).
    let og = OutputGrads {
        color: &d_color,
        features: &[],
        depth: &[],
        alpha: &[],
    };
    let rg = rasterize_backward(&inp, &bins, &image, &og, true);
    let stride = grad_stride(3, d as u32) as usize;
    let mut record = vec![0f32; m * stride];
    let (mut g_means, mut g_scales, mut g_quats) =
        (vec![0f32; m * 3], vec![0f32; m * 3], vec![0f32; m * 4]);
    let mut g_opacity = vec![0f32; m];
    for i in 0..m {
        let s = &rg.splats[i];
        let rec = &mut record[i * stride..(i + 1) * stride];
        rec[slot::MEAN2D..slot::MEAN2D + 2].copy_from_slice(&s.mean2d);
        rec[slot::CONIC..slot::CONIC + 3].copy_from_slice(&s.conic);
        rec[slot::OPACITY] = s.opacity;
        rec[slot::DEPTH] = s.depth;
        rec[slot::MEAN2D_ABS..slot::MEAN2D_ABS + 2].copy_from_slice(&rg.mean2d_abs[i]);
        rec[slot::COLOR..slot::COLOR + 3].copy_from_slice(&rg.colors[i * 3..i * 3 + 3]);
        rec[slot::COLOR + 3..].copy_from_slice(&rg.features[i * d..(i + 1) * d]);
        if splats[i].visible() {
            let (vm, vq, vs) = project_one_vjp(&model, means[i], quats[i], scales[i], s);
            g_means[i * 3..i * 3 + 3].copy_from_slice(&vm);
            g_quats[i * 4..i * 4 + 4].copy_from_slice(&vq);
            g_scales[i * 3..i * 3 + 3].copy_from_slice(&vs);
            g_opacity[i] = s.opacity;
        }
    }
    lap(4);

    // Decoder backward: assemble (+ volume regulariser) → MLPs → inputs. The regulariser's
    // weight counts every anchor's Gaussians, culled ones included (as the trainer).
    let reg = cfg.lambda_scale / full.gaussians().max(1) as f32;
    let ag = r::assemble_backward(
        &dims,
        &a.offsets,
        &a.log_scaling,
        cov,
        opacity,
        &g_means,
        &g_scales,
        &g_quats,
        &record,
        stride,
        reg,
    );
    let mut d_mlp = vec![0f32; params.len()];
    let dec = [
        &decoders.opacity,
        &decoders.cov,
        &decoders.color,
        &decoders.ins,
    ];
    let dy: [&[f32]; 4] = [&g_opacity, &ag.cov, &ag.color, &ag.ins];
    let mut d_inputs: Vec<Vec<f32>> = Vec::with_capacity(4);
    for i in 0..4 {
        let x = if i == 3 { &a.seg_feats } else { &inputs };
        d_inputs.push(mlp_backward(
            dec[i], params, x, &acts[i], dy[i], n, &mut d_mlp,
        ));
    }
    let d_seg = d_inputs.pop().unwrap_or_default();
    let geo: Vec<&[f32]> = d_inputs.iter().map(|v| v.as_slice()).collect();
    let d_feats = r::inputs_backward(&dims, &geo);
    // Back to anchor rows: culled anchors get exactly zero.
    let put = |g: &[f32], w: usize| put_rows(g, &kept, full.n, w);
    let grads = [
        d_mlp,
        put(&ag.offsets, cfg.k * 3),
        put(&d_feats, cfg.feat_dim),
        put(&d_seg, cfg.seg_dim),
        put(&ag.log_scaling, 6),
    ];
    lap(5);
    Ok(TwinStep {
        terms,
        grads,
        intersections: bins.gaussian_ids.len(),
        kept,
        phase_ms: phase,
    })
}

/// The per-anchor inputs of the kept rows.
struct Rows {
    positions: Vec<f32>,
    feats: Vec<f32>,
    seg_feats: Vec<f32>,
    offsets: Vec<f32>,
    log_scaling: Vec<f32>,
}

/// Rows `rows` of `src` (`w` floats each), in that order.
fn take_rows(src: &[f32], rows: &[u32], w: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows.len() * w);
    for &r in rows {
        out.extend_from_slice(&src[r as usize * w..(r as usize + 1) * w]);
    }
    out
}

/// `n` rows of `w` floats, row `rows[i]` = row `i` of `src`, every other row zero.
fn put_rows(src: &[f32], rows: &[u32], n: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0f32; n * w];
    for (i, &r) in rows.iter().enumerate() {
        out[r as usize * w..(r as usize + 1) * w].copy_from_slice(&src[i * w..(i + 1) * w]);
    }
    out
}

/// One whole twin step on view `view`: [`gradients_reference`], then Adam on every group
/// with the trainer's learning rates at `state.step` (1-based Adam step `state.step + 1`).
/// Updates `state` in place (parameters, moments, step) and returns the terms, gradients
/// and timing.
pub fn step_reference(
    cfg: &Stage1Config,
    decoders: &Decoders,
    state: &mut TrainerState,
    view: &TrainView<'_>,
    background: [f32; 3],
) -> Result<TwinStep> {
    let mut out = gradients_reference(cfg, decoders, state, view, background)?;
    let clock = Instant::now();
    if state.adam.len() != 5 {
        return Err(Error::invalid(
            "step twin: the state needs Adam moments of 5 groups",
        ));
    }
    let rates = group_rates(cfg, state.step, state.extent);
    let t = state.step + 1;
    let adam = AdamConfig::default();
    let mlps = [
        &decoders.opacity,
        &decoders.cov,
        &decoders.color,
        &decoders.ins,
    ];
    let a = &mut state.anchors;
    let values: [&mut Vec<f32>; 5] = [
        &mut state.decoders,
        &mut a.offsets,
        &mut a.feats,
        &mut a.seg_feats,
        &mut a.log_scaling,
    ];
    for (gi, (value, (m, v))) in values.into_iter().zip(state.adam.iter_mut()).enumerate() {
        let grad = &out.grads[gi];
        if m.len() < grad.len() || v.len() < grad.len() || value.len() < grad.len() {
            return Err(Error::invalid(
                "step twin: Adam moments shorter than their group",
            ));
        }
        if gi == 0 {
            for (mlp, &lr) in mlps.iter().zip(&rates[..4]) {
                let (off, len) = (mlp.offset() as usize, mlp.param_count());
                adam_step(value, grad, m, v, off, len, lr, t, &adam);
            }
        } else {
            // Dense, as the trainer: culled anchors' rows have zero gradient.
            adam_step(value, grad, m, v, 0, grad.len(), rates[3 + gi], t, &adam);
        }
    }
    state.step = t;
    out.phase_ms[6] = clock.elapsed().as_secs_f64() * 1e3;
    Ok(out)
}
