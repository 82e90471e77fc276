// Backward of head_codes.wgsl (train/stage2/gpu.rs; CPU twin train::head): given
// dK, dV [n_c][d] (in dkv at 0 and at n_c·d + n_c, the layout of the two weight-gradient
// reductions that produce them),
//   `rows`: one invocation per (table, code): the codebook row's gradient
//     dC = inv · (dy·g − mean(dy·g) − x̂ · mean(dy·g·x̂)) → grads[c_ins | c_lang + j·d ..];
//   `affine`: one invocation per (table, column): Σ_j dy·x̂ → k_g | v_g, Σ_j dy → k_b | v_b,
//     summed over codes in order (overwrites).
// Both entry points share one binding layout.

#include "head_common.wgsl"

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read> codes: array<f32>;
@group(0) @binding(2) var<storage, read> dkv: array<f32>;
@group(0) @binding(3) var<storage, read_write> grads: array<f32>;

fn dy_at(tab: u32) -> u32 {
    return tab * (pc.n_c * pc.d + pc.n_c);
}

@compute @workgroup_size(64)
fn rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= 2u * pc.n_c {
        return;
    }
    let tab = t / pc.n_c;
    let j = t - tab * pc.n_c;
    let d = pc.d;
    let g = select(pc.k_g, pc.v_g, tab == 1u);
    let dy = dy_at(tab) + j * d;
    let hat = hat_at(tab) + j * d;
    let inv = codes[inv_at(tab) + j];
    var m1 = 0.0;
    var m2 = 0.0;
    for (var i = 0u; i < d; i++) {
        let x = dkv[dy + i] * params[g + i];
        m1 += x;
        m2 = fma(x, codes[hat + i], m2);
    }
    let n = f32(d);
    m1 = m1 / n;
    m2 = m2 / n;
    let dst = select(pc.c_ins, pc.c_lang, tab == 1u) + j * d;
    for (var i = 0u; i < d; i++) {
        grads[dst + i] = inv * (dkv[dy + i] * params[g + i] - m1 - codes[hat + i] * m2);
    }
}

@compute @workgroup_size(64)
fn affine(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= 2u * pc.d {
        return;
    }
    let tab = t / pc.d;
    let i = t - tab * pc.d;
    var sg = 0.0;
    var sb = 0.0;
    for (var j = 0u; j < pc.n_c; j++) {
        let g = dkv[dy_at(tab) + j * pc.d + i];
        sg = fma(g, codes[hat_at(tab) + j * pc.d + i], sg);
        sb += g;
    }
    grads[select(pc.k_g, pc.v_g, tab == 1u) + i] = sg;
    grads[select(pc.k_b, pc.v_b, tab == 1u) + i] = sb;
}
