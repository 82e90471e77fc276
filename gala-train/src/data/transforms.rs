//! nerfstudio / Blender (NeRF-synthetic) `transforms.json`: camera-to-world poses in
//! OpenGL axes, intrinsics shared at the top level and/or overridden per frame
//! (`fl_x fl_y cx cy w h`), or given as `camera_angle_x` (and `camera_angle_y`).

use std::path::{Path, PathBuf};

use glam::{DMat4, DVec4};
use serde_json::Value;

use super::undistort::Distortion;
use crate::{Camera, Error, Result};

/// One frame of a `transforms.json`.
#[derive(Clone, Debug, PartialEq)]
pub struct TransformsFrame {
    /// The camera, converted to world→camera in OpenCV axes.
    pub camera: Camera,
    /// The image file (resolved against the JSON's folder; may not exist).
    pub image_path: PathBuf,
    /// Lens distortion (`k1 k2 k3 k4 p1 p2`); always zero from [`parse_transforms`], which
    /// rejects distorted frames. See [`read_transforms_with_distortion`].
    pub distortion: Distortion,
}

fn get_f64(v: &Value, key: &str) -> Option<f64> {
    v.get(key).and_then(Value::as_f64)
}

const DISTORTION: &[&str] = &["k1", "k2", "k3", "k4", "p1", "p2"];

/// Parses a `transforms.json` held in memory; `path` names it in errors and its folder
/// anchors the frames' `file_path`s. Image sizes missing from the JSON are read from the
/// image files' headers.
pub fn parse_transforms(text: &str, path: &Path) -> Result<Vec<TransformsFrame>> {
    Ok(parse(text, path, false)?.0)
}

/// Reads a `transforms.json` keeping distorted frames (their coefficients in
/// `distortion`, to be undistorted on load) and skipping frames whose image file is
/// missing when the JSON gives no `w`/`h`. Returns the frames and how many were skipped.
pub fn read_transforms_with_distortion(
    path: impl AsRef<Path>,
) -> Result<(Vec<TransformsFrame>, usize)> {
    let path = path.as_ref();
    let text = crate::data::safe_io::read_text_capped(path, crate::data::safe_io::Cap::Json)?;
    parse(&text, path, true)
}

fn parse(text: &str, path: &Path, lenient: bool) -> Result<(Vec<TransformsFrame>, usize)> {
    let root: Value =
        serde_json::from_str(text).map_err(|e| Error::format(path, format!("bad JSON: {e}")))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let frames = root
        .get("frames")
        .and_then(Value::as_array)
        .ok_or_else(|| Error::format(path, "no `frames` array"))?;
    if let Some(m) = root.get("camera_model").and_then(Value::as_str) {
        if !matches!(m, "OPENCV" | "PINHOLE" | "SIMPLE_PINHOLE") {
            return Err(Error::format(
                path,
                format!("camera_model {m} is not supported: only undistorted pinhole cameras"),
            ));
        }
    }
    let mut out = Vec::with_capacity(frames.len());
    let mut skipped = 0;
    for (i, fr) in frames.iter().enumerate() {
        let err = |m: String| Error::format(path, format!("frame {i}: {m}"));
        // Per-frame keys override the shared ones.
        let val = |k: &str| get_f64(fr, k).or_else(|| get_f64(&root, k));
        let coef = |k: &str| val(k).unwrap_or(0.0);
        let distortion = Distortion {
            k1: coef("k1"),
            k2: coef("k2"),
            k3: coef("k3"),
            k4: coef("k4"),
            p1: coef("p1"),
            p2: coef("p2"),
        };
        if !distortion.is_finite() {
            return Err(err("non-finite distortion coefficient".into()));
        }
        for k in DISTORTION {
            if !lenient && val(k).is_some_and(|d| d != 0.0) {
                return Err(err(format!(
                    "distortion `{k}` is non-zero: undistort the images first"
                )));
            }
        }
        let fp = fr
            .get("file_path")
            .and_then(Value::as_str)
            .ok_or_else(|| err("no `file_path`".into()))?;
        let mut image_path = base.join(fp);
        if image_path.extension().is_none() {
            // Blender's NeRF-synthetic frames omit the `.png`.
            image_path.set_extension("png");
        }
        let (w, h) = match (val("w"), val("h")) {
            (Some(w), Some(h)) => (w, h),
            _ if lenient && !super::safe_io::present(&image_path)? => {
                skipped += 1;
                continue;
            }
            _ => {
                let (w, h) = super::images::image_size(&image_path)
                    .map_err(|e| err(format!("no `w`/`h` and the image is unreadable: {e}")))?;
                (w as f64, h as f64)
            }
        };
        let max = super::safe_io::MAX_IMAGE_DIM as f64;
        if !(w >= 1.0 && h >= 1.0 && w <= max && h <= max) || w.fract() != 0.0 || h.fract() != 0.0 {
            return Err(err(format!("bad image size {w}×{h}")));
        }
        let fx = match (val("fl_x"), val("camera_angle_x")) {
            (Some(f), _) => f,
            (None, Some(a)) => 0.5 * w / (0.5 * a).tan(),
            _ => return Err(err("no `fl_x` or `camera_angle_x`".into())),
        };
        let fy = match (val("fl_y"), val("camera_angle_y")) {
            (Some(f), _) => f,
            (None, Some(a)) => 0.5 * h / (0.5 * a).tan(),
            _ => fx,
        };
        let cx = val("cx").unwrap_or(0.5 * w);
        let cy = val("cy").unwrap_or(0.5 * h);
        // Finite once stored as f32 (3e100 is a finite f64 but an infinite f32).
        let fin32 = |v: f64| (v as f32).is_finite();
        let ok = fin32(fx) && fin32(fy) && fx > 0.0 && fy > 0.0;
        if !ok || !fin32(cx) || !fin32(cy) {
            return Err(err("bad intrinsics".into()));
        }
        let m = fr
            .get("transform_matrix")
            .and_then(Value::as_array)
            .ok_or_else(|| err("no `transform_matrix`".into()))?;
        if !(m.len() == 3 || m.len() == 4) {
            return Err(err("transform_matrix must be 3×4 or 4×4".into()));
        }
        let mut rows = [[0.0f64; 4]; 4];
        rows[3] = [0.0, 0.0, 0.0, 1.0];
        for (r, row) in m.iter().enumerate() {
            let row = row
                .as_array()
                .filter(|a| a.len() == 4)
                .ok_or_else(|| err("transform_matrix rows must have 4 numbers".into()))?;
            for (c, v) in row.iter().enumerate() {
                rows[r][c] = v
                    .as_f64()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| err("transform_matrix holds a non-number".into()))?;
            }
        }
        let c2w = DMat4::from_cols(
            DVec4::new(rows[0][0], rows[1][0], rows[2][0], rows[3][0]),
            DVec4::new(rows[0][1], rows[1][1], rows[2][1], rows[3][1]),
            DVec4::new(rows[0][2], rows[1][2], rows[2][2], rows[3][2]),
            DVec4::new(rows[0][3], rows[1][3], rows[2][3], rows[3][3]),
        );
        if c2w.determinant().abs() < 1e-12 {
            return Err(err("transform_matrix is singular".into()));
        }
        // OpenGL camera (x right, y up, z back) → OpenCV (x right, y down, z forward).
        let flip = DMat4::from_diagonal(DVec4::new(1.0, -1.0, -1.0, 1.0));
        let w2c = (c2w * flip).inverse().as_mat4();
        if !w2c.is_finite() {
            return Err(err(
                "transform_matrix does not fit in f32 or cannot be inverted".into(),
            ));
        }
        out.push(TransformsFrame {
            camera: Camera {
                name: super::colmap::image_stem(fp),
                width: w as u32,
                height: h as u32,
                fx: fx as f32,
                fy: fy as f32,
                cx: cx as f32,
                cy: cy as f32,
                world_to_camera: w2c,
            },
            image_path,
            distortion,
        });
    }
    Ok((out, skipped))
}

/// Reads a `transforms.json` file.
pub fn read_transforms(path: impl AsRef<Path>) -> Result<Vec<TransformsFrame>> {
    let path = path.as_ref();
    let text = crate::data::safe_io::read_text_capped(path, crate::data::safe_io::Cap::Json)?;
    parse_transforms(&text, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nerfstudio_shared_and_per_frame() {
        let j = r#"{"fl_x": 100, "fl_y": 110, "cx": 31, "cy": 23, "w": 64, "h": 48,
            "frames": [
              {"file_path": "images/f1.png",
               "transform_matrix": [[1,0,0,1],[0,1,0,2],[0,0,1,3],[0,0,0,1]]},
              {"file_path": "images/f2.png", "fl_x": 50,
               "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0]]}]}"#;
        let f = parse_transforms(j, Path::new("/s/transforms.json")).unwrap();
        assert_eq!(f[0].camera.name, "f1");
        assert_eq!(f[0].image_path, Path::new("/s/images/f1.png"));
        assert_eq!((f[0].camera.fx, f[0].camera.fy), (100.0, 110.0));
        assert_eq!(f[1].camera.fx, 50.0);
        // Camera at (1,2,3) looking down −z (OpenGL): (1,2,0) is 3 units in front of it,
        // so at z = +3 in OpenCV camera coordinates.
        let p = f[0].camera.world_to_camera * glam::Vec4::new(1.0, 2.0, 0.0, 1.0);
        assert!(
            (p - glam::Vec4::new(0.0, 0.0, 3.0, 1.0))
                .abs()
                .max_element()
                < 1e-6
        );
        assert!((f[0].camera.center() - glam::Vec3::new(1.0, 2.0, 3.0)).length() < 1e-6);
    }

    #[test]
    fn blender_angle() {
        let j = r#"{"camera_angle_x": 1.0, "w": 800, "h": 800,
            "frames": [{"file_path": "./train/r_0",
               "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,4],[0,0,0,1]]}]}"#;
        let f = parse_transforms(j, Path::new("t/transforms_train.json")).unwrap();
        let want = 0.5 * 800.0 / (0.5f64).tan();
        assert!((f[0].camera.fx as f64 - want).abs() < 1e-3);
        assert_eq!(f[0].camera.cx, 400.0);
        assert_eq!(f[0].image_path, Path::new("t/./train/r_0.png"));
    }

    #[test]
    fn bad_inputs() {
        let p = Path::new("x.json");
        assert!(parse_transforms("{", p).is_err());
        assert!(parse_transforms(r#"{"frames": 3}"#, p).is_err());
        let j = r#"{"fl_x":1,"w":2,"h":2,"k1":0.1,"frames":[{"file_path":"a",
            "transform_matrix":[[1,0,0,0],[0,1,0,0],[0,0,1,0]]}]}"#;
        assert!(parse_transforms(j, p)
            .unwrap_err()
            .to_string()
            .contains("undistort"));
    }
}
