//! transforms.json against COLMAP: the synthetic scene's cameras written as nerfstudio
//! camera-to-world OpenGL poses must load back as the same OpenCV world→camera cameras.

use gala_train::data::{cameras::load_cameras, scene};

#[test]
fn nerfstudio_json_matches_colmap_cameras() {
    let d = std::env::temp_dir().join(format!("gala-tf-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    gala_train::synth::generate(
        &gala_train::synth::SynthConfig {
            width: 48,
            height: 32,
            views: 5,
            points_per_view: 10,
            ..Default::default()
        },
        &d,
        false,
    )
    .unwrap();
    let cams = load_cameras(&d).unwrap();
    // c2w in OpenGL axes = inverse(w2c) · diag(1, −1, −1, 1).
    let flip = glam::Mat4::from_diagonal(glam::Vec4::new(1.0, -1.0, -1.0, 1.0));
    let frames: Vec<serde_json::Value> = cams
        .iter()
        .map(|c| {
            let m = c.world_to_camera.inverse() * flip;
            let rows: Vec<Vec<f32>> = (0..4).map(|r| (0..4).map(|k| m.col(k)[r]).collect()).collect();
            serde_json::json!({"file_path": format!("images/{}.png", c.name), "transform_matrix": rows})
        })
        .collect();
    let c0 = &cams[0];
    let j = serde_json::json!({"camera_model": "OPENCV", "fl_x": c0.fx, "fl_y": c0.fy, "cx": c0.cx,
        "cy": c0.cy, "w": c0.width, "h": c0.height, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "frames": frames});
    let tf = d.join("transforms.json");
    std::fs::write(&tf, j.to_string()).unwrap();
    let back = load_cameras(&tf).unwrap();
    assert_eq!(back.len(), cams.len());
    for (a, b) in cams.iter().zip(&back) {
        assert_eq!(
            (&a.name, a.width, a.height, a.fx, a.cy),
            (&b.name, b.width, b.height, b.fx, b.cy)
        );
        let e = (a.world_to_camera - b.world_to_camera)
            .to_cols_array()
            .iter()
            .fold(0f32, |m, v| m.max(v.abs()));
        assert!(e < 1e-5, "{}: pose differs by {e}", a.name);
    }
    // scene info on the JSON: per-frame PINHOLE cameras, names relative to the scene root.
    let info = scene::scene_info(&tf).unwrap();
    assert_eq!(info.images[0].name, "images/frame_00001.png");
    assert_eq!(info.cameras[0].model, "PINHOLE");
    assert_eq!(info.points, 0);
    assert_eq!(info.language_features.as_ref().unwrap().found, 5);
    let views = scene::load_views(&tf, 1, true).unwrap();
    assert!(views[4]
        .image
        .as_ref()
        .unwrap()
        .ends_with("images/frame_00005.png"));
    let _ = std::fs::remove_dir_all(d);
}
