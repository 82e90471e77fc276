// Tile rectangle [x0, x1) × [y0, y1); the same float ops as the CPU twin (x/16 is exact as
// x·0.0625), clamped to the grid. Needs `pc.tiles_x` and `pc.tiles_y`.
fn tile_rect(m: vec2<f32>, r: vec2<i32>) -> vec4<u32> {
    if r.x <= 0 || r.y <= 0 {
        return vec4<u32>(0u);
    }
    let rf = vec2<f32>(r);
    let lo = floor((m - rf) * 0.0625);
    let hi = ceil((m + rf) * 0.0625);
    let gx = f32(pc.tiles_x);
    let gy = f32(pc.tiles_y);
    return vec4<u32>(
        u32(clamp(lo.x, 0.0, gx)),
        u32(clamp(hi.x, 0.0, gx)),
        u32(clamp(lo.y, 0.0, gy)),
        u32(clamp(hi.y, 0.0, gy)),
    );
}
