// Radix sort, pass 3 of 3: stable scatter. Thread r walks its run in order and sends each
// element to hist[digit * runs + r] (exclusive-scanned), bumping its private offset.
const RUN: u32 = 64u;

struct Params {
    n: u32,
    runs: u32,
    shift: u32,
    use_hi: u32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> in_hi: array<u32>;
@group(0) @binding(1) var<storage, read> in_lo: array<u32>;
@group(0) @binding(2) var<storage, read> in_val: array<u32>;
@group(0) @binding(3) var<storage, read_write> out_hi: array<u32>;
@group(0) @binding(4) var<storage, read_write> out_lo: array<u32>;
@group(0) @binding(5) var<storage, read_write> out_val: array<u32>;
@group(0) @binding(6) var<storage, read> hist: array<u32>;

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
        let hi = in_hi[i];
        let lo = in_lo[i];
        var d: u32;
        if pc.use_hi != 0u {
            d = (hi >> pc.shift) & 15u;
        } else {
            d = (lo >> pc.shift) & 15u;
        }
        let dst = off[d];
        off[d] = dst + 1u;
        out_hi[dst] = hi;
        out_lo[dst] = lo;
        out_val[dst] = in_val[i];
    }
}
