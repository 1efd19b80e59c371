//! Resource limits applied while reading a file, before anything is allocated for it.

/// Limits applied while reading a safetensors file. Every field is public so a caller can
/// tighten (a fuzzer) or loosen (a huge model) them; [`Limits::default`] documents the defaults.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Largest accepted JSON header, in bytes. Default 16 MiB.
    pub max_header_bytes: usize,
    /// Largest accepted number of tensors (the `__metadata__` entry does not count).
    /// Default 100 000.
    pub max_tensors: usize,
    /// Largest accepted tensor rank (number of dimensions). Default 8.
    pub max_rank: usize,
    /// Largest accepted size of a single tensor's data, in bytes. Default 4 GiB.
    pub max_tensor_bytes: u64,
}

impl Limits {
    /// Default header limit: 16 MiB.
    pub const DEFAULT_MAX_HEADER_BYTES: usize = 16 << 20;
    /// Default tensor-count limit: 100 000.
    pub const DEFAULT_MAX_TENSORS: usize = 100_000;
    /// Default rank limit: 8.
    pub const DEFAULT_MAX_RANK: usize = 8;
    /// Default per-tensor size limit: 4 GiB.
    pub const DEFAULT_MAX_TENSOR_BYTES: u64 = 4 << 30;
}

impl Default for Limits {
    /// 16 MiB header, 100 000 tensors, rank 8, 4 GiB per tensor.
    fn default() -> Self {
        Limits {
            max_header_bytes: Self::DEFAULT_MAX_HEADER_BYTES,
            max_tensors: Self::DEFAULT_MAX_TENSORS,
            max_rank: Self::DEFAULT_MAX_RANK,
            max_tensor_bytes: Self::DEFAULT_MAX_TENSOR_BYTES,
        }
    }
}
