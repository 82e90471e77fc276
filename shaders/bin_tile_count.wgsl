// Depth-first binning, step 2 (raster/depth_bin.rs): thread r walks the depth-sorted
// Gaussians [r·run, (r+1)·run) and counts, per tile t its extent touches, into
// hist[t·chunks + r] (zeroed first; column r is this thread's alone, so no atomics).
// Tile-major, so one exclusive scan of `hist` gives every (tile, chunk) its first slot.
// It also keeps each sorted Gaussian's tile rectangle, so the emit walk reads one word pair
// per Gaussian instead of its mean and radii.
struct Params {
    n: u32,
    tiles_x: u32,
    tiles_y: u32,
    run: u32,
    chunks: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> order: array<u32>;
@group(0) @binding(1) var<storage, read> means2d: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read> radii: array<vec2<i32>>;
@group(0) @binding(3) var<storage, read_write> hist: array<u32>;
// Each sorted Gaussian's tile rectangle, x0 | x1 << 16, y0 | y1 << 16 (for bin_tile_emit).
@group(0) @binding(4) var<storage, read_write> rects: array<vec2<u32>>;

#include "tile_rect.wgsl"

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = gid.x + gid.y * nwg.x * 64u;
    if r >= pc.chunks {
        return;
    }
    let start = r * pc.run;
    let end = min(start + pc.run, pc.n);
    for (var s = start; s < end; s++) {
        let g = order[s];
        let t = tile_rect(means2d[g], radii[g]);
        rects[s] = vec2<u32>(t.x | (t.y << 16u), t.z | (t.w << 16u));
        for (var ty = t.z; ty < t.w; ty++) {
            for (var tx = t.x; tx < t.y; tx++) {
                let at = (ty * pc.tiles_x + tx) * pc.chunks + r;
                hist[at] = hist[at] + 1u;
            }
        }
    }
}
