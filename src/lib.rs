//! # EdgeLPR
//!
//! A CPU inference engine for LiDAR place recognition: a bird's-eye-view image of a
//! scan goes through a ShuffleNetV2, MobileNetV3-Large or ResNet backbone, global
//! average pooling and one linear projection, and comes out as an L2-normalised
//! descriptor.
//!
//! ```no_run
//! use edgelpr::{Engine, EngineOptions, Model};
//! let model = Model::load("shufflenet_v2.safetensors")?;
//! let mut engine = Engine::new(&model, EngineOptions { threads: 2, ..EngineOptions::new(256) })?;
//! let image = vec![0.0f32; 3 * 256 * 256];
//! let d = engine.embed(&image)?;
//! println!("{} descriptor values", d.l2.len());
//! # Ok::<(), edgelpr::Error>(())
//! ```
//!
//! Layering: `edgelpr-weights` knows files, `edgelpr-kernels` knows memory and math,
//! this crate knows graphs: [`ir`] -> [`passes`] -> [`plan`] -> [`exec`].

pub mod bench;
pub mod error;
pub mod exec;
pub mod ir;
pub mod model;
pub mod models;
pub mod passes;
pub mod plan;

/// Fuzz-target bodies shared by `fuzz/` and `tests/fuzz_replay.rs` (see FUZZING.md).
#[doc(hidden)]
pub mod fuzzing;

pub use edgelpr_kernels::Isa;
pub use error::{Error, ErrorKind, Result};
pub use model::{Descriptors, Engine, EngineOptions, LoadOptions, Model, ParamCounts};
pub use models::Family;
