//! Point clouds as Gaussians, for looking at a scene before any training: SfM points
//! (COLMAP `points3D`) or gsplat's example `.npz` (`means3d`, `colors`, `viewmats`, `Ks`,
//! `width`, `height`) become isotropic Gaussians sized by their neighbours, as 3DGS
//! initialises them.

use std::path::Path;

use glam::Mat4;
use rayon::prelude::*;

use crate::data::npy::{parse_npy, NpyArray};
use crate::{Camera, Error, Gaussians, Result};

/// Reads every array of an uncompressed `.npz` (`np.savez`): `(name without .npy, array)`.
pub fn read_npz(path: impl AsRef<Path>) -> Result<Vec<(String, NpyArray)>> {
    let path = path.as_ref();
    let bytes = crate::data::safe_io::read_capped(path, crate::data::safe_io::Cap::Bulk)?;
    parse_npz(&bytes, path)
}

fn u16_at(b: &[u8], at: usize) -> Option<usize> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?) as usize)
}
fn u32_at(b: &[u8], at: usize) -> Option<usize> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?) as usize)
}

/// Parses an uncompressed zip of `.npy` files from memory (`path` names it in errors).
///
/// Archive rules (issue 11): the directory's entries must fit in the file; each member's
/// data range must lie inside the file and may not overlap another member's (so no byte
/// is decoded twice and the arrays together never exceed the file's size); names are
/// unique; compressed members are refused.
pub fn parse_npz(b: &[u8], path: &Path) -> Result<Vec<(String, NpyArray)>> {
    let bad = |m: &str| Error::format(path, format!("not a readable .npz: {m}"));
    let trunc = || bad("truncated");
    if b.len() < 22 {
        return Err(bad("no zip directory"));
    }
    // End of central directory: the last "PK\x05\x06" within the final 64 KiB + 22 bytes.
    let lo = b.len().saturating_sub(65_557);
    let eocd = (lo..=b.len() - 22)
        .rev()
        .find(|&i| b[i..i + 4] == [0x50, 0x4b, 0x05, 0x06])
        .ok_or_else(|| bad("no zip directory"))?;
    let count = u16_at(b, eocd + 10).ok_or_else(trunc)?;
    let mut at = u32_at(b, eocd + 16).ok_or_else(trunc)?;
    // Every central entry takes at least 46 bytes: a count the file cannot hold is corrupt.
    if count.checked_mul(46).is_none_or(|n| n > b.len()) {
        return Err(bad("more directory entries than the file can hold"));
    }
    let mut out: Vec<(String, NpyArray)> = Vec::with_capacity(count);
    // Member spans [local header, end of data) by start, and the names seen.
    let mut ranges: std::collections::BTreeMap<usize, (usize, String)> = Default::default();
    let mut names: std::collections::HashSet<String> = Default::default();
    for _ in 0..count {
        let sig = at.checked_add(4).and_then(|e| b.get(at..e));
        if sig != Some(&[0x50, 0x4b, 0x01, 0x02][..]) {
            return Err(bad("corrupt central directory"));
        }
        let method = u16_at(b, at + 10).ok_or_else(trunc)?;
        let csize = u32_at(b, at + 20).ok_or_else(trunc)?;
        let name_len = u16_at(b, at + 28).ok_or_else(trunc)?;
        let extra = u16_at(b, at + 30).ok_or_else(trunc)?;
        let comment = u16_at(b, at + 32).ok_or_else(trunc)?;
        let local = u32_at(b, at + 42).ok_or_else(trunc)?;
        let name = b.get(at + 46..at + 46 + name_len).ok_or_else(trunc)?;
        let name = String::from_utf8_lossy(name).into_owned();
        at += 46 + name_len + extra + comment;
        if method != 0 {
            return Err(bad(&format!(
                "{name} is compressed (method {method}); save with np.savez, not savez_compressed"
            )));
        }
        if local
            .checked_add(4)
            .and_then(|e| b.get(local..e))
            .is_none_or(|s| s != [0x50, 0x4b, 0x03, 0x04])
        {
            return Err(bad(&format!(
                "{name}: no local header where the directory says"
            )));
        }
        let lname = u16_at(b, local + 26).ok_or_else(trunc)?;
        let lextra = u16_at(b, local + 28).ok_or_else(trunc)?;
        let start = local + 30 + lname + lextra;
        let end = start
            .checked_add(csize)
            .filter(|&e| e <= b.len())
            .ok_or_else(|| bad(&format!("{name} is truncated")))?;
        // `a` and `a.npy` would both be array `a`: names are compared as arrays.
        if !names.insert(name.trim_end_matches(".npy").to_string()) {
            return Err(bad(&format!("member {name} is listed twice")));
        }
        // The member's header and data, [local, end), may not overlap another member's:
        // the kept spans are disjoint, so the one starting last before `end` decides.
        if let Some((_, (e, other))) = ranges.range(..end).next_back() {
            if *e > local {
                return Err(bad(&format!("members {other} and {name} overlap")));
            }
        }
        ranges.insert(local, (end, name.clone()));
        let arr = parse_npy(&b[start..end], path.join(&name))?;
        out.push((name.trim_end_matches(".npy").to_string(), arr));
    }
    Ok(out)
}

/// Points with colours and (optionally) the cameras that came with them.
#[derive(Clone, Debug, Default)]
pub struct PointScene {
    /// World positions.
    pub points: Vec<[f32; 3]>,
    /// 8-bit sRGB colours, one per point.
    pub colors: Vec<[u8; 3]>,
    /// Cameras stored beside the points (the `.npz` has them; COLMAP's are read separately).
    pub cameras: Vec<Camera>,
}

/// Reads gsplat's example scene layout from an `.npz`: `means3d [N,3]`, `colors [N,3]`
/// (u8 or floats in [0,1]), and optionally `viewmats [C,4,4]` (world→camera, OpenCV),
/// `Ks [C,3,3]`, `width`, `height`.
pub fn read_npz_scene(path: impl AsRef<Path>) -> Result<PointScene> {
    let path = path.as_ref();
    let arrays = read_npz(path)?;
    let get = |k: &str| arrays.iter().find(|(n, _)| n == k).map(|(_, a)| a);
    let need = |k: &str| get(k).ok_or_else(|| Error::format(path, format!("no `{k}` array")));
    let means = need("means3d")?;
    if means.shape.len() != 2 || means.shape[1] != 3 {
        return Err(Error::format(path, "means3d must be [N, 3]"));
    }
    let m = means.to_f32();
    let points: Vec<[f32; 3]> = m.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let colors = match get("colors") {
        Some(c) if c.shape == means.shape => {
            let v = c.to_f32();
            let scale = if matches!(c.data, crate::data::npy::NpyData::U8(_)) {
                1.0
            } else {
                255.0
            };
            v.chunks_exact(3)
                .map(|c| {
                    let q = |x: f32| (x * scale).round().clamp(0.0, 255.0) as u8;
                    [q(c[0]), q(c[1]), q(c[2])]
                })
                .collect()
        }
        Some(_) => return Err(Error::format(path, "colors must match means3d's shape")),
        None => vec![[200, 200, 200]; points.len()],
    };
    let mut cameras = vec![];
    if let (Some(v), Some(k), Some(w), Some(h)) =
        (get("viewmats"), get("Ks"), get("width"), get("height"))
    {
        let nc = v.shape.first().copied().unwrap_or(0);
        if v.shape != [nc, 4, 4] || k.shape != [nc, 3, 3] {
            return Err(Error::format(
                path,
                "viewmats must be [C,4,4] and Ks [C,3,3]",
            ));
        }
        let scalar = |a: &NpyArray| a.to_f32().first().copied().unwrap_or(0.0);
        let (w, h) = (scalar(w), scalar(h));
        let max = crate::data::safe_io::MAX_IMAGE_DIM as f32;
        if !(w >= 1.0 && h >= 1.0 && w <= max && h <= max) {
            return Err(Error::format(
                path,
                format!("width/height out of range 1..={max}"),
            ));
        }
        let (vm, ks) = (v.to_f32(), k.to_f32());
        for c in 0..nc {
            let mut cols = [0f32; 16];
            cols.copy_from_slice(&vm[c * 16..c * 16 + 16]);
            let kk = &ks[c * 9..c * 9 + 9];
            cameras.push(Camera {
                name: format!("view_{c:03}"),
                width: w as u32,
                height: h as u32,
                fx: kk[0],
                fy: kk[4],
                cx: kk[2],
                cy: kk[5],
                // numpy is row-major; glam takes columns.
                world_to_camera: Mat4::from_cols_array(&cols).transpose(),
            });
        }
    }
    Ok(PointScene {
        points,
        colors,
        cameras,
    })
}

/// Reads a COLMAP model's `points3D` (the directory as `data::cameras::locate` accepts it).
pub fn read_colmap_points(path: impl AsRef<Path>) -> Result<PointScene> {
    let dir = match crate::data::cameras::locate(path.as_ref())? {
        crate::data::cameras::CameraSource::Colmap(d) => d,
        _ => {
            return Err(Error::invalid(format!(
                "{}: not a COLMAP model",
                path.as_ref().display()
            )))
        }
    };
    let model = crate::data::colmap::read_model(&dir)?;
    Ok(PointScene {
        points: model
            .points
            .iter()
            .map(|p| p.xyz.map(|v| v as f32))
            .collect(),
        colors: model.points.iter().map(|p| p.rgb).collect(),
        cameras: model.to_cameras()?,
    })
}

/// Mean distance to the 3 nearest neighbours of every point (exact, from a kd-tree that
/// stores coincident points once, so duplicates and far outliers keep it near-linear).
/// Non-finite points get 0.01 and are nobody's neighbour; a lone finite point gets 0.01.
pub fn knn3_mean_distance(points: &[[f32; 3]]) -> Vec<f32> {
    let n = points.len();
    if n < 2 {
        return vec![0.01; n];
    }
    let tree = crate::eval::knn::KdTree::new(points);
    points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            if !p.iter().all(|v| v.is_finite()) {
                return 0.01;
            }
            // Four so that the point itself can be dropped (when it is among them).
            let nn = tree.nearest(*p, 4, f32::INFINITY);
            let d: Vec<f32> = nn
                .iter()
                .filter(|c| c.1 as usize != i)
                .take(3)
                .map(|c| c.0.sqrt())
                .collect();
            if d.is_empty() {
                0.01
            } else {
                d.iter().sum::<f32>() / d.len() as f32
            }
        })
        .collect()
}

/// Isotropic degree-0 Gaussians at `points` with radius `scale_factor ·` (mean distance to
/// 3 neighbours), opacity `opacity`, colours from 8-bit sRGB (treated as linear, as 3DGS
/// initialisation does).
pub fn gaussians_from_points(
    scene: &PointScene,
    scale_factor: f32,
    opacity: f32,
) -> Result<Gaussians> {
    if scene.points.len() != scene.colors.len() {
        return Err(Error::invalid("points and colours differ in number"));
    }
    let mut dist = knn3_mean_distance(&scene.points);
    // Isolated points (sky, outliers) would become huge blurry blobs: cap at 3× the median.
    if !dist.is_empty() {
        let mut sorted = dist.clone();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let cap = 3.0 * sorted[sorted.len() / 2];
        dist.iter_mut().for_each(|d| *d = d.min(cap));
    }
    let o = opacity.clamp(1e-4, 1.0 - 1e-4);
    let logit = (o / (1.0 - o)).ln();
    let mut g = Gaussians::default();
    for ((p, c), d) in scene.points.iter().zip(&scene.colors).zip(dist) {
        let s = (d * scale_factor).max(1e-7).ln();
        g.push_rgb(
            *p,
            [s; 3],
            [1.0, 0.0, 0.0, 0.0],
            logit,
            c.map(|v| v as f32 / 255.0),
        );
    }
    Ok(g)
}
