//! Deterministic synthetic heads and features for tests and benchmarks: a head shaped
//! like a trained one (sharp attention, He-initialised MLP) and instance features that
//! cluster around the codes with noise, as a trained instance field renders them.

use super::{HeadWeights, LinearF32, NamedVectors};
use crate::rng::Rng;

/// The default GALA head widths after `d_ins`: 128, 256, 512.
pub const DEFAULT_WIDTHS: [usize; 3] = [128, 256, 512];

/// A random head: `W_q ≈ I`, LayerNorm gains ≈ 2 (a trained head with the entropy loss
/// attends sharply), codebooks N(0, 1), MLP uniform ±sqrt(6/fan_in) (He).
pub fn random_head(seed: u64, d: usize, n_codes: usize, widths: &[usize]) -> HeadWeights {
    let mut r = Rng::new(seed);
    let mut vec = |n: usize, mean: f32, sd: f32| -> Vec<f32> {
        (0..n).map(|_| mean + sd * r.normal()).collect()
    };
    let mut q_weight = vec(d * d, 0.0, 0.1);
    for i in 0..d {
        q_weight[i * d + i] += 1.0;
    }
    let q_bias = vec(d, 0.0, 0.05);
    let q_norm = [vec(d, 2.0, 0.1), vec(d, 0.0, 0.05)];
    let k_norm = [vec(d, 2.0, 0.1), vec(d, 0.0, 0.05)];
    let v_norm = [vec(d, 1.0, 0.1), vec(d, 0.0, 0.05)];
    let codebook_ins = vec(n_codes * d, 0.0, 1.0);
    let codebook_lang = vec(n_codes * d, 0.0, 1.0);
    let mut lift = Vec::new();
    let mut w_in = d;
    for &w in widths {
        let bound = (6.0 / w_in as f32).sqrt();
        let weight = (0..w * w_in)
            .map(|_| (r.f32() * 2.0 - 1.0) * bound)
            .collect();
        let bias = (0..w).map(|_| 0.02 * r.normal()).collect();
        lift.push(LinearF32 {
            out_dim: w,
            in_dim: w_in,
            weight,
            bias,
        });
        w_in = w;
    }
    HeadWeights {
        d_ins: d,
        n_codes,
        d_lang: w_in,
        q_weight,
        q_bias,
        q_norm,
        k_norm,
        v_norm,
        codebook_ins,
        codebook_lang,
        lift,
        code_lang: None,
        no_residual: false,
    }
}

/// `n_items` features `[n_items, d]`: each a random code's instance centre
/// (`codebook_ins` row) plus N(0, noise²) per component.
pub fn clustered_features(seed: u64, head: &HeadWeights, n_items: usize, noise: f32) -> Vec<f32> {
    let mut r = Rng::new(seed);
    let d = head.d_ins;
    let mut out = Vec::with_capacity(n_items * d);
    for _ in 0..n_items {
        let k = (r.next_u64() % head.n_codes as u64) as usize;
        for j in 0..d {
            out.push(head.codebook_ins[k * d + j] + noise * r.normal());
        }
    }
    out
}

/// Random unit vectors with the given names.
pub fn random_vectors(seed: u64, names: &[&str], dim: usize) -> NamedVectors {
    let mut r = Rng::new(seed);
    let mut vectors = Vec::with_capacity(names.len() * dim);
    for _ in names {
        let v: Vec<f32> = (0..dim).map(|_| r.normal()).collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        vectors.extend(v.iter().map(|x| x / n));
    }
    NamedVectors {
        names: names.iter().map(|s| s.to_string()).collect(),
        dim,
        vectors,
    }
}
