//! LERF-OVS label files (`label/<scene>/frame_XXXXX.json`, labelme-like):
//! `info{name,width,height}` and `objects[{category, segmentation:[[x,y],…], bbox:[x1,y1,x2,y2]}]`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The `info` block of a label file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelInfo {
    /// Image file name, e.g. `frame_00001.jpg`.
    pub name: String,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

/// One labelled object.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelObject {
    /// Query text (objects sharing it are OR-merged).
    pub category: String,
    /// Polygon vertices `[x, y]` in pixels.
    pub segmentation: Vec<[f64; 2]>,
    /// Box `[x1, y1, x2, y2]` in pixels (corners in either order).
    #[serde(deserialize_with = "flat_box")]
    pub bbox: [f64; 4],
}

fn flat_box<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<[f64; 4], D::Error> {
    // LangSplat reshapes the box with `reshape(-1)`, so `[[x1,y1],[x2,y2]]` is accepted too.
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum B {
        Flat([f64; 4]),
        Nested([[f64; 2]; 2]),
    }
    Ok(match B::deserialize(d)? {
        B::Flat(b) => b,
        B::Nested([[a, b], [c, e]]) => [a, b, c, e],
    })
}

/// One label file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelFrame {
    /// Image name and size.
    pub info: LabelInfo,
    /// Labelled objects in file order.
    pub objects: Vec<LabelObject>,
}

impl LabelFrame {
    /// Categories in order of first appearance (the query order of LangSplat's script).
    pub fn categories(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for o in &self.objects {
            if !out.contains(&o.category) {
                out.push(o.category.clone());
            }
        }
        out
    }
}

/// Parses one label file's JSON; `path` names it in errors.
pub fn parse_label(text: &str, path: &Path) -> Result<LabelFrame> {
    let f: LabelFrame = serde_json::from_str(text)
        .map_err(|e| Error::format(path, format!("bad LERF label JSON: {e}")))?;
    crate::data::safe_io::check_image_size(f.info.width as u64, f.info.height as u64)
        .map_err(|m| Error::format(path, format!("label {m}")))?;
    for o in &f.objects {
        if o.segmentation
            .iter()
            .flatten()
            .chain(&o.bbox)
            .any(|v| !v.is_finite())
        {
            return Err(Error::format(path, "non-finite coordinate"));
        }
    }
    Ok(f)
}

/// Reads one label file.
pub fn read_label(path: impl AsRef<Path>) -> Result<LabelFrame> {
    let path = path.as_ref();
    let t = crate::data::safe_io::read_text_capped(path, crate::data::safe_io::Cap::Json)?;
    parse_label(&t, path)
}

/// Reads every `frame_*.json` in `dir`, sorted by file name (as LangSplat's `glob` + `sorted`),
/// returning `(file stem, frame)` pairs.
pub fn read_label_dir(dir: impl AsRef<Path>) -> Result<Vec<(String, LabelFrame)>> {
    let dir = dir.as_ref();
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut paths: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            n.starts_with("frame_") && n.ends_with(".json")
        })
        .collect();
    paths.sort();
    if paths.is_empty() {
        return Err(Error::invalid(format!(
            "{}: no frame_*.json label files",
            dir.display()
        )));
    }
    paths
        .iter()
        .map(|p| {
            let stem = p
                .file_stem()
                .unwrap_or_default()
                .to_string_lossy()
                .into_owned();
            Ok((stem, read_label(p)?))
        })
        .collect()
}

/// Writes a label file (pretty JSON, atomically).
pub fn write_label(path: impl AsRef<Path>, f: &LabelFrame) -> Result<()> {
    let s = serde_json::to_string_pretty(f).map_err(|e| Error::invalid(e.to_string()))?;
    crate::error::write_atomic(path, s.as_bytes())
}
