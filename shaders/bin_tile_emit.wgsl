// Depth-first binning, step 3 (raster/depth_bin.rs): the walk of `bin_tile_count` again,
// writing each Gaussian's id at its (tile, chunk) slot of the scanned histogram and bumping
// it. Within a tile, chunks come in order and each chunk in depth order, so every tile's
// list is sorted by (depth, index): exactly the stable (tile, depth) sort of the twin.
// Afterwards hist[t·chunks + chunks − 1] is the end of tile t's list.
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
@group(0) @binding(1) var<storage, read> rects: array<vec2<u32>>;  // from bin_tile_count
@group(0) @binding(2) var<storage, read_write> hist: array<u32>;
@group(0) @binding(3) var<storage, read_write> ids: array<u32>;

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
        let rp = rects[s];
        let t = vec4<u32>(rp.x & 0xffffu, rp.x >> 16u, rp.y & 0xffffu, rp.y >> 16u);
        for (var ty = t.z; ty < t.w; ty++) {
            for (var tx = t.x; tx < t.y; tx++) {
                let at = (ty * pc.tiles_x + tx) * pc.chunks + r;
                let dst = hist[at];
                hist[at] = dst + 1u;
                ids[dst] = g;
            }
        }
    }
}
