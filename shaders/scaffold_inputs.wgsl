// Decoder input per anchor (Scaffold-GS): [f_g (F), unit view direction (3), distance (1)],
// the direction from the camera centre to the anchor.

#include "scaffold_params.wgsl"

@group(0) @binding(0) var<storage, read> anchors: array<f32>;          // [N][3]
@group(0) @binding(1) var<storage, read> feats: array<f32>;            // [N][F]
@group(0) @binding(2) var<storage, read_write> inputs: array<f32>;     // [N][F + 4]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let a = anchor_index(gid, nwg);
    if a >= pc.n {
        return;
    }
    let f = pc.feat_dim;
    let stride = f + 4u;
    for (var j = 0u; j < f; j++) {
        inputs[a * stride + j] = feats[a * f + j];
    }
    let v = vec3<f32>(anchors[a * 3u], anchors[a * 3u + 1u], anchors[a * 3u + 2u]) - pc.center.xyz;
    let dist = length(v);
    let dir = select(vec3<f32>(0.0), v / dist, dist > 0.0);
    inputs[a * stride + f] = dir.x;
    inputs[a * stride + f + 1u] = dir.y;
    inputs[a * stride + f + 2u] = dir.z;
    inputs[a * stride + f + 3u] = dist;
}
