//! GPU backward kernels (compositing and projection VJPs) against their CPU twins on the
//! twin's forward state. Skips without a Vulkan device unless GALA_REQUIRE_VULKAN=1; the
//! validation layer is on and any message fails the test.
//!
//! Tolerance per gradient group: |gpu − cpu| ≤ 1e-4·max|cpu| + 1e-3·|cpu| (the GPU sums
//! with atomics in another order; the group's scale sets the absolute part).

use gala_train::gpu::{self, Buffer};
use gala_train::raster::forward::{ImageBuffers, RasterBuffers, RasterParams};
use gala_train::raster::project::{self, GaussianBuffers, ProjectParams, SplatBuffers};
use gala_train::raster::reference::{self as r, CameraModel, GaussianParams, RasterInputs};
use glam::Vec3;
use half::f16;

mod common;
use common::{camera, pack_features, scene, upload_gaussians, upload_splats, Rng};

/// |gpu − cpu| ≤ 1e-4·max|cpu| + 1e-3·|cpu| per value of a gradient group: atomics sum in
/// another order than the twin, so the scale of the group sets the absolute part.
fn assert_grads_close(what: &str, gpu: &[f32], cpu: &[f32]) {
    assert_eq!(gpu.len(), cpu.len(), "{what}: lengths");
    let scale = cpu.iter().fold(0f32, |m, v| m.max(v.abs()));
    let bad: Vec<usize> = (0..gpu.len())
        .filter(|&i| {
            (gpu[i] - cpu[i]).abs() > 1e-4 * scale + 1e-3 * cpu[i].abs() || gpu[i].is_nan()
        })
        .collect();
    assert!(
        bad.is_empty(),
        "{what}: {} of {} differ (scale {scale}), first at {}: gpu {} cpu {}",
        bad.len(),
        gpu.len(),
        bad[0],
        gpu[bad[0]],
        cpu[bad[0]]
    );
}

#[test]
fn backward_matches_cpu_twin() {
    use gala_train::raster::backward::{self as bw, record_backward_variant, ImageGradBuffers};
    use gala_train::raster::forward::{RasterVariant, DETACH_FEATURE_GEOMETRY, STACKED_PIXELS};
    use gala_train::raster::project::{record_project_backward, GaussianGradBuffers};
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut rng = Rng(57);
    let native = ctx.info().float_atomic_add;
    // `sparse`: the feature gradient is non-zero on ~3 % of the pixels only (as the
    // instance loss's sampled pixels), so most subgroups skip the feature pass.
    for &(w, h, n, d, deg, detach, f16f, cas, sparse) in &[
        (
            97u32, 71u32, 500usize, 16usize, 3u32, false, false, !native, false,
        ),
        (64, 48, 2500, 5, 1, true, false, !native, true),
        (40, 33, 300, 8, 0, false, true, !native, false),
        (50, 40, 400, 3, 2, false, false, true, false),
        (45, 37, 400, 16, 1, true, false, true, false),
        (61, 35, 500, 0, 3, false, false, !native, false),
        (80, 64, 600, 16, 1, false, false, !native, true),
    ] {
        let what = format!(
            "{w}x{h} N={n} D={d} deg={deg} detach={detach} f16={f16f} cas={cas} sparse={sparse}"
        );
        let cam = camera(w, h, Vec3::new(-0.3, 0.2, 2.5));
        let mut g = scene(&mut rng, n, deg, d);
        if f16f {
            for v in g.features.iter_mut() {
                *v = f16::from_f32(*v).to_f32();
            }
        }
        let p = GaussianParams::<f32>::from_gaussians(&g);
        let cm = CameraModel::new(&cam);
        let bg = [0.3f32, 0.6, 0.1];
        let fwd = r::render(&p, &cm, bg);
        let np = (w * h) as usize;
        let gc: Vec<f32> = (0..np * 3).map(|_| rng.range(-1.0, 1.0)).collect();
        let mut gf: Vec<f32> = (0..np * d).map(|_| rng.range(-1.0, 1.0)).collect();
        if sparse && d > 0 {
            for px in gf.chunks_exact_mut(d) {
                if rng.range(0.0, 1.0) > 0.03 {
                    px.fill(0.0);
                }
            }
        }
        let gd: Vec<f32> = (0..np).map(|_| rng.range(-1.0, 1.0)).collect();
        let ga: Vec<f32> = (0..np).map(|_| rng.range(-1.0, 1.0)).collect();
        let og = r::OutputGrads {
            color: &gc,
            features: &gf,
            depth: &gd,
            alpha: &ga,
        };
        let inp = RasterInputs {
            splats: &fwd.splats,
            colors: &fwd.colors,
            channels: 3,
            features: &p.features,
            feature_dim: d,
            background: &bg,
            width: w,
            height: h,
        };
        let cpu_rg = r::rasterize_backward(&inp, &fwd.bins, &fwd.output, &og, detach);
        let cpu_pg = r::render_backward(&p, &cm, bg, &fwd, &og, detach);

        // Upload the twin's forward state.
        let o = &fwd.output;
        let sp = upload_splats(&ctx, &fwd.splats);
        let colors = ctx.upload(&fwd.colors).unwrap();
        let feats = ctx.upload(&pack_features(&p.features, d, f16f)).unwrap();
        let mut ids = fwd.bins.gaussian_ids.clone();
        ids.push(0);
        let ids = ctx.upload(&ids).unwrap();
        let ranges = ctx.upload(&fwd.bins.tile_ranges).unwrap();
        let one = |v: &[f32]| {
            ctx.upload(
                &v.iter()
                    .copied()
                    .chain(std::iter::once(0.0))
                    .collect::<Vec<_>>(),
            )
            .unwrap()
        };
        let (o_c, o_f, o_d, o_a, o_t) = (
            one(&o.color),
            one(&o.features),
            one(&o.depth),
            one(&o.alpha),
            one(&o.final_t),
        );
        let o_n = ctx.upload(&o.n_contrib).unwrap();
        let (b_gc, b_gf, b_gd, b_ga) = (one(&gc), one(&gf), one(&gd), one(&ga));
        let stride = bw::grad_stride(3, d as u32);
        let grads: Buffer<f32> = ctx.buffer(n * stride as usize).unwrap();
        let dummy = ctx.buffer::<f32>(1).unwrap();
        let sb = SplatBuffers {
            means2d: &sp.means2d,
            radii: &sp.radii,
            depths: &sp.depths,
            conic_opacity: &sp.conic_opacity,
            colors: &dummy,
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
        let gb = ImageGradBuffers {
            color: &b_gc,
            features: &b_gf,
            depth: &b_gd,
            alpha: &b_ga,
        };
        let mut flags =
            bw::HAS_COLOR_GRAD | bw::HAS_FEATURE_GRAD | bw::HAS_DEPTH_GRAD | bw::HAS_ALPHA_GRAD;
        if detach {
            flags |= DETACH_FEATURE_GEOMETRY;
        }
        if f16f {
            flags |= project::FEATURES_F16;
        }
        let rp = RasterParams {
            width: w,
            height: h,
            tiles_x: fwd.bins.tiles_x,
            channels: 3,
            feature_dim: d as u32,
            flags,
            pad: [0; 2],
            background: [bg[0], bg[1], bg[2], 0.0],
        };
        // Projection backward on the GPU from the GPU's record.
        let gd = upload_gaussians(&ctx, &g);
        let gbufs = GaussianBuffers {
            means: &gd.means,
            quats: &gd.quats,
            scales: &gd.scales,
            opacities: &gd.opacities,
            sh: &gd.sh,
            features: &feats,
        };
        let v_means = ctx.buffer::<f32>(n * 3).unwrap();
        let v_quats = ctx.buffer::<[f32; 4]>(n).unwrap();
        let v_scales = ctx.buffer::<f32>(n * 3).unwrap();
        let v_op = ctx.buffer::<f32>(n).unwrap();
        let v_sh = ctx.buffer::<f32>(g.sh.len()).unwrap();
        let outg = GaussianGradBuffers {
            means: &v_means,
            quats: &v_quats,
            scales: &v_scales,
            opacities: &v_op,
            sh: &v_sh,
        };
        let pflags = if f16f { project::FEATURES_F16 } else { 0 };
        let mut pp = ProjectParams::new(&cam, n as u32, deg, pflags, d as u32);
        pp.grad_stride = stride;
        // Every kernel variant, the per-pixel baseline first, on the same inputs.
        let variants = std::iter::once(RasterVariant::PerPixel)
            .chain(STACKED_PIXELS.map(RasterVariant::Stacked));
        for variant in variants {
            let what = format!("{what} {variant:?}");
            let mut rec = ctx.record().unwrap();
            rec.fill(&grads, 0);
            record_backward_variant(&mut rec, &rp, &sb, &rb, &ib, &gb, &grads, cas, variant)
                .unwrap();
            record_project_backward(&mut rec, &pp, &gbufs, &sp.radii, &grads, &outg).unwrap();
            rec.submit_wait().unwrap();
            let rec_g = grads.read(&ctx).unwrap();
            let s = stride as usize;
            let col = |slot: usize, len: usize| -> Vec<f32> {
                (0..n)
                    .flat_map(|i| rec_g[i * s + slot..i * s + slot + len].to_vec())
                    .collect()
            };
            let cpu_m2: Vec<f32> = cpu_rg.splats.iter().flat_map(|x| x.mean2d).collect();
            let cpu_con: Vec<f32> = cpu_rg.splats.iter().flat_map(|x| x.conic).collect();
            let cpu_op: Vec<f32> = cpu_rg.splats.iter().map(|x| x.opacity).collect();
            let cpu_z: Vec<f32> = cpu_rg.splats.iter().map(|x| x.depth).collect();
            let cpu_abs: Vec<f32> = cpu_rg.mean2d_abs.iter().flatten().copied().collect();
            assert_grads_close(
                &format!("{what} mean2d"),
                &col(bw::slot::MEAN2D, 2),
                &cpu_m2,
            );
            assert_grads_close(&format!("{what} conic"), &col(bw::slot::CONIC, 3), &cpu_con);
            assert_grads_close(
                &format!("{what} opacity"),
                &col(bw::slot::OPACITY, 1),
                &cpu_op,
            );
            assert_grads_close(&format!("{what} depth"), &col(bw::slot::DEPTH, 1), &cpu_z);
            assert_grads_close(
                &format!("{what} |mean2d|"),
                &col(bw::slot::MEAN2D_ABS, 2),
                &cpu_abs,
            );
            assert_grads_close(
                &format!("{what} colour"),
                &col(bw::slot::COLOR, 3),
                &cpu_rg.colors,
            );
            assert_grads_close(
                &format!("{what} features"),
                &col(bw::slot::COLOR + 3, d),
                &cpu_rg.features,
            );
            let flat3 = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
            assert_grads_close(
                &format!("{what} means"),
                &v_means.read(&ctx).unwrap(),
                &flat3(&cpu_pg.means),
            );
            assert_grads_close(
                &format!("{what} quats"),
                &v_quats
                    .read(&ctx)
                    .unwrap()
                    .iter()
                    .flatten()
                    .copied()
                    .collect::<Vec<_>>(),
                &cpu_pg
                    .rotations
                    .iter()
                    .flatten()
                    .copied()
                    .collect::<Vec<_>>(),
            );
            assert_grads_close(
                &format!("{what} log scales"),
                &v_scales.read(&ctx).unwrap(),
                &flat3(&cpu_pg.log_scales),
            );
            assert_grads_close(
                &format!("{what} logits"),
                &v_op.read(&ctx).unwrap(),
                &cpu_pg.opacity_logits,
            );
            assert_grads_close(&format!("{what} sh"), &v_sh.read(&ctx).unwrap(), &cpu_pg.sh);
        }
    }
    gpu::assert_clean(&ctx);
}

#[test]
fn linear_parameterisation_and_given_colours_match_cpu_twin() {
    // The path decoders such as Scaffold-GS's take: linear scales and opacities, colours
    // computed elsewhere. Projection and its VJP against `project` / `project_one_vjp`.
    use gala_train::raster::backward as bw;
    use gala_train::raster::project::{
        record_project, record_project_backward, GaussianGradBuffers, COLORS_GIVEN, LINEAR_OPACITY,
        LINEAR_SCALES,
    };
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut rng = Rng(91);
    let (w, h, n, d) = (70u32, 50u32, 600usize, 4usize);
    let cam = camera(w, h, Vec3::new(0.3, 0.1, 2.5));
    let g = scene(&mut rng, n, 0, d);
    let cm = CameraModel::<f32>::new(&cam);
    let scales: Vec<[f32; 3]> = g.log_scales.iter().map(|s| s.map(f32::exp)).collect();
    let opac: Vec<f32> = g
        .opacity_logits
        .iter()
        .map(|&l| 1.0 / (1.0 + (-l).exp()))
        .collect();
    let colors: Vec<f32> = (0..n * 3).map(|_| rng.range(0.0, 1.0)).collect();
    let splats = r::project(&cm, &g.means, &g.rotations, &scales, &opac);
    let bins = r::bin(&splats, w, h);
    let inp = RasterInputs {
        splats: &splats,
        colors: &colors,
        channels: 3,
        features: &g.features,
        feature_dim: d,
        background: &[0.0; 3],
        width: w,
        height: h,
    };
    let out = r::rasterize(&inp, &bins);
    let np = (w * h) as usize;
    let gc: Vec<f32> = (0..np * 3).map(|_| rng.range(-1.0, 1.0)).collect();
    let gd: Vec<f32> = (0..np).map(|_| rng.range(-1.0, 1.0)).collect();
    let og = r::OutputGrads {
        color: &gc,
        features: &[],
        depth: &gd,
        alpha: &[],
    };
    let rg = r::rasterize_backward(&inp, &bins, &out, &og, false);

    let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    let b_means = ctx.upload(&flat(&g.means)).unwrap();
    let b_quats = ctx.upload(&g.rotations).unwrap();
    let b_scales = ctx.upload(&flat(&scales)).unwrap();
    let b_op = ctx.upload(&opac).unwrap();
    let b_col = ctx.upload(&colors).unwrap();
    let b_feat = ctx.upload(&pack_features(&g.features, d, false)).unwrap();
    let m2 = ctx.buffer::<[f32; 2]>(n).unwrap();
    let radii = ctx.buffer::<[i32; 2]>(n).unwrap();
    let depths = ctx.buffer::<f32>(n).unwrap();
    let co = ctx.buffer::<[f32; 4]>(n).unwrap();
    let untouched = ctx.upload(&vec![7.0f32; n * 3]).unwrap();
    let flags = LINEAR_SCALES | LINEAR_OPACITY | COLORS_GIVEN;
    let mut pp = ProjectParams::new(&cam, n as u32, 0, flags, d as u32);
    let gb = GaussianBuffers {
        means: &b_means,
        quats: &b_quats,
        scales: &b_scales,
        opacities: &b_op,
        sh: &b_col,
        features: &b_feat,
    };
    let sb = SplatBuffers {
        means2d: &m2,
        radii: &radii,
        depths: &depths,
        conic_opacity: &co,
        colors: &untouched,
    };
    // The twin's gradient record, in the GPU layout.
    let stride = bw::grad_stride(3, d as u32) as usize;
    let mut record = vec![0f32; n * stride];
    for i in 0..n {
        let s = &rg.splats[i];
        let r = &mut record[i * stride..(i + 1) * stride];
        r[..7].copy_from_slice(&[
            s.mean2d[0],
            s.mean2d[1],
            s.conic[0],
            s.conic[1],
            s.conic[2],
            s.opacity,
            s.depth,
        ]);
        r[9..12].copy_from_slice(&rg.colors[i * 3..i * 3 + 3]);
    }
    let b_rec = ctx.upload(&record).unwrap();
    let v_means = ctx.buffer::<f32>(n * 3).unwrap();
    let v_quats = ctx.buffer::<[f32; 4]>(n).unwrap();
    let v_scales = ctx.buffer::<f32>(n * 3).unwrap();
    let v_op = ctx.buffer::<f32>(n).unwrap();
    let v_sh = ctx.buffer::<f32>(1).unwrap();
    let outg = GaussianGradBuffers {
        means: &v_means,
        quats: &v_quats,
        scales: &v_scales,
        opacities: &v_op,
        sh: &v_sh,
    };
    pp.grad_stride = stride as u32;
    let mut rec = ctx.record().unwrap();
    record_project(&mut rec, &pp, &gb, &sb).unwrap();
    record_project_backward(&mut rec, &pp, &gb, &radii, &b_rec, &outg).unwrap();
    rec.submit_wait().unwrap();

    assert!(untouched.read(&ctx).unwrap().iter().all(|&v| v == 7.0));
    let (gm2, gr, gz, gco) = (
        m2.read(&ctx).unwrap(),
        radii.read(&ctx).unwrap(),
        depths.read(&ctx).unwrap(),
        co.read(&ctx).unwrap(),
    );
    let (mut cm_, mut cq, mut cs, mut cop) = (vec![], vec![], vec![], vec![]);
    let (mut gsplat, mut csplat) = (vec![], vec![]);
    for i in 0..n {
        let s = &splats[i];
        assert_eq!(gr[i][0] > 0, s.visible(), "Gaussian {i}");
        let (vm, vq, vs) = if s.visible() {
            gsplat.extend([
                gm2[i][0], gm2[i][1], gz[i], gco[i][0], gco[i][1], gco[i][2], gco[i][3],
            ]);
            csplat.extend([
                s.mean2d[0],
                s.mean2d[1],
                s.depth,
                s.conic[0],
                s.conic[1],
                s.conic[2],
                s.opacity,
            ]);
            r::project_one_vjp(&cm, g.means[i], g.rotations[i], scales[i], &rg.splats[i])
        } else {
            ([0.0; 3], [0.0; 4], [0.0; 3])
        };
        cm_.extend(vm);
        cq.extend(vq);
        cs.extend(vs);
        cop.push(if s.visible() {
            rg.splats[i].opacity
        } else {
            0.0
        });
    }
    for (k, (a, b)) in gsplat.iter().zip(&csplat).enumerate() {
        assert!(
            (a - b).abs() <= 1e-5 + 1e-3 * b.abs(),
            "splat value {k}: gpu {a} cpu {b}"
        );
    }
    assert_grads_close("means", &v_means.read(&ctx).unwrap(), &cm_);
    let gq: Vec<f32> = v_quats
        .read(&ctx)
        .unwrap()
        .iter()
        .flatten()
        .copied()
        .collect();
    assert_grads_close("quats", &gq, &cq);
    assert_grads_close("linear scales", &v_scales.read(&ctx).unwrap(), &cs);
    assert_grads_close("linear opacities", &v_op.read(&ctx).unwrap(), &cop);
    gpu::assert_clean(&ctx);
}

#[test]
fn compositing_backward_with_other_channel_counts_matches_cpu_twin() {
    // The compositing kernels carry 1..=4 colour channels; the stacked ones loop over a
    // fixed 4 and mask past `channels` (so NIR unrolls them). Every variant against the
    // twin with 1, 2 and 4 channels, colours given, all four image gradients.
    use gala_train::raster::backward::{self as bw, record_backward_variant, ImageGradBuffers};
    use gala_train::raster::forward::{RasterVariant, STACKED_PIXELS};
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let native = ctx.info().float_atomic_add;
    let mut rng = Rng(23);
    let (w, h, n, d) = (53u32, 41u32, 400usize, 6usize);
    let cam = camera(w, h, Vec3::new(0.2, -0.1, 2.5));
    let g = scene(&mut rng, n, 0, d);
    let cm = CameraModel::<f32>::new(&cam);
    let scales: Vec<[f32; 3]> = g.log_scales.iter().map(|s| s.map(f32::exp)).collect();
    let opac: Vec<f32> = g
        .opacity_logits
        .iter()
        .map(|&l| 1.0 / (1.0 + (-l).exp()))
        .collect();
    let splats = r::project(&cm, &g.means, &g.rotations, &scales, &opac);
    let bins = r::bin(&splats, w, h);
    let np = (w * h) as usize;
    for c in [1usize, 2, 4] {
        let colors: Vec<f32> = (0..n * c).map(|_| rng.range(0.0, 1.0)).collect();
        let bg = [0.2f32, 0.5, 0.7, 0.9];
        let inp = RasterInputs {
            splats: &splats,
            colors: &colors,
            channels: c,
            features: &g.features,
            feature_dim: d,
            background: &bg[..c],
            width: w,
            height: h,
        };
        let out = r::rasterize(&inp, &bins);
        let gc: Vec<f32> = (0..np * c).map(|_| rng.range(-1.0, 1.0)).collect();
        let gf: Vec<f32> = (0..np * d).map(|_| rng.range(-1.0, 1.0)).collect();
        let gd: Vec<f32> = (0..np).map(|_| rng.range(-1.0, 1.0)).collect();
        let ga: Vec<f32> = (0..np).map(|_| rng.range(-1.0, 1.0)).collect();
        let og = r::OutputGrads {
            color: &gc,
            features: &gf,
            depth: &gd,
            alpha: &ga,
        };
        let cpu = r::rasterize_backward(&inp, &bins, &out, &og, false);

        let one = |v: &[f32]| {
            let mut v = v.to_vec();
            v.push(0.0);
            ctx.upload(&v).unwrap()
        };
        let sp = upload_splats(&ctx, &splats);
        let b_col = ctx.upload(&colors).unwrap();
        let feats = ctx.upload(&pack_features(&g.features, d, false)).unwrap();
        let mut ids = bins.gaussian_ids.clone();
        ids.push(0);
        let ids = ctx.upload(&ids).unwrap();
        let ranges = ctx.upload(&bins.tile_ranges).unwrap();
        let (o_c, o_f, o_d, o_a, o_t) = (
            one(&out.color),
            one(&out.features),
            one(&out.depth),
            one(&out.alpha),
            one(&out.final_t),
        );
        let o_n = ctx.upload(&out.n_contrib).unwrap();
        let (b_gc, b_gf, b_gd, b_ga) = (one(&gc), one(&gf), one(&gd), one(&ga));
        let stride = bw::grad_stride(c as u32, d as u32) as usize;
        let grads: Buffer<f32> = ctx.buffer(n * stride).unwrap();
        let dummy = ctx.buffer::<f32>(1).unwrap();
        let sb = SplatBuffers {
            means2d: &sp.means2d,
            radii: &sp.radii,
            depths: &sp.depths,
            conic_opacity: &sp.conic_opacity,
            colors: &dummy,
        };
        let rb = RasterBuffers {
            ranges: &ranges,
            ids: &ids,
            colors: &b_col,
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
        let gb = ImageGradBuffers {
            color: &b_gc,
            features: &b_gf,
            depth: &b_gd,
            alpha: &b_ga,
        };
        let mut background = [0.0f32; 4];
        background[..c].copy_from_slice(&bg[..c]);
        let rp = RasterParams {
            width: w,
            height: h,
            tiles_x: bins.tiles_x,
            channels: c as u32,
            feature_dim: d as u32,
            flags: bw::HAS_COLOR_GRAD
                | bw::HAS_FEATURE_GRAD
                | bw::HAS_DEPTH_GRAD
                | bw::HAS_ALPHA_GRAD,
            pad: [0; 2],
            background,
        };
        let variants = std::iter::once(RasterVariant::PerPixel)
            .chain(STACKED_PIXELS.map(RasterVariant::Stacked));
        for variant in variants {
            let what = format!("C={c} {variant:?}");
            let mut rec = ctx.record().unwrap();
            rec.fill(&grads, 0);
            record_backward_variant(&mut rec, &rp, &sb, &rb, &ib, &gb, &grads, !native, variant)
                .unwrap();
            rec.submit_wait().unwrap();
            let rec_g = grads.read(&ctx).unwrap();
            let col = |slot: usize, len: usize| -> Vec<f32> {
                (0..n)
                    .flat_map(|i| rec_g[i * stride + slot..i * stride + slot + len].to_vec())
                    .collect()
            };
            let cpu_m2: Vec<f32> = cpu.splats.iter().flat_map(|x| x.mean2d).collect();
            let cpu_con: Vec<f32> = cpu.splats.iter().flat_map(|x| x.conic).collect();
            let cpu_op: Vec<f32> = cpu.splats.iter().map(|x| x.opacity).collect();
            let cpu_z: Vec<f32> = cpu.splats.iter().map(|x| x.depth).collect();
            assert_grads_close(
                &format!("{what} mean2d"),
                &col(bw::slot::MEAN2D, 2),
                &cpu_m2,
            );
            assert_grads_close(&format!("{what} conic"), &col(bw::slot::CONIC, 3), &cpu_con);
            assert_grads_close(
                &format!("{what} opacity"),
                &col(bw::slot::OPACITY, 1),
                &cpu_op,
            );
            assert_grads_close(&format!("{what} depth"), &col(bw::slot::DEPTH, 1), &cpu_z);
            assert_grads_close(
                &format!("{what} colour"),
                &col(bw::slot::COLOR, c),
                &cpu.colors,
            );
            assert_grads_close(
                &format!("{what} features"),
                &col(bw::slot::COLOR + c, d),
                &cpu.features,
            );
        }
    }
    gpu::assert_clean(&ctx);
}
