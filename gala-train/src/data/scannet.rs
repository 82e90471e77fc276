//! ScanNet labelled point clouds (`<scene>_vh_clean_2.labels.ply`: vertices with `x y z`
//! and a `label` property holding NYU40 ids, 0 = unlabelled), read and written.

use std::path::Path;

use super::ply::parse_element;
use crate::{Error, Result};

/// A labelled point cloud.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LabelledPoints {
    /// Positions, `[N][3]`.
    pub points: Vec<[f32; 3]>,
    /// Colours, `[N][3]` 8-bit (zeros when the file has none).
    pub colors: Vec<[u8; 3]>,
    /// Label per point (NYU40 id for ScanNet, 0 = unlabelled).
    pub labels: Vec<u32>,
}

/// Decodes a labelled PLY in memory (any PLY encoding; faces may follow).
pub fn parse_labelled_ply(bytes: &[u8], path: &Path) -> Result<LabelledPoints> {
    let t = parse_element(bytes, "vertex").map_err(|m| Error::format(path, m))?;
    let col = |n: &str| {
        t.column(n)
            .ok_or_else(|| Error::format(path, format!("vertex property `{n}` is missing")))
    };
    let (x, y, z, l) = (col("x")?, col("y")?, col("z")?, col("label")?);
    let rgb = [t.column("red"), t.column("green"), t.column("blue")];
    let w = t.names.len();
    let mut out = LabelledPoints::default();
    for r in t.data.chunks_exact(w) {
        let lab = r[l];
        if !(lab >= 0.0 && lab.fract() == 0.0 && lab < 16_777_216.0) {
            return Err(Error::format(path, format!("bad label {lab}")));
        }
        out.points.push([r[x], r[y], r[z]]);
        out.labels.push(lab as u32);
        out.colors
            .push(rgb.map(|c| c.map_or(0, |c| r[c].clamp(0.0, 255.0) as u8)));
    }
    Ok(out)
}

/// Reads a labelled PLY.
pub fn read_labelled_ply(path: impl AsRef<Path>) -> Result<LabelledPoints> {
    let path = path.as_ref();
    let b = crate::data::safe_io::read_capped(path, crate::data::safe_io::Cap::Bulk)?;
    parse_labelled_ply(&b, path)
}

/// Writes points in ScanNet's vertex layout (`float x y z`, `uchar red green blue alpha`,
/// `ushort label`), binary little endian, no faces.
pub fn write_labelled_ply(path: impl AsRef<Path>, p: &LabelledPoints) -> Result<()> {
    let n = p.points.len();
    if p.labels.len() != n || p.colors.len() != n {
        return Err(Error::invalid("labelled points: arrays disagree in length"));
    }
    if p.labels.iter().any(|&l| l > u16::MAX as u32) {
        return Err(Error::invalid("labels must fit in ushort"));
    }
    let mut o = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n\
         property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
         property uchar blue\nproperty uchar alpha\nproperty ushort label\nend_header\n"
    )
    .into_bytes();
    for i in 0..n {
        for v in p.points[i] {
            o.extend_from_slice(&v.to_le_bytes());
        }
        o.extend_from_slice(&p.colors[i]);
        o.push(255);
        o.extend_from_slice(&(p.labels[i] as u16).to_le_bytes());
    }
    crate::error::write_atomic(path, &o)
}
