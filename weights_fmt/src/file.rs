//! [`WeightFile`]: a validated safetensors file, memory-mapped or in memory, and
//! [`TensorView`]: a borrowed view of one of its tensors.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::Path;

use crate::header::{self, Entry, Fail};
use crate::{Dtype, Limits, WeightError, WeightErrorKind};

/// Dtypes [`TensorView::to_f32_vec`] converts.
const FLOAT_DTYPES: &str = "F32, F16, BF16 or F64";

/// A borrowed view of one tensor of a [`WeightFile`].
///
/// `data` is the raw little-endian bytes, **not aligned** to the element size (safetensors
/// does not align data and a memory map starts wherever the header ends); read it with
/// `from_le_bytes` on chunks, or use [`TensorView::to_f32_vec`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TensorView<'a> {
    /// The tensor's full key as stored in the file.
    pub name: &'a str,
    /// Element type.
    pub dtype: Dtype,
    /// Shape, outermost dimension first (row-major / C order). Empty for a scalar.
    pub shape: &'a [usize],
    /// The tensor's bytes: exactly `numel() * dtype.size()` for a view from a [`WeightFile`].
    pub data: &'a [u8],
}

impl TensorView<'_> {
    /// Number of elements (product of the shape; 1 for a scalar). Saturates at `usize::MAX`
    /// for a hand-made view whose shape overflows; views from a [`WeightFile`] never do.
    pub fn numel(&self) -> usize {
        self.shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .unwrap_or(usize::MAX)
    }

    /// Converts F32/F16/BF16 (and F64, rounded) data to `f32`, reading unaligned little-endian
    /// bytes. Other dtypes give `Err(WrongDtype)`; data whose length does not match the shape
    /// gives `Err(LengthMismatch)`. The error names the tensor; its `file` is empty (a view
    /// does not know its file; [`WeightFile::f32_tensor`] fills it, or use
    /// [`WeightError::in_file`]).
    pub fn to_f32_vec(&self) -> Result<Vec<f32>, WeightError> {
        let err = |kind| Err(WeightError::new("", Some(self.name), kind));
        if !self.dtype.is_float() {
            return err(WeightErrorKind::WrongDtype {
                expected: FLOAT_DTYPES,
                found: self.dtype,
            });
        }
        let expected = (self.numel() as u64).saturating_mul(self.dtype.size() as u64);
        if expected != self.data.len() as u64 {
            return err(WeightErrorKind::LengthMismatch {
                expected,
                found: self.data.len() as u64,
            });
        }
        let d = self.data;
        Ok(match self.dtype {
            Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Dtype::F16 => d
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::BF16 => d
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::F64 => d
                .chunks_exact(8)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    f64::from_le_bytes(b) as f32
                })
                .collect(),
            _ => Vec::new(), // unreachable: checked by is_float above
        })
    }

    /// Index of the first NaN/inf element of a float tensor; `None` if all are finite or the
    /// dtype is not a float.
    fn first_non_finite(&self) -> Option<usize> {
        let d = self.data;
        match self.dtype {
            Dtype::F32 => d
                .chunks_exact(4)
                .position(|c| !f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite()),
            Dtype::F16 => d
                .chunks_exact(2)
                .position(|c| !half::f16::from_le_bytes([c[0], c[1]]).is_finite()),
            Dtype::BF16 => d
                .chunks_exact(2)
                .position(|c| !half::bf16::from_le_bytes([c[0], c[1]]).is_finite()),
            Dtype::F64 => d.chunks_exact(8).position(|c| {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                !f64::from_le_bytes(b).is_finite()
            }),
            _ => None,
        }
    }
}

/// The bytes behind a [`WeightFile`].
enum Storage {
    Mmap(memmap2::Mmap),
    Bytes(Vec<u8>),
}

impl Storage {
    fn bytes(&self) -> &[u8] {
        match self {
            Storage::Mmap(m) => m,
            Storage::Bytes(v) => v,
        }
    }
}

/// The validated layout of a file: what the header says, checked against the bytes.
struct Layout {
    data_start: usize,
    /// Sorted by data offset.
    entries: Vec<Entry>,
    index: HashMap<String, usize>,
    metadata: BTreeMap<String, String>,
}

/// A validated safetensors file.
///
/// Construction checks everything (see the crate docs and [`WeightErrorKind`]): afterwards
/// every tensor's bytes lie inside the data section, tensors do not overlap and cover the data
/// section exactly, and lookups cannot fail except for a missing name. It owns either a
/// memory map or a byte vector, and is `Send + Sync`.
pub struct WeightFile {
    name: String,
    storage: Storage,
    layout: Layout,
}

impl std::fmt::Debug for WeightFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightFile")
            .field("name", &self.name)
            .field("tensors", &self.layout.entries.len())
            .field("metadata", &self.layout.metadata)
            .finish()
    }
}

impl WeightFile {
    /// Memory-maps and validates the file at `path` with [`Limits::default`].
    ///
    /// The map is read-only. As with any memory map, the file must not be modified or
    /// truncated by another process while the `WeightFile` lives (that is the one thing
    /// validation cannot guard against).
    pub fn open(path: impl AsRef<Path>) -> Result<WeightFile, WeightError> {
        Self::open_with_limits(path, &Limits::default())
    }

    /// Memory-maps and validates the file at `path` with the given limits.
    pub fn open_with_limits(
        path: impl AsRef<Path>,
        limits: &Limits,
    ) -> Result<WeightFile, WeightError> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let file = File::open(path).map_err(|e| WeightError::io(&name, &e))?;
        let meta = file.metadata().map_err(|e| WeightError::io(&name, &e))?;
        if meta.len() < 8 {
            return Err(WeightError::new(
                &name,
                None,
                WeightErrorKind::TooSmall {
                    len: meta.len() as usize,
                },
            ));
        }
        // SAFETY: the map is read-only and every byte is validated before use; the documented
        // requirement is that the file is not modified while mapped.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| WeightError::io(&name, &e))?;
        let layout = validate(&name, &mmap, limits)?;
        Ok(WeightFile {
            name,
            storage: Storage::Mmap(mmap),
            layout,
        })
    }

    /// Validates an in-memory file with [`Limits::default`]; `display_name` is used in errors.
    pub fn from_bytes(display_name: &str, bytes: Vec<u8>) -> Result<WeightFile, WeightError> {
        Self::from_bytes_with_limits(display_name, bytes, &Limits::default())
    }

    /// Validates an in-memory file with the given limits; `display_name` is used in errors.
    pub fn from_bytes_with_limits(
        display_name: &str,
        bytes: Vec<u8>,
        limits: &Limits,
    ) -> Result<WeightFile, WeightError> {
        let layout = validate(display_name, &bytes, limits)?;
        Ok(WeightFile {
            name: display_name.to_owned(),
            storage: Storage::Bytes(bytes),
            layout,
        })
    }

    /// The path or display name used in errors.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The header's `__metadata__` (empty if absent).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.layout.metadata
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.layout.entries.len()
    }

    /// Whether the file holds no tensor.
    pub fn is_empty(&self) -> bool {
        self.layout.entries.is_empty()
    }

    /// Tensor names in file (data offset) order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.layout.entries.iter().map(|e| e.name.as_str())
    }

    /// All tensors in file (data offset) order.
    pub fn tensors(&self) -> impl Iterator<Item = TensorView<'_>> {
        self.layout.entries.iter().map(|e| self.view(e))
    }

    /// The tensor called `name` (full key), if present.
    pub fn get(&self, name: &str) -> Option<TensorView<'_>> {
        let &i = self.layout.index.get(name)?;
        self.layout.entries.get(i).map(|e| self.view(e))
    }

    /// Like [`get`](Self::get), but a missing tensor is an error naming file and tensor.
    pub fn tensor(&self, name: &str) -> Result<TensorView<'_>, WeightError> {
        self.get(name)
            .ok_or_else(|| WeightError::new(&self.name, Some(name), WeightErrorKind::Missing))
    }

    /// The tensor called `name`, required to have exactly `shape`, converted to `f32`
    /// (F32, F16, BF16 and F64 accepted). Errors (`Missing`, `ShapeMismatch`, `WrongDtype`)
    /// name the file, the tensor and, for shapes, expected and found.
    pub fn f32_tensor(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, WeightError> {
        let t = self.tensor(name)?;
        if t.shape != shape {
            return Err(WeightError::new(
                &self.name,
                Some(name),
                WeightErrorKind::ShapeMismatch {
                    expected: shape.to_vec(),
                    found: t.shape.to_vec(),
                },
            ));
        }
        t.to_f32_vec().map_err(|e| e.in_file(&self.name))
    }

    /// Checks every float tensor (F32, F16, BF16, F64) for NaN and infinities; the first one
    /// found, in file order, is reported as `Err(NonFinite { index })` naming the tensor.
    pub fn check_finite(&self) -> Result<(), WeightError> {
        for t in self.tensors() {
            if let Some(index) = t.first_non_finite() {
                return Err(WeightError::new(
                    &self.name,
                    Some(t.name),
                    WeightErrorKind::NonFinite { index },
                ));
            }
        }
        Ok(())
    }

    fn view<'a>(&'a self, e: &'a Entry) -> TensorView<'a> {
        let bytes = self.storage.bytes();
        let start = self.layout.data_start;
        // Validated at construction; `get` keeps this panic-free regardless.
        let data = bytes
            .get(start.saturating_add(e.begin)..start.saturating_add(e.end))
            .unwrap_or(&[]);
        TensorView {
            name: &e.name,
            dtype: e.dtype,
            shape: &e.shape,
            data,
        }
    }
}

/// Validates `bytes` as a whole safetensors file, in the documented order.
fn validate(name: &str, bytes: &[u8], limits: &Limits) -> Result<Layout, WeightError> {
    let err = |tensor: Option<&str>, kind| Err(WeightError::new(name, tensor, kind));
    let len = bytes.len();
    let Some(prefix) = bytes.get(..8) else {
        return err(None, WeightErrorKind::TooSmall { len });
    };
    let mut n = [0u8; 8];
    n.copy_from_slice(prefix);
    let header_len = u64::from_le_bytes(n);
    if header_len > limits.max_header_bytes as u64 {
        return err(
            None,
            WeightErrorKind::HeaderTooLarge {
                header_len,
                limit: limits.max_header_bytes,
            },
        );
    }
    if header_len > (len - 8) as u64 {
        return err(
            None,
            WeightErrorKind::HeaderBeyondFile {
                header_len,
                file_len: len,
            },
        );
    }
    let data_start = 8 + header_len as usize;
    let header_bytes = &bytes[8..data_start];
    let data_len = len - data_start;

    let header =
        header::parse(header_bytes, limits, data_len).map_err(|Fail { tensor, kind }| {
            WeightError {
                file: name.to_owned(),
                tensor,
                kind,
            }
        })?;

    let mut entries = header.entries;
    entries.sort_by_key(|e| (e.begin, e.end));
    // Coverage: contiguous from 0 to data_len, no overlap, no gap.
    let mut cursor = 0usize;
    let mut last: Option<&str> = None;
    for e in &entries {
        if e.begin < cursor {
            return err(
                Some(&e.name),
                WeightErrorKind::Overlap {
                    other: last.unwrap_or_default().to_owned(),
                },
            );
        }
        if e.begin > cursor {
            return err(
                Some(&e.name),
                WeightErrorKind::Gap {
                    begin: cursor as u64,
                    end: e.begin as u64,
                },
            );
        }
        if e.end > cursor || last.is_none() {
            cursor = e.end;
            last = Some(&e.name);
        }
    }
    if cursor != data_len {
        return err(
            None,
            WeightErrorKind::TrailingBytes {
                data_end: cursor as u64,
                data_len: data_len as u64,
            },
        );
    }
    let index = entries
        .iter()
        .enumerate()
        .map(|(i, e)| (e.name.clone(), i))
        .collect();
    Ok(Layout {
        data_start,
        entries,
        index,
        metadata: header.metadata,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn _assert_send_sync() {
        fn f<T: Send + Sync>() {}
        f::<WeightFile>();
        f::<TensorView<'_>>();
    }
}
