// Tile binning, step 1: per splat, the number of 16×16 tiles its extent touches
// (raster/sort.rs `record_bin`). counts[n] is set to 0 so an exclusive scan over n + 1
// entries leaves the total number of intersections in counts[n].
struct Params {
    n: u32,
    tiles_x: u32,
    tiles_y: u32,
    _pad: u32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> means2d: array<vec2<f32>>;
@group(0) @binding(1) var<storage, read> radii: array<vec2<i32>>;
@group(0) @binding(2) var<storage, read_write> counts: array<u32>;

#include "tile_rect.wgsl"

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if i == pc.n {
        counts[i] = 0u;
    }
    if i >= pc.n {
        return;
    }
    let t = tile_rect(means2d[i], radii[i]);
    counts[i] = (t.y - t.x) * (t.w - t.z);
}
