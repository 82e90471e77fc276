//! LERF-OVS 2D protocol exactly as LangSplat's `eval/evaluate_iou_loc.py` computes it.
//!
//! Per labelled frame and per category (in order of first appearance in the label file):
//! 1. GT mask = OR of `cv2.fillPoly` of each object's polygon (points truncated to int32).
//! 2. For each level `l` of the relevancy map `r_l` (`[H,W]`, or `[L,H,W]` for several):
//!    `s_l = 0.5·(box30(r_l) + r_l)` (f32); `o = s_l − min`; `o /= max(o) + 1e-9`;
//!    `o = o·2 − 1`; clip to `[0,1]`; mask `o > 0.4`; 7×7 majority `smooth`; IoU vs GT.
//!    The level whose `s_l` has the largest maximum is chosen; its IoU counts.
//! 3. Localisation: `b_l = box30(r_l)`; the level with the largest `max(b_l)` is chosen;
//!    the query is correct if any pixel attaining that maximum lies inside any of the
//!    category's boxes (inclusive, corners in either order).
//!
//! mIoU = mean IoU over all (frame, query) pairs; mAcc = correct / number of pairs.
//! An empty union (empty GT and empty prediction) gives NaN in the script; it is
//! reported here as IoU 0 and counted in `empty_unions`.

use std::path::Path;

use serde::Serialize;

use super::cv::{box_filter, fill_poly_with, smooth_majority, FillRule, Mask};
use crate::data::lerf::LabelFrame;
use crate::{Error, Result};

/// Protocol name written into the metrics.
pub const PROTOCOL: &str = "lerf-ovs";
/// Version of this implementation's rules (bump when a rule changes).
pub const VERSION: u32 = 1;

/// Mask threshold of the script (`--mask_thresh 0.4`).
pub const MASK_THRESH: f32 = 0.4;
/// Box filter size of the script.
pub const BOX: usize = 30;

/// A relevancy map for one query: `levels` maps of `[h][w]` f32.
#[derive(Clone, Debug, PartialEq)]
pub struct Relevancy {
    /// Width.
    pub w: usize,
    /// Height.
    pub h: usize,
    /// One `[h][w]` map per level.
    pub levels: Vec<Vec<f32>>,
}

/// GT of one category in one frame: the merged mask and every object's box.
#[derive(Clone, Debug, PartialEq)]
pub struct CategoryGt {
    /// Category text.
    pub category: String,
    /// OR of the objects' polygons.
    pub mask: Mask,
    /// `[x1, y1, x2, y2]` per object.
    pub boxes: Vec<[f64; 4]>,
}

/// Rasterises a label file into per-category GT (LangSplat's `eval_gt_lerfdata`) with the
/// default [`FillRule`].
pub fn ground_truth(f: &LabelFrame) -> Vec<CategoryGt> {
    ground_truth_with(f, FillRule::default())
}

/// [`ground_truth`] with an explicit OpenCV fill rule.
pub fn ground_truth_with(f: &LabelFrame, rule: FillRule) -> Vec<CategoryGt> {
    let (w, h) = (f.info.width as usize, f.info.height as usize);
    let mut out: Vec<CategoryGt> = Vec::new();
    for o in &f.objects {
        // np.asarray(points, dtype=np.int32): truncation toward zero (saturated here).
        let pts: Vec<(i32, i32)> = o
            .segmentation
            .iter()
            .map(|p| (p[0] as i32, p[1] as i32))
            .collect();
        let mut m = Mask::new(w, h);
        fill_poly_with(&mut m, &pts, 1, rule);
        match out.iter_mut().find(|c| c.category == o.category) {
            Some(c) => {
                for (a, b) in c.mask.data.iter_mut().zip(&m.data) {
                    *a |= *b;
                }
                c.boxes.push(o.bbox);
            }
            None => out.push(CategoryGt {
                category: o.category.clone(),
                mask: m,
                boxes: vec![o.bbox],
            }),
        }
    }
    out
}

/// The script's predicted mask for one level, after smoothing, and `max(s)`.
pub fn predicted_mask(raw: &[f32], w: usize, h: usize, thresh: f32) -> (Mask, f32) {
    let (m, score) = thresholded_mask(raw, w, h, thresh);
    (smooth_majority(&m), score)
}

/// The mask before the majority filter: `s = 0.5·(box30 + raw)`, min–max, ×2−1, clip,
/// `> thresh`; and `max(s)`.
pub fn thresholded_mask(raw: &[f32], w: usize, h: usize, thresh: f32) -> (Mask, f32) {
    let avg = box_filter(raw, w, h, BOX);
    let s: Vec<f32> = avg.iter().zip(raw).map(|(a, r)| 0.5f32 * (a + r)).collect();
    let score = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mn = s.iter().copied().fold(f32::INFINITY, f32::min);
    let o: Vec<f32> = s.iter().map(|v| v - mn).collect();
    let mx = o.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let denom = mx + 1e-9f32;
    let mut m = Mask::new(w, h);
    for (d, v) in m.data.iter_mut().zip(&o) {
        let t = (v / denom) * 2.0f32 + (-1.0f32);
        *d = (t.clamp(0.0, 1.0) > thresh) as u8;
    }
    (m, score)
}

/// IoU of two masks (`None` when the union is empty).
pub fn iou(a: &Mask, b: &Mask) -> Option<f64> {
    let (mut i, mut u) = (0u64, 0u64);
    for (x, y) in a.data.iter().zip(&b.data) {
        i += (*x != 0 && *y != 0) as u64;
        u += (*x != 0 || *y != 0) as u64;
    }
    (u > 0).then(|| i as f64 / u as f64)
}

/// Result of one (frame, query) pair.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct QueryResult {
    /// Category text.
    pub category: String,
    /// IoU of the chosen level (0 when the union was empty).
    pub iou: f64,
    /// Level chosen for the IoU (argmax of the smoothed map's maximum).
    pub level: usize,
    /// Whether localisation hit a GT box.
    pub localized: bool,
    /// Level chosen for localisation.
    pub loc_level: usize,
    /// The argmax pixels `[x, y]` of the chosen box-filtered map (at most 16 listed).
    pub argmax: Vec<[usize; 2]>,
}

/// Scores one query against its GT.
pub fn score_query(gt: &CategoryGt, rel: &Relevancy, thresh: f32) -> Result<(QueryResult, bool)> {
    let (w, h) = (rel.w, rel.h);
    if (w, h) != (gt.mask.w, gt.mask.h) {
        return Err(Error::invalid(format!(
            "relevancy for `{}` is {w}×{h} but the label image is {}×{}",
            gt.category, gt.mask.w, gt.mask.h
        )));
    }
    if w < 2 || h < 2 || rel.levels.is_empty() {
        return Err(Error::invalid(
            "relevancy maps must be at least 2×2 with ≥ 1 level",
        ));
    }
    let mut best = (f32::NEG_INFINITY, 0usize, None);
    for (l, r) in rel.levels.iter().enumerate() {
        if r.iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid(format!(
                "relevancy for `{}` holds NaN or infinity",
                gt.category
            )));
        }
        let (m, score) = predicted_mask(r, w, h, thresh);
        let v = iou(&gt.mask, &m);
        // torch.argmax: first maximum wins.
        if score > best.0 || l == 0 {
            best = (score, l, v);
        }
    }
    let empty_union = best.2.is_none();
    let mut loc = (f32::NEG_INFINITY, 0usize, Vec::new());
    for (l, r) in rel.levels.iter().enumerate() {
        let b = box_filter(r, w, h, BOX);
        let mx = b.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        if mx > loc.0 || l == 0 {
            let coords: Vec<[usize; 2]> = b
                .iter()
                .enumerate()
                .filter(|(_, v)| **v == mx)
                .map(|(i, _)| [i % w, i / w])
                .collect();
            loc = (mx, l, coords);
        }
    }
    let hit = gt.boxes.iter().any(|bx| {
        let (x0, x1) = (bx[0].min(bx[2]), bx[0].max(bx[2]));
        let (y0, y1) = (bx[1].min(bx[3]), bx[1].max(bx[3]));
        loc.2.iter().any(|c| {
            let (x, y) = (c[0] as f64, c[1] as f64);
            x >= x0 && x <= x1 && y >= y0 && y <= y1
        })
    });
    Ok((
        QueryResult {
            category: gt.category.clone(),
            iou: best.2.unwrap_or(0.0),
            level: best.1,
            localized: hit,
            loc_level: loc.1,
            argmax: loc.2.into_iter().take(16).collect(),
        },
        empty_union,
    ))
}

/// Per-frame results.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrameResult {
    /// Label file stem, e.g. `frame_00001`.
    pub frame: String,
    /// One entry per category of the frame.
    pub queries: Vec<QueryResult>,
}

/// The metrics file.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Metrics {
    /// Always `"lerf-ovs"`.
    pub protocol: String,
    /// [`VERSION`].
    pub version: u32,
    /// Mean IoU over (frame, query) pairs, fraction.
    pub miou: f64,
    /// Localisation accuracy, fraction.
    pub macc: f64,
    /// Number of (frame, query) pairs.
    pub num_queries: usize,
    /// Pairs whose union was empty (NaN in the script, 0 here).
    pub empty_unions: usize,
    /// Mask threshold used.
    pub mask_thresh: f32,
    /// OpenCV `fillPoly` rule reproduced for the GT (`"4.7"` or `"4.8"`).
    pub opencv_fill: String,
    /// Per-frame entries.
    pub frames: Vec<FrameResult>,
}

/// Evaluates labelled frames given a relevancy source `rel(frame_stem, category)`, with
/// the default [`FillRule`].
pub fn evaluate(
    labels: &[(String, LabelFrame)],
    thresh: f32,
    rel: impl FnMut(&str, &str) -> Result<Relevancy>,
) -> Result<Metrics> {
    evaluate_with(labels, thresh, FillRule::default(), rel)
}

/// [`evaluate`] with an explicit OpenCV fill rule for the GT polygons.
pub fn evaluate_with(
    labels: &[(String, LabelFrame)],
    thresh: f32,
    rule: FillRule,
    mut rel: impl FnMut(&str, &str) -> Result<Relevancy>,
) -> Result<Metrics> {
    let mut frames = Vec::new();
    let (mut sum, mut n, mut acc, mut empty) = (0.0, 0usize, 0usize, 0usize);
    for (stem, f) in labels {
        let mut qs = Vec::new();
        for gt in ground_truth_with(f, rule) {
            let r = rel(stem, &gt.category)?;
            let (q, e) = score_query(&gt, &r, thresh)?;
            sum += q.iou;
            n += 1;
            acc += q.localized as usize;
            empty += e as usize;
            qs.push(q);
        }
        frames.push(FrameResult {
            frame: stem.clone(),
            queries: qs,
        });
    }
    if n == 0 {
        return Err(Error::invalid("no labelled queries to evaluate"));
    }
    Ok(Metrics {
        protocol: PROTOCOL.into(),
        version: VERSION,
        miou: sum / n as f64,
        macc: acc as f64 / n as f64,
        num_queries: n,
        empty_unions: empty,
        mask_thresh: thresh,
        opencv_fill: if rule == FillRule::OpenCv47 {
            "4.7"
        } else {
            "4.8"
        }
        .into(),
        frames,
    })
}

/// Loads `dir/<frame>/<category>.npy` (`[H,W]` or `[L,H,W]`, any float dtype); the
/// frame and category become file names through [`crate::data::names::file_name_for`],
/// so a category such as `../../leak` can never reach outside `dir`.
pub fn load_relevancy(dir: &Path, frame: &str, category: &str) -> Result<Relevancy> {
    use crate::data::names::path_inside;
    let p = path_inside(&path_inside(dir, frame, "")?, category, ".npy")?;
    let a = crate::data::npy::read_npy(&p)?;
    let (l, h, w) = match a.shape.as_slice() {
        &[h, w] => (1, h, w),
        &[l, h, w] => (l, h, w),
        s => {
            return Err(Error::format(
                &p,
                format!("relevancy must be [H,W] or [L,H,W], found {s:?}"),
            ))
        }
    };
    let data = a.to_f32();
    if data.len() != l * h * w || l == 0 {
        return Err(Error::format(&p, "relevancy array is empty or mis-sized"));
    }
    Ok(Relevancy {
        w,
        h,
        levels: data.chunks(h * w).map(|c| c.to_vec()).collect(),
    })
}
