//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// The shared reference fixtures, if present: `$EDGELPR_FIXTURES`, else `shared/fixtures`
/// beside the workspace, else `/work/shared/fixtures`.
pub fn shared_fixtures() -> Option<PathBuf> {
    let mut cands = Vec::new();
    if let Some(p) = std::env::var_os("EDGELPR_FIXTURES") {
        cands.push(PathBuf::from(p));
    }
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    cands.push(manifest.join("../../shared/fixtures"));
    cands.push(PathBuf::from("/work/shared/fixtures"));
    cands.into_iter().find(|p| p.join("index.json").is_file())
}

/// The tiny fixtures committed in the repository.
pub fn repo_fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

/// A raw safetensors file: 8-byte LE header length, header, data.
pub fn raw(header: &str, data: &[u8]) -> Vec<u8> {
    let mut v = (header.len() as u64).to_le_bytes().to_vec();
    v.extend_from_slice(header.as_bytes());
    v.extend_from_slice(data);
    v
}

/// A unique path in the temp dir.
pub fn temp_path(tag: &str) -> PathBuf {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    std::env::temp_dir().join(format!(
        "edgelpr-weights-{}-{}-{tag}.safetensors",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ))
}
