//! The OpenCLIP text tower: weights (validated from safetensors + config) and the forward.
//!
//! `x = token_embedding[ids] + positional_embedding[..n]`; per block (pre-LN, eps 1e-5)
//! `x += out_proj(causal_mha(ln_1(x)))`, `x += c_proj(gelu(c_fc(ln_2(x))))`; then
//! `ln_final` on the first position of the largest id (EOT), `@ text_projection`, L2
//! normalise. With the causal mask, tokens after the EOT cannot change it, so only
//! `ids[..=eot]` are run and there is no padding.

use super::gemm::{gemm, Kernel, Packed};
use crate::{Error, Result};
use safetensors::SafeTensors;
use std::path::Path;

const LN_EPS: f32 = 1e-5;

/// Shape and activation of a text tower (open_clip `text_cfg` + `embed_dim`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TextConfig {
    /// Token rows (49,408 for CLIP).
    pub vocab: usize,
    /// Positions (77).
    pub context: usize,
    /// Residual width (512).
    pub width: usize,
    /// Attention heads (8).
    pub heads: usize,
    /// Residual blocks (12).
    pub layers: usize,
    /// MLP hidden width (2048).
    pub mlp: usize,
    /// Output width (512).
    pub embed_dim: usize,
    /// `x·σ(1.702x)` instead of exact GELU (OpenAI's original weights only).
    pub quick_gelu: bool,
}

impl TextConfig {
    /// OpenCLIP ViT-B-16's text tower.
    pub fn vit_b_16() -> Self {
        TextConfig {
            vocab: 49408,
            context: 77,
            width: 512,
            heads: 8,
            layers: 12,
            mlp: 2048,
            embed_dim: 512,
            quick_gelu: false,
        }
    }
}

/// One residual block in PyTorch layout (`Linear.weight` is `[out, in]`).
#[derive(Clone, Debug)]
pub struct RawBlock {
    /// `ln_1.weight`, `ln_1.bias`.
    pub ln_1: [Vec<f32>; 2],
    /// `attn.in_proj_weight` `[3W, W]` (q, k, v row blocks).
    pub in_proj_weight: Vec<f32>,
    /// `attn.in_proj_bias` `[3W]`.
    pub in_proj_bias: Vec<f32>,
    /// `attn.out_proj.weight` `[W, W]`.
    pub out_proj_weight: Vec<f32>,
    /// `attn.out_proj.bias` `[W]`.
    pub out_proj_bias: Vec<f32>,
    /// `ln_2.weight`, `ln_2.bias`.
    pub ln_2: [Vec<f32>; 2],
    /// `mlp.c_fc.weight` `[M, W]`.
    pub fc_weight: Vec<f32>,
    /// `mlp.c_fc.bias` `[M]`.
    pub fc_bias: Vec<f32>,
    /// `mlp.c_proj.weight` `[W, M]`.
    pub proj_weight: Vec<f32>,
    /// `mlp.c_proj.bias` `[W]`.
    pub proj_bias: Vec<f32>,
}

/// Text-tower weights as stored (f32), before packing.
#[derive(Clone, Debug)]
pub struct RawWeights {
    /// Shape.
    pub cfg: TextConfig,
    /// `[vocab, W]`.
    pub token_embedding: Vec<f32>,
    /// `[context, W]`.
    pub positional_embedding: Vec<f32>,
    /// Residual blocks.
    pub blocks: Vec<RawBlock>,
    /// `ln_final.weight`, `ln_final.bias`.
    pub ln_final: [Vec<f32>; 2],
    /// `[W, embed_dim]` (`x @ text_projection`).
    pub text_projection: Vec<f32>,
}

impl RawWeights {
    /// Deterministic random weights of shape `cfg` (for benchmarks).
    pub fn random(cfg: &TextConfig, seed: u64) -> Self {
        let mut rng = crate::rng::Rng::new(seed);
        let mut v =
            |n: usize, s: f32| -> Vec<f32> { (0..n).map(|_| (rng.range(-1.0, 1.0)) * s).collect() };
        let (w, m) = (cfg.width, cfg.mlp);
        let ws = (w as f32).powf(-0.5);
        let blocks = (0..cfg.layers)
            .map(|_| RawBlock {
                ln_1: [v(w, 0.1).iter().map(|x| 1.0 + x).collect(), v(w, 0.1)],
                in_proj_weight: v(3 * w * w, ws),
                in_proj_bias: v(3 * w, 0.02),
                out_proj_weight: v(w * w, ws),
                out_proj_bias: v(w, 0.02),
                ln_2: [v(w, 0.1).iter().map(|x| 1.0 + x).collect(), v(w, 0.1)],
                fc_weight: v(m * w, ws),
                fc_bias: v(m, 0.02),
                proj_weight: v(w * m, (m as f32).powf(-0.5)),
                proj_bias: v(w, 0.02),
            })
            .collect();
        RawWeights {
            cfg: cfg.clone(),
            token_embedding: v(cfg.vocab * w, 0.02),
            positional_embedding: v(cfg.context * w, 0.01),
            blocks,
            ln_final: [vec![1.0; w], vec![0.0; w]],
            text_projection: v(w * cfg.embed_dim, ws),
        }
    }

    /// Reads the text tower from open_clip safetensors bytes (`path` names the file in
    /// errors). `config` is the parsed `open_clip_config.json` (or a bare model config);
    /// without it the heads default to ViT-B-16's 8 and the rest comes from the shapes.
    /// Tensors of other towers (`visual.*`, `logit_scale`) are ignored.
    pub fn from_safetensors(
        bytes: &[u8],
        path: &Path,
        config: Option<&serde_json::Value>,
    ) -> Result<Self> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| Error::format(path, format!("not a safetensors file: {e}")))?;
        let prefix = if st.tensor("token_embedding.weight").is_err()
            && st.tensor("text.token_embedding.weight").is_ok()
        {
            "text."
        } else {
            ""
        };
        let r = Reader { st, path, prefix };
        let (s, token_embedding) = r.get("token_embedding.weight", &[None, None])?;
        let (vocab, w) = (s[0], s[1]);
        let (s, positional_embedding) = r.get("positional_embedding", &[None, Some(w)])?;
        let context = s[0];
        let (s, text_projection) = r.get("text_projection", &[Some(w), None])?;
        let embed_dim = s[1];
        let ln_final = [
            r.get("ln_final.weight", &[Some(w)])?.1,
            r.get("ln_final.bias", &[Some(w)])?.1,
        ];
        let mut layers = 0;
        while r.has(&format!("transformer.resblocks.{layers}.ln_1.weight")) {
            layers += 1;
        }
        if layers == 0 {
            return Err(Error::format(
                path,
                format!("missing tensor {prefix}transformer.resblocks.0.ln_1.weight"),
            ));
        }
        let mlp = r
            .shape("transformer.resblocks.0.mlp.c_fc.weight")
            .map(|s| s[0])
            .unwrap_or(4 * w);
        let mut blocks = Vec::with_capacity(layers);
        for i in 0..layers {
            let g = |n: &str, shape: &[usize]| -> Result<Vec<f32>> {
                let shape: Vec<Option<usize>> = shape.iter().map(|&d| Some(d)).collect();
                Ok(r.get(&format!("transformer.resblocks.{i}.{n}"), &shape)?.1)
            };
            blocks.push(RawBlock {
                ln_1: [g("ln_1.weight", &[w])?, g("ln_1.bias", &[w])?],
                in_proj_weight: g("attn.in_proj_weight", &[3 * w, w])?,
                in_proj_bias: g("attn.in_proj_bias", &[3 * w])?,
                out_proj_weight: g("attn.out_proj.weight", &[w, w])?,
                out_proj_bias: g("attn.out_proj.bias", &[w])?,
                ln_2: [g("ln_2.weight", &[w])?, g("ln_2.bias", &[w])?],
                fc_weight: g("mlp.c_fc.weight", &[mlp, w])?,
                fc_bias: g("mlp.c_fc.bias", &[mlp])?,
                proj_weight: g("mlp.c_proj.weight", &[w, mlp])?,
                proj_bias: g("mlp.c_proj.bias", &[w])?,
            });
        }
        let mut cfg = TextConfig {
            vocab,
            context,
            width: w,
            heads: 8,
            layers,
            mlp,
            embed_dim,
            quick_gelu: false,
        };
        if let Some(c) = config {
            apply_config(&mut cfg, c).map_err(|m| Error::format(path, m))?;
        } else if !w.is_multiple_of(8) {
            return Err(Error::format(
                path,
                format!("width {w} is not a multiple of 8 heads; give open_clip_config.json"),
            ));
        }
        if vocab < super::tokenizer::VOCAB {
            return Err(Error::format(
                path,
                format!(
                    "token_embedding has {vocab} rows; the CLIP tokenizer needs {}",
                    super::tokenizer::VOCAB
                ),
            ));
        }
        if context < 2 {
            return Err(Error::format(path, "positional_embedding needs ≥ 2 rows"));
        }
        Ok(RawWeights {
            cfg,
            token_embedding,
            positional_embedding,
            blocks,
            ln_final,
            text_projection,
        })
    }
}

/// Checks `config` (open_clip_config.json's `model_cfg`, or the bare model config) against
/// the shapes read from the tensors and takes the heads and activation from it.
fn apply_config(cfg: &mut TextConfig, c: &serde_json::Value) -> std::result::Result<(), String> {
    let m = c.get("model_cfg").unwrap_or(c);
    let t = m
        .get("text_cfg")
        .ok_or("config: no model_cfg.text_cfg (is this open_clip_config.json?)")?;
    let num = |v: &serde_json::Value, k: &str| -> std::result::Result<Option<usize>, String> {
        match v.get(k) {
            None | Some(serde_json::Value::Null) => Ok(None),
            Some(x) => x
                .as_u64()
                .map(|n| Some(n as usize))
                .ok_or(format!("config: {k} is not a count")),
        }
    };
    for (k, have) in [
        ("width", cfg.width),
        ("layers", cfg.layers),
        ("context_length", cfg.context),
        ("vocab_size", cfg.vocab),
    ] {
        if let Some(want) = num(t, k)? {
            if want != have {
                return Err(format!(
                    "config text_cfg.{k} = {want} but the tensors give {have}"
                ));
            }
        }
    }
    if let Some(e) = num(m, "embed_dim")? {
        if e != cfg.embed_dim {
            return Err(format!(
                "config embed_dim = {e} but text_projection gives {}",
                cfg.embed_dim
            ));
        }
    }
    if let Some(r) = t.get("mlp_ratio").and_then(|v| v.as_f64()) {
        if (r * cfg.width as f64).round() as usize != cfg.mlp {
            return Err(format!(
                "config text_cfg.mlp_ratio = {r} but mlp.c_fc gives {}",
                cfg.mlp
            ));
        }
    }
    cfg.heads = num(t, "heads")?.unwrap_or(8);
    if cfg.heads == 0 || !cfg.width.is_multiple_of(cfg.heads) {
        return Err(format!(
            "config text_cfg.heads = {} does not divide width {}",
            cfg.heads, cfg.width
        ));
    }
    cfg.quick_gelu = m
        .get("quick_gelu")
        .and_then(|v| v.as_bool())
        .unwrap_or(false);
    // Variants this forward does not implement.
    let set = |k: &str| t.get(k).is_some_and(|v| !v.is_null() && v != false);
    for k in [
        "hf_model_name",
        "ls_init_value",
        "embed_cls",
        "no_causal_mask",
        "proj_bias",
        "attn_pooler_heads",
    ] {
        if set(k) {
            return Err(format!("config text_cfg.{k} is set; not supported"));
        }
    }
    if let Some(p) = t.get("pool_type").and_then(|v| v.as_str()) {
        if p != "argmax" {
            return Err(format!(
                "config text_cfg.pool_type = {p:?}; only \"argmax\" is supported"
            ));
        }
    }
    Ok(())
}

struct Reader<'a> {
    st: SafeTensors<'a>,
    path: &'a Path,
    prefix: &'static str,
}

impl Reader<'_> {
    fn has(&self, name: &str) -> bool {
        self.st.tensor(&format!("{}{name}", self.prefix)).is_ok()
    }

    fn shape(&self, name: &str) -> Option<Vec<usize>> {
        self.st
            .tensor(&format!("{}{name}", self.prefix))
            .ok()
            .map(|t| t.shape().to_vec())
    }

    fn get(&self, name: &str, shape: &[Option<usize>]) -> Result<(Vec<usize>, Vec<f32>)> {
        let full = format!("{}{name}", self.prefix);
        crate::model::safetensors_io::tensor_f32(&self.st, &full, shape, self.path)
    }
}

struct Linear {
    w: Packed,
    b: Vec<f32>,
}

impl Linear {
    fn new(w: &[f32], b: &[f32], out: usize, inp: usize) -> Self {
        Linear {
            w: Packed::from_rows(w, out, inp),
            b: b.to_vec(),
        }
    }
}

struct Block {
    ln_1: [Vec<f32>; 2],
    qkv: Linear,
    out: Linear,
    ln_2: [Vec<f32>; 2],
    fc: Linear,
    proj: Linear,
}

/// Packed weights ready for the forward.
pub struct TextTower {
    cfg: TextConfig,
    kernel: Kernel,
    token_embedding: Vec<f32>,
    positional_embedding: Vec<f32>,
    blocks: Vec<Block>,
    ln_final: [Vec<f32>; 2],
    projection: Linear,
}

/// Caller-owned buffers of a forward over `rows` tokens (reused between calls).
#[derive(Default)]
pub struct Scratch {
    x: Vec<f32>,
    h: Vec<f32>,
    qkv: Vec<f32>,
    att: Vec<f32>,
    mlp: Vec<f32>,
    scores: Vec<f32>,
}

impl TextTower {
    /// Packs `raw` for the fastest kernel this CPU has.
    pub fn new(raw: &RawWeights) -> Self {
        Self::with_kernel(raw, Kernel::detect())
    }

    /// Packs `raw` for `kernel`.
    pub fn with_kernel(raw: &RawWeights, kernel: Kernel) -> Self {
        let c = &raw.cfg;
        let (w, m) = (c.width, c.mlp);
        let blocks = raw
            .blocks
            .iter()
            .map(|b| Block {
                ln_1: b.ln_1.clone(),
                qkv: Linear::new(&b.in_proj_weight, &b.in_proj_bias, 3 * w, w),
                out: Linear::new(&b.out_proj_weight, &b.out_proj_bias, w, w),
                ln_2: b.ln_2.clone(),
                fc: Linear::new(&b.fc_weight, &b.fc_bias, m, w),
                proj: Linear::new(&b.proj_weight, &b.proj_bias, w, m),
            })
            .collect();
        // text_projection is [W, E]: as a Linear its weight is the transpose.
        let e = c.embed_dim;
        let mut pt = vec![0f32; e * w];
        for i in 0..w {
            for j in 0..e {
                pt[j * w + i] = raw.text_projection[i * e + j];
            }
        }
        TextTower {
            cfg: c.clone(),
            kernel,
            token_embedding: raw.token_embedding.clone(),
            positional_embedding: raw.positional_embedding.clone(),
            blocks,
            ln_final: raw.ln_final.clone(),
            projection: Linear::new(&pt, &vec![0.0; e], e, w),
        }
    }

    /// The shape.
    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }

    /// The GEMM kernel in use.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Encodes several token sequences (each `[SOT, …, EOT]`, ≤ context, ids < vocab) in
    /// one pass whose matrix products cover all their tokens; writes one unit vector of
    /// `embed_dim` per sequence into `out`.
    pub fn forward_batch(
        &self,
        seqs: &[&[u32]],
        scratch: &mut Scratch,
        out: &mut [f32],
    ) -> Result<()> {
        let c = &self.cfg;
        let (w, e) = (c.width, c.embed_dim);
        if out.len() != seqs.len() * e {
            return Err(Error::invalid("forward: output size"));
        }
        // Rows to run per sequence: up to the first largest id (open_clip's argmax pool).
        let mut lens = Vec::with_capacity(seqs.len());
        for s in seqs {
            if s.is_empty() || s.len() > c.context {
                return Err(Error::invalid(format!(
                    "token sequence of length {} (1..={} allowed)",
                    s.len(),
                    c.context
                )));
            }
            if let Some(&bad) = s.iter().find(|&&t| t as usize >= c.vocab) {
                return Err(Error::invalid(format!(
                    "token id {bad} ≥ vocab {}",
                    c.vocab
                )));
            }
            let max = *s.iter().max().expect("non-empty");
            lens.push(s.iter().position(|&t| t == max).expect("present") + 1);
        }
        let rows: usize = lens.iter().sum();
        let sc = scratch;
        sc.x.resize(rows * w, 0.0);
        sc.h.resize(rows * w, 0.0);
        sc.qkv.resize(rows * 3 * w, 0.0);
        sc.att.resize(rows * w, 0.0);
        sc.mlp.resize(rows * c.mlp, 0.0);
        sc.scores.resize(c.context, 0.0);
        let mut r = 0;
        for (s, &n) in seqs.iter().zip(&lens) {
            for (p, &t) in s[..n].iter().enumerate() {
                let dst = &mut sc.x[(r + p) * w..][..w];
                let te = &self.token_embedding[t as usize * w..][..w];
                let pe = &self.positional_embedding[p * w..][..w];
                for ((d, a), b) in dst.iter_mut().zip(te).zip(pe) {
                    *d = a + b;
                }
            }
            r += n;
        }
        let k = self.kernel;
        let last = self.blocks.len() - 1;
        for (li, b) in self.blocks.iter().enumerate() {
            layer_norm(&sc.x, &mut sc.h, w, &b.ln_1);
            gemm(k, &sc.h, rows, &b.qkv.w, &b.qkv.b, &mut sc.qkv);
            attention(&sc.qkv, &mut sc.att, &lens, w, c.heads, &mut sc.scores);
            let mut m = rows;
            if li == last {
                // After the last attention only each sequence's pooled (last) row matters:
                // compact those rows to the front and finish the block on them alone.
                let mut r = 0;
                for (i, &n) in lens.iter().enumerate() {
                    r += n;
                    sc.x.copy_within((r - 1) * w..r * w, i * w);
                    sc.att.copy_within((r - 1) * w..r * w, i * w);
                }
                m = seqs.len();
            }
            let (x, h) = (&mut sc.x[..m * w], &mut sc.h[..m * w]);
            gemm(k, &sc.att, m, &b.out.w, &b.out.b, h);
            add(x, h);
            layer_norm(x, h, w, &b.ln_2);
            let f = &mut sc.mlp[..m * c.mlp];
            gemm(k, h, m, &b.fc.w, &b.fc.b, f);
            gelu(f, c.quick_gelu);
            gemm(k, f, m, &b.proj.w, &b.proj.b, h);
            add(x, h);
        }
        let pooled = &sc.x[..seqs.len() * w];
        let mut normed = vec![0f32; seqs.len() * w];
        layer_norm(pooled, &mut normed, w, &self.ln_final);
        gemm(
            k,
            &normed,
            seqs.len(),
            &self.projection.w,
            &self.projection.b,
            out,
        );
        for v in out.chunks_exact_mut(e) {
            let n = v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
            if n > 0.0 {
                v.iter_mut().for_each(|x| *x = (*x as f64 / n) as f32);
            }
        }
        Ok(())
    }
}

fn add(x: &mut [f32], y: &[f32]) {
    for (a, b) in x.iter_mut().zip(y) {
        *a += b;
    }
}

/// Row-wise LayerNorm (biased variance, eps 1e-5) of `x` into `out`.
pub(crate) fn layer_norm(x: &[f32], out: &mut [f32], w: usize, gb: &[Vec<f32>; 2]) {
    for (row, o) in x.chunks_exact(w).zip(out.chunks_exact_mut(w)) {
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / w as f64;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / w as f64;
        let inv = 1.0 / (var + LN_EPS as f64).sqrt();
        for i in 0..w {
            o[i] = ((row[i] as f64 - mean) * inv) as f32 * gb[0][i] + gb[1][i];
        }
    }
}

/// Causal multi-head attention of packed `qkv` rows (`[rows, 3W]`: q | k | v), one
/// sequence per `lens` entry, into `out` (`[rows, W]`).
pub(crate) fn attention(
    qkv: &[f32],
    out: &mut [f32],
    lens: &[usize],
    w: usize,
    heads: usize,
    scores: &mut [f32],
) {
    let hd = w / heads;
    let scale = 1.0 / (hd as f32).sqrt();
    let mut r0 = 0;
    for &n in lens {
        for h in 0..heads {
            for i in 0..n {
                let q = &qkv[(r0 + i) * 3 * w + h * hd..][..hd];
                let mut max = f32::NEG_INFINITY;
                for j in 0..=i {
                    let kv = &qkv[(r0 + j) * 3 * w + w + h * hd..][..hd];
                    let s = dot(q, kv) * scale;
                    scores[j] = s;
                    max = max.max(s);
                }
                let mut sum = 0f32;
                for s in &mut scores[..=i] {
                    *s = exp_approx(*s - max);
                    sum += *s;
                }
                let inv = 1.0 / sum;
                let o = &mut out[(r0 + i) * w + h * hd..][..hd];
                o.fill(0.0);
                for j in 0..=i {
                    let p = scores[j] * inv;
                    let v = &qkv[(r0 + j) * 3 * w + 2 * w + h * hd..][..hd];
                    for (a, b) in o.iter_mut().zip(v) {
                        *a += p * b;
                    }
                }
            }
        }
        r0 += n;
    }
}

/// Exact (erf) GELU, or QuickGELU, in place.
pub(crate) fn gelu(x: &mut [f32], quick: bool) {
    if quick {
        x.iter_mut().for_each(|v| *v /= 1.0 + (-1.702 * *v).exp());
    } else {
        x.iter_mut()
            .for_each(|v| *v = 0.5 * *v * (1.0 + erf(*v * std::f32::consts::FRAC_1_SQRT_2)));
    }
}

/// erf to |error| < 5e-7: Abramowitz & Stegun 7.1.26 in f32, branch-free so the GELU loop
/// vectorises.
#[inline(always)]
fn erf(x: f32) -> f32 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_8 + t * (-1.453_152 + t * 1.061_405_4))));
    let y = 1.0 - poly * exp_approx(-z * z);
    if x < 0.0 {
        -y
    } else {
        y
    }
}

/// e^x for x ≤ 0 (flushes below −87) to a few ulp: n = round(x·log₂e) by the 1.5·2²³ trick,
/// r = x − n·ln2 (Cody–Waite), e^r by a degree-7 Taylor polynomial, 2ⁿ via exponent bits.
/// Plain arithmetic, so loops over it vectorise without a libm call per element.
#[inline(always)]
fn exp_approx(x: f32) -> f32 {
    let x = x.max(-87.0);
    let n = (x * std::f32::consts::LOG2_E + 12_582_912.0) - 12_582_912.0;
    // Cody–Waite: ln 2 split so n·C1 is exact and r keeps its low bits.
    let r = (x - n * 0.693_359_4) - n * -2.121_944_4e-4;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r / 5040.0))))));
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// `Σ a·b` in eight lanes (vectorisable, unlike a sequential sum).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The textbook forward with ijk loops over the PyTorch-layout weights: the baseline the
/// benchmark compares against and an independent check of [`TextTower`].
pub fn forward_naive(raw: &RawWeights, ids: &[u32]) -> Vec<f32> {
    let c = &raw.cfg;
    let (w, e, m) = (c.width, c.embed_dim, c.mlp);
    let max = *ids.iter().max().expect("non-empty");
    let n = ids.iter().position(|&t| t == max).expect("present") + 1;
    let lin = |x: &[f32], wt: &[f32], b: &[f32], out_d: usize, in_d: usize| -> Vec<f32> {
        let mut y = vec![0f32; n * out_d];
        for i in 0..n {
            for o in 0..out_d {
                let mut s = b[o];
                for t in 0..in_d {
                    s += x[i * in_d + t] * wt[o * in_d + t];
                }
                y[i * out_d + o] = s;
            }
        }
        y
    };
    let mut x = vec![0f32; n * w];
    for p in 0..n {
        for i in 0..w {
            x[p * w + i] =
                raw.token_embedding[ids[p] as usize * w + i] + raw.positional_embedding[p * w + i];
        }
    }
    let mut h = vec![0f32; n * w];
    let mut scores = vec![0f32; n];
    for b in &raw.blocks {
        layer_norm(&x, &mut h, w, &b.ln_1);
        let qkv = lin(&h, &b.in_proj_weight, &b.in_proj_bias, 3 * w, w);
        let mut att = vec![0f32; n * w];
        attention(&qkv, &mut att, &[n], w, c.heads, &mut scores);
        add(
            &mut x,
            &lin(&att, &b.out_proj_weight, &b.out_proj_bias, w, w),
        );
        layer_norm(&x, &mut h, w, &b.ln_2);
        let mut f = lin(&h, &b.fc_weight, &b.fc_bias, m, w);
        gelu(&mut f, c.quick_gelu);
        add(&mut x, &lin(&f, &b.proj_weight, &b.proj_bias, w, m));
    }
    let mut pooled = vec![0f32; w];
    layer_norm(&x[(n - 1) * w..], &mut pooled, w, &raw.ln_final);
    let mut y = vec![0f32; e];
    for j in 0..e {
        y[j] = (0..w)
            .map(|i| pooled[i] * raw.text_projection[i * e + j])
            .sum();
    }
    let norm = y.iter().map(|v| v * v).sum::<f32>().sqrt();
    y.iter().map(|v| v / norm).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn erf_and_exp_are_accurate() {
        for i in -4000i32..=4000 {
            let x = i as f32 * 0.002;
            let want = libm_erf(x as f64);
            assert!(
                (erf(x) as f64 - want).abs() < 5e-7,
                "erf({x}): {} vs {want}",
                erf(x)
            );
            let y = -(i.abs() as f32) * 0.02;
            let e = (y as f64).exp();
            assert!(
                ((exp_approx(y) as f64) - e).abs() <= 3e-7 * e + 1e-38,
                "exp({y})"
            );
        }
    }

    /// erf by its Taylor series for |x| ≤ 3, by erfc's asymptotic series beyond (both far
    /// inside the tolerance in f64).
    fn libm_erf(x: f64) -> f64 {
        if x.abs() > 3.0 {
            let z = x.abs();
            let (mut term, mut sum) = (1.0, 1.0);
            for k in 1..8 {
                term *= -(2.0 * k as f64 - 1.0) / (2.0 * z * z);
                sum += term;
            }
            let erfc = (-z * z).exp() / (z * std::f64::consts::PI.sqrt()) * sum;
            return x.signum() * (1.0 - erfc);
        }
        let (mut term, mut sum, mut n) = (x, x, 0.0);
        while term.abs() > 1e-17 * sum.abs().max(1e-300) {
            n += 1.0;
            term *= -x * x / n;
            sum += term / (2.0 * n + 1.0);
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }
}
