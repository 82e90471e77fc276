// Photometric loss, pass 2: vertical 11-tap blur of pass 1's maps → μx, μy, E[x²], E[y²],
// E[xy]; the SSIM map and its partials with respect to μx, E[x²] and E[xy].
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> hx: array<f32>;
@group(0) @binding(1) var<storage, read> hy: array<f32>;
@group(0) @binding(2) var<storage, read> hxx: array<f32>;
@group(0) @binding(3) var<storage, read> hyy: array<f32>;
@group(0) @binding(4) var<storage, read> hxy: array<f32>;
@group(0) @binding(5) var<storage, read_write> d_mu: array<f32>;   // ∂S/∂μx
@group(0) @binding(6) var<storage, read_write> d_xx: array<f32>;   // ∂S/∂E[x²]
@group(0) @binding(7) var<storage, read_write> d_xy: array<f32>;   // ∂S/∂E[xy]
@group(0) @binding(8) var<storage, read_write> smap: array<f32>;   // S

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear(gid, nwg);
    if i < pc.n {
        let p = i / 3u;
        let row = i32(p / pc.width);
        let h = i32(pc.height);
        let stride = 3 * i32(pc.width);
        var mx = 0.0;
        var my = 0.0;
        var exx = 0.0;
        var eyy = 0.0;
        var exy = 0.0;
        for (var k = 0; k < 11; k++) {
            let r = row + k - RADIUS;
            if r >= 0 && r < h {
                let j = u32(i32(i) + stride * (k - RADIUS));
                let g = WIN[k];
                mx += g * hx[j];
                my += g * hy[j];
                exx += g * hxx[j];
                eyy += g * hyy[j];
                exy += g * hxy[j];
            }
        }
        let mx2 = mx * mx;
        let my2 = my * my;
        let mxy = mx * my;
        let a1 = 2.0 * mxy + C1;
        let a2 = 2.0 * (exy - mxy) + C2;
        let b1 = mx2 + my2 + C1;
        let b2 = (exx - mx2) + (eyy - my2) + C2;
        let den = b1 * b2;
        let s = (a1 * a2) / den;
        d_mu[i] = (2.0 * my * (a2 - a1)) / den - 2.0 * mx * s * (1.0 / b1 - 1.0 / b2);
        d_xx[i] = -s / b2;
        d_xy[i] = (2.0 * a1) / den;
        smap[i] = s;
    }
}
