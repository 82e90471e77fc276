// Scaffold-GS densification statistics, accumulated per view: per neural Gaussian drawn
// (radii > 0, opacity > 0), the norm of ∂L/∂mean2d in NDC units (pixels · W/2, H/2, the
// statistic Scaffold-GS thresholds) — or, with stats_slot = 7, of the per-pixel absolute
// sum (AbsGS) — and a count; per anchor in the view (centre in front of
// the camera and inside the image), the sum of its positive opacities and a count.
// With use_rows (a culled step) row a of the inputs is anchor rows[a] of the statistics;
// culled anchors are not visited, so they count as not seen.

#include "scaffold_params.wgsl"

@group(0) @binding(0) var<storage, read> anchors: array<f32>;          // [N][3]
@group(0) @binding(1) var<storage, read> radii: array<vec2<i32>>;      // [N·K]
@group(0) @binding(2) var<storage, read> opacity: array<f32>;          // [N·K]
@group(0) @binding(3) var<storage, read> record: array<f32>;           // [N·K][grad_stride]
@group(0) @binding(4) var<storage, read_write> grad_accum: array<f32>; // [N·K]
@group(0) @binding(5) var<storage, read_write> grad_count: array<f32>; // [N·K]
@group(0) @binding(6) var<storage, read_write> opacity_accum: array<f32>; // [N]
@group(0) @binding(7) var<storage, read_write> anchor_count: array<f32>;  // [N]
@group(0) @binding(8) var<storage, read> rows: array<u32>;             // [n] kept anchors

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let a = anchor_index(gid, nwg);
    if a >= pc.n {
        return;
    }
    let p = vec3<f32>(anchors[a * 3u], anchors[a * 3u + 1u], anchors[a * 3u + 2u]);
    let c = vec3<f32>(dot(pc.rot0.xyz, p) + pc.rot0.w, dot(pc.rot1.xyz, p) + pc.rot1.w,
                      dot(pc.rot2.xyz, p) + pc.rot2.w);
    var visible = c.z > NEAR;
    if visible {
        let u = pc.intr.x * c.x / c.z + pc.intr.z;
        let v = pc.intr.y * c.y / c.z + pc.intr.w;
        visible = u >= 0.0 && u < f32(pc.width) && v >= 0.0 && v < f32(pc.height);
    }
    if !visible {
        return;
    }
    var row = a;
    if pc.use_rows != 0u {
        row = rows[a];
    }
    var osum = 0.0;
    for (var k = 0u; k < pc.k; k++) {
        let g = a * pc.k + k;
        let gs = row * pc.k + k;
        let o = opacity[g];
        osum += max(o, 0.0);
        let r = radii[g];
        if o > 0.0 && (r.x > 0 || r.y > 0) {
            let gx = record[g * pc.grad_stride + pc.stats_slot] * 0.5 * f32(pc.width);
            let gy = record[g * pc.grad_stride + pc.stats_slot + 1u] * 0.5 * f32(pc.height);
            grad_accum[gs] += sqrt(gx * gx + gy * gy);
            grad_count[gs] += 1.0;
        }
    }
    opacity_accum[row] += osum;
    anchor_count[row] += 1.0;
}
