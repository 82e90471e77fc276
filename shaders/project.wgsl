// Projection + culling (raster/project.rs; CPU twin raster::reference::project): per
// Gaussian, the screen centre, conic and opacity, depth, opacity-aware half extents
// (0 = culled) and, in SH mode, the view-dependent RGB colour.
// Every float op mirrors the twin; non-finite inputs are culled, never propagated.

#include "project_params.wgsl"

@group(0) @binding(0) var<storage, read> means: array<f32>;          // [N][3]
@group(0) @binding(1) var<storage, read> quats: array<vec4<f32>>;    // [N] wxyz
@group(0) @binding(2) var<storage, read> scales: array<f32>;         // [N][3] log or linear
@group(0) @binding(3) var<storage, read> opacities: array<f32>;      // [N] logit or linear
@group(0) @binding(4) var<storage, read> sh: array<f32>;             // [N][K][3] or colours [N][3]
@group(0) @binding(5) var<storage, read> features: array<u32>;       // [N][D] f32 or [N][D/2] f16x2
@group(0) @binding(6) var<storage, read_write> means2d: array<vec2<f32>>;
@group(0) @binding(7) var<storage, read_write> radii: array<vec2<i32>>;
@group(0) @binding(8) var<storage, read_write> depths: array<f32>;
@group(0) @binding(9) var<storage, read_write> conic_opacity: array<vec4<f32>>;
@group(0) @binding(10) var<storage, read_write> colors: array<f32>;  // [N][3], SH mode only

const ALPHA_MIN: f32 = 0.003921569;   // 1/255 as f32
const NEAR: f32 = 0.01;
const FAR: f32 = 1e10;
const BLUR: f32 = 0.3;
const C0: f32 = 0.28209479177387814;
const C1: f32 = 0.4886025119029199;

fn finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn cull(i: u32) {
    means2d[i] = vec2<f32>(0.0);
    radii[i] = vec2<i32>(0);
    depths[i] = 0.0;
    conic_opacity[i] = vec4<f32>(0.0);
    if (pc.flags & 4u) == 0u {
        colors[i * 3u] = 0.0;
        colors[i * 3u + 1u] = 0.0;
        colors[i * 3u + 2u] = 0.0;
    }
}

#include "sh_basis.wgsl"

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if i >= pc.n {
        return;
    }
    let mean = vec3<f32>(means[i * 3u], means[i * 3u + 1u], means[i * 3u + 2u]);
    var s = vec3<f32>(scales[i * 3u], scales[i * 3u + 1u], scales[i * 3u + 2u]);
    var o = opacities[i];
    // Raw parameters must be finite (an infinite log-scale or logit is culled too).
    var ok = finite(mean.x) && finite(mean.y) && finite(mean.z) && finite(s.x) && finite(s.y)
        && finite(s.z) && finite(o);
    if (pc.flags & 1u) == 0u {
        s = exp(s);
    }
    if (pc.flags & 2u) == 0u {
        o = 1.0 / (1.0 + exp(-o));
    }
    ok = ok && finite(s.x) && finite(s.y) && finite(s.z) && s.x >= 0.0 && s.y >= 0.0 && s.z >= 0.0;
    if !ok || !(o >= ALPHA_MIN) {
        cull(i);
        return;
    }
    let pcam = vec3<f32>(
        dot(pc.rot0.xyz, mean) + pc.rot0.w,
        dot(pc.rot1.xyz, mean) + pc.rot1.w,
        dot(pc.rot2.xyz, mean) + pc.rot2.w,
    );
    let z = pcam.z;
    if !(z >= NEAR && z <= FAR) {
        cull(i);
        return;
    }
    let q = quats[i];
    let n2 = dot(q, q);
    if !(finite(n2) && n2 > 1e-24) {
        cull(i);
        return;
    }
    let qn = q / sqrt(n2);
    let w = qn.x;
    let x = qn.y;
    let y = qn.z;
    let zq = qn.w;
    // Rows of R.
    let r0 = vec3<f32>(1.0 - 2.0 * (y * y + zq * zq), 2.0 * (x * y - w * zq), 2.0 * (x * zq + w * y));
    let r1 = vec3<f32>(2.0 * (x * y + w * zq), 1.0 - 2.0 * (x * x + zq * zq), 2.0 * (y * zq - w * x));
    let r2 = vec3<f32>(2.0 * (x * zq - w * y), 2.0 * (y * zq + w * x), 1.0 - 2.0 * (x * x + y * y));
    // M = R·diag(s), Σ = M·Mᵀ.
    let m0 = r0 * s;
    let m1 = r1 * s;
    let m2 = r2 * s;
    let sig = mat3x3<f32>(
        vec3<f32>(dot(m0, m0), dot(m1, m0), dot(m2, m0)),
        vec3<f32>(dot(m0, m1), dot(m1, m1), dot(m2, m1)),
        vec3<f32>(dot(m0, m2), dot(m1, m2), dot(m2, m2)),
    );
    // W as a WGSL (column-major) matrix: columns are W's columns.
    let wm = transpose(mat3x3<f32>(pc.rot0.xyz, pc.rot1.xyz, pc.rot2.xyz));
    let sc = wm * sig * transpose(wm);
    let rz = 1.0 / z;
    let ux = min(max(pcam.x * rz, -pc.lim.x), pc.lim.y);
    let uy = min(max(pcam.y * rz, -pc.lim.z), pc.lim.w);
    let fx = pc.intr.x;
    let fy = pc.intr.y;
    let j0 = vec3<f32>(fx * rz, 0.0, -fx * ux * rz);
    let j1 = vec3<f32>(0.0, fy * rz, -fy * uy * rz);
    let sj0 = sc * j0;   // Σc symmetric: (J·Σc) rows = Σc·J rows
    let sj1 = sc * j1;
    let cxx = dot(j0, sj0) + BLUR;
    let cxy = dot(j0, sj1);
    let cyy = dot(j1, sj1) + BLUR;
    let det = cxx * cyy - cxy * cxy;
    if !(finite(det) && det > 0.0) {
        cull(i);
        return;
    }
    let conic = vec3<f32>(cyy / det, -cxy / det, cxx / det);
    let m2d = vec2<f32>(fx * pcam.x * rz + pc.intr.z, fy * pcam.y * rz + pc.intr.w);
    let extend = sqrt(2.0 * log(o / ALPHA_MIN));
    let rx = ceil(extend * sqrt(cxx));
    let ry = ceil(extend * sqrt(cyy));
    let allf = finite(conic.x) && finite(conic.y) && finite(conic.z) && finite(m2d.x)
        && finite(m2d.y) && finite(rx) && finite(ry);
    let wf = f32(pc.width);
    let hf = f32(pc.height);
    if !allf || rx <= 0.0 || ry <= 0.0 || m2d.x + rx <= 0.0 || m2d.x - rx >= wf
        || m2d.y + ry <= 0.0 || m2d.y - ry >= hf {
        cull(i);
        return;
    }
    // Features and colours must be finite as well (the twin culls such Gaussians).
    let d = pc.feature_dim;
    if (pc.flags & 8u) != 0u {
        let words = (d + 1u) / 2u;
        for (var k = 0u; k < words; k++) {
            let v = unpack2x16float(features[i * words + k]);
            if !finite(v.x) || !finite(v.y) {
                cull(i);
                return;
            }
        }
    } else {
        for (var k = 0u; k < d; k++) {
            if !finite(bitcast<f32>(features[i * d + k])) {
                cull(i);
                return;
            }
        }
    }
    if (pc.flags & 4u) == 0u {
        let nk = (pc.sh_degree + 1u) * (pc.sh_degree + 1u);
        var dir = vec3<f32>(0.0);
        let v = mean - pc.center.xyz;
        let len = sqrt(dot(v, v));
        if finite(len) && len > 1e-12 {
            dir = v / len;
        }
        var col = vec3<f32>(0.5);
        for (var k = 0u; k < nk; k++) {
            let b = sh_basis(k, dir);
            let base = (i * nk + k) * 3u;
            col += b * vec3<f32>(sh[base], sh[base + 1u], sh[base + 2u]);
        }
        if !(finite(col.x) && finite(col.y) && finite(col.z)) {
            cull(i);
            return;
        }
        col = max(col, vec3<f32>(0.0));
        colors[i * 3u] = col.x;
        colors[i * 3u + 1u] = col.y;
        colors[i * 3u + 2u] = col.z;
    }
    let cap = min(f32(pc.width + pc.height) + 32.0, 1e9);
    means2d[i] = m2d;
    radii[i] = vec2<i32>(i32(min(rx, cap)), i32(min(ry, cap)));
    depths[i] = z;
    conic_opacity[i] = vec4<f32>(conic, o);
}
