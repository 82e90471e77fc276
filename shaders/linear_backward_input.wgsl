// Input gradient of the fused linear layer (train/ops/mlp.rs; CPU twin
// train::ops::reference::linear_backward): dx[b][i] (+)= Σ_o dy[b][o]·act'(y[b][o])·W[o][i].
// One invocation per row b (2-D grid in x/y) and block of BLK inputs (workgroup_id.z);
// pc.accumulate adds instead of overwriting.

#include "linear_common.wgsl"

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read> y: array<f32>;          // [B][out], post-activation
@group(0) @binding(2) var<storage, read> dy: array<f32>;         // [B][out]
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;   // [B][in]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(workgroup_id) wid: vec3<u32>) {
    let b = gid.x + gid.y * nwg.x * 64u;
    if b >= pc.batch {
        return;
    }
    let i0 = wid.z * BLK;
    let last = pc.inputs - 1u;
    var acc: array<f32, BLK>;
    for (var j = 0u; j < BLK; j++) {
        acc[j] = 0.0;
    }
    let yr = b * pc.outputs;
    for (var o = 0u; o < pc.outputs; o++) {
        let dz = dy[yr + o] * activate_grad(y[yr + o], pc.act);
        let wr = pc.w_off + o * pc.inputs;
        for (var j = 0u; j < BLK; j++) {
            acc[j] = fma(dz, params[wr + min(i0 + j, last)], acc[j]);
        }
    }
    let xr = b * pc.inputs;
    for (var j = 0u; j < BLK; j++) {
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
