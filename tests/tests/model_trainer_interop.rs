//! The stage-2 trainer's safetensors export → `model import` → gala-infer agrees with the
//! trainer's own forward pass (an independent implementation of DESIGN §1, in f64).

use gala_formats::{Model, Precision};
use gala_infer::{Features, Head, Mode, Outputs, Simd};
use gala_train::model::{safetensors_io, ModelSpec};
use gala_train::rng::Rng;
use gala_train::train::head::{head_forward, HeadLayout};
use gala_train::train::stage2::head_to_safetensors;
use std::path::Path;

#[test]
fn trainer_export_imports_and_evaluates_identically() {
    let (d, n_c) = (16, 8);
    let layout = HeadLayout::new(d, n_c, &[16, 32, 24]).unwrap();
    let params = layout.init(3);
    let st = head_to_safetensors(&layout, &params).unwrap();
    let head = safetensors_io::import(&st, Path::new("trainer.safetensors")).unwrap();
    assert_eq!((head.d_ins, head.n_codes, head.d_lang), (16, 8, 24));
    let spec = ModelSpec {
        head,
        negatives: None,
        vocab: None,
        scene: String::new(),
        source: String::new(),
    };
    let bytes = spec.encode(Precision::F32).unwrap();
    let m = Model::decode(&bytes).unwrap();
    let sizes = Head::sizes(&m);
    let (mut ws, mut sc) = (vec![0.0; sizes.workspace], vec![0.0; sizes.scratch]);
    let h = Head::new(&m, &mut ws, &mut sc, Simd::detect()).unwrap();
    let n = 50;
    let mut r = Rng::new(1);
    let feats: Vec<f32> = (0..n * d).map(|_| r.normal()).collect();
    let mut lang = vec![0.0; n * 24];
    let mut probs = vec![0.0; n * n_c];
    let out = Outputs {
        lang: Some(&mut lang),
        probs: Some(&mut probs),
        codes: None,
    };
    h.eval(Mode::Exact, Features::F32(&feats), &mut sc, out)
        .unwrap();
    let p64: Vec<f64> = params.iter().map(|&v| v as f64).collect();
    let mut worst = 0f64;
    for i in 0..n {
        let m64: Vec<f64> = feats[i * d..][..d].iter().map(|&v| v as f64).collect();
        let (l, p) = head_forward(&layout, &p64, &m64);
        for (a, b) in l.iter().zip(&lang[i * 24..][..24]) {
            worst = worst.max((a - *b as f64).abs());
        }
        for (a, b) in p.iter().zip(&probs[i * n_c..][..n_c]) {
            worst = worst.max((a - *b as f64).abs());
        }
    }
    // f32 evaluation against the trainer's f64 forward.
    assert!(worst < 1e-5, "{worst}");
}
