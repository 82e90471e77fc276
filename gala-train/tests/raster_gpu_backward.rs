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

/// Linear scales and opacities of `g` (the parameterisation decoders such as Scaffold-GS's
/// hand the projection).
fn linear_scales_and_opacities(g: &gala_train::Gaussians) -> (Vec<[f32; 3]>, Vec<f32>) {
    let scales = g.log_scales.iter().map(|s| s.map(f32::exp)).collect();
    let opac = g
        .opacity_logits
        .iter()
        .map(|&l| 1.0 / (1.0 + (-l).exp()))
        .collect();
    (scales, opac)
}

/// The GPU's per-Gaussian gradient record (`n` records of `9 + c + d` floats, the
/// twin's slot order) against the twin's gradients, group by group.
fn assert_record_matches(
    what: &str,
    record: &[f32],
    (n, c, d): (usize, usize, usize),
    cpu: &r::RasterGrads<f32>,
) {
    use gala_train::raster::backward::{grad_stride, slot};
    let s = grad_stride(c as u32, d as u32) as usize;
    let col = |at: usize, len: usize| -> Vec<f32> {
        (0..n)
            .flat_map(|i| record[i * s + at..i * s + at + len].to_vec())
            .collect()
    };
    let m2: Vec<f32> = cpu.splats.iter().flat_map(|x| x.mean2d).collect();
    let conic: Vec<f32> = cpu.splats.iter().flat_map(|x| x.conic).collect();
    let op: Vec<f32> = cpu.splats.iter().map(|x| x.opacity).collect();
    let z: Vec<f32> = cpu.splats.iter().map(|x| x.depth).collect();
    let abs: Vec<f32> = cpu.mean2d_abs.iter().flatten().copied().collect();
    assert_grads_close(&format!("{what} mean2d"), &col(slot::MEAN2D, 2), &m2);
    assert_grads_close(&format!("{what} conic"), &col(slot::CONIC, 3), &conic);
    assert_grads_close(&format!("{what} opacity"), &col(slot::OPACITY, 1), &op);
    assert_grads_close(&format!("{what} depth"), &col(slot::DEPTH, 1), &z);
    assert_grads_close(&format!("{what} |mean2d|"), &col(slot::MEAN2D_ABS, 2), &abs);
    assert_grads_close(&format!("{what} colour"), &col(slot::COLOR, c), &cpu.colors);
    assert_grads_close(
        &format!("{what} features"),
        &col(slot::COLOR + c, d),
        &cpu.features,
    );
}

/// The twin's forward state and the image gradients on the device: what every
/// compositing-backward variant reads. `features` are packed as the kernels read them.
/// Random upstream gradients in [-1, 1) for every output of a `np`-pixel image with `c`
/// colour channels and `d` features; `view` lends them as the twin's `OutputGrads`.
struct RandomOutputGrads {
    color: Vec<f32>,
    features: Vec<f32>,
    depth: Vec<f32>,
    alpha: Vec<f32>,
}

impl RandomOutputGrads {
    fn new(rng: &mut Rng, np: usize, c: usize, d: usize) -> Self {
        let mut draw = |len: usize| (0..len).map(|_| rng.range(-1.0, 1.0)).collect::<Vec<f32>>();
        let color = draw(np * c);
        let features = draw(np * d);
        let depth = draw(np);
        let alpha = draw(np);
        Self {
            color,
            features,
            depth,
            alpha,
        }
    }

    fn view(&self) -> r::OutputGrads<'_, f32> {
        r::OutputGrads {
            color: &self.color,
            features: &self.features,
            depth: &self.depth,
            alpha: &self.alpha,
        }
    }
}

struct BackwardInputs {
    splats: common::SplatData,
    colors: Buffer<f32>,
    features: Buffer<u32>,
    ids: Buffer<u32>,
    ranges: Buffer<[u32; 2]>,
    image: [Buffer<f32>; 5],
    n_contrib: Buffer<u32>,
    grads_in: [Buffer<f32>; 4],
    dummy: Buffer<f32>,
}

impl BackwardInputs {
    fn upload(
        ctx: &gpu::Context,
        splats: &[r::Splat<f32>],
        bins: &r::TileBins,
        colors: &[f32],
        features: &[u32],
        out: &r::RenderOutput<f32>,
        og: &r::OutputGrads<'_, f32>,
    ) -> Self {
        // A trailing zero so that no buffer is empty (D = 0, no gradient given).
        let one = |v: &[f32]| {
            let mut v = v.to_vec();
            v.push(0.0);
            ctx.upload(&v).unwrap()
        };
        let mut ids = bins.gaussian_ids.clone();
        ids.push(0);
        Self {
            splats: upload_splats(ctx, splats),
            colors: ctx.upload(colors).unwrap(),
            features: ctx.upload(features).unwrap(),
            ids: ctx.upload(&ids).unwrap(),
            ranges: ctx.upload(&bins.tile_ranges).unwrap(),
            image: [
                one(&out.color),
                one(&out.features),
                one(&out.depth),
                one(&out.alpha),
                one(&out.final_t),
            ],
            n_contrib: ctx.upload(&out.n_contrib).unwrap(),
            grads_in: [
                one(og.color),
                one(og.features),
                one(og.depth),
                one(og.alpha),
            ],
            dummy: ctx.buffer::<f32>(1).unwrap(),
        }
    }

    /// Records `variant`'s backward into `grads` (zeroed first).
    fn record<'a>(
        &'a self,
        rec: &mut gpu::Recorder<'a>,
        rp: &RasterParams,
        grads: &'a Buffer<f32>,
        cas: bool,
        variant: gala_train::raster::forward::RasterVariant,
    ) {
        use gala_train::raster::backward::{record_backward_variant, ImageGradBuffers};
        let sb = SplatBuffers {
            means2d: &self.splats.means2d,
            radii: &self.splats.radii,
            depths: &self.splats.depths,
            conic_opacity: &self.splats.conic_opacity,
            colors: &self.dummy,
        };
        let rb = RasterBuffers {
            ranges: &self.ranges,
            ids: &self.ids,
            colors: &self.colors,
            features: &self.features,
        };
        let [c, f, d, a, t] = &self.image;
        let ib = ImageBuffers {
            color: c,
            features: f,
            depth: d,
            alpha: a,
            final_t: t,
            n_contrib: &self.n_contrib,
        };
        let [gc, gf, gd, ga] = &self.grads_in;
        let gb = ImageGradBuffers {
            color: gc,
            features: gf,
            depth: gd,
            alpha: ga,
        };
        rec.fill(grads, 0);
        record_backward_variant(rec, rp, &sb, &rb, &ib, &gb, grads, cas, variant).unwrap();
    }
}

#[test]
fn backward_matches_cpu_twin() {
    use gala_train::raster::backward as bw;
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
        let mut grads_out = RandomOutputGrads::new(&mut rng, np, 3, d);
        if sparse && d > 0 {
            for px in grads_out.features.chunks_exact_mut(d) {
                if rng.range(0.0, 1.0) > 0.03 {
                    px.fill(0.0);
                }
            }
        }
        let og = grads_out.view();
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
        let packed = pack_features(&p.features, d, f16f);
        let bi = BackwardInputs::upload(
            &ctx,
            &fwd.splats,
            &fwd.bins,
            &fwd.colors,
            &packed,
            &fwd.output,
            &og,
        );
        let stride = bw::grad_stride(3, d as u32);
        let grads: Buffer<f32> = ctx.buffer(n * stride as usize).unwrap();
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
            features: &bi.features,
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
            bi.record(&mut rec, &rp, &grads, cas, variant);
            record_project_backward(&mut rec, &pp, &gbufs, &bi.splats.radii, &grads, &outg)
                .unwrap();
            rec.submit_wait().unwrap();
            let rec_g = grads.read(&ctx).unwrap();
            assert_record_matches(&what, &rec_g, (n, 3, d), &cpu_rg);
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
    let (scales, opac) = linear_scales_and_opacities(&g);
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
    use gala_train::raster::backward as bw;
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
    let (scales, opac) = linear_scales_and_opacities(&g);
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
        let grads_out = RandomOutputGrads::new(&mut rng, np, c, d);
        let og = grads_out.view();
        let cpu = r::rasterize_backward(&inp, &bins, &out, &og, false);

        let packed = pack_features(&g.features, d, false);
        let bi = BackwardInputs::upload(&ctx, &splats, &bins, &colors, &packed, &out, &og);
        let stride = bw::grad_stride(c as u32, d as u32) as usize;
        let grads: Buffer<f32> = ctx.buffer(n * stride).unwrap();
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
            bi.record(&mut rec, &rp, &grads, !native, variant);
            rec.submit_wait().unwrap();
            let rec_g = grads.read(&ctx).unwrap();
            assert_record_matches(&what, &rec_g, (n, c, d), &cpu);
        }
    }
    gpu::assert_clean(&ctx);
}
