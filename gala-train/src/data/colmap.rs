//! COLMAP sparse models (`cameras`, `images`, `points3D`), binary and text, read and written.
//!
//! Layouts follow COLMAP's `src/colmap/scene/reconstruction_io.cc`. Every count read from
//! a binary file is checked against the bytes left before anything is allocated, so a
//! corrupt file fails with a message instead of exhausting memory.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use glam::{DMat3, DQuat, Mat4};

use super::undistort::Distortion;
use crate::{Camera, Error, Result};

/// COLMAP camera models and their parameter counts (ids as in COLMAP).
pub const CAMERA_MODELS: &[(i32, &str, usize)] = &[
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
];

fn model_by_id(id: i32) -> Option<(&'static str, usize)> {
    CAMERA_MODELS.iter().find(|m| m.0 == id).map(|m| (m.1, m.2))
}

fn model_by_name(name: &str) -> Option<(i32, usize)> {
    CAMERA_MODELS
        .iter()
        .find(|m| m.1 == name)
        .map(|m| (m.0, m.2))
}

/// One COLMAP camera (intrinsics).
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapCamera {
    /// Camera id.
    pub id: u32,
    /// Model name, e.g. `PINHOLE`.
    pub model: String,
    /// Image width, pixels.
    pub width: u64,
    /// Image height, pixels.
    pub height: u64,
    /// Model parameters (PINHOLE: fx, fy, cx, cy; SIMPLE_PINHOLE: f, cx, cy).
    pub params: Vec<f64>,
}

/// One registered COLMAP image (pose + 2D observations).
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    /// Image id.
    pub id: u32,
    /// World→camera rotation as a quaternion `w, x, y, z`.
    pub qvec: [f64; 4],
    /// World→camera translation.
    pub tvec: [f64; 3],
    /// Camera id.
    pub camera_id: u32,
    /// File name relative to the images directory.
    pub name: String,
    /// 2D points: `(x, y, point3D_id)`, id −1 when not triangulated.
    pub points2d: Vec<([f64; 2], i64)>,
}

impl ColmapImage {
    /// World→camera rotation matrix (the quaternion normalised first, as COLMAP does).
    pub fn rotation(&self) -> DMat3 {
        let [w, x, y, z] = self.qvec;
        DMat3::from_quat(DQuat::from_xyzw(x, y, z, w).normalize())
    }
    /// World→camera 4×4 transform (computed in f64, stored in f32).
    /// True when the pose cannot be used: a zero or non-finite quaternion (its rotation
    /// would be NaN), a non-finite translation, or an empty name.
    pub fn is_degenerate(&self) -> bool {
        let q2: f64 = self.qvec.iter().map(|v| v * v).sum();
        !(q2.is_finite() && q2 > 1e-20 && self.tvec.iter().all(|v| v.is_finite()))
            || self.name.is_empty()
    }
    /// World→camera 4×4 transform (computed in f64, stored in f32).
    pub fn world_to_camera(&self) -> Mat4 {
        let r = self.rotation();
        let t = self.tvec;
        let mut m = glam::DMat4::from_mat3(r);
        m.w_axis = glam::DVec4::new(t[0], t[1], t[2], 1.0);
        m.as_mat4()
    }
}

/// One COLMAP 3D point with its track.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapPoint {
    /// Point id.
    pub id: u64,
    /// World position.
    pub xyz: [f64; 3],
    /// Colour, 8-bit sRGB.
    pub rgb: [u8; 3],
    /// Mean reprojection error, pixels.
    pub error: f64,
    /// Track: `(image_id, point2D_idx)` pairs.
    pub track: Vec<(u32, u32)>,
}

/// A COLMAP sparse model.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColmapModel {
    /// Cameras by id.
    pub cameras: BTreeMap<u32, ColmapCamera>,
    /// Images by id.
    pub images: BTreeMap<u32, ColmapImage>,
    /// 3D points in file order.
    pub points: Vec<ColmapPoint>,
}

/// Reader over a binary buffer that never panics: every read checks its length.
struct Rd<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Rd<'a> {
    fn take(&mut self, n: usize) -> std::result::Result<&'a [u8], String> {
        let s = self
            .b
            .get(self.pos..self.pos.checked_add(n).ok_or("overflow")?)
            .ok_or_else(|| format!("truncated at byte {}", self.pos))?;
        self.pos += n;
        Ok(s)
    }
    fn arr<const N: usize>(&mut self) -> std::result::Result<[u8; N], String> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn u64(&mut self) -> std::result::Result<u64, String> {
        Ok(u64::from_le_bytes(self.arr()?))
    }
    fn i64(&mut self) -> std::result::Result<i64, String> {
        Ok(i64::from_le_bytes(self.arr()?))
    }
    fn i32(&mut self) -> std::result::Result<i32, String> {
        Ok(i32::from_le_bytes(self.arr()?))
    }
    fn u32(&mut self) -> std::result::Result<u32, String> {
        Ok(u32::from_le_bytes(self.arr()?))
    }
    fn f64(&mut self) -> std::result::Result<f64, String> {
        Ok(f64::from_le_bytes(self.arr()?))
    }
    fn left(&self) -> usize {
        self.b.len() - self.pos
    }
    /// A count of records each at least `min_size` bytes long, checked against the file.
    fn count(&mut self, min_size: usize, what: &str) -> std::result::Result<usize, String> {
        let n = self.u64()?;
        if n.checked_mul(min_size as u64)
            .is_none_or(|need| need > self.left() as u64)
        {
            return Err(format!(
                "{n} {what} announced but only {} bytes left (truncated or corrupt)",
                self.left()
            ));
        }
        Ok(n as usize)
    }
    fn end(&self) -> std::result::Result<(), String> {
        if self.left() != 0 {
            return Err(format!("{} trailing bytes", self.left()));
        }
        Ok(())
    }
}

fn id32(v: i32, what: &str) -> std::result::Result<u32, String> {
    u32::try_from(v).map_err(|_| format!("negative {what} id {v}"))
}

fn finite(v: &[f64], what: &str) -> std::result::Result<(), String> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(format!("non-finite value in {what}"))
    }
}

/// Decodes `cameras.bin`.
pub fn parse_cameras_bin(b: &[u8]) -> std::result::Result<BTreeMap<u32, ColmapCamera>, String> {
    let mut r = Rd { b, pos: 0 };
    let n = r.count(24, "cameras")?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = id32(r.i32()?, "camera")?;
        let model_id = r.i32()?;
        let (model, np) =
            model_by_id(model_id).ok_or_else(|| format!("unknown camera model id {model_id}"))?;
        let width = r.u64()?;
        let height = r.u64()?;
        let params = (0..np)
            .map(|_| r.f64())
            .collect::<std::result::Result<Vec<_>, _>>()?;
        finite(&params, "camera parameters")?;
        if out
            .insert(
                id,
                ColmapCamera {
                    id,
                    model: model.to_string(),
                    width,
                    height,
                    params,
                },
            )
            .is_some()
        {
            return Err(format!("duplicate camera id {id}"));
        }
    }
    r.end()?;
    Ok(out)
}

/// Decodes `images.bin`.
pub fn parse_images_bin(b: &[u8]) -> std::result::Result<BTreeMap<u32, ColmapImage>, String> {
    let mut r = Rd { b, pos: 0 };
    let n = r.count(4 + 56 + 4 + 1 + 8, "images")?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = id32(r.i32()?, "image")?;
        let qvec = [r.f64()?, r.f64()?, r.f64()?, r.f64()?];
        let tvec = [r.f64()?, r.f64()?, r.f64()?];
        finite(&qvec, "image pose")?;
        finite(&tvec, "image pose")?;
        let camera_id = id32(r.i32()?, "camera")?;
        let rest = &r.b[r.pos..];
        let len = rest
            .iter()
            .position(|&c| c == 0)
            .ok_or("unterminated image name")?;
        let name = std::str::from_utf8(&rest[..len])
            .map_err(|_| "image name is not UTF-8")?
            .to_string();
        r.pos += len + 1;
        let np = r.count(24, "2D points")?;
        let mut points2d = Vec::with_capacity(np);
        for _ in 0..np {
            let xy = [r.f64()?, r.f64()?];
            finite(&xy, "2D point")?;
            points2d.push((xy, r.i64()?));
        }
        let img = ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name,
            points2d,
        };
        if out.insert(id, img).is_some() {
            return Err(format!("duplicate image id {id}"));
        }
    }
    r.end()?;
    Ok(out)
}

/// Decodes `points3D.bin`.
pub fn parse_points_bin(b: &[u8]) -> std::result::Result<Vec<ColmapPoint>, String> {
    let mut r = Rd { b, pos: 0 };
    let n = r.count(8 + 24 + 3 + 8 + 8, "points")?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let id = r.u64()?;
        let xyz = [r.f64()?, r.f64()?, r.f64()?];
        finite(&xyz, "point position")?;
        let rgb = r.arr::<3>()?;
        let error = r.f64()?;
        finite(&[error], "point error")?;
        let nt = r.count(8, "track elements")?;
        let mut track = Vec::with_capacity(nt);
        for _ in 0..nt {
            track.push((id32(r.i32()?, "image")?, r.u32()?));
        }
        out.push(ColmapPoint {
            id,
            xyz,
            rgb,
            error,
            track,
        });
    }
    r.end()?;
    Ok(out)
}

fn text_lines(s: &str) -> impl Iterator<Item = (usize, &str)> {
    s.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn num<T: std::str::FromStr>(tok: &str, line: usize) -> std::result::Result<T, String> {
    tok.parse()
        .map_err(|_| format!("line {line}: bad number `{tok}`"))
}

/// Decodes `cameras.txt`.
pub fn parse_cameras_txt(s: &str) -> std::result::Result<BTreeMap<u32, ColmapCamera>, String> {
    let mut out = BTreeMap::new();
    for (ln, l) in text_lines(s) {
        let t: Vec<&str> = l.split_whitespace().collect();
        if t.len() < 4 {
            return Err(format!(
                "line {ln}: expected `ID MODEL WIDTH HEIGHT PARAMS...`"
            ));
        }
        let id: u32 = num(t[0], ln)?;
        let (_, np) = model_by_name(t[1])
            .ok_or_else(|| format!("line {ln}: unknown camera model `{}`", t[1]))?;
        if t.len() != 4 + np {
            return Err(format!(
                "line {ln}: {} takes {np} parameters, found {}",
                t[1],
                t.len() - 4
            ));
        }
        let params = t[4..]
            .iter()
            .map(|x| num::<f64>(x, ln))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        finite(&params, "camera parameters")?;
        let cam = ColmapCamera {
            id,
            model: t[1].to_string(),
            width: num(t[2], ln)?,
            height: num(t[3], ln)?,
            params,
        };
        if out.insert(id, cam).is_some() {
            return Err(format!("line {ln}: duplicate camera id {id}"));
        }
    }
    Ok(out)
}

/// Decodes `images.txt` (two lines per image; the second, the 2D points, may be empty).
pub fn parse_images_txt(s: &str) -> std::result::Result<BTreeMap<u32, ColmapImage>, String> {
    let mut out = BTreeMap::new();
    let mut lines = s.lines().enumerate().map(|(i, l)| (i + 1, l.trim()));
    while let Some((ln, l)) = lines.next() {
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let t: Vec<&str> = l.split_whitespace().collect();
        if t.len() != 10 {
            return Err(format!(
                "line {ln}: expected `ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`"
            ));
        }
        let f = |i: usize| num::<f64>(t[i], ln);
        let qvec = [f(1)?, f(2)?, f(3)?, f(4)?];
        let tvec = [f(5)?, f(6)?, f(7)?];
        finite(&qvec, "image pose")?;
        finite(&tvec, "image pose")?;
        // COLMAP reads the next line unconditionally as the 2D points.
        let pts_line = lines.next().map(|(_, l)| l).unwrap_or("");
        let p: Vec<&str> = pts_line.split_whitespace().collect();
        if !p.len().is_multiple_of(3) {
            return Err(format!("line {}: 2D points must come in triples", ln + 1));
        }
        let points2d = p
            .chunks_exact(3)
            .map(|c| {
                let xy = [num::<f64>(c[0], ln + 1)?, num::<f64>(c[1], ln + 1)?];
                finite(&xy, "2D point")?;
                Ok((xy, num::<i64>(c[2], ln + 1)?))
            })
            .collect::<std::result::Result<Vec<_>, String>>()?;
        let id: u32 = num(t[0], ln)?;
        let img = ColmapImage {
            id,
            qvec,
            tvec,
            camera_id: num(t[8], ln)?,
            name: t[9].to_string(),
            points2d,
        };
        if out.insert(id, img).is_some() {
            return Err(format!("line {ln}: duplicate image id {id}"));
        }
    }
    Ok(out)
}

/// Decodes `points3D.txt`.
pub fn parse_points_txt(s: &str) -> std::result::Result<Vec<ColmapPoint>, String> {
    let mut out = Vec::new();
    for (ln, l) in text_lines(s) {
        let t: Vec<&str> = l.split_whitespace().collect();
        if t.len() < 8 || !(t.len() - 8).is_multiple_of(2) {
            return Err(format!(
                "line {ln}: expected `ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...`"
            ));
        }
        let xyz = [num(t[1], ln)?, num(t[2], ln)?, num(t[3], ln)?];
        finite(&xyz, "point position")?;
        let error: f64 = num(t[7], ln)?;
        finite(&[error], "point error")?;
        let track = t[8..]
            .chunks_exact(2)
            .map(|c| Ok((num(c[0], ln)?, num(c[1], ln)?)))
            .collect::<std::result::Result<Vec<_>, String>>()?;
        out.push(ColmapPoint {
            id: num(t[0], ln)?,
            xyz,
            rgb: [num(t[4], ln)?, num(t[5], ln)?, num(t[6], ln)?],
            error,
            track,
        });
    }
    Ok(out)
}

/// Encodes `cameras.bin`.
pub fn encode_cameras_bin(cams: &BTreeMap<u32, ColmapCamera>) -> Result<Vec<u8>> {
    let mut o = Vec::new();
    o.extend_from_slice(&(cams.len() as u64).to_le_bytes());
    for c in cams.values() {
        let (mid, np) = model_by_name(&c.model)
            .ok_or_else(|| Error::invalid(format!("unknown camera model {}", c.model)))?;
        if c.params.len() != np {
            return Err(Error::invalid(format!("{} takes {np} parameters", c.model)));
        }
        o.extend_from_slice(&(c.id as i32).to_le_bytes());
        o.extend_from_slice(&mid.to_le_bytes());
        o.extend_from_slice(&c.width.to_le_bytes());
        o.extend_from_slice(&c.height.to_le_bytes());
        for p in &c.params {
            o.extend_from_slice(&p.to_le_bytes());
        }
    }
    Ok(o)
}

/// Encodes `images.bin`.
pub fn encode_images_bin(imgs: &BTreeMap<u32, ColmapImage>) -> Vec<u8> {
    let mut o = Vec::new();
    o.extend_from_slice(&(imgs.len() as u64).to_le_bytes());
    for i in imgs.values() {
        o.extend_from_slice(&(i.id as i32).to_le_bytes());
        for v in i.qvec.iter().chain(&i.tvec) {
            o.extend_from_slice(&v.to_le_bytes());
        }
        o.extend_from_slice(&(i.camera_id as i32).to_le_bytes());
        o.extend_from_slice(i.name.as_bytes());
        o.push(0);
        o.extend_from_slice(&(i.points2d.len() as u64).to_le_bytes());
        for (xy, id) in &i.points2d {
            o.extend_from_slice(&xy[0].to_le_bytes());
            o.extend_from_slice(&xy[1].to_le_bytes());
            o.extend_from_slice(&id.to_le_bytes());
        }
    }
    o
}

/// Encodes `points3D.bin`.
pub fn encode_points_bin(pts: &[ColmapPoint]) -> Vec<u8> {
    let mut o = Vec::new();
    o.extend_from_slice(&(pts.len() as u64).to_le_bytes());
    for p in pts {
        o.extend_from_slice(&p.id.to_le_bytes());
        for v in &p.xyz {
            o.extend_from_slice(&v.to_le_bytes());
        }
        o.extend_from_slice(&p.rgb);
        o.extend_from_slice(&p.error.to_le_bytes());
        o.extend_from_slice(&(p.track.len() as u64).to_le_bytes());
        for (im, idx) in &p.track {
            o.extend_from_slice(&(*im as i32).to_le_bytes());
            o.extend_from_slice(&idx.to_le_bytes());
        }
    }
    o
}

/// Encodes `cameras.txt` (round-trip float formatting: `{}` of f64 is exact).
pub fn encode_cameras_txt(cams: &BTreeMap<u32, ColmapCamera>) -> String {
    let mut s = String::from("# Camera list with one line of data per camera:\n");
    s += "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n";
    s += &format!("# Number of cameras: {}\n", cams.len());
    for c in cams.values() {
        s += &format!("{} {} {} {}", c.id, c.model, c.width, c.height);
        for p in &c.params {
            s += &format!(" {p}");
        }
        s.push('\n');
    }
    s
}

/// Encodes `images.txt`.
pub fn encode_images_txt(imgs: &BTreeMap<u32, ColmapImage>) -> String {
    let mut s = String::from("# Image list with two lines of data per image:\n");
    s += "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n";
    s += "#   POINTS2D[] as (X, Y, POINT3D_ID)\n";
    s += &format!("# Number of images: {}\n", imgs.len());
    for i in imgs.values() {
        let [qw, qx, qy, qz] = i.qvec;
        let [tx, ty, tz] = i.tvec;
        s += &format!(
            "{} {qw} {qx} {qy} {qz} {tx} {ty} {tz} {} {}\n",
            i.id, i.camera_id, i.name
        );
        let pts: Vec<String> = i
            .points2d
            .iter()
            .map(|(xy, id)| format!("{} {} {id}", xy[0], xy[1]))
            .collect();
        s += &pts.join(" ");
        s.push('\n');
    }
    s
}

/// Encodes `points3D.txt`.
pub fn encode_points_txt(pts: &[ColmapPoint]) -> String {
    let mut s = String::from("# 3D point list with one line of data per point:\n");
    s += "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n";
    s += &format!("# Number of points: {}\n", pts.len());
    for p in pts {
        let [x, y, z] = p.xyz;
        let [r, g, b] = p.rgb;
        s += &format!("{} {x} {y} {z} {r} {g} {b} {}", p.id, p.error);
        for (im, idx) in &p.track {
            s += &format!(" {im} {idx}");
        }
        s.push('\n');
    }
    s
}

impl ColmapModel {
    /// Checks cross references: every image's camera exists, every track's image exists,
    /// every 2D point index in a track is in range.
    pub fn validate(&self) -> std::result::Result<(), String> {
        for i in self.images.values() {
            if !self.cameras.contains_key(&i.camera_id) {
                return Err(format!(
                    "image {} refers to missing camera {}",
                    i.name, i.camera_id
                ));
            }
        }
        for p in &self.points {
            for &(im, idx) in &p.track {
                match self.images.get(&im) {
                    None => return Err(format!("point {} tracks missing image {im}", p.id)),
                    Some(i) if !i.points2d.is_empty() && idx as usize >= i.points2d.len() => {
                        return Err(format!(
                            "point {} tracks 2D point {idx} of image {im}, which has {}",
                            p.id,
                            i.points2d.len()
                        ))
                    }
                    _ => {}
                }
            }
        }
        Ok(())
    }

    /// Writes the model into `dir` as `.bin` (or `.txt` when `text`), atomically per file.
    pub fn write(&self, dir: impl AsRef<Path>, text: bool) -> Result<()> {
        let d = dir.as_ref();
        if text {
            write_atomic(
                d.join("cameras.txt"),
                encode_cameras_txt(&self.cameras).as_bytes(),
            )?;
            write_atomic(
                d.join("images.txt"),
                encode_images_txt(&self.images).as_bytes(),
            )?;
            write_atomic(
                d.join("points3D.txt"),
                encode_points_txt(&self.points).as_bytes(),
            )?;
        } else {
            write_atomic(d.join("cameras.bin"), &encode_cameras_bin(&self.cameras)?)?;
            write_atomic(d.join("images.bin"), &encode_images_bin(&self.images))?;
            write_atomic(d.join("points3D.bin"), &encode_points_bin(&self.points))?;
        }
        Ok(())
    }

    /// Converts to pinhole [`Camera`]s, one per image, sorted by image name, named by the
    /// image's file stem. Distorted models with non-zero coefficients are rejected (see
    /// [`ColmapModel::to_cameras_with_distortion`], which `fit` uses to undistort on load).
    pub fn to_cameras(&self) -> Result<Vec<Camera>> {
        let cams = self.to_cameras_with_distortion()?;
        let mut out = Vec::with_capacity(cams.len());
        for (c, d) in cams {
            if !d.is_identity() {
                let img = self.images.values().find(|i| image_stem(&i.name) == c.name);
                let cam = img.and_then(|i| self.cameras.get(&i.camera_id));
                return Err(Error::invalid(format!(
                    "camera {} uses the {} model with non-zero distortion; only `fit` \
                     undistorts on load: undistort the images first (`colmap image_undistorter`)",
                    cam.map_or(0, |c| c.id),
                    cam.map_or("?", |c| c.model.as_str())
                )));
            }
            out.push(c);
        }
        Ok(out)
    }

    /// Like [`ColmapModel::to_cameras`], but also accepts SIMPLE_RADIAL, RADIAL and OPENCV
    /// cameras: each comes back as its pinhole part (`fx fy cx cy`) with its distortion
    /// coefficients. Other models are rejected.
    pub fn to_cameras_with_distortion(&self) -> Result<Vec<(Camera, Distortion)>> {
        let mut out = Vec::with_capacity(self.images.len());
        for img in self.images.values() {
            let c = self.cameras.get(&img.camera_id).ok_or_else(|| {
                Error::invalid(format!(
                    "image {} refers to missing camera {}",
                    img.name, img.camera_id
                ))
            })?;
            let none = Distortion::default();
            let (fx, fy, cx, cy, dist) = match (c.model.as_str(), c.params.as_slice()) {
                ("PINHOLE", &[fx, fy, cx, cy]) => (fx, fy, cx, cy, none),
                ("SIMPLE_PINHOLE", &[f, cx, cy]) => (f, f, cx, cy, none),
                ("SIMPLE_RADIAL", &[f, cx, cy, k1]) => (f, f, cx, cy, Distortion { k1, ..none }),
                ("RADIAL", &[f, cx, cy, k1, k2]) => (f, f, cx, cy, Distortion { k1, k2, ..none }),
                ("OPENCV", &[fx, fy, cx, cy, k1, k2, p1, p2]) => (
                    fx,
                    fy,
                    cx,
                    cy,
                    Distortion {
                        k1,
                        k2,
                        p1,
                        p2,
                        ..none
                    },
                ),
                (m, _) => {
                    return Err(Error::invalid(format!(
                        "camera {} uses the {m} model; only PINHOLE, SIMPLE_PINHOLE, \
                         SIMPLE_RADIAL, RADIAL and OPENCV are supported: undistort the images \
                         first (`colmap image_undistorter`)",
                        c.id
                    )))
                }
            };
            if img.is_degenerate() {
                return Err(Error::invalid(format!(
                    "image {:?}: zero or non-finite rotation, non-finite translation or empty name",
                    img.name
                )));
            }
            let max = crate::data::safe_io::MAX_IMAGE_DIM;
            let width = u32::try_from(c.width)
                .ok()
                .filter(|&w| w > 0 && w <= max)
                .ok_or_else(|| Error::invalid(format!("camera {}: bad width {}", c.id, c.width)))?;
            let height = u32::try_from(c.height)
                .ok()
                .filter(|&h| h > 0 && h <= max)
                .ok_or_else(|| {
                    Error::invalid(format!("camera {}: bad height {}", c.id, c.height))
                })?;
            // Finite once stored as f32 (1e300 is a finite f64 but an infinite f32).
            let fin32 = |v: f64| (v as f32).is_finite();
            if !(fx > 0.0 && fy > 0.0 && fin32(fx) && fin32(fy)) {
                return Err(Error::invalid(format!(
                    "camera {}: focal lengths must be positive",
                    c.id
                )));
            }
            if !(fin32(cx) && fin32(cy) && dist.is_finite() && img.world_to_camera().is_finite()) {
                return Err(Error::invalid(format!(
                    "camera {}: non-finite parameters",
                    c.id
                )));
            }
            out.push((
                Camera {
                    name: image_stem(&img.name),
                    width,
                    height,
                    fx: fx as f32,
                    fy: fy as f32,
                    cx: cx as f32,
                    cy: cy as f32,
                    world_to_camera: img.world_to_camera(),
                },
                dist,
            ));
        }
        out.sort_by(|a, b| a.0.name.cmp(&b.0.name));
        Ok(out)
    }
}

/// File stem of an image name (`sub/DSC_01.JPG` → `DSC_01`).
pub fn image_stem(name: &str) -> String {
    Path::new(name)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| name.to_string())
}

fn read_part(dir: &Path, stem: &str) -> Result<Option<(PathBuf, Vec<u8>, bool)>> {
    for (ext, text) in [("bin", false), ("txt", true)] {
        let p = dir.join(format!("{stem}.{ext}"));
        // A FIFO or device here is an error, not "absent" (points3D may be absent).
        if crate::data::safe_io::present(&p)? {
            let b = crate::data::safe_io::read_capped(&p, crate::data::safe_io::Cap::Bulk)?;
            return Ok(Some((p, b, text)));
        }
    }
    Ok(None)
}

fn utf8(p: &Path, b: &[u8]) -> Result<String> {
    String::from_utf8(b.to_vec()).map_err(|_| Error::format(p, "not UTF-8 text"))
}

/// True when `dir` holds a COLMAP model (`cameras.bin` or `cameras.txt`).
pub fn is_model_dir(dir: &Path) -> bool {
    dir.join("cameras.bin").is_file() || dir.join("cameras.txt").is_file()
}

/// Reads a COLMAP model from `dir` (each of the three files as `.bin` or, failing that,
/// `.txt`). `points3D` may be absent (an empty point list); cameras and images may not.
pub fn read_model(dir: impl AsRef<Path>) -> Result<ColmapModel> {
    let dir = dir.as_ref();
    let missing = |what: &str| {
        Error::invalid(format!(
            "{}: no {what}.bin or {what}.txt (not a COLMAP sparse model)",
            dir.display()
        ))
    };
    let (p, b, text) = read_part(dir, "cameras")?.ok_or_else(|| missing("cameras"))?;
    let cameras = if text {
        parse_cameras_txt(&utf8(&p, &b)?)
    } else {
        parse_cameras_bin(&b)
    }
    .map_err(|m| Error::format(&p, m))?;
    let (p, b, text) = read_part(dir, "images")?.ok_or_else(|| missing("images"))?;
    let images = if text {
        parse_images_txt(&utf8(&p, &b)?)
    } else {
        parse_images_bin(&b)
    }
    .map_err(|m| Error::format(&p, m))?;
    let points = match read_part(dir, "points3D")? {
        None => Vec::new(),
        Some((p, b, text)) => if text {
            parse_points_txt(&utf8(&p, &b)?)
        } else {
            parse_points_bin(&b)
        }
        .map_err(|m| Error::format(&p, m))?,
    };
    let m = ColmapModel {
        cameras,
        images,
        points,
    };
    m.validate().map_err(|e| Error::format(dir, e))?;
    Ok(m)
}

use crate::error::write_atomic;

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn tiny() -> ColmapModel {
        let mut m = ColmapModel::default();
        m.cameras.insert(
            1,
            ColmapCamera {
                id: 1,
                model: "PINHOLE".into(),
                width: 64,
                height: 48,
                params: vec![50.5, 51.25, 32.0, 24.1],
            },
        );
        m.cameras.insert(
            3,
            ColmapCamera {
                id: 3,
                model: "SIMPLE_PINHOLE".into(),
                width: 32,
                height: 24,
                params: vec![20.0, 16.0, 12.0],
            },
        );
        m.images.insert(
            7,
            ColmapImage {
                id: 7,
                qvec: [0.9, 0.1, -0.3, 0.2],
                tvec: [0.1, -2.0, 3.5],
                camera_id: 1,
                name: "b.png".into(),
                points2d: vec![([1.5, 2.25], 0), ([3.0, 4.0], -1)],
            },
        );
        m.images.insert(
            2,
            ColmapImage {
                id: 2,
                qvec: [1.0, 0.0, 0.0, 0.0],
                tvec: [0.0, 0.0, 1.0],
                camera_id: 3,
                name: "a.jpg".into(),
                points2d: vec![],
            },
        );
        m.points.push(ColmapPoint {
            id: 0,
            xyz: [0.1, 0.2, 0.3],
            rgb: [255, 0, 17],
            error: 0.75,
            track: vec![(7, 0)],
        });
        m
    }

    #[test]
    fn binary_and_text_round_trip() {
        let m = tiny();
        let c = parse_cameras_bin(&encode_cameras_bin(&m.cameras).unwrap()).unwrap();
        let i = parse_images_bin(&encode_images_bin(&m.images)).unwrap();
        let p = parse_points_bin(&encode_points_bin(&m.points)).unwrap();
        assert_eq!(
            (c, i, p),
            (m.cameras.clone(), m.images.clone(), m.points.clone())
        );
        let c = parse_cameras_txt(&encode_cameras_txt(&m.cameras)).unwrap();
        let i = parse_images_txt(&encode_images_txt(&m.images)).unwrap();
        let p = parse_points_txt(&encode_points_txt(&m.points)).unwrap();
        assert_eq!((c, i, p), (m.cameras, m.images, m.points));
    }

    #[test]
    fn cameras_sorted_and_posed() {
        let cams = tiny().to_cameras().unwrap();
        assert_eq!(cams[0].name, "a");
        assert_eq!((cams[0].fx, cams[0].fy, cams[0].cx), (20.0, 20.0, 16.0));
        assert_eq!(cams[1].name, "b");
        // The world→camera rotation must be orthonormal after normalising the quaternion.
        let r = cams[1].rotation();
        let e = (r * r.transpose() - glam::Mat3::IDENTITY).abs_diff_eq(glam::Mat3::ZERO, 1e-6);
        assert!(e);
        assert_eq!(
            cams[1].world_to_camera.w_axis,
            glam::Vec4::new(0.1, -2.0, 3.5, 1.0)
        );
    }

    #[test]
    fn truncations_are_errors() {
        let m = tiny();
        let c = encode_cameras_bin(&m.cameras).unwrap();
        let i = encode_images_bin(&m.images);
        let p = encode_points_bin(&m.points);
        for cut in 0..c.len() {
            assert!(parse_cameras_bin(&c[..cut]).is_err());
        }
        for cut in 0..i.len() {
            assert!(parse_images_bin(&i[..cut]).is_err());
        }
        for cut in 0..p.len() {
            assert!(parse_points_bin(&p[..cut]).is_err());
        }
        // Trailing garbage is an error too.
        let mut c2 = c.clone();
        c2.push(0);
        assert!(parse_cameras_bin(&c2).is_err());
    }

    #[test]
    fn distorted_model_rejected() {
        let mut m = tiny();
        m.cameras.get_mut(&1).unwrap().model = "OPENCV".into();
        m.cameras.get_mut(&1).unwrap().params = vec![1.0; 8];
        let e = m.to_cameras().unwrap_err().to_string();
        assert!(e.contains("image_undistorter"), "{e}");
        let d = m.to_cameras_with_distortion().unwrap();
        let b = d.iter().find(|(c, _)| c.name == "b").unwrap();
        assert_eq!((b.1.k1, b.1.p2), (1.0, 1.0));
        // Zero coefficients are a plain pinhole for every command.
        m.cameras.get_mut(&1).unwrap().params = vec![50.0, 50.0, 32.0, 24.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(m.to_cameras().unwrap().len(), 2);
        m.cameras.get_mut(&1).unwrap().model = "FULL_OPENCV".into();
        m.cameras.get_mut(&1).unwrap().params = vec![1.0; 12];
        assert!(m.to_cameras_with_distortion().is_err());
    }
}
