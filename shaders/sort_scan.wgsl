// Exclusive prefix sum of u32, in levels (raster/sort.rs `Scan`): `reduce` sums blocks of
// BLOCK elements of `data` into `sums`; `top` scans `sums` serially in one thread (it is
// short); `down` rescans each block of `data` in place starting from its block's sum.
// Serial per-thread blocks need no shared memory and no subgroup size (lavapipe-friendly).
const BLOCK: u32 = 256u;

struct Params {
    m: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

var<immediate> pc: Params;

@group(0) @binding(0) var<storage, read_write> data: array<u32>;
@group(0) @binding(1) var<storage, read_write> sums: array<u32>;

fn linear(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

@compute @workgroup_size(64)
fn reduce(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = linear(gid, nwg);
    let start = b * BLOCK;
    if start >= pc.m {
        return;
    }
    let end = min(start + BLOCK, pc.m);
    var s = 0u;
    for (var i = start; i < end; i++) {
        s += data[i];
    }
    sums[b] = s;
}

@compute @workgroup_size(1)
fn top() {
    var acc = 0u;
    for (var i = 0u; i < pc.m; i++) {
        let v = data[i];
        data[i] = acc;
        acc += v;
    }
}

@compute @workgroup_size(64)
fn down(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = linear(gid, nwg);
    let start = b * BLOCK;
    if start >= pc.m {
        return;
    }
    let end = min(start + BLOCK, pc.m);
    var acc = sums[b];
    for (var i = start; i < end; i++) {
        let v = data[i];
        data[i] = acc;
        acc += v;
    }
}
