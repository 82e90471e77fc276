// Input gradient of the fused linear layer (train/ops/mlp.rs; CPU twin
// train::ops::reference::linear_backward): dx[b][i] (+)= Σ_o dy[b][o]·act'(y[b][o])·W[o][i].
// One invocation per input element, 2-D grid; pc.accumulate adds instead of overwriting.

#include "linear_common.wgsl"

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read> y: array<f32>;          // [B][out], post-activation
@group(0) @binding(2) var<storage, read> dy: array<f32>;         // [B][out]
@group(0) @binding(3) var<storage, read_write> dx: array<f32>;   // [B][in]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= pc.batch * pc.inputs {
        return;
    }
    let b = t / pc.inputs;
    let i = t - b * pc.inputs;
    let yr = b * pc.outputs;
    var acc = 0.0;
    for (var o = 0u; o < pc.outputs; o++) {
        let dz = dy[yr + o] * activate_grad(y[yr + o], pc.act);
        acc = fma(dz, params[pc.w_off + o * pc.inputs + i], acc);
    }
    if pc.accumulate != 0u {
        dx[t] = dx[t] + acc;
    } else {
        dx[t] = acc;
    }
}
