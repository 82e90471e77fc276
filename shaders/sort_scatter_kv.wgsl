// Radix sort of 32-bit keys with u32 values, pass 3 of 3 (stable scatter): `sort_scatter`
// for one key word (raster/depth_bin.rs sorts Gaussians by depth with it). 4-bit digits,
// 64 keys per run: the layout of `sort_count`, whose histogram (exclusive-scanned) it reads.
const RUN: u32 = 64u;

struct Params {
    n: u32,
    runs: u32,
    shift: u32,
    use_hi: u32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> in_key: array<u32>;
@group(0) @binding(1) var<storage, read> in_val: array<u32>;
@group(0) @binding(2) var<storage, read_write> out_key: array<u32>;
@group(0) @binding(3) var<storage, read_write> out_val: array<u32>;
@group(0) @binding(4) var<storage, read> hist: array<u32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = gid.x + gid.y * nwg.x * 64u;
    if r >= pc.runs {
        return;
    }
    var off: array<u32, 16>;
    for (var d = 0u; d < 16u; d++) {
        off[d] = hist[d * pc.runs + r];
    }
    let start = r * RUN;
    let end = min(start + RUN, pc.n);
    for (var i = start; i < end; i++) {
        let k = in_key[i];
        let d = (k >> pc.shift) & 15u;
        let dst = off[d];
        off[d] = dst + 1u;
        out_key[dst] = k;
        out_val[dst] = in_val[i];
    }
}
