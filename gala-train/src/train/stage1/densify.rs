//! Scaffold-GS anchor growing and pruning, decided on the host from the statistics the
//! GPU accumulated (`decode::record_stats`) over a window of views.
//!
//! Growing, per level `i` of `update_depth`: neural Gaussians whose mean NDC gradient is at
//! least `threshold · (hierarchy/2)^i` and that were drawn often enough become candidates
//! (each kept with probability `1 − 0.5^(i+1)`); their positions are snapped to a grid of
//! cell `voxel · init_factor / hierarchy^i`, and every cell that holds no anchor yet gets
//! a new one (features copied from the candidate's anchor). Pruning: anchors seen in more
//! than `interval · success` views whose mean summed opacity is below `min_opacity`.

use super::anchors::{voxel_of, Anchors};
use crate::rng::Rng;
use std::collections::{HashMap, HashSet};

/// The per-Gaussian screen-space statistic that decides growing.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum GrowStat {
    /// ‖Σ_pixels ∂L/∂mean2d‖ (Scaffold-GS, 3DGS).
    Grad,
    /// ‖Σ_pixels |∂L_pixel/∂mean2d|‖ (AbsGS; gsplat's `absgrad`): large Gaussians whose
    /// pixel gradients cancel (blurry background) still grow.
    Absgrad,
}

/// Growing and pruning thresholds (Scaffold-GS's defaults).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, clap::Args)]
#[serde(default)]
pub struct DensifyParams {
    /// Growing statistic.
    #[arg(long = "grow-stat", value_enum, default_value_t = GrowStat::Grad)]
    pub stat: GrowStat,
    /// Base growing threshold in NDC units (default 2e-4 with `grad` as Scaffold-GS, 8e-4
    /// with `absgrad` as gsplat).
    #[arg(long = "grow-grad")]
    pub grad_threshold: Option<f32>,
    /// Pruning threshold on the mean summed opacity per view.
    #[arg(skip = 0.005f32)]
    pub min_opacity: f32,
    /// Fraction of the window's views a Gaussian/anchor must be seen in.
    #[arg(skip = 0.8f32)]
    pub success_threshold: f32,
    /// Levels of growing.
    #[arg(skip = 3u32)]
    pub update_depth: u32,
    /// Cell size of the coarsest level, in voxels.
    #[arg(skip = 16u32)]
    pub update_init_factor: u32,
    /// Ratio of cell sizes between levels.
    #[arg(skip = 4u32)]
    pub update_hierarchy_factor: u32,
}

impl Default for DensifyParams {
    fn default() -> Self {
        DensifyParams {
            stat: GrowStat::Grad,
            grad_threshold: None,
            min_opacity: 0.005,
            success_threshold: 0.8,
            update_depth: 3,
            update_init_factor: 16,
            update_hierarchy_factor: 4,
        }
    }
}

impl DensifyParams {
    /// The base growing threshold in effect.
    pub fn threshold(&self) -> f32 {
        self.grad_threshold.unwrap_or(match self.stat {
            GrowStat::Grad => 0.0002,
            GrowStat::Absgrad => 0.0008,
        })
    }
    /// The gradient-record slot the statistic reads (`decode::DecodeParams::stats_slot`).
    pub fn record_slot(&self) -> u32 {
        match self.stat {
            GrowStat::Grad => 0,
            GrowStat::Absgrad => super::decode::ABSGRAD_SLOT,
        }
    }
}

/// Host copy of one window's statistics.
#[derive(Clone, Debug, Default)]
pub struct WindowStats {
    /// Σ ‖∂L/∂mean2d‖ per neural Gaussian `[N·K]`.
    pub grad_accum: Vec<f32>,
    /// Views drawn per neural Gaussian `[N·K]`.
    pub grad_count: Vec<f32>,
    /// Σ positive opacity per anchor `[N]`.
    pub opacity_accum: Vec<f32>,
    /// Views in the frustum per anchor `[N]`.
    pub anchor_count: Vec<f32>,
}

/// What one refinement did.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct RefineReport {
    /// Anchors added.
    pub grown: usize,
    /// Anchors removed.
    pub pruned: usize,
    /// Anchors after.
    pub anchors: usize,
}

/// Grows and prunes `anchors` from `stats` gathered over `interval` views. Returns the new
/// anchors and, per new row, the old row it continues (`None` for a grown anchor), so the
/// optimiser state can follow.
pub fn refine(
    anchors: &Anchors,
    stats: &WindowStats,
    voxel: f32,
    interval: u32,
    p: &DensifyParams,
    rng: &mut Rng,
) -> (Anchors, Vec<Option<usize>>, RefineReport) {
    let n = anchors.len();
    let k = anchors.k;
    let min_views = interval as f32 * p.success_threshold;
    // Neural Gaussians' positions (anchor + offset · e^{ls}).
    let gpos = |g: usize| -> [f32; 3] {
        let a = g / k;
        let mut q = [0.0; 3];
        for c in 0..3 {
            q[c] = anchors.positions[a * 3 + c]
                + anchors.offsets[g * 3 + c] * anchors.log_scaling[a * 6 + c].exp();
        }
        q
    };
    let mut new_pos: Vec<[f32; 3]> = Vec::new();
    let mut new_src: Vec<usize> = Vec::new();
    let mut sizes: Vec<f32> = Vec::new();
    for level in 0..p.update_depth {
        let threshold =
            p.threshold() * ((p.update_hierarchy_factor / 2).max(1) as f32).powi(level as i32);
        let size = voxel * p.update_init_factor as f32
            / (p.update_hierarchy_factor as f32).powi(level as i32);
        let size = size.max(voxel * 1e-3);
        let keep_p = 1.0 - 0.5f32.powi(level as i32 + 1);
        let mut occupied: HashSet<[i64; 3]> = (0..n)
            .map(|a| {
                voxel_of(
                    [
                        anchors.positions[a * 3],
                        anchors.positions[a * 3 + 1],
                        anchors.positions[a * 3 + 2],
                    ],
                    size,
                )
            })
            .collect();
        for q in &new_pos {
            occupied.insert(voxel_of(*q, size));
        }
        let mut cells: HashMap<[i64; 3], usize> = HashMap::new();
        let mut order: Vec<[i64; 3]> = Vec::new();
        for g in 0..n * k {
            let count = stats.grad_count[g];
            if count <= min_views * 0.5 {
                continue;
            }
            let grad = stats.grad_accum[g] / count;
            if grad.is_nan() || grad < threshold || !rng.chance(keep_p) {
                continue;
            }
            let q = gpos(g);
            if !q.iter().all(|v| v.is_finite()) {
                continue;
            }
            let c = voxel_of(q, size);
            if occupied.contains(&c) || cells.contains_key(&c) {
                continue;
            }
            cells.insert(c, g / k);
            order.push(c);
        }
        for c in order {
            new_pos.push([c[0] as f32 * size, c[1] as f32 * size, c[2] as f32 * size]);
            new_src.push(cells[&c]);
            sizes.push(size);
        }
    }
    // Prune (only anchors that existed before this refinement).
    let keep: Vec<usize> = (0..n)
        .filter(|&a| {
            let seen = stats.anchor_count[a];
            !(seen > min_views && stats.opacity_accum[a] < p.min_opacity * seen)
        })
        .collect();
    let pruned = n - keep.len();
    let mut out = anchors.select(&keep);
    let mut origin: Vec<Option<usize>> = keep.iter().map(|&a| Some(a)).collect();
    for ((q, &s), &size) in new_pos.iter().zip(&new_src).zip(&sizes) {
        out.append_from(anchors, &[*q], &[s], size);
        origin.push(None);
    }
    let report = RefineReport {
        grown: new_pos.len(),
        pruned,
        anchors: out.len(),
    };
    (out, origin, report)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Anchor 0 is pruned and a Gaussian of anchor 3 grows a new anchor in the same
    /// refinement: the new anchor copies anchor 3's features (indices before pruning).
    #[test]
    fn grown_anchor_copies_its_source_across_pruning() {
        let n = 4;
        let a = Anchors {
            k: 1,
            feat_dim: 1,
            seg_dim: 1,
            positions: (0..n).flat_map(|i| [i as f32, 0.0, 0.0]).collect(),
            offsets: vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.4, 0.0, 0.0],
            feats: vec![10.0, 11.0, 12.0, 13.0],
            seg_feats: vec![20.0, 21.0, 22.0, 23.0],
            log_scaling: vec![0.0; n * 6],
        };
        let stats = WindowStats {
            grad_accum: vec![0.0, 0.0, 0.0, 1.0 * 100.0],
            grad_count: vec![0.0, 0.0, 0.0, 100.0],
            opacity_accum: vec![0.0, 100.0, 100.0, 100.0],
            anchor_count: vec![100.0; n],
        };
        let p = DensifyParams {
            update_depth: 1,
            update_init_factor: 1,
            ..Default::default()
        };
        // Level 0 keeps a candidate with probability 1/2: try seeds until one is kept.
        let (out, origin, rep) = (0..64)
            .map(|s| refine(&a, &stats, 0.1, 100, &p, &mut Rng::new(s)))
            .find(|r| r.2.grown == 1)
            .expect("a seed keeps the candidate");
        assert_eq!(rep.pruned, 1);
        assert_eq!(origin, vec![Some(1), Some(2), Some(3), None]);
        assert_eq!(out.feats, vec![11.0, 12.0, 13.0, 13.0]);
        assert_eq!(out.seg_feats, vec![21.0, 22.0, 23.0, 23.0]);
        assert!((out.positions[9] - 3.4).abs() < 1e-5);
    }
}
