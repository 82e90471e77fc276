// VJP of the decoder input: ∂L/∂f_g = Σ over the geometry MLPs of the first F columns of
// their input gradients (the direction and distance depend on the fixed anchor only).

#include "scaffold_params.wgsl"

@group(0) @binding(0) var<storage, read> d_in0: array<f32>;            // [N][F + 4]
@group(0) @binding(1) var<storage, read> d_in1: array<f32>;            // [N][F + 4]
@group(0) @binding(2) var<storage, read> d_in2: array<f32>;            // [N][F + 4]
@group(0) @binding(3) var<storage, read_write> d_feats: array<f32>;    // [N][F]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let a = anchor_index(gid, nwg);
    if a >= pc.n {
        return;
    }
    let f = pc.feat_dim;
    let stride = f + 4u;
    for (var j = 0u; j < f; j++) {
        let i = a * stride + j;
        d_feats[a * f + j] = d_in0[i] + d_in1[i] + d_in2[i];
    }
}
