//! Random initial points inside the visual hull of alpha-masked views: for scenes without
//! SfM points whose images carry alpha (the Blender layout), the region no view sees as
//! transparent. Uniform points in the cameras' whole box (3DGS's random init) put most
//! anchors in empty air, which costs every step until pruning removes them; carving by the
//! masks keeps the same count where the objects can be.
//!
//! A point is *inside* when at least half of the views see it (in front of the camera,
//! inside the image) and every view that sees it has alpha > 0 at its pixel. The quorum
//! drops what no view (or only a few, near their image borders) can carve: alpha masks come
//! from object-centric captures in which the views frame the object.

use crate::rng::Rng;
use crate::Camera;
use glam::Vec3;

/// Cells per axis of the coarse carving grid over the cameras' box.
const GRID: usize = 64;
/// Rejection-sampling attempts per requested point before giving up.
const ATTEMPTS_PER_POINT: usize = 8;

/// One alpha-masked view: its camera and a summed-area table of `alpha > 0`.
struct MaskView<'a> {
    cam: &'a Camera,
    alpha: &'a [f32],
    /// `[(H+1)][(W+1)]` counts of covered pixels above and left of each corner.
    sat: Vec<u32>,
}

impl<'a> MaskView<'a> {
    fn new(cam: &'a Camera, alpha: &'a [f32]) -> Self {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut sat = vec![0u32; (w + 1) * (h + 1)];
        for y in 0..h {
            let mut row = 0u32;
            for x in 0..w {
                row += u32::from(alpha[y * w + x] > 0.0);
                sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + row;
            }
        }
        MaskView { cam, alpha, sat }
    }

    /// What this view says of the sphere (`centre`, `radius`), conservatively: `Carved`
    /// when it is wholly in front of the camera, its image footprint wholly inside the image
    /// with no covered pixel in it; `Unseen` when the footprint misses the image.
    fn sphere(&self, centre: Vec3, radius: f32) -> Seen {
        let (q, u, v) = self.cam.project(centre);
        if q.z <= radius * 1.01 {
            return Seen::Yes;
        }
        let c = self.cam;
        // The projected sphere lies within f·R/(z − R) pixels of the projected centre.
        let (ru, rv) = (
            c.fx * radius / (q.z - radius),
            c.fy * radius / (q.z - radius),
        );
        let (x0, x1) = ((u - ru).floor(), (u + ru).ceil());
        let (y0, y1) = ((v - rv).floor(), (v + rv).ceil());
        let (w, h) = (c.width as f32, c.height as f32);
        if x1 <= 0.0 || y1 <= 0.0 || x0 >= w || y0 >= h {
            return Seen::No;
        }
        if x0 < 0.0 || y0 < 0.0 || x1 > w || y1 > h {
            return Seen::Yes;
        }
        let (x0, x1, y0, y1) = (x0 as usize, x1 as usize, y0 as usize, y1 as usize);
        let s = |x: usize, y: usize| self.sat[y * (c.width as usize + 1) + x];
        if s(x1, y1) + s(x0, y0) > s(x0, y1) + s(x1, y0) {
            Seen::Yes
        } else {
            Seen::Carved
        }
    }

    /// What this view says of point `p`: `Carved` on a transparent pixel.
    fn point(&self, p: Vec3) -> Seen {
        let (q, u, v) = self.cam.project(p);
        let c = self.cam;
        if q.z <= 0.0 || !(u >= 0.0 && v >= 0.0 && u < c.width as f32 && v < c.height as f32) {
            Seen::No
        } else if self.alpha[v as usize * c.width as usize + u as usize] > 0.0 {
            Seen::Yes
        } else {
            Seen::Carved
        }
    }
}

/// One view's verdict on a point or cell.
#[derive(Clone, Copy, PartialEq)]
enum Seen {
    /// Seen on covered pixels (or possibly: cells straddling the image border or camera).
    Yes,
    /// Outside the view's image.
    No,
    /// Seen only on transparent pixels.
    Carved,
}

/// Inside the hull: no view carves it and at least `quorum` views see it.
fn inside(verdicts: impl Iterator<Item = Seen>, quorum: usize) -> bool {
    let mut seen = 0;
    for v in verdicts {
        match v {
            Seen::Carved => return false,
            Seen::Yes => seen += 1,
            Seen::No => {}
        }
    }
    seen >= quorum
}

/// `n` points uniform in the visual hull of `views` (camera, `[H][W]` alpha) within `bounds`
/// (min, max corners), deterministic in `seed`. Fewer than `n` (possibly none) when the
/// hull is too thin for [`ATTEMPTS_PER_POINT`]·n attempts; the caller decides on a fallback.
/// A `64³` grid of cells is carved first (a cell goes when one view sees its bounding
/// sphere only on transparent pixels, or fewer than half of the views see it), then points drawn in the remaining cells are tested
/// exactly against every view.
pub fn visual_hull_points(
    views: &[(&Camera, &[f32])],
    bounds: (Vec3, Vec3),
    n: usize,
    seed: u64,
) -> Vec<[f32; 3]> {
    use rayon::prelude::*;
    let masks: Vec<MaskView> = views
        .iter()
        .filter(|(c, a)| a.len() == c.width as usize * c.height as usize)
        .map(|&(c, a)| MaskView::new(c, a))
        .collect();
    let (lo, hi) = bounds;
    let cell = (hi - lo) / GRID as f32;
    if masks.is_empty() || n == 0 || !cell.is_finite() || cell.min_element() <= 0.0 {
        return Vec::new();
    }
    let radius = 0.5 * cell.length();
    let quorum = masks.len().div_ceil(2);
    let corner = |i: usize| {
        let (x, y, z) = (i % GRID, i / GRID % GRID, i / (GRID * GRID));
        lo + cell * Vec3::new(x as f32, y as f32, z as f32)
    };
    let kept: Vec<usize> = (0..GRID * GRID * GRID)
        .into_par_iter()
        .filter(|&i| {
            let centre = corner(i) + 0.5 * cell;
            inside(masks.iter().map(|m| m.sphere(centre, radius)), quorum)
        })
        .collect();
    if kept.is_empty() {
        return Vec::new();
    }
    let mut rng = Rng::new(seed);
    let mut out = Vec::with_capacity(n);
    for _ in 0..n * ATTEMPTS_PER_POINT {
        if out.len() == n {
            break;
        }
        let c = corner(kept[rng.below(kept.len())]);
        let p = c + cell
            * Vec3::new(
                rng.range(0.0, 1.0),
                rng.range(0.0, 1.0),
                rng.range(0.0, 1.0),
            );
        if inside(masks.iter().map(|m| m.point(p)), quorum) {
            out.push(p.to_array());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{Mat3, Mat4};

    /// A camera at `centre` looking at the origin (OpenCV axes), 64×64, f = 64.
    fn camera(centre: Vec3) -> Camera {
        let z = (-centre).normalize();
        let up = if z.z.abs() > 0.9 { Vec3::Y } else { Vec3::Z };
        let x = z.cross(-up).normalize();
        let y = z.cross(x);
        let r = Mat3::from_cols(x, y, z).transpose();
        let t = -(r * centre);
        Camera {
            name: String::new(),
            width: 64,
            height: 64,
            fx: 64.0,
            fy: 64.0,
            cx: 32.0,
            cy: 32.0,
            world_to_camera: Mat4::from_mat3_translation(r, t),
        }
    }

    /// Alpha of a ball of `radius` at the origin seen by `cam` (1 where the ray hits it).
    fn ball_alpha(cam: &Camera, radius: f32) -> Vec<f32> {
        let c = cam.center();
        let rt = cam.rotation().transpose();
        let mut a = vec![0f32; 64 * 64];
        for y in 0..64 {
            for x in 0..64 {
                let d = (rt
                    * Vec3::new(
                        (x as f32 + 0.5 - 32.0) / 64.0,
                        (y as f32 + 0.5 - 32.0) / 64.0,
                        1.0,
                    ))
                .normalize();
                let b = c.dot(d);
                let disc = b * b - (c.length_squared() - radius * radius);
                a[y * 64 + x] = f32::from(disc >= 0.0);
            }
        }
        a
    }

    /// Views around a ball of radius 0.5: every sampled point lies within the ball's
    /// silhouette cone of every view (the hull), the ball is most of what they fill, and
    /// the ball's interior is never carved.
    #[test]
    fn points_lie_in_the_hull_of_a_ball_and_cover_it() {
        let dirs = [
            Vec3::X,
            -Vec3::X,
            Vec3::Y,
            -Vec3::Y,
            Vec3::Z,
            -Vec3::Z,
            Vec3::new(1.0, 1.0, 1.0).normalize(),
            Vec3::new(-1.0, 1.0, -1.0).normalize(),
        ];
        let cams: Vec<Camera> = dirs.iter().map(|d| camera(*d * 3.0)).collect();
        let alphas: Vec<Vec<f32>> = cams.iter().map(|c| ball_alpha(c, 0.5)).collect();
        let views: Vec<(&Camera, &[f32])> = cams
            .iter()
            .zip(&alphas)
            .map(|(c, a)| (c, a.as_slice()))
            .collect();
        let bounds = (Vec3::splat(-3.0), Vec3::splat(3.0));
        let pts = visual_hull_points(&views, bounds, 4000, 7);
        assert_eq!(pts.len(), 4000, "the ball's hull is wide enough to fill");
        // The hull is the intersection of the silhouette cones of the views that see a
        // point: seen from c, the ball subtends asin(0.5/|c|); a pixel of the mask's edge
        // adds up to 1.5/f radians. Half of the views must see it.
        for p in &pts {
            let p = Vec3::from(*p);
            let mut seen = 0;
            for c in &cams {
                let q = c.world_to_camera.transform_point3(p);
                let (u, v) = (64.0 * q.x / q.z + 32.0, 64.0 * q.y / q.z + 32.0);
                if q.z <= 0.0 || !(0.0..64.0).contains(&u) || !(0.0..64.0).contains(&v) {
                    continue;
                }
                seen += 1;
                let o = c.center();
                let angle = (p - o).angle_between(-o);
                let cone = (0.5 / o.length()).asin() + 1.5 / 64.0;
                assert!(angle <= cone, "{p} is outside the cone of the view at {o}");
            }
            assert!(seen >= 4, "{p} is seen by {seen} of 8 views");
        }
        let inside = pts
            .iter()
            .filter(|p| Vec3::from(**p).length() < 0.5)
            .count() as f32;
        // The ball is most of its hull (the cube around it is < 2× its volume).
        assert!(
            inside / pts.len() as f32 > 0.45,
            "only {inside} points are in the ball"
        );
        assert_eq!(
            pts,
            visual_hull_points(&views, bounds, 4000, 7),
            "deterministic"
        );
        // Points in the ball are all kept: no point of the ball is carved by the grid.
        let ball_cells = visual_hull_points(&views, (Vec3::splat(-0.3), Vec3::splat(0.3)), 500, 1);
        assert_eq!(ball_cells.len(), 500);
    }

    /// Fully transparent views carve everything; views without alpha samples are ignored.
    #[test]
    fn transparent_views_leave_nothing() {
        let cams = [camera(Vec3::X * 3.0), camera(Vec3::Y * 3.0)];
        let zero = vec![0f32; 64 * 64];
        let views: Vec<(&Camera, &[f32])> = cams.iter().map(|c| (c, zero.as_slice())).collect();
        let bounds = (Vec3::splat(-1.0), Vec3::splat(1.0));
        assert!(visual_hull_points(&views, bounds, 100, 0).is_empty());
        let wrong: Vec<(&Camera, &[f32])> = cams.iter().map(|c| (c, &zero[..10])).collect();
        assert!(visual_hull_points(&wrong, bounds, 100, 0).is_empty());
    }
}
