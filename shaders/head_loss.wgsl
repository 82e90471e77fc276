// Stage-2 loss and its gradient at the MLP output (train/stage2/gpu.rs; CPU twin
// train::head::head_loss_grad_variant):
//   `main`, one invocation per sample b, t = table[pixel_mask[index[b]]] (unit rows):
//     cos = h·t / ‖h‖ (‖h‖ = sqrt(1e-24 + Σh²)),
//     dh = −(t − cos·h/‖h‖) / ‖h‖ · (1/B),
//     per[b] = (1 − cos, entropy of P from head_attention.wgsl);
//   `total`, one invocation: sums per[] in sample order (deterministic) and writes (adds,
//     for micro-batches after the first) stats = (mean(1 − cos) + λ_ent·mean(entropy), mean(1 − cos), mean(entropy)).
// Both entry points share one binding layout.

#include "head_common.wgsl"

@group(0) @binding(0) var<storage, read> h: array<f32>;             // [B][d_lang]
@group(0) @binding(1) var<storage, read> table: array<f32>;         // [N][d_lang]
@group(0) @binding(2) var<storage, read> pixel_mask: array<u32>;    // [P] rows of table
@group(0) @binding(3) var<storage, read> index: array<u32>;         // [base + b]: pool rows
@group(0) @binding(4) var<storage, read> scal: array<f32>;          // [B][2]: 1/σ_q, entropy
@group(0) @binding(5) var<storage, read_write> dh: array<f32>;      // [B][d_lang]
@group(0) @binding(6) var<storage, read_write> per: array<f32>;     // [B][2]
@group(0) @binding(7) var<storage, read_write> stats: array<f32>;   // [4]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = gid.x + gid.y * nwg.x * 64u;
    if b >= pc.batch {
        return;
    }
    let dl = pc.d_lang;
    let hr = b * dl;
    let tr = pixel_mask[index[pc.base + b]] * dl;
    var ss = 1e-24;
    var ht = 0.0;
    for (var i = 0u; i < dl; i++) {
        let hv = h[hr + i];
        ss = fma(hv, hv, ss);
        ht = fma(hv, table[tr + i], ht);
    }
    let hn = sqrt(ss);
    let rn = 1.0 / hn;
    let cos = ht * rn;
    let g = pc.inv_b * rn;
    for (var i = 0u; i < dl; i++) {
        dh[hr + i] = -(table[tr + i] - cos * h[hr + i] * rn) * g;
    }
    per[2u * b] = 1.0 - cos;
    per[2u * b + 1u] = scal[2u * b + 1u];
}

@compute @workgroup_size(1)
fn total() {
    var c = 0.0;
    var e = 0.0;
    for (var b = 0u; b < pc.batch; b++) {
        c += per[2u * b];
        e += per[2u * b + 1u];
    }
    c = c * pc.inv_b;
    e = e * pc.inv_b;
    // Micro-batches after the first (pc.base > 0) add to the batch's stats.
    if pc.base == 0u {
        stats[0] = 0.0;
        stats[1] = 0.0;
        stats[2] = 0.0;
        stats[3] = 0.0;
    }
    stats[0] += c + pc.lambda_ent * e;
    stats[1] += c;
    stats[2] += e;
}
