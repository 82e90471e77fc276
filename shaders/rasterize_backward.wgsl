// Backward compositing (raster/backward.rs; CPU twin raster::reference::backward): one
// workgroup of 256 lanes per tile, one lane per pixel, walking back to front from each
// pixel's final transmittance. Per splat, the lanes of a subgroup sum their gradients
// (subgroupAdd) and one lane adds them to the per-Gaussian record with atomicAdd on atomic<f32> (needs shaderBufferFloat32AtomicAdd).
// Record layout, stride 9 + C + D floats: mean2d.xy, conic abc, opacity, depth,
// |mean2d| abs-sum xy, colour[C], feature[D] (the twin's order).
// The compare-and-swap twin of this file is rasterize_backward_cas.wgsl (keep in step).

struct Params {
    width: u32,
    height: u32,
    tiles_x: u32,
    channels: u32,
    feature_dim: u32,
    flags: u32,         // 8: f16 features; 1<<16: detach feature geometry;
                        // 1<<17..1<<20: a colour / feature / depth / alpha loss is present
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
@group(0) @binding(7) var<storage, read> out_depth: array<f32>;
@group(0) @binding(8) var<storage, read> out_t: array<f32>;
@group(0) @binding(9) var<storage, read> out_n: array<u32>;
@group(0) @binding(10) var<storage, read> g_color: array<f32>;
@group(0) @binding(11) var<storage, read> g_feat: array<f32>;
@group(0) @binding(12) var<storage, read> g_depth: array<f32>;
@group(0) @binding(13) var<storage, read> g_alpha: array<f32>;
@group(0) @binding(14) var<storage, read_write> grads: array<atomic<f32>>;

const ALPHA_MIN: f32 = 0.003921569;
const ALPHA_MAX: f32 = 0.99;

fn add_grad(i: u32, v: f32) {
    if v != 0.0 {
        atomicAdd(&grads[i], v);
    }
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(local_invocation_index) li: u32,
        @builtin(subgroup_size) sg_size: u32,
        @builtin(subgroup_invocation_id) sg_id: u32) {
    let tile = wg.x + wg.y * pc.tiles_x;
    let px = (wg.x * 16u) + (li % 16u);
    let py = (wg.y * 16u) + (li / 16u);
    let inside = px < pc.width && py < pc.height;
    let pix = select(0u, py * pc.width + px, inside);
    let pf = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);
    let range = ranges[tile];
    let c = pc.channels;
    let d = pc.feature_dim;
    let f16f = (pc.flags & 8u) != 0u;
    let detach = (pc.flags & 65536u) != 0u;
    let words = (d + 1u) / 2u;
    let stride = 9u + c + d;

    var last = 0u;
    var t_final = 1.0;
    var v_c = vec4<f32>(0.0);
    var s_c = vec4<f32>(0.0);
    var v_f: array<f32, 32>;
    var s_f: array<f32, 32>;
    for (var k = 0u; k < 32u; k++) {
        v_f[k] = 0.0;
        s_f[k] = 0.0;
    }
    var v_a = 0.0;
    var v_dacc = 0.0;
    if inside {
        last = out_n[pix];
        t_final = out_t[pix];
        let al = 1.0 - t_final;
        if (pc.flags & 131072u) != 0u {
            for (var ch = 0u; ch < c; ch++) {
                v_c[ch] = g_color[pix * c + ch];
            }
        }
        for (var ch = 0u; ch < c; ch++) {
            s_c[ch] = t_final * pc.background[ch];
        }
        if (pc.flags & 262144u) != 0u {
            for (var k = 0u; k < d; k++) {
                v_f[k] = g_feat[pix * d + k];
            }
        }
        if (pc.flags & 1048576u) != 0u {
            v_a = g_alpha[pix];
        }
        if (pc.flags & 524288u) != 0u && al > 0.0 {
            let ge = g_depth[pix];
            v_dacc = ge / al;
            v_a -= ge * out_depth[pix] / al;
        }
    }
    var s_z = 0.0;
    var tr = t_final;

    var be = range.x + subgroupMax(last);
    loop {
        if be <= range.x {
            break;
        }
        let bs = select(range.x, be - sg_size, be - range.x > sg_size);
        let cnt = be - bs;
        // Lane l loads splat bs + l whole; the batch is shared with shuffles.
        var g = 0u;
        var m = vec2<f32>(0.0);
        var co = vec4<f32>(0.0);
        var col = vec4<f32>(0.0);
        var zl = 0.0;
        var fl: array<f32, 32>;
        if sg_id < cnt {
            g = ids[bs + sg_id];
            m = means2d[g];
            co = conic_opacity[g];
            zl = depths[g];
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
        for (var jj = 0u; jj < cnt; jj++) {
            let j = cnt - 1u - jj;
            let mj = subgroupShuffle(m, j);
            let cj = subgroupShuffle(co, j);
            let pos = bs + j - range.x;
            var valid = inside && pos < last;
            let dl = mj - pf;
            let sigma = 0.5 * (cj.x * dl.x * dl.x + cj.z * dl.y * dl.y) + cj.y * dl.x * dl.y;
            valid = valid && sigma >= 0.0;
            let gs = exp(-sigma);
            let alpha = min(cj.w * gs, ALPHA_MAX);
            valid = valid && alpha >= ALPHA_MIN;
            if !subgroupAny(valid) {
                continue;
            }
            let gj = subgroupShuffle(g, j);
            let colj = subgroupShuffle(col, j);
            let zj = subgroupShuffle(zl, j);
            var wgt = 0.0;
            var ra = 1.0;
            var v_alpha = 0.0;
            if valid {
                ra = 1.0 / (1.0 - alpha);
                tr *= ra;
                wgt = alpha * tr;
                v_alpha = v_a * t_final * ra;
                for (var ch = 0u; ch < c; ch++) {
                    v_alpha += (colj[ch] * tr - s_c[ch] * ra) * v_c[ch];
                    s_c[ch] += wgt * colj[ch];
                }
            }
            let base = gj * stride;
            for (var ch = 0u; ch < c; ch++) {
                let s = subgroupAdd(wgt * v_c[ch]);
                if sg_id == 0u {
                    add_grad(base + 9u + ch, s);
                }
            }
            var v_alpha_f = 0.0;
            for (var k = 0u; k < d; k++) {
                let f = subgroupShuffle(fl[k], j);
                if valid {
                    v_alpha_f += (f * tr - s_f[k] * ra) * v_f[k];
                    s_f[k] += wgt * f;
                }
                let s = subgroupAdd(wgt * v_f[k]);
                if sg_id == 0u {
                    add_grad(base + 9u + c + k, s);
                }
            }
            var gm = vec2<f32>(0.0);
            var gconic = vec3<f32>(0.0);
            var gop = 0.0;
            var gz = 0.0;
            if valid {
                if !detach {
                    v_alpha += v_alpha_f;
                }
                gz = wgt * v_dacc;
                v_alpha += (zj * tr - s_z * ra) * v_dacc;
                s_z += wgt * zj;
                if cj.w * gs <= ALPHA_MAX {
                    gop = gs * v_alpha;
                    let v_sigma = -cj.w * gs * v_alpha;
                    gconic = vec3<f32>(0.5 * dl.x * dl.x, dl.x * dl.y, 0.5 * dl.y * dl.y) * v_sigma;
                    gm = vec2<f32>(cj.x * dl.x + cj.y * dl.y, cj.y * dl.x + cj.z * dl.y) * v_sigma;
                }
            }
            let sm = subgroupAdd(gm);
            let sc = subgroupAdd(gconic);
            let so = subgroupAdd(gop);
            let sz = subgroupAdd(gz);
            let sa = subgroupAdd(abs(gm));
            if sg_id == 0u {
                add_grad(base, sm.x);
                add_grad(base + 1u, sm.y);
                add_grad(base + 2u, sc.x);
                add_grad(base + 3u, sc.y);
                add_grad(base + 4u, sc.z);
                add_grad(base + 5u, so);
                add_grad(base + 6u, sz);
                add_grad(base + 7u, sa.x);
                add_grad(base + 8u, sa.y);
            }
        }
        be = bs;
    }
}
