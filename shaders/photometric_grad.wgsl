// Photometric loss, pass 4: vertical 11-tap blur of pass 3's maps and the gradient
// ∂L/∂rendered = mask·(k1·sign(x − y) + k2·(G*∂μ + 2x·G*∂xx + y·G*∂xy)).
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> h3: array<vec4<f32>>;   // pass 3's row-blurred partials
@group(0) @binding(1) var<storage, read> rendered: array<f32>;
@group(0) @binding(2) var<storage, read> target_img: array<f32>;
@group(0) @binding(3) var<storage, read> mask: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad: array<f32>;  // [H][W][3]

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear(gid, nwg);
    if i >= pc.n {
        return;
    }
    let p = i / 3u;
    let row = i32(p / pc.width);
    let h = i32(pc.height);
    let stride = 3 * i32(pc.width);
    var acc = vec4<f32>(0.0);
    for (var k = 0; k < 11; k++) {
        let r = row + k - RADIUS;
        if r >= 0 && r < h {
            let j = u32(i32(i) + stride * (k - RADIUS));
            let g = WIN[k];
            acc += g * h3[j];
        }
    }
    var x = rendered[i];
    var y = target_img[i];
    var mv = 1.0;
    if (pc.flags & 1u) != 0u {
        mv = mask[p];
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
