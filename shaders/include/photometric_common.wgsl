// Shared by the photometric loss kernels (train/loss/photometric.rs; CPU twin
// train::loss::reference). Images are [H][W][3] interleaved: element i = (row·W + col)·3 + ch,
// n = 3·H·W. Horizontal neighbours are ±3 apart, vertical ones ±3·W.
struct Params {
    width: u32,
    height: u32,
    n: u32,        // 3·width·height
    flags: u32,    // bit 0: a mask [H][W] is bound
    k1: f32,       // (1 − λ)/n: weight of sign(x − y) in ∂L/∂x
    k2: f32,       // −λ/n: ∂L/∂ssim_map per element
    lambda: f32,   // λ
    m: u32,        // number of partial sums (reduce pass): photometric::SUM_LANES
}

var<immediate> pc: Params;

// 11-tap Gaussian, σ = 1.5, normalised in f64 and rounded to f32 (photometric::WINDOW).
const WIN = array<f32, 11>(0.0010283801, 0.007598758, 0.036000773, 0.10936069, 0.21300554,
    0.26601171, 0.21300554, 0.10936069, 0.036000773, 0.007598758, 0.0010283801);
const RADIUS: i32 = 5;
// The blur passes: pixels per lane along the blurred direction, and the taps they cover.
// photometric.rs sizes the grids with the same RUN (BLUR_RUN).
const RUN: u32 = 8u;
const SPAN: u32 = 18u; // RUN + 2·RADIUS
const C1: f32 = 0.0001;   // 0.01²
const C2: f32 = 0.0009;   // 0.03²

fn linear(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 256u;
}
