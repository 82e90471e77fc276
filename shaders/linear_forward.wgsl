// Fused linear layer y[b][o] = act(b[o] + Σ_i x[b][i]·W[o][i]) (train/ops/mlp.rs; CPU twin
// train::ops::reference::linear_forward). One invocation per row b (2-D grid in x/y) and
// block of BLK outputs (workgroup_id.z). W and b live in one flat parameter buffer at
// pc.w_off / pc.b_off.

#include "linear_common.wgsl"

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read> x: array<f32>;          // [B][in]
@group(0) @binding(2) var<storage, read_write> y: array<f32>;    // [B][out]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(workgroup_id) wid: vec3<u32>) {
    let b = gid.x + gid.y * nwg.x * 64u;
    if b >= pc.batch {
        return;
    }
    let o0 = wid.z * BLK;
    let last = pc.outputs - 1u;
    var acc: array<f32, BLK>;
    for (var j = 0u; j < BLK; j++) {
        acc[j] = params[pc.b_off + min(o0 + j, last)];
    }
    let xr = b * pc.inputs;
    for (var i = 0u; i < pc.inputs; i++) {
        let xv = x[xr + i];
        for (var j = 0u; j < BLK; j++) {
            // Past the last output: recompute the last one (in bounds), never stored.
            acc[j] = fma(xv, params[pc.w_off + min(o0 + j, last) * pc.inputs + i], acc[j]);
        }
    }
    let yr = b * pc.outputs;
    for (var j = 0u; j < BLK; j++) {
        let o = o0 + j;
        if o < pc.outputs {
            y[yr + o] = activate(acc[j], pc.act);
        }
    }
}
