//! The LERF-OVS 2D building blocks against outputs of real OpenCV 4.7.0 (NumPy 1.26) and
//! 4.10.0 (NumPy 2.4) (`tests/fixtures/make_langsplat_cv.py`, following LangSplat's eval
//! code; OpenCV 4.8 changed fillPoly, so each version has its own fixture): 16 random
//! cases with self-intersecting polygons, vertices outside the image and negative
//! fractional coordinates. Masks, IoU counts and argmax pixels must match exactly; box
//! filter values to 2e-7 (OpenCV filters by DFT in float32, we sum exactly).

use gala_train::data::lerf::{LabelFrame, LabelInfo, LabelObject};
use gala_train::eval::cv::{box_filter, smooth_majority, FillRule};
use gala_train::eval::lerf_ovs::{ground_truth_with, thresholded_mask};
use gala_train::rng::mix;

fn rel_map(k: u64, w: usize, h: usize) -> Vec<f32> {
    let (cx, cy, rad) = (
        (k * 7) as i64 % w as i64,
        (k * 5) as i64 % h as i64,
        4 + k as i64 % 9,
    );
    let mut r = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut v = (mix((k << 40) ^ ((y as u64) << 20) ^ x as u64) % 1000) as f32 / 1000.0;
            if (x as i64 - cx).pow(2) + (y as i64 - cy).pow(2) <= rad * rad {
                v += 0.5;
            }
            r[y * w + x] = v;
        }
    }
    r
}

fn unpack(hex: &str, n: usize) -> Vec<u8> {
    let bytes: Vec<u8> = (0..hex.len() / 2)
        .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).unwrap())
        .collect();
    (0..n).map(|i| (bytes[i / 8] >> (7 - i % 8)) & 1).collect()
}

#[test]
fn matches_opencv_4_7() {
    check("langsplat_cv_4.7.json", "4.7.0", FillRule::OpenCv47);
}

#[test]
fn matches_opencv_4_10() {
    check("langsplat_cv_4.10.json", "4.10.0", FillRule::OpenCv48);
}

fn check(file: &str, version: &str, rule: FillRule) {
    let p = format!("{}/tests/fixtures/{file}", env!("CARGO_MANIFEST_DIR"));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
    assert_eq!(v["opencv"], version);
    let cases = v["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 16);
    let mut max_dev = 0f32;
    for c in cases {
        let k = c["k"].as_u64().unwrap();
        let (w, h) = (
            c["w"].as_u64().unwrap() as usize,
            c["h"].as_u64().unwrap() as usize,
        );
        let poly: Vec<[f64; 2]> = c["poly"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()])
            .collect();
        let f = LabelFrame {
            info: LabelInfo {
                name: "f.jpg".into(),
                width: w as u32,
                height: h as u32,
            },
            objects: vec![LabelObject {
                category: "q".into(),
                segmentation: poly,
                bbox: [0.0; 4],
            }],
        };
        let gt = &ground_truth_with(&f, rule)[0].mask;
        assert_eq!(
            gt.data,
            unpack(c["gt"].as_str().unwrap(), w * h),
            "case {k}: fillPoly"
        );
        let raw = rel_map(k, w, h);
        let (pred, _) = thresholded_mask(&raw, w, h, 0.4);
        assert_eq!(
            pred.data,
            unpack(c["pred"].as_str().unwrap(), w * h),
            "case {k}: threshold"
        );
        let sm = smooth_majority(&pred);
        assert_eq!(
            sm.data,
            unpack(c["smooth"].as_str().unwrap(), w * h),
            "case {k}: smooth"
        );
        let inter = gt
            .data
            .iter()
            .zip(&sm.data)
            .filter(|(a, b)| **a != 0 && **b != 0)
            .count();
        let union = gt
            .data
            .iter()
            .zip(&sm.data)
            .filter(|(a, b)| **a != 0 || **b != 0)
            .count();
        assert_eq!(
            (inter as u64, union as u64),
            (c["inter"].as_u64().unwrap(), c["union"].as_u64().unwrap())
        );
        let b = box_filter(&raw, w, h, 30);
        let mx = b.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let arg: Vec<serde_json::Value> = (0..w * h)
            .filter(|&i| b[i] == mx)
            .map(|i| serde_json::json!([i % w, i / w]))
            .collect();
        assert_eq!(
            &serde_json::Value::from(arg),
            &c["argmax"],
            "case {k}: argmax"
        );
        if let Some(hex) = c["avg_f32_le"].as_str() {
            for (i, want) in (0..w * h).map(|i| {
                let s = &hex[8 * i..8 * i + 8];
                let b: Vec<u8> = (0..4)
                    .map(|j| u8::from_str_radix(&s[2 * j..2 * j + 2], 16).unwrap())
                    .collect();
                (i, f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            }) {
                max_dev = max_dev.max((b[i] - want).abs());
            }
        }
    }
    eprintln!("OpenCV {version}: box filter max |ours − OpenCV| = {max_dev:e}");
    assert!(max_dev <= 2e-7, "{max_dev}");
}
