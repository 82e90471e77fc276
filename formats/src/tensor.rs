use crate::FormatError;
use core::fmt;
use serde::de::{self, Deserializer, Visitor};
use serde::{Deserialize, Serialize, Serializer};

/// Storage precision of a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Precision {
    /// IEEE binary32, 4 bytes per element.
    #[default]
    F32,
    /// IEEE binary16, 2 bytes per element.
    F16,
    /// Symmetric int8 with one f32 scale per row: `value = scale[row] * q`.
    I8,
}

impl Precision {
    /// Bytes per element of the data (scales not counted).
    pub const fn elem_bytes(self) -> u64 {
        match self {
            Precision::F32 => 4,
            Precision::F16 => 2,
            Precision::I8 => 1,
        }
    }
    /// Lower-case name as used on the command line (`f32`, `f16`, `int8`).
    pub const fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
            Precision::I8 => "int8",
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A borrowed byte string, serialized as postcard bytes (varint length + raw bytes). Only
/// borrowed input is accepted, so decoding never copies or allocates.
#[derive(Clone, Copy, Default, PartialEq, Eq)]
pub struct Bytes<'a>(pub &'a [u8]);

impl fmt::Debug for Bytes<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Bytes({} bytes)", self.0.len())
    }
}

impl Serialize for Bytes<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(self.0)
    }
}

impl<'de: 'a, 'a> Deserialize<'de> for Bytes<'a> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Bytes<'de>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("borrowed bytes")
            }
            fn visit_borrowed_bytes<E: de::Error>(self, v: &'de [u8]) -> Result<Self::Value, E> {
                Ok(Bytes(v))
            }
        }
        d.deserialize_bytes(V)
    }
}

/// A 2-D tensor `[rows, cols]`, row-major, little endian, borrowed from the file. Vectors
/// are stored as `[1, n]`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Tensor<'a> {
    /// Storage precision of `data`.
    pub precision: Precision,
    /// Number of rows.
    pub rows: u32,
    /// Number of columns.
    pub cols: u32,
    /// `rows * cols` elements of `precision`.
    #[serde(borrow)]
    pub data: Bytes<'a>,
    /// For [`Precision::I8`]: `rows` f32 scales; empty otherwise.
    #[serde(borrow)]
    pub scales: Bytes<'a>,
}

#[inline]
fn f32_at(b: &[u8], i: usize) -> f32 {
    match b.get(4 * i..4 * i + 4) {
        Some(s) => f32::from_le_bytes([s[0], s[1], s[2], s[3]]),
        None => 0.0,
    }
}

impl<'a> Tensor<'a> {
    /// Number of elements (`rows * cols`), in u64 so it cannot overflow.
    pub fn len(&self) -> u64 {
        self.rows as u64 * self.cols as u64
    }
    /// True when the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Bytes of data plus scales as stored.
    pub fn stored_bytes(&self) -> u64 {
        self.data.0.len() as u64 + self.scales.0.len() as u64
    }

    /// Checks byte lengths against shape and precision, and that every value is finite
    /// (int8 scales: finite and non-negative). `what` names the tensor in errors.
    pub fn validate(&self, what: &'static str) -> Result<(), FormatError> {
        let expected = self.len() * self.precision.elem_bytes();
        if self.data.0.len() as u64 != expected {
            return Err(FormatError::DataLength {
                what,
                expected,
                got: self.data.0.len() as u64,
            });
        }
        let scale_bytes = match self.precision {
            Precision::I8 => 4 * self.rows as u64,
            _ => 0,
        };
        if self.scales.0.len() as u64 != scale_bytes {
            return Err(FormatError::DataLength {
                what,
                expected: scale_bytes,
                got: self.scales.0.len() as u64,
            });
        }
        match self.precision {
            Precision::F32 => {
                for (i, c) in self.data.0.chunks_exact(4).enumerate() {
                    let bits = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                    if bits & 0x7F80_0000 == 0x7F80_0000 {
                        return Err(FormatError::NonFinite {
                            what,
                            index: i as u32,
                        });
                    }
                }
            }
            Precision::F16 => {
                for (i, c) in self.data.0.chunks_exact(2).enumerate() {
                    let bits = u16::from_le_bytes([c[0], c[1]]);
                    if bits & 0x7C00 == 0x7C00 {
                        return Err(FormatError::NonFinite {
                            what,
                            index: i as u32,
                        });
                    }
                }
            }
            Precision::I8 => {
                for r in 0..self.rows as usize {
                    let s = f32_at(self.scales.0, r);
                    if !s.is_finite() || s < 0.0 {
                        return Err(FormatError::NonFinite {
                            what,
                            index: r as u32,
                        });
                    }
                }
            }
        }
        Ok(())
    }

    /// Checks the shape is `[rows, cols]`, then [`Tensor::validate`].
    pub fn expect(&self, what: &'static str, rows: u32, cols: u32) -> Result<(), FormatError> {
        if self.rows != rows || self.cols != cols {
            return Err(FormatError::ShapeMismatch {
                what,
                expected: [rows, cols],
                got: [self.rows, self.cols],
            });
        }
        self.validate(what)
    }

    /// Scale of row `r` for int8 tensors (1.0 otherwise; 0.0 when out of range).
    #[inline]
    pub fn row_scale(&self, r: usize) -> f32 {
        match self.precision {
            Precision::I8 => f32_at(self.scales.0, r),
            _ => 1.0,
        }
    }

    /// Element `(r, c)` widened to f32; 0.0 when out of range (validated tensors never are).
    #[inline]
    pub fn get(&self, r: usize, c: usize) -> f32 {
        let i = r * self.cols as usize + c;
        let b = self.data.0;
        match self.precision {
            Precision::F32 => f32_at(b, i),
            Precision::F16 => match b.get(2 * i..2 * i + 2) {
                Some(s) => f16_bits_to_f32(u16::from_le_bytes([s[0], s[1]])),
                None => 0.0,
            },
            Precision::I8 => match b.get(i) {
                Some(&q) => q as i8 as f32 * self.row_scale(r),
                None => 0.0,
            },
        }
    }

    /// Copies row `r` widened to f32 into `out[..cols]`. Returns false (writing nothing) if
    /// `r` is out of range or `out` is too short.
    pub fn row_into(&self, r: usize, out: &mut [f32]) -> bool {
        let cols = self.cols as usize;
        if r >= self.rows as usize || out.len() < cols {
            return false;
        }
        for (c, o) in out[..cols].iter_mut().enumerate() {
            *o = self.get(r, c);
        }
        true
    }

    /// Int8 data of row `r` (as stored, unscaled); empty for other precisions or out of range.
    pub fn i8_row(&self, r: usize) -> &'a [u8] {
        let cols = self.cols as usize;
        match self.precision {
            Precision::I8 => self.data.0.get(r * cols..(r + 1) * cols).unwrap_or(&[]),
            _ => &[],
        }
    }
}

/// Exact IEEE binary16 → binary32 conversion without tables or branches on the value path
/// (vectorises; identical to `half::f16::to_f32` for every input, checked in tests).
#[inline(always)]
pub fn f16_bits_to_f32(h: u16) -> f32 {
    let h = h as u32;
    let sign = (h & 0x8000) << 16;
    let em = h & 0x7FFF;
    // Shifting exponent+mantissa into f32 position and scaling by 2^112 rebases the
    // exponent and turns f16 subnormals into the right f32 normals, exactly.
    let scaled = f32::from_bits(em << 13) * f32::from_bits(0x7780_0000);
    let bits = if em >= 0x7C00 {
        0x7F80_0000 | (em << 13)
    } else {
        scaled.to_bits()
    };
    f32::from_bits(bits | sign)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_conversion_is_exact_for_all_inputs() {
        for h in 0..=u16::MAX {
            let a = f16_bits_to_f32(h);
            let b = half::f16::from_bits(h).to_f32();
            if b.is_nan() {
                assert!(a.is_nan(), "{h:04x}");
            } else {
                assert_eq!(a.to_bits(), b.to_bits(), "{h:04x}");
            }
        }
    }
}
