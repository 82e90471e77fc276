// Radix sort, 8-bit-digit variant of sort_count.wgsl (256 keys per run): half the passes;
// measured per device (raster/sort.rs `SortVariant`). Pass 1 of 3: per-run histogram.
// Thread r counts the 8-bit digit (key >> shift) & 255 of its run into
// hist[digit * runs + r]; see sort_count.wgsl for the scheme.
const RUN: u32 = 256u;

struct Params {
    n: u32,
    runs: u32,
    shift: u32,
    use_hi: u32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> keys_hi: array<u32>;
@group(0) @binding(1) var<storage, read> keys_lo: array<u32>;
@group(0) @binding(2) var<storage, read_write> hist: array<u32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = gid.x + gid.y * nwg.x * 64u;
    if r >= pc.runs {
        return;
    }
    var cnt: array<u32, 256>;
    for (var d = 0u; d < 256u; d++) {
        cnt[d] = 0u;
    }
    let start = r * RUN;
    let end = min(start + RUN, pc.n);
    if pc.use_hi != 0u {
        for (var i = start; i < end; i++) {
            let d = (keys_hi[i] >> pc.shift) & 255u;
            cnt[d] += 1u;
        }
    } else {
        for (var i = start; i < end; i++) {
            let d = (keys_lo[i] >> pc.shift) & 255u;
            cnt[d] += 1u;
        }
    }
    for (var d = 0u; d < 256u; d++) {
        hist[d * pc.runs + r] = cnt[d];
    }
}
