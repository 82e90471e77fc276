// Code usage of the attention head (train/stage2/gpu.rs; CPU twin: counting argmax P):
// usage[j] += |{b < B : top[b] = j}|, one invocation per code, counted in sample order
// (no atomics).

#include "head_common.wgsl"

@group(0) @binding(0) var<storage, read> top: array<u32>;          // [B] argmax P
@group(0) @binding(1) var<storage, read_write> usage: array<u32>;  // [n_c]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = gid.x + gid.y * nwg.x * 64u;
    if j >= pc.n_c {
        return;
    }
    var c = 0u;
    for (var b = 0u; b < pc.batch; b++) {
        c += select(0u, 1u, top[b] == j);
    }
    usage[j] += c;
}
