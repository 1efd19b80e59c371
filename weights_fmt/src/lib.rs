//! `edgelpr-weights`: validated, zero-copy access to safetensors weight files for EdgeLPR.
//!
//! # What this crate promises
//! - **It knows files, nothing else.** It reads and writes safetensors files (as written by
//!   PyTorch's `save_file(model.state_dict())`), maps torchvision key names, and converts
//!   tensor data to `f32`. It never sees SIMD kernels or model graphs: those layers depend on
//!   it, never the other way round.
//! - **It trusts nothing in a file.** Every length, offset, shape and string in a header is
//!   checked before it is used; header size, tensor count, rank and tensor size are bounded by
//!   [`Limits`] before anything is allocated for them; the header is parsed by a small strict,
//!   linear-time, non-recursive JSON parser. Reading never panics and uses no `unsafe` beyond
//!   the memory map itself (see [`WeightFile::open`]).
//! - **Errors say where.** Every [`WeightError`] names the file and, where there is one, the
//!   tensor, and renders as one line.
//!
//! Tensor data is exposed as unaligned little-endian bytes ([`TensorView::data`]); use
//! [`TensorView::to_f32_vec`] or [`WeightFile::f32_tensor`] for `f32` values.
//!
//! # Example
//! ```
//! use std::collections::BTreeMap;
//! use edgelpr_weights::{serialize_safetensors, KeyMap, OwnedTensor, WeightErrorKind, WeightFile};
//!
//! let t = OwnedTensor::from_f32("module.fc.bias", vec![2], &[0.5, -1.0]);
//! let bytes = serialize_safetensors(&[t], &BTreeMap::new())?;
//! let file = WeightFile::from_bytes("demo.safetensors", bytes)?;
//! let keys = KeyMap::new(&file);
//! assert_eq!(keys.prefix(), "module.");
//! assert_eq!(keys.f32_tensor("fc.bias", &[2])?, vec![0.5, -1.0]);
//! let err = keys.f32_tensor("fc.bias", &[3]).unwrap_err();
//! assert!(matches!(err.kind, WeightErrorKind::ShapeMismatch { .. }));
//! assert_eq!(
//!     err.to_string(),
//!     r#"demo.safetensors: tensor "module.fc.bias": shape [2] expected [3]"#
//! );
//! # Ok::<(), edgelpr_weights::WeightError>(())
//! ```

#![deny(missing_docs)]

mod dtype;
mod error;
mod file;
mod header;
mod keymap;
mod limits;
pub mod quant_format;
mod writer;

pub use dtype::Dtype;
pub use error::{WeightError, WeightErrorKind};
pub use file::{TensorView, WeightFile};
pub use keymap::KeyMap;
pub use limits::Limits;
pub use writer::{serialize_safetensors, write_safetensors, OwnedTensor};
