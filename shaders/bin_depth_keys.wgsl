// Depth-first binning, step 1 (raster/depth_bin.rs): one sort key per Gaussian, its 24-bit
// depth key (include/depth_key.wgsl), or 2^24 − 1 for a culled one (it sorts last and has
// no tiles), and its index as the value. It also packs each Gaussian's tile rectangle
// (x0 | x1 << 16, y0 | y1 << 16), read in order here, so the tile walks after the sort
// gather one word pair per Gaussian instead of its mean and radii.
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

@group(0) @binding(0) var<storage, read> radii: array<vec2<i32>>;
@group(0) @binding(1) var<storage, read> depths: array<f32>;
@group(0) @binding(2) var<storage, read_write> keys: array<u32>;
@group(0) @binding(3) var<storage, read_write> vals: array<u32>;
@group(0) @binding(4) var<storage, read> means2d: array<vec2<f32>>;
@group(0) @binding(5) var<storage, read_write> rects_by_id: array<vec2<u32>>;

#include "depth_key.wgsl"
#include "tile_rect.wgsl"

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if i >= pc.n {
        return;
    }
    let r = radii[i];
    keys[i] = select(0xffffffu, depth_key(depths[i]), r.x > 0 && r.y > 0);
    vals[i] = i;
    let t = tile_rect(means2d[i], r);
    rects_by_id[i] = vec2<u32>(t.x | (t.y << 16u), t.z | (t.w << 16u));
}
