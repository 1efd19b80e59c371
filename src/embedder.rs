//! The engine as an [`Embedder`] for the evaluation protocols: one planned engine per
//! batch size, created on first use, fed 1-channel BEV images (the first convolution's
//! weights are summed over the replicated channels at plan time).

use crate::eval::Embedder;
use crate::model::{Engine, EngineOptions, Model};
use std::collections::HashMap;
use std::sync::Mutex;

/// A [`Model`] behind the [`Embedder`] trait.
pub struct ModelEmbedder<'m> {
    model: &'m Model,
    options: EngineOptions,
    engines: Mutex<HashMap<usize, Engine>>,
}

impl<'m> ModelEmbedder<'m> {
    /// Embeds with `options` (input size, threads, ISA cap, precision); the batch size
    /// and channel count are set per call.
    pub fn new(model: &'m Model, options: EngineOptions) -> Self {
        ModelEmbedder {
            model,
            options,
            engines: Mutex::new(HashMap::new()),
        }
    }
}

impl Embedder for ModelEmbedder<'_> {
    fn dim(&self) -> usize {
        self.model.descriptor_dim()
    }

    fn embed_batch(
        &self,
        images: &[f32],
        n: usize,
        h: usize,
        w: usize,
    ) -> Result<Vec<f32>, String> {
        if (h, w) != (self.options.height, self.options.width) {
            return Err(format!(
                "embedder planned for {}x{}, got {h}x{w}",
                self.options.height, self.options.width
            ));
        }
        let mut engines = self
            .engines
            .lock()
            .map_err(|_| "embedder lock poisoned".to_string())?;
        let engine = match engines.entry(n) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(v) => {
                let opts = EngineOptions {
                    batch: n,
                    in_channels: 1,
                    keep_taps: false,
                    ..self.options
                };
                v.insert(Engine::new(self.model, opts).map_err(|e| e.message)?)
            }
        };
        engine.embed(images).map(|d| d.l2).map_err(|e| e.message)
    }

    fn input_size(&self) -> (usize, usize) {
        (self.options.height, self.options.width)
    }
}
