//! # EdgeLPR
//!
//! A CPU inference engine for LiDAR place recognition: a bird's-eye-view image of a
//! scan goes through a ShuffleNetV2, MobileNetV3-Large or ResNet backbone, global
//! average pooling and one linear projection, and comes out as an L2-normalised
//! descriptor.
//!
//! # A tour
//!
//! Load a model, plan an engine, embed an NCHW tensor (here the tiny test fixture, a
//! 64x64 ShuffleNetV2 with d = 32):
//!
//! ```
//! use edgelpr::{Engine, EngineOptions, Isa, Model, Precision};
//! # let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_shufflenet_v2.safetensors");
//! let model = Model::load(path)?;
//! let size = model.input_size(); // 64, from the file's metadata
//! let mut engine = Engine::new(
//!     &model,
//!     EngineOptions {
//!         batch: 2,
//!         threads: 2,
//!         isa: Some(Isa::Avx2), // a cap: never above what the CPU has
//!         precision: Precision::F32,
//!         ..EngineOptions::new(size)
//!     },
//! )?;
//! let input = vec![0.5f32; 2 * 3 * size * size]; // N x C x H x W
//! let d = engine.embed(&input)?;
//! assert_eq!((d.n, d.d, d.l2.len()), (2, 32, 64));
//! # Ok::<(), edgelpr::Error>(())
//! ```
//!
//! From a scan to a loop closure: [`pointcloud`] reads scans, [`bev`] projects them,
//! [`Pipeline`] embeds a scan or a BEV image in one call, [`retrieval`] keeps an index
//! of descriptors, and [`LoopDetector`] runs the whole loop-closure front end frame by
//! frame:
//!
//! ```
//! use edgelpr::pointcloud::PointCloud;
//! use edgelpr::{LoopDetector, LoopDetectorOptions, Model, PipelineOptions};
//! # let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_shufflenet_v2.safetensors");
//! let model = Model::load(path)?;
//! let mut detector = LoopDetector::from_model(
//!     &model,
//!     PipelineOptions::default(),
//!     LoopDetectorOptions { exclude_recent: 50, ..Default::default() },
//! )?;
//! let mut scan = PointCloud::default();
//! scan.push(3.0, 1.0, 0.2, 0.7);
//! for candidate in detector.push_scan(&scan)? {
//!     println!("loop with frame {} (distance {})", candidate.frame, candidate.distance);
//! }
//! # Ok::<(), edgelpr::Error>(())
//! ```
//!
//! The pieces one by one: project a scan, embed the image, keep an index.
//!
//! ```
//! use edgelpr::bev::{project, BevConfig, BevMode};
//! use edgelpr::pointcloud::{PointCloud, PointFormat};
//! use edgelpr::retrieval::{DescriptorIndex, Storage};
//! use edgelpr::{Model, Pipeline, PipelineOptions};
//! # let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_shufflenet_v2.safetensors");
//! // A KITTI .bin scan is little-endian f32 x, y, z, reflectance per point.
//! let bytes: Vec<u8> = [[5.0f32, 1.0, 0.3, 0.8], [-7.5, 2.0, 1.0, 0.2]]
//!     .iter()
//!     .flatten()
//!     .flat_map(|v| v.to_le_bytes())
//!     .collect();
//! let scan: PointCloud = PointFormat::Kitti.read(&bytes)?;
//! let cfg = BevConfig { size: 64, range_m: 20.0, mode: BevMode::Density { cap: 10.0 }, ..BevConfig::default() };
//! let bev = project(&scan, &cfg).into_gray();
//! assert_eq!(bev.data.iter().filter(|&&v| v > 0.0).count(), 2);
//!
//! let model = Model::load(path)?;
//! let mut pipeline = Pipeline::new(&model, PipelineOptions { bev: Some(cfg), ..Default::default() })?;
//! let mut index = DescriptorIndex::new(pipeline.dim(), Storage::F32);
//! index.add(&pipeline.embed_image(&bev)?).map_err(edgelpr::Error::input)?;
//! index.add(&pipeline.embed_scan(&scan)?).map_err(edgelpr::Error::input)?;
//! let nearest = index.search(&pipeline.embed_image(&bev)?, 2, 0); // (index, distance)
//! assert!(nearest[0].1 < 1e-3 && nearest[1].1 < 1e-3); // the same image twice
//! # Ok::<(), edgelpr::Error>(())
//! ```
//!
//! Errors are one type, [`Error`]: a [`ErrorKind`] to match on and a one-line message.
//! The `png` feature (default) adds PNG reading and writing (`image::load_png`); the
//! `cli` feature (default) builds the `edgelpr` command. The C API is the
//! `edgelpr-capi` crate of this workspace (`include/edgelpr.h`).
//!
//! Layering: `edgelpr-weights` knows files, `edgelpr-kernels` knows memory and math,
//! this crate knows graphs: [`ir`] -> [`passes`] -> [`plan`] -> [`exec`]. Around the
//! network: [`pointcloud`] readers and [`bev`] projection make the input, [`image`]
//! loads BEV PNGs, [`retrieval`] indexes descriptors, [`dataset`] and [`eval`] run the
//! paper's place-recognition protocols.

#![warn(missing_docs)]

pub mod bench;
pub mod bev;
pub mod dataset;
pub mod embedder;
pub mod error;
pub mod eval;
pub mod exec;
pub mod image;
pub mod ir;
pub mod loop_detector;
pub mod model;
pub mod models;
pub mod passes;
pub mod pipeline;
pub mod plan;
pub mod pointcloud;
pub mod quant;
pub mod retrieval;
mod spin;
mod tail;

/// Fuzz-target bodies shared by `fuzz/` and `tests/fuzz_replay.rs` (see FUZZING.md).
#[doc(hidden)]
pub mod fuzzing;

pub use edgelpr_kernels::Isa;
pub use error::{Error, ErrorKind, Result};
pub use loop_detector::{LoopCandidate, LoopDetector, LoopDetectorOptions};
pub use model::{Descriptors, Engine, EngineOptions, LoadOptions, Model, ParamCounts, Precision};
pub use models::Family;
pub use pipeline::{Pipeline, PipelineOptions};
