// Photometric loss, pass 3: horizontal 11-tap blur of the three SSIM partials (the adjoint
// of a zero-padded "same" convolution with a symmetric kernel is the same convolution).
// One lane per run of RUN pixels of one channel in a row, its RUN + 10 taps loaded once
// (as pass 1; same per-output order of sums).
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> d3: array<vec4<f32>>;       // (∂S/∂μx, ∂S/∂E[x²], ∂S/∂E[xy], 0)
@group(0) @binding(1) var<storage, read_write> h3: array<vec4<f32>>;  // the same, row-blurred

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear(gid, nwg);
    let runs = (pc.width + RUN - 1u) / RUN;
    if t >= runs * pc.height * 3u {
        return;
    }
    let ch = t % 3u;
    let q = t / 3u;
    let row = q / runs;
    let col0 = i32((q - row * runs) * RUN);
    let w = i32(pc.width);
    let base = row * pc.width;
    var win: array<vec4<f32>, SPAN>;
    for (var k = 0u; k < SPAN; k++) {
        let c = col0 + i32(k) - RADIUS;
        var v = vec4<f32>(0.0);
        if c >= 0 && c < w {
            v = d3[(base + u32(c)) * 3u + ch];
        }
        win[k] = v;
    }
    for (var r = 0u; r < RUN; r++) {
        let col = col0 + i32(r);
        if col < w {
            var acc = vec4<f32>(0.0);
            for (var k = 0u; k < 11u; k++) {
                acc += WIN[k] * win[r + k];
            }
            h3[(base + u32(col)) * 3u + ch] = acc;
        }
    }
}
