// VJP of scaffold_assemble plus the volume regulariser: from the projection's parameter
// gradients (means, linear scales, raw quaternions) and the compositor's record (colour and
// feature slots) to ∂L/∂offsets, ∂L/∂log-scaling, ∂L/∂cov (the covariance MLP's output),
// ∂L/∂colour and ∂L/∂instance feature (the colour and instance MLPs' outputs).
// Regulariser: reg_scale · Π(scale) for each Gaussian with opacity > 0 (what Scaffold-GS keeps).

#include "scaffold_params.wgsl"

@group(0) @binding(0) var<storage, read> offsets: array<f32>;          // [N][K][3]
@group(0) @binding(1) var<storage, read> log_scaling: array<f32>;      // [N][6]
@group(0) @binding(2) var<storage, read> cov: array<f32>;              // [N][K][7]
@group(0) @binding(3) var<storage, read> opacity: array<f32>;          // [N·K] tanh output
@group(0) @binding(4) var<storage, read> g_means: array<f32>;          // [N·K][3]
@group(0) @binding(5) var<storage, read> g_scales: array<f32>;         // [N·K][3]
@group(0) @binding(6) var<storage, read> g_quats: array<vec4<f32>>;    // [N·K]
@group(0) @binding(7) var<storage, read> record: array<f32>;           // [N·K][grad_stride]
@group(0) @binding(8) var<storage, read_write> d_offsets: array<f32>;  // [N][K][3]
@group(0) @binding(9) var<storage, read_write> d_log_scaling: array<f32>; // [N][6]
@group(0) @binding(10) var<storage, read_write> d_cov: array<f32>;     // [N][K][7]
@group(0) @binding(11) var<storage, read_write> d_color: array<f32>;   // [N·K][3]
@group(0) @binding(12) var<storage, read_write> d_ins: array<f32>;     // [N·K][D]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let a = anchor_index(gid, nwg);
    if a >= pc.n {
        return;
    }
    let s0 = exp(vec3<f32>(log_scaling[a * 6u], log_scaling[a * 6u + 1u], log_scaling[a * 6u + 2u]));
    let s1 = exp(vec3<f32>(log_scaling[a * 6u + 3u], log_scaling[a * 6u + 4u], log_scaling[a * 6u + 5u]));
    var ds0 = vec3<f32>(0.0);
    var ds1 = vec3<f32>(0.0);
    let d = pc.ins_dim;
    for (var k = 0u; k < pc.k; k++) {
        let g = a * pc.k + k;
        let gm = vec3<f32>(g_means[g * 3u], g_means[g * 3u + 1u], g_means[g * 3u + 2u]);
        let o = vec3<f32>(offsets[g * 3u], offsets[g * 3u + 1u], offsets[g * 3u + 2u]);
        let dof = gm * s0;
        d_offsets[g * 3u] = dof.x;
        d_offsets[g * 3u + 1u] = dof.y;
        d_offsets[g * 3u + 2u] = dof.z;
        // ∂/∂log s0 = ∂/∂s0 · s0.
        ds0 += gm * o * s0;
        let c = g * 7u;
        let sg = vec3<f32>(1.0 / (1.0 + exp(-cov[c])), 1.0 / (1.0 + exp(-cov[c + 1u])),
                           1.0 / (1.0 + exp(-cov[c + 2u])));
        let sc = s1 * sg;
        var gs = vec3<f32>(g_scales[g * 3u], g_scales[g * 3u + 1u], g_scales[g * 3u + 2u]);
        if opacity[g] > 0.0 {
            gs += pc.reg_scale * vec3<f32>(sc.y * sc.z, sc.x * sc.z, sc.x * sc.y);
        }
        // scale = s1 · σ(c): ∂/∂c = ∂/∂scale · s1 σ (1 − σ); ∂/∂log s1 = ∂/∂scale · scale.
        let dc = gs * s1 * sg * (vec3<f32>(1.0) - sg);
        ds1 += gs * sc;
        d_cov[c] = dc.x;
        d_cov[c + 1u] = dc.y;
        d_cov[c + 2u] = dc.z;
        let gq = g_quats[g];
        d_cov[c + 3u] = gq.x;
        d_cov[c + 4u] = gq.y;
        d_cov[c + 5u] = gq.z;
        d_cov[c + 6u] = gq.w;
        let r = g * pc.grad_stride + COLOR_SLOT;
        d_color[g * 3u] = record[r];
        d_color[g * 3u + 1u] = record[r + 1u];
        d_color[g * 3u + 2u] = record[r + 2u];
        for (var j = 0u; j < d; j++) {
            d_ins[g * d + j] = record[r + 3u + j];
        }
    }
    d_log_scaling[a * 6u] = ds0.x;
    d_log_scaling[a * 6u + 1u] = ds0.y;
    d_log_scaling[a * 6u + 2u] = ds0.z;
    d_log_scaling[a * 6u + 3u] = ds1.x;
    d_log_scaling[a * 6u + 4u] = ds1.y;
    d_log_scaling[a * 6u + 5u] = ds1.z;
}
