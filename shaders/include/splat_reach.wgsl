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

// True when the box of half extents `reach` around `mean` misses [lo, hi] (pixel centres
// of the block); false for NaN, so a broken splat is never skipped here.
fn splat_misses(mean: vec2<f32>, reach: vec2<f32>, lo: vec2<f32>, hi: vec2<f32>) -> bool {
    return any(mean + reach < lo) || any(mean - reach > hi);
}
