//! PLY files in the 3DGS layout: hand-written bytes decode to the expected Gaussians,
//! the writer produces the standard header, and bad files are one-line errors.

use gala_train::data::ply::{encode_ply, parse_ply, read_ply, write_ply};
use gala_train::Gaussians;

fn header(names: &[String], n: usize) -> String {
    let mut h = format!("ply\nformat binary_little_endian 1.0\nelement vertex {n}\n");
    for x in names {
        h += &format!("property float {x}\n");
    }
    h + "end_header\n"
}

#[test]
fn inria_layout_degree_3_by_hand() {
    // One Gaussian, degree 3: f_rest_i holds 100 + i. INRIA stores channel-major:
    // f_rest_{c*15 + k-1} is coefficient k of channel c, so sh[(k*3)+c] = 100 + c*15 + k-1.
    let mut names: Vec<String> = [
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    names.extend((0..45).map(|i| format!("f_rest_{i}")));
    names.extend(
        [
            "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
            "ins_0", "ins_1",
        ]
        .iter()
        .map(|s| s.to_string()),
    );
    let mut vals = vec![1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 10.0, 11.0, 12.0];
    vals.extend((0..45).map(|i| 100.0 + i as f32));
    vals.extend([-0.5, -3.0, -3.5, -4.0, 0.9, 0.1, 0.2, 0.3, 7.0, 8.0]);
    let mut b = header(&names, 1).into_bytes();
    for v in &vals {
        b.extend_from_slice(&v.to_le_bytes());
    }
    let g = parse_ply(&b, "x.ply").unwrap();
    assert_eq!(g.sh_degree, 3);
    assert_eq!(g.means, vec![[1.0, 2.0, 3.0]]);
    assert_eq!(g.rotations, vec![[0.9, 0.1, 0.2, 0.3]]);
    assert_eq!(g.log_scales, vec![[-3.0, -3.5, -4.0]]);
    assert_eq!(g.opacity_logits, vec![-0.5]);
    assert_eq!((g.feature_dim, g.features.clone()), (2, vec![7.0, 8.0]));
    assert_eq!(&g.sh[..3], &[10.0, 11.0, 12.0]);
    for k in 1..16 {
        for c in 0..3 {
            assert_eq!(
                g.sh[k * 3 + c],
                100.0 + (c * 15 + k - 1) as f32,
                "k {k} c {c}"
            );
        }
    }
    // Writing it back gives the same bytes (our writer's layout is INRIA's).
    assert_eq!(encode_ply(&g).unwrap(), b);
}

#[test]
fn write_read_file_and_errors() {
    let dir = std::env::temp_dir().join(format!("gala-ply-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut g = Gaussians::default();
    g.push_rgb(
        [0.0, 1.0, 2.0],
        [-2.0; 3],
        [1.0, 0.0, 0.0, 0.0],
        0.5,
        [0.2, 0.4, 0.6],
    );
    let p = dir.join("a.ply");
    write_ply(&p, &g).unwrap();
    assert_eq!(read_ply(&p).unwrap(), g);
    let text = std::fs::read(&p).unwrap();
    let head = String::from_utf8_lossy(&text[..text.len() - 17 * 4]).to_string();
    assert!(head
        .starts_with("ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"));
    assert!(head.contains("property float rot_3\nend_header\n"));
    let e = read_ply(dir.join("missing.ply")).unwrap_err().to_string();
    assert!(e.contains("missing.ply"), "{e}");
    std::fs::write(&p, b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n\0\0\0\0").unwrap();
    let e = read_ply(&p).unwrap_err().to_string();
    assert!(e.contains("`y` is missing"), "{e}");
    std::fs::write(&p, b"solid cube\n").unwrap();
    assert!(read_ply(&p).unwrap_err().to_string().contains("not a PLY"));
    let _ = std::fs::remove_dir_all(dir);
}
