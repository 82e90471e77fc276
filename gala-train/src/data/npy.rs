//! NumPy `.npy` files (format versions 1.0, 2.0 and 3.0), read and written without
//! dependencies so that every malformed header becomes one clear error, never a panic.
//!
//! Reading accepts little- and big-endian numeric dtypes, C order (Fortran order is
//! rejected: none of our producers write it), and caps the element count by the bytes
//! actually present. Writing always produces version 1.0, little endian, C order.

use crate::error::{write_atomic, Error, Result};
use half::f16;
use std::path::Path;

const MAGIC: &[u8; 6] = b"\x93NUMPY";
/// Upper bound on dimensions in a header; real arrays in this project have ≤ 4.
const MAX_DIMS: usize = 16;

/// Element type of an array.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    /// `<f4`
    F32,
    /// `<f2`
    F16,
    /// `<f8`
    F64,
    /// `|i1`
    I8,
    /// `|u1`
    U8,
    /// `<i2`
    I16,
    /// `<u2`
    U16,
    /// `<i4`
    I32,
    /// `<u4`
    U32,
    /// `<i8`
    I64,
    /// `<u8`
    U64,
    /// `|b1`
    Bool,
}

impl DType {
    fn size(self) -> usize {
        match self {
            DType::I8 | DType::U8 | DType::Bool => 1,
            DType::F16 | DType::I16 | DType::U16 => 2,
            DType::F32 | DType::I32 | DType::U32 => 4,
            DType::F64 | DType::I64 | DType::U64 => 8,
        }
    }
    fn code(self) -> &'static str {
        match self {
            DType::F32 => "<f4",
            DType::F16 => "<f2",
            DType::F64 => "<f8",
            DType::I8 => "|i1",
            DType::U8 => "|u1",
            DType::I16 => "<i2",
            DType::U16 => "<u2",
            DType::I32 => "<i4",
            DType::U32 => "<u4",
            DType::I64 => "<i8",
            DType::U64 => "<u8",
            DType::Bool => "|b1",
        }
    }
    /// Parses a descr such as `<f4`; returns the type and whether it is big endian.
    fn parse(descr: &str) -> Option<(DType, bool)> {
        let b = descr.as_bytes();
        if b.len() < 3 {
            return None;
        }
        let big = match b[0] {
            b'<' | b'|' | b'=' => false,
            b'>' => true,
            _ => return None,
        };
        let t = match &descr[1..] {
            "f4" => DType::F32,
            "f2" => DType::F16,
            "f8" => DType::F64,
            "i1" => DType::I8,
            "u1" => DType::U8,
            "i2" => DType::I16,
            "u2" => DType::U16,
            "i4" => DType::I32,
            "u4" => DType::U32,
            "i8" => DType::I64,
            "u8" => DType::U64,
            "b1" => DType::Bool,
            _ => return None,
        };
        Some((t, big && t.size() > 1))
    }
}

/// Array contents, converted to native endianness.
#[derive(Clone, Debug, PartialEq)]
pub enum NpyData {
    /// float32
    F32(Vec<f32>),
    /// float16
    F16(Vec<f16>),
    /// float64
    F64(Vec<f64>),
    /// int8
    I8(Vec<i8>),
    /// uint8
    U8(Vec<u8>),
    /// int16
    I16(Vec<i16>),
    /// uint16
    U16(Vec<u16>),
    /// int32
    I32(Vec<i32>),
    /// uint32
    U32(Vec<u32>),
    /// int64
    I64(Vec<i64>),
    /// uint64
    U64(Vec<u64>),
    /// bool
    Bool(Vec<bool>),
}

/// A C-ordered array read from a `.npy` file.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    /// Dimensions, outermost first; `[]` for a scalar.
    pub shape: Vec<usize>,
    /// The elements, `shape.iter().product()` of them.
    pub data: NpyData,
}

impl NpyArray {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    /// True when the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The element type.
    pub fn dtype(&self) -> DType {
        match &self.data {
            NpyData::F32(_) => DType::F32,
            NpyData::F16(_) => DType::F16,
            NpyData::F64(_) => DType::F64,
            NpyData::I8(_) => DType::I8,
            NpyData::U8(_) => DType::U8,
            NpyData::I16(_) => DType::I16,
            NpyData::U16(_) => DType::U16,
            NpyData::I32(_) => DType::I32,
            NpyData::U32(_) => DType::U32,
            NpyData::I64(_) => DType::I64,
            NpyData::U64(_) => DType::U64,
            NpyData::Bool(_) => DType::Bool,
        }
    }
    /// All elements as f32 (integers and f64 are converted, possibly losing precision).
    pub fn to_f32(&self) -> Vec<f32> {
        match &self.data {
            NpyData::F32(v) => v.clone(),
            NpyData::F16(v) => v.iter().map(|x| x.to_f32()).collect(),
            NpyData::F64(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::I8(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::U8(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::I16(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::U16(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::I32(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::U32(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::I64(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::U64(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::Bool(v) => v.iter().map(|&x| x as u8 as f32).collect(),
        }
    }
    /// All elements as i64, or `None` for floating-point arrays (ids must be integers).
    pub fn to_i64(&self) -> Option<Vec<i64>> {
        Some(match &self.data {
            NpyData::F32(_) | NpyData::F16(_) | NpyData::F64(_) => return None,
            NpyData::I8(v) => v.iter().map(|&x| x as i64).collect(),
            NpyData::U8(v) => v.iter().map(|&x| x as i64).collect(),
            NpyData::I16(v) => v.iter().map(|&x| x as i64).collect(),
            NpyData::U16(v) => v.iter().map(|&x| x as i64).collect(),
            NpyData::I32(v) => v.iter().map(|&x| x as i64).collect(),
            NpyData::U32(v) => v.iter().map(|&x| x as i64).collect(),
            NpyData::I64(v) => v.clone(),
            NpyData::U64(v) => v.iter().map(|&x| x.min(i64::MAX as u64) as i64).collect(),
            NpyData::Bool(v) => v.iter().map(|&x| x as i64).collect(),
        })
    }
}

/// Reads a `.npy` file.
pub fn read_npy(path: impl AsRef<Path>) -> Result<NpyArray> {
    let path = path.as_ref();
    let bytes = crate::data::safe_io::read_capped(path, crate::data::safe_io::Cap::Bulk)?;
    parse_npy(&bytes, path)
}

/// Parses the bytes of a `.npy` file; `name` is used in error messages.
pub fn parse_npy(bytes: &[u8], name: impl AsRef<Path>) -> Result<NpyArray> {
    let name = name.as_ref();
    let bad = |msg: &str| Error::format(name, format!("not a valid .npy file: {msg}"));
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(bad("missing \\x93NUMPY magic"));
    }
    let major = bytes[6];
    let (header_len, start): (usize, usize) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(bad("truncated header"));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(bad(&format!("unsupported format version {v}"))),
    };
    let end = start
        .checked_add(header_len)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| bad("truncated header"))?;
    let header = std::str::from_utf8(&bytes[start..end]).map_err(|_| bad("header is not text"))?;
    let descr = dict_value(header, "descr").ok_or_else(|| bad("header has no 'descr'"))?;
    let descr = descr.trim().trim_matches(|c| c == '\'' || c == '"');
    let (dtype, big) =
        DType::parse(descr).ok_or_else(|| bad(&format!("unsupported dtype '{descr}'")))?;
    let fortran =
        dict_value(header, "fortran_order").ok_or_else(|| bad("header has no 'fortran_order'"))?;
    match fortran.trim() {
        "False" => {}
        "True" => {
            return Err(bad(
                "Fortran-ordered arrays are not supported; save with np.ascontiguousarray",
            ))
        }
        _ => return Err(bad("bad 'fortran_order'")),
    }
    let shape_text = dict_value(header, "shape").ok_or_else(|| bad("header has no 'shape'"))?;
    let shape = parse_shape(shape_text).ok_or_else(|| bad("bad 'shape'"))?;
    let count = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| bad("shape overflows"))?;
    let body = &bytes[end..];
    let need = count
        .checked_mul(dtype.size())
        .ok_or_else(|| bad("shape overflows"))?;
    if body.len() < need {
        return Err(bad(&format!(
            "data truncated: shape {shape:?} needs {need} bytes, file has {}",
            body.len()
        )));
    }
    if body.len() > need {
        return Err(bad(&format!(
            "{} bytes of trailing data after the array",
            body.len() - need
        )));
    }
    let data = decode(body, dtype, big)
        .ok_or_else(|| bad("bool array holds values other than 0 and 1"))?;
    Ok(NpyArray { shape, data })
}

fn decode(body: &[u8], dtype: DType, big: bool) -> Option<NpyData> {
    macro_rules! conv {
        ($t:ty, $n:expr) => {
            body.chunks_exact($n)
                .map(|c| {
                    let a: [u8; $n] = c.try_into().unwrap();
                    if big {
                        <$t>::from_be_bytes(a)
                    } else {
                        <$t>::from_le_bytes(a)
                    }
                })
                .collect()
        };
    }
    Some(match dtype {
        DType::F32 => NpyData::F32(conv!(f32, 4)),
        DType::F64 => NpyData::F64(conv!(f64, 8)),
        DType::F16 => {
            let bits: Vec<u16> = conv!(u16, 2);
            NpyData::F16(bits.into_iter().map(f16::from_bits).collect())
        }
        DType::I8 => NpyData::I8(body.iter().map(|&b| b as i8).collect()),
        DType::U8 => NpyData::U8(body.to_vec()),
        DType::I16 => NpyData::I16(conv!(i16, 2)),
        DType::U16 => NpyData::U16(conv!(u16, 2)),
        DType::I32 => NpyData::I32(conv!(i32, 4)),
        DType::U32 => NpyData::U32(conv!(u32, 4)),
        DType::I64 => NpyData::I64(conv!(i64, 8)),
        DType::U64 => NpyData::U64(conv!(u64, 8)),
        DType::Bool => {
            if body.iter().any(|&b| b > 1) {
                return None;
            }
            NpyData::Bool(body.iter().map(|&b| b == 1).collect())
        }
    })
}

/// Finds the raw text of `key`'s value in a Python dict literal (values here never nest
/// dicts; a tuple value ends at its closing parenthesis).
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let single = format!("'{key}'");
    let double = format!("\"{key}\"");
    let pos = header
        .find(&single)
        .map(|p| p + single.len())
        .or_else(|| header.find(&double).map(|p| p + double.len()))?;
    let rest = header[pos..].trim_start().strip_prefix(':')?.trim_start();
    if rest.starts_with('(') {
        let close = rest.find(')')?;
        Some(&rest[..=close])
    } else {
        let end = rest.find([',', '}']).unwrap_or(rest.len());
        Some(&rest[..end])
    }
}

fn parse_shape(text: &str) -> Option<Vec<usize>> {
    let inner = text.trim().strip_prefix('(')?.strip_suffix(')')?;
    let mut shape = Vec::new();
    for part in inner.split(',') {
        let part = part.trim();
        if part.is_empty() {
            continue;
        }
        // numpy may write `3L` on Python 2.
        shape.push(part.trim_end_matches('L').parse().ok()?);
        if shape.len() > MAX_DIMS {
            return None;
        }
    }
    Some(shape)
}

/// A type that can be stored in a `.npy` file.
pub trait NpyElement: Copy {
    /// The dtype this element is written as.
    const DTYPE: DType;
    /// Appends the little-endian bytes.
    fn put(self, out: &mut Vec<u8>);
}

macro_rules! element {
    ($t:ty, $d:expr) => {
        impl NpyElement for $t {
            const DTYPE: DType = $d;
            fn put(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
        }
    };
}
element!(f32, DType::F32);
element!(f64, DType::F64);
element!(i8, DType::I8);
element!(u8, DType::U8);
element!(i16, DType::I16);
element!(u16, DType::U16);
element!(i32, DType::I32);
element!(u32, DType::U32);
element!(i64, DType::I64);
element!(u64, DType::U64);
impl NpyElement for f16 {
    const DTYPE: DType = DType::F16;
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_bits().to_le_bytes());
    }
}
impl NpyElement for bool {
    const DTYPE: DType = DType::Bool;
    fn put(self, out: &mut Vec<u8>) {
        out.push(self as u8);
    }
}

/// Encodes a C-ordered array as `.npy` version 1.0 bytes. Fails when `data.len()` is not
/// the product of `shape`.
pub fn encode_npy<T: NpyElement>(shape: &[usize], data: &[T]) -> Result<Vec<u8>> {
    let count: usize = shape.iter().product();
    if count != data.len() {
        return Err(Error::invalid(format!(
            "npy: shape {shape:?} holds {count} elements, got {}",
            data.len()
        )));
    }
    let dims = match shape.len() {
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {dims}, }}",
        T::DTYPE.code()
    );
    // Pad so that magic + len + header + '\n' is a multiple of 64 (numpy's alignment).
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat(total.next_multiple_of(64) - total));
    header.push('\n');
    if header.len() > u16::MAX as usize {
        return Err(Error::invalid("npy: too many dimensions"));
    }
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * T::DTYPE.size());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &x in data {
        x.put(&mut out);
    }
    Ok(out)
}

/// Writes a C-ordered array to `path` (atomically: temp file, then rename).
pub fn write_npy<T: NpyElement>(path: impl AsRef<Path>, shape: &[usize], data: &[T]) -> Result<()> {
    write_atomic(path, &encode_npy(shape, data)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_every_dtype() {
        let shape = [2, 3];
        let f: Vec<f32> = (0..6).map(|i| i as f32 * 0.5 - 1.0).collect();
        let a = parse_npy(&encode_npy(&shape, &f).unwrap(), "t").unwrap();
        assert_eq!(
            a,
            NpyArray {
                shape: vec![2, 3],
                data: NpyData::F32(f.clone())
            }
        );
        let h: Vec<f16> = f.iter().map(|&x| f16::from_f32(x)).collect();
        assert_eq!(
            parse_npy(&encode_npy(&shape, &h).unwrap(), "t")
                .unwrap()
                .data,
            NpyData::F16(h)
        );
        let i: Vec<i64> = vec![-1, 0, 1, i64::MAX, i64::MIN, 7];
        assert_eq!(
            parse_npy(&encode_npy(&shape, &i).unwrap(), "t")
                .unwrap()
                .to_i64()
                .unwrap(),
            i
        );
        let b = vec![true, false, true, true, false, false];
        assert_eq!(
            parse_npy(&encode_npy(&shape, &b).unwrap(), "t")
                .unwrap()
                .data,
            NpyData::Bool(b)
        );
        let one = parse_npy(&encode_npy(&[4], &[1u8, 2, 3, 4]).unwrap(), "t").unwrap();
        assert_eq!(one.shape, vec![4]);
        let scalar = parse_npy(&encode_npy::<f64>(&[], &[2.5]).unwrap(), "t").unwrap();
        assert_eq!((scalar.shape.len(), scalar.to_f32()), (0, vec![2.5]));
    }

    #[test]
    fn header_is_aligned_like_numpy() {
        let bytes = encode_npy(&[3, 4], &[0f32; 12]).unwrap();
        let hl = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        assert_eq!(bytes[10 + hl - 1], b'\n');
    }

    /// Bytes exactly as numpy 1.26 writes `np.save(f, np.array([[1,2],[3,4]], dtype='>i4'))`
    /// (big endian) — the reader converts.
    #[test]
    fn reads_big_endian_and_numpy_header() {
        let mut header = "{'descr': '>i4', 'fortran_order': False, 'shape': (2, 2), }".to_string();
        let total = 10 + header.len() + 1;
        header.push_str(&" ".repeat(total.next_multiple_of(64) - total));
        header.push('\n');
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend_from_slice(&(header.len() as u16).to_le_bytes());
        b.extend_from_slice(header.as_bytes());
        for v in [1i32, 2, 3, 4] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        let a = parse_npy(&b, "be").unwrap();
        assert_eq!(a.shape, vec![2, 2]);
        assert_eq!(a.data, NpyData::I32(vec![1, 2, 3, 4]));
    }

    #[test]
    fn rejects_bad_files_with_errors() {
        let good = encode_npy(&[2, 2], &[1f32, 2., 3., 4.]).unwrap();
        // Every truncation is an error, never a panic.
        for n in 0..good.len() {
            assert!(parse_npy(&good[..n], "t").is_err(), "truncated at {n}");
        }
        let mut extra = good.clone();
        extra.push(0);
        assert!(parse_npy(&extra, "t").is_err());
        // Headers edited in place keep their length, so only the edited field is wrong.
        let edit = |from: &str, to: &str| {
            let hl = u16::from_le_bytes([good[8], good[9]]) as usize;
            let header = std::str::from_utf8(&good[10..10 + hl]).unwrap();
            let mut edited = header.replacen(from, to, 1);
            edited.truncate(hl - 1);
            while edited.len() < hl - 1 {
                edited.push(' ');
            }
            edited.push('\n');
            let mut b = good[..10].to_vec();
            b.extend_from_slice(edited.as_bytes());
            b.extend_from_slice(&good[10 + hl..]);
            parse_npy(&b, "t").unwrap_err().to_string()
        };
        assert!(edit("False", "True").contains("Fortran"));
        assert!(edit("(2, 2)", "(99999999999999999999, 2)").contains("shape"));
        assert!(edit("(2, 2)", "(4294967296, 4294967296, 4294967296)").contains("overflows"));
        assert!(edit("(2, 2)", "(2, 3)").contains("truncated"));
        assert!(edit("<f4", "|O8").contains("dtype"));
        assert!(encode_npy(&[3], &[1f32]).is_err());
    }
}
