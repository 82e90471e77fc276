// Forward compositing (raster/forward.rs; CPU twin raster::reference::forward): one
// workgroup of 256 lanes per 16×16 tile, one lane per pixel, front to back.
// Splat geometry is loaded one splat per lane and shared with subgroupShuffle (fast on
// lavapipe, DESIGN §7); no subgroup size is assumed (256 is a multiple of all of them).
// Colours and features are loaded per lane too and shuffled only when some lane of the
// subgroup takes the splat.

struct Params {
    width: u32,
    height: u32,
    tiles_x: u32,
    channels: u32,      // C ≤ 4
    feature_dim: u32,   // D ≤ 32
    flags: u32,         // 8: f16 features
    _pad0: u32,
    _pad1: u32,
    background: vec4<f32>,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> ranges: array<vec2<u32>>;
@group(0) @binding(1) var<storage, read> ids: array<u32>;
@group(0) @binding(2) var<storage, read> means2d: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read> conic_opacity: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> depths: array<f32>;
@group(0) @binding(5) var<storage, read> colors: array<f32>;
@group(0) @binding(6) var<storage, read> features: array<u32>;
@group(0) @binding(7) var<storage, read_write> out_color: array<f32>;    // [H][W][C]
@group(0) @binding(8) var<storage, read_write> out_feat: array<f32>;     // [H][W][D]
@group(0) @binding(9) var<storage, read_write> out_depth: array<f32>;    // [H][W] expected
@group(0) @binding(10) var<storage, read_write> out_alpha: array<f32>;   // [H][W]
@group(0) @binding(11) var<storage, read_write> out_t: array<f32>;       // [H][W] final T
@group(0) @binding(12) var<storage, read_write> out_n: array<u32>;       // [H][W]

const ALPHA_MIN: f32 = 0.003921569;
const ALPHA_MAX: f32 = 0.99;
const T_MIN: f32 = 1e-4;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(local_invocation_index) li: u32,
        @builtin(subgroup_size) sg_size: u32,
        @builtin(subgroup_invocation_id) sg_id: u32) {
    let tile = wg.x + wg.y * pc.tiles_x;
    let px = (wg.x * 16u) + (li % 16u);
    let py = (wg.y * 16u) + (li / 16u);
    let inside = px < pc.width && py < pc.height;
    let pix = py * pc.width + px;
    let pf = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);
    let range = ranges[tile];
    let c = pc.channels;
    let d = pc.feature_dim;
    let f16f = (pc.flags & 8u) != 0u;
    let words = (d + 1u) / 2u;

    var acc_c = vec4<f32>(0.0);
    var acc_f: array<f32, 32>;
    for (var k = 0u; k < 32u; k++) {
        acc_f[k] = 0.0;
    }
    var acc_z = 0.0;
    var tr = 1.0;
    var last = 0u;
    var done = !inside;

    var b = range.x;
    loop {
        if b >= range.y || subgroupAll(done) {
            break;
        }
        // Lane l loads splat b + l whole: geometry, colour, depth and features; the batch
        // is then shared with shuffles (per-lane loads beat per-pair storage reads).
        let idx = b + sg_id;
        var m = vec2<f32>(0.0);
        var co = vec4<f32>(0.0);
        var col = vec4<f32>(0.0);
        var z = 0.0;
        var fl: array<f32, 32>;
        if idx < range.y {
            let g = ids[idx];
            m = means2d[g];
            co = conic_opacity[g];
            z = depths[g];
            for (var ch = 0u; ch < c; ch++) {
                col[ch] = colors[g * c + ch];
            }
            if f16f {
                for (var k = 0u; k < words; k++) {
                    let v = unpack2x16float(features[g * words + k]);
                    fl[2u * k] = v.x;
                    fl[2u * k + 1u] = v.y;
                }
            } else {
                for (var k = 0u; k < d; k++) {
                    fl[k] = bitcast<f32>(features[g * d + k]);
                }
            }
        }
        let cnt = min(sg_size, range.y - b);
        for (var j = 0u; j < cnt; j++) {
            let mj = subgroupShuffle(m, j);
            let cj = subgroupShuffle(co, j);
            var contrib = false;
            var alpha = 0.0;
            if !done {
                let dl = mj - pf;
                let sigma = 0.5 * (cj.x * dl.x * dl.x + cj.z * dl.y * dl.y) + cj.y * dl.x * dl.y;
                alpha = min(cj.w * exp(-sigma), ALPHA_MAX);
                if sigma >= 0.0 && alpha >= ALPHA_MIN {
                    if tr * (1.0 - alpha) < T_MIN {
                        done = true;
                    } else {
                        contrib = true;
                    }
                }
            }
            if !subgroupAny(contrib) {
                continue;
            }
            let w = select(0.0, alpha * tr, contrib);
            acc_c += w * subgroupShuffle(col, j);
            acc_z += w * subgroupShuffle(z, j);
            for (var k = 0u; k < d; k++) {
                acc_f[k] += w * subgroupShuffle(fl[k], j);
            }
            if contrib {
                tr = tr * (1.0 - alpha);
                last = b - range.x + j + 1u;
            }
        }
        b += sg_size;
    }
    if !inside {
        return;
    }
    for (var ch = 0u; ch < c; ch++) {
        out_color[pix * c + ch] = acc_c[ch] + tr * pc.background[ch];
    }
    for (var k = 0u; k < d; k++) {
        out_feat[pix * d + k] = acc_f[k];
    }
    let al = 1.0 - tr;
    out_alpha[pix] = al;
    out_depth[pix] = select(0.0, acc_z / al, al > 0.0);
    out_t[pix] = tr;
    out_n[pix] = last;
}
