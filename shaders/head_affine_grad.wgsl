// LayerNorm affine gradients over a batch (train/stage2/gpu.rs; CPU twin train::head):
// for dy, x̂ [B][width], grads[g_off + i] = Σ_b dy[b][i]·x̂[b][i] and
// grads[b_off + i] = Σ_b dy[b][i], reduced without atomics in a fixed order:
//   `partials`: one invocation per (chunk c of rows_per_chunk rows, column i):
//     partial[c][0][i] = Σ_{b∈c} dy·x̂, partial[c][1][i] = Σ_{b∈c} dy;
//   `reduce`: one invocation per (0|1, i), Σ_c partial in chunk order, overwriting (or
//     with pc.accumulate adding to) grads.
// Both entry points share one binding layout.

struct Params {
    batch: u32,
    width: u32,
    rows_per_chunk: u32,
    chunks: u32,
    g_off: u32,
    b_off: u32,
    accumulate: u32, // 1: add into grads (micro-batches after the first), 0: overwrite
    pad0: u32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> dy: array<f32>;            // [B][width]
@group(0) @binding(1) var<storage, read> x_hat: array<f32>;         // [B][width]
@group(0) @binding(2) var<storage, read_write> partial: array<f32>; // [chunks][2][width]
@group(0) @binding(3) var<storage, read_write> grads: array<f32>;   // flat

@compute @workgroup_size(64)
fn partials(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= pc.chunks * pc.width {
        return;
    }
    let c = t / pc.width;
    let i = t - c * pc.width;
    let b0 = c * pc.rows_per_chunk;
    let b1 = min(b0 + pc.rows_per_chunk, pc.batch);
    var sg = 0.0;
    var sb = 0.0;
    for (var b = b0; b < b1; b++) {
        let g = dy[b * pc.width + i];
        sg = fma(g, x_hat[b * pc.width + i], sg);
        sb += g;
    }
    partial[(2u * c) * pc.width + i] = sg;
    partial[(2u * c + 1u) * pc.width + i] = sb;
}

@compute @workgroup_size(64)
fn reduce(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= 2u * pc.width {
        return;
    }
    let k = t / pc.width;
    let i = t - k * pc.width;
    var acc = 0.0;
    for (var c = 0u; c < pc.chunks; c++) {
        acc += partial[(2u * c + k) * pc.width + i];
    }
    let dst = select(pc.g_off, pc.b_off, k == 1u) + i;
    if pc.accumulate != 0u {
        grads[dst] = grads[dst] + acc;
    } else {
        grads[dst] = acc;
    }
}
