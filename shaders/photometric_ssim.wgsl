// Photometric loss, pass 2: vertical 11-tap blur of pass 1's maps → μx, μy, E[x²], E[y²],
// E[xy]; the SSIM map and its partials with respect to μx, E[x²] and E[xy].
#include "photometric_common.wgsl"

@group(0) @binding(0) var<storage, read> h4: array<vec4<f32>>;   // (x, y, x², y²) row-blurred
@group(0) @binding(1) var<storage, read> hxy: array<f32>;
@group(0) @binding(2) var<storage, read_write> d3: array<vec4<f32>>; // (∂S/∂μx, ∂S/∂E[x²], ∂S/∂E[xy], 0)
@group(0) @binding(3) var<storage, read_write> smap: array<f32>;   // S

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear(gid, nwg);
    if i < pc.n {
        let p = i / 3u;
        let row = i32(p / pc.width);
        let h = i32(pc.height);
        let stride = 3 * i32(pc.width);
        var e4 = vec4<f32>(0.0);
        var exy = 0.0;
        for (var k = 0; k < 11; k++) {
            let r = row + k - RADIUS;
            if r >= 0 && r < h {
                let j = u32(i32(i) + stride * (k - RADIUS));
                let g = WIN[k];
                e4 += g * h4[j];
                exy += g * hxy[j];
            }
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
        d3[i] = vec4<f32>(d_mu, d_xx, d_xy, 0.0);
        smap[i] = s;
    }
}
