//! Quantized (f16, int8) model files against the f32 file, on features shaped like a
//! trained instance field's (tight clusters around the codes' instance centres plus
//! noise), for the default head 16→128→256→512 with 64 codes.
//!
//! Tolerances (the issue's, plus relevancy bounds set from the measured error with ~3×
//! margin): mean cos(lang_q, lang_f32) ≥ 0.9999 (f16) / ≥ 0.999 (int8); code agreement
//! ≥ 99.9% / ≥ 99%; relevancy |Δr| mean ≤ 5e-5 / 6e-4 and max ≤ 5e-4 / 8e-3 (measured:
//! f16 1.1e-5 / 1.3e-4, int8 1.9e-4 / 2.5e-3; mean cosines 0.999999+ and 0.99998).
//! Codes agree exactly by construction: the quantization policy keeps everything that
//! decides `argmax P` in f32.

use gala_formats::{Model, Precision};
use gala_infer::{f16, Features, Head, Mode, Outputs, Simd};
use gala_train::model::synthetic::{
    clustered_features, random_head, random_vectors, DEFAULT_WIDTHS,
};
use gala_train::model::ModelSpec;
use gala_train::rng::Rng;

struct Out {
    lang: Vec<f32>,
    codes: Vec<u16>,
    code_rel: Vec<Vec<f32>>,
    rel: Vec<Vec<f32>>,
}

fn evaluate(spec: &ModelSpec, p: Precision, map: &[f16], texts: &[Vec<f32>], mode: Mode) -> Out {
    let bytes = spec.encode(p).unwrap();
    let m = Model::decode(&bytes).unwrap();
    let sizes = Head::sizes(&m);
    let (mut ws, mut sc) = (vec![0.0; sizes.workspace], vec![0.0; sizes.scratch]);
    let head = Head::new(&m, &mut ws, &mut sc, Simd::detect()).unwrap();
    let n = map.len() / 16;
    let mut lang = vec![0.0; n * 512];
    let mut codes = vec![0u16; n];
    let out = Outputs {
        lang: Some(&mut lang),
        probs: None,
        codes: Some(&mut codes),
    };
    head.eval(mode, Features::F16(map), &mut sc, out).unwrap();
    let mut rel = Vec::new();
    let mut code_rel = Vec::new();
    for t in texts {
        let mut r = vec![0.0; n];
        head.relevancy_map(&lang, t, &mut r).unwrap();
        rel.push(r);
        let mut c = vec![0.0; 64];
        head.code_relevancy(t, &mut c).unwrap();
        code_rel.push(c);
    }
    Out {
        lang,
        codes,
        code_rel,
        rel,
    }
}

fn cosines(a: &[f32], b: &[f32]) -> (f64, f64) {
    let mut sum = 0.0;
    let mut min = f64::INFINITY;
    let n = a.len() / 512;
    for i in 0..n {
        let c: f64 = a[i * 512..][..512]
            .iter()
            .zip(&b[i * 512..][..512])
            .map(|(x, y)| (x * y) as f64)
            .sum();
        sum += c;
        min = min.min(c);
    }
    (sum / n as f64, min)
}

fn rel_err(a: &[Vec<f32>], b: &[Vec<f32>]) -> (f64, f64) {
    let (mut sum, mut max, mut n) = (0.0, 0.0f64, 0);
    for (x, y) in a.iter().zip(b) {
        for (p, q) in x.iter().zip(y) {
            let e = (p - q).abs() as f64;
            sum += e;
            max = max.max(e);
            n += 1;
        }
    }
    (sum / n as f64, max)
}

#[test]
fn quantized_heads_agree_with_f32() {
    let head = random_head(11, 16, 64, &DEFAULT_WIDTHS);
    let mut spec = ModelSpec {
        negatives: None,
        vocab: None,
        head,
        scene: "quantized".into(),
        source: "tests/quantized.rs".into(),
    };
    let n = 40 * 64;
    let feats = clustered_features(2, &spec.head, n, 0.25);
    let map: Vec<f16> = feats.iter().map(|&v| f16::from_f32(v)).collect();

    // Texts near what the scene's objects lift to (so relevancy spans its range), from
    // the f32 exact outputs of a few instances, plus noise.
    let base = evaluate(&spec, Precision::F32, &map, &[], Mode::Exact);
    let mut rng = Rng::new(9);
    let texts: Vec<Vec<f32>> = (0..6)
        .map(|k| {
            let mut t: Vec<f32> = base.lang[k * 97 * 512..][..512]
                .iter()
                .map(|v| v + 0.03 * rng.normal())
                .collect();
            let nrm = t.iter().map(|v| v * v).sum::<f32>().sqrt();
            t.iter_mut().for_each(|v| *v /= nrm);
            t
        })
        .collect();
    // Negatives like CLIP's "object", "stuff"…: close to everything in the scene (the
    // mean language direction) with a little spread.
    let mut mean = vec![0f32; 512];
    for l in base.lang.chunks_exact(512) {
        mean.iter_mut().zip(l).for_each(|(m, v)| *m += v);
    }
    let mut negs = random_vectors(5, &["object", "things", "stuff", "texture"], 512);
    for row in negs.vectors.chunks_exact_mut(512) {
        row.iter_mut()
            .zip(&mean)
            .for_each(|(v, m)| *v = m / n as f32 + 0.02 * *v);
        let nrm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        row.iter_mut().for_each(|v| *v /= nrm);
    }
    spec.negatives = Some(negs);
    let f32_exact = evaluate(&spec, Precision::F32, &map, &texts, Mode::Exact);
    let f32_code = evaluate(&spec, Precision::F32, &map, &texts, Mode::Codebook);
    let spread = f32_exact
        .rel
        .iter()
        .flatten()
        .fold((1f32, 0f32), |(lo, hi), &r| (lo.min(r), hi.max(r)));
    assert!(
        spread.0 < 0.3 && spread.1 > 0.7,
        "relevancy should span its range: {spread:?}"
    );

    for (p, min_cos, min_agree, mean_rel, max_rel) in [
        (Precision::F16, 0.9999, 0.999, 5e-5, 5e-4),
        (Precision::I8, 0.999, 0.99, 6e-4, 8e-3),
    ] {
        let q = evaluate(&spec, p, &map, &texts, Mode::Exact);
        let (mean_cos, worst_cos) = cosines(&q.lang, &f32_exact.lang);
        let agree = q
            .codes
            .iter()
            .zip(&f32_exact.codes)
            .filter(|(a, b)| a == b)
            .count() as f64
            / n as f64;
        let (r_mean, r_max) = rel_err(&q.rel, &f32_exact.rel);
        let qc = evaluate(&spec, p, &map, &texts, Mode::Codebook);
        let (cb_cos, _) = cosines(&qc.lang, &f32_code.lang);
        let (cr_mean, cr_max) = rel_err(&qc.code_rel, &f32_code.code_rel);
        println!(
            "{p:?}: exact mean cos {mean_cos:.6} (worst {worst_cos:.6}), codes agree {:.3}%, \
             relevancy |Δ| mean {r_mean:.2e} max {r_max:.2e}; codebook mean cos {cb_cos:.6}, \
             per-code relevancy |Δ| mean {cr_mean:.2e} max {cr_max:.2e}",
            agree * 100.0
        );
        assert!(mean_cos >= min_cos, "{p:?} mean cosine {mean_cos}");
        assert!(agree >= min_agree, "{p:?} code agreement {agree}");
        assert!(
            r_mean <= mean_rel && r_max <= max_rel,
            "{p:?} relevancy {r_mean} {r_max}"
        );
        assert!(cb_cos >= min_cos, "{p:?} codebook cosine {cb_cos}");
        assert!(
            cr_mean <= mean_rel && cr_max <= max_rel,
            "{p:?} code relevancy {cr_mean} {cr_max}"
        );
    }
}
