//! CPU reference rasterizer: the backward pass against central finite differences in f64
//! for every parameter group, conventions against closed forms, culling invariance, and
//! degenerate scenes.

use gala_train::raster::reference::{
    self as r, bin, project_one, rasterize, rasterize_backward, CameraModel, GaussianParams,
    OutputGrads, RasterInputs, Splat,
};
use gala_train::Camera;
use glam::{Mat4, Quat, Vec3};

mod common;
use common::{look_at_camera, Rng};

/// A camera looking at the origin from `eye`, OpenCV axes, `w × h` (not tile multiples).
fn camera(w: u32, h: u32, eye: Vec3) -> Camera {
    look_at_camera(w, h, eye, 0.9, [1.3, -0.7])
}

fn scene(rng: &mut Rng, n: usize, deg: u32, d: usize, max_logit: f64) -> GaussianParams<f64> {
    let k = ((deg + 1) * (deg + 1)) as usize;
    let mut p = GaussianParams {
        sh_degree: deg,
        feature_dim: d,
        ..Default::default()
    };
    for _ in 0..n {
        p.means.push([
            rng.range_f64(-0.6, 0.6),
            rng.range_f64(-0.45, 0.45),
            rng.range_f64(-0.5, 0.5),
        ]);
        p.rotations.push([
            rng.range_f64(-1.0, 1.0),
            rng.range_f64(-1.0, 1.0),
            rng.range_f64(-1.0, 1.0),
            rng.range_f64(-1.0, 1.0),
        ]);
        p.log_scales.push([
            rng.range_f64(-3.2, -1.6),
            rng.range_f64(-3.2, -1.6),
            rng.range_f64(-3.2, -1.6),
        ]);
        p.opacity_logits.push(rng.range_f64(-1.0, max_logit));
        for kk in 0..k {
            for _ in 0..3 {
                let amp = if kk == 0 { 1.2 } else { 0.3 };
                p.sh.push(rng.range_f64(-amp, amp));
            }
        }
        for _ in 0..d {
            p.features.push(rng.range_f64(-1.0, 1.0));
        }
    }
    p
}

/// Loss weights per output; the loss is linear in the images, so these are ∂L/∂outputs.
struct Weights {
    color: Vec<f64>,
    feat: Vec<f64>,
    depth: Vec<f64>,
    alpha: Vec<f64>,
}

fn weights(rng: &mut Rng, w: u32, h: u32, d: usize, on: [bool; 4]) -> Weights {
    let np = (w * h) as usize;
    let mut v = |len: usize, on: bool| -> Vec<f64> {
        (0..len)
            .map(|_| if on { rng.range_f64(-1.0, 1.0) } else { 0.0 })
            .collect()
    };
    Weights {
        color: v(np * 3, on[0]),
        feat: v(np * d, on[1]),
        depth: v(np, on[2]),
        alpha: v(np, on[3]),
    }
}

fn loss(p: &GaussianParams<f64>, cam: &CameraModel<f64>, bg: [f64; 3], w: &Weights) -> f64 {
    let o = r::render(p, cam, bg).output;
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    dot(&o.color, &w.color)
        + dot(&o.features, &w.feat)
        + dot(&o.depth, &w.depth)
        + dot(&o.alpha, &w.alpha)
}

/// Visits every scalar of one parameter group.
fn param_mut<'a>(p: &'a mut GaussianParams<f64>, group: &str, i: usize) -> &'a mut f64 {
    match group {
        "means" => &mut p.means[i / 3][i % 3],
        "rotations" => &mut p.rotations[i / 4][i % 4],
        "log_scales" => &mut p.log_scales[i / 3][i % 3],
        "opacity_logits" => &mut p.opacity_logits[i],
        "sh" => &mut p.sh[i],
        "features" => &mut p.features[i],
        _ => unreachable!(),
    }
}

fn group_len(p: &GaussianParams<f64>, group: &str) -> usize {
    match group {
        "means" | "log_scales" => p.len() * 3,
        "rotations" => p.len() * 4,
        "opacity_logits" => p.len(),
        "sh" => p.sh.len(),
        "features" => p.features.len(),
        _ => unreachable!(),
    }
}

fn analytic(g: &r::ParamGrads<f64>, group: &str, i: usize) -> f64 {
    match group {
        "means" => g.means[i / 3][i % 3],
        "rotations" => g.rotations[i / 4][i % 4],
        "log_scales" => g.log_scales[i / 3][i % 3],
        "opacity_logits" => g.opacity_logits[i],
        "sh" => g.sh[i],
        "features" => g.features[i],
        _ => unreachable!(),
    }
}

const GROUPS: [&str; 6] = [
    "means",
    "rotations",
    "log_scales",
    "opacity_logits",
    "sh",
    "features",
];

/// Central differences with step h and h/2; a coordinate whose two estimates disagree sits
/// on a discontinuity of the renderer (a skip threshold or the T cut-off) and is skipped.
/// Asserts |analytic − fd| ≤ ABS·scale + REL·|fd|, with scale the group's largest gradient.
fn check_fd(
    p: &GaussianParams<f64>,
    cam: &CameraModel<f64>,
    bg: [f64; 3],
    w: &Weights,
    detach: bool,
) -> usize {
    const H: f64 = 1e-6;
    const ABS: f64 = 3e-7;
    const REL: f64 = 3e-6;
    let fwd = r::render(p, cam, bg);
    let og = OutputGrads {
        color: &w.color,
        features: &w.feat,
        depth: &w.depth,
        alpha: &w.alpha,
    };
    let g = r::render_backward(p, cam, bg, &fwd, &og, detach);
    let mut skipped = 0;
    let mut checked = 0;
    let mut worst = 0f64;
    for group in GROUPS {
        let n = group_len(p, group);
        let mut fds = Vec::with_capacity(n);
        for i in 0..n {
            let mut q = p.clone();
            let fd = |q: &mut GaussianParams<f64>, h: f64| {
                let x0 = *param_mut(q, group, i);
                *param_mut(q, group, i) = x0 + h;
                let lp = loss(q, cam, bg, w);
                *param_mut(q, group, i) = x0 - h;
                let lm = loss(q, cam, bg, w);
                *param_mut(q, group, i) = x0;
                (lp - lm) / (2.0 * h)
            };
            let f1 = fd(&mut q, H);
            let f2 = fd(&mut q, 0.5 * H);
            fds.push((f1, f2));
        }
        let scale = (0..n)
            .map(|i| analytic(&g, group, i).abs())
            .fold(1e-12, f64::max);
        for (i, &(f1, f2)) in fds.iter().enumerate() {
            if (f1 - f2).abs() > 1e-4 * scale.max(f1.abs()) {
                skipped += 1;
                continue;
            }
            let a = analytic(&g, group, i);
            let err = (a - f2).abs();
            assert!(
                err <= ABS * scale + REL * f2.abs(),
                "{group}[{i}] detach={detach}: analytic {a:e} vs finite difference {f2:e} (scale {scale:e})"
            );
            worst = worst.max(err / (ABS * scale + REL * f2.abs()));
            checked += 1;
        }
    }
    eprintln!("{checked} coordinates checked, {skipped} skipped as discontinuous, worst error {worst:.3} of the tolerance");
    assert!(
        skipped * 50 <= checked,
        "too many discontinuous coordinates: {skipped} of {}",
        checked + skipped
    );
    checked
}

#[test]
fn backward_matches_finite_differences_all_groups_all_sh_degrees() {
    let mut rng = Rng(0x1234_5678_9abc_def1);
    for deg in 0..=3 {
        let cam = CameraModel::<f64>::new(&camera(37, 29, Vec3::new(0.3, -0.4, 2.2)));
        let p = scene(&mut rng, 9, deg, 5, 2.0);
        let w = weights(&mut rng, 37, 29, 5, [true; 4]);
        let checked = check_fd(&p, &cam, [0.2, 0.5, 0.9], &w, false);
        eprintln!("degree {deg}: {checked} coordinates checked");
        assert!(checked > 150);
    }
}

#[test]
fn backward_matches_finite_differences_opaque_scene() {
    // Opacities up to ~0.999 exercise the 0.99 clamp and the T < 1e-4 early stop.
    let mut rng = Rng(77);
    let cam = CameraModel::<f64>::new(&camera(33, 40, Vec3::new(-0.5, 0.2, 2.0)));
    let mut p = scene(&mut rng, 24, 1, 3, 7.0);
    for s in p.log_scales.iter_mut() {
        for v in s.iter_mut() {
            *v += 0.8;
        }
    }
    let w = weights(&mut rng, 33, 40, 3, [true; 4]);
    let fwd = r::render(&p, &cam, [0.0; 3]);
    let stopped = fwd.output.final_t.iter().filter(|&&t| t < 2e-3).count();
    assert!(
        stopped > 0,
        "scene must reach the transmittance cut-off somewhere"
    );
    check_fd(&p, &cam, [0.0; 3], &w, false);
}

#[test]
fn detached_features_move_features_only() {
    let mut rng = Rng(99);
    let cam = CameraModel::<f64>::new(&camera(40, 30, Vec3::new(0.1, 0.1, 2.5)));
    let p = scene(&mut rng, 10, 2, 4, 2.0);
    let bg = [0.1, 0.2, 0.3];
    let full = weights(&mut rng, 40, 30, 4, [true; 4]);
    let no_feat = Weights {
        color: full.color.clone(),
        feat: vec![0.0; full.feat.len()],
        depth: full.depth.clone(),
        alpha: full.alpha.clone(),
    };
    let fwd = r::render(&p, &cam, bg);
    fn og(w: &Weights) -> OutputGrads<'_, f64> {
        OutputGrads {
            color: &w.color,
            features: &w.feat,
            depth: &w.depth,
            alpha: &w.alpha,
        }
    }
    let det = r::render_backward(&p, &cam, bg, &fwd, &og(&full), true);
    let attached = r::render_backward(&p, &cam, bg, &fwd, &og(&full), false);
    let geo = r::render_backward(&p, &cam, bg, &fwd, &og(&no_feat), false);
    // Geometry sees only the non-feature losses; features see the full feature loss.
    assert_eq!(det.means, geo.means);
    assert_eq!(det.rotations, geo.rotations);
    assert_eq!(det.log_scales, geo.log_scales);
    assert_eq!(det.opacity_logits, geo.opacity_logits);
    assert_eq!(det.sh, geo.sh);
    assert_eq!(det.features, attached.features);
    assert_ne!(det.means, attached.means);
}

#[test]
fn splat_level_backward_matches_finite_differences() {
    // The compositor alone, on splats: checks ∂L/∂mean2d (the densification gradient),
    // conic, opacity, depth, colour and feature gradients, with C = 4 colour channels.
    let mut rng = Rng(5);
    let (w, h, c, d) = (45u32, 35u32, 4usize, 6usize);
    let n = 14;
    let mut splats = Vec::new();
    for _ in 0..n {
        let sx: f64 = rng.range_f64(2.0, 7.0);
        let sy: f64 = rng.range_f64(2.0, 7.0);
        let rho = rng.range_f64(-0.6, 0.6);
        let cov = [sx * sx, rho * sx * sy, sy * sy];
        let det = cov[0] * cov[2] - cov[1] * cov[1];
        let o = rng.range_f64(0.1, 0.95);
        let ext = (2.0 * (o * 255.0f64).ln()).sqrt();
        splats.push(Splat {
            mean2d: [rng.range_f64(0.0, w as f64), rng.range_f64(0.0, h as f64)],
            conic: [cov[2] / det, -cov[1] / det, cov[0] / det],
            depth: rng.range_f64(1.0, 3.0),
            opacity: o,
            radius: [(ext * sx).ceil() as i32, (ext * sy).ceil() as i32],
        });
    }
    let colors: Vec<f64> = (0..n * c).map(|_| rng.range_f64(0.0, 1.0)).collect();
    let feats: Vec<f64> = (0..n * d).map(|_| rng.range_f64(-1.0, 1.0)).collect();
    let bg = [0.3, 0.1, 0.7, 0.5];
    let np = (w * h) as usize;
    let wc: Vec<f64> = (0..np * c).map(|_| rng.range_f64(-1.0, 1.0)).collect();
    let wf: Vec<f64> = (0..np * d).map(|_| rng.range_f64(-1.0, 1.0)).collect();
    let wd: Vec<f64> = (0..np).map(|_| rng.range_f64(-1.0, 1.0)).collect();
    let wa: Vec<f64> = (0..np).map(|_| rng.range_f64(-1.0, 1.0)).collect();
    let run = |splats: &[Splat<f64>], colors: &[f64], feats: &[f64]| -> f64 {
        let inp = RasterInputs {
            splats,
            colors,
            channels: c,
            features: feats,
            feature_dim: d,
            background: &bg,
            width: w,
            height: h,
        };
        let b = bin(splats, w, h);
        let o = rasterize(&inp, &b);
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        dot(&o.color, &wc) + dot(&o.features, &wf) + dot(&o.depth, &wd) + dot(&o.alpha, &wa)
    };
    let inp = RasterInputs {
        splats: &splats,
        colors: &colors,
        channels: c,
        features: &feats,
        feature_dim: d,
        background: &bg,
        width: w,
        height: h,
    };
    let b = bin(&splats, w, h);
    let o = rasterize(&inp, &b);
    let og = OutputGrads {
        color: &wc,
        features: &wf,
        depth: &wd,
        alpha: &wa,
    };
    let g = rasterize_backward(&inp, &b, &o, &og, false);
    let hh = 1e-6;
    let close = |a: f64, fd: f64, what: &str| {
        assert!(
            (a - fd).abs() <= 1e-6 + 1e-5 * fd.abs(),
            "{what}: analytic {a:e} vs fd {fd:e}"
        );
    };
    for i in 0..n {
        for comp in 0..7 {
            let get = |s: &mut Splat<f64>| -> *mut f64 {
                match comp {
                    0 => &mut s.mean2d[0],
                    1 => &mut s.mean2d[1],
                    2 => &mut s.conic[0],
                    3 => &mut s.conic[1],
                    4 => &mut s.conic[2],
                    5 => &mut s.depth,
                    _ => &mut s.opacity,
                }
            };
            let mut sp = splats.clone();
            let x0 = unsafe { *get(&mut sp[i]) };
            unsafe { *get(&mut sp[i]) = x0 + hh };
            let lp = run(&sp, &colors, &feats);
            unsafe { *get(&mut sp[i]) = x0 - hh };
            let lm = run(&sp, &colors, &feats);
            let fd = (lp - lm) / (2.0 * hh);
            let gs = &g.splats[i];
            let a = [
                gs.mean2d[0],
                gs.mean2d[1],
                gs.conic[0],
                gs.conic[1],
                gs.conic[2],
                gs.depth,
                gs.opacity,
            ][comp];
            close(a, fd, &format!("splat {i} component {comp}"));
        }
        for ch in 0..c {
            let mut cc = colors.clone();
            cc[i * c + ch] += hh;
            let lp = run(&splats, &cc, &feats);
            cc[i * c + ch] -= 2.0 * hh;
            let lm = run(&splats, &cc, &feats);
            close(g.colors[i * c + ch], (lp - lm) / (2.0 * hh), "colour");
        }
        for ch in 0..d {
            let mut ff = feats.clone();
            ff[i * d + ch] += hh;
            let lp = run(&splats, &colors, &ff);
            ff[i * d + ch] -= 2.0 * hh;
            let lm = run(&splats, &colors, &ff);
            close(g.features[i * d + ch], (lp - lm) / (2.0 * hh), "feature");
        }
        // |∂L/∂mean2d| summed per pixel bounds the total from above.
        assert!(g.mean2d_abs[i][0] >= g.splats[i].mean2d[0].abs() - 1e-12);
        assert!(g.mean2d_abs[i][1] >= g.splats[i].mean2d[1].abs() - 1e-12);
    }
    // With a loss on a single pixel, the abs-sum is exactly |∂L/∂mean2d|.
    let px = (17 * w + 22) as usize;
    let one_c: Vec<f64> = (0..np * c)
        .map(|i| if i / c == px { wc[i] } else { 0.0 })
        .collect();
    let og1 = OutputGrads {
        color: &one_c,
        features: &[],
        depth: &[],
        alpha: &[],
    };
    let g1 = rasterize_backward(&inp, &b, &o, &og1, false);
    let mut touched = 0;
    for i in 0..n {
        for a in 0..2 {
            assert_eq!(g1.mean2d_abs[i][a], g1.splats[i].mean2d[a].abs());
        }
        touched += (g1.mean2d_abs[i][0] > 0.0) as usize;
    }
    assert!(touched > 0, "the chosen pixel must see some splat");
}

#[test]
fn single_gaussian_matches_closed_form() {
    // An isotropic Gaussian on the optical axis: the screen covariance is (f·s/z)² + 0.3 and
    // the pixel at (i+0.5, j+0.5) sees alpha = o·exp(−½·d²/σ²) over the background.
    let (w, h) = (48u32, 40u32);
    let cam = Camera {
        name: "c".into(),
        width: w,
        height: h,
        fx: 50.0,
        fy: 50.0,
        cx: 24.0,
        cy: 20.0,
        world_to_camera: Mat4::IDENTITY,
    };
    let (s, z, o) = (0.1f64, 2.0f64, 0.7f64);
    let p = GaussianParams::<f64> {
        means: vec![[0.0, 0.0, z]],
        rotations: vec![[1.0, 0.0, 0.0, 0.0]],
        log_scales: vec![[s.ln(); 3]],
        opacity_logits: vec![(o / (1.0 - o)).ln()],
        sh_degree: 0,
        sh: vec![
            (0.9 - 0.5) / r::sh::C0,
            (0.2 - 0.5) / r::sh::C0,
            (0.4 - 0.5) / r::sh::C0,
        ],
        features: vec![],
        feature_dim: 0,
    };
    let cm = CameraModel::<f64>::new(&cam);
    let out = r::render(&p, &cm, [0.0, 0.0, 1.0]).output;
    let var = (50.0 * s / z).powi(2) + gala_train::raster::COV2D_BLUR as f64;
    let (mx, my) = (24.0, 20.0);
    for j in 0..h {
        for i in 0..w {
            let (dx, dy) = (i as f64 + 0.5 - mx, j as f64 + 0.5 - my);
            let mut a = (o * (-0.5 * (dx * dx + dy * dy) / var).exp()).min(0.99f32 as f64);
            if a < (1.0f32 / 255.0) as f64 {
                a = 0.0;
            }
            let px = (j * w + i) as usize;
            let want = [0.9 * a, 0.2 * a, 0.4 * a + (1.0 - a)];
            for (got, want) in out.color[px * 3..px * 3 + 3].iter().zip(want) {
                assert!((got - want).abs() < 1e-12, "pixel {i},{j}: {got} vs {want}");
            }
            assert!((out.alpha[px] - a).abs() < 1e-12);
            if a > 0.0 {
                assert!((out.depth[px] - z).abs() < 1e-12);
            }
        }
    }
}

#[test]
fn rotation_convention_wxyz() {
    // A Gaussian long along world x, rotated 90° about z by the wxyz quaternion, is long
    // along screen y for a camera with identity pose.
    let cam = Camera {
        name: "c".into(),
        width: 64,
        height: 64,
        fx: 60.0,
        fy: 60.0,
        cx: 32.0,
        cy: 32.0,
        world_to_camera: Mat4::IDENTITY,
    };
    let cm = CameraModel::<f64>::new(&cam);
    let q = Quat::from_rotation_z(std::f32::consts::FRAC_PI_2);
    let quat = [q.w as f64, q.x as f64, q.y as f64, q.z as f64];
    let s = project_one(&cm, [0.0, 0.0, 3.0], quat, [0.5, 0.05, 0.05], 0.9);
    assert!(s.radius[1] > 3 * s.radius[0], "{:?}", s.radius);
    let s = project_one(
        &cm,
        [0.0, 0.0, 3.0],
        [1.0, 0.0, 0.0, 0.0],
        [0.5, 0.05, 0.05],
        0.9,
    );
    assert!(s.radius[0] > 3 * s.radius[1], "{:?}", s.radius);
}

#[test]
fn culling_never_changes_the_image() {
    // The same splats listed in every tile (no culling by extent) give the identical image:
    // outside its extent a splat's alpha is below 1/255, so it was skipped anyway.
    let mut rng = Rng(31337);
    let cam = CameraModel::<f64>::new(&camera(70, 50, Vec3::new(0.2, 0.3, 2.0)));
    let p = scene(&mut rng, 40, 0, 2, 3.0);
    let fwd = r::render(&p, &cam, [0.1, 0.1, 0.1]);
    let inp = RasterInputs {
        splats: &fwd.splats,
        colors: &fwd.colors,
        channels: 3,
        features: &p.features,
        feature_dim: 2,
        background: &[0.1, 0.1, 0.1],
        width: 70,
        height: 50,
    };
    let wide: Vec<Splat<f64>> = fwd
        .splats
        .iter()
        .map(|s| {
            if s.visible() {
                Splat {
                    radius: [10_000, 10_000],
                    ..*s
                }
            } else {
                *s
            }
        })
        .collect();
    let b = bin(&wide, 70, 50);
    assert!(b.gaussian_ids.len() > fwd.bins.gaussian_ids.len());
    let o = rasterize(
        &RasterInputs {
            splats: &wide,
            ..inp
        },
        &b,
    );
    assert_eq!(o.color, fwd.output.color);
    assert_eq!(o.features, fwd.output.features);
    assert_eq!(o.alpha, fwd.output.alpha);
}

#[test]
fn bins_are_sorted_by_tile_then_depth() {
    let mut rng = Rng(4242);
    let cam = CameraModel::<f32>::new(&camera(100, 70, Vec3::new(0.0, 0.5, 2.0)));
    let p = GaussianParams::<f32>::from_gaussians(&{
        let q = scene(&mut rng, 300, 0, 0, 2.0);
        gala_train::Gaussians {
            means: q.means.iter().map(|v| v.map(|x| x as f32)).collect(),
            rotations: q.rotations.iter().map(|v| v.map(|x| x as f32)).collect(),
            log_scales: q.log_scales.iter().map(|v| v.map(|x| x as f32)).collect(),
            opacity_logits: q.opacity_logits.iter().map(|&x| x as f32).collect(),
            sh_degree: 0,
            sh: q.sh.iter().map(|&x| x as f32).collect(),
            features: vec![],
            feature_dim: 0,
        }
    });
    let f = r::render(&p, &cam, [0.0; 3]);
    let b = &f.bins;
    let mut total = 0;
    for (t, &[s, e]) in b.tile_ranges.iter().enumerate() {
        total += e - s;
        let ids = &b.gaussian_ids[s as usize..e as usize];
        for win in ids.windows(2) {
            assert!(f.splats[win[0] as usize].depth <= f.splats[win[1] as usize].depth);
        }
        for &g in ids {
            let rect = f.splats[g as usize].tile_rect(b.tiles_x, b.tiles_y);
            let (tx, ty) = (t as u32 % b.tiles_x, t as u32 / b.tiles_x);
            assert!(tx >= rect[0] && tx < rect[1] && ty >= rect[2] && ty < rect[3]);
        }
    }
    assert_eq!(total as usize, b.gaussian_ids.len());
}

#[test]
fn degenerate_scenes_never_produce_nan() {
    // NaN/Inf anywhere, zero quaternions, zero and huge scales, behind the camera, at the
    // camera centre: outputs and gradients stay finite and the broken Gaussians are culled.
    let mut rng = Rng(2024);
    let cam32 = camera(40, 30, Vec3::new(0.0, 0.0, 2.0));
    let cam = CameraModel::<f32>::new(&cam32);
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
    for round in 0..200 {
        let q = scene(&mut rng, 12, (round % 4) as u32, 3, 4.0);
        let mut g = gala_train::Gaussians {
            means: q.means.iter().map(|v| v.map(|x| x as f32)).collect(),
            rotations: q.rotations.iter().map(|v| v.map(|x| x as f32)).collect(),
            log_scales: q.log_scales.iter().map(|v| v.map(|x| x as f32)).collect(),
            opacity_logits: q.opacity_logits.iter().map(|&x| x as f32).collect(),
            sh_degree: q.sh_degree,
            sh: q.sh.iter().map(|&x| x as f32).collect(),
            features: q.features.iter().map(|&x| x as f32).collect(),
            feature_dim: 3,
        };
        let mut broken = vec![false; 12];
        for _ in 0..6 {
            let i = (rng.next_f64() * 12.0) as usize;
            let v = bad[(rng.next_f64() * bad.len() as f64) as usize];
            match (rng.next_f64() * 8.0) as usize {
                0 => g.means[i][(rng.next_f64() * 3.0) as usize] = v,
                1 => g.rotations[i] = [0.0; 4],
                2 => g.rotations[i][(rng.next_f64() * 4.0) as usize] = v,
                3 => g.log_scales[i] = [v; 3],
                4 => g.opacity_logits[i] = v,
                5 => g.means[i] = cam32.center().to_array(), // at the camera centre
                6 => g.means[i] = (cam32.center() * 2.0).to_array(), // behind the camera
                _ => {
                    let k = g.sh_coeffs();
                    g.sh[i * k * 3 + (rng.next_f64() * (k * 3) as f64) as usize] = v;
                }
            }
            broken[i] = true;
        }
        let p = GaussianParams::<f32>::from_gaussians(&g);
        let fwd = r::render(&p, &cam, [0.5; 3]);
        let o = &fwd.output;
        assert!(o
            .color
            .iter()
            .chain(&o.features)
            .chain(&o.depth)
            .chain(&o.alpha)
            .all(|v| v.is_finite()));
        for (i, s) in fwd.splats.iter().enumerate() {
            let finite = g.means[i]
                .iter()
                .chain(&g.rotations[i])
                .chain(&g.log_scales[i])
                .all(|v| v.is_finite())
                && g.opacity_logits[i].is_finite()
                && g.sh[i * g.sh_coeffs() * 3..(i + 1) * g.sh_coeffs() * 3]
                    .iter()
                    .all(|v| v.is_finite());
            if !finite || g.rotations[i] == [0.0; 4] {
                assert!(
                    !s.visible(),
                    "round {round}: broken Gaussian {i} not culled"
                );
            }
            if s.visible() {
                assert!(s.conic.iter().chain(&s.mean2d).all(|v| v.is_finite()) && s.depth >= 0.01);
            }
        }
        let np = (40 * 30) as usize;
        let ones = vec![1.0f32; np * 3];
        let og = OutputGrads {
            color: &ones,
            features: &ones[..np * 3],
            depth: &ones[..np],
            alpha: &ones[..np],
        };
        let gr = r::render_backward(&p, &cam, [0.5; 3], &fwd, &og, round % 2 == 0);
        let all = gr
            .means
            .iter()
            .flatten()
            .chain(gr.rotations.iter().flatten())
            .chain(gr.log_scales.iter().flatten())
            .chain(&gr.opacity_logits)
            .chain(&gr.sh)
            .chain(&gr.features)
            .chain(gr.mean2d_abs.iter().flatten());
        for v in all {
            assert!(
                v.is_finite(),
                "round {round}: non-finite gradient {gr:?} {g:?}"
            );
        }
        let _ = &broken;
    }
}
