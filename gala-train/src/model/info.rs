//! `model info`: a human-readable summary of a model file.

use gala_formats::{Header, Model, Precision};
use std::fmt::Write;

/// Summary of a decoded model file (`bytes` is the whole file, already validated).
pub fn describe(bytes: &[u8], m: &Model<'_>) -> String {
    let mut s = String::new();
    let header = Header::parse(bytes).ok();
    let _ = writeln!(
        s,
        "GALA model file, format {} ({} bytes, CRC-32 {:08x} ok)",
        header.map_or("?".into(), |h| h.version.to_string()),
        bytes.len(),
        header.map_or(0, |h| h.crc)
    );
    let mut widths = [0u32; gala_formats::MAX_LAYERS + 1];
    let nw = m.widths(&mut widths);
    let w: Vec<String> = widths[..nw].iter().map(u32::to_string).collect();
    let _ = writeln!(
        s,
        "dims: d_ins {} d_c {} N_c {} d_lang {}; MLP {} ({} layer{})",
        m.d_ins,
        m.d_c,
        m.n_codes,
        m.d_lang,
        w.join("→"),
        nw - 1,
        if nw == 2 { "" } else { "s" }
    );
    let _ = writeln!(
        s,
        "head: {}",
        if m.no_residual {
            "a = P·V (no residual, format 1.1)"
        } else {
            "a = P·V + q"
        }
    );
    let mut by_prec = [
        (Precision::F32, 0u64, 0u64),
        (Precision::F16, 0, 0),
        (Precision::I8, 0, 0),
    ];
    let mut lines = String::new();
    m.for_each_tensor(|name, i, t| {
        let label = if name.starts_with("lift.") {
            name.replacen("lift.", &format!("lift.{i}."), 1)
        } else {
            name.to_string()
        };
        let _ = writeln!(
            lines,
            "  {label:<16} [{:>4}, {:>4}] {:<4} {:>9} bytes",
            t.rows,
            t.cols,
            t.precision.name(),
            t.stored_bytes()
        );
        for e in by_prec.iter_mut() {
            if e.0 == t.precision {
                e.1 += t.len();
                e.2 += t.stored_bytes();
            }
        }
    });
    let _ = writeln!(
        s,
        "parameters: {} multiply-adds per exact evaluation",
        m.macs_per_item()
    );
    for (p, n, b) in by_prec {
        if n > 0 {
            let _ = writeln!(s, "  {:<4}: {n:>8} values, {b:>9} bytes", p.name());
        }
    }
    let _ = writeln!(
        s,
        "precision policy: MLP weights and the per-code table carry the file's precision; \
         in quantized files the vocabulary, MLP biases and codebook_lang are f16; q_proj, \
         the norms, codebook_ins and the negatives stay f32 (they decide the attention's \
         argmax and every relevancy; ~1.5% of the bytes)"
    );
    s.push_str("tensors:\n");
    s.push_str(&lines);
    let _ = writeln!(
        s,
        "per-code table: {}",
        if m.code_lang.is_some() {
            "stored"
        } else {
            "computed at load (normalize(MLP(V_k)))"
        }
    );
    match &m.negatives {
        Some(v) => {
            let n: Vec<&str> = v.names().collect();
            let _ = writeln!(s, "negatives: {}", n.join(", "));
        }
        None => s.push_str("negatives: none (relevancy needs --embeddings)\n"),
    }
    match &m.vocab {
        Some(v) => {
            let n: Vec<&str> = v.names().take(20).collect();
            let more = if v.len() > 20 {
                format!(", … ({} in all)", v.len())
            } else {
                String::new()
            };
            let _ = writeln!(s, "vocabulary ({}): {}{more}", v.len(), n.join(", "));
        }
        None => s.push_str("vocabulary: none\n"),
    }
    let _ = writeln!(s, "scene: {:?}; source: {:?}", m.meta.scene, m.meta.source);
    s
}
