//! Setup shared by the GPU and reference rasterizer tests: a deterministic generator,
//! look-at cameras, random scenes, feature packing and buffer uploads.
#![allow(dead_code)]

use gala_train::gpu::{Buffer, Context};
use gala_train::raster::reference::Splat;
use gala_train::{Camera, Gaussians};
use glam::{Mat4, Vec3};
use half::f16;

/// Small deterministic generator (xorshift64*).
pub struct Rng(pub u64);
impl Rng {
    fn step(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// The top 32 bits of the next word.
    pub fn next_u32(&mut self) -> u32 {
        (self.step() >> 32) as u32
    }
    /// Uniform in [0,1), 24 bits.
    pub fn next(&mut self) -> f32 {
        ((self.step() >> 40) as f32) / (1u64 << 24) as f32
    }
    /// Uniform in [a,b), 24 bits.
    pub fn range(&mut self, a: f32, b: f32) -> f32 {
        a + (b - a) * self.next()
    }
    /// Uniform in [0,1), 53 bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.step() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in [a,b), 53 bits.
    pub fn range_f64(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.next_f64()
    }
}

/// A `w × h` camera (not tile multiples) at `eye` looking at the origin, OpenCV axes, with
/// focal length `focal·w` and the principal point moved by `offset` pixels from the centre.
pub fn look_at_camera(w: u32, h: u32, eye: Vec3, focal: f32, offset: [f32; 2]) -> Camera {
    // OpenCV: x right, y down, z forward. look_at_rh gives OpenGL axes; flip y and z.
    let gl = Mat4::look_at_rh(eye, Vec3::ZERO, Vec3::Y);
    let flip = Mat4::from_diagonal(glam::Vec4::new(1.0, -1.0, -1.0, 1.0));
    Camera {
        name: "t".into(),
        width: w,
        height: h,
        fx: focal * w as f32,
        fy: focal * w as f32,
        cx: 0.5 * w as f32 + offset[0],
        cy: 0.5 * h as f32 + offset[1],
        world_to_camera: flip * gl,
    }
}

/// The GPU twin tests' camera: focal 0.8·w, principal point off centre by (2, −1).
pub fn camera(w: u32, h: u32, eye: Vec3) -> Camera {
    look_at_camera(w, h, eye, 0.8, [2.0, -1.0])
}

/// `n` random Gaussians in [-1,1]×[-0.7,0.7]×[-1,1], SH degree `deg`, `d` features.
pub fn scene(rng: &mut Rng, n: usize, deg: u32, d: usize) -> Gaussians {
    let k = ((deg + 1) * (deg + 1)) as usize;
    let mut g = Gaussians {
        sh_degree: deg,
        feature_dim: d as u32,
        ..Default::default()
    };
    for _ in 0..n {
        g.means.push([
            rng.range(-1.0, 1.0),
            rng.range(-0.7, 0.7),
            rng.range(-1.0, 1.0),
        ]);
        g.rotations.push([
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        ]);
        g.log_scales.push([
            rng.range(-4.0, -2.0),
            rng.range(-4.0, -2.0),
            rng.range(-4.0, -2.0),
        ]);
        g.opacity_logits.push(rng.range(-2.0, 5.0));
        for kk in 0..k * 3 {
            g.sh.push(rng.range(-1.0, 1.0) * if kk < 3 { 1.5 } else { 0.3 });
        }
        for _ in 0..d {
            g.features.push(rng.range(-1.0, 1.0));
        }
    }
    g
}

/// Features `[N][d]` as the kernels read them: f32 bits, or f16 pairs packed into `u32`
/// words (`[N][ceil(d/2)]`); one trailing zero word so the buffer is never empty.
pub fn pack_features(f: &[f32], d: usize, as_f16: bool) -> Vec<u32> {
    if !as_f16 {
        return f
            .iter()
            .map(|v| v.to_bits())
            .chain(std::iter::once(0))
            .collect();
    }
    let words = d.div_ceil(2);
    let n = f.len().checked_div(d).unwrap_or(0);
    let mut out = vec![0u32; n * words + 1];
    for i in 0..n {
        for k in 0..d {
            let h = f16::from_f32(f[i * d + k]).to_bits() as u32;
            out[i * words + k / 2] |= h << (16 * (k % 2));
        }
    }
    out
}

/// CPU splats uploaded in the projection kernel's output layout.
pub struct SplatData {
    pub means2d: Buffer<[f32; 2]>,
    pub radii: Buffer<[i32; 2]>,
    pub depths: Buffer<f32>,
    pub conic_opacity: Buffer<[f32; 4]>,
}

pub fn upload_splats(ctx: &Context, splats: &[Splat<f32>]) -> SplatData {
    let m2: Vec<[f32; 2]> = splats.iter().map(|s| s.mean2d).collect();
    let radii: Vec<[i32; 2]> = splats.iter().map(|s| s.radius).collect();
    let depths: Vec<f32> = splats.iter().map(|s| s.depth).collect();
    let co: Vec<[f32; 4]> = splats
        .iter()
        .map(|s| [s.conic[0], s.conic[1], s.conic[2], s.opacity])
        .collect();
    SplatData {
        means2d: ctx.upload(&m2).unwrap(),
        radii: ctx.upload(&radii).unwrap(),
        depths: ctx.upload(&depths).unwrap(),
        conic_opacity: ctx.upload(&co).unwrap(),
    }
}

/// A scene's parameters uploaded in the projection kernel's input layout (features apart:
/// see [`pack_features`]).
pub struct GaussianData {
    pub means: Buffer<f32>,
    pub quats: Buffer<[f32; 4]>,
    pub scales: Buffer<f32>,
    pub opacities: Buffer<f32>,
    pub sh: Buffer<f32>,
}

pub fn upload_gaussians(ctx: &Context, g: &Gaussians) -> GaussianData {
    let means: Vec<f32> = g.means.iter().flatten().copied().collect();
    let scales: Vec<f32> = g.log_scales.iter().flatten().copied().collect();
    GaussianData {
        means: ctx.upload(&means).unwrap(),
        quats: ctx.upload(&g.rotations).unwrap(),
        scales: ctx.upload(&scales).unwrap(),
        opacities: ctx.upload(&g.opacity_logits).unwrap(),
        sh: ctx.upload(&g.sh).unwrap(),
    }
}

/// Panics unless `a` and `b` are the same images bit for bit (colour, features, depth,
/// alpha, final T, per-pixel counts); `what` names the case.
pub fn assert_same_images(
    what: &str,
    a: &gala_train::raster::reference::RenderOutput<f32>,
    b: &gala_train::raster::reference::RenderOutput<f32>,
) {
    for (name, x, y) in [
        ("colour", &a.color, &b.color),
        ("features", &a.features, &b.features),
        ("depth", &a.depth, &b.depth),
        ("alpha", &a.alpha, &b.alpha),
        ("final T", &a.final_t, &b.final_t),
    ] {
        let differ = x.len().abs_diff(y.len())
            + x.iter()
                .zip(y.iter())
                .filter(|(p, q)| p.to_bits() != q.to_bits())
                .count();
        assert_eq!(differ, 0, "{what}: {differ} {name} values differ");
    }
    assert_eq!(a.n_contrib, b.n_contrib, "{what}: per-pixel counts differ");
}

/// The small synthetic scene the stage-1/stage-2 tests train on (64×48, 8 views, 150 SfM
/// points per view, 16-d language features), generated at `dir/scene`.
pub fn small_synth_scene(dir: &std::path::Path) -> std::path::PathBuf {
    let p = dir.join("scene");
    let cfg = gala_train::synth::SynthConfig {
        width: 64,
        height: 48,
        views: 8,
        points_per_view: 150,
        dim: 16,
        ..Default::default()
    };
    gala_train::synth::generate(&cfg, &p, false).unwrap();
    p
}
