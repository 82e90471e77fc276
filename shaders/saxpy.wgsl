// y[i] = a * x[i] + y[i] for i < n: the runtime's smoke-test kernel (tests/gpu_runtime.rs).
struct Params {
    n: u32,
    a: f32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    // 2-D grid so more than 65535 workgroups' worth of elements fit (gpu::groups_for).
    let i = gid.x + gid.y * nwg.x * 64u;
    if i < pc.n {
        y[i] = fma(pc.a, x[i], y[i]);
    }
}
