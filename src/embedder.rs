//! The engine as an [`Embedder`] for the evaluation protocols: one planned engine per
//! batch size, created on first use, fed 1-channel BEV images (the first convolution's
//! weights are summed over the replicated channels at plan time).

use crate::eval::Embedder;
use crate::model::{Engine, EngineOptions, Model};
use crate::Isa;
use std::collections::HashMap;
use std::sync::Mutex;

/// A [`Model`] behind the [`Embedder`] trait.
pub struct ModelEmbedder<'m> {
    model: &'m Model,
    size: (usize, usize),
    threads: usize,
    isa: Option<Isa>,
    engines: Mutex<HashMap<usize, Engine>>,
}

impl<'m> ModelEmbedder<'m> {
    /// Embeds at `height x width` (usually [`Model::input_size`]) with `threads` threads.
    pub fn new(
        model: &'m Model,
        height: usize,
        width: usize,
        threads: usize,
        isa: Option<Isa>,
    ) -> Self {
        ModelEmbedder {
            model,
            size: (height, width),
            threads,
            isa,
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
                    height: h,
                    width: w,
                    threads: self.threads,
                    isa: self.isa,
                    keep_taps: false,
                };
                v.insert(Engine::new(self.model, opts).map_err(|e| e.message)?)
            }
        };
        let o = engine.plan().options;
        if (o.height, o.width) != (h, w) {
            return Err(format!(
                "embedder planned for {}x{}, got {h}x{w}",
                o.height, o.width
            ));
        }
        engine.embed(images).map(|d| d.l2).map_err(|e| e.message)
    }

    fn input_size(&self) -> (usize, usize) {
        self.size
    }
}
