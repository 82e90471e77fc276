// Backward of head_attention.wgsl per sample (train/stage2/gpu.rs; CPU twin
// train::head, attention_backward), one invocation per sample b, given da = ∂L/∂a:
//   dP_j = da·V_j + λ_ent/B · (−(ln P_j + 1))           (not for the MLP-only variant)
//   ds_j = P_j (dP_j − Σ_k P_k dP_k) / √d               → ds [B][n_c] (dK = Σ_b ds_bᵀ q_b)
//   dq   = da (with the residual) + Σ_j ds_j K_j         → dq [B][d] (LN_q affine gradients)
//   dz_q = LN_q backward of dq                           → dzq [B][d] (dW_q, db_q)
// The batch reductions (dK, dV, dW_q, db_q, LN_q affine) run afterwards as fixed-order
// two-pass sums (linear_backward_weight.wgsl, head_affine_grad.wgsl): no atomics.

#include "head_common.wgsl"

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read> codes: array<f32>;
@group(0) @binding(2) var<storage, read> q_hat: array<f32>;       // [B][d]
@group(0) @binding(3) var<storage, read> scal: array<f32>;        // [B][2]: 1/σ_q, entropy
@group(0) @binding(4) var<storage, read> probs: array<f32>;       // [B][n_c]
@group(0) @binding(5) var<storage, read> da: array<f32>;          // [B][d]
@group(0) @binding(6) var<storage, read_write> ds: array<f32>;    // [B][n_c]
@group(0) @binding(7) var<storage, read_write> dq: array<f32>;    // [B][d]
@group(0) @binding(8) var<storage, read_write> dzq: array<f32>;   // [B][d]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = gid.x + gid.y * nwg.x * 64u;
    if b >= pc.batch {
        return;
    }
    let d = pc.d;
    let row = b * d;
    let prow = b * pc.n_c;
    var dav: array<f32, MAXD>;
    var dqv: array<f32, MAXD>;
    for (var i = 0u; i < d; i++) {
        dav[i] = da[row + i];
        dqv[i] = select(dav[i], 0.0, pc.variant == 2u);
    }
    if pc.variant != 1u {
        let lam = pc.lambda_ent * pc.inv_b;
        var pdp = 0.0;
        for (var j = 0u; j < pc.n_c; j++) {
            var s = 0.0;
            for (var i = 0u; i < d; i++) {
                s = fma(dav[i], codes[v_at() + j * d + i], s);
            }
            let p = probs[prow + j];
            let dent = select(0.0, -(log(p) + 1.0), p > 0.0);
            let dp = s + lam * dent;
            ds[prow + j] = dp;
            pdp = fma(p, dp, pdp);
        }
        let scale = 1.0 / sqrt(f32(d));
        for (var j = 0u; j < pc.n_c; j++) {
            let dsj = probs[prow + j] * (ds[prow + j] - pdp) * scale;
            ds[prow + j] = dsj;
            for (var i = 0u; i < d; i++) {
                dqv[i] = fma(dsj, codes[k_at() + j * d + i], dqv[i]);
            }
        }
    }
    // LayerNorm backward: dz = inv · (dq·g − mean(dq·g) − q̂ · mean(dq·g·q̂)).
    let inv = scal[2u * b];
    var m1 = 0.0;
    var m2 = 0.0;
    for (var i = 0u; i < d; i++) {
        let g = dqv[i] * params[pc.q_g + i];
        m1 += g;
        m2 = fma(g, q_hat[row + i], m2);
    }
    let n = f32(d);
    m1 = m1 / n;
    m2 = m2 / n;
    for (var i = 0u; i < d; i++) {
        dq[row + i] = dqv[i];
        dzq[row + i] = inv * (dqv[i] * params[pc.q_g + i] - m1 - q_hat[row + i] * m2);
    }
}
