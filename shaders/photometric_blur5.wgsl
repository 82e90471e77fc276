// Photometric loss, pass 1: horizontal 11-tap blur (zero padding) of the five maps
// x, y, x², y², x·y with x = rendered·mask, y = target·mask, written as a vec4 map
// (x, y, x², y²) and a scalar map (xy): fewer, wider loads in pass 2 (lavapipe is bound by
// the number of storage loads). One lane per run of RUN consecutive pixels of one channel
// in a row: it loads the RUN + 10 pixels the run's windows cover once into registers
// (RUN + 10 loads per map instead of 11·RUN); each output sums its 11 taps in the same
// order as before (an out-of-image tap adds an exact 0).
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> rendered: array<f32>;   // [H][W][3]
@group(0) @binding(1) var<storage, read> target_img: array<f32>; // [H][W][3]
@group(0) @binding(2) var<storage, read> mask: array<f32>;       // [H][W] (flags bit 0)
@group(0) @binding(3) var<storage, read_write> h4: array<vec4<f32>>; // (x, y, x², y²)
@group(0) @binding(4) var<storage, read_write> hxy: array<f32>;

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
    var wx: array<f32, SPAN>;
    var wy: array<f32, SPAN>;
    for (var k = 0u; k < SPAN; k++) {
        let c = col0 + i32(k) - RADIUS;
        var x = 0.0;
        var y = 0.0;
        if c >= 0 && c < w {
            let p = base + u32(c);
            x = rendered[p * 3u + ch];
            y = target_img[p * 3u + ch];
            if (pc.flags & 1u) != 0u {
                let mv = mask[p];
                x = x * mv;
                y = y * mv;
            }
        }
        wx[k] = x;
        wy[k] = y;
    }
    for (var r = 0u; r < RUN; r++) {
        let col = col0 + i32(r);
        if col < w {
            var sx = 0.0;
            var sy = 0.0;
            var sxx = 0.0;
            var syy = 0.0;
            var sxy = 0.0;
            for (var k = 0u; k < 11u; k++) {
                let x = wx[r + k];
                let y = wy[r + k];
                let g = WIN[k];
                sx += g * x;
                sy += g * y;
                sxx += g * (x * x);
                syy += g * (y * y);
                sxy += g * (x * y);
            }
            let i = (base + u32(col)) * 3u + ch;
            h4[i] = vec4<f32>(sx, sy, sxx, syy);
            hxy[i] = sxy;
        }
    }
}
