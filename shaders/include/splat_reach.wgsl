// Which splats can touch a subgroup's block of pixels (the stacked compositing kernels):
// a pixel takes a splat only where opacity·e^{−σ} ≥ ALPHA_MIN, i.e. σ ≤ ln(opacity/ALPHA_MIN),
// and σ(d) = ½dᵀ·conic·d ≤ t is the ellipse whose half extents are √(2t·Σ_xx), √(2t·Σ_yy)
// with Σ = conic⁻¹. A splat whose padded box misses the block's pixel centres contributes
// nothing to any of them, so the kernels skip it before evaluating PIX exponentials per
// lane. Exact: σ gets 2 % + 0.02 of slack and the box 0.1 % + 0.01 px against rounding.

// Half extents (x, y) in pixels; −1e30 when the opacity is below ALPHA_MIN (no pixel takes
// the splat); 1e30 when the conic is not positive definite (never skipped).
fn splat_reach(co: vec4<f32>) -> vec2<f32> {
    let t = log(co.w * 255.0);
    if t < 0.0 {
        return vec2<f32>(-1e30);
    }
    let det = co.x * co.z - co.y * co.y;
    if !(det > 0.0 && co.x > 0.0 && co.z > 0.0) {
        return vec2<f32>(1e30);
    }
    let t2 = 2.0 * (t * 1.02 + 0.02) / det;
    return sqrt(vec2<f32>(t2 * co.z, t2 * co.x)) * 1.001 + 0.01;
}

// Pixel centres [lo, hi] of the subgroup's block: each lane's column `px` and rows
// `py0 .. py0 + rows − 1` (pixels outside the image only widen it).
struct Block {
    lo: vec2<f32>,
    hi: vec2<f32>,
}

fn subgroup_block(px: u32, py0: u32, rows: u32) -> Block {
    let lo = vec2<f32>(f32(subgroupMin(px)), f32(subgroupMin(py0))) + 0.5;
    let hi = vec2<f32>(f32(subgroupMax(px)), f32(subgroupMax(py0) + rows - 1u)) + 0.5;
    return Block(lo, hi);
}

// True when the box of half extents `reach` around `mean` misses the block; false for NaN,
// so a broken splat is never skipped here.
fn splat_misses(mean: vec2<f32>, reach: vec2<f32>, blk: Block) -> bool {
    return any(mean + reach < blk.lo) || any(mean - reach > blk.hi);
}
