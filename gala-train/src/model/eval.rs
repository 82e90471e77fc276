//! `model eval`: the head over a feature file (`[N, d]` per Gaussian, f32 or f16, or an
//! `[H, W, d]` f16 map), written as `.npy` outputs.

use crate::data::npy::{write_npy, NpyArray, NpyData};
use crate::{Error, Result};
use gala_formats::Model;
use gala_infer::{Features, Head, InferError, Mode, Outputs, Simd};
use rayon::prelude::*;
use std::path::Path;

/// What to compute.
#[derive(Clone, Copy, Debug)]
pub struct EvalOptions<'a> {
    /// Exact or codebook mode.
    pub mode: Mode,
    /// Unit text embedding (`[d_lang]`) for relevancy, if wanted.
    pub text: Option<&'a [f32]>,
    /// Negatives `[n, d_lang]` used when the model carries none.
    pub negatives: Option<&'a [f32]>,
    /// Kernels.
    pub simd: Simd,
}

/// Results, item-major; `lead` is the feature file's shape without the last axis.
#[derive(Clone, Debug)]
pub struct EvalResult {
    /// Shape of the items (`[N]` or `[H, W]`).
    pub lead: Vec<usize>,
    /// `[.., d_lang]` unit vectors.
    pub lang: Vec<f32>,
    /// `[.., N_c]`.
    pub probs: Vec<f32>,
    /// `[..]` code ids.
    pub codes: Vec<u16>,
    /// `[..]` relevancy, when a text was given.
    pub relevancy: Option<Vec<f32>>,
    /// `d_lang`.
    pub d_lang: usize,
    /// `N_c`.
    pub n_codes: usize,
}

fn infer_err(e: InferError) -> Error {
    Error::invalid(e.to_string())
}

/// Items per parallel task: large enough to amortise the per-task scratch.
const CHUNK: usize = 4096;

/// Evaluates `model` on the features of `feats` (read from `path`).
pub fn evaluate(
    model: &Model<'_>,
    feats: &NpyArray,
    path: &Path,
    opts: &EvalOptions<'_>,
) -> Result<EvalResult> {
    let d = model.d_ins as usize;
    let shape = &feats.shape;
    let ok_rank = matches!(shape.len(), 2 | 3);
    if !ok_rank || shape.last() != Some(&d) {
        return Err(Error::format(
            path,
            format!("features have shape {shape:?}; expected [N, {d}] or [H, W, {d}]"),
        ));
    }
    let lead = shape[..shape.len() - 1].to_vec();
    let n: usize = lead.iter().product();
    let features = match &feats.data {
        NpyData::F16(v) => Features::F16(v),
        NpyData::F32(v) => Features::F32(v),
        _ => {
            return Err(Error::format(
                path,
                format!(
                    "features have dtype {:?}; expected float32 or float16",
                    feats.dtype()
                ),
            ))
        }
    };
    let sizes = Head::sizes(model);
    let mut ws = vec![0f32; sizes.workspace];
    let mut scratch = vec![0f32; sizes.scratch];
    let head = Head::new(model, &mut ws, &mut scratch, opts.simd).map_err(infer_err)?;
    let (dl, nc) = (head.d_lang(), head.n_codes());
    if let Some(t) = opts.text {
        if t.len() != dl {
            return Err(Error::invalid(format!(
                "text embedding has {} values, the model's d_lang is {dl}",
                t.len()
            )));
        }
        if head.negatives().is_empty() && opts.negatives.is_none() {
            return Err(Error::invalid(
                "the model has no canonical negatives; pass --embeddings with a \"negatives\" list",
            ));
        }
    }
    let mut lang = vec![0f32; n * dl];
    let mut probs = vec![0f32; n * nc];
    let mut codes = vec![0u16; n];
    lang.par_chunks_mut(CHUNK * dl)
        .zip(probs.par_chunks_mut(CHUNK * nc))
        .zip(codes.par_chunks_mut(CHUNK))
        .enumerate()
        .try_for_each(|(i, ((l, p), c))| {
            let start = i * CHUNK * d;
            let len = c.len() * d;
            let f = match features {
                Features::F32(x) => Features::F32(&x[start..start + len]),
                Features::F16(x) => Features::F16(&x[start..start + len]),
            };
            let mut scratch = vec![0f32; head.scratch_len()];
            let out = Outputs {
                lang: Some(l),
                probs: Some(p),
                codes: Some(c),
            };
            head.eval(opts.mode, f, &mut scratch, out)
        })
        .map_err(infer_err)?;
    let relevancy = match opts.text {
        None => None,
        Some(t) => {
            let negs = if head.negatives().is_empty() {
                opts.negatives.unwrap_or(&[])
            } else {
                head.negatives()
            };
            let mut r = vec![0f32; n];
            r.par_iter_mut()
                .zip(lang.par_chunks(dl))
                .try_for_each(|(o, l)| gala_infer::relevancy(l, t, negs).map(|v| *o = v))
                .map_err(infer_err)?;
            Some(r)
        }
    };
    Ok(EvalResult {
        lead,
        lang,
        probs,
        codes,
        relevancy,
        d_lang: dl,
        n_codes: nc,
    })
}

/// Writes `lang.npy` (f32 `[.., d_lang]`), `probs.npy` (f32 `[.., N_c]`), `codes.npy`
/// (int32 `[..]`; -1 marks an item whose features were not finite, see
/// [`gala_infer::INVALID_CODE`]) and, with a text, `relevancy.npy` (f32 `[..]`) into `dir`.
pub fn write_outputs(dir: &Path, r: &EvalResult) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let with = |last: usize| {
        let mut s = r.lead.clone();
        s.push(last);
        s
    };
    write_npy(dir.join("lang.npy"), &with(r.d_lang), &r.lang)?;
    write_npy(dir.join("probs.npy"), &with(r.n_codes), &r.probs)?;
    let codes: Vec<i32> = r
        .codes
        .iter()
        .map(|&c| {
            if c == gala_infer::INVALID_CODE {
                -1
            } else {
                c as i32
            }
        })
        .collect();
    write_npy(dir.join("codes.npy"), &r.lead, &codes)?;
    if let Some(rel) = &r.relevancy {
        write_npy(dir.join("relevancy.npy"), &r.lead, rel)?;
    }
    Ok(())
}
