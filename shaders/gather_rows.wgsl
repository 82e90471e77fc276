// Row gather (train/ops/adam.rs; CPU twin train::ops::reference::gather_rows):
// dst[r][j] = src[index[r]][j] for index[r] < src_rows, else 0 (u32::MAX marks a new row).
// One invocation per destination element, 2-D grid.

struct Params {
    rows: u32,      // destination rows
    width: u32,     // floats per row
    src_rows: u32,  // rows in src
    pad: u32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read> src: array<f32>;        // [src_rows][width]
@group(0) @binding(1) var<storage, read> index: array<u32>;      // [rows]
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;  // [rows][width]

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if t >= pc.rows * pc.width {
        return;
    }
    let r = t / pc.width;
    let j = t - r * pc.width;
    let s = index[r];
    var v = 0.0;
    if s < pc.src_rows {
        v = src[s * pc.width + j];
    }
    dst[t] = v;
}
