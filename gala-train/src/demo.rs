//! `gala-train demo`: the GALA pipeline end to end on a synthetic scene, in minutes on a CPU.
//!
//! 1. `synth` writes a room with ground truth in the formats of real data.
//! 2. Gaussians are initialised from the scene's SfM points (as 3DGS does). Their geometry
//!    and colours stay at this initialisation: stage 1's photometric training and anchor
//!    growing are not built yet.
//! 3. Instance field: each Gaussian's 16-d feature is trained with GALA's SAM-mask contrast
//!    loss (`train::instance`) through the Vulkan rasterizer's forward and backward passes on
//!    detached geometry — from the flawed, view-inconsistent SAM-like masks only, never from
//!    ground-truth instances.
//! 4. Stage 2 fits the attention head on the rendered instance maps against the LangSplat
//!    level-3 CLIP targets (`train::stage2`).
//! 5. The head is exported to `.gala` (f32 and int8), queried on held-out labelled views
//!    through `gala-infer`, and scored with the LERF-OVS 2D protocol.
//!
//! Labelled views are held out of both training stages.

use crate::data::embeddings::Embeddings;
use crate::data::langsplat::{read_features, GALA_LEVEL};
use crate::data::npy::{write_npy, NpyArray, NpyData};
use crate::error::write_atomic;
use crate::eval::lerf_ovs::{self, Metrics, Relevancy};
use crate::fit::{fit_run, FitConfig};
use crate::gpu::Context;
use crate::model::eval::{evaluate, EvalOptions};
use crate::model::ModelSpec;
use crate::raster::pipeline::{encode_png, GpuRasterizer};
use crate::raster::points::read_colmap_points;
use crate::synth::{self, rng::Rng, SynthConfig};
use crate::train::stage1::config::{LearningRates, Stage1Config};
use crate::train::stage2::{
    code_table, head_to_safetensors, train_stage2, Stage2Config, Stage2View,
};
use crate::{Camera, Error, Gaussians, Result};
use gala_formats::Precision;
use gala_infer::{f16, Mode, Simd};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

/// Instance feature width (DESIGN §1: d_ins = 16).
pub const D_INS: usize = 16;

/// Options of the demo.
#[derive(Clone, Debug)]
pub struct DemoOptions {
    /// Output directory (scene, renders, model, metrics).
    pub out: PathBuf,
    /// Scene and training seed.
    pub seed: u64,
    /// Stage-1 steps (Scaffold-GS + instance field, one view each).
    pub stage1_steps: u32,
    /// Pixels sampled per instance step (GALA: 8192).
    pub instance_pixels: u32,
    /// Learning rate of the segmentation features and the instance decoder. GALA's 5e-5 /
    /// 5e-4 are for 30k steps; the demo runs a few hundred, and Adam moves a parameter by
    /// about its learning rate per step, so it uses a larger one.
    pub instance_lr: f32,
    /// Stage-2 steps.
    pub stage2_steps: u32,
    /// Stage-2 pixels per step.
    pub stage2_batch: u32,
    /// Stage-2 learning rate (the paper's 1e-3 is for 15k steps; the demo runs hundreds).
    pub stage2_lr: f32,
    /// SfM points sampled per synthetic view (density of the initialisation).
    pub points_per_view: u32,
    /// Fail when the Vulkan validation layer (enabled on `ctx`) reported anything.
    pub validate: bool,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            out: PathBuf::from("demo-out"),
            seed: 0,
            stage1_steps: 800,
            instance_lr: 5e-3,
            instance_pixels: 8192,
            stage2_steps: 300,
            stage2_batch: 1024,
            stage2_lr: 5e-3,
            points_per_view: 150,
            validate: false,
        }
    }
}

/// What the demo measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DemoReport {
    /// Vulkan device used.
    pub device: String,
    /// Number of Gaussians.
    pub gaussians: usize,
    /// Training / held-out views.
    pub views: (usize, usize),
    /// Instance loss, mean of the first and last 10% of steps.
    pub instance_loss: (f32, f32),
    /// Stage 1's held-out PSNR (dB) on the labelled views.
    pub stage1_psnr: f64,
    /// Stage 1's instance field on the labelled views: mean cosine within / across
    /// ground-truth instances.
    pub instance_cos: Option<(f64, f64)>,
    /// Stage-2 loss, mean of the first and last 10% of steps.
    pub stage2_loss: (f64, f64),
    /// LERF-OVS 2D on the held-out labelled views, f32 model.
    pub miou: f64,
    /// Localisation accuracy, f32 model.
    pub macc: f64,
    /// The same with the int8 model.
    pub miou_int8: f64,
    /// Localisation accuracy, int8 model.
    pub macc_int8: f64,
    /// LERF-OVS 2D in codebook mode (`l = code_lang[argmax P]`, no MLP per pixel).
    pub miou_codebook: f64,
    /// Localisation accuracy in codebook mode.
    pub macc_codebook: f64,
    /// Fraction of held-out pixels whose best-scoring query (among the frame's labelled
    /// categories) is the same in codebook and exact mode.
    pub codebook_agreement: f64,
    /// LERF-OVS 3D (per-Gaussian relevancy → kNN smoothing → selection → render) mIoU on
    /// the held-out labelled views, f32 model.
    pub miou_3d: f64,
    /// LERF-OVS 3D Acc@0.25.
    pub acc25_3d: f64,
    /// Codes that win the attention on at least one training pixel.
    pub codes_used: usize,
    /// File sizes of the f32 and int8 models, bytes.
    pub model_bytes: (usize, usize),
    /// Wall-clock seconds of: synth, instance field, stage 2, export + query + eval.
    pub seconds: [f64; 4],
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{prefix:>12} [{bar:30}] {pos}/{len} {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// First and last 10% means of a loss curve.
fn ends(v: &[f64]) -> (f64, f64) {
    let k = (v.len() / 10).max(1).min(v.len());
    (mean(&v[..k]), mean(&v[v.len() - k..]))
}

/// A view with its masks, offset into the shared CLIP table.
struct View {
    cam: Camera,
    mask_ids: Vec<i32>,
    labelled: bool,
}

/// Runs the demo on the Vulkan device of `ctx`; returns what it measured (also written to
/// `out/report.json`).
pub fn run_demo(opts: &DemoOptions, ctx: Context) -> Result<DemoReport> {
    let out = &opts.out;
    let mut clock = std::time::Instant::now();
    let mut seconds = [0f64; 4];
    let mut lap = |i: usize| {
        seconds[i] = clock.elapsed().as_secs_f64();
        clock = std::time::Instant::now();
    };
    let scene_dir = out.join("scene");
    let cfg = SynthConfig {
        seed: opts.seed,
        points_per_view: opts.points_per_view,
        ..Default::default()
    };
    let summary = synth::generate(&cfg, &scene_dir, true)?;
    eprintln!(
        "scene: {} views, {} objects, {} SfM points",
        summary.views, summary.objects, summary.points
    );

    let pts = read_colmap_points(&scene_dir)?;
    let embeddings = Embeddings::load(scene_dir.join("embeddings.json"))?;
    let labels = crate::data::lerf::read_label_dir(scene_dir.join("label"))?;
    let (views, table) = load_views(&scene_dir, &pts.cameras, &labels)?;
    let d_lang = embeddings.dim;
    let train: Vec<&View> = views.iter().filter(|v| !v.labelled).collect();
    let held: Vec<&View> = views.iter().filter(|v| v.labelled).collect();
    if train.is_empty() || held.is_empty() {
        return Err(Error::invalid(
            "demo: the scene needs both training and labelled views",
        ));
    }

    lap(0);
    // Stage 1 (Scaffold-GS + instance field) with the labelled views held out.
    let run = out.join("run");
    if run.join("config.json").is_file() {
        // The demo's own intermediate run from an earlier demo in this folder.
        std::fs::remove_dir_all(&run).map_err(|e| Error::io(&run, e))?;
    }
    let holdout = out.join("holdout.txt");
    let names: Vec<&str> = held.iter().map(|v| v.cam.name.as_str()).collect();
    write_atomic(&holdout, names.join("\n").as_bytes())?;
    let fit_cfg = FitConfig {
        scene: scene_dir.clone(),
        out: run.clone(),
        holdout_every: None,
        holdout: Some(holdout),
        images_scale: 1,
        background: [0.0; 3],
        seed: opts.seed,
        stage1: Stage1Config {
            iterations: opts.stage1_steps,
            instance_pixels: opts.instance_pixels,
            lr: LearningRates {
                seg: opts.instance_lr,
                mlp_ins: opts.instance_lr,
                ..Default::default()
            },
            eval_every: (opts.stage1_steps / 4).max(1),
            checkpoint_every: 0,
            ..Default::default()
        },
    };
    let mut obs = DemoObserver {
        bar: bar(opts.stage1_steps as u64, "stage 1"),
        instance: Vec::new(),
    };
    let (fit_metrics, trainer) = fit_run(&fit_cfg, false, ctx, &mut obs)?;
    obs.bar.finish();
    let inst_losses = obs.instance;
    let g = crate::data::ply::read_ply(run.join("point_cloud.ply"))?;
    if g.feature_dim as usize != D_INS {
        return Err(Error::invalid(
            "demo: the baked run has no instance features",
        ));
    }
    let mut gpu = GpuRasterizer::new(trainer.into_context());
    let device = gpu.ctx().info().name.clone();
    eprintln!(
        "vulkan device: {device}; stage 1: held-out PSNR {:.2} dB, {} baked Gaussians",
        fit_metrics.psnr,
        g.len()
    );
    let renders = out.join("renders");
    write_rgb_renders(&mut gpu, &g, &views, &renders)?;
    let instance_loss = ends(&inst_losses);
    lap(1);

    // Stage 2 on rendered instance maps.
    let scene = gpu.upload(&g)?;
    let mut s2views = Vec::new();
    for v in &train {
        let img = gpu.render(&scene, &v.cam, [0.0; 3])?;
        s2views.push(Stage2View {
            width: v.cam.width,
            height: v.cam.height,
            features: img.features,
            mask_ids: v.mask_ids.clone(),
        });
    }
    write_instance_pictures(&mut gpu, &scene, &views, &renders)?;
    let s2cfg = Stage2Config {
        steps: opts.stage2_steps,
        batch: opts.stage2_batch,
        lr: opts.stage2_lr,
        backend: crate::train::stage2::Stage2Backend::Cpu,
        ..Default::default()
    };
    let pb = bar(opts.stage2_steps as u64, "stage 2");
    let trained = train_stage2(&s2views, &table, d_lang, &s2cfg, opts.seed, |_, l| {
        pb.set_message(format!("loss {l:.4}"));
        pb.inc(1);
    })?;
    pb.finish();
    let stage2_loss = ends(&trained.losses);
    lap(2);

    // Export through the same import path users take (safetensors → .gala).
    let st = head_to_safetensors(&trained.layout, &trained.params)?;
    write_atomic(out.join("head.safetensors"), &st)?;
    let head = crate::model::safetensors_io::import(&st, &out.join("head.safetensors"))?;
    let mut spec = ModelSpec {
        head,
        negatives: embeddings.negative_vectors(),
        vocab: embeddings.vocabulary(),
        scene: format!("synth seed {}", opts.seed),
        source: "gala-train demo".into(),
    };
    // Codebook mode's per-code table, learned from the training views (see `code_table`).
    let (table, codes_used) = code_table(&spec, &s2views)?;
    spec.head.code_lang = Some(table);
    let f32_bytes = spec.encode(Precision::F32)?;
    let int8_bytes = spec.encode(Precision::I8)?;
    write_atomic(out.join("model.gala"), &f32_bytes)?;
    write_atomic(out.join("model-int8.gala"), &int8_bytes)?;

    // Query the held-out views and score them.
    let mut metrics = Vec::new();
    let mut all_maps = Vec::new();
    let runs = [
        ("f32", &f32_bytes, Mode::Exact),
        ("int8", &int8_bytes, Mode::Exact),
        ("codebook", &f32_bytes, Mode::Codebook),
    ];
    for (name, bytes, mode) in runs {
        let model = crate::model::decode(bytes, Path::new(name))?;
        let rel_dir = out.join(format!("relevancy-{name}"));
        let mut maps: Maps = Vec::new();
        for v in &held {
            let img = gpu.render(&scene, &v.cam, [0.0; 3])?;
            let map = NpyArray {
                shape: vec![v.cam.height as usize, v.cam.width as usize, D_INS],
                data: NpyData::F16(img.features.iter().map(|&x| f16::from_f32(x)).collect()),
            };
            let frame = labels
                .iter()
                .find(|(s, _)| *s == v.cam.name)
                .map(|(_, f)| f)
                .ok_or_else(|| Error::invalid("label frame lost"))?;
            for cat in frame.categories() {
                let text = embeddings.require(&cat)?;
                let eo = EvalOptions {
                    mode,
                    text: Some(text),
                    negatives: None,
                    simd: Simd::detect(),
                };
                let r = evaluate(&model, &map, Path::new(&v.cam.name), &eo)?;
                let rel = r.relevancy.ok_or_else(|| Error::invalid("no relevancy"))?;
                write_npy(
                    rel_dir.join(&v.cam.name).join(format!("{cat}.npy")),
                    &[v.cam.height as usize, v.cam.width as usize],
                    &rel,
                )?;
                maps.push((v.cam.name.clone(), cat, rel, v.cam.width, v.cam.height));
            }
        }
        let m: Metrics = lerf_ovs::evaluate(&labels, lerf_ovs::MASK_THRESH, |f, c| {
            maps.iter()
                .find(|(mf, mc, ..)| mf == f && mc == c)
                .map(|(_, _, r, w, h)| Relevancy {
                    w: *w as usize,
                    h: *h as usize,
                    levels: vec![r.clone()],
                })
                .ok_or_else(|| Error::invalid(format!("no relevancy for {f}/{c}")))
        })?;
        write_atomic(
            out.join(format!("metrics-{name}.json")),
            serde_json::to_string_pretty(&m)
                .map_err(|e| Error::invalid(e.to_string()))?
                .as_bytes(),
        )?;
        if name == "f32" {
            for (f, c, r, w, h) in maps.iter().take(6) {
                let png = encode_png(*w, *h, &heatmap(r))?;
                write_atomic(
                    renders.join(format!("{f}_{}.png", c.replace(' ', "_"))),
                    &png,
                )?;
            }
        }
        metrics.push(m);
        all_maps.push(maps);
    }
    let codebook_agreement = top_query_agreement(&all_maps[0], &all_maps[2]);
    let m3 = evaluate_3d(
        &mut gpu,
        &g,
        &f32_bytes,
        &embeddings,
        &pts.cameras,
        &labels,
        out,
    )?;
    lap(3);
    let report = DemoReport {
        device,
        gaussians: g.len(),
        views: (train.len(), held.len()),
        instance_loss: (instance_loss.0 as f32, instance_loss.1 as f32),
        stage1_psnr: fit_metrics.psnr,
        instance_cos: fit_metrics.instance_cos,
        stage2_loss,
        miou: metrics[0].miou,
        macc: metrics[0].macc,
        miou_int8: metrics[1].miou,
        macc_int8: metrics[1].macc,
        miou_codebook: metrics[2].miou,
        macc_codebook: metrics[2].macc,
        codebook_agreement,
        codes_used,
        miou_3d: m3.miou,
        acc25_3d: m3.acc_025,
        model_bytes: (f32_bytes.len(), int8_bytes.len()),
        seconds,
    };
    write_atomic(
        out.join("report.json"),
        serde_json::to_string_pretty(&report)
            .map_err(|e| Error::invalid(e.to_string()))?
            .as_bytes(),
    )?;
    if opts.validate {
        let msgs = gpu.ctx().take_validation_messages();
        if !msgs.is_empty() {
            return Err(Error::Gpu(format!(
                "{} Vulkan validation message(s), first: {}",
                msgs.len(),
                msgs[0]
            )));
        }
    }
    Ok(report)
}

/// 3D queries: the head on every Gaussian's own feature, scored with LERF-OVS 3D (the
/// selection rendered by the GPU rasterizer); writes the selection of the first labelled
/// category as a PLY (`renders/selection_<category>.ply`) that 3DGS viewers open.
fn evaluate_3d(
    gpu: &mut GpuRasterizer,
    g: &Gaussians,
    model_bytes: &[u8],
    embeddings: &Embeddings,
    cams: &[Camera],
    labels: &[(String, crate::data::lerf::LabelFrame)],
    out: &Path,
) -> Result<crate::eval::lerf_ovs_3d::Metrics3d> {
    use crate::eval::lerf_ovs_3d as l3;
    let model = crate::model::decode(model_bytes, Path::new("model.gala"))?;
    let feats = NpyArray {
        shape: vec![g.len(), D_INS],
        data: NpyData::F32(g.features.clone()),
    };
    let scores = |cat: &str| -> Result<Vec<f32>> {
        let eo = EvalOptions {
            mode: Mode::Exact,
            text: Some(embeddings.require(cat)?),
            negatives: None,
            simd: Simd::detect(),
        };
        evaluate(&model, &feats, Path::new("gaussians"), &eo)?
            .relevancy
            .ok_or_else(|| Error::invalid("no relevancy"))
    };
    let gpu = std::cell::RefCell::new(gpu);
    let render = |sub: &Gaussians, cam: &Camera| -> Result<Vec<f32>> {
        let mut gpu = gpu.borrow_mut();
        let scene = gpu.upload(sub)?;
        Ok(gpu.render(&scene, cam, [0.0; 3])?.alpha)
    };
    let m = l3::evaluate(g, cams, labels, scores, &render)?;
    write_atomic(
        out.join("metrics-3d.json"),
        serde_json::to_string_pretty(&m)
            .map_err(|e| Error::invalid(e.to_string()))?
            .as_bytes(),
    )?;
    // The flagship query when the scene has it, else the first labelled category.
    let cats: Vec<String> = labels.iter().flat_map(|(_, f)| f.categories()).collect();
    let cat = cats
        .iter()
        .find(|c| c.as_str() == "red apple")
        .or(cats.first());
    if let (Some(cat), Some((stem, _))) = (cat, labels.first()) {
        let r = scores(cat)?;
        let tree = crate::eval::knn::KdTree::new(&g.means);
        let keep = l3::select(&l3::knn_smooth(&tree, &g.means, &r, l3::K), l3::THRESH);
        let sel = l3::subset(g, &keep);
        let name = cat.replace(' ', "_");
        crate::data::ply::write_ply(
            out.join("renders").join(format!("selection_{name}.ply")),
            &sel,
        )?;
        if let Some(cam) = cams.iter().find(|c| &c.name == stem) {
            if !sel.is_empty() {
                let mut gpu = gpu.borrow_mut();
                let scene = gpu.upload(&sel)?;
                let img = gpu.render(&scene, cam, [1.0; 3])?;
                let png = encode_png(cam.width, cam.height, &img.color)?;
                write_atomic(
                    out.join("renders")
                        .join(format!("{stem}_selection_{name}.png")),
                    &png,
                )?;
            }
        }
    }
    Ok(m)
}

/// Relevancy maps of one evaluation run: (frame, category, `[H·W]` map, width, height).
type Maps = Vec<(String, String, Vec<f32>, u32, u32)>;

/// Per pixel, the category with the highest relevancy among a frame's queries; the
/// fraction of pixels where runs `a` and `b` pick the same one.
fn top_query_agreement(a: &Maps, b: &Maps) -> f64 {
    fn top(m: &Maps) -> std::collections::BTreeMap<&str, (Vec<f32>, Vec<usize>)> {
        let mut best: std::collections::BTreeMap<&str, (Vec<f32>, Vec<usize>)> = Default::default();
        for (k, (f, _, r, ..)) in m.iter().enumerate() {
            let e = best
                .entry(f.as_str())
                .or_insert_with(|| (vec![f32::NEG_INFINITY; r.len()], vec![0; r.len()]));
            for (i, &v) in r.iter().enumerate() {
                if v > e.0[i] {
                    e.0[i] = v;
                    e.1[i] = k;
                }
            }
        }
        best
    }
    let (ta, tb) = (top(a), top(b));
    let (mut same, mut total) = (0usize, 0usize);
    for (f, (_, ia)) in &ta {
        if let Some((_, ib)) = tb.get(f) {
            for (x, y) in ia.iter().zip(ib) {
                // Both runs list the same (frame, category) pairs in the same order.
                same += (a[*x].1 == b[*y].1) as usize;
                total += 1;
            }
        }
    }
    same as f64 / total.max(1) as f64
}

/// Loads every view's level-3 masks; mask ids are offset into one shared CLIP table.
fn load_views(
    scene: &Path,
    cams: &[Camera],
    labels: &[(String, crate::data::lerf::LabelFrame)],
) -> Result<(Vec<View>, Vec<f32>)> {
    let dir = scene.join("language_features");
    let mut views = Vec::new();
    let mut table = Vec::new();
    let mut rows = 0i32;
    for cam in cams {
        let lf = read_features(&dir, &cam.name)?;
        if (lf.width, lf.height) != (cam.width as usize, cam.height as usize) {
            return Err(Error::invalid(format!(
                "{}: language features are {}x{}, camera {}x{}",
                cam.name, lf.width, lf.height, cam.width, cam.height
            )));
        }
        let mask_ids = lf
            .level(GALA_LEVEL)
            .iter()
            .map(|&i| if i >= 0 { i + rows } else { -1 })
            .collect();
        rows += lf.rows() as i32;
        table.extend_from_slice(&lf.features);
        views.push(View {
            cam: cam.clone(),
            mask_ids,
            labelled: labels.iter().any(|(s, _)| *s == cam.name),
        });
    }
    Ok((views, table))
}

/// Collects stage 1's instance losses and draws its bar.
struct DemoObserver {
    bar: ProgressBar,
    instance: Vec<f64>,
}

impl crate::fit::Observer for DemoObserver {
    fn step(&mut self, r: &crate::train::stage1::trainer::StepReport, _total: u32) {
        self.instance.push(r.instance as f64);
        self.bar
            .set_message(format!("L1 {:.4} ins {:.1}", r.l1, r.instance));
        self.bar.inc(1);
    }
    fn note(&mut self, line: &str) {
        if !line.contains("+0 anchors") {
            self.bar.suspend(|| eprintln!("{line}"));
        }
    }
}

/// Colour renders of the baked stage-1 Gaussians for every sixth view (`<view>_rgb.png`).
fn write_rgb_renders(
    gpu: &mut GpuRasterizer,
    g: &Gaussians,
    views: &[View],
    dir: &Path,
) -> Result<()> {
    let scene = gpu.upload(g)?;
    for v in views.iter().step_by(6) {
        let img = gpu.render(&scene, &v.cam, [0.0; 3])?;
        write_atomic(
            dir.join(format!("{}_rgb.png", v.cam.name)),
            &encode_png(v.cam.width, v.cam.height, &img.color)?,
        )?;
    }
    Ok(())
}

/// Instance maps as pictures: features projected on three fixed directions.
fn write_instance_pictures(
    gpu: &mut GpuRasterizer,
    scene: &crate::raster::pipeline::GpuScene,
    views: &[View],
    dir: &Path,
) -> Result<()> {
    let mut rng = Rng::new(42);
    let proj: Vec<f32> = (0..3 * D_INS).map(|_| rng.normal()).collect();
    let proj = &proj;
    for v in views.iter().step_by(6) {
        let img = gpu.render(scene, &v.cam, [0.0; 3])?;
        let rgb: Vec<f32> = img
            .features
            .chunks(D_INS)
            .flat_map(|f| {
                let n = f.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
                (0..3).map(move |c| {
                    0.5 + 0.35
                        * (0..D_INS)
                            .map(|i| f[i] / n * proj[c * D_INS + i])
                            .sum::<f32>()
                })
            })
            .collect();
        write_atomic(
            dir.join(format!("{}_instance.png", v.cam.name)),
            &encode_png(v.cam.width, v.cam.height, &rgb)?,
        )?;
    }
    Ok(())
}

/// Relevancy in [0, 1] (min–max) as a blue→red ramp.
fn heatmap(r: &[f32]) -> Vec<f32> {
    let (lo, hi) = r
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
    let span = (hi - lo).max(1e-6);
    r.iter()
        .flat_map(|&x| {
            let t = (x - lo) / span;
            [t, 1.0 - (2.0 * t - 1.0).abs(), 1.0 - t]
        })
        .collect()
}
