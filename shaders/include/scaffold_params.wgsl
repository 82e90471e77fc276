// Push constants and helpers of the Scaffold-GS decoding kernels (train/stage1/decode.rs;
// CPU twin train::stage1::reference). Every entry point runs one lane per anchor and loops
// over its K neural Gaussians.

struct Params {
    rot0: vec4<f32>,      // world→camera rows; w = translation
    rot1: vec4<f32>,
    rot2: vec4<f32>,
    center: vec4<f32>,    // camera centre (world), w unused
    intr: vec4<f32>,      // fx, fy, cx, cy
    n: u32,               // anchors
    k: u32,               // neural Gaussians per anchor
    feat_dim: u32,        // F: geometry feature width (MLP input = F + 4)
    ins_dim: u32,         // D: instance feature width
    width: u32,
    height: u32,
    grad_stride: u32,     // floats per Gaussian in the raster gradient record
    reg_scale: f32,       // ∂/∂Π(scale) of the volume regulariser per kept Gaussian
    stats_slot: u32,      // record slot of the densification statistic (0 grad, 7 absgrad)
    use_rows: u32,        // scaffold_stats: row a is anchor rows[a] (culled step), 0 = identity
    pad0: u32,
    pad1: u32,
}

var<immediate> pc: Params;

const COLOR_SLOT: u32 = 9u;
const NEAR: f32 = 0.01;

fn anchor_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}
