// Attention-head forward up to the MLP input (train/stage2/gpu.rs; CPU twin
// train::head::head_forward_variant), one invocation per sample b:
//   m = pool[index[base + b]]                (gathered on the device, f32 or f16; stored
//                                            for dW_q)
//   q = LN_q(W_q·m + b_q)                    (q, q̂ and 1/σ stored for the backward)
//   P = softmax(q·Kᵀ / √d)                   (stored; also its entropy and argmax)
//   a = P·V + q | q | P·V                    (pc.variant), the MLP input
// K, V come from head_codes.wgsl. The parameter and code loads are the same address
// across the workgroup (broadcast loads); the sample's vectors live in private arrays.

#include "head_common.wgsl"

@group(0) @binding(0) var<storage, read> params: array<f32>;
@group(0) @binding(1) var<storage, read> codes: array<f32>;
@group(0) @binding(2) var<storage, read> pool: array<u32>;        // [P][d] f32 bits or f16 pairs
@group(0) @binding(3) var<storage, read> index: array<u32>;       // [base + b]: rows of pool
@group(0) @binding(4) var<storage, read_write> m: array<f32>;     // [B][d]
@group(0) @binding(5) var<storage, read_write> q: array<f32>;     // [B][d]
@group(0) @binding(6) var<storage, read_write> q_hat: array<f32>; // [B][d]
@group(0) @binding(7) var<storage, read_write> scal: array<f32>;  // [B][2]: 1/σ_q, entropy
@group(0) @binding(8) var<storage, read_write> probs: array<f32>; // [B][n_c]
@group(0) @binding(9) var<storage, read_write> a: array<f32>;     // [B][d]
@group(0) @binding(10) var<storage, read_write> top: array<u32>;  // [B] argmax P

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = gid.x + gid.y * nwg.x * 64u;
    if b >= pc.batch {
        return;
    }
    let d = pc.d;
    let src = index[pc.base + b] * d;
    let row = b * d;
    var mv: array<f32, MAXD>;
    if pc.pool_f16 != 0u {
        // d is even here: row r's pair k sits in word r·d/2 + k.
        for (var i = 0u; i < d; i += 2u) {
            let two = unpack2x16float(pool[(src + i) / 2u]);
            mv[i] = two.x;
            mv[i + 1u] = two.y;
        }
    } else {
        for (var i = 0u; i < d; i++) {
            mv[i] = bitcast<f32>(pool[src + i]);
        }
    }
    for (var i = 0u; i < d; i++) {
        m[row + i] = mv[i];
    }
    var zq: array<f32, MAXD>;
    var mu = 0.0;
    for (var o = 0u; o < d; o++) {
        var acc = params[pc.b_q + o];
        for (var i = 0u; i < d; i++) {
            acc = fma(params[pc.w_q + o * d + i], mv[i], acc);
        }
        zq[o] = acc;
        mu += acc;
    }
    let n = f32(d);
    mu = mu / n;
    var var_ = 0.0;
    for (var o = 0u; o < d; o++) {
        let c = zq[o] - mu;
        var_ += c * c;
    }
    let inv = 1.0 / sqrt(var_ / n + LN_EPS);
    var qv: array<f32, MAXD>;
    for (var o = 0u; o < d; o++) {
        let xh = (zq[o] - mu) * inv;
        q_hat[row + o] = xh;
        qv[o] = params[pc.q_g + o] * xh + params[pc.q_b + o];
        q[row + o] = qv[o];
    }
    // Scores, their maximum and the (first) argmax.
    let scale = 1.0 / sqrt(n);
    let prow = b * pc.n_c;
    var best = -3.0e38;
    var arg = 0u;
    for (var j = 0u; j < pc.n_c; j++) {
        var s = 0.0;
        for (var i = 0u; i < d; i++) {
            s = fma(qv[i], codes[k_at() + j * d + i], s);
        }
        s = s * scale;
        probs[prow + j] = s;
        if s > best {
            best = s;
            arg = j;
        }
    }
    var sum = 0.0;
    for (var j = 0u; j < pc.n_c; j++) {
        let e = exp(probs[prow + j] - best);
        probs[prow + j] = e;
        sum += e;
    }
    var av: array<f32, MAXD>;
    for (var i = 0u; i < d; i++) {
        av[i] = select(qv[i], 0.0, pc.variant == 2u);
    }
    let attend = pc.variant != 1u;
    let rs = 1.0 / sum;
    var ent = 0.0;
    for (var j = 0u; j < pc.n_c; j++) {
        let p = probs[prow + j] * rs;
        probs[prow + j] = p;
        if p > 0.0 {
            ent -= p * log(p);
        }
        if attend {
            for (var i = 0u; i < d; i++) {
                av[i] = fma(p, codes[v_at() + j * d + i], av[i]);
            }
        }
    }
    for (var i = 0u; i < d; i++) {
        a[row + i] = av[i];
    }
    scal[2u * b] = inv;
    scal[2u * b + 1u] = ent;
    top[b] = arg;
}
