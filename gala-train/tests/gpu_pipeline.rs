//! The whole GPU forward pipeline (project → bin → sort → ranges → composite) against the
//! CPU twin `raster::reference::render_gaussians`. Skips without a Vulkan device unless
//! GALA_REQUIRE_VULKAN=1.

use gala_train::gpu;
use gala_train::raster::pipeline::{GpuRasterizer, GpuScene};
use gala_train::raster::reference;
use gala_train::{Camera, Gaussians};

mod common;
use common::Rng;

fn scene(n: usize, sh_degree: u32, d: u32, seed: u64) -> Gaussians {
    let mut r = Rng(seed);
    let k = ((sh_degree + 1) * (sh_degree + 1)) as usize;
    let mut g = Gaussians {
        sh_degree,
        feature_dim: d,
        ..Default::default()
    };
    for _ in 0..n {
        g.means
            .push([r.range(-2.0, 2.0), r.range(-1.5, 1.5), r.range(2.0, 8.0)]);
        g.rotations.push([
            r.range(-1.0, 1.0),
            r.range(-1.0, 1.0),
            r.range(-1.0, 1.0),
            r.range(-1.0, 1.0),
        ]);
        g.log_scales.push([
            r.range(-4.0, -1.5),
            r.range(-4.0, -1.5),
            r.range(-4.0, -1.5),
        ]);
        g.opacity_logits.push(r.range(-3.0, 3.0));
        for _ in 0..k * 3 {
            g.sh.push(r.range(-1.0, 1.0));
        }
        for _ in 0..d {
            g.features.push(r.range(-1.0, 1.0));
        }
    }
    g
}

fn camera(w: u32, h: u32) -> Camera {
    Camera {
        name: "test".into(),
        width: w,
        height: h,
        fx: w as f32 * 0.9,
        fy: w as f32 * 0.9,
        cx: w as f32 * 0.5 + 3.0,
        cy: h as f32 * 0.5 - 2.0,
        world_to_camera: glam::Mat4::from_rotation_y(0.1)
            * glam::Mat4::from_translation(glam::Vec3::new(0.1, 0.0, 0.5)),
    }
}

/// Compares two images channel by channel: returns (max abs error, fraction of values
/// with |a−b| > 1e-5 + 1e-3·|b|).
fn compare(a: &[f32], b: &[f32]) -> (f32, f64) {
    assert_eq!(a.len(), b.len());
    let mut max = 0f32;
    let mut bad = 0usize;
    for (x, y) in a.iter().zip(b) {
        assert!(x.is_finite(), "non-finite GPU output");
        let e = (x - y).abs();
        max = max.max(e);
        if e > 1e-5 + 1e-3 * y.abs() {
            bad += 1;
        }
    }
    (max, bad as f64 / a.len().max(1) as f64)
}

#[test]
fn gpu_pipeline_matches_cpu_twin() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut gr = GpuRasterizer::new(ctx);
    // Odd image sizes (partial tiles), SH 0..3, features with and without.
    for (i, &(n, deg, d, w, h)) in [
        (1500usize, 0u32, 0u32, 97u32, 61u32),
        (3000, 3, 8, 160, 120),
        (800, 1, 3, 33, 200),
    ]
    .iter()
    .enumerate()
    {
        let g = scene(n, deg, d, 100 + i as u64);
        let cam = camera(w, h);
        let bg = [0.2, 0.5, 0.9];
        let want = reference::render_gaussians(&g, &cam, bg).unwrap();
        let s = gr.upload(&g).unwrap();
        let got = gr.render(&s, &cam, bg).unwrap();
        for (name, a, b) in [
            ("color", &got.color, &want.color),
            ("features", &got.features, &want.features),
            ("alpha", &got.alpha, &want.alpha),
            ("depth", &got.depth, &want.depth),
        ] {
            let (max, frac) = compare(a, b);
            eprintln!(
                "case {i} {name}: max abs {max:.3e}, outside tol {:.4}%",
                frac * 100.0
            );
            // Vulkan's exp() is not correctly rounded, so a contribution right at the
            // 1/255 or T = 1e-4 threshold can flip: allow 0.01% of values beyond the
            // tolerance, each by at most one such contribution.
            assert!(frac <= 1e-4, "{name}: {frac}");
            assert!(max <= 0.02, "{name}: {max}");
        }
    }
    gpu::assert_clean(gr.ctx());
}

#[test]
fn gpu_pipeline_handles_empty_and_culled_scenes() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut gr = GpuRasterizer::new(ctx);
    let cam = camera(40, 30);
    let bg = [0.1, 0.2, 0.3];
    // No Gaussians at all, then only ones behind the camera / NaN / zero quaternion.
    let empty = Gaussians::default();
    let s = gr.upload(&empty).unwrap();
    let out = gr.render(&s, &cam, bg).unwrap();
    assert!(out.color.chunks(3).all(|c| c == bg));
    let mut g = scene(4, 0, 0, 5);
    g.means[0] = [0.0, 0.0, -3.0];
    g.means[1] = [f32::NAN, 0.0, 3.0];
    g.rotations[2] = [0.0; 4];
    g.log_scales[3] = [f32::INFINITY, 0.0, 0.0];
    let s = gr.upload(&g).unwrap();
    let out = gr.render(&s, &cam, bg).unwrap();
    let want = reference::render_gaussians(&g, &cam, bg).unwrap();
    assert!(out.color.iter().all(|v| v.is_finite()));
    let (max, _) = compare(&out.color, &want.color);
    assert!(max <= 1e-5, "{max}");
    gpu::assert_clean(gr.ctx());
}

/// Max |a−b| / max|b| over an array (0 when both are all zero).
fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-30);
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            assert!(x.is_finite(), "non-finite GPU gradient");
            (x - y).abs()
        })
        .fold(0f32, f32::max)
        / scale
}

#[test]
fn gpu_backward_chain_matches_cpu_twin() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    backward_chain(ctx);
}

#[test]
fn gpu_backward_chain_without_float_atomics_matches_cpu_twin() {
    let opts = gpu::ContextOptions {
        no_float_atomics: true,
        ..Default::default()
    };
    let Some(ctx) = gpu::test_context_with(opts) else {
        return;
    };
    assert!(!ctx.info().float_atomic_add);
    backward_chain(ctx);
}

fn backward_chain(ctx: gpu::Context) {
    let mut gr = GpuRasterizer::new(ctx);
    for (i, &(n, deg, d, w, h, detach)) in [
        (600usize, 3u32, 8u32, 64u32, 48u32, false),
        (400, 1, 4, 50, 37, true),
        (300, 0, 0, 40, 40, false),
    ]
    .iter()
    .enumerate()
    {
        let g = scene(n, deg, d, 300 + i as u64);
        let cam = camera(w, h);
        let bg = [0.3, 0.1, 0.7];
        let px = (w * h) as usize;
        let mut r = Rng(77 + i as u64);
        let dc: Vec<f32> = (0..px * 3).map(|_| r.range(-1.0, 1.0)).collect();
        let df: Vec<f32> = (0..px * d as usize).map(|_| r.range(-1.0, 1.0)).collect();
        let dz: Vec<f32> = (0..px).map(|_| r.range(-0.1, 0.1)).collect();
        let da: Vec<f32> = (0..px).map(|_| r.range(-1.0, 1.0)).collect();
        let og = reference::OutputGrads {
            color: &dc,
            features: &df,
            depth: &dz,
            alpha: &da,
        };
        let p = reference::GaussianParams::<f32>::from_gaussians(&g);
        let cm = reference::CameraModel::<f32>::new(&cam);
        let fwd = reference::render(&p, &cm, bg);
        let want = reference::render_backward(&p, &cm, bg, &fwd, &og, detach);
        let s = gr.upload(&g).unwrap();
        gr.forward(&s, &cam, bg).unwrap();
        let got = gr.backward(&s, &og, detach).unwrap();
        let flat3 = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
        let flat4 = |v: &[[f32; 4]]| v.iter().flatten().copied().collect::<Vec<f32>>();
        let flat2 = |v: &[[f32; 2]]| v.iter().flatten().copied().collect::<Vec<f32>>();
        for (name, a, b) in [
            ("means", flat3(&got.means), flat3(&want.means)),
            ("rotations", flat4(&got.rotations), flat4(&want.rotations)),
            (
                "log_scales",
                flat3(&got.log_scales),
                flat3(&want.log_scales),
            ),
            (
                "opacity_logits",
                got.opacity_logits.clone(),
                want.opacity_logits.clone(),
            ),
            ("sh", got.sh.clone(), want.sh.clone()),
            ("features", got.features.clone(), want.features.clone()),
            ("mean2d", flat2(&got.mean2d), flat2(&want.mean2d)),
            (
                "mean2d_abs",
                flat2(&got.mean2d_abs),
                flat2(&want.mean2d_abs),
            ),
        ] {
            let e = rel_err(&a, &b);
            eprintln!("case {i} {name}: max err / max |grad| = {e:.2e}");
            // Atomic accumulation order and exp() rounding differ from the twin (measured
            // ≤ 1e-5 on lavapipe); 1e-4 of the largest gradient is far below any wrong term.
            assert!(e <= 1e-4, "case {i} {name}: {e}");
        }
    }
    gpu::assert_clean(gr.ctx());
}

/// The forward outputs of a view must not depend on what was rendered before it with the
/// same rasterizer (workspace buffers are reused across frames with headroom): A, then B
/// (another pose, size and scene), then a small view, then A again gives bit-identical
/// images, for both binning variants, f32/f16 features and a decoded scene.
#[test]
fn render_order_does_not_change_a_view() {
    use gala_train::raster::depth_bin::BinVariant;
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut gr = GpuRasterizer::new(ctx);
    let ga = scene(3000, 3, 16, 41);
    let gb = scene(5000, 1, 16, 42);
    let cam_a = camera(150, 110);
    let mut cam_b = camera(200, 170);
    cam_b.world_to_camera = glam::Mat4::from_rotation_y(-0.25)
        * glam::Mat4::from_translation(glam::Vec3::new(-0.4, 0.2, 1.5));
    let bg = [0.2, 0.5, 0.9];
    for variant in [BinVariant::DepthFirst, BinVariant::RadixAll] {
        for f16 in [false, true] {
            gr.set_bin_variant(variant);
            let sa = gr.upload_with(&ga, f16).unwrap();
            let sb = gr.upload_with(&gb, f16).unwrap();
            let first = gr.render(&sa, &cam_a, bg).unwrap();
            gr.render(&sb, &cam_b, bg).unwrap();
            // A smaller view too: A then reads workspace rows another view left behind.
            gr.render(&sb, &camera(70, 40), bg).unwrap();
            let again = gr.render(&sa, &cam_a, bg).unwrap();
            common::assert_same_images(&format!("{variant:?} f16={f16}"), &first, &again);
        }
        // A decoded scene (linear scales and opacities, given colours; a quarter of the
        // opacities masked to zero, as Scaffold-GS's decoders leave them) the same way.
        let n = ga.len() as u32;
        let da = GpuScene::decoded(gr.ctx(), n, 16).unwrap();
        let bufs = da.buffers();
        let lin = |v: &[[f32; 3]]| -> Vec<f32> { v.iter().flatten().map(|x| x.exp()).collect() };
        let ctx = gr.ctx();
        bufs.means
            .write(ctx, bytemuck::cast_slice(&ga.means))
            .unwrap();
        bufs.quats.write(ctx, &ga.rotations).unwrap();
        bufs.scales.write(ctx, &lin(&ga.log_scales)).unwrap();
        let op: Vec<f32> = (0..ga.len())
            .map(|i| {
                if i % 4 == 0 {
                    0.0
                } else {
                    1.0 / (1.0 + (-ga.opacity_logits[i]).exp())
                }
            })
            .collect();
        bufs.opacities.write(ctx, &op).unwrap();
        let cols: Vec<f32> = (0..ga.len() * 3).map(|i| (i % 7) as f32 / 7.0).collect();
        bufs.sh.write(ctx, &cols).unwrap();
        da.write_features(ctx, &ga.features).unwrap();
        let sb = gr.upload(&gb).unwrap();
        let first = gr.render(&da, &cam_a, bg).unwrap();
        gr.render(&sb, &cam_b, bg).unwrap();
        let again = gr.render(&da, &cam_a, bg).unwrap();
        common::assert_same_images(&format!("{variant:?} decoded"), &first, &again);
    }
    gpu::assert_clean(gr.ctx());
}
