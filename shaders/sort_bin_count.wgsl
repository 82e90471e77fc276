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

// Tile rectangle [x0, x1) × [y0, y1); the same float ops as the CPU twin (x/16 is exact as
// x·0.0625), clamped to the grid.
fn tile_rect(m: vec2<f32>, r: vec2<i32>) -> vec4<u32> {
    if r.x <= 0 || r.y <= 0 {
        return vec4<u32>(0u);
    }
    let rf = vec2<f32>(r);
    let lo = floor((m - rf) * 0.0625);
    let hi = ceil((m + rf) * 0.0625);
    let gx = f32(pc.tiles_x);
    let gy = f32(pc.tiles_y);
    return vec4<u32>(
        u32(clamp(lo.x, 0.0, gx)),
        u32(clamp(hi.x, 0.0, gx)),
        u32(clamp(lo.y, 0.0, gy)),
        u32(clamp(hi.y, 0.0, gy)),
    );
}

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
