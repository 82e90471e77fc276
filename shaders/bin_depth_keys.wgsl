// Depth-first binning, step 1 (raster/depth_bin.rs): one sort key per Gaussian, its 24-bit
// depth key (include/depth_key.wgsl), or 2^24 − 1 for a culled one (it sorts last and has
// no tiles), and its index as the value.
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

#include "depth_key.wgsl"

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if i >= pc.n {
        return;
    }
    let r = radii[i];
    keys[i] = select(0xffffffu, depth_key(depths[i]), r.x > 0 && r.y > 0);
    vals[i] = i;
}
