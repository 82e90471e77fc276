// Photometric loss, pass 3: horizontal 11-tap blur of the three SSIM partials (the adjoint
// of a zero-padded "same" convolution with a symmetric kernel is the same convolution).
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> d_mu: array<f32>;
@group(0) @binding(1) var<storage, read> d_xx: array<f32>;
@group(0) @binding(2) var<storage, read> d_xy: array<f32>;
@group(0) @binding(3) var<storage, read_write> h_mu: array<f32>;
@group(0) @binding(4) var<storage, read_write> h_xx: array<f32>;
@group(0) @binding(5) var<storage, read_write> h_xy: array<f32>;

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
    var a = 0.0;
    var b = 0.0;
    var c = 0.0;
    for (var k = 0; k < 11; k++) {
        let cc = col + k - RADIUS;
        if cc >= 0 && cc < w {
            let j = u32(i32(i) + 3 * (k - RADIUS));
            let g = WIN[k];
            a += g * d_mu[j];
            b += g * d_xx[j];
            c += g * d_xy[j];
        }
    }
    h_mu[i] = a;
    h_xx[i] = b;
    h_xy[i] = c;
}
