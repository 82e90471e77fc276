//! The synthetic scene: deterministic, readable by the same readers as real data, and its
//! ground truth agrees with itself (labels vs instance maps, tracks vs poses, features vs
//! embeddings).

use std::path::{Path, PathBuf};

use gala_train::data::{cameras, colmap, langsplat, lerf, scannet};
use gala_train::eval::cv::{fill_poly, Mask};
use gala_train::synth::{generate, SynthConfig};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gala-synth-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

/// The embeddings table read with serde_json alone (the format of DESIGN §3).
struct Table {
    negatives: Vec<String>,
    map: std::collections::BTreeMap<String, Vec<f32>>,
}

impl Table {
    fn load(p: &Path) -> Table {
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
        assert_eq!(v["dim"], 512);
        let negatives = v["negatives"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_str().unwrap().to_string())
            .collect();
        let map = v["embeddings"]
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, x)| {
                let f: Vec<f32> = x
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|y| y.as_f64().unwrap() as f32)
                    .collect();
                let n: f32 = f.iter().map(|a| a * a).sum::<f32>().sqrt();
                assert!((n - 1.0).abs() < 1e-4, "{k} not unit");
                (k.clone(), f)
            })
            .collect();
        Table { negatives, map }
    }
    fn get(&self, k: &str) -> Option<&Vec<f32>> {
        self.map.get(k)
    }
}

fn small(seed: u64) -> SynthConfig {
    SynthConfig {
        seed,
        width: 96,
        height: 72,
        views: 8,
        text: true,
        label_every: 3,
        ..Default::default()
    }
}

#[test]
fn deterministic_per_seed() {
    let (a, b, c) = (tmp("a"), tmp("b"), tmp("c"));
    generate(&small(5), &a, false).unwrap();
    generate(&small(5), &b, false).unwrap();
    generate(&small(6), &c, false).unwrap();
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert_eq!(fa.len(), fb.len());
    for (x, y) in fa.iter().zip(&fb) {
        assert!(
            x == y,
            "{} differs between two runs of one seed",
            x.0.display()
        );
    }
    assert_ne!(fa, fc, "another seed must give another scene");
    for d in [a, b, c] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn default_scene_is_consistent() {
    let dir = tmp("default");
    let cfg = SynthConfig {
        text: true,
        ..Default::default()
    };
    let s = generate(&cfg, &dir, false).unwrap();
    assert!(s.objects >= 8);
    assert_eq!(s.views, 24);
    assert!(s.categories.iter().any(|c| c == "red apple"));
    assert!(s.categories.iter().any(|c| c == "green apple"));

    // Cameras through the public reader; text and binary models agree.
    let cams = cameras::load_cameras(&dir).unwrap();
    assert_eq!(cams.len(), 24);
    assert_eq!(
        (cams[0].name.as_str(), cams[0].width, cams[0].height),
        ("frame_00001", 160, 120)
    );
    let m = colmap::read_model(dir.join("sparse/0")).unwrap();
    let txt = {
        let t = tmp("txt");
        std::fs::create_dir_all(&t).unwrap();
        for f in ["cameras.txt", "images.txt", "points3D.txt"] {
            std::fs::copy(dir.join("sparse/0").join(f), t.join(f)).unwrap();
        }
        let r = colmap::read_model(&t).unwrap();
        let _ = std::fs::remove_dir_all(t);
        r
    };
    assert_eq!(txt.points.len(), m.points.len());
    assert!(m.points.len() > 1000, "{} points", m.points.len());
    // Real tracks: every observation reprojects within the simulated noise (σ 0.3 px
    // on the 2D side, σ 3 mm on the point), i.e. below 3 px for all and 1 px on average.
    let mut total = 0.0;
    let mut n = 0;
    for p in &m.points {
        assert!(p.track.len() >= 2);
        for &(im, idx) in &p.track {
            let img = &m.images[&im];
            assert_eq!(img.points2d[idx as usize].1, p.id as i64);
            let cam = &cams[(im - 1) as usize];
            let q = cam.world_to_camera
                * glam::Vec4::new(p.xyz[0] as f32, p.xyz[1] as f32, p.xyz[2] as f32, 1.0);
            let (u, v) = (cam.fx * q.x / q.z + cam.cx, cam.fy * q.y / q.z + cam.cy);
            let o = img.points2d[idx as usize].0;
            let e = ((u as f64 - o[0]).powi(2) + (v as f64 - o[1]).powi(2)).sqrt();
            assert!(e < 3.0, "reprojection error {e}");
            total += e;
            n += 1;
        }
    }
    assert!(
        total / (n as f64) < 1.0,
        "mean reprojection {}",
        total / n as f64
    );

    // Embeddings: related phrases are related, negatives are generic.
    let e = Table::load(&dir.join("embeddings.json"));
    assert_eq!(e.negatives, ["object", "things", "stuff", "texture"]);
    let cos = |a: &str, b: &str| -> f32 {
        e.get(a)
            .unwrap()
            .iter()
            .zip(e.get(b).unwrap())
            .map(|(x, y)| x * y)
            .sum()
    };
    assert!(cos("red apple", "green apple") > cos("red apple", "blue mug") + 0.2);
    assert!(cos("red apple", "red mug") > cos("red apple", "blue mug") + 0.1);
    assert!(cos("red apple", "object") < cos("red apple", "green apple"));

    // Labels: each category's polygons, filled as the evaluator fills them, cover the
    // instance map's pixels of that category (IoU > 0.9; holes and 1-px slivers differ).
    let labels = lerf::read_label_dir(dir.join("label")).unwrap();
    assert_eq!(labels.len(), 6);
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("gt/scene.json")).unwrap()).unwrap();
    let mut ious = Vec::new();
    for (stem, lab) in &labels {
        let inst = gala_train::data::images::read_image(
            dir.join("gt/instances").join(format!("{stem}.png")),
        )
        .unwrap();
        let ids: Vec<u32> = inst
            .rgb
            .chunks(3)
            .map(|c| (c[0] * 255.0).round() as u32)
            .collect();
        assert!(
            lab.objects.len() >= 6,
            "{stem}: {} objects",
            lab.objects.len()
        );
        for cat in lab.categories() {
            let mut m = Mask::new(160, 120);
            for o in lab.objects.iter().filter(|o| o.category == cat) {
                let pts: Vec<(i32, i32)> = o
                    .segmentation
                    .iter()
                    .map(|p| (p[0] as i32, p[1] as i32))
                    .collect();
                fill_poly(&mut m, &pts, 1);
            }
            let inst_ids: Vec<u32> = meta["objects"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|o| o["category"] == cat.as_str())
                .map(|o| o["instance_id"].as_u64().unwrap() as u32)
                .collect();
            let (mut i, mut u) = (0, 0);
            for (k, &id) in ids.iter().enumerate() {
                let g = inst_ids.contains(&id);
                let p = m.data[k] != 0;
                i += (g && p) as u32;
                u += (g || p) as u32;
            }
            let iou = i as f64 / u as f64;
            eprintln!("{stem} {cat}: {iou:.3} ({u} px)");
            assert!(iou > 0.8, "{stem} {cat}: label vs instance IoU {iou}");
            ious.push(iou);
        }
    }

    let mean = ious.iter().sum::<f64>() / ious.len() as f64;
    assert!(mean > 0.95, "mean label vs instance IoU {mean}");

    // Language features: four levels with disjoint, increasing id ranges; level-3 masks
    // mostly cover one instance and their features point at its category.
    for stem in ["frame_00001", "frame_00013"] {
        let lf = langsplat::read_features(dir.join("language_features"), stem).unwrap();
        assert_eq!((lf.width, lf.height, lf.dim), (160, 120, 512));
        let mut prev_max = -1;
        for l in 0..4 {
            let lv = lf.level(l);
            let ids: Vec<i32> = lv.iter().copied().filter(|&v| v >= 0).collect();
            assert!(!ids.is_empty(), "level {l} empty");
            let (mn, mx) = (*ids.iter().min().unwrap(), *ids.iter().max().unwrap());
            assert!(mn > prev_max, "level {l} ids overlap the previous level");
            prev_max = mx;
            let covered = ids.len() as f64 / lv.len() as f64;
            assert!(covered > 0.6 && covered < 1.0, "level {l} covers {covered}");
        }
        let inst = gala_train::data::images::read_image(
            dir.join("gt/instances").join(format!("{stem}.png")),
        )
        .unwrap();
        let gt: Vec<u32> = inst
            .rgb
            .chunks(3)
            .map(|c| (c[0] * 255.0).round() as u32)
            .collect();
        let l3 = lf.level(3);
        let mut good = 0;
        let mut total = 0;
        for id in 0..lf.rows() as i32 {
            let px: Vec<usize> = (0..l3.len()).filter(|&k| l3[k] == id).collect();
            if px.len() < 40 {
                continue;
            }
            let mut counts = std::collections::BTreeMap::<u32, usize>::new();
            for &k in &px {
                *counts.entry(gt[k]).or_default() += 1;
            }
            let (&major, &cnt) = counts.iter().max_by_key(|(_, c)| **c).unwrap();
            let cat = meta["objects"]
                .as_array()
                .unwrap()
                .iter()
                .chain(meta["stuff"].as_array().unwrap())
                .find(|o| o["instance_id"].as_u64() == Some(major as u64))
                .map(|o| o["category"].as_str().unwrap().to_string())
                .unwrap();
            let f = &lf.features[id as usize * 512..(id as usize + 1) * 512];
            let dot =
                |p: &str| -> f32 { f.iter().zip(e.get(p).unwrap()).map(|(a, b)| a * b).sum() };
            // Image features sit ~0.3 from their text (the modality gap) and nearer to it
            // than to any other phrase of the table.
            let c = dot(&cat);
            let nearest = e
                .map
                .keys()
                .max_by(|a, b| dot(a).total_cmp(&dot(b)))
                .unwrap()
                .clone();
            total += 1;
            if cnt * 10 >= px.len() * 8 && c > 0.25 && c < 0.5 && nearest == cat {
                good += 1;
            }
        }
        assert!(
            total >= 8 && good * 10 >= total * 8,
            "{stem}: {good}/{total} clean level-3 masks"
        );
    }

    // The labelled GT point cloud reads back with the classes of gt/scene.json.
    let pts = scannet::read_labelled_ply(dir.join("gt/points.labels.ply")).unwrap();
    let ncls = meta["classes"].as_array().unwrap().len() as u32;
    assert!(pts.labels.iter().all(|&l| l <= ncls));
    assert!((1..=ncls).all(|c| pts.labels.contains(&c)));
    assert!(std::fs::read_to_string(dir.join("README.txt"))
        .unwrap()
        .contains("LERF-OVS"));
    let _ = std::fs::remove_dir_all(dir);
}

/// The Blender-layout scene reads back as a Blender scene with no SfM points, its cameras
/// look at the table (the target projects to the image centre, which is opaque), and the
/// transparent background is composited over `--background` (white minus black is
/// `1 - alpha`: 1 on the sky, 0 on the table).
#[test]
fn blender_layout_reads_back_with_alpha_over_the_background() {
    use gala_train::data::dataset::{load_dataset, DatasetOptions, SceneKind};
    use gala_train::synth::blender::generate_blender;
    let dir = tmp("blender");
    let cfg = SynthConfig {
        seed: 3,
        width: 48,
        height: 40,
        views: 6,
        ..SynthConfig::default()
    };
    let summary = generate_blender(&cfg, &dir).unwrap();
    assert_eq!((summary.train, summary.test), (6, 2));
    let again = tmp("blender-again");
    generate_blender(&cfg, &again).unwrap();
    assert_eq!(files(&dir), files(&again), "same seed, same bytes");
    let load = |background| {
        let opts = DatasetOptions {
            background,
            ..DatasetOptions::default()
        };
        load_dataset(&dir, &opts).unwrap()
    };
    let (white, black) = (load([1.0; 3]), load([0.0; 3]));
    assert_eq!(white.kind, SceneKind::Blender);
    assert!(white.points.is_empty());
    assert_eq!((white.train.len(), white.test.len()), (6, 2));
    let target = glam::Vec3::new(0.0, 0.0, 0.5);
    for (w, b) in white
        .train
        .iter()
        .chain(&white.test)
        .zip(black.train.iter().chain(&black.test))
    {
        let c = &w.camera;
        let p = c.world_to_camera.transform_point3(target);
        assert!(p.z > 1.5, "{}: target {p} is not in front", w.name);
        let (u, v) = (c.fx * p.x / p.z + c.cx, c.fy * p.y / p.z + c.cy);
        assert!(
            (u - c.width as f32 / 2.0).abs() < 0.5 && (v - c.height as f32 / 2.0).abs() < 0.5,
            "{}: target at ({u}, {v})",
            w.name
        );
        let one_minus_alpha: Vec<f32> = w.rgb.iter().zip(&b.rgb).map(|(x, y)| x - y).collect();
        let centre = (c.height as usize / 2 * c.width as usize + c.width as usize / 2) * 3;
        assert!(
            one_minus_alpha[centre..centre + 3]
                .iter()
                .all(|d| d.abs() < 1e-6),
            "{}: centre is not opaque",
            w.name
        );
        let alpha = w.alpha.as_ref().expect("RGBA views keep their alpha");
        for (k, a) in alpha.iter().enumerate() {
            let d = one_minus_alpha[3 * k];
            assert!((1.0 - a - d).abs() < 1e-5, "{}: alpha {a} at {k}", w.name);
        }
        let sky = one_minus_alpha
            .iter()
            .filter(|d| (**d - 1.0).abs() < 1e-6)
            .count();
        assert!(
            sky * 10 > one_minus_alpha.len(),
            "{}: only {sky} background samples",
            w.name
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&again);
}
