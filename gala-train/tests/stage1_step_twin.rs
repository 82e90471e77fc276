//! The whole stage-1 step on the GPU against its CPU twin (`step_reference`), from the same
//! trainer state, on a small synthetic scene (64×48, 8 views, ≈900 anchors).
//! Skips without Vulkan unless GALA_REQUIRE_VULKAN=1. The instance loss is off (the twin has
//! none) and the run is long enough that no densification happens in these steps.
//!
//! Tolerances (the rasterizer's backward sums per-Gaussian gradients with float atomics,
//! so the GPU's order of summation differs from the twin's tile order):
//! * loss terms (L1, SSIM, total): |gpu − cpu| ≤ 1e-5·(1 + |cpu|);
//! * gradients, per group: max |gpu − cpu| ≤ GRAD_TOL · max |cpu| = 3e-5 (measured on
//!   lavapipe: decoders 4.4e-7, offsets 2.1e-6, f_g 2.3e-6, log-scaling 7.6e-7; f_s has
//!   no gradient without the instance loss and must be exactly zero on both sides);
//! * updated parameters: Adam's first step moves every element by ≈ ±lr whatever the
//!   gradient's size, so an element whose gradient is inside the atomics' noise may go
//!   either way: elements with |g| > GRAD_TOL·max agree to PARAM_TOL·(1 + |p|) = 3e-7
//!   (measured 1.3e-8), every element to 2·lr of its group (measured 7e-4·lr);
//! * loss curve over 5 further steps: |gpu − cpu| ≤ CURVE_TOL · cpu = 1e-6 (measured
//!   ≤ 1.9e-7);
//! * negative control: a twin without the volume regulariser is 4.5e-2 (> 10·GRAD_TOL)
//!   away in the log-scaling gradient;
//! * frustum culling (both sides cull; 799 of 916 anchors kept in view 0): culled
//!   anchors' gradients are exactly zero on the GPU, and Adam's first step (zero moments)
//!   leaves their values and first moments bit-identical.

use gala_train::data::dataset::{load_dataset, DatasetOptions};
use gala_train::fit::train_views;
use gala_train::gpu;
mod common;
use gala_train::train::stage1::anchors::{init_anchors, median_nn_distance};
use gala_train::train::stage1::config::Stage1Config;
use gala_train::train::stage1::step_reference::{gradients_reference, step_reference};
use gala_train::train::stage1::trainer::{Stage1Trainer, TrainView, TrainerState};

/// Gradient agreement relative to the group's largest |gradient|.
const GRAD_TOL: f32 = 3e-5;
/// Updated parameters whose gradient is above the noise, relative to 1 + |p|.
const PARAM_TOL: f32 = 3e-7;
/// Relative agreement of the photometric loss over the 5-step curve.
const CURVE_TOL: f64 = 1e-6;
const GROUPS: [&str; 5] = ["decoders", "offsets", "f_g", "f_s", "log-scaling"];

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0f32, |m, x| m.max(x.abs()))
}

/// Largest |a − b| relative to max |b|.
fn spread(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let m = max_abs(b).max(f32::MIN_POSITIVE);
    a.iter()
        .zip(b)
        .fold(0f32, |s, (x, y)| s.max((x - y).abs() / m))
}

fn values(s: &TrainerState) -> [&[f32]; 5] {
    [
        &s.decoders,
        &s.anchors.offsets,
        &s.anchors.feats,
        &s.anchors.seg_feats,
        &s.anchors.log_scaling,
    ]
}

#[test]
fn gpu_step_matches_cpu_twin() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("gala-steptwin-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let scene = common::small_synth_scene(&dir);
    let data = load_dataset(&scene, &DatasetOptions::default()).unwrap();
    let views: Vec<TrainView<'_>> = train_views(&data)
        .into_iter()
        .map(|v| TrainView { sam: None, ..v })
        .collect();
    // λ_scale 100× the default so the volume regulariser's share of the log-scaling
    // gradient (measured 4.5e-2 of its max; ≈ 4.5e-4 at the default 0.01) is far above
    // GRAD_TOL: the negative control below fails a twin without it.
    let cfg = Stage1Config {
        lambda_ins: 0.0,
        lambda_scale: 1.0,
        ..Default::default()
    };
    assert!(cfg.schedule().start_stat > 6, "no densification statistics");
    let voxel = median_nn_distance(&data.points).unwrap();
    let mut a = init_anchors(&data.points, voxel, cfg.k, cfg.feat_dim, cfg.seg_dim, 1).unwrap();
    // Non-zero geometry features so every decoder weight has a gradient.
    for (i, f) in a.feats.iter_mut().enumerate() {
        *f = ((i * 7919 % 101) as f32 / 101.0 - 0.5) * 0.5;
    }
    let n = a.len();
    assert!((100..2000).contains(&n), "{n} anchors");
    let mut t = Stage1Trainer::new(ctx, &cfg, a, &views, voxel, 1.3, 5).unwrap();
    let dec = t.decoders().clone();
    let bg = [0.1, 0.2, 0.3];
    let view = t.view_at(0);

    // Gradients from the same state.
    let s0 = t.state().unwrap();
    let (gpu_total, gpu_grads) = t.gradients(&views, view, bg).unwrap();
    let twin = gradients_reference(&cfg, &dec, &s0, &views[view], bg).unwrap();
    assert!(
        twin.intersections > 1000,
        "{} intersections",
        twin.intersections
    );
    // Frustum culling is exercised: some anchors are culled, and the GPU gives their rows
    // exactly zero gradient (no regulariser term either) as the twin does.
    let kept = &twin.kept;
    eprintln!("frustum culling kept {} of {n} anchors", kept.len());
    assert!(
        kept.len() > n / 4 && kept.len() < n,
        "{} of {n} kept",
        kept.len()
    );
    let mut culled = vec![true; n];
    for &a in kept {
        culled[a as usize] = false;
    }
    for (k, name) in GROUPS.iter().enumerate().skip(1) {
        let w = gpu_grads[k].len() / n;
        let bad = (0..n)
            .find(|&a| culled[a] && gpu_grads[k][a * w..(a + 1) * w].iter().any(|&x| x != 0.0));
        assert!(
            bad.is_none(),
            "{name}: culled anchor {bad:?} has a gradient"
        );
    }
    let l = twin.terms.total;
    assert!(
        (gpu_total - l).abs() <= 1e-5 * (1.0 + l.abs()),
        "loss gpu {gpu_total} cpu {l}"
    );
    for (k, name) in GROUPS.iter().enumerate() {
        let (g, c) = (&gpu_grads[k], &twin.grads[k]);
        let s = spread(g, c);
        eprintln!(
            "gradient {name}: max |cpu| {:.3e}, spread {s:.3e}",
            max_abs(c)
        );
        if k == 3 {
            assert!(
                max_abs(g) == 0.0,
                "{name}: a gradient without the instance loss"
            );
        } else {
            assert!(max_abs(c) > 0.0, "{name}: no gradient");
        }
        assert!(s <= GRAD_TOL, "{name}: spread {s:e} > {GRAD_TOL:e}");
    }

    // Negative control: the same comparison tells a twin without the regulariser apart.
    let no_reg = Stage1Config {
        lambda_scale: 0.0,
        ..cfg.clone()
    };
    let off = gradients_reference(&no_reg, &dec, &s0, &views[view], bg).unwrap();
    let s = spread(&gpu_grads[4], &off.grads[4]);
    eprintln!("gradient log-scaling against a twin without the regulariser: spread {s:.3e}");
    assert!(s > 10.0 * GRAD_TOL, "the regulariser is invisible: {s:e}");

    // One whole step each.
    let rep = t.train_step(&views, view, bg).unwrap();
    let s1 = t.state().unwrap();
    let mut c1 = s0.clone();
    let tw = step_reference(&cfg, &dec, &mut c1, &views[view], bg).unwrap();
    for (what, g, c) in [
        ("L1", rep.l1, tw.terms.l1),
        ("SSIM", rep.ssim, tw.terms.ssim),
        ("total", rep.photometric, tw.terms.total),
    ] {
        assert!(
            (g - c).abs() <= 1e-5 * (1.0 + c.abs()),
            "{what}: gpu {g} cpu {c}"
        );
    }
    assert_eq!(s1.step, 1);
    assert_eq!(c1.step, 1);
    let lr = gala_train::train::stage1::trainer::group_rates(&cfg, 0, s0.extent);
    for (k, name) in GROUPS.iter().enumerate() {
        let (g, c, p0, grad) = (values(&s1)[k], values(&c1)[k], values(&s0)[k], &tw.grads[k]);
        let bound = GRAD_TOL * max_abs(grad);
        let (mut worst_sure, mut worst_any, mut moved) = (0f32, 0f32, 0usize);
        for i in 0..c.len() {
            let e = (g[i] - c[i]).abs();
            worst_any = worst_any.max(e);
            if grad[i].abs() > bound {
                worst_sure = worst_sure.max(e / (1.0 + c[i].abs()));
            }
            moved += (c[i] != p0[i]) as usize;
        }
        // The decoders' group holds four rates; the largest bounds every element.
        let rate = if k == 0 {
            lr[..4].iter().fold(0f32, |m, &x| m.max(x))
        } else {
            lr[3 + k]
        };
        eprintln!(
            "update {name}: {moved}/{} moved, sure elements {worst_sure:.3e}, any {worst_any:.3e} (lr {rate:e})",
            c.len()
        );
        if k != 3 {
            assert!(moved > 0, "{name}: nothing moved");
        }
        assert!(
            worst_sure <= PARAM_TOL,
            "{name}: updated values differ by {worst_sure:e}"
        );
        assert!(
            worst_any <= 2.0 * rate,
            "{name}: an update differs by {worst_any:e}"
        );
    }
    // A culled anchor's rows have zero gradient: Adam's first step from zero moments
    // leaves their values and moments bit-identical on the GPU.
    for (k, name) in GROUPS.iter().enumerate().skip(1) {
        let (v1, v0) = (values(&s1)[k], values(&s0)[k]);
        let w = v0.len() / n;
        for a in (0..n).filter(|&a| culled[a]) {
            let r = a * w..(a + 1) * w;
            assert!(
                v1[r.clone()] == v0[r.clone()] && s1.adam[k].0[r.clone()] == s0.adam[k].0[r],
                "{name}: culled anchor {a} moved"
            );
        }
    }
    for (mg, mc) in s1.adam.iter().zip(&c1.adam) {
        assert!(spread(&mg.0, &mc.0) <= GRAD_TOL, "Adam m differs");
    }

    // Five more steps of each: the loss curves agree.
    let mut cpu = c1;
    for i in 1..6 {
        let v = t.view_at(i);
        let g = t.train_step(&views, v, bg).unwrap().photometric as f64;
        let c = step_reference(&cfg, &dec, &mut cpu, &views[v], bg)
            .unwrap()
            .terms
            .total as f64;
        eprintln!(
            "step {i}: gpu {g:.7} cpu {c:.7} ({:.2e})",
            (g - c).abs() / c
        );
        assert!((g - c).abs() <= CURVE_TOL * c, "step {i}: gpu {g} cpu {c}");
    }

    // A view renders the same whatever was decoded and rendered before it (A, B, A).
    let (a, b) = (views[view].camera, views[(view + 3) % views.len()].camera);
    let first = t.render(a, bg).unwrap();
    let _ = t.render(b, bg).unwrap();
    let again = t.render(a, bg).unwrap();
    assert!(
        first.color == again.color,
        "colour depends on the previous view"
    );
    assert!(
        first.features == again.features,
        "features depend on the previous view"
    );

    // Blend weights (what the PLY bake keeps Gaussians by): Σ over Gaussians of Σ_p α·T
    // is Σ_p of the rendered alpha (compositing's partition of each pixel's coverage).
    let cam = views[view].camera;
    let w = t.blend_weights(cam).unwrap();
    // The bake reads the decode the weights' render left (no second decode): the same
    // Gaussians as decoding again.
    assert!(t.read_decoded().unwrap() == t.decoded(cam).unwrap());
    let alpha: f64 = t
        .render(cam, [0.0; 3])
        .unwrap()
        .alpha
        .iter()
        .map(|&a| a as f64)
        .sum();
    let total: f64 = w.iter().map(|&x| x as f64).sum();
    eprintln!("blend weights Σ {total:.4}, rendered alpha Σ {alpha:.4}");
    assert!(alpha > 100.0, "the view is covered ({alpha})");
    assert!(
        (total - alpha).abs() <= 1e-4 * alpha,
        "Σw {total} vs Σα {alpha}"
    );
    assert!(w.iter().all(|&x| x >= -1e-6), "weights are non-negative");
    assert!(w.contains(&0.0), "culled Gaussians weigh nothing");
    gpu::assert_clean(t.ctx());
    let _ = std::fs::remove_dir_all(&dir);
}
