//! Anchors on the host: initialisation from SfM points (Scaffold-GS's voxelisation) and the
//! per-anchor parameter rows the trainer uploads, edits on growth/pruning, and checkpoints.
//!
//! Per anchor (N rows): position `[3]` (fixed, as in Scaffold-GS), offsets `[K][3]`,
//! geometry feature `f_g [F]`, segmentation feature `f_s [S]`, log-scaling `[6]`
//! (`0..3` scale the offsets, `3..6` the neural Gaussians).

use crate::eval::knn::KdTree;
use crate::raster::points::knn3_mean_distance;
use crate::rng::Rng;
use crate::{Error, Result};
use std::collections::HashSet;

/// Anchor parameters, row-major per anchor.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Anchors {
    /// Neural Gaussians per anchor K.
    pub k: usize,
    /// Geometry feature width F.
    pub feat_dim: usize,
    /// Segmentation feature width S.
    pub seg_dim: usize,
    /// Positions `[N][3]`.
    pub positions: Vec<f32>,
    /// Offsets `[N][K][3]` (in units of `exp(log_scaling[0..3])`).
    pub offsets: Vec<f32>,
    /// Geometry features `[N][F]`.
    pub feats: Vec<f32>,
    /// Segmentation features `[N][S]`.
    pub seg_feats: Vec<f32>,
    /// Log-scaling `[N][6]`.
    pub log_scaling: Vec<f32>,
}

impl Anchors {
    /// Number of anchors N.
    pub fn len(&self) -> usize {
        self.positions.len() / 3
    }
    /// No anchors.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Keeps the anchors at `keep` (old indices, in order).
    pub fn select(&self, keep: &[usize]) -> Anchors {
        let rows = |v: &[f32], w: usize| -> Vec<f32> {
            keep.iter()
                .flat_map(|&i| v[i * w..i * w + w].iter().copied())
                .collect()
        };
        Anchors {
            k: self.k,
            feat_dim: self.feat_dim,
            seg_dim: self.seg_dim,
            positions: rows(&self.positions, 3),
            offsets: rows(&self.offsets, self.k * 3),
            feats: rows(&self.feats, self.feat_dim),
            seg_feats: rows(&self.seg_feats, self.seg_dim),
            log_scaling: rows(&self.log_scaling, 6),
        }
    }

    /// Appends anchors at `positions` with features copied from the anchors `sources` of
    /// `from` (indices into `from`, which may be another set, e.g. before pruning), zero
    /// offsets and isotropic log-scaling `ln(size)`. Sources out of range are skipped.
    pub fn append_from(
        &mut self,
        from: &Anchors,
        positions: &[[f32; 3]],
        sources: &[usize],
        size: f32,
    ) {
        for (p, &s) in positions.iter().zip(sources) {
            if s >= from.len() {
                continue;
            }
            self.positions.extend_from_slice(p);
            self.offsets.extend(std::iter::repeat_n(0.0, self.k * 3));
            self.feats
                .extend_from_slice(&from.feats[s * self.feat_dim..(s + 1) * self.feat_dim]);
            self.seg_feats
                .extend_from_slice(&from.seg_feats[s * self.seg_dim..(s + 1) * self.seg_dim]);
            self.log_scaling.extend(std::iter::repeat_n(size.ln(), 6));
        }
    }

    /// Every value finite.
    pub fn is_finite(&self) -> bool {
        [
            &self.positions,
            &self.offsets,
            &self.feats,
            &self.seg_feats,
            &self.log_scaling,
        ]
        .iter()
        .all(|v| v.iter().all(|x| x.is_finite()))
    }
}

/// Median distance from each point to its nearest other point (Scaffold-GS's default voxel
/// size); exact duplicates are ignored so a repeated point cannot make it zero.
pub fn median_nn_distance(points: &[[f32; 3]]) -> Result<f32> {
    if points.len() < 2 {
        return Err(Error::invalid(
            "at least 2 points are needed to choose a voxel size (pass --voxel)",
        ));
    }
    let tree = KdTree::new(points);
    let mut d: Vec<f32> = points
        .iter()
        .filter_map(|&p| {
            tree.nearest(p, 8, f32::INFINITY)
                .into_iter()
                .map(|(d2, _)| d2)
                .find(|&d2| d2 > 0.0)
                .map(f32::sqrt)
        })
        .collect();
    if d.is_empty() {
        return Err(Error::invalid("all points coincide: pass --voxel"));
    }
    let mid = d.len() / 2;
    d.select_nth_unstable_by(mid, f32::total_cmp);
    Ok(d[mid])
}

/// The voxel grid cell of `p` at cell size `size`.
pub fn voxel_of(p: [f32; 3], size: f32) -> [i64; 3] {
    [
        (p[0] / size).round() as i64,
        (p[1] / size).round() as i64,
        (p[2] / size).round() as i64,
    ]
}

/// Anchors at the centres of the occupied voxels of `points` (cell `voxel`), as
/// Scaffold-GS: zero offsets and geometry features, log-scaling `ln` of the mean distance to
/// the 3 nearest anchors (all six), segmentation features `N(0, 1)` (a zero start would
/// give every anchor the same instance feature and the contrastive loss no gradient).
pub fn init_anchors(
    points: &[[f32; 3]],
    voxel: f32,
    k: usize,
    feat_dim: usize,
    seg_dim: usize,
    seed: u64,
) -> Result<Anchors> {
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(Error::invalid(format!(
            "voxel size must be positive and finite, got {voxel}"
        )));
    }
    let mut seen = HashSet::new();
    let mut pos: Vec<[f32; 3]> = Vec::new();
    for &p in points {
        if !p.iter().all(|v| v.is_finite()) {
            continue;
        }
        let c = voxel_of(p, voxel);
        if seen.insert(c) {
            pos.push([
                c[0] as f32 * voxel,
                c[1] as f32 * voxel,
                c[2] as f32 * voxel,
            ]);
        }
    }
    if pos.is_empty() {
        return Err(Error::invalid("no finite points to place anchors at"));
    }
    let dist = knn3_mean_distance(&pos);
    let mut rng = Rng::fork(seed, 0x5eed_a7c4);
    let n = pos.len();
    Ok(Anchors {
        k,
        feat_dim,
        seg_dim,
        positions: pos.iter().flatten().copied().collect(),
        offsets: vec![0.0; n * k * 3],
        feats: vec![0.0; n * feat_dim],
        seg_feats: (0..n * seg_dim).map(|_| rng.normal()).collect(),
        log_scaling: dist
            .iter()
            .flat_map(|&d| std::iter::repeat_n(d.max(1e-7).ln(), 6))
            .collect(),
    })
}
