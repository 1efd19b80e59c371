//! The one error type of this crate: what went wrong, in which file, in which tensor.

use std::fmt;

use crate::Dtype;

/// An error reading, validating or writing a weight file.
///
/// It always carries the file's display name (the path, or the name given to
/// [`WeightFile::from_bytes`](crate::WeightFile::from_bytes)) and, where the problem belongs to
/// one tensor, that tensor's name as written in the file. `Display` renders one line, e.g.
/// `models/x.safetensors: tensor "conv1.weight": shape [8, 3, 3, 3] expected [8, 3, 7, 7]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WeightError {
    /// Display name of the file (empty only for errors from a bare [`TensorView`](crate::TensorView)
    /// that knows no file; see [`WeightError::in_file`]).
    pub file: String,
    /// The tensor concerned, if any (its full key as stored in the file).
    pub tensor: Option<String>,
    /// What went wrong.
    pub kind: WeightErrorKind,
}

/// What went wrong; see [`WeightError`] for the where.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WeightErrorKind {
    /// The file could not be opened, mapped or written.
    Io {
        /// The `std::io::ErrorKind` of the underlying error.
        kind: std::io::ErrorKind,
        /// The underlying error's message.
        msg: String,
    },
    /// The file is shorter than the 8-byte header-length prefix.
    TooSmall {
        /// File length in bytes.
        len: usize,
    },
    /// The declared header length exceeds [`Limits::max_header_bytes`](crate::Limits::max_header_bytes).
    HeaderTooLarge {
        /// Declared header length.
        header_len: u64,
        /// The limit in force.
        limit: usize,
    },
    /// The declared header length runs past the end of the file.
    HeaderBeyondFile {
        /// Declared header length.
        header_len: u64,
        /// File length in bytes.
        file_len: usize,
    },
    /// The header is not valid JSON, or a JSON value has the wrong type (e.g. a negative,
    /// fractional or overflowing number, a nested value where none belongs, a duplicate key).
    BadJson {
        /// Byte offset inside the header (0 = first byte after the 8-byte length prefix).
        offset: usize,
        /// What was expected or found.
        msg: String,
    },
    /// A tensor entry is structurally wrong: a missing, repeated or unknown field,
    /// `data_offsets` not of length 2 or with begin > end, a reserved name, ...
    BadEntry {
        /// What is wrong.
        msg: String,
    },
    /// The dtype string is not one of [`Dtype`]'s spellings.
    UnknownDtype(String),
    /// More tensors than [`Limits::max_tensors`](crate::Limits::max_tensors). Parsing stops at
    /// the first entry over the limit, so `count` is `limit + 1` for a header read from a file.
    TooManyTensors {
        /// Number of tensor entries seen when the limit was crossed.
        count: usize,
        /// The limit in force.
        limit: usize,
    },
    /// A shape has more dimensions than [`Limits::max_rank`](crate::Limits::max_rank).
    RankTooLarge {
        /// The shape's rank.
        rank: usize,
        /// The limit in force.
        limit: usize,
    },
    /// The element count, or element count times dtype size, does not fit in 64 bits.
    SizeOverflow,
    /// A tensor's data is larger than [`Limits::max_tensor_bytes`](crate::Limits::max_tensor_bytes).
    TensorTooLarge {
        /// Bytes the dtype and shape need.
        bytes: u64,
        /// The limit in force.
        limit: u64,
    },
    /// The `data_offsets` span differs from dtype size times element count (or, for a
    /// tensor being written or converted, the data buffer's length differs).
    LengthMismatch {
        /// Bytes the dtype and shape need.
        expected: u64,
        /// Bytes actually spanned / present.
        found: u64,
    },
    /// A tensor's data ends past the end of the data section (typically a truncated file).
    OffsetOutOfRange {
        /// End offset declared, relative to the start of the data section.
        end: u64,
        /// Length of the data section actually present.
        data_len: u64,
    },
    /// This tensor's bytes overlap those of tensor `other`. As in the `safetensors` crate,
    /// this includes a zero-size tensor whose offset lies strictly inside another tensor's
    /// data (one at a boundary is fine).
    Overlap {
        /// The other tensor's name.
        other: String,
    },
    /// Bytes `begin..end` of the data section belong to no tensor. The format requires the
    /// tensors to cover the data section contiguously, so gaps are rejected; the error names
    /// the tensor that follows the gap.
    Gap {
        /// First uncovered byte (relative to the data section).
        begin: u64,
        /// One past the last uncovered byte.
        end: u64,
    },
    /// Bytes after the end of the last tensor's data. Rejected: a safetensors file ends where
    /// its last tensor does, so trailing bytes mean a corrupt or mis-concatenated file.
    TrailingBytes {
        /// Where the last tensor's data ends (relative to the data section).
        data_end: u64,
        /// Length of the data section.
        data_len: u64,
    },
    /// The requested tensor is not in the file.
    Missing,
    /// The tensor's shape differs from the one the caller required.
    ShapeMismatch {
        /// The shape required.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// The tensor's dtype cannot be used as asked (e.g. an I64 tensor read as f32).
    WrongDtype {
        /// What was acceptable, e.g. `"F32, F16, BF16 or F64"`.
        expected: &'static str,
        /// The dtype in the file.
        found: Dtype,
    },
    /// A float tensor holds NaN or an infinity.
    NonFinite {
        /// Flat (row-major) index of the first non-finite element.
        index: usize,
    },
    /// A quantised-model file (`edgelpr_quant_format`) is inconsistent: an unsupported
    /// format version, a scale that is not finite and positive, a zero point out of range,
    /// a list in the metadata that does not match the tensors.
    BadQuant(String),
    /// Anything else (e.g. an error reported by the safetensors writer).
    Other(String),
}

impl WeightError {
    /// Builds an error for `file`, optionally about `tensor`.
    pub fn new(file: impl Into<String>, tensor: Option<&str>, kind: WeightErrorKind) -> Self {
        WeightError {
            file: file.into(),
            tensor: tensor.map(str::to_owned),
            kind,
        }
    }

    /// Sets the file name if it is still empty (errors from a bare
    /// [`TensorView`](crate::TensorView) know no file); returns `self` for chaining.
    pub fn in_file(mut self, file: &str) -> Self {
        if self.file.is_empty() {
            self.file = file.to_owned();
        }
        self
    }

    pub(crate) fn io(file: &str, e: &std::io::Error) -> Self {
        WeightError::new(
            file,
            None,
            WeightErrorKind::Io {
                kind: e.kind(),
                msg: e.to_string(),
            },
        )
    }
}

impl fmt::Display for WeightError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut sep = "";
        if !self.file.is_empty() {
            f.write_str(&self.file)?;
            sep = ": ";
        }
        if let Some(t) = &self.tensor {
            write!(f, "{sep}tensor {t:?}")?;
            sep = ": ";
        }
        write!(f, "{sep}{}", self.kind)
    }
}

impl std::error::Error for WeightError {}

impl fmt::Display for WeightErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use WeightErrorKind as K;
        match self {
            K::Io { msg, .. } => write!(f, "I/O error: {msg}"),
            K::TooSmall { len } => write!(
                f,
                "file is {len} bytes, too small for a safetensors file (needs at least 8)"
            ),
            K::HeaderTooLarge { header_len, limit } => write!(
                f,
                "header length {header_len} exceeds the limit of {limit} bytes"
            ),
            K::HeaderBeyondFile {
                header_len,
                file_len,
            } => write!(
                f,
                "header length {header_len} runs past the end of the file ({file_len} bytes)"
            ),
            K::BadJson { offset, msg } => {
                write!(f, "malformed header JSON at header byte {offset}: {msg}")
            }
            K::BadEntry { msg } => write!(f, "bad header entry: {msg}"),
            K::UnknownDtype(s) => write!(f, "unknown dtype {s:?}"),
            K::TooManyTensors { count, limit } => write!(
                f,
                "too many tensors: at least {count}, the limit is {limit}"
            ),
            K::RankTooLarge { rank, limit } => {
                write!(f, "rank {rank} exceeds the limit of {limit}")
            }
            K::SizeOverflow => f.write_str("shape size overflows 64 bits"),
            K::TensorTooLarge { bytes, limit } => {
                write!(f, "tensor is {bytes} bytes, the limit is {limit}")
            }
            K::LengthMismatch { expected, found } => write!(
                f,
                "data is {found} bytes but dtype and shape need {expected}"
            ),
            K::OffsetOutOfRange { end, data_len } => write!(
                f,
                "data ends at byte {end} but the data section has only {data_len} bytes (truncated file?)"
            ),
            K::Overlap { other } => write!(f, "data overlaps that of tensor {other:?}"),
            K::Gap { begin, end } => write!(
                f,
                "data bytes {begin}..{end} before this tensor belong to no tensor"
            ),
            K::TrailingBytes { data_end, data_len } => write!(
                f,
                "{} trailing bytes after the last tensor (data ends at {data_end}, data section is {data_len} bytes)",
                data_len.saturating_sub(*data_end)
            ),
            K::Missing => f.write_str("tensor not found"),
            K::ShapeMismatch { expected, found } => {
                write!(f, "shape {found:?} expected {expected:?}")
            }
            K::WrongDtype { expected, found } => {
                write!(f, "dtype {found}, expected {expected}")
            }
            K::NonFinite { index } => write!(f, "non-finite value (NaN or inf) at element {index}"),
            K::BadQuant(s) => write!(f, "bad quantisation data: {s}"),
            K::Other(s) => f.write_str(s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_is_one_line_naming_file_and_tensor() {
        let e = WeightError::new(
            "models/x.safetensors",
            Some("conv1.weight"),
            WeightErrorKind::ShapeMismatch {
                expected: vec![8, 3, 7, 7],
                found: vec![8, 3, 3, 3],
            },
        );
        assert_eq!(
            e.to_string(),
            "models/x.safetensors: tensor \"conv1.weight\": shape [8, 3, 3, 3] expected [8, 3, 7, 7]"
        );
        let e = WeightError::new("", Some("a"), WeightErrorKind::Missing).in_file("f");
        assert_eq!(e.to_string(), "f: tensor \"a\": tensor not found");
        let e = WeightError::new("f", None, WeightErrorKind::TooSmall { len: 3 });
        assert!(!e.to_string().contains('\n'));
    }
}
