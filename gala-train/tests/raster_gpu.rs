//! GPU raster kernels against their CPU twins (`raster::reference`), kernel by kernel on
//! identical inputs. Skips without a Vulkan device unless GALA_REQUIRE_VULKAN=1; the
//! validation layer is on and any message fails the test.
//!
//! Tolerance: |gpu − cpu| ≤ 1e-5 + 1e-3·|cpu| per value (different `exp`/`sqrt` rounding
//! and FMA contraction on the device); per-pixel contribution counts and splat radii must
//! agree except where a value sits within rounding of a threshold (counted, ≤ 0.1 %).

use gala_train::gpu::{self, Buffer, Context};
use gala_train::raster::forward::{
    record_forward_variant, ImageBuffers, RasterBuffers, RasterParams, RasterVariant,
    STACKED_PIXELS,
};
use gala_train::raster::project::{
    self, record_project, GaussianBuffers, ProjectParams, SplatBuffers,
};
use gala_train::raster::reference::{self as r, CameraModel, GaussianParams, RasterInputs, Splat};
use gala_train::{Camera, Gaussians};
use glam::Vec3;
use half::f16;

mod common;
use common::{camera, pack_features, scene, upload_gaussians, upload_splats, Rng};

fn close(gpu: f32, cpu: f32) -> bool {
    (gpu - cpu).abs() <= 1e-5 + 1e-3 * cpu.abs()
}

fn assert_all_close(what: &str, gpu: &[f32], cpu: &[f32]) {
    assert_eq!(gpu.len(), cpu.len(), "{what}: lengths");
    let bad: Vec<usize> = (0..gpu.len()).filter(|&i| !close(gpu[i], cpu[i])).collect();
    assert!(
        bad.is_empty(),
        "{what}: {} of {} differ, first at {}: gpu {} cpu {}",
        bad.len(),
        gpu.len(),
        bad[0],
        gpu[bad[0]],
        cpu[bad[0]]
    );
}

/// The GPU projection of `g` (3DGS parameterisation) as CPU splats and colours.
fn gpu_project(
    ctx: &Context,
    g: &Gaussians,
    cam: &Camera,
    f16_features: bool,
) -> (Vec<Splat<f32>>, Vec<f32>) {
    let n = g.len();
    let d = g.feature_dim as usize;
    let gd = upload_gaussians(ctx, g);
    let b_feat = ctx
        .upload(&pack_features(&g.features, d, f16_features))
        .unwrap();
    let m2 = ctx.buffer::<[f32; 2]>(n).unwrap();
    let radii = ctx.buffer::<[i32; 2]>(n).unwrap();
    let depths = ctx.buffer::<f32>(n).unwrap();
    let co = ctx.buffer::<[f32; 4]>(n).unwrap();
    let colors = ctx.buffer::<f32>(n * 3).unwrap();
    let flags = if f16_features {
        project::FEATURES_F16
    } else {
        0
    };
    let p = ProjectParams::new(cam, n as u32, g.sh_degree, flags, d as u32);
    let gb = GaussianBuffers {
        means: &gd.means,
        quats: &gd.quats,
        scales: &gd.scales,
        opacities: &gd.opacities,
        sh: &gd.sh,
        features: &b_feat,
    };
    let sb = SplatBuffers {
        means2d: &m2,
        radii: &radii,
        depths: &depths,
        conic_opacity: &co,
        colors: &colors,
    };
    let mut rec = ctx.record().unwrap();
    record_project(&mut rec, &p, &gb, &sb).unwrap();
    rec.submit_wait().unwrap();
    let (m2, radii, depths, co) = (
        m2.read(ctx).unwrap(),
        radii.read(ctx).unwrap(),
        depths.read(ctx).unwrap(),
        co.read(ctx).unwrap(),
    );
    let splats = (0..n)
        .map(|i| Splat {
            mean2d: m2[i],
            conic: [co[i][0], co[i][1], co[i][2]],
            depth: depths[i],
            opacity: co[i][3],
            radius: radii[i],
        })
        .collect();
    (splats, colors.read(ctx).unwrap())
}

#[test]
fn projection_matches_cpu_twin() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut rng = Rng(11);
    for deg in 0..=3u32 {
        let cam = camera(97, 71, Vec3::new(0.4, -0.3, 3.0));
        let mut g = scene(&mut rng, 777, deg, 5);
        // Degenerate rows: behind the camera, NaN, zero quaternion, huge scale.
        g.means[0] = [0.0, 0.0, 5.0];
        g.means[1][1] = f32::NAN;
        g.rotations[2] = [0.0; 4];
        g.log_scales[3] = [90.0; 3];
        g.features[4 * 5] = f32::INFINITY;
        let (gs, gc) = gpu_project(&ctx, &g, &cam, false);
        let p = GaussianParams::<f32>::from_gaussians(&g);
        let cpu = r::render(&p, &CameraModel::new(&cam), [0.0; 3]);
        let mut radius_mismatch = 0;
        for i in 0..g.len() {
            let (a, b) = (&gs[i], &cpu.splats[i]);
            assert_eq!(
                a.visible(),
                b.visible(),
                "deg {deg} splat {i}: {a:?} vs {b:?}"
            );
            if !b.visible() {
                continue;
            }
            if a.radius != b.radius {
                radius_mismatch += 1;
                assert!(
                    (a.radius[0] - b.radius[0]).abs() <= 1
                        && (a.radius[1] - b.radius[1]).abs() <= 1
                );
            }
            let ga = [
                a.mean2d[0],
                a.mean2d[1],
                a.conic[0],
                a.conic[1],
                a.conic[2],
                a.depth,
                a.opacity,
            ];
            let gb = [
                b.mean2d[0],
                b.mean2d[1],
                b.conic[0],
                b.conic[1],
                b.conic[2],
                b.depth,
                b.opacity,
            ];
            assert_all_close(&format!("deg {deg} splat {i}"), &ga, &gb);
            assert_all_close(
                &format!("deg {deg} colour {i}"),
                &gc[i * 3..i * 3 + 3],
                &cpu.colors[i * 3..i * 3 + 3],
            );
        }
        assert!(
            radius_mismatch * 1000 <= g.len(),
            "{radius_mismatch} radii differ"
        );
        for (i, s) in gs.iter().enumerate().take(5) {
            assert!(
                !s.visible(),
                "degenerate Gaussian {i} not culled on the GPU"
            );
        }
    }
    gpu::assert_clean(&ctx);
}

/// Every compositing-kernel variant, the per-pixel baseline first.
fn variants() -> Vec<RasterVariant> {
    std::iter::once(RasterVariant::PerPixel)
        .chain(STACKED_PIXELS.map(RasterVariant::Stacked))
        .collect()
}

/// Runs the GPU compositor (kernel `variant`) on the CPU's splats and bins.
fn gpu_forward(
    ctx: &Context,
    inp: &RasterInputs<'_, f32>,
    bins: &r::TileBins,
    f16_features: bool,
    variant: RasterVariant,
) -> r::RenderOutput<f32> {
    let (w, h) = (inp.width, inp.height);
    let np = (w * h) as usize;
    let (c, d) = (inp.channels, inp.feature_dim);
    let sp = upload_splats(ctx, inp.splats);
    let colors = ctx.upload(inp.colors).unwrap();
    let feats = ctx
        .upload(&pack_features(inp.features, d, f16_features))
        .unwrap();
    let mut ids = bins.gaussian_ids.clone();
    ids.push(0);
    let ids = ctx.upload(&ids).unwrap();
    let ranges = ctx.upload(&bins.tile_ranges).unwrap();
    let o_c: Buffer<f32> = ctx.buffer(np * c).unwrap();
    let o_f: Buffer<f32> = ctx.buffer(np * d + 1).unwrap();
    let o_d: Buffer<f32> = ctx.buffer(np).unwrap();
    let o_a: Buffer<f32> = ctx.buffer(np).unwrap();
    let o_t: Buffer<f32> = ctx.buffer(np).unwrap();
    let o_n: Buffer<u32> = ctx.buffer(np).unwrap();
    let mut bg = [0.0f32; 4];
    bg[..c].copy_from_slice(inp.background);
    let p = RasterParams {
        width: w,
        height: h,
        tiles_x: bins.tiles_x,
        channels: c as u32,
        feature_dim: d as u32,
        flags: if f16_features {
            project::FEATURES_F16
        } else {
            0
        },
        pad: [0; 2],
        background: bg,
    };
    let colors_dummy = ctx.buffer::<f32>(1).unwrap();
    let sb = SplatBuffers {
        means2d: &sp.means2d,
        radii: &sp.radii,
        depths: &sp.depths,
        conic_opacity: &sp.conic_opacity,
        colors: &colors_dummy,
    };
    let rb = RasterBuffers {
        ranges: &ranges,
        ids: &ids,
        colors: &colors,
        features: &feats,
    };
    let ib = ImageBuffers {
        color: &o_c,
        features: &o_f,
        depth: &o_d,
        alpha: &o_a,
        final_t: &o_t,
        n_contrib: &o_n,
    };
    let mut rec = ctx.record().unwrap();
    record_forward_variant(&mut rec, &p, &sb, &rb, &ib, variant).unwrap();
    rec.submit_wait().unwrap();
    let mut feat = o_f.read(ctx).unwrap();
    feat.truncate(np * d);
    r::RenderOutput {
        width: w,
        height: h,
        channels: c,
        feature_dim: d,
        color: o_c.read(ctx).unwrap(),
        features: feat,
        depth: o_d.read(ctx).unwrap(),
        alpha: o_a.read(ctx).unwrap(),
        final_t: o_t.read(ctx).unwrap(),
        n_contrib: o_n.read(ctx).unwrap(),
    }
}

fn compare_images(what: &str, g: &r::RenderOutput<f32>, c: &r::RenderOutput<f32>) {
    let np = (c.width * c.height) as usize;
    let mismatched = (0..np)
        .filter(|&i| g.n_contrib[i] != c.n_contrib[i])
        .count();
    assert!(
        mismatched * 1000 <= np,
        "{what}: {mismatched} of {np} pixels stop elsewhere"
    );
    let ok = |i: usize| g.n_contrib[i] == c.n_contrib[i];
    let pick = |v: &[f32], per: usize| -> Vec<f32> {
        (0..np)
            .filter(|&i| ok(i))
            .flat_map(|i| v[i * per..(i + 1) * per].to_vec())
            .collect()
    };
    assert_all_close(
        &format!("{what} colour"),
        &pick(&g.color, c.channels),
        &pick(&c.color, c.channels),
    );
    assert_all_close(
        &format!("{what} features"),
        &pick(&g.features, c.feature_dim),
        &pick(&c.features, c.feature_dim),
    );
    assert_all_close(
        &format!("{what} depth"),
        &pick(&g.depth, 1),
        &pick(&c.depth, 1),
    );
    assert_all_close(
        &format!("{what} alpha"),
        &pick(&g.alpha, 1),
        &pick(&c.alpha, 1),
    );
    assert_all_close(
        &format!("{what} T"),
        &pick(&g.final_t, 1),
        &pick(&c.final_t, 1),
    );
}

#[test]
fn forward_matches_cpu_twin() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut rng = Rng(23);
    // (width, height, N, D, colour channels): odd sizes, empty tiles, dense tiles, C = 4.
    for &(w, h, n, d, c) in &[
        (97u32, 71u32, 600usize, 16usize, 3usize),
        (64, 48, 3000, 5, 3),
        (33, 20, 40, 0, 4),
        (160, 120, 2000, 32, 1),
    ] {
        let cam = camera(w, h, Vec3::new(0.2, 0.3, 2.5));
        let g = scene(&mut rng, n, 1, d);
        let p = GaussianParams::<f32>::from_gaussians(&g);
        let fwd = r::render(&p, &CameraModel::new(&cam), [0.0; 3]);
        let colors: Vec<f32> = (0..n * c)
            .map(|i| fwd.colors[(i / c) * 3 + (i % c).min(2)])
            .collect();
        let bg = [0.25f32, 0.5, 0.75, 1.0];
        let inp = RasterInputs {
            splats: &fwd.splats,
            colors: &colors,
            channels: c,
            features: &p.features,
            feature_dim: d,
            background: &bg[..c],
            width: w,
            height: h,
        };
        let cpu = r::rasterize(&inp, &fwd.bins);
        // f16 storage: the twin composites the same features rounded to f16.
        let rounded: Vec<f32> = p
            .features
            .iter()
            .map(|&v| f16::from_f32(v).to_f32())
            .collect();
        let inp16 = RasterInputs {
            features: &rounded,
            ..inp
        };
        let cpu16 = r::rasterize(&inp16, &fwd.bins);
        let mut baseline = vec![];
        for v in variants() {
            let gpu = gpu_forward(&ctx, &inp, &fwd.bins, false, v);
            compare_images(&format!("{v:?} {w}x{h} N={n} D={d} C={c}"), &gpu, &cpu);
            let gpu16 = (d > 0).then(|| gpu_forward(&ctx, &inp, &fwd.bins, true, v));
            if let Some(g16) = &gpu16 {
                compare_images(&format!("{v:?} {w}x{h} D={d} f16"), g16, &cpu16);
            }
            // The stacked kernels do each pixel's arithmetic in the baseline's order: the
            // images are the baseline's bit for bit.
            for (k, out) in std::iter::once(&gpu).chain(gpu16.iter()).enumerate() {
                let Some(b) = baseline.get(k) else {
                    baseline.push(out.clone());
                    continue;
                };
                common::assert_same_images(&format!("{v:?} {w}x{h} D={d} vs baseline"), out, b);
            }
        }
    }
    gpu::assert_clean(&ctx);
}

#[test]
fn degenerate_gaussians_are_culled_on_the_gpu() {
    // NaN/Inf anywhere, zero quaternions, zero/huge scales, behind or at the camera: the
    // GPU culls exactly what the twin culls and every surviving splat is finite.
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut rng = Rng(4711);
    let cam = camera(64, 48, Vec3::new(0.0, 0.0, 2.5));
    let bad = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        0.0,
        1e30,
        -1e30,
        1e-30,
        88.0,
        -88.0,
        1e10,
    ];
    for round in 0..20 {
        let mut g = scene(&mut rng, 400, (round % 4) as u32, 4);
        for _ in 0..200 {
            let i = (rng.next() * 400.0) as usize % 400;
            let v = bad[(rng.next() * bad.len() as f32) as usize % bad.len()];
            let k = g.sh_coeffs();
            match (rng.next() * 8.0) as usize {
                0 => g.means[i][(rng.next() * 3.0) as usize % 3] = v,
                1 => g.rotations[i] = [0.0; 4],
                2 => g.rotations[i][(rng.next() * 4.0) as usize % 4] = v,
                3 => g.log_scales[i] = [v; 3],
                4 => g.opacity_logits[i] = v,
                5 => g.means[i] = cam.center().to_array(),
                6 => g.features[i * 4 + (rng.next() * 4.0) as usize % 4] = v,
                _ => g.sh[i * k * 3 + (rng.next() * (k * 3) as f32) as usize % (k * 3)] = v,
            }
        }
        let (gs, gc) = gpu_project(&ctx, &g, &cam, round % 2 == 1);
        if round % 2 == 1 {
            // f16 storage: values beyond 65504 are infinite there, so the twin sees them so.
            for v in g.features.iter_mut() {
                *v = f16::from_f32(*v).to_f32();
            }
        }
        let p = GaussianParams::<f32>::from_gaussians(&g);
        let cpu = r::render(&p, &CameraModel::new(&cam), [0.0; 3]);
        for i in 0..g.len() {
            assert_eq!(
                gs[i].visible(),
                cpu.splats[i].visible(),
                "round {round} Gaussian {i}: gpu {:?} cpu {:?}",
                gs[i],
                cpu.splats[i]
            );
            if gs[i].visible() {
                let s = &gs[i];
                assert!(s
                    .mean2d
                    .iter()
                    .chain(&s.conic)
                    .chain([&s.depth, &s.opacity])
                    .chain(&gc[i * 3..i * 3 + 3])
                    .all(|v| v.is_finite()));
            }
        }
    }
    gpu::assert_clean(&ctx);
}
