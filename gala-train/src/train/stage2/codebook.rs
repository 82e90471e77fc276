//! Codebook usage: data-driven initialisation, dead-code restarts, usage statistics, and
//! codebook mode's per-code language table.
//!
//! Codebook mode answers a query with `l = code_lang[argmax P]` (DESIGN §1), so it can
//! tell instances apart only if different instances win different codes. Why the head
//! collapses without help (measured on the demo, see `docs/stage2-codebook.md`):
//!
//! * The keys start as LayerNorm'd N(0, 1) rows, i.e. random directions of norm √d, while
//!   the queries `q = LN(W_q·m + b_q)` of a scene's rendered instance features fill a small
//!   part of that sphere. The Voronoi cells of the random keys that happen to lie near it
//!   take every pixel: a handful of codes win all of them from step 0.
//! * λ_ent = 10 makes the entropy term dominate `1 − cos` (which is ≤ 2): its gradient
//!   sharpens each pixel's P onto the code that already wins it and pulls that key
//!   towards the pixel's query — a self-reinforcing soft k-means started from a bad
//!   assignment. Nothing pushes instances apart: with the residual `a = P·V + q` the query
//!   alone carries the identity into the MLP, so the language loss is indifferent to
//!   whether two instances share a code.
//!
//! The remedies here keep the head's architecture and loss unchanged:
//!
//! * [`init_codebook`]: the keys start at spherical k-means centroids (k-means++ seeding)
//!   of the LN'd queries of training pixels, so every cluster of queries — in practice
//!   every instance of the scene — owns a code from step 0, and the entropy term then
//!   reinforces a good assignment instead of a bad one. Values start as the centroids'
//!   own queries (so `P·V` adds a code-specific, instance-like vector rather than noise).
//! * [`restart_dead_codes`]: codes that no sampled pixel picked during a window are moved
//!   onto the queries of the worst-served pixels (those whose language target is farthest
//!   from the mean target of the code that wins them: the codebook-mode error), with their
//!   Adam moments reset through [`MomentReset`]. This repairs merges that training creates
//!   later, in any scene, without knowing the number of instances.
//!
//! Both operate on the host's flat parameter vector ([`HeadLayout`]), so the CPU loop and
//! the GPU loop (which reads and writes its parameters back) share them.

use std::ops::Range;
use std::path::Path;

use super::Stage2View;
use crate::model::eval::{evaluate, EvalOptions};
use crate::model::ModelSpec;
use crate::synth::rng::Rng;
use crate::train::head::{HeadLayout, LN_EPS};
use crate::Result;
use gala_formats::Precision;
use gala_infer::{Mode, Simd};

/// How the codebooks start.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum CodebookInit {
    /// Keys at spherical k-means centroids of the training queries (see the module doc).
    #[default]
    Kmeans,
    /// N(0, 1) rows (the reference implementation's initialisation).
    Random,
}

/// Resets the optimiser's moments of a range of the flat parameter vector (a restarted
/// code must not keep the momentum of the code it replaces). The CPU trainer implements
/// it over per-row Adam states; a GPU trainer zeroes the rows of its moment buffers.
pub trait MomentReset {
    /// Forgets the first and second moments (and the step count, where it is per row) of
    /// parameters `range`.
    fn reset_moments(&mut self, range: Range<usize>);
}

impl<F: FnMut(Range<usize>)> MomentReset for F {
    fn reset_moments(&mut self, range: Range<usize>) {
        self(range)
    }
}

fn layer_norm(x: &[f32], g: &[f32], b: &[f32], out: &mut [f32]) {
    let n = x.len() as f32;
    let mu = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mu) * (v - mu)).sum::<f32>() / n;
    let inv = 1.0 / (var + LN_EPS as f32).sqrt();
    for i in 0..x.len() {
        out[i] = g[i] * (x[i] - mu) * inv + b[i];
    }
}

/// The queries `q = LN_q(W_q·m + b_q)` of features `ms [B, d]`, `[B, d]`.
pub fn queries(l: &HeadLayout, p: &[f32], ms: &[f32]) -> Vec<f32> {
    let d = l.d;
    let (wq, bq) = (&p[l.w_q.clone()], &p[l.b_q.clone()]);
    let (g, b) = (&p[l.q_norm[0].clone()], &p[l.q_norm[1].clone()]);
    let mut out = vec![0f32; ms.len()];
    let mut z = vec![0f32; d];
    for (m, q) in ms.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        for o in 0..d {
            z[o] = bq[o] + (0..d).map(|i| wq[o * d + i] * m[i]).sum::<f32>();
        }
        layer_norm(&z, g, b, q);
    }
    out
}

/// The keys `K = LN_k(C_ins)`, `[N_c, d]`.
pub fn keys(l: &HeadLayout, p: &[f32]) -> Vec<f32> {
    let d = l.d;
    let (g, b) = (&p[l.k_norm[0].clone()], &p[l.k_norm[1].clone()]);
    let mut out = vec![0f32; l.n_c * d];
    for (c, k) in p[l.codebook_ins.clone()]
        .chunks_exact(d)
        .zip(out.chunks_exact_mut(d))
    {
        layer_norm(c, g, b, k);
    }
    out
}

/// Index and value of the largest `q·k` over the rows of `keys`.
fn best(q: &[f32], keys: &[f32]) -> (usize, f32) {
    let d = q.len();
    let mut arg = (0, f32::NEG_INFINITY);
    for (j, k) in keys.chunks_exact(d).enumerate() {
        let s: f32 = q.iter().zip(k).map(|(a, b)| a * b).sum();
        if s > arg.1 {
            arg = (j, s);
        }
    }
    arg
}

/// The attention argmax (the code codebook mode uses) of each feature of `ms [B, d]`.
pub fn assign(l: &HeadLayout, p: &[f32], ms: &[f32]) -> Vec<u32> {
    let k = keys(l, p);
    queries(l, p, ms)
        .chunks_exact(l.d)
        .map(|q| best(q, &k).0 as u32)
        .collect()
}

/// Per-code statistics over the pixels seen since the last [`Usage::clear`].
#[derive(Clone, Debug)]
pub struct Usage {
    /// Pixels whose attention argmax was each code.
    pub counts: Vec<u64>,
    /// Sum of the unit targets of those pixels, `[N_c, d_lang]` (the codebook-mode answer
    /// of each code, up to normalisation).
    pub target_sum: Vec<f32>,
    d_lang: usize,
}

impl Usage {
    /// Empty statistics for `n_c` codes and `d_lang`-dim targets.
    pub fn new(n_c: usize, d_lang: usize) -> Self {
        Usage {
            counts: vec![0; n_c],
            target_sum: vec![0.0; n_c * d_lang],
            d_lang,
        }
    }
    /// Adds a batch: `codes [B]` with unit targets `ts [B, d_lang]`.
    pub fn add(&mut self, codes: &[u32], ts: &[f32]) {
        let dl = self.d_lang;
        for (&c, t) in codes.iter().zip(ts.chunks_exact(dl)) {
            let c = c as usize;
            self.counts[c] += 1;
            for (s, &x) in self.target_sum[c * dl..(c + 1) * dl].iter_mut().zip(t) {
                *s += x;
            }
        }
    }
    /// Codes won by at least one pixel.
    pub fn used(&self) -> usize {
        self.counts.iter().filter(|&&c| c > 0).count()
    }
    /// Forgets everything.
    pub fn clear(&mut self) {
        self.counts.fill(0);
        self.target_sum.fill(0.0);
    }
    /// The unit mean target of code `k` (zero when unused).
    fn mean_target(&self, k: usize) -> Vec<f32> {
        let s = &self.target_sum[k * self.d_lang..(k + 1) * self.d_lang];
        let n = s.iter().map(|x| x * x).sum::<f32>().sqrt();
        if n > 0.0 {
            s.iter().map(|x| x / n).collect()
        } else {
            vec![0.0; s.len()]
        }
    }
}

/// Codes used in one window of training steps.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct UsageWindow {
    /// First step of the window.
    pub start: u32,
    /// One past the last step.
    pub end: u32,
    /// Codes that won at least one sampled pixel in the window.
    pub codes_used: usize,
    /// Codes restarted at the end of the window.
    pub restarted: usize,
}

/// Spherical k-means of the rows of `x [n, d]` (each compared by dot product after
/// LayerNorm, as the attention compares queries with keys): k-means++ seeding on
/// `1 − cos`, then `iters` Lloyd steps; a cluster that empties is re-seeded on the point
/// farthest from its centroid. Returns `k` centroids `[k, d]`, each the un-normalised
/// mean of its members (LayerNorm'd by the head).
pub fn spherical_kmeans(x: &[f32], d: usize, k: usize, iters: u32, rng: &mut Rng) -> Vec<f32> {
    let n = x.len() / d;
    assert!(n > 0 && k > 0, "k-means needs points and clusters");
    let unit = |v: &[f32]| -> Vec<f32> {
        let s = v.iter().map(|a| a * a).sum::<f32>().sqrt().max(1e-12);
        v.iter().map(|a| a / s).collect()
    };
    let xs: Vec<f32> = x.chunks_exact(d).flat_map(unit).collect();
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    // k-means++ on the distance 1 − cos.
    let mut cent: Vec<f32> = Vec::with_capacity(k * d);
    let first = rng.below(n);
    cent.extend_from_slice(&xs[first * d..(first + 1) * d]);
    let mut dist: Vec<f32> = xs
        .chunks_exact(d)
        .map(|p| (1.0 - dot(p, &cent[..d])).max(0.0))
        .collect();
    while cent.len() < k * d {
        let total: f64 = dist.iter().map(|&v| (v * v) as f64).sum();
        let pick = if total <= 0.0 {
            rng.below(n)
        } else {
            let mut r = rng.f32() as f64 * total;
            let mut i = 0;
            while i + 1 < n {
                r -= (dist[i] * dist[i]) as f64;
                if r <= 0.0 {
                    break;
                }
                i += 1;
            }
            i
        };
        let c = xs[pick * d..(pick + 1) * d].to_vec();
        for (p, dd) in xs.chunks_exact(d).zip(&mut dist) {
            *dd = dd.min((1.0 - dot(p, &c)).max(0.0));
        }
        cent.extend_from_slice(&c);
    }
    let mut label = vec![0usize; n];
    for _ in 0..iters {
        let mut sims = vec![0f32; n];
        for (i, p) in xs.chunks_exact(d).enumerate() {
            let (j, s) = best(p, &cent);
            label[i] = j;
            sims[i] = s;
        }
        let mut sum = vec![0f32; k * d];
        let mut count = vec![0usize; k];
        for (i, p) in xs.chunks_exact(d).enumerate() {
            count[label[i]] += 1;
            for (s, &v) in sum[label[i] * d..(label[i] + 1) * d].iter_mut().zip(p) {
                *s += v;
            }
        }
        for j in 0..k {
            let row = if count[j] > 0 {
                unit(&sum[j * d..(j + 1) * d])
            } else {
                // The point worst served by its centroid starts a new cluster.
                let far = (0..n)
                    .min_by(|&a, &b| sims[a].total_cmp(&sims[b]))
                    .unwrap_or(0);
                sims[far] = f32::INFINITY;
                xs[far * d..(far + 1) * d].to_vec()
            };
            cent[j * d..(j + 1) * d].copy_from_slice(&row);
        }
    }
    cent
}

/// Sets the key row `j` so that `LN_k(C_ins[j])` points along `q` (the largest `q·k` a
/// LayerNorm'd key can reach). Inverts the key LayerNorm's affine where its gain is
/// non-zero; the head's LayerNorm then restores zero mean and unit variance.
fn set_key(l: &HeadLayout, p: &mut [f32], j: usize, q: &[f32]) {
    let d = l.d;
    let (g, b) = (
        p[l.k_norm[0].clone()].to_vec(),
        p[l.k_norm[1].clone()].to_vec(),
    );
    let row = l.codebook_ins.start + j * d;
    for i in 0..d {
        let gi = if g[i].abs() > 1e-3 { g[i] } else { 1.0 };
        p[row + i] = (q[i] - b[i]) / gi;
    }
}

/// Data-driven codebook initialisation (see the module doc): the keys at spherical
/// k-means centroids of the queries of `ms [B, d]` under the current `W_q` and `LN_q`,
/// the values at the same centroids. With fewer distinct queries than codes, the spare
/// codes start on the worst-served points (k-means re-seeding) and are free to be picked
/// up later by restarts.
pub fn init_codebook(l: &HeadLayout, p: &mut [f32], ms: &[f32], iters: u32, rng: &mut Rng) {
    let d = l.d;
    if ms.len() < d {
        return;
    }
    let q = queries(l, p, ms);
    let cent = spherical_kmeans(&q, d, l.n_c, iters, rng);
    // Centroids are unit vectors; a LayerNorm'd query has norm √d.
    let s = (d as f32).sqrt();
    for j in 0..l.n_c {
        let c: Vec<f32> = cent[j * d..(j + 1) * d].iter().map(|x| x * s).collect();
        set_key(l, p, j, &c);
        let row = l.codebook_lang.start + j * d;
        p[row..row + d].copy_from_slice(&c);
    }
}

/// Moves every code with no pixel in `usage` onto the query of a badly served pixel of
/// the batch `ms [B, d]` / unit targets `ts [B, d_lang]`, and resets those rows' optimiser
/// moments. "Badly served" is codebook mode's own error: `1 − cos(t, t̄_k)` with `t̄_k`
/// the mean target of the code `k` that wins the pixel (from `usage`). Seeds are drawn
/// with probability ∝ error² (k-means++ style); after each, pixels the new code would
/// win count as served by it (its target is theirs), so several dead codes spread over
/// several badly served groups instead of piling onto one. The new code's value copies
/// the value of the code it takes the pixel from, so the head's output barely moves at
/// the restart. Returns the restarted codes.
pub fn restart_dead_codes(
    l: &HeadLayout,
    p: &mut [f32],
    usage: &Usage,
    ms: &[f32],
    ts: &[f32],
    moments: &mut dyn MomentReset,
    rng: &mut Rng,
) -> Vec<usize> {
    let (d, dl) = (l.d, usage.d_lang);
    let dead: Vec<usize> = (0..l.n_c).filter(|&k| usage.counts[k] == 0).collect();
    let b = ms.len() / d;
    if dead.is_empty() || b == 0 || ts.len() != b * dl {
        return Vec::new();
    }
    let q = queries(l, p, ms);
    let mut keys = keys(l, p);
    let means: Vec<Vec<f32>> = (0..l.n_c).map(|k| usage.mean_target(k)).collect();
    let cos = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let mut win: Vec<(usize, f32)> = q.chunks_exact(d).map(|qi| best(qi, &keys)).collect();
    let mut err: Vec<f32> = (0..b)
        .map(|i| (1.0 - cos(&ts[i * dl..(i + 1) * dl], &means[win[i].0])).max(0.0))
        .collect();
    let mut restarted = Vec::new();
    for &j in &dead {
        let total: f64 = err.iter().map(|&e| (e * e) as f64).sum();
        if total <= 1e-12 {
            break;
        }
        let mut r = rng.f32() as f64 * total;
        let mut pick = 0;
        while pick + 1 < b {
            r -= (err[pick] * err[pick]) as f64;
            if r <= 0.0 {
                break;
            }
            pick += 1;
        }
        let qp = q[pick * d..(pick + 1) * d].to_vec();
        let donor = win[pick].0;
        set_key(l, p, j, &qp);
        let (vj, vd) = (
            l.codebook_lang.start + j * d,
            l.codebook_lang.start + donor * d,
        );
        p.copy_within(vd..vd + d, vj);
        moments.reset_moments(l.codebook_ins.start + j * d..l.codebook_ins.start + (j + 1) * d);
        moments.reset_moments(vj..vj + d);
        // The new key as the head will see it; pixels it now wins are served by the
        // picked pixel's target.
        let (g, bk) = (&p[l.k_norm[0].clone()], &p[l.k_norm[1].clone()]);
        let mut kj = vec![0f32; d];
        layer_norm(&p[l.codebook_ins.start + j * d..][..d], g, bk, &mut kj);
        keys[j * d..(j + 1) * d].copy_from_slice(&kj);
        let tp = ts[pick * dl..(pick + 1) * dl].to_vec();
        for i in 0..b {
            let s = cos(&q[i * d..(i + 1) * d], &kj);
            if s > win[i].1 {
                win[i] = (j, s);
                err[i] = (1.0 - cos(&ts[i * dl..(i + 1) * dl], &tp)).max(0.0);
            }
        }
        err[pick] = 0.0;
        restarted.push(j);
    }
    restarted
}

/// The per-code language table of codebook mode, from data: for each code, the
/// normalised mean of the exact-mode embeddings of the training pixels (with a mask)
/// whose attention argmax is that code. DESIGN's "lifted `V_k` alone" drops the residual
/// `q`, which after training carries most of the instance identity (measured: 2% top-query
/// agreement with exact mode); codes no training pixel picks keep that lifted `V_k`.
/// Returns the `[N_c, d_lang]` table and the number of codes used.
pub fn code_table(spec: &ModelSpec, views: &[Stage2View]) -> Result<(Vec<f32>, usize)> {
    use crate::data::npy::{NpyArray, NpyData};
    let bytes = spec.encode(Precision::F32)?;
    let model = crate::model::decode(&bytes, Path::new("head"))?;
    let (n, dl, d) = (spec.head.n_codes, spec.head.d_lang, spec.head.d_ins);
    let mut sum = vec![0f64; n * dl];
    let mut count = vec![0usize; n];
    for v in views {
        let feats = NpyArray {
            shape: vec![v.mask_ids.len(), d],
            data: NpyData::F32(v.features.clone()),
        };
        let eo = EvalOptions {
            mode: Mode::Exact,
            text: None,
            negatives: None,
            simd: Simd::detect(),
        };
        let r = evaluate(&model, &feats, Path::new("training view"), &eo)?;
        for (p, &id) in v.mask_ids.iter().enumerate() {
            if id < 0 {
                continue;
            }
            let k = r.codes[p] as usize;
            count[k] += 1;
            for (s, &x) in sum[k * dl..(k + 1) * dl]
                .iter_mut()
                .zip(&r.lang[p * dl..(p + 1) * dl])
            {
                *s += x as f64;
            }
        }
    }
    let lifted = crate::model::reference::Reference::new(&spec.head);
    let mut table = vec![0f32; n * dl];
    for k in 0..n {
        let row = &mut table[k * dl..(k + 1) * dl];
        let norm = sum[k * dl..(k + 1) * dl]
            .iter()
            .map(|x| x * x)
            .sum::<f64>()
            .sqrt();
        if count[k] > 0 && norm > 0.0 {
            for (t, &x) in row.iter_mut().zip(&sum[k * dl..(k + 1) * dl]) {
                *t = (x / norm) as f32;
            }
        } else {
            row.copy_from_slice(lifted.code_lang(k));
        }
    }
    Ok((table, count.iter().filter(|&&c| c > 0).count()))
}
