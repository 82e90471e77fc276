// Tile binning, step 2: each splat writes its (tile, depth key) pair and its index at its
// scanned offset, tiles row-major: exactly the CPU twin's emit order (raster/sort.rs). The
// depth key is the depth-first binner's (include/depth_key.wgsl), so both variants give
// the same lists; this baseline still sorts all 32 low bits, as issue 9 found it.
struct Params {
    n: u32,
    tiles_x: u32,
    tiles_y: u32,
    _pad: u32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> means2d: array<vec2<f32>>;
@group(0) @binding(1) var<storage, read> radii: array<vec2<i32>>;
@group(0) @binding(2) var<storage, read> depths: array<f32>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_hi: array<u32>;
@group(0) @binding(5) var<storage, read_write> keys_lo: array<u32>;
@group(0) @binding(6) var<storage, read_write> ids: array<u32>;

#include "tile_rect.wgsl"
#include "depth_key.wgsl"

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if i >= pc.n {
        return;
    }
    let t = tile_rect(means2d[i], radii[i]);
    let depth = depth_key(depths[i]);
    var at = offsets[i];
    for (var ty = t.z; ty < t.w; ty++) {
        for (var tx = t.x; tx < t.y; tx++) {
            keys_hi[at] = ty * pc.tiles_x + tx;
            keys_lo[at] = depth;
            ids[at] = i;
            at++;
        }
    }
}
