// Depth-first binning, step 2 (raster/depth_bin.rs): thread r walks the depth-sorted
// Gaussians [r·run, (r+1)·run) and counts, per tile t its extent touches, into
// hist[t·chunks + r] (zeroed first; column r is this thread's alone, so no atomics).
// Tile-major, so one exclusive scan of `hist` gives every (tile, chunk) its first slot.
// It reads each Gaussian's packed tile rectangle (from bin_depth_keys) and keeps it in sorted
// order, so the emit walk reads them in order.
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
// Tile rectangles by Gaussian index, x0 | x1 << 16, y0 | y1 << 16 (bin_depth_keys).
@group(0) @binding(1) var<storage, read> rects_by_id: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read_write> hist: array<u32>;
// The same by sorted position (for bin_tile_emit).
@group(0) @binding(3) var<storage, read_write> rects: array<vec2<u32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = gid.x + gid.y * nwg.x * 64u;
    if r >= pc.chunks {
        return;
    }
    let start = r * pc.run;
    let end = min(start + pc.run, pc.n);
    for (var s = start; s < end; s++) {
        let rp = rects_by_id[order[s]];
        rects[s] = rp;
        let t = vec4<u32>(rp.x & 0xffffu, rp.x >> 16u, rp.y & 0xffffu, rp.y >> 16u);
        for (var ty = t.z; ty < t.w; ty++) {
            for (var tx = t.x; tx < t.y; tx++) {
                let at = (ty * pc.tiles_x + tx) * pc.chunks + r;
                hist[at] = hist[at] + 1u;
            }
        }
    }
}
