// Depth-first binning, step 4 (raster/depth_bin.rs): per tile, [start, end) from the
// histogram as `bin_tile_emit` left it (end of tile t = hist[t·chunks + chunks − 1], its
// start the end of tile t − 1); [0, 0) for an empty tile, as `sort_ranges` writes.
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

@group(0) @binding(0) var<storage, read> hist: array<u32>;
@group(0) @binding(1) var<storage, read_write> ranges: array<vec2<u32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= pc.tiles_x * pc.tiles_y {
        return;
    }
    let end = hist[t * pc.chunks + pc.chunks - 1u];
    var start = 0u;
    if t > 0u {
        start = hist[(t - 1u) * pc.chunks + pc.chunks - 1u];
    }
    ranges[t] = select(vec2<u32>(start, end), vec2<u32>(0u), start == end);
}
