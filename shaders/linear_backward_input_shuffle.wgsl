// Input gradient of the fused linear layer, weights shared by shuffles (train/ops/mlp.rs
// `LinearKernels::Shuffle`; CPU twin train::ops::reference::linear_backward):
// dx[b][i] (+)= Σ_o dy[b][o]·act'(y[b][o])·W[o][i]. One invocation per row b (2-D grid in
// x/y) and block of SB = 8 inputs (workgroup_id.z); lane l loads W[o][i0 + l % SB] and the
// block reads it with subgroupShuffle (see linear_forward_shuffle.wgsl for why).

#include "linear_common.wgsl"

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read> y: array<f32>;          // [B][out], post-activation
@group(0) @binding(2) var<storage, read> dy: array<f32>;         // [B][out]
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;   // [B][in]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) sg_id: u32) {
    let b = gid.x + gid.y * nwg.x * 64u;
    let live = b < pc.batch;
    let i0 = wid.z * SB;
    let li = min(i0 + sg_id % SB, pc.inputs - 1u);
    var acc: array<f32, SB>;
    for (var j = 0u; j < SB; j++) {
        acc[j] = 0.0;
    }
    let yr = min(b, pc.batch - 1u) * pc.outputs;
    for (var o = 0u; o < pc.outputs; o++) {
        let dz = dy[yr + o] * activate_grad(y[yr + o], pc.act);
        let w = params[pc.w_off + o * pc.inputs + li];
        for (var j = 0u; j < SB; j++) {
            acc[j] = fma(dz, subgroupShuffle(w, j), acc[j]);
        }
    }
    if live {
        let xr = b * pc.inputs;
        for (var j = 0u; j < SB; j++) {
            let i = i0 + j;
            if i < pc.inputs {
                if pc.accumulate != 0u {
                    dx[xr + i] = dx[xr + i] + acc[j];
                } else {
                    dx[xr + i] = acc[j];
                }
            }
        }
    }
}
