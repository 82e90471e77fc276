// Fused linear layer y[b][o] = act(b[o] + Σ_i x[b][i]·W[o][i]), weights shared by shuffles
// (train/ops/mlp.rs `LinearKernels::Shuffle`; CPU twin train::ops::reference::linear_forward).
// One invocation per row b (2-D grid in x/y) and block of SB = 8 outputs (workgroup_id.z).
// Lane l loads W[o0 + l % SB][i] and the block's lanes read it with subgroupShuffle(w, j):
// on lavapipe a load at a uniform address costs about what a per-lane load does, while a
// shuffle from a uniform lane is a register extract, so one load serves SB outputs instead
// of one (needs a subgroup of at least SB lanes).

#include "linear_common.wgsl"

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read> x: array<f32>;          // [B][in]
@group(0) @binding(2) var<storage, read_write> y: array<f32>;    // [B][out]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) sg_id: u32) {
    let b = gid.x + gid.y * nwg.x * 64u;
    // Every lane takes part in the shuffles; rows past the batch compute the last row.
    let live = b < pc.batch;
    let o0 = wid.z * SB;
    let lo = min(o0 + sg_id % SB, pc.outputs - 1u);
    let bias = params[pc.b_off + lo];
    var acc: array<f32, SB>;
    for (var j = 0u; j < SB; j++) {
        acc[j] = subgroupShuffle(bias, j);
    }
    let xr = min(b, pc.batch - 1u) * pc.inputs;
    let wr = pc.w_off + lo * pc.inputs;
    for (var i = 0u; i < pc.inputs; i++) {
        let xv = x[xr + i];
        let w = params[wr + i];
        for (var j = 0u; j < SB; j++) {
            acc[j] = fma(xv, subgroupShuffle(w, j), acc[j]);
        }
    }
    if live {
        let yr = b * pc.outputs;
        for (var j = 0u; j < SB; j++) {
            let o = o0 + j;
            if o < pc.outputs {
                y[yr + o] = activate(acc[j], pc.act);
            }
        }
    }
}
