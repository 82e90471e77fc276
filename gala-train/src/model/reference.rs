//! The plain-Rust reference of the head (DESIGN §1): one item at a time, straight loops,
//! f32 throughout. gala-infer is tested against it and `model bench` reports speed
//! relative to it.

use super::HeadWeights;

fn layer_norm(x: &mut [f32], g: &[f32], b: &[f32]) {
    let d = x.len() as f32;
    let mean = x.iter().sum::<f32>() / d;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d;
    let inv = 1.0 / (var + gala_infer::LN_EPS).sqrt();
    for (j, v) in x.iter_mut().enumerate() {
        *v = (*v - mean) * inv * g[j] + b[j];
    }
}

fn normalize(x: &mut [f32]) {
    let n = x.iter().map(|v| v * v).sum::<f32>().sqrt();
    if n > 0.0 {
        x.iter_mut().for_each(|v| *v /= n);
    }
}

/// A head prepared for reference evaluation (normalised codebooks precomputed, as any
/// sensible implementation would), with its own buffers.
pub struct Reference<'h> {
    h: &'h HeadWeights,
    keys: Vec<f32>,
    values: Vec<f32>,
    code_lang: Vec<f32>,
    q: Vec<f32>,
    resid: Vec<f32>,
    bufs: [Vec<f32>; 2],
}

impl<'h> Reference<'h> {
    /// Prepares `h`.
    pub fn new(h: &'h HeadWeights) -> Self {
        let (d, n) = (h.d_ins, h.n_codes);
        let mut keys = h.codebook_ins.clone();
        let mut values = h.codebook_lang.clone();
        for k in 0..n {
            layer_norm(&mut keys[k * d..][..d], &h.k_norm[0], &h.k_norm[1]);
            layer_norm(&mut values[k * d..][..d], &h.v_norm[0], &h.v_norm[1]);
        }
        let widest = h.lift.iter().map(|l| l.out_dim).max().unwrap_or(0).max(d);
        let mut r = Reference {
            h,
            keys,
            values,
            code_lang: Vec::new(),
            q: vec![0.0; d],
            resid: vec![0.0; d],
            bufs: [vec![0.0; widest], vec![0.0; widest]],
        };
        let mut table = vec![0.0; n * h.d_lang];
        for k in 0..n {
            let row = &mut table[k * h.d_lang..][..h.d_lang];
            match &h.code_lang {
                Some(t) => row.copy_from_slice(&t[k * h.d_lang..][..h.d_lang]),
                None => {
                    let v = r.values[k * d..][..d].to_vec();
                    r.mlp(&v, row);
                }
            }
            normalize(row);
        }
        r.code_lang = table;
        r
    }

    /// Unit language vector of code `k`.
    pub fn code_lang(&self, k: usize) -> &[f32] {
        &self.code_lang[k * self.h.d_lang..][..self.h.d_lang]
    }

    fn mlp(&mut self, input: &[f32], out: &mut [f32]) {
        let [a, b] = &mut self.bufs;
        a[..input.len()].copy_from_slice(input);
        let mut width = input.len();
        let last = self.h.lift.len() - 1;
        for (i, l) in self.h.lift.iter().enumerate() {
            for o in 0..l.out_dim {
                let mut acc = l.bias[o];
                for j in 0..width {
                    acc += l.weight[o * l.in_dim + j] * a[j];
                }
                b[o] = if i < last { acc.max(0.0) } else { acc };
            }
            std::mem::swap(a, b);
            width = l.out_dim;
        }
        out.copy_from_slice(&a[..width]);
    }

    /// Attention for one feature `m` (`[d_ins]`): writes `P` into `probs` (`[N_c]`) and
    /// returns `argmax P`; leaves `q` in the internal buffer.
    pub fn attend(&mut self, m: &[f32], probs: &mut [f32]) -> usize {
        let h = self.h;
        let (d, n) = (h.d_ins, h.n_codes);
        for o in 0..d {
            let mut acc = h.q_bias[o];
            for i in 0..d {
                acc += h.q_weight[o * d + i] * m[i];
            }
            self.q[o] = acc;
        }
        layer_norm(&mut self.q, &h.q_norm[0], &h.q_norm[1]);
        let scale = 1.0 / (d as f32).sqrt();
        let mut best = 0;
        for k in 0..n {
            let mut s = 0.0;
            for j in 0..d {
                s += self.q[j] * self.keys[k * d + j];
            }
            probs[k] = s * scale;
            if probs[k] > probs[best] {
                best = k;
            }
        }
        let max = probs[best];
        let mut sum = 0.0;
        for p in probs.iter_mut() {
            *p = (*p - max).exp();
            sum += *p;
        }
        probs.iter_mut().for_each(|p| *p /= sum);
        best
    }

    /// Exact mode for one feature: unit `lang` (`[d_lang]`), `probs` (`[N_c]`); returns
    /// the code.
    pub fn eval(&mut self, m: &[f32], lang: &mut [f32], probs: &mut [f32]) -> usize {
        let best = self.attend(m, probs);
        let (d, n) = (self.h.d_ins, self.h.n_codes);
        let mut a = std::mem::take(&mut self.resid);
        let residual = !self.h.no_residual;
        for (j, aj) in a.iter_mut().enumerate() {
            *aj = if residual { self.q[j] } else { 0.0 };
            for k in 0..n {
                *aj += probs[k] * self.values[k * d + j];
            }
        }
        self.mlp(&a, lang);
        self.resid = a;
        normalize(lang);
        best
    }
}
