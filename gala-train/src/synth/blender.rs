//! The synthetic scene's table and its objects in the NeRF-synthetic ("Blender") layout:
//! `transforms_{train,val,test}.json` (`camera_angle_x`, OpenGL camera-to-world matrices,
//! `file_path` without extension) and RGBA PNGs with a transparent background, no SfM
//! points and no language features — what `fit` gets from a Blender benchmark scene, so the
//! random initialisation, alpha compositing and the test-split evaluation run on data whose
//! truth is known.

use super::scene::{self, Scene};
use super::{look_at, SynthConfig};
use crate::rng::Rng;
use crate::{Error, Result};
use glam::{Mat3, Vec3};
use std::path::Path;

/// Where the cameras look: the table top's centre.
const TARGET: Vec3 = Vec3::new(0.0, 0.0, 0.5);
/// Camera distance from [`TARGET`], metres (the table is 1.1 m long).
const RADIUS: f32 = 2.2;

/// What [`generate_blender`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct BlenderSummary {
    /// Training views.
    pub train: usize,
    /// Test views (the validation file lists the first half of them).
    pub test: usize,
    /// Objects in the scene (the table and what stands on it).
    pub objects: usize,
}

/// Camera centres on the upper hemisphere around [`TARGET`]: training views on a jittered
/// Fibonacci spiral between 15° and 70° elevation, test views on their own spiral (offset by
/// half a step) in the same band, so test views interpolate between training views as in
/// NeRF-synthetic.
fn centres(n: usize, offset: f32, rng: &mut Rng) -> Vec<Vec3> {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..n)
        .map(|i| {
            let t = (i as f32 + offset) / n as f32;
            let el = (15.0 + 55.0 * t).to_radians() + rng.range(-0.02, 0.02);
            let az = golden * (i as f32 + offset) + rng.range(-0.05, 0.05);
            TARGET + RADIUS * Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin())
        })
        .collect()
}

/// OpenGL camera-to-world (x right, y up, z backwards) of an OpenCV world→camera pose.
fn c2w_opengl(r: Mat3, c: Vec3) -> [[f32; 4]; 4] {
    let rt = r.transpose();
    let (x, y, z) = (rt.x_axis, -rt.y_axis, -rt.z_axis);
    [
        [x.x, y.x, z.x, c.x],
        [x.y, y.y, z.y, c.y],
        [x.z, y.z, z.z, c.z],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// Renders one RGBA view: 2×2 supersampling, alpha = the fraction of samples that hit an
/// object, colour the mean of those samples (straight alpha), gamma 1/2.2.
fn render_rgba(scene: &Scene, r: Mat3, c: Vec3, f: f32, w: usize, h: usize) -> Vec<u8> {
    let mut px = vec![0u8; w * h * 4];
    let rt = r.transpose();
    for y in 0..h {
        for x in 0..w {
            let (mut acc, mut hits) = ([0f32; 3], 0u32);
            for (sx, sy) in [(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75)] {
                let q = Vec3::new(
                    (x as f32 + sx - w as f32 / 2.0) / f,
                    (y as f32 + sy - h as f32 / 2.0) / f,
                    1.0,
                );
                let d = (rt * q).normalize();
                if let Some(hit) = scene.cast_objects(c, d) {
                    let s = scene.shade(c, d, &hit);
                    acc.iter_mut().zip(s).for_each(|(a, b)| *a += b);
                    hits += 1;
                }
            }
            let i = (y * w + x) * 4;
            if hits > 0 {
                for k in 0..3 {
                    let v = (acc[k] / hits as f32).clamp(0.0, 1.0).powf(1.0 / 2.2);
                    px[i + k] = (v * 255.0 + 0.5) as u8;
                }
            }
            px[i + 3] = (hits as f32 / 4.0 * 255.0 + 0.5) as u8;
        }
    }
    px
}

/// Writes the Blender-layout scene of `cfg` (seed, size; `cfg.views` training views and a
/// third as many test views) into `out`.
pub fn generate_blender(cfg: &SynthConfig, out: &Path) -> Result<BlenderSummary> {
    if cfg.width < 16 || cfg.height < 16 || cfg.width > 4096 || cfg.height > 4096 {
        return Err(Error::invalid(
            "synth: width and height must be in 16..=4096",
        ));
    }
    if cfg.views < 3 || cfg.views > 1000 {
        return Err(Error::invalid("synth: views must be in 3..=1000"));
    }
    let mut scene = scene::build(cfg.seed);
    // The table and what stands on it; the three floor objects stand a metre away.
    scene.objects.truncate(scene.objects.len() - 3);
    let (w, h) = (cfg.width as usize, cfg.height as usize);
    let f = 1.1 * w as f32;
    let mut rng = Rng::fork(cfg.seed, 11);
    let n_train = cfg.views as usize;
    let n_test = (n_train / 3).max(1);
    let splits = [
        ("train", centres(n_train, 0.0, &mut rng)),
        ("test", centres(n_test, 0.5, &mut rng)),
    ];
    let angle_x = 2.0 * (w as f32 / (2.0 * f)).atan();
    use rayon::prelude::*;
    for (split, cs) in &splits {
        let dir = out.join(split);
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        let frames: Vec<serde_json::Value> = cs
            .par_iter()
            .enumerate()
            .map(|(i, &c)| {
                let (r, _) = look_at(c, TARGET);
                let png = crate::data::images::encode_png(
                    w as u32,
                    h as u32,
                    4,
                    &render_rgba(&scene, r, c, f, w, h),
                )?;
                crate::error::write_atomic(dir.join(format!("r_{i}.png")), &png)?;
                Ok(serde_json::json!({
                    "file_path": format!("./{split}/r_{i}"),
                    "rotation": 0.0,
                    "transform_matrix": c2w_opengl(r, c),
                }))
            })
            .collect::<Result<_>>()?;
        let json = |frames: &[serde_json::Value]| {
            serde_json::to_vec_pretty(&serde_json::json!({
                "camera_angle_x": angle_x,
                "frames": frames,
            }))
            .map_err(|e| Error::invalid(format!("transforms: {e}")))
        };
        let path = out.join(format!("transforms_{split}.json"));
        crate::error::write_atomic(&path, &json(&frames)?)?;
        if *split == "test" {
            let val = out.join("transforms_val.json");
            crate::error::write_atomic(&val, &json(&frames[..frames.len().div_ceil(2)])?)?;
        }
    }
    Ok(BlenderSummary {
        train: n_train,
        test: n_test,
        objects: scene.objects.len(),
    })
}
