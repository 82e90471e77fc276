// Fused linear layer y[b][o] = act(b[o] + Σ_i x[b][i]·W[o][i]) (train/ops/mlp.rs; CPU twin
// train::ops::reference::linear_forward). One invocation per output element, 2-D grid.
// W and b live in one flat parameter buffer at pc.w_off / pc.b_off.

#include "linear_common.wgsl"

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read> x: array<f32>;          // [B][in]
@group(0) @binding(2) var<storage, read_write> y: array<f32>;    // [B][out]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= pc.batch * pc.outputs {
        return;
    }
    let b = t / pc.outputs;
    let o = t - b * pc.outputs;
    let xr = b * pc.inputs;
    let wr = pc.w_off + o * pc.inputs;
    var z = params[pc.b_off + o];
    for (var i = 0u; i < pc.inputs; i++) {
        z = fma(x[xr + i], params[wr + i], z);
    }
    y[t] = activate(z, pc.act);
}
