// Photometric loss, pass 1: horizontal 11-tap blur (zero padding) of the five maps
// x, y, x², y², x·y with x = rendered·mask, y = target·mask, written as a vec4 map
// (x, y, x², y²) and a scalar map (xy): fewer, wider loads in pass 2 (lavapipe is bound by
// the number of storage loads). One lane per element.
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> rendered: array<f32>;   // [H][W][3]
@group(0) @binding(1) var<storage, read> target_img: array<f32>; // [H][W][3]
@group(0) @binding(2) var<storage, read> mask: array<f32>;       // [H][W] (flags bit 0)
@group(0) @binding(3) var<storage, read_write> h4: array<vec4<f32>>; // (x, y, x², y²)
@group(0) @binding(4) var<storage, read_write> hxy: array<f32>;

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
    var sx = 0.0;
    var sy = 0.0;
    var sxx = 0.0;
    var syy = 0.0;
    var sxy = 0.0;
    for (var k = 0; k < 11; k++) {
        let c = col + k - RADIUS;
        if c >= 0 && c < w {
            let j = u32(i32(i) + 3 * (k - RADIUS));
            var x = rendered[j];
            var y = target_img[j];
            if (pc.flags & 1u) != 0u {
                let mv = mask[u32(i32(p) + k - RADIUS)];
                x = x * mv;
                y = y * mv;
            }
            let g = WIN[k];
            sx += g * x;
            sy += g * y;
            sxx += g * (x * x);
            syy += g * (y * y);
            sxy += g * (x * y);
        }
    }
    h4[i] = vec4<f32>(sx, sy, sxx, syy);
    hxy[i] = sxy;
}
