//! One entry point for cameras: a `transforms.json`, a COLMAP sparse dir, or a scene dir.

use std::path::{Path, PathBuf};

use crate::{Camera, Error, Result};

/// Where a scene's cameras come from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CameraSource {
    /// A COLMAP sparse model directory (holding `cameras.bin` or `cameras.txt`).
    Colmap(PathBuf),
    /// A `transforms.json` file.
    Transforms(PathBuf),
}

/// Resolves `path` to a camera source: a `.json` file; a COLMAP model dir; or a scene dir
/// holding `sparse/0`, `sparse`, `transforms.json` or `transforms_train.json` (tried in
/// that order).
pub fn locate(path: impl AsRef<Path>) -> Result<CameraSource> {
    let p = path.as_ref();
    if p.is_file() {
        if p.extension().is_some_and(|e| e == "json") {
            return Ok(CameraSource::Transforms(p.to_path_buf()));
        }
        return Err(Error::invalid(format!(
            "{}: expected a transforms.json, a COLMAP sparse dir or a scene dir",
            p.display()
        )));
    }
    if !p.is_dir() {
        // Something that is neither (a FIFO, a device) is named as such.
        super::safe_io::check_regular(p)?;
        return Err(Error::invalid(format!(
            "{}: no such file or directory",
            p.display()
        )));
    }
    for d in [p.join("sparse/0"), p.join("sparse"), p.to_path_buf()] {
        if super::colmap::is_model_dir(&d) {
            return Ok(CameraSource::Colmap(d));
        }
    }
    for f in ["transforms.json", "transforms_train.json"] {
        if p.join(f).is_file() {
            return Ok(CameraSource::Transforms(p.join(f)));
        }
    }
    Err(Error::invalid(format!(
        "{}: no cameras found (looked for sparse/0, sparse, cameras.bin/txt, transforms.json)",
        p.display()
    )))
}

/// Loads the cameras of `path` (see [`locate`]) exactly as given — no recentring or
/// rescaling. COLMAP cameras are sorted by image name; `transforms.json` keeps frame order.
/// `Camera::name` is the image's file stem.
pub fn load_cameras(path: impl AsRef<Path>) -> Result<Vec<Camera>> {
    match locate(path)? {
        CameraSource::Colmap(d) => super::colmap::read_model(d)?.to_cameras(),
        CameraSource::Transforms(f) => Ok(super::transforms::read_transforms(f)?
            .into_iter()
            .map(|f| f.camera)
            .collect()),
    }
}
