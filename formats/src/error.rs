use crate::Version;
use core::fmt;

/// Why a model file was rejected (or could not be written).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum FormatError {
    /// The input ends before the header or payload does.
    Truncated {
        /// Bytes the header says the file has (or the header length).
        needed: u64,
        /// Bytes present.
        got: u64,
    },
    /// The first four bytes are not `b"GALA"`.
    BadMagic([u8; 4]),
    /// A major version other than ours, or a newer minor.
    UnsupportedVersion {
        /// Version in the file.
        file: Version,
        /// Version of this reader.
        reader: Version,
    },
    /// The header's payload length exceeds [`crate::MAX_PAYLOAD_LEN`].
    PayloadTooLarge {
        /// Length in the header.
        len: u32,
        /// The cap.
        max: u32,
    },
    /// Bytes after the payload (in the file or after the postcard value).
    TrailingBytes {
        /// How many.
        count: u64,
    },
    /// The payload's CRC-32 differs from the header's.
    CrcMismatch {
        /// CRC in the header.
        stored: u32,
        /// CRC of the bytes present.
        computed: u32,
    },
    /// The postcard payload does not decode into the model layout.
    Malformed(&'static str),
    /// A dimension is zero or above its cap.
    DimOutOfRange {
        /// Which dimension.
        what: &'static str,
        /// Its value.
        value: u32,
        /// The largest accepted value.
        max: u32,
    },
    /// A tensor's shape disagrees with the dims.
    ShapeMismatch {
        /// Which tensor.
        what: &'static str,
        /// Expected `[rows, cols]`.
        expected: [u32; 2],
        /// Found `[rows, cols]`.
        got: [u32; 2],
    },
    /// A tensor's byte length disagrees with its shape and precision.
    DataLength {
        /// Which tensor.
        what: &'static str,
        /// Expected bytes.
        expected: u64,
        /// Found bytes.
        got: u64,
    },
    /// A NaN or infinity in a tensor (or a negative int8 row scale).
    NonFinite {
        /// Which tensor.
        what: &'static str,
        /// Element (or row, for scales) index.
        index: u32,
    },
    /// A name table is malformed (bad length prefix, bad UTF-8, empty or over-long name,
    /// count disagrees with the vectors).
    BadNames {
        /// Which table.
        what: &'static str,
    },
    /// A metadata string is longer than [`crate::MAX_META_LEN`].
    MetaTooLong,
    /// A constraint between parts of the model is violated (explained in the text).
    Inconsistent(&'static str),
}

impl fmt::Display for FormatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use FormatError::*;
        match *self {
            Truncated { needed, got } => {
                write!(f, "truncated model file: needs {needed} bytes, has {got}")
            }
            BadMagic(m) => write!(
                f,
                "not a GALA model file (magic {m:02x?}, expected \"GALA\")"
            ),
            UnsupportedVersion { file, reader } => write!(
                f,
                "unsupported model file version {file} (this reader reads {}.0 to {reader})",
                reader.major
            ),
            PayloadTooLarge { len, max } => {
                write!(f, "model payload of {len} bytes exceeds the limit of {max}")
            }
            TrailingBytes { count } => write!(f, "{count} unexpected bytes after the payload"),
            CrcMismatch { stored, computed } => write!(
                f,
                "CRC mismatch: header says {stored:08x}, payload has {computed:08x} (file corrupt)"
            ),
            Malformed(why) => write!(f, "malformed payload: {why}"),
            DimOutOfRange { what, value, max } => {
                write!(f, "{what} = {value} is out of range 1..={max}")
            }
            ShapeMismatch {
                what,
                expected,
                got,
            } => write!(f, "tensor {what} has shape {got:?}, expected {expected:?}"),
            DataLength {
                what,
                expected,
                got,
            } => write!(f, "tensor {what} has {got} bytes, expected {expected}"),
            NonFinite { what, index } => {
                write!(f, "tensor {what} has a non-finite value at {index}")
            }
            BadNames { what } => write!(f, "malformed name table in {what}"),
            MetaTooLong => write!(f, "metadata string too long"),
            Inconsistent(why) => write!(f, "inconsistent model: {why}"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for FormatError {}
