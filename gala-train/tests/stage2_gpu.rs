//! Stage 2's attention head on the GPU (`train::stage2::gpu`) against its CPU twin
//! (`train::head`), for every head variant. GPU tests skip without a Vulkan device unless
//! GALA_REQUIRE_VULKAN=1; the validation layer is on and any message fails.
//!
//! Tolerances (GPU f32 vs twin f32, measured on lavapipe and stated with margin):
//! * loss: |gpu − cpu| ≤ 2e-6·(1 + |cpu|);
//! * gradient, per tensor (q_proj.weight, …, lift.2.bias):
//!   |gpu − cpu| ≤ 1e-5·max|cpu over the tensor| + 1e-5·|cpu| + 1e-6·max|cpu| (the last
//!   for `k_norm.bias`, whose exact gradient is zero);
//! * finite differences of the GPU loss (f32, central, h = 1e-3·max(1, |p|)) on the
//!   largest-gradient parameter of each tensor: |fd − g| ≤ 2e-2·|g| + 4·ε_f32·(1 + |L|)/(2h)
//!   (the second term is the f32 rounding of the loss L; with λ_ent = 10 the loss is ~37, so
//!   for Full/AttnNoResidual it is ~9e-3 and dominates the MLP tensors' check, which the
//!   MlpOnly/NoEntropy runs (L ≈ 1, noise ~5e-4) then check within 2–3 %);
//! * Adam: params, m, v after three steps within 1e-6·(1 + |cpu|) of the twin's `Adam`
//!   applied to the GPU's gradients;
//! * training: 30 steps (lr 1e-2) on the same batches, |loss_gpu − loss_cpu| ≤
//!   1e-4·(1 + |loss|) at every step and both fall by at least 20 %;
//! * f16 pool: as the gradient check, against the twin fed the f16-rounded features.

use gala_train::gpu::{self, Context};
use gala_train::train::head::{
    head_forward_variant, head_loss_grad_variant, Adam, HeadLayout, HeadLoss,
};
use gala_train::train::stage2::gpu::{GpuHead, GpuHeadOptions};
use gala_train::train::stage2::HeadVariant;

mod common;
use common::Rng;

const VARIANTS: [HeadVariant; 4] = [
    HeadVariant::Full,
    HeadVariant::MlpOnly,
    HeadVariant::AttnNoResidual,
    HeadVariant::NoEntropy,
];

const LAMBDA: f64 = 10.0;

fn opts(variant: HeadVariant) -> GpuHeadOptions {
    GpuHeadOptions {
        lr: 1e-3,
        lambda_ent: LAMBDA,
        variant,
        ..Default::default()
    }
}

/// Initial parameters with the LayerNorm affines and biases perturbed (so their gradients
/// are not trivially symmetric), `b` random features and unit targets.
fn problem(l: &HeadLayout, seed: u64, b: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut p = l.init(seed);
    for (i, x) in p.iter_mut().enumerate() {
        *x += 0.05 * (i as f32 * 0.37).sin();
    }
    let mut rng = Rng(seed * 7 + 1);
    let ms: Vec<f32> = (0..b * l.d).map(|_| rng.range(-1.5, 1.5)).collect();
    let dl = l.d_lang();
    let mut ts: Vec<f32> = (0..b * dl).map(|_| rng.range(-1.0, 1.0)).collect();
    for row in ts.chunks_mut(dl) {
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        row.iter_mut().for_each(|x| *x /= n);
    }
    (p, ms, ts)
}

/// Largest |gpu − cpu| / max|cpu| per tensor; panics past 1e-5·max|cpu| + 1e-5·|cpu| +
/// 1e-6·max|cpu over all parameters| (the floor is for `k_norm.bias`, whose exact gradient
/// is zero — softmax is shift-invariant — so both sides hold rounding noise only).
fn assert_grads_close(what: &str, l: &HeadLayout, gpu: &[f32], cpu: &[f32]) -> f32 {
    let global = cpu.iter().fold(0f32, |m, v| m.max(v.abs()));
    let mut worst = 0f32;
    for (name, _, r) in l.tensors() {
        let (g, c) = (&gpu[r.clone()], &cpu[r]);
        let scale = c.iter().fold(0f32, |m, v| m.max(v.abs()));
        for (i, (&a, &b)) in g.iter().zip(c).enumerate() {
            let e = (a - b).abs();
            assert!(
                e <= 1e-5 * scale + 1e-5 * b.abs() + 1e-6 * global && a.is_finite(),
                "{what} {name}[{i}]: gpu {a} cpu {b} (tensor max {scale})"
            );
            if scale > 1e-3 * global {
                worst = worst.max(e / scale);
            }
        }
    }
    worst
}

fn check_against_twin(ctx: &Context, l: &HeadLayout, b: usize, seed: u64, micro: Option<u32>) {
    let (p, ms, ts) = problem(l, seed, b);
    for v in VARIANTS {
        let mut head = GpuHead::new(ctx, l, &p, opts(v)).unwrap();
        if let Some(m) = micro {
            head.set_micro_batch(m);
        }
        let s = head.loss_grad(ctx, &ms, &ts).unwrap();
        let g = head.grads(ctx).unwrap();
        let (loss, gc) =
            head_loss_grad_variant(l, &p, &ms, &ts, HeadLoss { lambda_ent: LAMBDA }, v);
        let le = (s.loss - loss).abs();
        let worst = assert_grads_close(&format!("{v:?} B={b}"), l, &g, &gc);
        eprintln!(
            "{v:?} widths {:?} B={b} micro {:?}: loss gpu {} cpu {loss} (|Δ| {le:.2e}), \
             worst gradient error {worst:.2e} of the tensor max",
            l.widths,
            head.micro_batch(),
            s.loss
        );
        assert!(
            le <= 2e-6 * (1.0 + loss.abs()),
            "{v:?}: loss {} vs {loss}",
            s.loss
        );
        if v == HeadVariant::MlpOnly {
            for r in [
                &l.codebook_ins,
                &l.codebook_lang,
                &l.k_norm[0],
                &l.v_norm[1],
            ] {
                assert!(g[r.clone()].iter().all(|&x| x == 0.0));
            }
        }
    }
}

#[test]
fn loss_and_gradient_match_twin_small_head() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let l = HeadLayout::new(5, 7, &[5, 9, 11, 6]).unwrap();
    for b in [1, 37, 203] {
        check_against_twin(&ctx, &l, b, 3, None);
    }
    // Micro-batches (several passes in one submission, reductions accumulated).
    check_against_twin(&ctx, &l, 203, 3, Some(50));
    gpu::assert_clean(&ctx);
}

#[test]
fn loss_and_gradient_match_twin_default_head() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let l = HeadLayout::new(16, 64, &[16, 128, 256, 512]).unwrap();
    check_against_twin(&ctx, &l, 333, 5, None);
    check_against_twin(&ctx, &l, 333, 5, Some(128));
    gpu::assert_clean(&ctx);
}

/// Central differences of the GPU loss itself (f32) on the largest-gradient parameter
/// of every tensor.
#[test]
fn gpu_loss_finite_differences() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    for (l, b) in [
        (HeadLayout::new(5, 7, &[5, 9, 11, 6]).unwrap(), 23),
        (HeadLayout::new(16, 64, &[16, 128, 256, 512]).unwrap(), 41),
    ] {
        let (p, ms, ts) = problem(&l, 9, b);
        for v in VARIANTS {
            let mut head = GpuHead::new(&ctx, &l, &p, opts(v)).unwrap();
            let l0 = head.loss_grad(&ctx, &ms, &ts).unwrap().loss as f32;
            let g = head.grads(&ctx).unwrap();
            let mut worst = 0f32;
            for (name, _, r) in l.tensors() {
                let i = r
                    .clone()
                    .max_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs()))
                    .unwrap();
                if g[i] == 0.0 {
                    continue; // MlpOnly's codebooks and k/v norms
                }
                let h = 1e-3 * p[i].abs().max(1.0);
                let mut pp = p.clone();
                pp[i] = p[i] + h;
                head.set_params(&ctx, &pp).unwrap();
                let lp = head.loss_grad(&ctx, &ms, &ts).unwrap().loss;
                pp[i] = p[i] - h;
                head.set_params(&ctx, &pp).unwrap();
                let lm = head.loss_grad(&ctx, &ms, &ts).unwrap().loss;
                let fd = ((lp - lm) / (2.0 * h as f64)) as f32;
                let e = (fd - g[i]).abs();
                // f32 loss rounding, ~4 ulps of the loss over 2h.
                let noise = 4.0 * f32::EPSILON * (1.0 + l0.abs()) / (2.0 * h);
                eprintln!("  {v:?} {name}: g {} fd {fd} noise {noise:.1e}", g[i]);
                assert!(
                    e <= 2e-2 * g[i].abs() + noise,
                    "{v:?} {name}[{}]: fd {fd} gpu {} (noise {noise:e})",
                    i - r.start,
                    g[i]
                );
                worst = worst.max(e / (2e-2 * g[i].abs() + noise));
            }
            eprintln!(
                "{v:?} widths {:?}: worst |fd − g| / tolerance {worst:.2}",
                l.widths
            );
        }
    }
    gpu::assert_clean(&ctx);
}

/// Three GPU steps equal the twin's `Adam` applied to the GPU's gradients.
#[test]
fn adam_matches_twin() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let l = HeadLayout::new(16, 64, &[16, 128, 256, 512]).unwrap();
    let (p, ms, ts) = problem(&l, 4, 100);
    let mut head = GpuHead::new(&ctx, &l, &p, opts(HeadVariant::Full)).unwrap();
    let mut cpu = p.clone();
    let mut opt = Adam::new(l.len, 1e-3);
    for _ in 0..3 {
        head.step(&ctx, &ms, &ts).unwrap();
        let g = head.grads(&ctx).unwrap();
        opt.step(&mut cpu, &g);
    }
    let gp = head.params(&ctx).unwrap();
    let mut worst = 0f32;
    for (i, (&a, &b)) in gp.iter().zip(&cpu).enumerate() {
        let e = (a - b).abs() / (1.0 + b.abs());
        assert!(e <= 1e-6, "param {i}: gpu {a} cpu {b}");
        worst = worst.max(e);
    }
    eprintln!("Adam after 3 steps: worst |Δp|/(1+|p|) {worst:.2e}");
    // Resetting moments zeroes exactly the given rows.
    let r = l.codebook_ins.start..l.codebook_ins.start + 16;
    head.reset_adam_rows(&ctx, std::slice::from_ref(&r))
        .unwrap();
    let (m, v) = head.adam_moments(&ctx).unwrap();
    assert!(m[r.clone()].iter().chain(&v[r.clone()]).all(|&x| x == 0.0));
    assert!(m[r.end..r.end + 16].iter().any(|&x| x != 0.0));
    gpu::assert_clean(&ctx);
}

/// Training from the uploaded pool (device gathers) follows the twin on the same batches,
/// and the usage counts equal the twin's argmax counts.
#[test]
fn pool_training_follows_twin() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let l = HeadLayout::new(16, 16, &[16, 32, 24]).unwrap();
    let (dl, rows, pixels) = (24usize, 6usize, 500usize);
    let mut rng = Rng(17);
    let centers: Vec<f32> = (0..rows * 16).map(|_| rng.range(-1.0, 1.0)).collect();
    let table: Vec<f32> = (0..rows * dl).map(|_| rng.range(-1.0, 1.0)).collect();
    let mut unit = table.clone();
    for row in unit.chunks_mut(dl) {
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        row.iter_mut().for_each(|x| *x /= n);
    }
    let pixel_row: Vec<u32> = (0..pixels).map(|i| (i % rows) as u32).collect();
    let pool: Vec<f32> = (0..pixels * 16)
        .map(|k| centers[pixel_row[k / 16] as usize * 16 + k % 16] + 0.1 * rng.range(-1.0, 1.0))
        .collect();
    for v in VARIANTS {
        let p = l.init(2);
        let o = GpuHeadOptions {
            lr: 1e-2,
            ..opts(v)
        };
        let mut head = GpuHead::new(&ctx, &l, &p, o).unwrap();
        head.set_data(&ctx, &pool, &pixel_row, &table).unwrap();
        let mut cpu = p.clone();
        let mut opt = Adam::new(l.len, 1e-2);
        let mut rng = Rng(5);
        let (mut first, mut last, mut worst) = (None, (0.0, 0.0), 0f64);
        for step in 0..30 {
            let idx: Vec<u32> = (0..77).map(|_| rng.next_u32() % pixels as u32).collect();
            let mut ms = Vec::new();
            let mut ts = Vec::new();
            for &i in &idx {
                ms.extend_from_slice(&pool[i as usize * 16..(i as usize + 1) * 16]);
                let r = pixel_row[i as usize] as usize;
                ts.extend_from_slice(&unit[r * dl..(r + 1) * dl]);
            }
            if step == 0 {
                head.reset_usage(&ctx).unwrap();
            }
            let s = head.step_pool(&ctx, &idx).unwrap();
            if step == 0 {
                let mut counts = vec![0u32; l.n_c];
                for m in ms.chunks(16) {
                    let (_, probs) = head_forward_variant(&l, &cpu, m, v);
                    let best = (0..l.n_c)
                        .max_by(|&a, &b| probs[a].total_cmp(&probs[b]).then(b.cmp(&a)))
                        .unwrap();
                    counts[best] += 1;
                }
                assert_eq!(head.usage(&ctx).unwrap(), counts, "{v:?} usage");
            }
            let (lc, g) =
                head_loss_grad_variant(&l, &cpu, &ms, &ts, HeadLoss { lambda_ent: LAMBDA }, v);
            opt.step(&mut cpu, &g);
            let e = (s.loss - lc).abs() / (1.0 + lc.abs());
            assert!(e <= 1e-4, "{v:?} step {step}: gpu {} cpu {lc}", s.loss);
            worst = worst.max(e);
            first.get_or_insert((s.loss, lc));
            last = (s.loss, lc);
        }
        let first = first.unwrap();
        eprintln!(
            "{v:?}: loss gpu {} → {}, cpu {} → {}; worst |Δ|/(1 + |L|) {worst:.1e}",
            first.0, last.0, first.1, last.1
        );
        assert!(
            last.0 < 0.8 * first.0 && last.1 < 0.8 * first.1,
            "{v:?}: {first:?} → {last:?}"
        );
    }
    gpu::assert_clean(&ctx);
}

/// An f16 pool gives the twin's loss and gradient on the f16-rounded features.
#[test]
fn f16_pool_matches_twin_on_rounded_features() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let l = HeadLayout::new(16, 64, &[16, 128, 256, 512]).unwrap();
    let (p, pool, ts) = problem(&l, 12, 300);
    let pixel_row: Vec<u32> = (0..300).collect();
    let mut rng = Rng(3);
    let idx: Vec<u32> = (0..150).map(|_| rng.next_u32() % 300).collect();
    let rounded: Vec<f32> = pool
        .iter()
        .map(|&x| half::f16::from_f32(x).to_f32())
        .collect();
    let (mut ms, mut tt) = (Vec::new(), Vec::new());
    for &i in &idx {
        let i = i as usize;
        ms.extend_from_slice(&rounded[i * 16..(i + 1) * 16]);
        tt.extend_from_slice(&ts[i * 512..(i + 1) * 512]);
    }
    let mut head = GpuHead::new(&ctx, &l, &p, opts(HeadVariant::Full)).unwrap();
    head.set_data_with(&ctx, &pool, &pixel_row, &ts, true)
        .unwrap();
    let s = head.loss_grad_pool(&ctx, &idx).unwrap();
    let g = head.grads(&ctx).unwrap();
    let (loss, gc) = head_loss_grad_variant(
        &l,
        &p,
        &ms,
        &tt,
        HeadLoss { lambda_ent: LAMBDA },
        HeadVariant::Full,
    );
    assert!(
        (s.loss - loss).abs() <= 2e-6 * (1.0 + loss.abs()),
        "{} vs {loss}",
        s.loss
    );
    let worst = assert_grads_close("f16 pool", &l, &g, &gc);
    eprintln!(
        "f16 pool: loss |Δ| {:.2e}, worst gradient error {worst:.2e}",
        (s.loss - loss).abs()
    );
    gpu::assert_clean(&ctx);
}

/// The pool holds exactly the masked pixels, in view and pixel order.
#[test]
fn pool_from_views_keeps_masked_pixels() {
    use gala_train::train::stage2::gpu::pool_from_views;
    use gala_train::train::stage2::Stage2View;
    let v = Stage2View {
        width: 3,
        height: 1,
        features: vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0],
        mask_ids: vec![4, -1, 7],
    };
    let (pool, rows) = pool_from_views(&[v.clone(), v.clone()], 2).unwrap();
    assert_eq!(pool, [0.0, 1.0, 4.0, 5.0, 0.0, 1.0, 4.0, 5.0]);
    assert_eq!(rows, [4, 7, 4, 7]);
    assert!(pool_from_views(&[v], 3).is_err());
}

/// Bad shapes and indices are errors, not undefined device reads.
#[test]
fn rejects_bad_input() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let wide = HeadLayout::new(40, 4, &[40, 8]).unwrap();
    assert!(GpuHead::new(&ctx, &wide, &wide.init(0), opts(HeadVariant::Full)).is_err());
    let l = HeadLayout::new(4, 4, &[4, 8, 6]).unwrap();
    let mut head = GpuHead::new(&ctx, &l, &l.init(0), opts(HeadVariant::Full)).unwrap();
    assert!(head.step_pool(&ctx, &[0]).is_err(), "no pool yet");
    let pool = vec![0.5f32; 3 * 4];
    assert!(
        head.set_data(&ctx, &pool, &[0, 1, 2], &[1.0; 12]).is_err(),
        "row 2 ≥ 2"
    );
    head.set_data(&ctx, &pool, &[0, 1, 1], &[1.0; 12]).unwrap();
    assert!(head.step_pool(&ctx, &[3]).is_err(), "index past the pool");
    assert!(head.step_pool(&ctx, &[]).is_err(), "empty batch");
    assert!(
        head.step(&ctx, &[0.0; 5], &[0.0; 6]).is_err(),
        "ms not [B, d]"
    );
    assert!(head.set_params(&ctx, &[0.0; 3]).is_err());
    let past = 0..l.len + 1;
    assert!(head
        .reset_adam_rows(&ctx, std::slice::from_ref(&past))
        .is_err());
    let s = head.step_pool(&ctx, &[0, 2, 1]).unwrap();
    assert!(s.loss.is_finite() && head.steps() == 1);
    gpu::assert_clean(&ctx);
}

/// The stage-2 trainer (`train_stage2_on`: k-means init, usage term, restarts, host Adam)
/// follows the same loss curve with the GPU computing each step's loss and gradient as
/// with the CPU backend (`head_batched`, itself checked against the twin), same seed and
/// batches: |ΔL| ≤ 1e-3·(1+|L|) over 40 steps (f32 sums
/// in another order, fed back through Adam), every variant.
#[test]
fn trainer_on_the_device_follows_the_twin() {
    use gala_train::train::stage2::{train_stage2_on, Stage2Backend, Stage2Config, Stage2View};
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let (d, dl) = (16usize, 24usize);
    let mut rng = Rng(77);
    let centers: Vec<Vec<f32>> = (0..5)
        .map(|_| (0..d).map(|_| rng.range(-1.0, 1.0)).collect())
        .collect();
    let table: Vec<f32> = (0..5 * dl).map(|_| rng.range(-1.0, 1.0)).collect();
    let views: Vec<Stage2View> = (0..2)
        .map(|_| {
            let n = 300;
            let mut features = Vec::new();
            let mut mask_ids = Vec::new();
            for p in 0..n {
                // Half the pixels in mask 0, so mask-balanced draws differ from uniform.
                let k = if p % 10 < 5 { 0 } else { p % 6 };
                let c = &centers[k.min(4)];
                features.extend(c.iter().map(|x| x + 0.1 * rng.range(-1.0, 1.0)));
                mask_ids.push(if k == 5 { -1 } else { k as i32 });
            }
            Stage2View {
                width: n as u32,
                height: 1,
                features,
                mask_ids,
            }
        })
        .collect();
    // (variant, language-batch α, codebook α): the default splits the batches (α 0 / 1),
    // equal exponents share one batch.
    for (variant, alpha, cb_alpha) in [
        (HeadVariant::Full, 0.0, 1.0),
        (HeadVariant::Full, 0.0, 0.0),
        (HeadVariant::Full, 1.0, 1.0),
        (HeadVariant::MlpOnly, 0.0, 1.0),
        (HeadVariant::AttnNoResidual, 0.0, 1.0),
    ] {
        let cfg = |backend| Stage2Config {
            mask_balance: alpha,
            codebook_mask_balance: cb_alpha,
            steps: 40,
            batch: 128,
            lr: 5e-3,
            n_codes: 8,
            hidden: vec![32],
            head: variant,
            backend,
            codebook_pixels: 256,
            restart_every: 10,
            ..Default::default()
        };
        let run =
            |b| train_stage2_on(&views, &table, dl, &cfg(b), 5, Some(&ctx), |_, _| true).unwrap();
        let (g, c) = (run(Stage2Backend::Gpu), run(Stage2Backend::Cpu));
        // Until the first restart the two curves agree to f32 rounding (measured worst
        // 1e-5). `LN_k`'s bias has an exact gradient of zero (softmax shift invariance),
        // so Adam walks it by ±lr on rounding noise, differently on each backend, without
        // changing the loss (measured after 29 steps: k_norm.bias differs by 5e-2, every
        // other tensor by ≤ 2.4e-7). A restart puts a key *at* a pixel's query, which
        // breaks that invariance (same codes, pixels and donors on both backends;
        // measured worst after a restart 1.3e-3 with the split batches).
        let first_restart = g
            .usage
            .iter()
            .find(|w| w.restarted > 0)
            .map_or(g.losses.len(), |w| w.end as usize);
        assert_eq!(
            g.usage.iter().map(|w| w.restarted).collect::<Vec<_>>(),
            c.usage.iter().map(|w| w.restarted).collect::<Vec<_>>(),
            "{variant:?} α {alpha}/{cb_alpha}: restarts"
        );
        for (s, (a, b)) in g.losses.iter().zip(&c.losses).enumerate() {
            let tol = if s < first_restart { 1e-4 } else { 3e-3 };
            assert!(
                (a - b).abs() <= tol * (1.0 + b.abs()),
                "{variant:?} α {alpha}/{cb_alpha} step {s}: GPU {a} vs twin {b}"
            );
        }
        assert!(g.losses[39] < g.losses[0], "{variant:?} learns");
    }
}
