//! The CLI on bad input (one `error:` line, exit code 2) and `images_N` scaling.

use std::path::PathBuf;
use std::process::Command;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gala-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(args: &[&str]) -> (i32, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_gala-train"))
        .args(args)
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn bad_inputs_are_one_line_errors() {
    let d = tmp("bad");
    std::fs::create_dir_all(d.join("sparse/0")).unwrap();
    std::fs::write(d.join("sparse/0/cameras.bin"), [7u8; 13]).unwrap();
    std::fs::write(d.join("sparse/0/images.bin"), [0u8; 8]).unwrap();
    let s = d.to_str().unwrap();
    for args in [
        vec!["scene", "info", "--scene", s],
        vec!["scene", "info", "--scene", "/nonexistent/x"],
        vec!["synth", "--out", s, "--width", "4"],
        vec![
            "eval",
            "lerf-ovs",
            "--relevancy",
            s,
            "--labels",
            s,
            "--out",
            "/tmp/x.json",
        ],
        vec![
            "eval",
            "scannet",
            "--gaussians",
            s,
            "--scores",
            s,
            "--gt",
            s,
            "--classes",
            "7",
            "--out",
            "/tmp/x.json",
        ],
    ] {
        let (code, _, err) = run(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(
            err.starts_with("error: ") && err.trim_end().lines().count() == 1,
            "{args:?}: {err}"
        );
    }
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn synth_then_scene_info_json_and_images_scale() {
    let d = tmp("ok");
    let s = d.to_str().unwrap();
    let (code, out, err) = run(&[
        "synth", "--out", s, "--width", "40", "--height", "30", "--views", "4",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("4 views"), "{out}");
    let (code, out, _) = run(&["scene", "info", "--scene", s, "--json"]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).expect("stdout is exactly JSON");
    assert_eq!(v["images"].as_array().unwrap().len(), 4);
    assert_eq!(v["cameras"][0]["width"], 40);

    // images_2: half-size copies (20×15); cameras follow the files' sizes.
    for i in 1..=4 {
        let img = gala_train::data::images::read_image(d.join(format!("images/frame_{i:05}.png")))
            .unwrap();
        let mut half = Vec::new();
        for y in 0..15 {
            for x in 0..20 {
                for c in 0..3 {
                    half.push((img.rgb[((2 * y) * 40 + 2 * x) * 3 + c] * 255.0).round() as u8);
                }
            }
        }
        let png = gala_train::data::images::encode_png(20, 15, 3, &half).unwrap();
        std::fs::create_dir_all(d.join("images_2")).unwrap();
        std::fs::write(d.join(format!("images_2/frame_{i:05}.png")), png).unwrap();
    }
    let full = gala_train::data::scene::load_views(&d, 1, true).unwrap();
    let half = gala_train::data::scene::load_views(&d, 2, true).unwrap();
    assert_eq!((half[0].camera.width, half[0].camera.height), (20, 15));
    assert_eq!(half[0].camera.fx, full[0].camera.fx / 2.0);
    assert_eq!(half[0].camera.cy, full[0].camera.cy / 2.0);
    assert_eq!(
        half[0].camera.world_to_camera,
        full[0].camera.world_to_camera
    );
    assert!(half[0]
        .image
        .as_ref()
        .unwrap()
        .ends_with("images_2/frame_00001.png"));
    let _ = std::fs::remove_dir_all(d);
}
