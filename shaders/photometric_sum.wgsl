// Photometric loss, pass 5: lane l of LANES sums the SSIM map and |x − y| over the elements
// l, l + LANES, l + 2·LANES, … in order (neighbouring lanes read neighbouring words; no
// barriers, no atomics: deterministic) into partials[l] = (Σ S, Σ |x − y|).
#include "photometric_common.wgsl"

const LANES: u32 = 4096u;   // photometric::SUM_LANES

@group(0) @binding(0) var<storage, read> smap: array<f32>;
@group(0) @binding(1) var<storage, read> rendered: array<f32>;
@group(0) @binding(2) var<storage, read> target_img: array<f32>;
@group(0) @binding(3) var<storage, read> mask: array<f32>;
@group(0) @binding(4) var<storage, read_write> partials: array<f32>;  // [LANES][2]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let l = gid.x;
    if l >= LANES {
        return;
    }
    var s = 0.0;
    var a = 0.0;
    for (var i = l; i < pc.n; i += LANES) {
        s += smap[i];
        var x = rendered[i];
        var y = target_img[i];
        if (pc.flags & 1u) != 0u {
            let mv = mask[i / 3u];
            x = x * mv;
            y = y * mv;
        }
        a += abs(x - y);
    }
    partials[2u * l] = s;
    partials[2u * l + 1u] = a;
}
