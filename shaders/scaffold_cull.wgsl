// Frustum culling of anchors (train/stage1/decode.rs `record_cull`; CPU twin
// train::stage1::reference::cull_anchors, same operations). An anchor is kept when at least
// one of its K neural Gaussians could pass the projection's culling (shaders/project.wgsl)
// whatever the decoders output: its mean m = x + offset ⊙ e^{ls[0..3]} lies at camera depth
// NEAR ≤ z ≤ 1e10, and the box m2d ± r overlaps the image, with half extents
//   r_x = 3.33·√(s²·(f_x/z)²·(1 + (x_c/z)²) + 0.3)·1.001 + 1   (likewise r_y),
// s = e^{max ls[3..6]} the largest linear scale any sigmoid allows. Why this bounds the
// projection's box: Σ = R·diag(scale²)·Rᵀ ≤ s²·I, so the 2-D variance along x is at most
// s²·|J row 0|² + 0.3 with the (unclamped, never smaller) Jacobian row; 3.33 ≥ √(2·ln 255),
// the projection's extent factor at opacity ≤ 1 (tanh); ·1.001 and +1 cover its ceil() and
// f32 rounding. The projection draws a Gaussian only inside its own box, so a culled
// anchor adds nothing to any pixel, and the rendered image is the same as without culling.
//
// `flags`: one lane per anchor writes keep[a]. `compact` (one workgroup): the kept anchors
// in ascending order into rows[0..count], each anchor's row among them (or u32::MAX) into
// slot[a], and count[0].

#include "scaffold_params.wgsl"

@group(0) @binding(0) var<storage, read> anchors: array<f32>;          // [N][3]
@group(0) @binding(1) var<storage, read> offsets: array<f32>;          // [N][K][3]
@group(0) @binding(2) var<storage, read> log_scaling: array<f32>;      // [N][6]
@group(0) @binding(3) var<storage, read_write> keep: array<u32>;       // [N] 1 kept, 0 culled
@group(0) @binding(4) var<storage, read_write> rows: array<u32>;       // [N] kept anchors
@group(0) @binding(5) var<storage, read_write> slot: array<u32>;       // [N] row or u32::MAX
@group(0) @binding(6) var<storage, read_write> count: array<u32>;      // [1]

const EXTEND: f32 = 3.33;
const CHUNKS: u32 = 64u;

@compute @workgroup_size(64)
fn flags(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let a = anchor_index(gid, nwg);
    if a >= pc.n {
        return;
    }
    let p = vec3<f32>(anchors[a * 3u], anchors[a * 3u + 1u], anchors[a * 3u + 2u]);
    let s0 = exp(vec3<f32>(log_scaling[a * 6u], log_scaling[a * 6u + 1u], log_scaling[a * 6u + 2u]));
    let smax = exp(max(max(log_scaling[a * 6u + 3u], log_scaling[a * 6u + 4u]), log_scaling[a * 6u + 5u]));
    let s2 = smax * smax;
    let wf = f32(pc.width);
    let hf = f32(pc.height);
    var visible = 0u;
    for (var k = 0u; k < pc.k; k++) {
        let g = a * pc.k + k;
        let m = p + vec3<f32>(offsets[g * 3u], offsets[g * 3u + 1u], offsets[g * 3u + 2u]) * s0;
        let c = vec3<f32>(dot(pc.rot0.xyz, m) + pc.rot0.w, dot(pc.rot1.xyz, m) + pc.rot1.w,
                          dot(pc.rot2.xyz, m) + pc.rot2.w);
        if !(c.z >= NEAR && c.z <= 1e10) {
            continue;
        }
        let rz = 1.0 / c.z;
        let ux = c.x * rz;
        let uy = c.y * rz;
        let jx = pc.intr.x * rz;
        let jy = pc.intr.y * rz;
        let rx = EXTEND * sqrt(s2 * (jx * jx) * (1.0 + ux * ux) + 0.3) * 1.001 + 1.0;
        let ry = EXTEND * sqrt(s2 * (jy * jy) * (1.0 + uy * uy) + 0.3) * 1.001 + 1.0;
        let mx = pc.intr.x * ux + pc.intr.z;
        let my = pc.intr.y * uy + pc.intr.w;
        if mx + rx > 0.0 && mx - rx < wf && my + ry > 0.0 && my - ry < hf {
            visible = 1u;
        }
    }
    keep[a] = visible;
}

var<workgroup> part: array<u32, 64>;

@compute @workgroup_size(64)
fn compact(@builtin(local_invocation_index) t: u32) {
    // 64 contiguous chunks: count each, then every lane sums the counts before its own and
    // writes its chunk in order (ascending anchor order overall).
    let chunk = (pc.n + CHUNKS - 1u) / CHUNKS;
    let lo = min(t * chunk, pc.n);
    let hi = min(lo + chunk, pc.n);
    var c = 0u;
    for (var a = lo; a < hi; a++) {
        c += keep[a];
    }
    part[t] = c;
    workgroupBarrier();
    var base = 0u;
    for (var j = 0u; j < t; j++) {
        base += part[j];
    }
    for (var a = lo; a < hi; a++) {
        if keep[a] != 0u {
            rows[base] = a;
            slot[a] = base;
            base += 1u;
        } else {
            slot[a] = 0xffffffffu;
        }
    }
    if t == CHUNKS - 1u {
        count[0] = base;
    }
}
