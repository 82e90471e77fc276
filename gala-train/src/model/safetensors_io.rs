//! Head weights as a safetensors file with PyTorch state-dict names (`weight` is
//! `[out, in]`): `q_proj.weight [d,d]`, `q_proj.bias [d]`, `q_norm|k_norm|v_norm.weight|bias
//! [d]`, `codebook_ins [N_c,d]`, `codebook_lang [N_c,d_c]`, `lift.{i}.weight|bias` and the
//! optional `code_lang [N_c,d_lang]`. F32, F16 or BF16 on input; F32 on output.

use super::{HeadWeights, LinearF32};
use crate::{Error, Result};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use std::path::Path;

struct Reader<'a> {
    st: SafeTensors<'a>,
    path: &'a Path,
}

impl Reader<'_> {
    fn has(&self, name: &str) -> bool {
        self.st.tensor(name).is_ok()
    }

    /// Tensor `name` as f32 with the given shape (`None` entries: any size, returned).
    fn get(&self, name: &str, shape: &[Option<usize>]) -> Result<(Vec<usize>, Vec<f32>)> {
        tensor_f32(&self.st, name, shape, self.path)
    }
}

/// Tensor `name` of `st` (read from `path`, named in errors) as f32, checked against
/// `shape` (`None` entries: any size; the actual shape is returned): F32, F16 or BF16
/// storage, every value finite. Shared by every safetensors reader (head import, the CLIP
/// text tower, stage-1 checkpoints).
pub(crate) fn tensor_f32(
    st: &SafeTensors<'_>,
    name: &str,
    shape: &[Option<usize>],
    path: &Path,
) -> Result<(Vec<usize>, Vec<f32>)> {
    let t = st
        .tensor(name)
        .map_err(|_| Error::format(path, format!("missing tensor {name}")))?;
    let got = t.shape().to_vec();
    let ok = got.len() == shape.len()
        && got
            .iter()
            .zip(shape)
            .all(|(g, s)| s.is_none_or(|s| s == *g));
    if !ok {
        let want: Vec<String> = shape
            .iter()
            .map(|s| s.map_or("?".into(), |v| v.to_string()))
            .collect();
        return Err(Error::format(
            path,
            format!(
                "tensor {name} has shape {got:?}, expected [{}]",
                want.join(", ")
            ),
        ));
    }
    let data = t.data();
    let v: Vec<f32> = match t.dtype() {
        Dtype::F32 => data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F16 => data
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::BF16 => data
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        other => {
            return Err(Error::format(
                path,
                format!("tensor {name} has dtype {other:?}; F32, F16 or BF16 expected"),
            ))
        }
    };
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::format(
            path,
            format!("tensor {name} has a non-finite value at element {i}"),
        ));
    }
    Ok((got, v))
}

/// Parses safetensors bytes (read from `path`, named in errors) into head weights.
/// Unknown tensor names are rejected so a wrong file is not half-imported.
pub fn import(bytes: &[u8], path: &Path) -> Result<HeadWeights> {
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| Error::format(path, format!("not a safetensors file: {e}")))?;
    let r = Reader { st, path };
    let (shape, q_weight) = r.get("q_proj.weight", &[None, None])?;
    let d = shape[0];
    if shape[1] != d {
        return Err(Error::format(
            path,
            format!("q_proj.weight must be square, is {shape:?}"),
        ));
    }
    let vec_d = [Some(d)];
    let (_, q_bias) = r.get("q_proj.bias", &vec_d)?;
    let norm = |n: &str| -> Result<[Vec<f32>; 2]> {
        Ok([
            r.get(&format!("{n}.weight"), &vec_d)?.1,
            r.get(&format!("{n}.bias"), &vec_d)?.1,
        ])
    };
    let (q_norm, k_norm, v_norm) = (norm("q_norm")?, norm("k_norm")?, norm("v_norm")?);
    let (shape, codebook_ins) = r.get("codebook_ins", &[None, Some(d)])?;
    let n = shape[0];
    let (_, codebook_lang) = r.get("codebook_lang", &[Some(n), Some(d)])?;
    let mut lift = Vec::new();
    let mut width = d;
    while r.has(&format!("lift.{}.weight", lift.len())) {
        let i = lift.len();
        if i == gala_formats::MAX_LAYERS {
            return Err(Error::format(
                path,
                format!("more than {} lift layers", gala_formats::MAX_LAYERS),
            ));
        }
        let (s, weight) = r.get(&format!("lift.{i}.weight"), &[None, Some(width)])?;
        let (_, bias) = r.get(&format!("lift.{i}.bias"), &[Some(s[0])])?;
        lift.push(LinearF32 {
            out_dim: s[0],
            in_dim: width,
            weight,
            bias,
        });
        width = s[0];
    }
    if lift.is_empty() {
        return Err(Error::format(path, "missing tensor lift.0.weight"));
    }
    let d_lang = width;
    let code_lang = if r.has("code_lang") {
        Some(r.get("code_lang", &[Some(n), Some(d_lang)])?.1)
    } else {
        None
    };
    let known = |name: &str| {
        matches!(
            name,
            "q_proj.weight"
                | "q_proj.bias"
                | "q_norm.weight"
                | "q_norm.bias"
                | "k_norm.weight"
                | "k_norm.bias"
                | "v_norm.weight"
                | "v_norm.bias"
                | "codebook_ins"
                | "codebook_lang"
                | "code_lang"
        ) || name
            .strip_prefix("lift.")
            .and_then(|s| s.split_once('.'))
            .is_some_and(|(i, p)| {
                i.parse::<usize>().is_ok_and(|i| i < lift.len()) && (p == "weight" || p == "bias")
            })
    };
    let mut unknown: Vec<&str> = r.st.names().into_iter().filter(|n| !known(n)).collect();
    if !unknown.is_empty() {
        unknown.sort();
        return Err(Error::format(
            path,
            format!("unexpected tensors: {}", unknown.join(", ")),
        ));
    }
    Ok(HeadWeights {
        d_ins: d,
        n_codes: n,
        d_lang,
        q_weight,
        q_bias,
        q_norm,
        k_norm,
        v_norm,
        codebook_ins,
        codebook_lang,
        lift,
        code_lang,
        // A state dict has no architecture flag: the DESIGN head.
        no_residual: false,
    })
}

/// Serialises head weights as f32 safetensors (the inverse of [`import`]).
pub fn export(h: &HeadWeights) -> Result<Vec<u8>> {
    let (d, n) = (h.d_ins, h.n_codes);
    let mut items: Vec<(String, Vec<usize>, &[f32])> = vec![
        ("q_proj.weight".into(), vec![d, d], &h.q_weight),
        ("q_proj.bias".into(), vec![d], &h.q_bias),
        ("q_norm.weight".into(), vec![d], &h.q_norm[0]),
        ("q_norm.bias".into(), vec![d], &h.q_norm[1]),
        ("k_norm.weight".into(), vec![d], &h.k_norm[0]),
        ("k_norm.bias".into(), vec![d], &h.k_norm[1]),
        ("v_norm.weight".into(), vec![d], &h.v_norm[0]),
        ("v_norm.bias".into(), vec![d], &h.v_norm[1]),
        ("codebook_ins".into(), vec![n, d], &h.codebook_ins),
        ("codebook_lang".into(), vec![n, d], &h.codebook_lang),
    ];
    for (i, l) in h.lift.iter().enumerate() {
        items.push((
            format!("lift.{i}.weight"),
            vec![l.out_dim, l.in_dim],
            &l.weight,
        ));
        items.push((format!("lift.{i}.bias"), vec![l.out_dim], &l.bias));
    }
    if let Some(t) = &h.code_lang {
        items.push(("code_lang".into(), vec![n, h.d_lang], t));
    }
    let bytes: Vec<Vec<u8>> = items
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views = items
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            TensorView::new(Dtype::F32, shape.clone(), b).map(|v| (name.clone(), v))
        })
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| Error::invalid(format!("safetensors: {e}")))?;
    safetensors::serialize(views, None).map_err(|e| Error::invalid(format!("safetensors: {e}")))
}
