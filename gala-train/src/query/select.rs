//! 3D queries: per-Gaussian relevancy → kNN smoothing → selection (the LERF-OVS 3D rules of
//! [`crate::eval::lerf_ovs_3d`]), the protocol scored on a run, and the selection written
//! as files (`<text>.npy`, `<text>.ply`, `<text>.png`).

use std::path::Path;

use gala_formats::Model;
use gala_infer::Mode;

use super::{eval_gaussians, negative_scores, relevancy_given, relevancy_maps, TextTable};
use crate::data::lerf::LabelFrame;
use crate::eval::knn::KdTree;
use crate::eval::lerf_ovs_3d as l3;
use crate::raster::pipeline::GpuRasterizer;
use crate::{Camera, Error, Gaussians, Result};

/// Which Gaussians a per-Gaussian relevancy `r` (`[N]`) selects: kNN smoothing over the
/// [`l3::K`] nearest centres in `tree` (built on `g.means`), min–max → ×2−1 → clip,
/// `> l3::THRESH`. `[N]` flags in `g` order.
pub fn select(tree: &KdTree, g: &Gaussians, r: &[f32]) -> Vec<bool> {
    l3::select(&l3::knn_smooth(tree, &g.means, r, l3::K), l3::THRESH)
}

/// Per-Gaussian relevancy of each phrase in `texts` (`[N]` each, `g` order): the head on
/// every Gaussian's own feature, once, then scored per phrase.
pub fn gaussian_relevancy(
    m: &Model<'_>,
    g: &Gaussians,
    phrases: &[String],
    table: &TextTable,
    negatives: &[f32],
    mode: Mode,
) -> Result<Vec<Vec<f32>>> {
    let texts: Vec<&[f32]> = phrases
        .iter()
        .map(|p| table.require(p))
        .collect::<Result<_>>()?;
    let r = eval_gaussians(m, g, mode)?;
    relevancy_maps(mode, &r, &texts, negatives)
}

/// The GPU rasterizer as the protocol's alpha renderer (uploads each subset).
pub fn gpu_alpha(gpu: &mut GpuRasterizer, sub: &Gaussians, cam: &Camera) -> Result<Vec<f32>> {
    let scene = gpu.upload(sub)?;
    Ok(gpu.render(&scene, cam, [0.0; 3])?.alpha)
}

/// LERF-OVS 3D on labelled frames: the head on every Gaussian's own feature (in `mode`),
/// scored against each category's embedding in `table`, selections rendered by the GPU
/// rasterizer `gpu`. `cams` are matched to label stems by name.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_3d(
    gpu: &mut GpuRasterizer,
    g: &Gaussians,
    m: &Model<'_>,
    table: &TextTable,
    negatives: &[f32],
    cams: &[Camera],
    labels: &[(String, LabelFrame)],
    mode: Mode,
) -> Result<l3::Metrics3d> {
    let r = eval_gaussians(m, g, mode)?;
    // The negatives' half of the relevancy once for every category.
    let neg = negative_scores(mode, &r, negatives)?;
    let scores =
        |cat: &str| -> Result<Vec<f32>> { relevancy_given(mode, &r, table.require(cat)?, &neg) };
    let gpu = std::cell::RefCell::new(gpu);
    let render = |sub: &Gaussians, cam: &Camera| -> Result<Vec<f32>> {
        gpu_alpha(&mut gpu.borrow_mut(), sub, cam)
    };
    l3::evaluate(g, cams, labels, scores, &render)
}

/// Writes one 3D query into `dir`: `<text>.npy` (the raw relevancy `r`, `[N]` f32 in `g`
/// order), `<text>.ply` (the selected Gaussians, standard 3DGS layout) and, with a camera,
/// `<text>.png` (the selection alone rendered over `background`). File names come from
/// [`crate::data::names::path_inside`]. Returns the number of Gaussians selected.
pub fn write_selection(
    dir: &Path,
    text: &str,
    g: &Gaussians,
    r: &[f32],
    keep: &[bool],
    render: Option<(&mut GpuRasterizer, &Camera)>,
    background: [f32; 3],
) -> Result<usize> {
    use crate::data::names::path_inside;
    if r.len() != g.len() || keep.len() != g.len() {
        return Err(Error::invalid(
            "a 3D selection does not match its Gaussians",
        ));
    }
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    crate::data::npy::write_npy(path_inside(dir, text, ".npy")?, &[g.len()], r)?;
    let sel = l3::subset(g, keep);
    crate::data::ply::write_ply(path_inside(dir, text, ".ply")?, &sel)?;
    if let Some((gpu, cam)) = render {
        let rgb = if sel.is_empty() {
            background.repeat(cam.width as usize * cam.height as usize)
        } else {
            let scene = gpu.upload(&sel)?;
            gpu.render(&scene, cam, background)?.color
        };
        let png = crate::raster::pipeline::encode_png(cam.width, cam.height, &rgb)?;
        crate::error::write_atomic(path_inside(dir, text, ".png")?, &png)?;
    }
    Ok(sel.len())
}
