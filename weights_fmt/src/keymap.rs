//! [`KeyMap`]: torchvision `state_dict` keys with a wrapper prefix stripped, plus a record
//! of which keys a model builder consumed.

use std::collections::BTreeSet;
use std::sync::{Mutex, MutexGuard};

use crate::{TensorView, WeightError, WeightFile};

/// Prefix components that training wrappers add to every key: `DataParallel` (`module.`),
/// and the usual `backbone.` / `model.` attribute names.
const WRAPPER_PREFIXES: [&str; 3] = ["module.", "backbone.", "model."];

/// Keys ending with this are BatchNorm bookkeeping, never consumed by inference.
const IGNORED_SUFFIX: &str = "num_batches_tracked";

/// A view of a [`WeightFile`] addressed by torchvision key names without wrapper prefix.
///
/// `KeyMap::new` detects one common prefix made of `module.`, `backbone.` and `model.`
/// components (possibly repeated, e.g. `module.backbone.`) shared by **all** tensor keys and
/// strips it; if the keys do not all share it, nothing is stripped. Every method takes keys
/// without the prefix. The record of used keys is behind a `Mutex`, so a `KeyMap` is `Sync`.
#[derive(Debug)]
pub struct KeyMap<'a> {
    file: &'a WeightFile,
    prefix: String,
    used: Mutex<BTreeSet<String>>,
}

impl<'a> KeyMap<'a> {
    /// Builds the map, detecting the common wrapper prefix of all keys of `file`.
    pub fn new(file: &'a WeightFile) -> KeyMap<'a> {
        let mut prefix = String::new();
        if !file.is_empty() {
            'outer: loop {
                for comp in WRAPPER_PREFIXES {
                    let cand = format!("{prefix}{comp}");
                    // Each key must keep a non-empty remainder after stripping.
                    if file
                        .names()
                        .all(|k| k.len() > cand.len() && k.starts_with(&cand))
                    {
                        prefix = cand;
                        continue 'outer;
                    }
                }
                break;
            }
        }
        KeyMap {
            file,
            prefix,
            used: Mutex::new(BTreeSet::new()),
        }
    }

    /// The stripped prefix (`""` if none), e.g. `"module."`.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The underlying file.
    pub fn file(&self) -> &'a WeightFile {
        self.file
    }

    /// The full key stored in the file for `key`.
    pub fn full_key(&self, key: &str) -> String {
        format!("{}{key}", self.prefix)
    }

    /// The tensor for `key` (without prefix), if present.
    pub fn get(&self, key: &str) -> Option<TensorView<'a>> {
        self.file.get(&self.full_key(key))
    }

    /// Like [`WeightFile::f32_tensor`] with the prefix applied (errors show the full key).
    /// On success the key is also [marked used](Self::mark_used).
    pub fn f32_tensor(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>, WeightError> {
        let v = self.file.f32_tensor(&self.full_key(key), shape)?;
        self.mark_used(key);
        Ok(v)
    }

    /// The shape of the tensor for `key`, if present.
    pub fn shape(&self, key: &str) -> Option<&'a [usize]> {
        self.get(key).map(|t| t.shape)
    }

    /// Whether a tensor for `key` is present.
    pub fn contains(&self, key: &str) -> bool {
        self.get(key).is_some()
    }

    /// Records that the builder consumed `key` (without prefix).
    pub fn mark_used(&self, key: &str) {
        self.lock().insert(key.to_owned());
    }

    /// Keys (without prefix, sorted) present in the file but never marked used, ignoring
    /// `num_batches_tracked` keys. A builder reports these to catch silently ignored weights.
    pub fn unused(&self) -> Vec<String> {
        let used = self.lock();
        let mut out: Vec<String> = self
            .file
            .names()
            .filter_map(|k| k.strip_prefix(self.prefix.as_str()))
            .filter(|k| !k.ends_with(IGNORED_SUFFIX) && !used.contains(*k))
            .map(str::to_owned)
            .collect();
        out.sort();
        out
    }

    fn lock(&self) -> MutexGuard<'_, BTreeSet<String>> {
        // A poisoned set is still a valid set: keep going rather than panic.
        match self.used.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        }
    }
}
