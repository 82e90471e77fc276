//! Scaffold-GS decoding kernels against their CPU twin, and the twin's backward against
//! central finite differences (f64). Skips without Vulkan unless GALA_REQUIRE_VULKAN=1.
//!
//! Tolerances: forward |gpu − cpu| ≤ 1e-5·(1 + |cpu|) (exp/sigmoid differ by ulps);
//! backward ≤ 1e-5·(1 + |cpu|) (no atomics: same order of sums); FD relative 1e-6.

#![allow(clippy::needless_range_loop)]

use gala_train::gpu;
use gala_train::train::stage1::decode::{self as dec, DecodeParams};
use gala_train::train::stage1::reference::{self as r, DecodeDims};
use glam::Vec3;

mod common;
use common::{camera, Rng};

fn close(what: &str, gpu: &[f32], cpu: &[f32]) {
    assert_eq!(gpu.len(), cpu.len(), "{what}: lengths");
    for i in 0..gpu.len() {
        assert!(
            (gpu[i] - cpu[i]).abs() <= 1e-5 * (1.0 + cpu[i].abs()),
            "{what}[{i}]: gpu {} cpu {}",
            gpu[i],
            cpu[i]
        );
    }
}

fn rand(rng: &mut Rng, n: usize, a: f32, b: f32) -> Vec<f32> {
    (0..n).map(|_| rng.range(a, b)).collect()
}

#[test]
fn decode_kernels_match_twin() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut rng = Rng(11);
    for &(n, k, f, d) in &[
        (1usize, 1usize, 1usize, 0usize),
        (77, 3, 16, 16),
        (1000, 5, 8, 3),
    ] {
        let dims = DecodeDims {
            n,
            k,
            feat_dim: f,
            ins_dim: d,
        };
        let m = n * k;
        let cam = camera(64, 48, Vec3::new(0.3, -0.2, 3.0));
        let anchors = rand(&mut rng, n * 3, -1.0, 1.0);
        let feats = rand(&mut rng, n * f, -1.0, 1.0);
        let offsets = rand(&mut rng, m * 3, -1.0, 1.0);
        let ls = rand(&mut rng, n * 6, -3.0, -1.0);
        let cov = rand(&mut rng, m * 7, -2.0, 2.0);
        let ins = rand(&mut rng, m * d, -1.0, 1.0);
        let opacity = rand(&mut rng, m, -1.0, 1.0);
        let stride = 12 + d;
        let record = rand(&mut rng, m * stride, -1.0, 1.0);
        let gm = rand(&mut rng, m * 3, -1.0, 1.0);
        let gs = rand(&mut rng, m * 3, -1.0, 1.0);
        let gq = rand(&mut rng, m * 4, -1.0, 1.0);
        let radii: Vec<[i32; 2]> = (0..m).map(|i| [(i % 3) as i32, 0]).collect();
        let p = DecodeParams::new(&dims, &cam, stride as u32, 0.37);
        let up = |v: &[f32]| ctx.upload(v).unwrap();
        let (b_anchors, b_feats, b_off, b_ls, b_cov, b_ins, b_op, b_rec, b_gm, b_gs) = (
            up(&anchors),
            up(&feats),
            up(&offsets),
            up(&ls),
            up(&cov),
            up(&ins),
            up(&opacity),
            up(&record),
            up(&gm),
            up(&gs),
        );
        let b_gq = ctx
            .upload(bytemuck::cast_slice::<f32, [f32; 4]>(&gq))
            .unwrap();
        let b_radii = ctx.upload(&radii).unwrap();
        let z = |len: usize| ctx.buffer::<f32>(len.max(1)).unwrap();
        let b_inputs = z(n * (f + 4));
        let (b_means, b_scales) = (z(m * 3), z(m * 3));
        let b_quats = ctx.buffer::<[f32; 4]>(m.max(1)).unwrap();
        let b_feat = ctx.buffer::<u32>((m * d).max(1)).unwrap();
        let (o_off, o_ls, o_cov, o_col, o_ins) = (z(m * 3), z(n * 6), z(m * 7), z(m * 3), z(m * d));
        let (d0, d1, d2) = (
            up(&rand(&mut rng, n * (f + 4), -1.0, 1.0)),
            up(&rand(&mut rng, n * (f + 4), -1.0, 1.0)),
            up(&rand(&mut rng, n * (f + 4), -1.0, 1.0)),
        );
        let o_feats = z(n * f);
        let (s_ga, s_gc, s_oa, s_ac) = (z(m), z(m), z(n), z(n));
        let mut rec = ctx.record().unwrap();
        dec::record_inputs(&mut rec, &p, &b_anchors, &b_feats, &b_inputs).unwrap();
        dec::record_assemble(
            &mut rec, &p, &b_anchors, &b_off, &b_ls, &b_cov, &b_ins, &b_means, &b_scales, &b_quats,
            &b_feat,
        )
        .unwrap();
        dec::record_assemble_backward(
            &mut rec,
            &p,
            &dec::AssembleBackwardInputs {
                offsets: &b_off,
                log_scaling: &b_ls,
                cov: &b_cov,
                opacity: &b_op,
                g_means: &b_gm,
                g_scales: &b_gs,
                g_quats: &b_gq,
                record: &b_rec,
            },
            &dec::AssembleBackwardOutputs {
                offsets: &o_off,
                log_scaling: &o_ls,
                cov: &o_cov,
                color: &o_col,
                ins: &o_ins,
            },
        )
        .unwrap();
        dec::record_inputs_backward(&mut rec, &p, [&d0, &d1, &d2], &o_feats).unwrap();
        let sb = dec::StatsBuffers {
            grad_accum: &s_ga,
            grad_count: &s_gc,
            opacity_accum: &s_oa,
            anchor_count: &s_ac,
        };
        // Two views' worth: the Scaffold-GS statistic, then the absgrad one (AbsGS).
        dec::record_stats(&mut rec, &p, &b_anchors, &b_radii, &b_op, &b_rec, &sb).unwrap();
        let p_abs = p.with_stats_slot(dec::ABSGRAD_SLOT);
        dec::record_stats(&mut rec, &p_abs, &b_anchors, &b_radii, &b_op, &b_rec, &sb).unwrap();
        rec.submit_wait().unwrap();
        let rd = |b: &gpu::Buffer<f32>, len: usize| b.read_range(&ctx, 0, len).unwrap();

        let center = {
            let c = cam.center();
            [c.x, c.y, c.z]
        };
        close(
            "inputs",
            &rd(&b_inputs, n * (f + 4)),
            &r::decode_inputs(&dims, &anchors, &feats, center),
        );
        let a = r::assemble(&dims, &anchors, &offsets, &ls, &cov, &ins);
        close("means", &rd(&b_means, m * 3), &a.means);
        close("scales", &rd(&b_scales, m * 3), &a.scales);
        let q: Vec<f32> = b_quats.read_range(&ctx, 0, m).unwrap().concat();
        close("quats", &q, &a.quats);
        let fw: Vec<f32> = b_feat
            .read_range(&ctx, 0, m * d)
            .unwrap()
            .into_iter()
            .map(f32::from_bits)
            .collect();
        close("features", &fw, &a.features);
        let g = r::assemble_backward(
            &dims, &offsets, &ls, &cov, &opacity, &gm, &gs, &gq, &record, stride, 0.37,
        );
        close("d offsets", &rd(&o_off, m * 3), &g.offsets);
        close("d log_scaling", &rd(&o_ls, n * 6), &g.log_scaling);
        close("d cov", &rd(&o_cov, m * 7), &g.cov);
        close("d color", &rd(&o_col, m * 3), &g.color);
        close("d ins", &rd(&o_ins, m * d), &g.ins);
        let (h0, h1, h2) = (
            rd(&d0, n * (f + 4)),
            rd(&d1, n * (f + 4)),
            rd(&d2, n * (f + 4)),
        );
        close(
            "d feats",
            &rd(&o_feats, n * f),
            &r::inputs_backward(&dims, &[&h0, &h1, &h2]),
        );
        let (mut ga, mut gc, mut oa, mut ac) =
            (vec![0.0; m], vec![0.0; m], vec![0.0; n], vec![0.0; n]);
        for slot in [0, dec::ABSGRAD_SLOT as usize] {
            r::accumulate_stats(
                &dims, &cam, &anchors, &radii, &opacity, &record, stride, slot, &mut ga, &mut gc,
                &mut oa, &mut ac,
            );
        }
        assert!(ac.iter().any(|&c| c > 0.0), "some anchors in view");
        close("grad accum", &rd(&s_ga, m), &ga);
        close("grad count", &rd(&s_gc, m), &gc);
        close("opacity accum", &rd(&s_oa, n), &oa);
        close("anchor count", &rd(&s_ac, n), &ac);
    }
    gpu::assert_clean(&ctx);
}

/// L = Σ rm·means + Σ rs·scales + Σ rq·quats + reg·Σ_{o>0} Π scale; the twin's backward
/// (fed ∂L/∂means = rm etc.) must equal central differences of L in offsets, log-scaling
/// and cov.
#[test]
fn assemble_backward_matches_finite_differences() {
    let mut rng = Rng(5);
    let dims = DecodeDims {
        n: 4,
        k: 3,
        feat_dim: 2,
        ins_dim: 2,
    };
    let m = dims.gaussians();
    let f64s = |rng: &mut Rng, len: usize, a: f64, b: f64| -> Vec<f64> {
        (0..len).map(|_| rng.range_f64(a, b)).collect()
    };
    let anchors = f64s(&mut rng, 12, -1.0, 1.0);
    let offsets = f64s(&mut rng, m * 3, -1.0, 1.0);
    let ls = f64s(&mut rng, 24, -1.0, 0.5);
    let cov = f64s(&mut rng, m * 7, -2.0, 2.0);
    let ins = f64s(&mut rng, m * 2, -1.0, 1.0);
    let opacity: Vec<f64> = (0..m)
        .map(|i| if i % 3 == 0 { -0.5 } else { 0.5 })
        .collect();
    let (rm, rs, rq) = (
        f64s(&mut rng, m * 3, -1.0, 1.0),
        f64s(&mut rng, m * 3, -1.0, 1.0),
        f64s(&mut rng, m * 4, -1.0, 1.0),
    );
    let reg = 0.7;
    let loss = |off: &[f64], ls: &[f64], cov: &[f64]| -> f64 {
        let a = r::assemble(&dims, &anchors, off, ls, cov, &ins);
        let mut l = 0.0;
        for i in 0..m * 3 {
            l += rm[i] * a.means[i] + rs[i] * a.scales[i];
        }
        for i in 0..m * 4 {
            l += rq[i] * a.quats[i];
        }
        for g in 0..m {
            if opacity[g] > 0.0 {
                l += reg * a.scales[g * 3] * a.scales[g * 3 + 1] * a.scales[g * 3 + 2];
            }
        }
        l
    };
    let stride = 12 + 2;
    let record = vec![0.0; m * stride];
    let g = r::assemble_backward(
        &dims, &offsets, &ls, &cov, &opacity, &rm, &rs, &rq, &record, stride, reg,
    );
    let h = 1e-6;
    let fd = |which: usize, i: usize| -> f64 {
        let (mut o, mut l, mut c) = (offsets.clone(), ls.clone(), cov.clone());
        let v = [&mut o, &mut l, &mut c][which].as_mut_slice();
        let x = v[i];
        v[i] = x + h;
        let (o1, l1, c1) = (o.clone(), l.clone(), c.clone());
        let up = loss(&o1, &l1, &c1);
        let v = [&mut o, &mut l, &mut c][which].as_mut_slice();
        v[i] = x - h;
        (up - loss(&o, &l, &c)) / (2.0 * h)
    };
    for (which, name, grads) in [
        (0, "offsets", &g.offsets),
        (1, "log_scaling", &g.log_scaling),
        (2, "cov", &g.cov),
    ] {
        for i in 0..grads.len() {
            let e = fd(which, i);
            assert!(
                (e - grads[i]).abs() <= 1e-6 * (1.0 + e.abs()),
                "{name}[{i}]: analytic {} fd {e}",
                grads[i]
            );
        }
    }
}

/// Frustum culling (`scaffold_cull.wgsl`) against its twin: the same kept anchors exactly,
/// rows/slots/count consistent; a culled anchor's Gaussians are culled by the projection
/// twin even with the largest outputs the decoders allow (opacity 1, scale e^{ls[3..6]},
/// any rotation), so culling changes no pixel. Then the densification statistics of a
/// culled step (`record_stats_rows`: compact rows, statistics indexed by anchor) against
/// the twin run on the kept rows.
#[test]
fn cull_matches_twin_and_keeps_every_drawable_anchor() {
    use gala_train::raster::reference::{project, CameraModel};
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut rng = Rng(23);
    for &(n, k) in &[(1usize, 1usize), (2000, 3), (5000, 10)] {
        let dims = DecodeDims {
            n,
            k,
            feat_dim: 4,
            ins_dim: 0,
        };
        let m = n * k;
        let cam = camera(64, 48, Vec3::new(0.3, -0.2, 3.0));
        // Anchors around and behind the camera, scales from tiny to a third of the scene.
        let anchors = rand(&mut rng, n * 3, -6.0, 6.0);
        let offsets = rand(&mut rng, m * 3, -1.0, 1.0);
        let ls = rand(&mut rng, n * 6, -4.0, -0.5);
        let p = DecodeParams::new(&dims, &cam, 0, 0.0);
        let up = |v: &[f32]| ctx.upload(v).unwrap();
        let (b_anchors, b_off, b_ls) = (up(&anchors), up(&offsets), up(&ls));
        let u = || ctx.upload(&vec![7u32; n]).unwrap();
        let (keep, rows, slot, count) = (u(), u(), u(), ctx.upload(&[7u32]).unwrap());
        let cb = dec::CullBuffers {
            keep: &keep,
            rows: &rows,
            slot: &slot,
            count: &count,
        };
        let mut rec = ctx.record().unwrap();
        dec::record_cull(&mut rec, &p, &b_anchors, &b_off, &b_ls, &cb).unwrap();
        rec.submit_wait().unwrap();
        let want = r::cull_anchors(&dims, &cam, &anchors, &offsets, &ls);
        let kept = count.read(&ctx).unwrap()[0] as usize;
        let (keep, rows, slot) = (
            keep.read(&ctx).unwrap(),
            rows.read(&ctx).unwrap(),
            slot.read(&ctx).unwrap(),
        );
        eprintln!("n {n} k {k}: kept {kept}");
        assert_eq!(rows[..kept], want[..], "kept anchors differ from the twin");
        for a in 0..n {
            let s = slot[a];
            assert_eq!(
                keep[a] != 0,
                s != u32::MAX,
                "anchor {a}: flag and slot disagree"
            );
            if s != u32::MAX {
                assert_eq!(rows[s as usize], a as u32, "anchor {a}: slot {s}");
            }
        }
        if n > 1 {
            assert!(kept > n / 20 && kept < n - n / 20, "{kept} of {n} kept");
        }
        // Conservative: the projection culls every Gaussian of a culled anchor.
        let model = CameraModel::<f32>::new(&cam);
        let mut drawn_kept = 0;
        for a in 0..n {
            let s0: [f32; 3] = std::array::from_fn(|c| ls[a * 6 + c].exp());
            let s1: [f32; 3] = std::array::from_fn(|c| ls[a * 6 + 3 + c].exp());
            let means: Vec<[f32; 3]> = (0..k)
                .map(|j| {
                    std::array::from_fn(|c| {
                        anchors[a * 3 + c] + offsets[(a * k + j) * 3 + c] * s0[c]
                    })
                })
                .collect();
            let mut drawn = false;
            for q in 0..8 {
                let quat = if q == 0 {
                    [1.0, 0.0, 0.0, 0.0]
                } else {
                    [
                        rng.range(-1.0, 1.0),
                        rng.range(-1.0, 1.0),
                        rng.range(-1.0, 1.0),
                        rng.range(-1.0, 1.0),
                    ]
                };
                let sp = project(&model, &means, &vec![quat; k], &vec![s1; k], &vec![1.0; k]);
                drawn |= sp.iter().any(|s| s.visible());
            }
            if keep[a] == 0 {
                assert!(
                    !drawn,
                    "anchor {a} culled but one of its Gaussians is drawn"
                );
            } else {
                drawn_kept += drawn as usize;
            }
        }
        eprintln!(
            "  kept anchors the projection draws at the largest outputs: {drawn_kept}/{kept}"
        );

        // Statistics of a culled step: kernel rows are the kept anchors.
        let cd = DecodeDims { n: kept, ..dims };
        let cm = kept * k;
        let stride = 12;
        let c_anchors: Vec<f32> = want
            .iter()
            .flat_map(|&a| anchors[a as usize * 3..a as usize * 3 + 3].to_vec())
            .collect();
        let radii: Vec<[i32; 2]> = (0..cm.max(1)).map(|i| [(i % 3) as i32, 0]).collect();
        let opacity = rand(&mut rng, cm.max(1), -1.0, 1.0);
        let record = rand(&mut rng, cm.max(1) * stride, -1.0, 1.0);
        let z = |len: usize| ctx.buffer::<f32>(len.max(1)).unwrap();
        let (s_ga, s_gc, s_oa, s_ac) = (z(m), z(m), z(n), z(n));
        let b_rows = ctx.upload(&rows).unwrap();
        let (b_ca, b_radii, b_op, b_rec) = (
            up(&pad(&c_anchors)),
            ctx.upload(&radii).unwrap(),
            up(&opacity),
            up(&record),
        );
        let sb = dec::StatsBuffers {
            grad_accum: &s_ga,
            grad_count: &s_gc,
            opacity_accum: &s_oa,
            anchor_count: &s_ac,
        };
        let cp = DecodeParams::new(&cd, &cam, stride as u32, 0.0);
        let mut rec = ctx.record().unwrap();
        dec::record_stats_rows(
            &mut rec,
            &cp,
            Some((&b_rows, n)),
            &b_ca,
            &b_radii,
            &b_op,
            &b_rec,
            &sb,
        )
        .unwrap();
        rec.submit_wait().unwrap();
        let (mut ga, mut gc, mut oa, mut ac) = (
            vec![0.0; cm],
            vec![0.0; cm],
            vec![0.0; kept],
            vec![0.0; kept],
        );
        r::accumulate_stats(
            &cd,
            &cam,
            &c_anchors,
            &radii[..cm],
            &opacity[..cm],
            &record,
            stride,
            0,
            &mut ga,
            &mut gc,
            &mut oa,
            &mut ac,
        );
        let (mut fga, mut fgc, mut foa, mut fac) =
            (vec![0.0; m], vec![0.0; m], vec![0.0; n], vec![0.0; n]);
        for (i, &a) in want.iter().enumerate() {
            let a = a as usize;
            foa[a] = oa[i];
            fac[a] = ac[i];
            fga[a * k..a * k + k].copy_from_slice(&ga[i * k..i * k + k]);
            fgc[a * k..a * k + k].copy_from_slice(&gc[i * k..i * k + k]);
        }
        let rd = |b: &gpu::Buffer<f32>, len: usize| b.read_range(&ctx, 0, len).unwrap();
        close("culled grad accum", &rd(&s_ga, m), &fga);
        close("culled grad count", &rd(&s_gc, m), &fgc);
        close("culled opacity accum", &rd(&s_oa, n), &foa);
        close("culled anchor count", &rd(&s_ac, n), &fac);
    }
    gpu::assert_clean(&ctx);
}

fn pad(v: &[f32]) -> Vec<f32> {
    if v.is_empty() {
        vec![0.0]
    } else {
        v.to_vec()
    }
}
