// Photometric loss, pass 3: horizontal 11-tap blur of the three SSIM partials (the adjoint
// of a zero-padded "same" convolution with a symmetric kernel is the same convolution).
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> d3: array<vec4<f32>>;       // (∂S/∂μx, ∂S/∂E[x²], ∂S/∂E[xy], 0)
@group(0) @binding(1) var<storage, read_write> h3: array<vec4<f32>>;  // the same, row-blurred

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear(gid, nwg);
    if i >= pc.n {
        return;
    }
    let p = i / 3u;
    let row = p / pc.width;
    let col = i32(p - row * pc.width);
    let w = i32(pc.width);
    var acc = vec4<f32>(0.0);
    for (var k = 0; k < 11; k++) {
        let cc = col + k - RADIUS;
        if cc >= 0 && cc < w {
            let j = u32(i32(i) + 3 * (k - RADIUS));
            let g = WIN[k];
            acc += g * d3[j];
        }
    }
    h3[i] = acc;
}
