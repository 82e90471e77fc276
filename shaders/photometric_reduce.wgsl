// Photometric loss, pass 6: one workgroup sums pass 5's partials (lane j takes partials
// j, j + 256, … in order, then a fixed tree: deterministic) and writes the terms
// [L1, SSIM, total] with total = (1 − λ)·L1 + λ·(1 − SSIM).
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> partials: array<f32>;  // [m][2]
@group(0) @binding(1) var<storage, read_write> terms: array<f32>; // [3]

var<workgroup> red_s: array<f32, 256>;
var<workgroup> red_a: array<f32, 256>;

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) lid: u32) {
    var s = 0.0;
    var a = 0.0;
    for (var g = lid; g < pc.m; g += 256u) {
        s += partials[2u * g];
        a += partials[2u * g + 1u];
    }
    red_s[lid] = s;
    red_a[lid] = a;
    workgroupBarrier();
    for (var st = 128u; st > 0u; st = st >> 1u) {
        if lid < st {
            red_s[lid] = red_s[lid] + red_s[lid + st];
            red_a[lid] = red_a[lid] + red_a[lid + st];
        }
        workgroupBarrier();
    }
    if lid == 0u {
        let nf = f32(pc.n);
        let ssim = red_s[0] / nf;
        let l1 = red_a[0] / nf;
        terms[0] = l1;
        terms[1] = ssim;
        terms[2] = (1.0 - pc.lambda) * l1 + pc.lambda * (1.0 - ssim);
    }
}
