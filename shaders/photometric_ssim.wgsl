// Photometric loss, pass 2: vertical 11-tap blur of pass 1's maps → μx, μy, E[x²], E[y²],
// E[xy]; the SSIM map and its partials with respect to μx, E[x²] and E[xy]. One lane per
// run of RUN rows of one element column (consecutive lanes: consecutive elements of a
// row), each of its RUN + 10 taps loaded once into a sliding window (same per-output
// order of sums as one lane per element).
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> h4: array<vec4<f32>>;   // (x, y, x², y²) row-blurred
@group(0) @binding(1) var<storage, read> hxy: array<f32>;
@group(0) @binding(2) var<storage, read_write> d3: array<vec4<f32>>; // (∂S/∂μx, ∂S/∂E[x²], ∂S/∂E[xy], 0)
@group(0) @binding(3) var<storage, read_write> smap: array<f32>;   // S

// Pass 1's maps of element column `e` at row `r`; zeros outside the image (zero padding).
struct Taps {
    m: vec4<f32>,
    xy: f32,
}

fn taps_at_row(r: i32, cols: u32, e: u32) -> Taps {
    if r < 0 || r >= i32(pc.height) {
        return Taps(vec4<f32>(0.0), 0.0);
    }
    let j = u32(r) * cols + e;
    return Taps(h4[j], hxy[j]);
}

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
    // An 11-row window that slides down the run: every index below is a constant once the
    // short loops unroll, so the window stays in registers (lavapipe keeps a private array
    // indexed by a loop counter of the rolled RUN loop on the stack and gathers it per lane).
    var w4: array<vec4<f32>, 11>;
    var wxy: array<f32, 11>;
    for (var k = 0u; k < 10u; k++) {
        let tap = taps_at_row(row0 + i32(k) - RADIUS, cols, e);
        w4[k + 1u] = tap.m;
        wxy[k + 1u] = tap.xy;
    }
    for (var q = 0u; q < RUN; q++) {
        let row = row0 + i32(q);
        if row >= h {
            break;
        }
        for (var k = 0u; k < 10u; k++) {
            w4[k] = w4[k + 1u];
            wxy[k] = wxy[k + 1u];
        }
        let tap = taps_at_row(row + RADIUS, cols, e);
        w4[10] = tap.m;
        wxy[10] = tap.xy;
        var e4 = vec4<f32>(0.0);
        var exy = 0.0;
        for (var k = 0u; k < 11u; k++) {
            let g = WIN[k];
            e4 += g * w4[k];
            exy += g * wxy[k];
        }
        let mx = e4.x;
        let my = e4.y;
        let exx = e4.z;
        let eyy = e4.w;
        let mx2 = mx * mx;
        let my2 = my * my;
        let mxy = mx * my;
        let a1 = 2.0 * mxy + C1;
        let a2 = 2.0 * (exy - mxy) + C2;
        let b1 = mx2 + my2 + C1;
        let b2 = (exx - mx2) + (eyy - my2) + C2;
        let den = b1 * b2;
        let s = (a1 * a2) / den;
        let d_mu = (2.0 * my * (a2 - a1)) / den - 2.0 * mx * s * (1.0 / b1 - 1.0 / b2);
        let d_xx = -s / b2;
        let d_xy = (2.0 * a1) / den;
        let i = u32(row) * cols + e;
        d3[i] = vec4<f32>(d_mu, d_xx, d_xy, 0.0);
        smap[i] = s;
    }
}
