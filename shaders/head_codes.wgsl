// Codebook LayerNorms of the attention head (train/stage2/gpu.rs; CPU twin train::head):
// K = LN_k(C_ins), V = LN_v(C_lang), eps 1e-5, affine. One invocation per (table, code):
// t = 0 keys, t = 1 values. Writes K/V, the normalised rows and 1/σ (head_common.wgsl's
// layout) for the backward.

#include "head_common.wgsl"

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read_write> codes: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= 2u * pc.n_c {
        return;
    }
    let tab = t / pc.n_c;
    let j = t - tab * pc.n_c;
    let src = select(pc.c_ins, pc.c_lang, tab == 1u) + j * pc.d;
    let g = select(pc.k_g, pc.v_g, tab == 1u);
    let b = select(pc.k_b, pc.v_b, tab == 1u);
    let n = f32(pc.d);
    var mu = 0.0;
    for (var i = 0u; i < pc.d; i++) {
        mu += params[src + i];
    }
    mu = mu / n;
    var var_ = 0.0;
    for (var i = 0u; i < pc.d; i++) {
        let c = params[src + i] - mu;
        var_ += c * c;
    }
    let inv = 1.0 / sqrt(var_ / n + LN_EPS);
    let out = select(k_at(), v_at(), tab == 1u) + j * pc.d;
    let hat = hat_at(tab) + j * pc.d;
    for (var i = 0u; i < pc.d; i++) {
        let xh = (params[src + i] - mu) * inv;
        codes[hat + i] = xh;
        codes[out + i] = params[g + i] * xh + params[b + i];
    }
    codes[inv_at(tab) + j] = inv;
}
