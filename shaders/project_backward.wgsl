// VJP of the projection (raster/project.rs; CPU twin reference::project_one_vjp and
// reference::sh::colors_from_sh_vjp): per visible Gaussian, from the compositor's gradient
// record (mean2d, conic, opacity, depth, …, colour) to the parameters' gradients, in the
// parameterisation the flags name (log scales / logits unless LINEAR_*). Culled Gaussians
// get zeros. Mirrors the twin's formulas term by term.

#include "project_params.wgsl"

@group(0) @binding(0) var<storage, read> means: array<f32>;
@group(0) @binding(1) var<storage, read> quats: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> scales: array<f32>;
@group(0) @binding(3) var<storage, read> opacities: array<f32>;
@group(0) @binding(4) var<storage, read> sh: array<f32>;
@group(0) @binding(5) var<storage, read> radii: array<vec2<i32>>;
@group(0) @binding(6) var<storage, read> grads: array<f32>;
@group(0) @binding(7) var<storage, read_write> v_means: array<f32>;     // [N][3]
@group(0) @binding(8) var<storage, read_write> v_quats: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> v_scales: array<f32>;    // [N][3]
@group(0) @binding(10) var<storage, read_write> v_opac: array<f32>;     // [N]
@group(0) @binding(11) var<storage, read_write> v_sh: array<f32>;       // [N][K][3] (SH mode)

const BLUR: f32 = 0.3;
const C0: f32 = 0.28209479177387814;
const C1: f32 = 0.4886025119029199;

#include "sh_basis.wgsl"

// ∂Y_k/∂d (d treated as free).
fn sh_basis_grad(k: u32, d: vec3<f32>) -> vec3<f32> {
    let x = d.x;
    let y = d.y;
    let z = d.z;
    let xx = x * x;
    let yy = y * y;
    let zz = z * z;
    switch k {
        case 1u: { return vec3<f32>(0.0, -C1, 0.0); }
        case 2u: { return vec3<f32>(0.0, 0.0, C1); }
        case 3u: { return vec3<f32>(-C1, 0.0, 0.0); }
        case 4u: { return 1.0925484305920792 * vec3<f32>(y, x, 0.0); }
        case 5u: { return -1.0925484305920792 * vec3<f32>(0.0, z, y); }
        case 6u: { return 0.31539156525252005 * vec3<f32>(-2.0 * x, -2.0 * y, 4.0 * z); }
        case 7u: { return -1.0925484305920792 * vec3<f32>(z, 0.0, x); }
        case 8u: { return 0.5462742152960396 * vec3<f32>(2.0 * x, -2.0 * y, 0.0); }
        case 9u: { return -0.5900435899266435 * vec3<f32>(6.0 * x * y, 3.0 * xx - 3.0 * yy, 0.0); }
        case 10u: { return 2.890611442640554 * vec3<f32>(y * z, x * z, x * y); }
        case 11u: { return -0.4570457994644658 * vec3<f32>(-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z); }
        case 12u: { return 0.3731763325901154 * vec3<f32>(-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy); }
        case 13u: { return -0.4570457994644658 * vec3<f32>(4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z); }
        case 14u: { return 1.445305721320277 * vec3<f32>(2.0 * x * z, -2.0 * y * z, xx - yy); }
        case 15u: { return -0.5900435899266435 * vec3<f32>(3.0 * xx - 3.0 * yy, -6.0 * x * y, 0.0); }
        default: { return vec3<f32>(0.0); }
    }
}

// Row i, column j of a WGSL (column-major) matrix.
fn el(m: mat3x3<f32>, i: u32, j: u32) -> f32 {
    return m[j][i];
}

fn zero_out(i: u32, nk: u32) {
    v_means[i * 3u] = 0.0;
    v_means[i * 3u + 1u] = 0.0;
    v_means[i * 3u + 2u] = 0.0;
    v_quats[i] = vec4<f32>(0.0);
    v_scales[i * 3u] = 0.0;
    v_scales[i * 3u + 1u] = 0.0;
    v_scales[i * 3u + 2u] = 0.0;
    v_opac[i] = 0.0;
    if (pc.flags & 4u) == 0u {
        for (var k = 0u; k < nk * 3u; k++) {
            v_sh[i * nk * 3u + k] = 0.0;
        }
    }
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if i >= pc.n {
        return;
    }
    let nk = (pc.sh_degree + 1u) * (pc.sh_degree + 1u);
    let rad = radii[i];
    if rad.x <= 0 || rad.y <= 0 {
        zero_out(i, nk);
        return;
    }
    let gb = i * pc.grad_stride;
    let g_m2d = vec2<f32>(grads[gb], grads[gb + 1u]);
    let g_conic = vec3<f32>(grads[gb + 2u], grads[gb + 3u], grads[gb + 4u]);
    let g_op = grads[gb + 5u];
    let g_depth = grads[gb + 6u];

    let mean = vec3<f32>(means[i * 3u], means[i * 3u + 1u], means[i * 3u + 2u]);
    var s = vec3<f32>(scales[i * 3u], scales[i * 3u + 1u], scales[i * 3u + 2u]);
    if (pc.flags & 1u) == 0u {
        s = exp(s);
    }
    var o = opacities[i];
    if (pc.flags & 2u) == 0u {
        o = 1.0 / (1.0 + exp(-o));
    }
    let pcam = vec3<f32>(
        dot(pc.rot0.xyz, mean) + pc.rot0.w,
        dot(pc.rot1.xyz, mean) + pc.rot1.w,
        dot(pc.rot2.xyz, mean) + pc.rot2.w,
    );
    let q = quats[i];
    let qnorm = sqrt(dot(q, q));
    let qn = q / qnorm;
    let w = qn.x;
    let x = qn.y;
    let y = qn.z;
    let zq = qn.w;
    let r0 = vec3<f32>(1.0 - 2.0 * (y * y + zq * zq), 2.0 * (x * y - w * zq), 2.0 * (x * zq + w * y));
    let r1 = vec3<f32>(2.0 * (x * y + w * zq), 1.0 - 2.0 * (x * x + zq * zq), 2.0 * (y * zq - w * x));
    let r2 = vec3<f32>(2.0 * (x * zq - w * y), 2.0 * (y * zq + w * x), 1.0 - 2.0 * (x * x + y * y));
    let rm = transpose(mat3x3<f32>(r0, r1, r2));
    let mm = rm * mat3x3<f32>(vec3<f32>(s.x, 0.0, 0.0), vec3<f32>(0.0, s.y, 0.0), vec3<f32>(0.0, 0.0, s.z));
    let sig = mm * transpose(mm);
    let wm = transpose(mat3x3<f32>(pc.rot0.xyz, pc.rot1.xyz, pc.rot2.xyz));
    let sc = wm * sig * transpose(wm);
    let z = pcam.z;
    let rz = 1.0 / z;
    let rz2 = rz * rz;
    let xr = pcam.x * rz;
    let yr = pcam.y * rz;
    let ux = min(max(xr, -pc.lim.x), pc.lim.y);
    let uy = min(max(yr, -pc.lim.z), pc.lim.w);
    let in_x = xr >= -pc.lim.x && xr <= pc.lim.y;
    let in_y = yr >= -pc.lim.z && yr <= pc.lim.w;
    let fx = pc.intr.x;
    let fy = pc.intr.y;
    // J (2×3) as a WGSL mat3x2: three columns of two rows.
    let jm = mat3x2<f32>(vec2<f32>(fx * rz, 0.0), vec2<f32>(0.0, fy * rz), vec2<f32>(-fx * ux * rz, -fy * uy * rz));
    let cov = jm * sc * transpose(jm);
    let cxx = cov[0][0] + BLUR;
    let cxy = cov[1][0];
    let cyy = cov[1][1] + BLUR;
    let det = cxx * cyy - cxy * cxy;
    let cm = mat2x2<f32>(vec2<f32>(cyy / det, -cxy / det), vec2<f32>(-cxy / det, cxx / det));
    let gm = mat2x2<f32>(vec2<f32>(g_conic.x, 0.5 * g_conic.y), vec2<f32>(0.5 * g_conic.y, g_conic.z));
    let vcov = (cm * gm * cm) * -1.0;
    let v_sc = transpose(jm) * vcov * jm;
    let v_j = 2.0 * (vcov * jm * sc);
    let v_sig = transpose(wm) * v_sc * wm;
    // Σ = M·Mᵀ: ∂L/∂M = (G + Gᵀ)·M; M = R·diag(s).
    let v_mm = (v_sig + transpose(v_sig)) * mm;
    let v_r = v_mm * mat3x3<f32>(vec3<f32>(s.x, 0.0, 0.0), vec3<f32>(0.0, s.y, 0.0), vec3<f32>(0.0, 0.0, s.z));
    var v_s = vec3<f32>(dot(v_mm[0], rm[0]), dot(v_mm[1], rm[1]), dot(v_mm[2], rm[2]));
    let g00 = el(v_r, 0u, 0u);
    let g01 = el(v_r, 0u, 1u);
    let g02 = el(v_r, 0u, 2u);
    let g10 = el(v_r, 1u, 0u);
    let g11 = el(v_r, 1u, 1u);
    let g12 = el(v_r, 1u, 2u);
    let g20 = el(v_r, 2u, 0u);
    let g21 = el(v_r, 2u, 1u);
    let g22 = el(v_r, 2u, 2u);
    let vw = 2.0 * (-zq * g01 + y * g02 + zq * g10 - x * g12 - y * g20 + x * g21);
    let vx = 2.0 * (y * g01 + zq * g02 + y * g10 - 2.0 * x * g11 - w * g12 + zq * g20 + w * g21 - 2.0 * x * g22);
    let vy = 2.0 * (-2.0 * y * g00 + x * g01 + w * g02 + x * g10 + zq * g12 - w * g20 + zq * g21 - 2.0 * y * g22);
    let vz = 2.0 * (-2.0 * zq * g00 - w * g01 + x * g02 + w * g10 - 2.0 * zq * g11 + y * g12 + x * g20 + y * g21);
    let vqn = vec4<f32>(vw, vx, vy, vz);
    let v_q = (vqn - qn * dot(qn, vqn)) / qnorm;

    var v_pc = vec3<f32>(
        g_m2d.x * fx * rz,
        g_m2d.y * fy * rz,
        -(g_m2d.x * fx * pcam.x + g_m2d.y * fy * pcam.y) * rz2 + g_depth,
    );
    let vj00 = v_j[0][0];
    let vj11 = v_j[1][1];
    let vj02 = v_j[2][0];
    let vj12 = v_j[2][1];
    v_pc.z -= (vj00 * fx + vj11 * fy) * rz2;
    v_pc.z += vj02 * fx * ux * rz2 + vj12 * fy * uy * rz2;
    if in_x {
        v_pc.x -= vj02 * fx * rz2;
        v_pc.z += vj02 * fx * pcam.x * rz2 * rz;
    }
    if in_y {
        v_pc.y -= vj12 * fy * rz2;
        v_pc.z += vj12 * fy * pcam.y * rz2 * rz;
    }
    var v_mean = transpose(wm) * v_pc;

    if (pc.flags & 4u) == 0u {
        let cb = gb + 9u;
        let v_col = vec3<f32>(grads[cb], grads[cb + 1u], grads[cb + 2u]);
        let v = mean - pc.center.xyz;
        let len = sqrt(dot(v, v));
        var dir = vec3<f32>(0.0);
        let has_dir = len > 1e-12;
        if has_dir {
            dir = v / len;
        }
        var raw = vec3<f32>(0.5);
        for (var k = 0u; k < nk; k++) {
            let base = (i * nk + k) * 3u;
            raw += sh_basis(k, dir) * vec3<f32>(sh[base], sh[base + 1u], sh[base + 2u]);
        }
        // Clamped channels pass no gradient.
        let vc = select(vec3<f32>(0.0), v_col, raw >= vec3<f32>(0.0));
        var v_dir = vec3<f32>(0.0);
        for (var k = 0u; k < nk; k++) {
            let base = (i * nk + k) * 3u;
            let b = sh_basis(k, dir);
            let coef = vec3<f32>(sh[base], sh[base + 1u], sh[base + 2u]);
            v_sh[base] = vc.x * b;
            v_sh[base + 1u] = vc.y * b;
            v_sh[base + 2u] = vc.z * b;
            v_dir += dot(vc, coef) * sh_basis_grad(k, dir);
        }
        if has_dir && pc.sh_degree > 0u {
            v_mean += (v_dir - dir * dot(dir, v_dir)) / len;
        }
    }
    if (pc.flags & 1u) == 0u {
        v_s = v_s * s;
    }
    var vo = g_op;
    if (pc.flags & 2u) == 0u {
        vo = g_op * o * (1.0 - o);
    }
    v_means[i * 3u] = v_mean.x;
    v_means[i * 3u + 1u] = v_mean.y;
    v_means[i * 3u + 2u] = v_mean.z;
    v_quats[i] = v_q;
    v_scales[i * 3u] = v_s.x;
    v_scales[i * 3u + 1u] = v_s.y;
    v_scales[i * 3u + 2u] = v_s.z;
    v_opac[i] = vo;
}
