// Photometric loss, pass 4: vertical 11-tap blur of pass 3's maps and the gradient
// ∂L/∂rendered = mask·(k1·sign(x − y) + k2·(G*∂μ + 2x·G*∂xx + y·G*∂xy)). One lane per run
// of RUN rows of one element column, its RUN + 10 taps loaded once (as pass 2).
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> h3: array<vec4<f32>>;   // pass 3's row-blurred partials
@group(0) @binding(1) var<storage, read> rendered: array<f32>;
@group(0) @binding(2) var<storage, read> target_img: array<f32>;
@group(0) @binding(3) var<storage, read> mask: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad: array<f32>;  // [H][W][3]

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear(gid, nwg);
    let cols = 3u * pc.width;
    let runs = (pc.height + RUN - 1u) / RUN;
    if t >= cols * runs {
        return;
    }
    let rr = t / cols;
    let e = t - rr * cols;
    let row0 = i32(rr * RUN);
    let h = i32(pc.height);
    var win: array<vec4<f32>, SPAN>;
    for (var k = 0u; k < SPAN; k++) {
        let r = row0 + i32(k) - RADIUS;
        var v = vec4<f32>(0.0);
        if r >= 0 && r < h {
            v = h3[u32(r) * cols + e];
        }
        win[k] = v;
    }
    for (var q = 0u; q < RUN; q++) {
        let row = row0 + i32(q);
        if row < h {
            var acc = vec4<f32>(0.0);
            for (var k = 0u; k < 11u; k++) {
                acc += WIN[k] * win[q + k];
            }
            let i = u32(row) * cols + e;
            var x = rendered[i];
            var y = target_img[i];
            var mv = 1.0;
            if (pc.flags & 1u) != 0u {
                mv = mask[i / 3u];
                x = x * mv;
                y = y * mv;
            }
            let a = acc.x;
            let b = acc.y;
            let c = acc.z;
            let d = x - y;
            var sg = 0.0;
            if d > 0.0 {
                sg = 1.0;
            } else if d < 0.0 {
                sg = -1.0;
            }
            grad[i] = mv * (pc.k1 * sg + pc.k2 * (a + 2.0 * x * b + y * c));
        }
    }
}
