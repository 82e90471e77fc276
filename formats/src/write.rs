//! Writing model files (feature `std`): owned tensors, quantizers and name tables. Build
//! [`OwnedTensor`]s, borrow them into a [`crate::Model`] with [`OwnedTensor::view`], then
//! call [`crate::Model::encode`].

use crate::{Bytes, FormatError, Precision, Tensor, MAX_NAME_LEN};
use std::vec::Vec;

/// A tensor that owns its bytes (the writer's side of [`Tensor`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OwnedTensor {
    /// Storage precision.
    pub precision: Precision,
    /// Rows.
    pub rows: u32,
    /// Columns.
    pub cols: u32,
    /// Little-endian elements.
    pub data: Vec<u8>,
    /// Little-endian f32 row scales (int8 only).
    pub scales: Vec<u8>,
}

impl OwnedTensor {
    /// Encodes row-major `values` (`rows * cols` of them) at `precision`. Int8 is symmetric
    /// per row: `scale = max|x| / 127`, `q = round(x / scale)`. Fails on a length mismatch
    /// or a value that is not finite at the target precision (e.g. > 65504 in f16).
    pub fn from_f32(
        rows: u32,
        cols: u32,
        values: &[f32],
        precision: Precision,
    ) -> Result<Self, FormatError> {
        let n = rows as u64 * cols as u64;
        if values.len() as u64 != n {
            return Err(FormatError::DataLength {
                what: "input values",
                expected: n,
                got: values.len() as u64,
            });
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(FormatError::NonFinite {
                what: "input values",
                index: i as u32,
            });
        }
        let mut t = OwnedTensor {
            precision,
            rows,
            cols,
            data: Vec::with_capacity((n * precision.elem_bytes()) as usize),
            scales: Vec::new(),
        };
        match precision {
            Precision::F32 => {
                for v in values {
                    t.data.extend_from_slice(&v.to_le_bytes());
                }
            }
            Precision::F16 => {
                for (i, v) in values.iter().enumerate() {
                    let h = half::f16::from_f32(*v);
                    if !h.is_finite() {
                        return Err(FormatError::NonFinite {
                            what: "input values (f16 overflow)",
                            index: i as u32,
                        });
                    }
                    t.data.extend_from_slice(&h.to_bits().to_le_bytes());
                }
            }
            Precision::I8 => {
                for row in values.chunks(cols.max(1) as usize).take(rows as usize) {
                    let amax = row.iter().fold(0f32, |m, v| m.max(v.abs()));
                    let scale = amax / 127.0;
                    let inv = if scale > 0.0 { 1.0 / scale } else { 0.0 };
                    for v in row {
                        let q = (v * inv).round().clamp(-127.0, 127.0) as i8;
                        t.data.push(q as u8);
                    }
                    t.scales.extend_from_slice(&scale.to_le_bytes());
                }
            }
        }
        Ok(t)
    }

    /// A `[1, n]` f32 vector.
    pub fn vector(values: &[f32]) -> Result<Self, FormatError> {
        Self::from_f32(1, values.len() as u32, values, Precision::F32)
    }

    /// Borrows the tensor for a [`crate::Model`].
    pub fn view(&self) -> Tensor<'_> {
        Tensor {
            precision: self.precision,
            rows: self.rows,
            cols: self.cols,
            data: Bytes(&self.data),
            scales: Bytes(&self.scales),
        }
    }
}

/// All elements of `t` widened to f32, row-major.
pub fn to_f32(t: &Tensor<'_>) -> Vec<f32> {
    let (rows, cols) = (t.rows as usize, t.cols as usize);
    let mut out = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        for c in 0..cols {
            out.push(t.get(r, c));
        }
    }
    out
}

/// Encodes a name table for [`crate::Vocab::names`]: each name as a u8 length and UTF-8.
/// Names must be 1..=255 bytes.
pub fn encode_names<S: AsRef<str>>(names: &[S]) -> Result<Vec<u8>, FormatError> {
    let mut out = Vec::new();
    for n in names {
        let b = n.as_ref().as_bytes();
        if b.is_empty() || b.len() > MAX_NAME_LEN {
            return Err(FormatError::BadNames { what: "name table" });
        }
        out.push(b.len() as u8);
        out.extend_from_slice(b);
    }
    Ok(out)
}
