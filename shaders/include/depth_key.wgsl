// The depth sort key (`raster::depth_key`, the CPU twin's): the f32 bits of a depth minus
// those of NEAR_PLANE (0.01), shifted right by 5, so every depth in [NEAR_PLANE, FAR_PLANE]
// fits in 24 bits (three 8-bit radix passes instead of four) and the key is monotone in
// depth (positive floats order like their bits); depths below NEAR_PLANE map to 0, above
// the range to DEPTH_KEY_MAX. 2^24 − 1 is left for culled splats.
const DEPTH_KEY_BASE: u32 = 0x3c23d70au;
const DEPTH_KEY_SHIFT: u32 = 5u;
const DEPTH_KEY_MAX: u32 = 0xfffffeu;

fn depth_key(depth: f32) -> u32 {
    let b = bitcast<u32>(depth);
    return min(select(0u, b - DEPTH_KEY_BASE, b > DEPTH_KEY_BASE) >> DEPTH_KEY_SHIFT, DEPTH_KEY_MAX);
}
