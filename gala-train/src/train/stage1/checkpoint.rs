//! Stage-1 checkpoints: one safetensors file (`RUN/checkpoints/stage1.safetensors`) with
//! every tensor of [`TrainerState`] in f32 and the step, voxel and extent as metadata;
//! written to a temporary file and renamed, so a crash keeps the previous one.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};

use super::anchors::Anchors;
use super::config::Stage1Config;
use super::trainer::{Stage1Trainer, TrainView, TrainerState};
use crate::gpu::Context;
use crate::{Error, Result};

const ADAM: [&str; 5] = ["decoders", "offsets", "feats", "seg_feats", "log_scaling"];

/// Writes the trainer's state to `path` (atomically). Refuses non-finite parameters, so
/// NaN never reaches a saved file and the last good checkpoint stays.
pub fn write(path: &Path, t: &mut Stage1Trainer) -> Result<()> {
    let s = t.state()?;
    if !s.anchors.is_finite() || s.decoders.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid(format!(
            "stage 1: non-finite parameters at step {}; the last checkpoint is kept",
            s.step
        )));
    }
    let a = &s.anchors;
    let mut tensors: Vec<(String, Vec<f32>)> = vec![
        ("positions".into(), a.positions.clone()),
        ("offsets".into(), a.offsets.clone()),
        ("feats".into(), a.feats.clone()),
        ("seg_feats".into(), a.seg_feats.clone()),
        ("log_scaling".into(), a.log_scaling.clone()),
        ("decoders".into(), s.decoders.clone()),
    ];
    for (name, (m, v)) in ADAM.iter().zip(&s.adam) {
        tensors.push((format!("adam.{name}.m"), m.clone()));
        tensors.push((format!("adam.{name}.v"), v.clone()));
    }
    for (i, st) in s.stats.iter().enumerate() {
        tensors.push((format!("stats.{i}"), st.clone()));
    }
    let bytes: Vec<(String, Vec<u8>, usize)> = tensors
        .into_iter()
        .map(|(n, v)| {
            let len = v.len();
            (n, bytemuck::cast_slice(&v).to_vec(), len)
        })
        .collect();
    let mut views = Vec::new();
    for (n, b, len) in &bytes {
        let tv = TensorView::new(Dtype::F32, vec![*len], b)
            .map_err(|e| Error::invalid(format!("checkpoint tensor {n}: {e}")))?;
        views.push((n.clone(), tv));
    }
    let meta: HashMap<String, String> = [
        (
            "crc32",
            tensors_crc(bytes.iter().map(|(n, b, _)| (n.as_str(), &b[..]))).to_string(),
        ),
        ("step", s.step.to_string()),
        ("voxel", s.voxel.to_string()),
        ("extent", s.extent.to_string()),
        ("k", a.k.to_string()),
        ("feat_dim", a.feat_dim.to_string()),
        ("seg_dim", a.seg_dim.to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let out = safetensors::serialize(views, Some(meta))
        .map_err(|e| Error::invalid(format!("checkpoint: {e}")))?;
    crate::error::write_atomic(path, &out)
}

/// CRC-32 of the tensors (name and bytes) in name order, stored as metadata `crc32`:
/// safetensors has no checksum, and a flipped bit in a checkpoint would otherwise train
/// or render on silently (issue 11).
fn tensors_crc<'a>(tensors: impl Iterator<Item = (&'a str, &'a [u8])>) -> u32 {
    let mut t: Vec<(&str, &[u8])> = tensors.collect();
    t.sort_unstable_by_key(|(n, _)| *n);
    let mut h = crc32fast::Hasher::new();
    for (n, b) in t {
        h.update(n.as_bytes());
        h.update(&(b.len() as u64).to_le_bytes());
        h.update(b);
    }
    h.finalize()
}

/// Reads a checkpoint written by [`write`]; its `crc32` must match when present
/// (checkpoints written before it was added have none).
pub fn read(path: &Path) -> Result<TrainerState> {
    let bytes = crate::data::safe_io::read_capped(path, crate::data::safe_io::Cap::Bulk)?;
    let corrupt = |m: String| Error::format(path, format!("not a stage-1 checkpoint: {m}"));
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| corrupt(e.to_string()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| corrupt(e.to_string()))?;
    let md = meta
        .metadata()
        .clone()
        .ok_or_else(|| corrupt("no metadata".into()))?;
    if let Some(want) = md.get("crc32") {
        let names = st.names();
        let views: Vec<(&str, TensorView<'_>)> = names
            .iter()
            .map(|n| st.tensor(n).map(|t| (&**n, t)))
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| corrupt(e.to_string()))?;
        let got = tensors_crc(views.iter().map(|(n, t)| (*n, t.data())));
        if want.parse::<u32>().ok() != Some(got) {
            return Err(corrupt(format!(
                "CRC mismatch (metadata says {want}, tensors give {got}): the file is corrupt"
            )));
        }
    }
    let num = |k: &str| -> Result<f64> {
        md.get(k)
            .and_then(|v| v.parse::<f64>().ok())
            .filter(|v| v.is_finite())
            .ok_or_else(|| corrupt(format!("metadata {k} missing")))
    };
    let get = |n: &str| -> Result<Vec<f32>> {
        crate::model::safetensors_io::tensor_f32(&st, n, &[None], path).map(|(_, v)| v)
    };
    let (k, f, s) = (
        num("k")? as usize,
        num("feat_dim")? as usize,
        num("seg_dim")? as usize,
    );
    let anchors = Anchors {
        k,
        feat_dim: f,
        seg_dim: s,
        positions: get("positions")?,
        offsets: get("offsets")?,
        feats: get("feats")?,
        seg_feats: get("seg_feats")?,
        log_scaling: get("log_scaling")?,
    };
    let n = anchors.positions.len() / 3;
    if anchors.positions.len() != n * 3
        || anchors.offsets.len() != n * k * 3
        || anchors.feats.len() != n * f
        || anchors.seg_feats.len() != n * s
        || anchors.log_scaling.len() != n * 6
    {
        return Err(corrupt("anchor tensors disagree in size".into()));
    }
    let mut adam = Vec::new();
    for name in ADAM {
        adam.push((
            get(&format!("adam.{name}.m"))?,
            get(&format!("adam.{name}.v"))?,
        ));
    }
    Ok(TrainerState {
        anchors,
        decoders: get("decoders")?,
        adam,
        stats: [
            get("stats.0")?,
            get("stats.1")?,
            get("stats.2")?,
            get("stats.3")?,
        ],
        step: num("step")? as u32,
        voxel: num("voxel")? as f32,
        extent: num("extent")? as f32,
    })
}

/// A trainer continuing `state` (see [`Stage1Trainer::from_state`]).
pub fn restore(
    ctx: Context,
    cfg: &Stage1Config,
    state: TrainerState,
    views: &[TrainView<'_>],
    seed: u64,
) -> Result<Stage1Trainer> {
    if state.anchors.k != cfg.k
        || state.anchors.feat_dim != cfg.feat_dim
        || state.anchors.seg_dim != cfg.seg_dim
    {
        return Err(Error::invalid(
            "checkpoint was trained with other anchor sizes than config.json",
        ));
    }
    Stage1Trainer::from_state(ctx, cfg, state, views, seed)
}
