// Per-tile [start, end) of a list sorted by tile id (raster/sort.rs `record_tile_ranges`).
// `ranges` must be zeroed first: tiles without intersections keep [0, 0).
struct Params {
    n: u32,
    n_tiles: u32,
    _pad0: u32,
    _pad1: u32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> tiles: array<u32>;
@group(0) @binding(1) var<storage, read_write> ranges: array<vec2<u32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if i >= pc.n {
        return;
    }
    let t = tiles[i];
    if t >= pc.n_tiles {
        return;
    }
    if i == 0u || tiles[i - 1u] != t {
        ranges[t].x = i;
    }
    if i + 1u == pc.n || tiles[i + 1u] != t {
        ranges[t].y = i + 1u;
    }
}
