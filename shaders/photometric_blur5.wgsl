// Photometric loss, pass 1: horizontal 11-tap blur (zero padding) of the five maps
// x, y, x², y², x·y with x = rendered·mask, y = target·mask, written as a vec4 map
// (x, y, x², y²) and a scalar map (xy): fewer, wider loads in pass 2 (lavapipe is bound by
// the number of storage loads). One lane per run of RUN consecutive pixels of one channel
// in a row: it loads each of the RUN + 10 pixels the run's windows cover once, into a
// sliding window (RUN + 10 loads per map instead of 11·RUN); each output sums its 11 taps
// in the same order as before (an out-of-image tap adds an exact 0).
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> rendered: array<f32>;   // [H][W][3]
@group(0) @binding(1) var<storage, read> target_img: array<f32>; // [H][W][3]
@group(0) @binding(2) var<storage, read> mask: array<f32>;       // [H][W] (flags bit 0)
@group(0) @binding(3) var<storage, read_write> h4: array<vec4<f32>>; // (x, y, x², y²)
@group(0) @binding(4) var<storage, read_write> hxy: array<f32>;

// (rendered, target) of channel `ch` at column `c` of the row starting at pixel `base`,
// times the mask; 0 outside the row (zero padding).
fn masked_pair(base: u32, c: i32, ch: u32) -> vec2<f32> {
    if c < 0 || c >= i32(pc.width) {
        return vec2<f32>(0.0);
    }
    let p = base + u32(c);
    var x = rendered[p * 3u + ch];
    var y = target_img[p * 3u + ch];
    if (pc.flags & 1u) != 0u {
        let mv = mask[p];
        x = x * mv;
        y = y * mv;
    }
    return vec2<f32>(x, y);
}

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
    // An 11-pixel window that slides along the run; every index is a constant once the
    // short loops unroll, so it stays in registers (see photometric_ssim.wgsl).
    var wx: array<f32, 11>;
    var wy: array<f32, 11>;
    for (var k = 0u; k < 10u; k++) {
        let xy = masked_pair(base, col0 + i32(k) - RADIUS, ch);
        wx[k + 1u] = xy.x;
        wy[k + 1u] = xy.y;
    }
    for (var r = 0u; r < RUN; r++) {
        let col = col0 + i32(r);
        if col >= w {
            break;
        }
        for (var k = 0u; k < 10u; k++) {
            wx[k] = wx[k + 1u];
            wy[k] = wy[k + 1u];
        }
        let xy = masked_pair(base, col + RADIUS, ch);
        wx[10] = xy.x;
        wy[10] = xy.y;
        var sx = 0.0;
        var sy = 0.0;
        var sxx = 0.0;
        var syy = 0.0;
        var sxy = 0.0;
        for (var k = 0u; k < 11u; k++) {
            let x = wx[k];
            let y = wy[k];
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
