// One Adam step over params[offset..offset+len] (train/ops/adam.rs; CPU twin
// train::ops::reference::adam_step), PyTorch's formulation:
//   m = β1·m + (1−β1)·g;  v = β2·v + (1−β2)·g²;
//   p -= step_size · m / (sqrt(v)·inv_sqrt_bc2 + eps),  step_size = lr / (1 − β1^t),
//   inv_sqrt_bc2 = 1 / sqrt(1 − β2^t)  (host computes both in f64).
// m, v, grads share the layout of params. One invocation per element, 2-D grid.
// `masked`: the group is rows of row_width floats and a row whose keep flag is 0 is left
// as it is, parameters and moments (sparse Adam: 3DGS's SparseGaussianAdam, Scaffold-GS's
// visible-anchor masks; a row not seen this step does not coast on its momentum).

struct Params {
    offset: u32,
    len: u32,
    step_size: f32,
    inv_sqrt_bc2: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    row_width: u32,  // masked: floats per row of keep
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read_write> params: array<f32>;
@group(0) @binding(1) var<storage, read> grads: array<f32>;
@group(0) @binding(2) var<storage, read_write> m: array<f32>;
@group(0) @binding(3) var<storage, read_write> v: array<f32>;
@group(0) @binding(4) var<storage, read> keep: array<u32>;   // masked: [len / row_width]

fn update(k: u32) {
    let g = grads[k];
    let mk = pc.beta1 * m[k] + (1.0 - pc.beta1) * g;
    let vk = pc.beta2 * v[k] + (1.0 - pc.beta2) * (g * g);
    m[k] = mk;
    v[k] = vk;
    params[k] = params[k] - pc.step_size * (mk / (sqrt(vk) * pc.inv_sqrt_bc2 + pc.eps));
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if i >= pc.len {
        return;
    }
    update(pc.offset + i);
}

@compute @workgroup_size(64)
fn masked(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if i >= pc.len || keep[i / pc.row_width] == 0u {
        return;
    }
    update(pc.offset + i);
}
