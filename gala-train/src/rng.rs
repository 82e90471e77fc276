//! The project-wide deterministic PRNG (SplitMix64) and hash-based value noise: a seed fixes
//! every random choice of training, evaluation and the synthetic scenes on every platform.

/// SplitMix64 (Steele, Lea, Flood 2014): 64-bit state, full period, good enough for
/// procedural content.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }
    /// An independent stream derived from this seed and a label.
    pub fn fork(seed: u64, stream: u64) -> Self {
        Rng(mix(seed ^ mix(stream.wrapping_add(0x632b_e59b_d9b4_e019))))
    }
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        mix(self.0)
    }
    /// Uniform in `[0, 1)` with 24 bits.
    pub fn f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    /// Uniform in `[a, b)`.
    pub fn range(&mut self, a: f32, b: f32) -> f32 {
        a + (b - a) * self.f32()
    }
    /// Uniform integer in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }
    /// True with probability `p`.
    pub fn chance(&mut self, p: f32) -> bool {
        self.f32() < p
    }
    /// Standard normal (Box–Muller; libm-free `ln`/`cos` from std are deterministic
    /// enough on one platform, and the synth is only compared against itself).
    pub fn normal(&mut self) -> f32 {
        let u1 = ((self.next_u64() >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
        let u2 = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }
}

/// SplitMix64's finaliser: a strong 64-bit mixing function.
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn lattice(seed: u64, x: i32, y: i32, z: i32) -> f32 {
    let h = mix(seed ^ mix((x as u32 as u64) | ((y as u32 as u64) << 32)) ^ mix(z as u32 as u64));
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Smooth 3D value noise in `[0, 1]` (trilinear with a quintic fade).
pub fn value_noise(seed: u64, p: [f32; 3]) -> f32 {
    let fl = p.map(f32::floor);
    let i = fl.map(|v| v as i32);
    let f = [p[0] - fl[0], p[1] - fl[1], p[2] - fl[2]];
    let s = f.map(|t| t * t * t * (t * (t * 6.0 - 15.0) + 10.0));
    let mut acc = 0.0;
    for c in 0..8 {
        let (dx, dy, dz) = (c & 1, (c >> 1) & 1, (c >> 2) & 1);
        let w = (if dx == 1 { s[0] } else { 1.0 - s[0] })
            * (if dy == 1 { s[1] } else { 1.0 - s[1] })
            * (if dz == 1 { s[2] } else { 1.0 - s[2] });
        acc += w * lattice(seed, i[0] + dx, i[1] + dy, i[2] + dz);
    }
    acc
}

/// Fractal sum of `octaves` value-noise layers, normalised to `[0, 1]`.
pub fn fbm(seed: u64, p: [f32; 3], octaves: u32) -> f32 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp * value_noise(seed.wrapping_add(o as u64), p.map(|v| v * f));
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deterministic_and_uniform() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        let xs: Vec<u64> = (0..100).map(|_| a.next_u64()).collect();
        let ys: Vec<u64> = (0..100).map(|_| b.next_u64()).collect();
        assert_eq!(xs, ys);
        let mut r = Rng::new(1);
        let n = 20000;
        let mean: f32 = (0..n).map(|_| r.f32()).sum::<f32>() / n as f32;
        assert!((mean - 0.5).abs() < 0.01);
        let m2: f32 = (0..n).map(|_| r.normal().powi(2)).sum::<f32>() / n as f32;
        assert!((m2 - 1.0).abs() < 0.05, "{m2}");
        assert!((0..1000).all(|_| r.below(7) < 7));
    }

    #[test]
    fn noise_in_range_and_continuous() {
        for i in 0..200 {
            let p = [i as f32 * 0.37, i as f32 * 0.11, 0.5];
            let v = value_noise(3, p);
            assert!((0.0..=1.0).contains(&v));
            let q = [p[0] + 1e-3, p[1], p[2]];
            assert!((value_noise(3, q) - v).abs() < 0.01);
        }
    }
}
