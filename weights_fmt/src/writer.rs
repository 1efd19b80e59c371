//! The writer: owned tensors to a safetensors file, via the `safetensors` crate's serializer
//! after our own validation.

use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use crate::{Dtype, WeightError, WeightErrorKind};

/// A tensor to write: name, dtype, shape and little-endian bytes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OwnedTensor {
    /// Full key, e.g. `"conv1.weight"`.
    pub name: String,
    /// Element type of `data`.
    pub dtype: Dtype,
    /// Shape, outermost first.
    pub shape: Vec<usize>,
    /// Little-endian bytes; must be exactly `product(shape) * dtype.size()` long.
    pub data: Vec<u8>,
}

impl OwnedTensor {
    /// An F32 tensor from values (written little-endian). The caller keeps
    /// `values.len() == product(shape)`; the writer checks it.
    pub fn from_f32(name: impl Into<String>, shape: Vec<usize>, values: &[f32]) -> OwnedTensor {
        OwnedTensor {
            name: name.into(),
            dtype: Dtype::F32,
            shape,
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// A tensor from raw little-endian bytes.
    pub fn new(name: impl Into<String>, dtype: Dtype, shape: Vec<usize>, data: Vec<u8>) -> Self {
        OwnedTensor {
            name: name.into(),
            dtype,
            shape,
            data,
        }
    }
}

/// Adapter to the `safetensors` crate's `View`.
struct StView<'a>(&'a OwnedTensor);

impl safetensors::View for StView<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        self.0.dtype.to_safetensors()
    }
    fn shape(&self) -> &[usize] {
        &self.0.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.0.data)
    }
    fn data_len(&self) -> usize {
        self.0.data.len()
    }
}

/// Named views plus the metadata map, ready for `safetensors::serialize`.
type Prepared<'a> = (Vec<(&'a str, StView<'a>)>, Option<HashMap<String, String>>);

/// Checks names are unique and not reserved, and each data length matches dtype and shape.
fn prepare<'a>(
    file: &str,
    tensors: &'a [OwnedTensor],
    metadata: &BTreeMap<String, String>,
) -> Result<Prepared<'a>, WeightError> {
    let mut names = BTreeSet::new();
    for t in tensors {
        let err = |kind| Err(WeightError::new(file, Some(&t.name), kind));
        if t.name == "__metadata__" {
            return err(WeightErrorKind::BadEntry {
                msg: "\"__metadata__\" is reserved".into(),
            });
        }
        if !names.insert(t.name.as_str()) {
            return err(WeightErrorKind::BadEntry {
                msg: "duplicate tensor name".into(),
            });
        }
        let expected = t
            .shape
            .iter()
            .try_fold(1u64, |a, &d| a.checked_mul(d as u64))
            .and_then(|n| n.checked_mul(t.dtype.size() as u64));
        let Some(expected) = expected else {
            return err(WeightErrorKind::SizeOverflow);
        };
        if expected != t.data.len() as u64 {
            return err(WeightErrorKind::LengthMismatch {
                expected,
                found: t.data.len() as u64,
            });
        }
    }
    let views = tensors
        .iter()
        .map(|t| (t.name.as_str(), StView(t)))
        .collect();
    let meta = (!metadata.is_empty()).then(|| {
        metadata
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    });
    Ok((views, meta))
}

fn st_err(file: &str, e: safetensors::SafeTensorError) -> WeightError {
    let kind = match e {
        safetensors::SafeTensorError::IoError(e) => WeightErrorKind::Io {
            kind: e.kind(),
            msg: e.to_string(),
        },
        e => WeightErrorKind::Other(format!("safetensors writer: {e}")),
    };
    WeightError::new(file, None, kind)
}

/// Writes `tensors` and `metadata` (stored as `__metadata__`, omitted when empty) to `path`
/// as a safetensors file. The file is written to a temporary sibling and renamed into place.
/// Tensor order in the file is the `safetensors` crate's (by dtype, then name).
pub fn write_safetensors(
    path: impl AsRef<Path>,
    tensors: &[OwnedTensor],
    metadata: &BTreeMap<String, String>,
) -> Result<(), WeightError> {
    let path = path.as_ref();
    let file = path.display().to_string();
    let (views, meta) = prepare(&file, tensors, metadata)?;
    safetensors::serialize_to_file(views, meta, path).map_err(|e| st_err(&file, e))
}

/// Serializes `tensors` and `metadata` to the bytes of a safetensors file (see
/// [`write_safetensors`]). Errors name the file `"<memory>"`.
pub fn serialize_safetensors(
    tensors: &[OwnedTensor],
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>, WeightError> {
    let file = "<memory>";
    let (views, meta) = prepare(file, tensors, metadata)?;
    safetensors::serialize(views, meta).map_err(|e| st_err(file, e))
}
