//! gala-infer (both kernel sets) against the plain-Rust reference of gala-train on the
//! default head, and the relevancy formula against its literal LERF form.

use gala_formats::{Model, Precision};
use gala_infer::{f16, Features, Head, Mode, Outputs, Simd};
use gala_train::model::reference::Reference;
use gala_train::model::synthetic::{
    clustered_features, random_head, random_vectors, DEFAULT_WIDTHS,
};
use gala_train::model::ModelSpec;

#[test]
fn head_matches_reference_on_default_dims() {
    let head = random_head(21, 16, 64, &DEFAULT_WIDTHS);
    let spec = ModelSpec {
        head,
        negatives: None,
        vocab: None,
        scene: String::new(),
        source: String::new(),
    };
    let n = 333; // not a multiple of the block
    let feats = clustered_features(4, &spec.head, n, 0.3);
    let map: Vec<f16> = feats.iter().map(|&v| f16::from_f32(v)).collect();
    let rounded: Vec<f32> = map.iter().map(|v| v.to_f32()).collect();
    let bytes = spec.encode(Precision::F32).unwrap();
    let m = Model::decode(&bytes).unwrap();
    let mut reference = Reference::new(&spec.head);
    let sizes = Head::sizes(&m);
    for simd in [Simd::portable(), Simd::detect()] {
        let (mut ws, mut sc) = (vec![0.0; sizes.workspace], vec![0.0; sizes.scratch]);
        let head = Head::new(&m, &mut ws, &mut sc, simd).unwrap();
        let mut lang = vec![0.0; n * 512];
        let mut probs = vec![0.0; n * 64];
        let mut codes = vec![0u16; n];
        let out = Outputs {
            lang: Some(&mut lang),
            probs: Some(&mut probs),
            codes: Some(&mut codes),
        };
        head.eval(Mode::Exact, Features::F16(&map), &mut sc, out)
            .unwrap();
        let (mut rl, mut rp) = (vec![0.0; 512], vec![0.0; 64]);
        let mut worst = (0f32, 0f32);
        for i in 0..n {
            let code = reference.eval(&rounded[i * 16..][..16], &mut rl, &mut rp);
            assert_eq!(codes[i] as usize, code, "{} item {i}", simd.name());
            for (a, b) in rl.iter().zip(&lang[i * 512..][..512]) {
                worst.0 = worst.0.max((a - b).abs());
            }
            for (a, b) in rp.iter().zip(&probs[i * 64..][..64]) {
                worst.1 = worst.1.max((a - b).abs());
            }
        }
        // f32 summation order differs (blocked vs sequential): 1e-5 absolute on unit
        // vectors with 512 components (~0.04 each), 1e-6 on probabilities.
        assert!(
            worst.0 < 1e-5 && worst.1 < 1e-6,
            "{}: {worst:?}",
            simd.name()
        );
        for k in 0..64 {
            for (a, b) in head.code_lang(k).iter().zip(reference.code_lang(k)) {
                assert!((a - b).abs() < 1e-5);
            }
        }
    }
}

#[test]
fn relevancy_is_lerf_min_over_negatives() {
    let v = random_vectors(3, &["l", "t", "object", "things", "stuff", "texture"], 32);
    let row = |i: usize| &v.vectors[i * 32..][..32];
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let (l, t) = (row(0), row(1));
    let negs = &v.vectors[2 * 32..];
    let literal = (2..6)
        .map(|j| {
            let p = (10.0 * dot(l, t) as f64).exp();
            p / (p + (10.0 * dot(l, row(j)) as f64).exp())
        })
        .fold(f64::INFINITY, f64::min);
    let r = gala_infer::relevancy(l, t, negs).unwrap() as f64;
    assert!((r - literal).abs() < 1e-6, "{r} vs {literal}");
    assert!(gala_infer::relevancy(l, &t[..31], negs).is_err());
    assert!(gala_infer::relevancy(l, t, &[]).is_err());
}
