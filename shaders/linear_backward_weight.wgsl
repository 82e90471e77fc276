// Weight and bias gradients of the fused linear layer (train/ops/mlp.rs; CPU twin
// train::ops::reference::linear_backward), reduced over the batch without atomics and in a
// fixed order (deterministic):
//   `partials`: per chunk c of pc.rows_per_chunk rows, output o and block of BLK input
//     columns of the [out][in + 1] gradient (column `in` = bias, with the last block),
//     partial[c][o][i] =
//     Σ_{b∈c} dz[b][o]·x̃[b][i]
//     with dz = dy ⊙ act'(y), x̃ = (x, 1);
//   `reduce`: per element, Σ_c partial[c][e] in chunk order, written (or added with
//     pc.accumulate) to grads at pc.w_off + o·in + i / pc.b_off + o.
// Both entry points share one binding layout.

#include "linear_common.wgsl"

@group(0) @binding(0) var<storage, read> x: array<f32>;              // [B][in]
@group(0) @binding(1) var<storage, read> y: array<f32>;              // [B][out]
@group(0) @binding(2) var<storage, read> dy: array<f32>;             // [B][out]
@group(0) @binding(3) var<storage, read_write> partial: array<f32>;  // [chunks][out][in+1]
@group(0) @binding(4) var<storage, read_write> grads: array<f32>;    // flat, like params

@compute @workgroup_size(64)
fn partials(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(workgroup_id) wid: vec3<u32>) {
    // One invocation per (chunk, output) and block of BLK columns (workgroup_id.z).
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= pc.chunks * pc.outputs {
        return;
    }
    let c = t / pc.outputs;
    let o = t - c * pc.outputs;
    let cols = pc.inputs + 1u;
    let i0 = wid.z * BLK;
    let last = pc.inputs - 1u;
    // The bias column (x̃ = 1) rides along with the last block of inputs as one more
    // accumulator (no load), rather than a block of its own: with `in` a multiple of BLK
    // (the hidden layers) that block would compute BLK columns to store one.
    let bias = i0 + BLK >= pc.inputs;
    var acc: array<f32, BLK>;
    for (var j = 0u; j < BLK; j++) {
        acc[j] = 0.0;
    }
    var accb = 0.0;
    let b0 = c * pc.rows_per_chunk;
    let b1 = min(b0 + pc.rows_per_chunk, pc.batch);
    for (var b = b0; b < b1; b++) {
        let k = b * pc.outputs + o;
        let dz = dy[k] * activate_grad(y[k], pc.act);
        let xr = b * pc.inputs;
        for (var j = 0u; j < BLK; j++) {
            // Columns past the inputs are computed in bounds and never stored.
            acc[j] = fma(dz, x[xr + min(i0 + j, last)], acc[j]);
        }
        accb = fma(dz, 1.0, accb);
    }
    let pr = (c * pc.outputs + o) * cols;
    for (var j = 0u; j < BLK; j++) {
        let i = i0 + j;
        if i < pc.inputs {
            partial[pr + i] = acc[j];
        }
    }
    if bias {
        partial[pr + pc.inputs] = accb;
    }
}

@compute @workgroup_size(64)
fn reduce(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    let cols = pc.inputs + 1u;
    let elems = pc.outputs * cols;
    if e >= elems {
        return;
    }
    var acc = 0.0;
    for (var c = 0u; c < pc.chunks; c++) {
        acc += partial[c * elems + e];
    }
    let o = e / cols;
    let i = e - o * cols;
    let dst = select(pc.b_off + o, pc.w_off + o * pc.inputs + i, i < pc.inputs);
    if pc.accumulate != 0u {
        grads[dst] = grads[dst] + acc;
    } else {
        grads[dst] = acc;
    }
}
