// Push constants of the projection and its VJP (layout of raster::project::ProjectParams).
struct Params {
    rot0: vec4<f32>,      // world→camera rows; w = translation
    rot1: vec4<f32>,
    rot2: vec4<f32>,
    center: vec4<f32>,    // camera centre (world), w unused
    intr: vec4<f32>,      // fx, fy, cx, cy
    lim: vec4<f32>,       // x/z clamp: −neg, +pos; y/z clamp: −neg, +pos
    width: u32,
    height: u32,
    n: u32,
    sh_degree: u32,
    flags: u32,           // 1 linear scales, 2 linear opacity, 4 colours given, 8 f16 features
    feature_dim: u32,
    grad_stride: u32,     // VJP only: floats per Gaussian in the raster gradient record
    _pad1: u32,
}

var<immediate> pc: Params;
