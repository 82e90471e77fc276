// Radix sort, 8-bit-digit variant of sort_scatter.wgsl (256 keys per run): stable scatter.
const RUN: u32 = 256u;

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
    var off: array<u32, 256>;
    for (var d = 0u; d < 256u; d++) {
        off[d] = hist[d * pc.runs + r];
    }
    let start = r * RUN;
    let end = min(start + RUN, pc.n);
    for (var i = start; i < end; i++) {
        let hi = in_hi[i];
        let lo = in_lo[i];
        var d: u32;
        if pc.use_hi != 0u {
            d = (hi >> pc.shift) & 255u;
        } else {
            d = (lo >> pc.shift) & 255u;
        }
        let dst = off[d];
        off[d] = dst + 1u;
        out_hi[dst] = hi;
        out_lo[dst] = lo;
        out_val[dst] = in_val[i];
    }
}
