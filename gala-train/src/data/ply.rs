//! PLY: a general reader for one element's scalar properties (ascii, binary LE/BE) and the
//! standard 3DGS Gaussian layout (DESIGN §3) on top of it.
//!
//! 3DGS files store `f_rest_*` channel-major (INRIA transposes `[N, K-1, 3]` to
//! `[N, 3, K-1]` before flattening): `f_rest_{c*(K-1) + k-1}` is coefficient `k ≥ 1` of
//! channel `c`. [`Gaussians::sh`] is coefficient-major, so both directions permute.

use std::path::Path;

use crate::{Error, Gaussians, Result};

/// How the body of a PLY file is encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlyFormat {
    /// Whitespace-separated text.
    Ascii,
    /// Binary, little endian.
    BinaryLittleEndian,
    /// Binary, big endian.
    BinaryBigEndian,
}

/// A PLY scalar type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlyScalar {
    /// `char` / `int8`.
    I8,
    /// `uchar` / `uint8`.
    U8,
    /// `short` / `int16`.
    I16,
    /// `ushort` / `uint16`.
    U16,
    /// `int` / `int32`.
    I32,
    /// `uint` / `uint32`.
    U32,
    /// `float` / `float32`.
    F32,
    /// `double` / `float64`.
    F64,
}

impl PlyScalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => PlyScalar::I8,
            "uchar" | "uint8" => PlyScalar::U8,
            "short" | "int16" => PlyScalar::I16,
            "ushort" | "uint16" => PlyScalar::U16,
            "int" | "int32" => PlyScalar::I32,
            "uint" | "uint32" => PlyScalar::U32,
            "float" | "float32" => PlyScalar::F32,
            "double" | "float64" => PlyScalar::F64,
            _ => return None,
        })
    }
    /// Size in bytes.
    pub fn size(self) -> usize {
        match self {
            PlyScalar::I8 | PlyScalar::U8 => 1,
            PlyScalar::I16 | PlyScalar::U16 => 2,
            PlyScalar::I32 | PlyScalar::U32 | PlyScalar::F32 => 4,
            PlyScalar::F64 => 8,
        }
    }
    fn decode(self, b: &[u8], le: bool) -> f64 {
        macro_rules! rd {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                if le {
                    <$t>::from_le_bytes(a) as f64
                } else {
                    <$t>::from_be_bytes(a) as f64
                }
            }};
        }
        match self {
            PlyScalar::I8 => b[0] as i8 as f64,
            PlyScalar::U8 => b[0] as f64,
            PlyScalar::I16 => rd!(i16, 2),
            PlyScalar::U16 => rd!(u16, 2),
            PlyScalar::I32 => rd!(i32, 4),
            PlyScalar::U32 => rd!(u32, 4),
            PlyScalar::F32 => rd!(f32, 4),
            PlyScalar::F64 => rd!(f64, 8),
        }
    }
}

/// One property of a PLY element.
#[derive(Clone, Debug, PartialEq)]
pub struct PlyProperty {
    /// Property name.
    pub name: String,
    /// Scalar type (for lists: the item type).
    pub ty: PlyScalar,
    /// For list properties, the type of the count prefix.
    pub list_count: Option<PlyScalar>,
}

/// One element declaration (`element vertex 1000`).
#[derive(Clone, Debug, PartialEq)]
pub struct PlyElement {
    /// Element name.
    pub name: String,
    /// Number of instances.
    pub count: usize,
    /// Properties in file order.
    pub properties: Vec<PlyProperty>,
}

/// A parsed PLY header.
#[derive(Clone, Debug, PartialEq)]
pub struct PlyHeader {
    /// Body encoding.
    pub format: PlyFormat,
    /// Elements in file order.
    pub elements: Vec<PlyElement>,
    /// Byte offset of the body (just after `end_header\n`).
    pub body_offset: usize,
}

/// The scalar properties of one element as a row-major `f32` table.
#[derive(Clone, Debug, PartialEq)]
pub struct PlyTable {
    /// Property names, one per column.
    pub names: Vec<String>,
    /// Number of rows (element instances).
    pub rows: usize,
    /// `[rows][names.len()]` values, converted to `f32` (integers up to 2^24 exactly).
    pub data: Vec<f32>,
}

impl PlyTable {
    /// Column index of `name`.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
    /// Copies out one column.
    pub fn column_values(&self, col: usize) -> Vec<f32> {
        let w = self.names.len();
        (0..self.rows).map(|r| self.data[r * w + col]).collect()
    }
}

/// Parses a PLY header from the start of `bytes`.
pub fn parse_header(bytes: &[u8]) -> std::result::Result<PlyHeader, String> {
    // Headers are short; cap the search so a huge non-PLY file fails fast.
    let limit = bytes.len().min(1 << 20);
    let marker = b"end_header";
    let pos = bytes[..limit]
        .windows(marker.len())
        .position(|w| w == marker)
        .ok_or("not a PLY file (no end_header)")?;
    let mut body = pos + marker.len();
    if bytes.get(body) == Some(&b'\r') {
        body += 1;
    }
    if bytes.get(body) != Some(&b'\n') {
        return Err("end_header not followed by a newline".into());
    }
    body += 1;
    let text = std::str::from_utf8(&bytes[..pos]).map_err(|_| "PLY header is not text")?;
    let mut lines = text.lines().map(str::trim);
    if lines.next() != Some("ply") {
        return Err("not a PLY file (missing `ply` magic)".into());
    }
    let mut format = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    for line in lines {
        let tok: Vec<&str> = line.split_whitespace().collect();
        match tok.first().copied() {
            None | Some("comment") | Some("obj_info") => {}
            Some("format") => {
                if tok.len() != 3 {
                    return Err(format!("bad format line `{line}`"));
                }
                format = Some(match tok[1] {
                    "ascii" => PlyFormat::Ascii,
                    "binary_little_endian" => PlyFormat::BinaryLittleEndian,
                    "binary_big_endian" => PlyFormat::BinaryBigEndian,
                    f => return Err(format!("unknown PLY format `{f}`")),
                });
            }
            Some("element") => {
                if tok.len() != 3 {
                    return Err(format!("bad element line `{line}`"));
                }
                let count: usize = tok[2]
                    .parse()
                    .map_err(|_| format!("bad element count `{}`", tok[2]))?;
                elements.push(PlyElement {
                    name: tok[1].to_string(),
                    count,
                    properties: Vec::new(),
                });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or("property before any element")?;
                let prop = if tok.get(1) == Some(&"list") {
                    if tok.len() != 5 {
                        return Err(format!("bad list property `{line}`"));
                    }
                    let c = PlyScalar::parse(tok[2])
                        .ok_or_else(|| format!("unknown PLY type `{}`", tok[2]))?;
                    if matches!(c, PlyScalar::F32 | PlyScalar::F64) {
                        return Err("list count must be an integer type".into());
                    }
                    PlyProperty {
                        name: tok[4].to_string(),
                        ty: PlyScalar::parse(tok[3])
                            .ok_or_else(|| format!("unknown PLY type `{}`", tok[3]))?,
                        list_count: Some(c),
                    }
                } else {
                    if tok.len() != 3 {
                        return Err(format!("bad property line `{line}`"));
                    }
                    PlyProperty {
                        name: tok[2].to_string(),
                        ty: PlyScalar::parse(tok[1])
                            .ok_or_else(|| format!("unknown PLY type `{}`", tok[1]))?,
                        list_count: None,
                    }
                };
                el.properties.push(prop);
            }
            Some(k) => return Err(format!("unknown PLY header keyword `{k}`")),
        }
    }
    let format = format.ok_or("PLY header has no format line")?;
    Ok(PlyHeader {
        format,
        elements,
        body_offset: body,
    })
}

/// A cursor over the body that reads one value at a time in any of the three encodings.
struct Body<'a> {
    bytes: &'a [u8],
    pos: usize,
    format: PlyFormat,
}

impl Body<'_> {
    fn value(&mut self, ty: PlyScalar) -> std::result::Result<f64, String> {
        match self.format {
            PlyFormat::Ascii => {
                let b = self.bytes;
                while self.pos < b.len() && b[self.pos].is_ascii_whitespace() {
                    self.pos += 1;
                }
                let start = self.pos;
                while self.pos < b.len() && !b[self.pos].is_ascii_whitespace() {
                    self.pos += 1;
                }
                if start == self.pos {
                    return Err("truncated PLY body".into());
                }
                let s = std::str::from_utf8(&b[start..self.pos]).map_err(|_| "bad ascii value")?;
                let v: f64 = s.parse().map_err(|_| format!("bad ascii value `{s}`"))?;
                if !matches!(ty, PlyScalar::F32 | PlyScalar::F64) && v.fract() != 0.0 {
                    return Err(format!("non-integer `{s}` for an integer property"));
                }
                Ok(v)
            }
            f => {
                let n = ty.size();
                let b = self
                    .bytes
                    .get(self.pos..self.pos + n)
                    .ok_or("truncated PLY body")?;
                self.pos += n;
                Ok(ty.decode(b, f == PlyFormat::BinaryLittleEndian))
            }
        }
    }

    fn list_len(&mut self, ty: PlyScalar) -> std::result::Result<usize, String> {
        let v = self.value(ty)?;
        if !(0.0..=1e9).contains(&v) {
            return Err(format!("bad list length {v}"));
        }
        Ok(v as usize)
    }

    fn skip_element(&mut self, el: &PlyElement) -> std::result::Result<(), String> {
        let fixed: Option<usize> = el
            .properties
            .iter()
            .map(|p| p.list_count.is_none().then_some(p.ty.size()))
            .sum();
        if let (Some(row), true) = (fixed, self.format != PlyFormat::Ascii) {
            let total = row
                .checked_mul(el.count)
                .filter(|&t| t <= self.bytes.len() - self.pos)
                .ok_or_else(|| format!("truncated PLY body in element `{}`", el.name))?;
            self.pos += total;
            return Ok(());
        }
        for _ in 0..el.count {
            for p in &el.properties {
                match p.list_count {
                    None => {
                        self.value(p.ty)?;
                    }
                    Some(c) => {
                        let n = self.list_len(c)?;
                        for _ in 0..n {
                            self.value(p.ty)?;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

/// Reads the scalar properties of element `element` from a PLY file in memory.
/// Elements before it may hold lists (they are skipped); the element itself may not.
pub fn parse_element(bytes: &[u8], element: &str) -> std::result::Result<PlyTable, String> {
    let h = parse_header(bytes)?;
    let idx = h
        .elements
        .iter()
        .position(|e| e.name == element)
        .ok_or_else(|| format!("PLY has no `{element}` element"))?;
    let mut body = Body {
        bytes,
        pos: h.body_offset,
        format: h.format,
    };
    for el in &h.elements[..idx] {
        body.skip_element(el)?;
    }
    let el = &h.elements[idx];
    if let Some(p) = el.properties.iter().find(|p| p.list_count.is_some()) {
        return Err(format!(
            "list property `{}` in element `{element}` is not supported",
            p.name
        ));
    }
    let w = el.properties.len();
    let remaining = bytes.len() - body.pos;
    // Bound the allocation by what the file can hold before trusting `count`.
    let min_row = match h.format {
        PlyFormat::Ascii => 2 * w,
        _ => el.properties.iter().map(|p| p.ty.size()).sum(),
    }
    .max(1);
    // Ascii: every value takes a character and a separator, except maybe the last.
    let slack = (h.format == PlyFormat::Ascii) as usize;
    if el
        .count
        .checked_mul(min_row)
        .is_none_or(|need| need > remaining + slack)
    {
        return Err(format!(
            "truncated PLY: {} `{element}` rows announced, {remaining} bytes left",
            el.count
        ));
    }
    let mut data = Vec::with_capacity(el.count * w);
    if h.format == PlyFormat::Ascii {
        for _ in 0..el.count {
            for p in &el.properties {
                data.push(body.value(p.ty)? as f32);
            }
        }
    } else {
        let le = h.format == PlyFormat::BinaryLittleEndian;
        let row = min_row;
        let offsets: Vec<(usize, PlyScalar)> = el
            .properties
            .iter()
            .scan(0usize, |o, p| {
                let r = (*o, p.ty);
                *o += p.ty.size();
                Some(r)
            })
            .collect();
        let all_f32_le = le && el.properties.iter().all(|p| p.ty == PlyScalar::F32);
        let src = &bytes[body.pos..body.pos + el.count * row];
        if all_f32_le {
            data.extend(
                src.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
        } else {
            for r in src.chunks_exact(row) {
                for &(o, ty) in &offsets {
                    data.push(ty.decode(&r[o..], le) as f32);
                }
            }
        }
    }
    Ok(PlyTable {
        names: el.properties.iter().map(|p| p.name.clone()).collect(),
        rows: el.count,
        data,
    })
}

fn is_standard(name: &str) -> bool {
    matches!(
        name,
        "x" | "y" | "z" | "nx" | "ny" | "nz" | "opacity" | "red" | "green" | "blue"
    ) || name.starts_with("f_dc_")
        || name.starts_with("f_rest_")
        || name.starts_with("scale_")
        || name.starts_with("rot_")
}

/// Decodes a 3DGS PLY held in memory; `path` only names the file in errors.
pub fn parse_ply(bytes: &[u8], path: impl AsRef<Path>) -> Result<Gaussians> {
    let path = path.as_ref();
    let t = parse_element(bytes, "vertex").map_err(|m| Error::format(path, m))?;
    let col = |name: &str| {
        t.column(name).ok_or_else(|| {
            Error::format(
                path,
                format!("not a 3DGS PLY: vertex property `{name}` is missing"),
            )
        })
    };
    let pos = [col("x")?, col("y")?, col("z")?];
    let dc = [col("f_dc_0")?, col("f_dc_1")?, col("f_dc_2")?];
    let op = col("opacity")?;
    let sc = [col("scale_0")?, col("scale_1")?, col("scale_2")?];
    let rot = [col("rot_0")?, col("rot_1")?, col("rot_2")?, col("rot_3")?];
    let n_rest = t.names.iter().filter(|n| n.starts_with("f_rest_")).count();
    let sh_degree = match n_rest {
        0 => 0,
        9 => 1,
        24 => 2,
        45 => 3,
        n => {
            return Err(Error::format(
                path,
                format!("{n} f_rest_* properties: expected 0, 9, 24 or 45 (SH degree 0-3)"),
            ))
        }
    };
    let rest: Vec<usize> = (0..n_rest)
        .map(|i| col(&format!("f_rest_{i}")))
        .collect::<Result<_>>()?;
    // Extra channels: everything after rot_3 that is not a standard name, in file order.
    let feat: Vec<usize> = (rot[3] + 1..t.names.len())
        .filter(|&c| !is_standard(&t.names[c]))
        .collect();
    let k = (sh_degree as usize + 1).pow(2);
    let n = t.rows;
    let w = t.names.len();
    let mut g = Gaussians {
        sh_degree,
        feature_dim: feat.len() as u32,
        ..Default::default()
    };
    g.means.reserve(n);
    g.rotations.reserve(n);
    g.log_scales.reserve(n);
    g.opacity_logits.reserve(n);
    g.sh.reserve(n * k * 3);
    g.features.reserve(n * feat.len());
    for r in t.data.chunks_exact(w.max(1)).take(n) {
        g.means.push(pos.map(|c| r[c]));
        g.rotations.push(rot.map(|c| r[c]));
        g.log_scales.push(sc.map(|c| r[c]));
        g.opacity_logits.push(r[op]);
        g.sh.extend(dc.map(|c| r[c]));
        for kk in 1..k {
            for c in 0..3 {
                g.sh.push(r[rest[c * (k - 1) + kk - 1]]);
            }
        }
        g.features.extend(feat.iter().map(|&c| r[c]));
    }
    Ok(g)
}

/// Reads a 3DGS PLY (`x y z [nx ny nz] f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3`
/// plus any extra channels after `rot_3`, which land in [`Gaussians::features`]).
/// SH degree is inferred from the number of `f_rest_*` properties. Ascii and big-endian
/// bodies are accepted too.
pub fn read_ply(path: impl AsRef<Path>) -> Result<Gaussians> {
    let path = path.as_ref();
    let bytes = crate::data::safe_io::read_capped(path, crate::data::safe_io::Cap::Bulk)?;
    parse_ply(&bytes, path)
}

/// Encodes Gaussians as a binary little-endian 3DGS PLY. Normals are written as zeros;
/// feature channels follow `rot_3` as `ins_0, ins_1, …`.
pub fn encode_ply(g: &Gaussians) -> Result<Vec<u8>> {
    g.check()?;
    let k = g.sh_coeffs();
    let fd = g.feature_dim as usize;
    let mut head = String::from("ply\nformat binary_little_endian 1.0\n");
    head += &format!("element vertex {}\n", g.len());
    let mut names: Vec<String> = ["x", "y", "z", "nx", "ny", "nz"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    names.extend((0..3).map(|i| format!("f_dc_{i}")));
    names.extend((0..3 * (k - 1)).map(|i| format!("f_rest_{i}")));
    names.push("opacity".into());
    names.extend((0..3).map(|i| format!("scale_{i}")));
    names.extend((0..4).map(|i| format!("rot_{i}")));
    names.extend((0..fd).map(|i| format!("ins_{i}")));
    for n in &names {
        head += &format!("property float {n}\n");
    }
    head += "end_header\n";
    let mut out = Vec::with_capacity(head.len() + g.len() * names.len() * 4);
    out.extend_from_slice(head.as_bytes());
    let mut row = Vec::with_capacity(names.len());
    for i in 0..g.len() {
        row.clear();
        row.extend_from_slice(&g.means[i]);
        row.extend_from_slice(&[0.0; 3]);
        let sh = &g.sh[i * k * 3..(i + 1) * k * 3];
        row.extend_from_slice(&sh[..3]);
        for c in 0..3 {
            for kk in 1..k {
                row.push(sh[kk * 3 + c]);
            }
        }
        row.push(g.opacity_logits[i]);
        row.extend_from_slice(&g.log_scales[i]);
        row.extend_from_slice(&g.rotations[i]);
        row.extend_from_slice(&g.features[i * fd..(i + 1) * fd]);
        for v in &row {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(out)
}

/// Writes Gaussians as a binary little-endian 3DGS PLY (atomically).
pub fn write_ply(path: impl AsRef<Path>, g: &Gaussians) -> Result<()> {
    write_atomic(path, &encode_ply(g)?)
}

use crate::error::write_atomic;

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(deg: u32, fd: u32, n: usize) -> Gaussians {
        let k = ((deg + 1) * (deg + 1)) as usize;
        let mut g = Gaussians {
            sh_degree: deg,
            feature_dim: fd,
            ..Default::default()
        };
        for i in 0..n {
            let f = i as f32;
            g.means.push([f, -f * 0.5, 2.0 + f]);
            g.rotations.push([1.0, 0.1 * f, 0.0, -0.2]);
            g.log_scales.push([-3.0, -2.5 + f * 0.01, -4.0]);
            g.opacity_logits.push(0.3 * f - 1.0);
            g.sh.extend((0..k * 3).map(|j| (i * 1000 + j) as f32 * 0.001));
            g.features.extend((0..fd).map(|j| j as f32 - f));
        }
        g
    }

    #[test]
    fn round_trip_all_degrees() {
        for deg in 0..=3 {
            let g = sample(deg, if deg == 2 { 16 } else { 0 }, 5);
            let b = encode_ply(&g).unwrap();
            assert_eq!(parse_ply(&b, "t.ply").unwrap(), g);
        }
    }

    #[test]
    fn f_rest_is_channel_major() {
        let g = sample(1, 0, 1);
        let b = encode_ply(&g).unwrap();
        let t = parse_element(&b, "vertex").unwrap();
        // f_rest_3 is coefficient 1 of channel G: sh index (1*3 + 1).
        let c = t.column("f_rest_3").unwrap();
        assert_eq!(t.data[c], g.sh[4]);
        let c = t.column("f_rest_2").unwrap();
        assert_eq!(t.data[c], g.sh[3 * 3]);
    }

    #[test]
    fn ascii_and_lists_before_vertex() {
        let txt = "ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int idx\n\
                   element vertex 2\nproperty float x\nproperty ushort label\nend_header\n\
                   3 0 1 2\n1.5 7\n-2 65535\n";
        let t = parse_element(txt.as_bytes(), "vertex").unwrap();
        assert_eq!(t.data, vec![1.5, 7.0, -2.0, 65535.0]);
    }

    #[test]
    fn truncated_is_error() {
        let g = sample(3, 0, 3);
        let b = encode_ply(&g).unwrap();
        for cut in [0, 10, b.len() / 2, b.len() - 1] {
            assert!(parse_ply(&b[..cut], "t.ply").is_err());
        }
    }
}
