// Partial sums of the weight and bias gradients, dz shared by shuffles (train/ops/mlp.rs
// `LinearKernels::Shuffle`; the second pass is `reduce` of linear_backward_weight.wgsl, same
// scratch layout [chunks][out][in + 1]; CPU twin train::ops::reference::linear_backward):
// partial[c][o][i] = Σ_{b∈c} dz[b][o]·x̃[b][i], dz = dy ⊙ act'(y), x̃ = (x, 1), summed over
// the chunk's rows in order (deterministic).
// Groups of SB = 8 lanes: a group owns one chunk, lane l the column i0 + l (workgroup_id.y
// picks the block of SB columns; column `in` is the bias) and the outputs o0 .. o0 + SB
// (workgroup_id.z); per row, lane l loads x̃[b][i0 + l] and dz[b][o0 + l] and the group
// reads the dz with shuffles: three loads per SB multiply-adds instead of one per each.

#include "linear_common.wgsl"

@group(0) @binding(0) var<storage, read> x: array<f32>;              // [B][in]
@group(0) @binding(1) var<storage, read> y: array<f32>;              // [B][out]
@group(0) @binding(2) var<storage, read> dy: array<f32>;             // [B][out]
@group(0) @binding(3) var<storage, read_write> partial: array<f32>;  // [chunks][out][in+1]

@compute @workgroup_size(64)
fn partials(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(subgroup_invocation_id) sg_id: u32, @builtin(subgroup_size) sg_size: u32) {
    // Lanes past the last chunk compute the last one (the shuffles need every lane) and
    // store nothing.
    let c_raw = gid.x / SB;
    let live = c_raw < pc.chunks;
    let c = min(c_raw, pc.chunks - 1u);
    let l = sg_id % SB;
    // The lane holding output o0 + q of this group is `base + q`: with a subgroup of SB
    // lanes (lavapipe) base = 0, a uniform index, which is the fast shuffle there.
    let base = sg_id - l;
    let cols = pc.inputs + 1u;
    let i = wid.y * SB + l;
    let o0 = wid.z * SB;
    let lo = min(o0 + l, pc.outputs - 1u);
    let xi = min(i, pc.inputs - 1u);
    let is_bias = i >= pc.inputs;
    var acc: array<f32, SB>;
    for (var q = 0u; q < SB; q++) {
        acc[q] = 0.0;
    }
    // The same trip count in every group (a short last chunk adds zeros), so no shuffle
    // reads a lane that has left the loop.
    let b0 = c * pc.rows_per_chunk;
    for (var r = 0u; r < pc.rows_per_chunk; r++) {
        let b = min(b0 + r, pc.batch - 1u);
        let k = b * pc.outputs + lo;
        let dz = select(0.0, dy[k] * activate_grad(y[k], pc.act), b0 + r < pc.batch);
        let xv = select(x[b * pc.inputs + xi], 1.0, is_bias);
        if sg_size == SB {
            for (var q = 0u; q < SB; q++) {
                acc[q] = fma(subgroupShuffle(dz, q), xv, acc[q]);
            }
        } else {
            for (var q = 0u; q < SB; q++) {
                acc[q] = fma(subgroupShuffle(dz, base + q), xv, acc[q]);
            }
        }
    }
    if live && i < cols {
        for (var q = 0u; q < SB; q++) {
            let o = o0 + q;
            if o < pc.outputs {
                partial[(c * pc.outputs + o) * cols + i] = acc[q];
            }
        }
    }
}
