// Neural Gaussians of each anchor (Scaffold-GS): mean = anchor + offset ⊙ s[0..3], linear
// scale = s[3..6] ⊙ sigmoid(cov[0..3]), quaternion = cov[3..7] (unnormalised: the projection
// normalises), instance feature copied into the rasterizer's feature words (f32 bits);
// s = exp(log-scaling). Opacity (tanh) and colour (sigmoid) are the MLP outputs themselves.

#include "scaffold_params.wgsl"

@group(0) @binding(0) var<storage, read> anchors: array<f32>;          // [N][3]
@group(0) @binding(1) var<storage, read> offsets: array<f32>;          // [N][K][3]
@group(0) @binding(2) var<storage, read> log_scaling: array<f32>;      // [N][6]
@group(0) @binding(3) var<storage, read> cov: array<f32>;              // [N][K][7]
@group(0) @binding(4) var<storage, read> ins: array<f32>;              // [N][K][D]
@group(0) @binding(5) var<storage, read_write> means: array<f32>;      // [N·K][3]
@group(0) @binding(6) var<storage, read_write> scales: array<f32>;     // [N·K][3] linear
@group(0) @binding(7) var<storage, read_write> quats: array<vec4<f32>>; // [N·K] wxyz
@group(0) @binding(8) var<storage, read_write> features: array<u32>;   // [N·K][D] f32 bits

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let a = anchor_index(gid, nwg);
    if a >= pc.n {
        return;
    }
    let p = vec3<f32>(anchors[a * 3u], anchors[a * 3u + 1u], anchors[a * 3u + 2u]);
    let s0 = exp(vec3<f32>(log_scaling[a * 6u], log_scaling[a * 6u + 1u], log_scaling[a * 6u + 2u]));
    let s1 = exp(vec3<f32>(log_scaling[a * 6u + 3u], log_scaling[a * 6u + 4u], log_scaling[a * 6u + 5u]));
    let d = pc.ins_dim;
    for (var k = 0u; k < pc.k; k++) {
        let g = a * pc.k + k;
        let o = vec3<f32>(offsets[g * 3u], offsets[g * 3u + 1u], offsets[g * 3u + 2u]);
        let m = p + o * s0;
        means[g * 3u] = m.x;
        means[g * 3u + 1u] = m.y;
        means[g * 3u + 2u] = m.z;
        let c = g * 7u;
        let sc = s1 * vec3<f32>(sigmoid(cov[c]), sigmoid(cov[c + 1u]), sigmoid(cov[c + 2u]));
        scales[g * 3u] = sc.x;
        scales[g * 3u + 1u] = sc.y;
        scales[g * 3u + 2u] = sc.z;
        quats[g] = vec4<f32>(cov[c + 3u], cov[c + 4u], cov[c + 5u], cov[c + 6u]);
        for (var j = 0u; j < d; j++) {
            features[g * d + j] = bitcast<u32>(ins[g * d + j]);
        }
    }
}
