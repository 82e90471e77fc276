// Push constants and splat inputs shared by the compositing kernels (layout of
// raster::forward::RasterParams and the wrappers' binding order).
struct Params {
    width: u32,
    height: u32,
    tiles_x: u32,
    channels: u32,      // C ≤ 4
    feature_dim: u32,   // D ≤ 32
    flags: u32,         // 8: f16 features; backward only: 1<<16: detach feature geometry;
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
