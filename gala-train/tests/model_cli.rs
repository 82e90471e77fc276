//! `gala-train model …` end to end through the built binary: import → info → quantize →
//! eval → export-weights, and every kind of bad input ends with one stderr line, exit 2.

use gala_train::data::npy::{read_npy, write_npy, NpyData};
use gala_train::model::safetensors_io;
use gala_train::model::synthetic::{clustered_features, random_head, random_vectors};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gala-train"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gala-model-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().unwrap()
}

fn ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

/// Exit code 2 and exactly one line on stderr starting with "error: ".
fn fails(args: &[&str]) -> String {
    let o = run(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert_eq!(err.lines().count(), 1, "{args:?}: {err}");
    assert!(err.starts_with("error: "), "{args:?}: {err}");
    err
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn write_embeddings(path: &Path, dim: usize) {
    let names = ["object", "things", "stuff", "texture", "door", "chair"];
    let v = random_vectors(8, &names, dim);
    let mut map = serde_json::Map::new();
    for (i, n) in names.iter().enumerate() {
        map.insert(
            n.to_string(),
            serde_json::json!(v.vectors[i * dim..][..dim]),
        );
    }
    let json = serde_json::json!({"dim": dim, "negatives": ["object", "things", "stuff", "texture"], "embeddings": map});
    std::fs::write(path, serde_json::to_vec(&json).unwrap()).unwrap();
}

#[test]
fn import_info_quantize_eval_export() {
    let dir = tmp("flow");
    let head = random_head(5, 16, 64, &[128, 256, 512]);
    let weights = dir.join("w.safetensors");
    std::fs::write(&weights, safetensors_io::export(&head).unwrap()).unwrap();
    let emb = dir.join("e.json");
    write_embeddings(&emb, 512);
    let model = dir.join("m.gala");
    ok(&[
        "model",
        "import",
        "--weights",
        s(&weights),
        "--embeddings",
        s(&emb),
        "--out",
        s(&model),
        "--scene",
        "unit",
    ]);

    let info = ok(&["model", "info", s(&model)]);
    for want in [
        "d_ins 16",
        "N_c 64",
        "d_lang 512",
        "16→128→256→512",
        "CRC-32",
        "door",
        "object",
        "f32",
    ] {
        assert!(info.contains(want), "info lacks {want:?}:\n{info}");
    }

    let size = |p: &Path| std::fs::metadata(p).unwrap().len() as f64;
    for (p, max) in [("f16", 0.55), ("int8", 0.3)] {
        let q = dir.join(format!("m-{p}.gala"));
        ok(&[
            "model",
            "quantize",
            "--model",
            s(&model),
            "--precision",
            p,
            "--out",
            s(&q),
        ]);
        let ratio = size(&q) / size(&model);
        assert!(ratio <= max, "{p}: {ratio}");
        assert!(ok(&["model", "info", s(&q)]).contains(p));
    }
    // The head alone (no vocabulary): ≈ 0.6 MB in f32, ≤ 0.18 MB in int8.
    let bare = dir.join("bare.gala");
    ok(&[
        "model",
        "import",
        "--weights",
        s(&weights),
        "--out",
        s(&bare),
        "--precision",
        "int8",
    ]);
    assert!(size(&bare) <= 180_000.0, "{}", size(&bare));

    // Per-Gaussian f32 features and an f16 map.
    let n = 100;
    let feats = clustered_features(3, &head, n, 0.3);
    let f_n = dir.join("f.npy");
    write_npy(&f_n, &[n, 16], &feats).unwrap();
    let f_map = dir.join("map.npy");
    let map: Vec<half::f16> = feats.iter().map(|&v| half::f16::from_f32(v)).collect();
    write_npy(&f_map, &[10, 10, 16], &map).unwrap();
    let out = dir.join("out");
    ok(&[
        "model",
        "eval",
        "--model",
        s(&model),
        "--features",
        s(&f_n),
        "--embeddings",
        s(&emb),
        "--text",
        "door",
        "--out",
        s(&out),
    ]);
    let lang = read_npy(out.join("lang.npy")).unwrap();
    assert_eq!(lang.shape, vec![n, 512]);
    let probs = read_npy(out.join("probs.npy")).unwrap();
    assert_eq!(probs.shape, vec![n, 64]);
    let codes = read_npy(out.join("codes.npy")).unwrap();
    assert_eq!(codes.shape, vec![n]);
    let rel = read_npy(out.join("relevancy.npy")).unwrap();
    let (NpyData::F32(l), NpyData::F32(r)) = (&lang.data, &rel.data) else {
        panic!("dtypes")
    };
    let e = gala_train::data::embeddings::Embeddings::load(&emb).unwrap();
    let negs = e.negative_vectors().unwrap().vectors;
    for i in 0..n {
        let row = &l[i * 512..][..512];
        let norm: f32 = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5);
        let want = gala_infer::relevancy(row, e.get("door").unwrap(), &negs).unwrap();
        assert!((want - r[i]).abs() < 1e-6);
    }
    // Same phrase from the model's own vocabulary (f32 file): identical relevancy.
    let out2 = dir.join("out2");
    ok(&[
        "model",
        "eval",
        "--model",
        s(&model),
        "--features",
        s(&f_map),
        "--mode",
        "codebook",
        "--text",
        "door",
        "--out",
        s(&out2),
    ]);
    let rel2 = read_npy(out2.join("relevancy.npy")).unwrap();
    assert_eq!(rel2.shape, vec![10, 10]);
    assert_eq!(
        read_npy(out2.join("lang.npy")).unwrap().shape,
        vec![10, 10, 512]
    );
    assert_eq!(
        read_npy(out2.join("codes.npy")).unwrap().data,
        codes.data,
        "codes don't depend on the mode"
    );

    let back = dir.join("back.safetensors");
    ok(&[
        "model",
        "export-weights",
        "--model",
        s(&model),
        "--out",
        s(&back),
    ]);
    let again = safetensors_io::import(&std::fs::read(&back).unwrap(), &back).unwrap();
    assert_eq!(again, head, "f32 export is the exact inverse of import");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_inputs_end_with_one_line_and_exit_2() {
    let dir = tmp("bad");
    let head = random_head(6, 8, 4, &[16]);
    let weights = dir.join("w.safetensors");
    std::fs::write(&weights, safetensors_io::export(&head).unwrap()).unwrap();
    let model = dir.join("m.gala");
    ok(&[
        "model",
        "import",
        "--weights",
        s(&weights),
        "--out",
        s(&model),
    ]);
    let good = std::fs::read(&model).unwrap();
    let write = |name: &str, bytes: &[u8]| {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    };
    let mut magic = good.clone();
    magic[..4].copy_from_slice(b"GGUF");
    let mut major = good.clone();
    major[4] = 9;
    let mut huge = good.clone();
    huge[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
    let mut flipped = good.clone();
    let k = flipped.len() / 2;
    flipped[k] ^= 1;
    let cases = [
        write("truncated.gala", &good[..good.len() - 3]),
        write("header-only.gala", &good[..16]),
        write("tiny.gala", b"GAL"),
        write("empty.gala", b""),
        write("magic.gala", &magic),
        write("major.gala", &major),
        write("huge.gala", &huge),
        write("crc.gala", &flipped),
        dir.join("does-not-exist.gala"),
        dir.clone(),
    ];
    let feats = dir.join("f.npy");
    write_npy(&feats, &[3, 8], &[0.5f32; 24]).unwrap();
    let out = dir.join("out");
    for c in &cases {
        fails(&["model", "info", s(c)]);
        fails(&[
            "model",
            "eval",
            "--model",
            s(c),
            "--features",
            s(&feats),
            "--out",
            s(&out),
        ]);
        fails(&[
            "model",
            "quantize",
            "--model",
            s(c),
            "--precision",
            "int8",
            "--out",
            s(&dir.join("q.gala")),
        ]);
    }
    let e = fails(&["model", "info", s(&dir.join("major.gala"))]);
    assert!(e.contains("9.0") && e.contains("1.0"), "{e}");

    // Bad feature files.
    let mut npy_cases = vec![
        write("garbage.npy", b"\x93NUMPY\x01\x00garbage"),
        write("text.npy", b"hello"),
    ];
    let wrong_d = dir.join("wrong-d.npy");
    write_npy(&wrong_d, &[3, 7], &[0.5f32; 21]).unwrap();
    npy_cases.push(wrong_d);
    let ints = dir.join("ints.npy");
    write_npy(&ints, &[3, 8], &[1i32; 24]).unwrap();
    npy_cases.push(ints);
    let rank1 = dir.join("rank1.npy");
    write_npy(&rank1, &[8], &[1f32; 8]).unwrap();
    npy_cases.push(rank1);
    let mut cut = std::fs::read(&feats).unwrap();
    cut.truncate(cut.len() - 5);
    npy_cases.push(write("cut.npy", &cut));
    for c in &npy_cases {
        fails(&[
            "model",
            "eval",
            "--model",
            s(&model),
            "--features",
            s(c),
            "--out",
            s(&out),
        ]);
    }
    // Texts and embeddings.
    fails(&[
        "model",
        "eval",
        "--model",
        s(&model),
        "--features",
        s(&feats),
        "--text",
        "door",
        "--out",
        s(&out),
    ]);
    for (name, json) in [
        ("bad.json", &b"{not json"[..]),
        ("dim.json", br#"{"dim": 3, "embeddings": {"a": [1, 0]}}"#),
        (
            "neg.json",
            br#"{"dim": 16, "negatives": ["object"], "embeddings": {}}"#,
        ),
    ] {
        let p = write(name, json);
        fails(&[
            "model",
            "eval",
            "--model",
            s(&model),
            "--features",
            s(&feats),
            "--embeddings",
            s(&p),
            "--text",
            "a",
            "--out",
            s(&out),
        ]);
        fails(&[
            "model",
            "import",
            "--weights",
            s(&weights),
            "--embeddings",
            s(&p),
            "--out",
            s(&dir.join("x.gala")),
        ]);
    }
    let wrong_dim = write(
        "wrong-dim.json",
        br#"{"dim": 2, "negatives": ["object"], "embeddings": {"object": [1, 0], "a": [0, 1]}}"#,
    );
    fails(&[
        "model",
        "import",
        "--weights",
        s(&weights),
        "--embeddings",
        s(&wrong_dim),
        "--out",
        s(&dir.join("x.gala")),
    ]);
    fails(&[
        "model",
        "eval",
        "--model",
        s(&model),
        "--features",
        s(&feats),
        "--embeddings",
        s(&wrong_dim),
        "--text",
        "a",
        "--out",
        s(&out),
    ]);
    // Bad safetensors.
    let st = std::fs::read(&weights).unwrap();
    for (name, bytes) in [
        (
            "garbage.safetensors",
            b"\xff\xff\xff\xff\xff\xff\xff\x7fjunk".to_vec(),
        ),
        ("cut.safetensors", st[..st.len() / 2].to_vec()),
        ("empty.safetensors", Vec::new()),
    ] {
        let p = write(name, &bytes);
        fails(&[
            "model",
            "import",
            "--weights",
            s(&p),
            "--out",
            s(&dir.join("x.gala")),
        ]);
    }
    let mut partial = head.clone();
    partial.lift.clear();
    let p = write(
        "no-lift.safetensors",
        &safetensors_io::export(&partial).unwrap(),
    );
    assert!(fails(&[
        "model",
        "import",
        "--weights",
        s(&p),
        "--out",
        s(&dir.join("x.gala"))
    ])
    .contains("lift.0.weight"));
    fails(&[
        "model",
        "quantize",
        "--model",
        s(&model),
        "--precision",
        "int4",
        "--out",
        s(&dir.join("q.gala")),
    ]);
    assert!(
        !dir.join("x.gala").exists() && !dir.join("q.gala").exists(),
        "no output on failure"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
