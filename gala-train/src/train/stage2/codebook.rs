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
//! The remedies here keep the head's architecture unchanged:
//!
//! * [`balance_grad`]: a usage term `−λ_ent · H(p̄)` on the batch's mean attention turns
//!   the entropy term into minus the pixel–code mutual information, so sharpening no longer
//!   pays for collapsing (the largest single gain measured; without it k-means keys and
//!   restarts only slow the collapse down).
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
use crate::rng::Rng;
use crate::train::head::{self, HeadLayout};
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

/// `out = g ⊙ LN(x) + b` (the head's LayerNorm, normalised values not kept).
fn layer_norm(x: &[f32], g: &[f32], b: &[f32], out: &mut [f32]) {
    let mut xhat = vec![0f32; x.len()];
    head::layer_norm(x, g, b, &mut xhat, out);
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
fn best_code(q: &[f32], keys: &[f32]) -> (usize, f32) {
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
        .map(|q| best_code(q, &k).0 as u32)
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
            let (j, s) = best_code(p, &cent);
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

/// `unit(g⊙q − mean)`: the direction in which query `q` scores keys. A key is
/// `g⊙x̂ + b` with `x̂` the zero-mean, unit-variance normalised row of `C_ins`, so its logit
/// `q·(g⊙x̂ + b)` is, up to the term `q·b` shared by all codes, this direction times `x̂`.
fn effective_query(gain: &[f32], q: &[f32]) -> Vec<f32> {
    let mut v: Vec<f32> = q.iter().zip(gain).map(|(a, g)| a * g).collect();
    let mean = v.iter().sum::<f32>() / v.len().max(1) as f32;
    v.iter_mut().for_each(|x| *x -= mean);
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= norm);
    v
}

/// Sets key row `k` of `C_ins` to `√d · unit(dir − mean)`, a row the key LayerNorm leaves
/// as it is: of all keys, the one that scores highest for queries whose
/// [`effective_query`] is `dir`.
fn set_key_row(l: &HeadLayout, p: &mut [f32], k: usize, dir: &[f32]) {
    let d = l.d;
    let mean = dir.iter().sum::<f32>() / d as f32;
    let norm = dir
        .iter()
        .map(|x| (x - mean) * (x - mean))
        .sum::<f32>()
        .sqrt()
        .max(1e-12);
    let scale = (d as f32).sqrt();
    let row = &mut p[l.codebook_ins.start + k * d..][..d];
    for (r, x) in row.iter_mut().zip(dir) {
        *r = (x - mean) * scale / norm;
    }
}

/// Sets the key row `j` so that `LN_k(C_ins[j])` points along `q` (the largest `q·k` a
/// LayerNorm'd key can reach while the key LayerNorm's gains stay near 1). Inverts the
/// key LayerNorm's affine where its gain is non-zero; the head's LayerNorm then restores
/// zero mean and unit variance. (Placing restarted keys by [`set_key_row`] instead, which
/// is exact for any gains, measured no better: docs/stage2-codebook.md.)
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
    let mut win: Vec<(usize, f32)> = q.chunks_exact(d).map(|qi| best_code(qi, &keys)).collect();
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

/// What [`split_merged_codes`] did, measured on its pixel sample.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct SplitReport {
    /// Codes moved.
    pub splits: usize,
    /// Codebook mode's mean error `1 − cos(e, T_code)` against exact mode's embedding `e`,
    /// before and after.
    pub error: (f64, f64),
    /// Exact mode's language loss `mean 1 − cos(e, t)` against the targets, before and
    /// after (the splits must not buy codebook mode with exact mode).
    pub exact_loss: (f64, f64),
}

/// Exact-mode unit embeddings `[B, d_lang]` and attention-argmax codes of `ms [B, d]`
/// under `params`, through the model file as queries run it.
fn exact_outputs(
    r: &super::Stage2Result,
    params: &[f32],
    ms: &[f32],
) -> Result<(Vec<f32>, Vec<u32>)> {
    let head = super::head_weights_of(&r.layout, r.variant, params)?;
    let spec = ModelSpec {
        head,
        negatives: None,
        vocab: None,
        scene: String::new(),
        source: "codebook split".into(),
    };
    let bytes = spec.encode(Precision::F32)?;
    let model = crate::model::decode(&bytes, Path::new("head"))?;
    let out = exact_eval(&model, ms.to_vec(), r.layout.d, "codebook split")?;
    Ok((out.lang, out.codes.iter().map(|&c| c as u32).collect()))
}

/// Exact mode on `features [B, d]` through a decoded model file (`what` names the data
/// in errors).
fn exact_eval(
    model: &gala_formats::Model<'_>,
    features: Vec<f32>,
    d: usize,
    what: &str,
) -> Result<crate::model::eval::EvalResult> {
    use crate::data::npy::{NpyArray, NpyData};
    let feats = NpyArray {
        shape: vec![features.len() / d.max(1), d],
        data: NpyData::F32(features),
    };
    let eo = EvalOptions {
        mode: Mode::Exact,
        text: None,
        negatives: None,
        simd: Simd::detect(),
    };
    evaluate(model, &feats, Path::new(what), &eo)
}

/// Unit mean of the rows `e [B, dl]` each code wins (`codes [B]`), `[n, dl]` (zero rows
/// for codes nobody wins), and the mean `1 − cos(e_i, T_{codes_i})`.
fn code_means(e: &[f32], codes: &[u32], n: usize, dl: usize) -> (Vec<f32>, f64) {
    let mut t = vec![0f32; n * dl];
    for (ei, &c) in e.chunks_exact(dl).zip(codes) {
        for (a, x) in t[c as usize * dl..][..dl].iter_mut().zip(ei) {
            *a += x;
        }
    }
    for row in t.chunks_exact_mut(dl) {
        let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        if norm > 0.0 {
            row.iter_mut().for_each(|x| *x /= norm);
        }
    }
    let err = e
        .chunks_exact(dl)
        .zip(codes)
        .map(|(ei, &c)| {
            let dot: f32 = ei
                .iter()
                .zip(&t[c as usize * dl..][..dl])
                .map(|(a, b)| a * b)
                .sum();
            (1.0 - dot).max(0.0) as f64
        })
        .sum::<f64>()
        / codes.len().max(1) as f64;
    (t, err)
}

/// A candidate of [`split_merged_codes`]: the code whose value row the moved code takes,
/// and the key rows set, each to a direction in effective-query space.
type KeyMove = (usize, Vec<(usize, Vec<f32>)>);

/// Two groups of the rows `x [m, w]` by spherical 2-means (seeds: row `first`, then the
/// row least similar to it; 8 Lloyd steps): `true` = the second group.
fn two_means(x: &[f32], w: usize, first: usize) -> Vec<bool> {
    let m = x.len() / w;
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(p, q)| p * q).sum::<f32>();
    let row = |i: usize| &x[i * w..(i + 1) * w];
    let second = (0..m)
        .min_by(|&a, &b| dot(row(a), row(first)).total_cmp(&dot(row(b), row(first))))
        .unwrap_or(0);
    let mut cent = [row(first).to_vec(), row(second).to_vec()];
    let mut side = vec![false; m];
    for _ in 0..8 {
        for (i, s) in side.iter_mut().enumerate() {
            *s = dot(row(i), &cent[1]) > dot(row(i), &cent[0]);
        }
        for (g, c) in cent.iter_mut().enumerate() {
            c.fill(0.0);
            for i in (0..m).filter(|&i| side[i] == (g == 1)) {
                c.iter_mut().zip(row(i)).for_each(|(a, v)| *a += v);
            }
            let n = c.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            c.iter_mut().for_each(|v| *v /= n);
        }
    }
    side
}

/// After training: splits codes that serve several instances, moving a little-used code
/// onto one part, so codebook mode (one table row per code) tells them apart.
///
/// Why: the residual `a = P·V + q` lets exact mode serve two instances from one code
/// (the query carries the identity), and codebook mode then answers both with their
/// blended mean (docs/stage2-codebook.md: the cardboard box, IoU 0.38 → 0.00). During
/// training the entropy and usage terms re-merge what restarts separate; a split made
/// after the last step stays.
///
/// How, on the pixel sample `ms [B, d]` with unit targets `ts [B, d_lang]`: with `e` the
/// exact embeddings and `T_k` the unit mean `e` of the pixels code `k` wins (codebook
/// mode's table), each round takes the least-used code `j` not moved yet and tries: for
/// each of the six codes with the largest summed error `1 − cos(e, T)`, its pixels split
/// in two (2-means on their effective queries, and on their `e`), `j`'s key onto either
/// part's mean, or that code's key onto one part and `j`'s onto the other; and `j`'s key
/// onto each of the 16 worst-served pixels. `j` takes the value row of the code whose
/// pixels it takes, so they keep the same `P·V` and exact mode barely moves. The move
/// that lowers codebook mode's mean error most (predicted on the sample with `e` held)
/// is kept if, recomputed through the model file, it lowers that error by at least 1 %
/// and raises exact mode's loss by at most a tenth of the gain; rounds end after
/// `max_splits` kept moves or three misses in a row.
///
/// Measured (docs/stage2-codebook.md): it repairs a collapsed codebook (the paper
/// settings' toy: agreement 0.1 → ≥ 0.9, asserted); on the demo scenes codebook/exact 2D mIoU
/// 0.90 / 0.93 / 0.95 → 0.98 / 0.93 / 0.97 in `examples/codebook_exp.rs`, and within
/// noise in `fit` (0, 0 and 1 splits there).
pub fn split_merged_codes(
    r: &mut super::Stage2Result,
    ms: &[f32],
    ts: &[f32],
    max_splits: usize,
) -> Result<SplitReport> {
    let l = r.layout.clone();
    let (d, n) = (l.d, l.n_c);
    let b = ms.len() / d.max(1);
    let dl = ts.len() / b.max(1);
    let mut report = SplitReport::default();
    if b == 0 || dl == 0 || max_splits == 0 || n < 2 {
        return Ok(report);
    }
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let exact_loss = |e: &[f32]| {
        e.chunks_exact(dl)
            .zip(ts.chunks_exact(dl))
            .map(|(a, t)| (1.0 - dot(a, t)) as f64)
            .sum::<f64>()
            / b as f64
    };
    // Moves are planned in effective-query space (`effective_query`), where a key row
    // set by `set_key_row` wins the pixels nearest its direction.
    let q = queries(&l, &r.params, ms);
    let gain = r.params[l.k_norm[0].clone()].to_vec();
    let u: Vec<f32> = q
        .chunks_exact(d)
        .flat_map(|qi| effective_query(&gain, qi))
        .collect();
    let set_row = |p: &mut [f32], k: usize, dir: &[f32]| set_key_row(&l, p, k, dir);
    let (mut e, mut codes) = exact_outputs(r, &r.params, ms)?;
    let (_, mut err) = code_means(&e, &codes, n, dl);
    let mut loss = exact_loss(&e);
    report.error = (err, err);
    report.exact_loss = (loss, loss);
    let mut moved = vec![false; n];
    const CANDIDATES: usize = 6;
    const PIXEL_SEEDS: usize = 16;
    // How much exact mode's loss may rise per unit of codebook error removed.
    const EXACT_SHARE: f64 = 0.1;
    // Rounds end after three moves in a row that do not pay.
    let mut misses = 0;
    while report.splits < max_splits && misses < 3 {
        misses += 1;
        let (t, _) = code_means(&e, &codes, n, dl);
        let mut count = vec![0usize; n];
        let mut contrib = vec![0f64; n];
        for (ei, &c) in e.chunks_exact(dl).zip(&codes) {
            count[c as usize] += 1;
            contrib[c as usize] += (1.0 - dot(ei, &t[c as usize * dl..][..dl])).max(0.0) as f64;
        }
        let Some(j) = (0..n).filter(|&k| !moved[k]).min_by_key(|&k| (count[k], k)) else {
            break;
        };
        // Each pixel's three best codes under the current keys: a move changes at most
        // two rows, so the best unchanged code is among them.
        let keys_now = keys(&l, &r.params);
        let top3: Vec<[(usize, f32); 3]> = q
            .chunks_exact(d)
            .map(|qi| {
                let mut t = [(usize::MAX, f32::NEG_INFINITY); 3];
                for (k, kk) in keys_now.chunks_exact(d).enumerate() {
                    let s = dot(qi, kk);
                    if s > t[2].1 {
                        t[2] = (k, s);
                        t.sort_by(|a, b| b.1.total_cmp(&a.1));
                    }
                }
                t
            })
            .collect();
        let mut moves: Vec<KeyMove> = Vec::new();
        let mut cands: Vec<usize> = (0..n).filter(|&k| k != j && count[k] >= 2).collect();
        cands.sort_by(|&x, &y| contrib[y].total_cmp(&contrib[x]).then(x.cmp(&y)));
        cands.truncate(CANDIDATES);
        for &c in &cands {
            let members: Vec<usize> = (0..b).filter(|&i| codes[i] as usize == c).collect();
            let ex = |i: usize| 1.0 - dot(&e[i * dl..][..dl], &t[c * dl..][..dl]);
            let worst = (0..members.len())
                .max_by(|&x, &y| ex(members[x]).total_cmp(&ex(members[y])))
                .unwrap_or(0);
            let gather = |src: &[f32], w: usize| -> Vec<f32> {
                members
                    .iter()
                    .flat_map(|&i| src[i * w..(i + 1) * w].iter().copied())
                    .collect()
            };
            for side in [
                two_means(&gather(&u, d), d, worst),
                two_means(&gather(&e, dl), dl, worst),
            ] {
                if side.iter().all(|&s| s) || side.iter().all(|&s| !s) {
                    continue;
                }
                let mut cent = [vec![0f32; d], vec![0f32; d]];
                for (&i, &s) in members.iter().zip(&side) {
                    let c = &mut cent[s as usize];
                    c.iter_mut()
                        .zip(&u[i * d..(i + 1) * d])
                        .for_each(|(a, v)| *a += v);
                }
                // `j` onto either part (the code keeps its key), or the code's key onto
                // one part and `j` onto the other.
                moves.push((c, vec![(j, cent[0].clone())]));
                moves.push((c, vec![(j, cent[1].clone())]));
                moves.push((c, vec![(c, cent[0].clone()), (j, cent[1].clone())]));
            }
        }
        // `j` onto single badly served pixels.
        let mut order: Vec<usize> = (0..b).collect();
        let pixel_err =
            |i: usize| 1.0 - dot(&e[i * dl..][..dl], &t[codes[i] as usize * dl..][..dl]);
        order.sort_by(|&x, &y| pixel_err(y).total_cmp(&pixel_err(x)).then(x.cmp(&y)));
        for &i in order.iter().take(PIXEL_SEEDS) {
            moves.push((codes[i] as usize, vec![(j, u[i * d..(i + 1) * d].to_vec())]));
        }
        let mut best: Option<(f64, usize)> = None;
        for (mi, (_, rows)) in moves.iter().enumerate() {
            let mut trial = r.params.clone();
            let mut new_keys = Vec::new();
            for (k, dir) in rows {
                set_row(&mut trial, *k, dir);
                let (g, bk) = (&trial[l.k_norm[0].clone()], &trial[l.k_norm[1].clone()]);
                let mut kk = vec![0f32; d];
                layer_norm(&trial[l.codebook_ins.start + k * d..][..d], g, bk, &mut kk);
                new_keys.push((*k, kk));
            }
            let new_codes: Vec<u32> = q
                .chunks_exact(d)
                .zip(&top3)
                .map(|(qi, t3)| {
                    let mut arg = *t3
                        .iter()
                        .find(|(k, _)| new_keys.iter().all(|(m, _)| m != k))
                        .unwrap_or(&(0, f32::NEG_INFINITY));
                    for (k, kk) in &new_keys {
                        let s = dot(qi, kk);
                        if s > arg.1 || (s == arg.1 && *k < arg.0) {
                            arg = (*k, s);
                        }
                    }
                    arg.0 as u32
                })
                .collect();
            // Only codes whose pixels changed change their mean and error.
            let mut hit = vec![false; n];
            for (&a, &c) in codes.iter().zip(&new_codes) {
                if a != c {
                    hit[a as usize] = true;
                    hit[c as usize] = true;
                }
            }
            let mut sum = vec![0f32; n * dl];
            for (ei, &c) in e.chunks_exact(dl).zip(&new_codes) {
                if hit[c as usize] {
                    let row = &mut sum[c as usize * dl..][..dl];
                    row.iter_mut().zip(ei).for_each(|(a, x)| *a += x);
                }
            }
            for (k, row) in sum.chunks_exact_mut(dl).enumerate() {
                if hit[k] {
                    let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
                    row.iter_mut().for_each(|x| *x /= norm);
                }
            }
            let mut total: f64 = (0..n).filter(|&k| !hit[k]).map(|k| contrib[k]).sum();
            for (ei, &c) in e.chunks_exact(dl).zip(&new_codes) {
                if hit[c as usize] {
                    total += (1.0 - dot(ei, &sum[c as usize * dl..][..dl])).max(0.0) as f64;
                }
            }
            let trial_err = total / b as f64;
            if best.is_none_or(|(be, _)| trial_err < be) {
                best = Some((trial_err, mi));
            }
        }
        moved[j] = true;
        let Some((predicted, mi)) = best else {
            continue;
        };
        if predicted > err * 0.99 {
            continue;
        }
        let (c, rows) = &moves[mi];
        let c = *c;
        let mut trial = r.params.clone();
        for (k, dir) in rows {
            set_row(&mut trial, *k, dir);
        }
        let (vj, vc) = (l.codebook_lang.start + j * d, l.codebook_lang.start + c * d);
        trial.copy_within(vc..vc + d, vj);
        let (e2, codes2) = exact_outputs(r, &trial, ms)?;
        let (_, err2) = code_means(&e2, &codes2, n, dl);
        let loss2 = exact_loss(&e2);
        if err2 > err * 0.99 || loss2 - loss > EXACT_SHARE * (err - err2) {
            continue;
        }
        moved[c] = true;
        misses = 0;
        r.params = trial;
        (e, codes, err, loss) = (e2, codes2, err2, loss2);
        report.splits += 1;
        report.error.1 = err;
        report.exact_loss.1 = loss;
    }
    Ok(report)
}

/// Which entropy of the batch's mean attention `p̄` the usage term rewards.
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
pub enum UsageEntropy {
    /// Shannon `H(p̄)`: the mutual-information form. Its gradient `ln p̄_j` also pushes
    /// every small code to grow towards `1/N_c`, so a small object's code absorbs its
    /// neighbours' pixels.
    #[default]
    Shannon,
    /// Rényi-2 `−ln Σ p̄²`: its gradient `∝ p̄_j` acts on the over-used codes (the
    /// collapse) and barely on small ones, so small objects keep codes of their own.
    Renyi2,
}

/// The head's LayerNorm backward with `dg`, `db` accumulated at `gi`, `bi` of `grad`
/// (gain before bias); returns `dx`.
fn layer_norm_back(
    dy: &[f32],
    xhat: &[f32],
    inv: f32,
    g: &[f32],
    grad: &mut [f32],
    gi: usize,
    bi: usize,
) -> Vec<f32> {
    let n = dy.len();
    let mut dx = vec![0f32; n];
    let (dg, db) = head::split_two(grad, &(gi..gi + n), &(bi..bi + n));
    head::layer_norm_backward(dy, xhat, inv, g, dg, db, &mut dx);
    dx
}

/// The usage (balance) term and its gradient, added into `grad`: `−weight · H(p̄)` with
/// `p̄ = mean_i P_i` the batch's mean attention over the features `ms [B, d]`.
///
/// Why: stage 2's `λ_ent · mean_i H(P_i)` is minimised not only by confident
/// assignments but, more cheaply, by moving every query next to one key far from the
/// others — with LayerNorm'd keys of fixed norm, queries that sit between several nearby
/// keys have high entropy, and the residual `q` keeps the language loss indifferent to
/// which code a pixel takes. Measured on the demo: 31 codes win a pixel at step 0 and 4
/// by step 300. Subtracting `H(p̄)` turns the entropy term into (minus) the mutual
/// information between pixels and codes, `λ_ent · (mean_i H(P_i) − H(p̄))`, the
/// information-maximisation objective of discriminative clustering: confident *and*
/// spread assignments. It touches only the attention (`W_q`, `b_q`, `LN_q`, `LN_k`,
/// `C_ins`), so it is computed here, beside the head's own backward. Returns `H(p̄)`.
///
/// `entropy_on_queries`: when positive, also adds `+entropy_on_queries · ∂mean_i H(P_i)`
/// to the queries' and codes' own parameters (`W_q`, `b_q`, `LN_q`, `C_ins`) — with the
/// head's `λ_ent` this cancels the entropy term there, so sharpening acts only through
/// the keys' shared LayerNorm (`LN_k`'s gain is the attention's temperature). Measured:
/// with it on queries, the entropy drags queries of different instances onto one code;
/// on the codes, it pushes every key that loses its pixels away from all queries (a
/// losing key far away lowers every pixel's entropy), so codes die in tens of steps even
/// with the usage term (64 → 27 codes between steps 50 and 100). Returns
/// `(H(p̄), mean_i H(P_i))`.
pub fn balance_grad(
    l: &HeadLayout,
    p: &[f32],
    ms: &[f32],
    weight: f32,
    kind: UsageEntropy,
    entropy_on_queries: f32,
    grad: &mut [f32],
) -> (f64, f64) {
    let n = l.n_c;
    let b = ms.len() / l.d;
    if b == 0 || (weight == 0.0 && entropy_on_queries == 0.0) {
        return (0.0, 0.0);
    }
    let att = Attention::forward(l, p, ms);
    let mut mean = vec![0f64; n];
    for pr in att.probs.chunks_exact(n) {
        for j in 0..n {
            mean[j] += pr[j] as f64 / b as f64;
        }
    }
    let (h, dpbar): (f64, Vec<f32>) = match kind {
        UsageEntropy::Shannon => (
            -mean
                .iter()
                .filter(|&&x| x > 0.0)
                .map(|x| x * x.ln())
                .sum::<f64>(),
            // d(−w·H(p̄))/dP_ij = w · (ln p̄_j + 1) / B.
            mean.iter()
                .map(|&x| (weight as f64 * (x.max(1e-30).ln() + 1.0) / b as f64) as f32)
                .collect(),
        ),
        UsageEntropy::Renyi2 => {
            let c: f64 = mean.iter().map(|x| x * x).sum::<f64>().max(1e-30);
            // H₂ = −ln Σ p̄²; d(−w·H₂)/dP_ij = w · 2 p̄_j / (Σ p̄² · B).
            (
                -c.ln(),
                mean.iter()
                    .map(|&x| (weight as f64 * 2.0 * x / (c * b as f64)) as f32)
                    .collect(),
            )
        }
    };
    // d(+c·mean_i H(P_i))/dP_ij = −c · (ln P_ij + 1) / B, to the query and code
    // parameters only (LN_k keeps the entropy's pull as the temperature).
    let ce = entropy_on_queries / b as f32;
    let mut mean_h = 0f64;
    let mut dpu = Vec::with_capacity(b * n);
    let mut dpe = Vec::with_capacity(b * n);
    for pr in att.probs.chunks_exact(n) {
        dpu.extend_from_slice(&dpbar);
        for &x in pr {
            if x > 0.0 {
                mean_h -= (x * x.ln()) as f64 / b as f64;
                dpe.push(-ce * (x.ln() + 1.0));
            } else {
                dpe.push(0.0);
            }
        }
    }
    att.backward(l, p, ms, &dpu, Some(&dpe), grad);
    (h, mean_h)
}

/// The attention `P = softmax(q·Kᵀ/√d)` of a batch with what its backward needs (the host
/// twin of the head's first half, for the terms that touch only the attention).
struct Attention {
    k_hat: Vec<f32>,
    k: Vec<f32>,
    k_inv: Vec<f32>,
    q_hat: Vec<f32>,
    q: Vec<f32>,
    q_inv: Vec<f32>,
    /// `[B, N_c]`.
    probs: Vec<f32>,
}

impl Attention {
    fn forward(l: &HeadLayout, p: &[f32], ms: &[f32]) -> Attention {
        let (d, n) = (l.d, l.n_c);
        let b = ms.len() / d;
        let scale = 1.0 / (d as f32).sqrt();
        let (kg, kb) = (&p[l.k_norm[0].clone()], &p[l.k_norm[1].clone()]);
        let (mut k_hat, mut k) = (vec![0f32; n * d], vec![0f32; n * d]);
        let mut k_inv = vec![0f32; n];
        let ci = &p[l.codebook_ins.clone()];
        for j in 0..n {
            let r = j * d..(j + 1) * d;
            k_inv[j] = head::layer_norm(&ci[r.clone()], kg, kb, &mut k_hat[r.clone()], &mut k[r]);
        }
        let (wq, bq) = (&p[l.w_q.clone()], &p[l.b_q.clone()]);
        let (qg, qb) = (&p[l.q_norm[0].clone()], &p[l.q_norm[1].clone()]);
        let (mut q_hat, mut q) = (vec![0f32; b * d], vec![0f32; b * d]);
        let mut q_inv = vec![0f32; b];
        let mut probs = vec![0f32; b * n];
        let mut z = vec![0f32; d];
        for s in 0..b {
            let m = &ms[s * d..(s + 1) * d];
            for o in 0..d {
                z[o] = bq[o] + (0..d).map(|i| wq[o * d + i] * m[i]).sum::<f32>();
            }
            let r = s * d..(s + 1) * d;
            q_inv[s] = head::layer_norm(&z, qg, qb, &mut q_hat[r.clone()], &mut q[r.clone()]);
            let pr = &mut probs[s * n..(s + 1) * n];
            for j in 0..n {
                pr[j] = scale * (0..d).map(|i| q[r.start + i] * k[j * d + i]).sum::<f32>();
            }
            let mx = pr.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0f32;
            for x in pr.iter_mut() {
                *x = (*x - mx).exp();
                sum += *x;
            }
            pr.iter_mut().for_each(|x| *x /= sum);
        }
        Attention {
            k_hat,
            k,
            k_inv,
            q_hat,
            q,
            q_inv,
            probs,
        }
    }

    /// Adds into `grad` the parameter gradient of a loss whose gradient on `P` is `dpu`
    /// (`[B, N_c]`, through every attention parameter) plus `dpe` (through the query and
    /// code parameters only, not `LN_k`).
    fn backward(
        &self,
        l: &HeadLayout,
        p: &[f32],
        ms: &[f32],
        dpu: &[f32],
        dpe: Option<&[f32]>,
        grad: &mut [f32],
    ) {
        let (d, n) = (l.d, l.n_c);
        let b = ms.len() / d;
        let scale = 1.0 / (d as f32).sqrt();
        let kg = &p[l.k_norm[0].clone()];
        let qg = &p[l.q_norm[0].clone()];
        let (k, q) = (&self.k, &self.q);
        let mut dk = vec![0f32; n * d];
        let mut dke = vec![0f32; n * d];
        let zero = vec![0f32; n];
        for s in 0..b {
            let pr = &self.probs[s * n..(s + 1) * n];
            let du = &dpu[s * n..(s + 1) * n];
            let de = dpe.map_or(&zero[..], |e| &e[s * n..(s + 1) * n]);
            let pdu: f32 = pr.iter().zip(du).map(|(a, b)| a * b).sum();
            let pde: f32 = pr.iter().zip(de).map(|(a, b)| a * b).sum();
            let mut dq = vec![0f32; d];
            let qs = &q[s * d..(s + 1) * d];
            for j in 0..n {
                let ds = pr[j] * (du[j] - pdu) * scale;
                let dse = pr[j] * (de[j] - pde) * scale;
                for i in 0..d {
                    dq[i] += (ds + dse) * k[j * d + i];
                    dk[j * d + i] += ds * qs[i];
                    dke[j * d + i] += dse * qs[i];
                }
            }
            let dz = layer_norm_back(
                &dq,
                &self.q_hat[s * d..(s + 1) * d],
                self.q_inv[s],
                qg,
                grad,
                l.q_norm[0].start,
                l.q_norm[1].start,
            );
            let m = &ms[s * d..(s + 1) * d];
            for o in 0..d {
                grad[l.b_q.start + o] += dz[o];
                for i in 0..d {
                    grad[l.w_q.start + o * d + i] += dz[o] * m[i];
                }
            }
        }
        for j in 0..n {
            let r = j * d..(j + 1) * d;
            let dc = layer_norm_back(
                &dk[r.clone()],
                &self.k_hat[r.clone()],
                self.k_inv[j],
                kg,
                grad,
                l.k_norm[0].start,
                l.k_norm[1].start,
            );
            // The same LayerNorm backward for the `dpe` part, its LN_k share discarded.
            let mut scratch = vec![0f32; 2 * d];
            let dce = layer_norm_back(
                &dke[r.clone()],
                &self.k_hat[r],
                self.k_inv[j],
                kg,
                &mut scratch,
                0,
                d,
            );
            for i in 0..d {
                grad[l.codebook_ins.start + j * d + i] += dc[i] + dce[i];
            }
        }
    }
}

/// Per-code language targets of the assignment term ([`table_grad`]): each code's
/// normalised running mean (`decay` per update) of the language targets of the sampled
/// pixels whose argmax it is; a code no pixel has picked yet has none (zero row).
#[derive(Clone, Debug)]
pub struct CodeTargets {
    /// `[N_c, d_lang]`, unit rows or zero.
    pub rows: Vec<f32>,
    d_lang: usize,
    decay: f32,
}

impl CodeTargets {
    /// Empty targets for `n_c` codes of `d_lang`-wide language vectors.
    pub fn new(n_c: usize, d_lang: usize, decay: f32) -> Self {
        CodeTargets {
            rows: vec![0.0; n_c * d_lang],
            d_lang,
            decay,
        }
    }

    /// Folds in a batch: `codes[i]` the argmax code of pixel `i`, `ts [B, d_lang]` the
    /// targets.
    pub fn update(&mut self, codes: &[u32], ts: &[f32]) {
        let dl = self.d_lang;
        let n = self.rows.len() / dl;
        let mut sum = vec![0f32; n * dl];
        let mut cnt = vec![0u32; n];
        for (i, &c) in codes.iter().enumerate() {
            let c = c as usize;
            cnt[c] += 1;
            for (a, t) in sum[c * dl..(c + 1) * dl]
                .iter_mut()
                .zip(&ts[i * dl..(i + 1) * dl])
            {
                *a += t;
            }
        }
        for c in 0..n {
            if cnt[c] == 0 {
                continue;
            }
            let row = &mut self.rows[c * dl..(c + 1) * dl];
            let fresh = row.iter().all(|&x| x == 0.0);
            let mean = &sum[c * dl..(c + 1) * dl];
            let mn = mean.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            for (r, m) in row.iter_mut().zip(mean) {
                *r = if fresh {
                    m / mn
                } else {
                    self.decay * *r + (1.0 - self.decay) * m / mn
                };
            }
            let rn = row.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            row.iter_mut().for_each(|x| *x /= rn);
        }
    }

    /// Forgets code `c`'s target (after a restart moved it).
    pub fn clear(&mut self, c: usize) {
        self.rows[c * self.d_lang..(c + 1) * self.d_lang].fill(0.0);
    }
}

/// The assignment term and its gradient, added into `grad`: `weight · mean_i (1 −
/// cos(Σ_k P_ik·T_k, t_i))` over features `ms [B, d]` with language targets `ts
/// [B, d_lang]` and per-code targets `T` ([`CodeTargets`]). Returns the mean `1 − cos`.
///
/// Why: codebook mode answers with one row per code, so it is right only where the code
/// a pixel's attention picks stands for that pixel's language target; exact mode also
/// reads the residual `q`, which lets the head serve two instances from one code (the
/// merges that cost codebook mode its mIoU, docs/stage2-codebook.md). The term touches
/// only the attention: it moves each pixel's mass towards the codes whose targets match
/// its own, so a code's pixels are pure in what the language loss asks of them.
pub fn table_grad(
    l: &HeadLayout,
    p: &[f32],
    ms: &[f32],
    ts: &[f32],
    table: &CodeTargets,
    weight: f32,
    grad: &mut [f32],
) -> f64 {
    let (d, n, dl) = (l.d, l.n_c, table.d_lang);
    let b = ms.len() / d;
    if b == 0 || weight == 0.0 {
        return 0.0;
    }
    let att = Attention::forward(l, p, ms);
    let rows = &table.rows;
    let mut dpu = vec![0f32; b * n];
    let mut loss = 0f64;
    let mut u = vec![0f32; dl];
    for s in 0..b {
        let pr = &att.probs[s * n..(s + 1) * n];
        u.fill(0.0);
        for (j, &pj) in pr.iter().enumerate() {
            if pj > 1e-6 {
                for (a, r) in u.iter_mut().zip(&rows[j * dl..(j + 1) * dl]) {
                    *a += pj * r;
                }
            }
        }
        let t = &ts[s * dl..(s + 1) * dl];
        let un = u.iter().map(|x| x * x).sum::<f32>().sqrt();
        let tn = t.iter().map(|x| x * x).sum::<f32>().sqrt();
        if un < 1e-12 || tn < 1e-12 {
            continue;
        }
        let c = u.iter().zip(t).map(|(a, b)| a * b).sum::<f32>() / (un * tn);
        loss += (1.0 - c) as f64 / b as f64;
        // ∂(1 − cos)/∂u = −(t/(|u||t|) − cos·u/|u|²); ∂/∂P_j = that · T_j.
        let w = weight / b as f32;
        for j in 0..n {
            let r = &rows[j * dl..(j + 1) * dl];
            let tr = r.iter().zip(t).map(|(a, b)| a * b).sum::<f32>() / (un * tn);
            let ur = r.iter().zip(&u).map(|(a, b)| a * b).sum::<f32>() / (un * un);
            dpu[s * n + j] = -w * (tr - c * ur);
        }
    }
    att.backward(l, p, ms, &dpu, None, grad);
    loss
}

/// The per-code language table of codebook mode, from data: for each code, the
/// normalised mean of the exact-mode embeddings of the training pixels (with a mask)
/// whose attention argmax is that code. DESIGN's "lifted `V_k` alone" drops the residual
/// `q`, which after training carries most of the instance identity (measured: 2% top-query
/// agreement with exact mode); codes no training pixel picks keep that lifted `V_k`.
/// Returns the `[N_c, d_lang]` table and the number of codes used.
pub fn code_table(spec: &ModelSpec, views: &[Stage2View]) -> Result<(Vec<f32>, usize)> {
    let bytes = spec.encode(Precision::F32)?;
    let model = crate::model::decode(&bytes, Path::new("head"))?;
    let (n, dl, d) = (spec.head.n_codes, spec.head.d_lang, spec.head.d_ins);
    let mut sum = vec![0f64; n * dl];
    let mut count = vec![0usize; n];
    for v in views {
        let r = exact_eval(&model, v.features.clone(), d, "training view")?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::head::head_forward;
    use crate::train::stage2::{train_stage2, Stage2Config, Stage2Result};

    /// `n` instances whose features sit in a narrow cone (as rendered instance features
    /// of one scene do: a shared offset plus a small per-instance direction), each with
    /// its own unit target; one view, `per` pixels per instance.
    fn toy(n: usize, per: usize, dl: usize, seed: u64) -> (Vec<Stage2View>, Vec<f32>, Vec<usize>) {
        let d = 16;
        let mut rng = Rng::new(seed);
        let base: Vec<f32> = (0..d).map(|_| rng.normal()).collect();
        let dirs: Vec<Vec<f32>> = (0..n)
            .map(|_| (0..d).map(|_| 0.35 * rng.normal()).collect())
            .collect();
        let mut table = vec![0f32; n * dl];
        for row in table.chunks_mut(dl) {
            row.iter_mut().for_each(|x| *x = rng.normal());
        }
        let (mut features, mut mask_ids, mut inst) = (vec![], vec![], vec![]);
        for k in 0..n {
            for _ in 0..per {
                features.extend((0..d).map(|i| base[i] + dirs[k][i] + 0.03 * rng.normal()));
                mask_ids.push(k as i32);
                inst.push(k);
            }
        }
        let v = Stage2View {
            width: (n * per) as u32,
            height: 1,
            features,
            mask_ids,
        };
        (vec![v], table, inst)
    }

    /// Trains the toy with `cfg` and returns (codes used, fraction of pixels whose
    /// codebook-mode answer — the mean exact embedding of the pixel's code — picks the
    /// same target as the exact answer, the training).
    fn usage_and_agreement(cfg: &Stage2Config) -> (usize, f64, Stage2Result) {
        let (n, dl) = (10, 24);
        let (views, table, _) = toy(n, 40, dl, 5);
        let r = train_stage2(&views, &table, dl, cfg, 3, |_, _| {}).unwrap();
        let d = r.layout.d;
        let v = &views[0];
        let codes = assign(&r.layout, &r.params, &v.features);
        let exact: Vec<Vec<f32>> = v
            .features
            .chunks(d)
            .map(|m| head_forward(&r.layout, &r.params, m).0)
            .collect();
        let mut mean = vec![vec![0f32; dl]; r.layout.n_c];
        for (c, e) in codes.iter().zip(&exact) {
            mean[*c as usize]
                .iter_mut()
                .zip(e)
                .for_each(|(s, x)| *s += x);
        }
        let top = |l: &[f32]| {
            (0..n)
                .max_by(|&a, &b| {
                    let s = |k: usize| -> f32 {
                        table[k * dl..(k + 1) * dl]
                            .iter()
                            .zip(l)
                            .map(|(x, y)| x * y)
                            .sum()
                    };
                    s(a).total_cmp(&s(b))
                })
                .unwrap()
        };
        let same = codes
            .iter()
            .zip(&exact)
            .filter(|(c, e)| top(&mean[**c as usize]) == top(e))
            .count();
        let mut used = codes.clone();
        used.sort_unstable();
        used.dedup();
        (used.len(), same as f64 / codes.len() as f64, r)
    }

    fn toy_cfg() -> Stage2Config {
        Stage2Config {
            steps: 120,
            batch: 128,
            lr: 5e-3,
            n_codes: 32,
            hidden: vec![32, 24],
            codebook_pixels: 400,
            restart_every: 20,
            ..Default::default()
        }
    }

    /// Ten well-separated instances in a narrow cone: with the default (k-means init +
    /// restarts) every instance keeps a code of its own and codebook mode answers as
    /// exact mode does. With the paper's settings (random keys, no usage term, no restarts,
    /// uniform pixels) a few codes take every pixel: `paper_settings_collapse` records the
    /// failure this test guards against.
    #[test]
    fn codebook_separates_instances() {
        let (used, agree, _) = usage_and_agreement(&toy_cfg());
        assert!(used >= 10, "codes used {used}");
        assert!(agree >= 0.9, "codebook/exact agreement {agree}");
    }

    /// `--codebook-assign` is read (the trained attention changes) and keeps the toy's
    /// instances on codes of their own.
    #[test]
    fn assignment_term_changes_training_and_keeps_codes() {
        let cfg = Stage2Config {
            assign: 1.0,
            ..toy_cfg()
        };
        let (_, _, a) = usage_and_agreement(&toy_cfg());
        let (used, agree, b) = usage_and_agreement(&cfg);
        let l = &a.layout;
        assert_ne!(a.params[l.w_q.clone()], b.params[l.w_q.clone()]);
        assert!(used >= 10, "codes used {used}");
        assert!(agree >= 0.9, "codebook/exact agreement {agree}");
    }

    fn paper_cfg() -> Stage2Config {
        Stage2Config {
            codebook_init: CodebookInit::Random,
            restart_every: 0,
            balance: 0.0,
            mask_balance: 0.0,
            codebook_mask_balance: 0.0,
            splits: 0,
            ..toy_cfg()
        }
    }

    #[test]
    fn paper_settings_collapse() {
        let (used, agree, r) = usage_and_agreement(&paper_cfg());
        assert!(used < 10 || agree < 0.9, "used {used}, agreement {agree}");
        assert!(r.split.is_none());
    }

    /// The post-training split repairs the paper settings' collapse: from the same
    /// training, codebook mode agrees with exact mode again, its error on the sample
    /// falls, and exact mode's loss moves by at most a tenth of that gain (the rule).
    #[test]
    fn split_repairs_a_collapsed_codebook() {
        let (used0, agree0, _) = usage_and_agreement(&paper_cfg());
        let cfg = Stage2Config {
            splits: 16,
            ..paper_cfg()
        };
        let (used, agree, r) = usage_and_agreement(&cfg);
        let s = r.split.expect("split report");
        assert!(s.splits >= 1, "{s:?}");
        assert!(s.error.1 < 0.5 * s.error.0, "{s:?}");
        assert!(
            s.exact_loss.1 - s.exact_loss.0 <= 0.1 * (s.error.0 - s.error.1),
            "{s:?}"
        );
        assert!(used > used0, "codes used {used0} -> {used}");
        assert!(
            agree >= 0.9 && agree > agree0,
            "agreement {agree0} -> {agree}, {s:?}, used {used0} -> {used}"
        );
    }

    /// A 4-d, 5-code head with parameters moved off their initialisation by a smooth
    /// pattern of frequency `f` (so LayerNorm gains and biases are not all 1 and 0).
    fn small_head(seed: u64, f: f32) -> (HeadLayout, Vec<f32>) {
        let l = HeadLayout::new(4, 5, &[4, 3]).unwrap();
        let mut p = l.init(seed);
        for (i, x) in p.iter_mut().enumerate() {
            *x += 0.1 * ((i as f32) * f).sin();
        }
        (l, p)
    }

    /// The parameter ranges of the attention (what the host-side terms move).
    fn attention_ranges(l: &HeadLayout) -> [Range<usize>; 7] {
        [
            l.w_q.clone(),
            l.b_q.clone(),
            l.q_norm[0].clone(),
            l.q_norm[1].clone(),
            l.k_norm[0].clone(),
            l.k_norm[1].clone(),
            l.codebook_ins.clone(),
        ]
    }

    /// The balance term's gradient matches finite differences of `−w·H(p̄)`.
    #[test]
    fn balance_gradient_matches_finite_differences() {
        let (l, p) = small_head(7, 0.7);
        let mut rng = Rng::new(2);
        let ms: Vec<f32> = (0..6 * 4).map(|_| rng.normal()).collect();
        // −0.7·H(p̄) everywhere, +0.4·mean H(P_i) through the query and code parameters.
        for kind in [UsageEntropy::Shannon, UsageEntropy::Renyi2] {
            let f = |p: &[f32]| -> (f64, f64) {
                let mut g = vec![0f32; l.len];
                let (h, mh) = balance_grad(&l, p, &ms, 0.7, kind, 0.4, &mut g);
                (-0.7 * h, 0.4 * mh)
            };
            let mut g = vec![0f32; l.len];
            balance_grad(&l, &p, &ms, 0.7, kind, 0.4, &mut g);
            let own = |i: usize| {
                (l.w_q.start..l.q_norm[1].end).contains(&i) || l.codebook_ins.contains(&i)
            };
            for r in attention_ranges(&l) {
                for i in r {
                    let e = 1e-2f32;
                    let (mut a, mut b) = (p.clone(), p.clone());
                    a[i] += e;
                    b[i] -= e;
                    let ((ba, ea), (bb, eb)) = (f(&a), f(&b));
                    let on_q = if own(i) { ea - eb } else { 0.0 };
                    let fd = (ba - bb + on_q) / (2.0 * e as f64);
                    assert!(
                        (fd - g[i] as f64).abs() < 2e-3 + 0.05 * fd.abs(),
                        "{kind:?} param {i}: fd {fd} vs {}",
                        g[i]
                    );
                }
            }
        }
    }

    /// The assignment term's gradient matches central differences of its value, in f64
    /// through every attention parameter; the running targets follow their batches.
    #[test]
    fn assignment_gradient_matches_finite_differences() {
        let (l, p) = small_head(9, 0.3);
        let mut rng = Rng::new(4);
        let (b, dl) = (7, 6);
        let ms: Vec<f32> = (0..b * 4).map(|_| rng.normal()).collect();
        let ts: Vec<f32> = (0..b * dl).map(|_| rng.normal()).collect();
        let mut table = CodeTargets::new(5, dl, 0.5);
        // Two batches: every code gets a target (one fresh, then a running mean).
        table.update(&[0, 1, 2, 3, 4, 0, 1], &ts);
        table.update(&[4, 3, 2, 1, 0, 2, 2], &ts);
        for row in table.rows.chunks_exact(dl) {
            let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
            assert!((n - 1.0).abs() < 1e-5, "target rows are unit: {n}");
        }
        let f = |p: &[f32]| {
            let mut g = vec![0f32; l.len];
            0.8 * table_grad(&l, p, &ms, &ts, &table, 0.8, &mut g)
        };
        let mut g = vec![0f32; l.len];
        let v = table_grad(&l, &p, &ms, &ts, &table, 0.8, &mut g);
        assert!(v > 0.0 && v < 2.0, "value {v}");
        let mut checked = 0;
        for r in attention_ranges(&l) {
            for i in r {
                let e = 1e-2f32;
                let (mut a, mut c) = (p.clone(), p.clone());
                a[i] += e;
                c[i] -= e;
                let fd = (f(&a) - f(&c)) / (2.0 * e as f64);
                assert!(
                    (fd - g[i] as f64).abs() < 1e-4 + 0.03 * fd.abs(),
                    "param {i}: fd {fd} vs {}",
                    g[i]
                );
                checked += (fd.abs() > 1e-4) as usize;
            }
        }
        assert!(checked > 20, "only {checked} non-zero gradients");
        // Nothing outside the attention moves.
        for (i, &x) in g.iter().enumerate() {
            if !attention_ranges(&l).iter().any(|r| r.contains(&i)) {
                assert_eq!(x, 0.0, "param {i} outside the attention");
            }
        }
        table.clear(3);
        assert!(table.rows[3 * dl..4 * dl].iter().all(|&x| x == 0.0));
    }

    #[test]
    fn kmeans_finds_separated_clusters() {
        let mut rng = Rng::new(1);
        let d = 8;
        let centres: Vec<Vec<f32>> = (0..5)
            .map(|_| (0..d).map(|_| rng.normal()).collect())
            .collect();
        let mut x = vec![];
        for i in 0..500 {
            x.extend(centres[i % 5].iter().map(|c| c + 0.02 * rng.normal()));
        }
        let cent = spherical_kmeans(&x, d, 5, 10, &mut rng);
        let mut hit: Vec<usize> = centres.iter().map(|c| best_code(c, &cent).0).collect();
        hit.sort_unstable();
        hit.dedup();
        assert_eq!(hit.len(), 5, "each cluster has its own centroid");
    }

    /// A code that no pixel picked is moved onto a badly served pixel (which it then
    /// wins), its value copies the donor code's, its Adam rows are reset; live codes stay.
    #[test]
    fn dead_code_is_reseeded() {
        let (views, table, inst) = toy(4, 30, 12, 9);
        let l = HeadLayout::new(16, 6, &[16, 12]).unwrap();
        let mut p = l.init(2);
        let v = &views[0];
        let ts: Vec<f32> = v
            .mask_ids
            .iter()
            .flat_map(|&m| {
                let t = &table[m as usize * 12..(m as usize + 1) * 12];
                let n = t.iter().map(|x| x * x).sum::<f32>().sqrt();
                t.iter().map(move |x| x / n)
            })
            .collect();
        // All pixels on code 0 and 1 (keys at instance 0's and 1's queries): instances
        // 2 and 3 are served by the wrong targets.
        let q = queries(&l, &p, &v.features);
        for (j, k) in [(0usize, 0usize), (1, 1)] {
            let i = inst.iter().position(|&x| x == k).unwrap();
            set_key(&l, &mut p, j, &q[i * 16..(i + 1) * 16]);
        }
        let far: Vec<f32> = (0..16)
            .map(|i| if i % 2 == 0 { 4.0 } else { -4.0 })
            .collect();
        for j in 2..6 {
            set_key(&l, &mut p, j, &far);
        }
        let codes = assign(&l, &p, &v.features);
        assert!(codes.iter().all(|&c| c < 2), "setup: {codes:?}");
        let mut usage = Usage::new(6, 12);
        usage.add(&codes, &ts);
        let before = p.clone();
        let mut reset = vec![];
        let mut rng = Rng::new(4);
        let done = restart_dead_codes(
            &l,
            &mut p,
            &usage,
            &v.features,
            &ts,
            &mut |r: Range<usize>| reset.push(r),
            &mut rng,
        );
        assert!(!done.is_empty() && done.iter().all(|&j| j >= 2), "{done:?}");
        for &j in &done {
            let ki = l.codebook_ins.start + j * 16..l.codebook_ins.start + (j + 1) * 16;
            let vi = l.codebook_lang.start + j * 16..l.codebook_lang.start + (j + 1) * 16;
            assert_ne!(p[ki.clone()], before[ki.clone()]);
            assert!(reset.contains(&ki) && reset.contains(&vi), "{reset:?}");
        }
        assert_eq!(reset.len(), 2 * done.len());
        for j in 0..2 {
            let ki = l.codebook_ins.start + j * 16..l.codebook_ins.start + (j + 1) * 16;
            assert_eq!(p[ki.clone()], before[ki]);
        }
        // The merged code is split: the four instances now have more distinct codes
        // (their majority codes) than the two they shared.
        let after = assign(&l, &p, &v.features);
        let mut major: Vec<u32> = (0..4)
            .map(|k| {
                let mut h = [0usize; 6];
                for (c, _) in after.iter().zip(&inst).filter(|(_, &i)| i == k) {
                    h[*c as usize] += 1;
                }
                (0..6).max_by_key(|&c| h[c]).unwrap() as u32
            })
            .collect();
        major.sort_unstable();
        major.dedup();
        assert!(major.len() >= 3, "{after:?}");
        // Nothing is dead: nothing restarts.
        let mut full = Usage::new(6, 12);
        full.add(&[0, 1, 2, 3, 4, 5], &ts[..6 * 12]);
        let n = restart_dead_codes(
            &l,
            &mut p,
            &full,
            &v.features,
            &ts,
            &mut |_: Range<usize>| {},
            &mut rng,
        );
        assert!(n.is_empty());
    }
}
