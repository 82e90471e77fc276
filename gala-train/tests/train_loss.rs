//! The photometric loss (train::loss): the f64 CPU twin against central finite differences
//! and a direct 2-D SSIM, and the GPU kernels against the f32 twin. Skips without a Vulkan
//! device unless GALA_REQUIRE_VULKAN=1; the validation layer is on.
//!
//! Tolerances: GPU vs f32 twin, terms |Δ| ≤ 1e-5·max(1, |t|); gradient
//! |Δ| ≤ 1e-4·max|g| (the kernels sum the same taps in the same order; FMA contraction and
//! the reduction order are what differ). f64 twin vs finite differences (step 1e-6):
//! |Δ| ≤ 1e-6·max|g| + 1e-12 (observed ≤ 2e-7·max|g|).

use gala_train::gpu;
use gala_train::train::loss::photometric::{PhotometricLoss, WINDOW};
use gala_train::train::loss::reference::{self as r, photometric_loss};

mod common;
use common::Rng;

/// A rendered/target pair: smooth-ish random images and a noisy copy, values in [0, 1].
fn images(rng: &mut Rng, w: usize, h: usize, noise: f64) -> (Vec<f64>, Vec<f64>) {
    let n = w * h * 3;
    let (fx, fy) = (rng.range_f64(0.1, 0.6), rng.range_f64(0.1, 0.6));
    let x: Vec<f64> = (0..n)
        .map(|i| {
            let p = i / 3;
            let (row, col) = ((p / w) as f64, (p % w) as f64);
            let base = 0.5 + 0.3 * (fx * col + (i % 3) as f64).sin() * (fy * row).cos();
            (base + 0.2 * rng.range_f64(-1.0, 1.0)).clamp(0.0, 1.0)
        })
        .collect();
    let y: Vec<f64> = x
        .iter()
        .map(|&v| (v + noise * rng.range_f64(-1.0, 1.0)).clamp(0.0, 1.0))
        .collect();
    (x, y)
}

fn mask(rng: &mut Rng, w: usize, h: usize) -> Vec<f64> {
    (0..w * h)
        .map(|_| if rng.next() < 0.25 { 0.0 } else { 1.0 })
        .collect()
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// 3DGS's `ssim()` literally: a 2-D 11×11 window, zero padding, per channel, in f64.
fn ssim_direct(x: &[f64], y: &[f64], w: usize, h: usize) -> f64 {
    let g = r::window::<f64>();
    let mut sum = 0.0;
    for row in 0..h {
        for col in 0..w {
            for ch in 0..3 {
                let (mut mx, mut my, mut xx, mut yy, mut xy) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for a in 0..11 {
                    for b in 0..11 {
                        let (rr, cc) = (row as isize + a - 5, col as isize + b - 5);
                        if rr < 0 || cc < 0 || rr >= h as isize || cc >= w as isize {
                            continue;
                        }
                        let j = (rr as usize * w + cc as usize) * 3 + ch;
                        let wt = g[a as usize] * g[b as usize];
                        mx += wt * x[j];
                        my += wt * y[j];
                        xx += wt * x[j] * x[j];
                        yy += wt * y[j] * y[j];
                        xy += wt * x[j] * y[j];
                    }
                }
                let (sx, sy, sxy) = (xx - mx * mx, yy - my * my, xy - mx * my);
                sum += ((2.0 * mx * my + r::C1) * (2.0 * sxy + r::C2))
                    / ((mx * mx + my * my + r::C1) * (sx + sy + r::C2));
            }
        }
    }
    sum / (w * h * 3) as f64
}

#[test]
fn window_matches_kernel_constants() {
    assert_eq!(r::window::<f32>(), WINDOW);
    let s: f64 = r::window::<f64>().iter().sum();
    assert!((s - 1.0).abs() < 1e-15);
}

#[test]
fn twin_forward_matches_direct_ssim_and_l1() {
    let mut rng = Rng(11);
    for &(w, h) in &[(1usize, 1usize), (13, 9), (24, 17), (4, 30)] {
        let (x, y) = images(&mut rng, w, h, 0.2);
        let (t, _) = photometric_loss(&x, &y, None, w, h, 0.2).unwrap();
        let ssim = ssim_direct(&x, &y, w, h);
        let l1 = x.iter().zip(&y).map(|(a, b)| (a - b).abs()).sum::<f64>() / x.len() as f64;
        assert!(
            (t.ssim - ssim).abs() < 1e-12,
            "{w}x{h}: {} vs {ssim}",
            t.ssim
        );
        assert!((t.l1 - l1).abs() < 1e-14);
        assert!((t.total - (0.8 * l1 + 0.2 * (1.0 - ssim))).abs() < 1e-12);
        // With a mask: the same as the direct loss on the masked images.
        let m = mask(&mut rng, w, h);
        let xm: Vec<f64> = (0..x.len()).map(|i| x[i] * m[i / 3]).collect();
        let ym: Vec<f64> = (0..y.len()).map(|i| y[i] * m[i / 3]).collect();
        let (tm, _) = photometric_loss(&x, &y, Some(&m), w, h, 0.2).unwrap();
        assert!((tm.ssim - ssim_direct(&xm, &ym, w, h)).abs() < 1e-12);
    }
}

#[test]
fn twin_gradient_matches_finite_differences() {
    let mut rng = Rng(5);
    for &(w, h, masked, lambda) in &[
        (13usize, 9usize, false, 0.2),
        (13, 9, true, 0.2),
        (24, 17, false, 0.2),
        (24, 17, true, 0.7),
        (3, 2, false, 1.0),
    ] {
        let (x, y) = images(&mut rng, w, h, 0.3);
        let m = masked.then(|| mask(&mut rng, w, h));
        let (_, g) = photometric_loss(&x, &y, m.as_deref(), w, h, lambda).unwrap();
        let scale = g.iter().fold(0f64, |a, v| a.max(v.abs()));
        let step = 1e-6;
        let mut xp = x.clone();
        let mut worst = 0f64;
        for i in 0..x.len() {
            xp[i] = x[i] + step;
            let lp = photometric_loss(&xp, &y, m.as_deref(), w, h, lambda)
                .unwrap()
                .0
                .total;
            xp[i] = x[i] - step;
            let lm = photometric_loss(&xp, &y, m.as_deref(), w, h, lambda)
                .unwrap()
                .0
                .total;
            xp[i] = x[i];
            let fd = (lp - lm) / (2.0 * step);
            let err = (fd - g[i]).abs();
            worst = worst.max(err / scale);
            assert!(
                err <= 1e-6 * scale + 1e-12,
                "{w}x{h} mask={masked} λ={lambda} element {i}: analytic {} fd {fd}",
                g[i]
            );
            if let Some(m) = &m {
                if m[i / 3] == 0.0 {
                    assert_eq!(g[i], 0.0);
                }
            }
        }
        eprintln!("{w}x{h} mask={masked} λ={lambda}: worst |fd − g|/max|g| = {worst:.2e}");
    }
}

#[test]
fn twin_rejects_bad_shapes() {
    let v = vec![0.5f32; 12];
    assert!(photometric_loss(&v, &v, None, 0, 4, 0.2f32).is_err());
    assert!(photometric_loss(&v, &v, None, 3, 2, 0.2f32).is_err());
    assert!(photometric_loss(&v, &v[..11], None, 2, 2, 0.2f32).is_err());
    assert!(photometric_loss(&v, &v, Some(&v[..3]), 2, 2, 0.2f32).is_err());
    assert!(photometric_loss(&v, &v, None, 2, 2, f32::NAN).is_err());
    assert!(photometric_loss(&v, &v, None, 2, 2, 0.2f32).is_ok());
}

fn assert_terms_close(what: &str, gpu: r::LossTerms<f32>, cpu: r::LossTerms<f32>) {
    for (name, a, b) in [
        ("l1", gpu.l1, cpu.l1),
        ("ssim", gpu.ssim, cpu.ssim),
        ("total", gpu.total, cpu.total),
    ] {
        assert!(
            (a - b).abs() <= 1e-5 * b.abs().max(1.0),
            "{what}: {name} gpu {a} cpu {b}"
        );
    }
}

fn assert_grad_close(what: &str, gpu: &[f32], cpu: &[f32]) -> f32 {
    assert_eq!(gpu.len(), cpu.len());
    let scale = cpu.iter().fold(0f32, |a, v| a.max(v.abs()));
    let mut worst = 0f32;
    for i in 0..gpu.len() {
        let d = (gpu[i] - cpu[i]).abs();
        worst = worst.max(d / scale);
        assert!(
            d <= 1e-4 * scale && !gpu[i].is_nan(),
            "{what}: element {i} gpu {} cpu {} (max|g| {scale})",
            gpu[i],
            cpu[i]
        );
    }
    worst
}

#[test]
fn gpu_matches_f32_twin() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut loss = PhotometricLoss::new(&ctx).unwrap();
    let mut rng = Rng(23);
    for &(w, h, masked, noise, lambda) in &[
        (1usize, 1usize, false, 0.2, 0.2f32),
        (7, 5, false, 0.2, 0.2),
        (7, 5, true, 0.2, 0.2),
        (13, 9, true, 0.5, 0.5),
        (160, 120, false, 0.1, 0.2),
        (333, 197, true, 0.1, 0.2),
        (64, 48, false, 0.05, 0.2), // smaller than an earlier frame: scratch reused
        (333, 197, false, 0.3, 0.2),
    ] {
        let what = format!("{w}x{h} mask={masked} λ={lambda}");
        let (x, y) = images(&mut rng, w, h, noise);
        let (x, y) = (to_f32(&x), to_f32(&y));
        let m = masked.then(|| to_f32(&mask(&mut rng, w, h)));
        let (tc, gc) = photometric_loss(&x, &y, m.as_deref(), w, h, lambda).unwrap();
        let (tg, gg) = loss
            .compute(&ctx, &x, &y, m.as_deref(), w as u32, h as u32, lambda)
            .unwrap();
        assert_terms_close(&what, tg, tc);
        let worst = assert_grad_close(&what, &gg, &gc);
        eprintln!("{what}: terms gpu {tg:?} cpu {tc:?}; worst |Δg|/max|g| {worst:.2e}");
        if let Some(m) = &m {
            for i in 0..gg.len() {
                if m[i / 3] == 0.0 {
                    assert_eq!(gg[i], 0.0, "{what}: masked element {i}");
                }
            }
        }
    }
    gpu::assert_clean(&ctx);
}

#[test]
fn identical_images_give_ssim_one() {
    let mut rng = Rng(3);
    let (w, h) = (45usize, 31usize);
    let (x, _) = images(&mut rng, w, h, 0.0);
    let x = to_f32(&x);
    let n = x.len() as f32;
    let (tc, gc) = photometric_loss(&x, &x, None, w, h, 0.2f32).unwrap();
    // A generic gradient is of order λ/n or (1 − λ)/n; at x = y it is a rounding residue.
    let tiny = 1e-3 * 0.2 / n;
    assert_eq!(tc.l1, 0.0);
    assert!((tc.ssim - 1.0).abs() < 1e-6, "{tc:?}");
    assert!(
        gc.iter().all(|g| g.abs() <= tiny),
        "cpu max {:?}",
        gc.iter().fold(0f32, |a, v| a.max(v.abs()))
    );
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut loss = PhotometricLoss::new(&ctx).unwrap();
    let (tg, gg) = loss
        .compute(&ctx, &x, &x, None, w as u32, h as u32, 0.2)
        .unwrap();
    assert_eq!(tg.l1, 0.0);
    assert!((tg.ssim - 1.0).abs() < 1e-6, "{tg:?}");
    assert!((tg.total).abs() < 1e-6, "{tg:?}");
    let gmax = gg.iter().fold(0f32, |a, v| a.max(v.abs()));
    assert!(gmax <= tiny, "gpu max |g| {gmax} > {tiny}");
    gpu::assert_clean(&ctx);
}

#[test]
fn gpu_is_deterministic_and_rejects_bad_buffers() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut rng = Rng(9);
    let (w, h) = (97usize, 61usize);
    let (x, y) = images(&mut rng, w, h, 0.2);
    let (x, y) = (to_f32(&x), to_f32(&y));
    let mut loss = PhotometricLoss::new(&ctx).unwrap();
    let a = loss
        .compute(&ctx, &x, &y, None, w as u32, h as u32, 0.2)
        .unwrap();
    let b = loss
        .compute(&ctx, &x, &y, None, w as u32, h as u32, 0.2)
        .unwrap();
    assert_eq!(a.0, b.0);
    assert_eq!(a.1, b.1);

    let n = w * h * 3;
    let rb = ctx.upload(&x).unwrap();
    let tb = ctx.upload(&y).unwrap();
    let short = ctx.buffer::<f32>(n - 1).unwrap();
    let grad = ctx.buffer::<f32>(n).unwrap();
    let terms = ctx.buffer::<f32>(3).unwrap();
    let terms2 = ctx.buffer::<f32>(2).unwrap();
    let fresh = PhotometricLoss::new(&ctx).unwrap();
    let (wu, hu) = (w as u32, h as u32);
    let mut rec = ctx.record().unwrap();
    // Not prepared for this size.
    assert!(fresh
        .record(&mut rec, &rb, &tb, None, wu, hu, 0.2, &grad, &terms)
        .is_err());
    // Short image, gradient, terms, mask; zero size; NaN λ.
    assert!(loss
        .record(&mut rec, &short, &tb, None, wu, hu, 0.2, &grad, &terms)
        .is_err());
    assert!(loss
        .record(&mut rec, &rb, &tb, None, wu, hu, 0.2, &short, &terms)
        .is_err());
    assert!(loss
        .record(&mut rec, &rb, &tb, None, wu, hu, 0.2, &grad, &terms2)
        .is_err());
    assert!(loss
        .record(&mut rec, &rb, &tb, Some(&terms), wu, hu, 0.2, &grad, &terms)
        .is_err());
    assert!(loss
        .record(&mut rec, &rb, &tb, None, 0, hu, 0.2, &grad, &terms)
        .is_err());
    assert!(loss
        .record(&mut rec, &rb, &tb, None, wu, hu, f32::NAN, &grad, &terms)
        .is_err());
    drop(rec);
    gpu::assert_clean(&ctx);
}
