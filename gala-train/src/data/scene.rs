//! A scene directory as a whole: cameras with their image files (optionally the
//! `images_N` downscaled copies), the SfM points, and what language features and labels
//! are present. `gala-train scene info` prints [`SceneInfo`].

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::cameras::{locate, CameraSource};
use super::images::{find_image, image_size, images_dir};
use crate::{Camera, Error, Result};

/// One view: its camera and its image file.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneView {
    /// Camera, at the resolution of `image` when one was found.
    pub camera: Camera,
    /// The image file, when found.
    pub image: Option<PathBuf>,
}

/// The scene root for a camera source (the folder holding `images/`).
pub fn scene_root(src: &CameraSource) -> PathBuf {
    match src {
        CameraSource::Colmap(d) => {
            let mut r = d.as_path();
            // `<root>/sparse/0` or `<root>/sparse`.
            if r.file_name()
                .is_some_and(|n| n.to_string_lossy().parse::<u32>().is_ok())
            {
                r = r.parent().unwrap_or(r);
            }
            if r.file_name().is_some_and(|n| n == "sparse") {
                r = r.parent().unwrap_or(r);
            }
            r.to_path_buf()
        }
        CameraSource::Transforms(f) => f.parent().unwrap_or(Path::new(".")).to_path_buf(),
    }
}

/// The image file of a `transforms.json` frame at a downscale factor: the file itself
/// for 1; for 2, 4, 8 nerfstudio's layout, `<root>/images/x.png` → `<root>/images_N/x.png`
/// (any extension). `None` when that file does not exist.
pub fn transforms_image(root: &Path, image_path: &Path, images_scale: u32) -> Option<PathBuf> {
    if images_scale <= 1 {
        return image_path.is_file().then(|| image_path.to_path_buf());
    }
    let r = image_path.strip_prefix(root).ok()?;
    let mut comps = r.components();
    let first = comps.next()?;
    let rest: PathBuf = comps.collect();
    if rest.as_os_str().is_empty() {
        return None;
    }
    let first = first.as_os_str().to_string_lossy();
    let d = root.join(format!("{first}_{images_scale}"));
    find_image(&d, &rest.to_string_lossy())
}

/// Loads cameras and locates their images. `images_scale` 1 uses `images/`; 2, 4, 8 use
/// `images_N/`, and each camera is rescaled to the size of its image file (read from the
/// file's header), so intrinsics always match the pixels. With `require_images`, a
/// missing image is an error.
pub fn load_views(
    path: impl AsRef<Path>,
    images_scale: u32,
    require_images: bool,
) -> Result<Vec<SceneView>> {
    if !matches!(images_scale, 1 | 2 | 4 | 8) {
        return Err(Error::invalid("--images-scale must be 1, 2, 4 or 8"));
    }
    let src = locate(&path)?;
    let root = scene_root(&src);
    let named: Vec<(Camera, Option<PathBuf>)> = match &src {
        CameraSource::Colmap(d) => {
            let m = super::colmap::read_model(d)?;
            let cams = m.to_cameras()?;
            let dir = images_dir(&root, images_scale);
            cams.into_iter()
                .map(|c| {
                    let name = m
                        .images
                        .values()
                        .find(|i| super::colmap::image_stem(&i.name) == c.name)
                        .map(|i| i.name.clone())
                        .unwrap_or_default();
                    let img = find_image(&dir, &name);
                    (c, img)
                })
                .collect()
        }
        CameraSource::Transforms(f) => super::transforms::read_transforms(f)?
            .into_iter()
            .map(|fr| {
                let img = transforms_image(&root, &fr.image_path, images_scale);
                (fr.camera, img)
            })
            .collect(),
    };
    let mut out = Vec::with_capacity(named.len());
    for (mut cam, img) in named {
        match &img {
            Some(p) if images_scale > 1 => {
                let (w, h) = image_size(p)?;
                let (sx, sy) = (w as f32 / cam.width as f32, h as f32 / cam.height as f32);
                cam.fx *= sx;
                cam.cx *= sx;
                cam.fy *= sy;
                cam.cy *= sy;
                cam.width = w;
                cam.height = h;
            }
            None if require_images => {
                return Err(Error::invalid(format!(
                    "no image file for camera {} in {}",
                    cam.name,
                    images_dir(&root, images_scale).display()
                )))
            }
            _ => {}
        }
        out.push(SceneView {
            camera: cam,
            image: img,
        });
    }
    Ok(out)
}

/// A camera as `scene info` prints it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CameraInfo {
    /// Camera id.
    pub id: u32,
    /// Model name.
    pub model: String,
    /// Width, pixels.
    pub width: u64,
    /// Height, pixels.
    pub height: u64,
    /// Model parameters.
    pub params: Vec<f64>,
}

/// An image as `scene info` prints it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ImageInfo {
    /// Image file name as recorded.
    pub name: String,
    /// Camera id.
    pub camera_id: u32,
    /// World→camera, 4×4 row-major, OpenCV axes.
    pub world_to_camera: [[f64; 4]; 4],
}

/// What language features were found.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FeaturesInfo {
    /// The folder looked in.
    pub dir: String,
    /// Images with both `<stem>_s.npy` and `<stem>_f.npy`.
    pub found: usize,
    /// Images without them.
    pub missing: usize,
}

/// What LERF-OVS labels were found.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LabelsInfo {
    /// The folder holding `frame_*.json`.
    pub dir: String,
    /// Label file stems.
    pub frames: Vec<String>,
}

/// Everything `scene info` reports.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SceneInfo {
    /// Cameras (intrinsics).
    pub cameras: Vec<CameraInfo>,
    /// Registered images with poses.
    pub images: Vec<ImageInfo>,
    /// Number of SfM points (0 for `transforms.json` scenes).
    pub points: usize,
    /// Language features, when a `language_features/` folder exists.
    pub language_features: Option<FeaturesInfo>,
    /// Labels, when a `label/` folder with `frame_*.json` exists (directly or one level down).
    pub labels: Option<LabelsInfo>,
    /// How many cameras, images and points carry non-finite or degenerate values.
    pub invalid: InvalidCounts,
}

/// Counts of unusable entries (issue 11: readers say how many, never print them silently).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct InvalidCounts {
    /// Cameras whose size is outside 1..=16384 or whose parameters are non-finite.
    pub cameras: usize,
    /// Images with a zero or non-finite rotation, a non-finite translation or no name.
    pub images: usize,
    /// Points with a non-finite position.
    pub points: usize,
}

impl InvalidCounts {
    /// True when nothing is invalid.
    pub fn is_empty(&self) -> bool {
        self.cameras + self.images + self.points == 0
    }
}

fn rows(m: glam::Mat4) -> [[f64; 4]; 4] {
    let c = m.to_cols_array_2d();
    let mut r = [[0f64; 4]; 4];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = c[j][i] as f64;
        }
    }
    r
}

fn frames_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            (n.starts_with("frame_") && n.ends_with(".json"))
                .then(|| n.trim_end_matches(".json").to_string())
        })
        .collect();
    v.sort();
    v
}

/// Gathers [`SceneInfo`] for a scene dir, a COLMAP dir or a `transforms.json`.
pub fn scene_info(path: impl AsRef<Path>) -> Result<SceneInfo> {
    let src = locate(&path)?;
    let root = scene_root(&src);
    let mut invalid = InvalidCounts::default();
    let (cameras, images, points, stems) = match &src {
        CameraSource::Colmap(d) => {
            let m = super::colmap::read_model(d)?;
            let max = super::safe_io::MAX_IMAGE_DIM as u64;
            invalid.cameras = m
                .cameras
                .values()
                .filter(|c| {
                    !(1..=max).contains(&c.width)
                        || !(1..=max).contains(&c.height)
                        || !c.params.iter().all(|v| v.is_finite())
                })
                .count();
            invalid.images = m.images.values().filter(|i| i.is_degenerate()).count();
            invalid.points = m
                .points
                .iter()
                .filter(|p| !p.xyz.iter().all(|v| v.is_finite()))
                .count();
            let cams = m
                .cameras
                .values()
                .map(|c| CameraInfo {
                    id: c.id,
                    model: c.model.clone(),
                    width: c.width,
                    height: c.height,
                    params: c.params.clone(),
                })
                .collect();
            let mut imgs: Vec<ImageInfo> = m
                .images
                .values()
                .map(|i| {
                    let r = i.rotation();
                    let mut w = [[0f64; 4]; 4];
                    for (a, row) in w.iter_mut().enumerate().take(3) {
                        for (b, v) in row.iter_mut().enumerate().take(3) {
                            *v = r.col(b)[a];
                        }
                        row[3] = i.tvec[a];
                    }
                    w[3][3] = 1.0;
                    ImageInfo {
                        name: i.name.clone(),
                        camera_id: i.camera_id,
                        world_to_camera: w,
                    }
                })
                .collect();
            imgs.sort_by(|a, b| a.name.cmp(&b.name));
            let stems = imgs
                .iter()
                .map(|i| super::colmap::image_stem(&i.name))
                .collect::<Vec<_>>();
            (cams, imgs, m.points.len(), stems)
        }
        CameraSource::Transforms(f) => {
            let frames = super::transforms::read_transforms(f)?;
            let mut cams = Vec::new();
            let mut imgs = Vec::new();
            let mut stems = Vec::new();
            for (i, fr) in frames.iter().enumerate() {
                let c = &fr.camera;
                cams.push(CameraInfo {
                    id: i as u32 + 1,
                    model: "PINHOLE".into(),
                    width: c.width as u64,
                    height: c.height as u64,
                    params: vec![c.fx as f64, c.fy as f64, c.cx as f64, c.cy as f64],
                });
                let name = fr
                    .image_path
                    .strip_prefix(&root)
                    .unwrap_or(&fr.image_path)
                    .to_string_lossy()
                    .into_owned();
                imgs.push(ImageInfo {
                    name,
                    camera_id: i as u32 + 1,
                    world_to_camera: rows(c.world_to_camera),
                });
                stems.push(c.name.clone());
            }
            (cams, imgs, 0, stems)
        }
    };
    let lf_dir = root.join("language_features");
    let language_features = lf_dir.is_dir().then(|| {
        let found = stems
            .iter()
            .filter(|s| {
                let (a, b) = super::langsplat::paths(&lf_dir, s);
                a.is_file() && b.is_file()
            })
            .count();
        FeaturesInfo {
            dir: lf_dir.display().to_string(),
            found,
            missing: stems.len() - found,
        }
    });
    let label_dir = root.join("label");
    let labels = if frames_in(&label_dir).is_empty() {
        // LERF-OVS nests one folder per scene: label/<scene>/frame_*.json.
        std::fs::read_dir(&label_dir)
            .into_iter()
            .flatten()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .map(|p| (frames_in(&p), p))
            .find(|(f, _)| !f.is_empty())
            .map(|(frames, p)| LabelsInfo {
                dir: p.display().to_string(),
                frames,
            })
    } else {
        Some(LabelsInfo {
            dir: label_dir.display().to_string(),
            frames: frames_in(&label_dir),
        })
    };
    Ok(SceneInfo {
        cameras,
        images,
        points,
        language_features,
        labels,
        invalid,
    })
}
