//! From a scan or a BEV image to a descriptor in one call.
//!
//! The engine itself takes an NCHW tensor. This module is the glue a robot needs around
//! it: [`Engine::embed_image`] resizes a [`GrayImage`] to the engine's input, normalises
//! it with an [`InputNorm`] (normally the model's, [`InputNorm::from_metadata`]) and
//! replicates it to the engine's channel count; [`Pipeline`] owns a batch-1, 1-channel
//! engine together with the model's normalisation and a [`BevConfig`], so a scan goes
//! in and an L2-normalised descriptor comes out.
//!
//! ```
//! use edgelpr::pipeline::{Pipeline, PipelineOptions};
//! use edgelpr::pointcloud::PointCloud;
//! use edgelpr::Model;
//! # let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_shufflenet_v2.safetensors");
//! let model = Model::load(path)?;
//! let mut pipeline = Pipeline::new(&model, PipelineOptions::default())?;
//!
//! let mut scan = PointCloud::default();
//! for k in 0..1000 {
//!     let a = k as f32 * 0.01;
//!     scan.push(10.0 * a.cos(), 10.0 * a.sin(), 0.0, 0.5);
//! }
//! let descriptor = pipeline.embed_scan(&scan)?;
//! assert_eq!(descriptor.len(), model.descriptor_dim());
//! let norm: f32 = descriptor.iter().map(|v| v * v).sum::<f32>().sqrt();
//! assert!((norm - 1.0).abs() < 1e-4);
//! # Ok::<(), edgelpr::Error>(())
//! ```

use crate::bev::{project, BevConfig, BevMode};
use crate::error::{Error, Result};
use crate::image::{resize_bilinear, to_nchw, GrayImage, InputNorm};
use crate::model::{Descriptors, Engine, EngineOptions, Model, Precision};
use crate::pointcloud::{PointCloud, PointFormat};
use edgelpr_kernels::Isa;
use std::path::Path;

/// The BEV projection of the BEVPlace image release (`kitti_bev` data, and what the
/// shared trained models were trained on): 0.4 m cells, point density capped at 10
/// points per cell, `size x size` cells centred on the sensor (151 cells = 60.4 m).
///
/// BEVPlace additionally voxel-downsamples the scan to the cell size before counting,
/// so on a raw scan cells near the sensor saturate sooner than in the released images.
///
/// ```
/// let cfg = edgelpr::pipeline::bevplace_config(151);
/// assert!((cfg.cell_m() - 0.4).abs() < 1e-6);
/// ```
pub fn bevplace_config(size: usize) -> BevConfig {
    BevConfig {
        size,
        range_m: size as f32 * 0.2,
        z_min: None,
        z_max: None,
        mode: BevMode::Density { cap: 10.0 },
    }
}

impl Engine {
    /// Embeds one grey image (values 0..1, any size): resized bilinearly to the
    /// engine's input size, normalised with `norm`, replicated to the engine's channel
    /// count (1 or 3). The engine must be planned for batch 1.
    ///
    /// ```
    /// use edgelpr::image::{GrayImage, InputNorm};
    /// use edgelpr::{Engine, EngineOptions, Model};
    /// # let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_shufflenet_v2.safetensors");
    /// let model = Model::load(path)?;
    /// let norm = InputNorm::from_metadata(model.metadata()).map_err(edgelpr::Error::input)?;
    /// let mut engine = Engine::new(&model, EngineOptions { in_channels: 1, ..EngineOptions::new(64) })?;
    /// let image = GrayImage { w: 100, h: 80, data: vec![0.25; 100 * 80] };
    /// let d = engine.embed_image(&image, &norm)?;
    /// assert_eq!((d.n, d.d), (1, 32));
    /// # Ok::<(), edgelpr::Error>(())
    /// ```
    pub fn embed_image(&mut self, img: &GrayImage, norm: &InputNorm) -> Result<Descriptors> {
        self.embed_images(std::slice::from_ref(img), norm)
    }

    /// Embeds a batch of grey images (exactly the engine's batch size of them, any
    /// sizes), each resized, normalised and replicated as in
    /// [`embed_image`](Engine::embed_image).
    pub fn embed_images(&mut self, imgs: &[GrayImage], norm: &InputNorm) -> Result<Descriptors> {
        let o = self.plan().options;
        if imgs.len() != self.batch() {
            return Err(Error::input(format!(
                "engine is planned for batch {}, got {} images",
                self.batch(),
                imgs.len()
            )));
        }
        for (i, img) in imgs.iter().enumerate() {
            if img.data.len() != img.w * img.h {
                return Err(Error::input(format!(
                    "image {i} is {}x{} but holds {} values",
                    img.w,
                    img.h,
                    img.data.len()
                )));
            }
        }
        let sized: Vec<GrayImage> = imgs
            .iter()
            .map(|img| resize_bilinear(img, o.width, o.height))
            .collect();
        let input = to_nchw(&sized, o.in_channels, norm).map_err(Error::input)?;
        self.embed(&input)
    }
}

/// How to build a [`Pipeline`].
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineOptions {
    /// Worker threads of the engine (default 1).
    pub threads: usize,
    /// Kernel path cap (`None`: the best this CPU has, capped by `EDGELPR_ISA`).
    pub isa: Option<Isa>,
    /// Numeric precision (default f32).
    pub precision: Precision,
    /// Input size as `(height, width)` (`None`: the model's `input_size`, square).
    pub input_size: Option<(usize, usize)>,
    /// How scans become BEV images (`None`: [`bevplace_config`] at the input height).
    pub bev: Option<BevConfig>,
    /// Input normalisation (`None`: the model's metadata, [`InputNorm::from_metadata`]).
    pub norm: Option<InputNorm>,
}

impl Default for PipelineOptions {
    fn default() -> Self {
        PipelineOptions {
            threads: 1,
            isa: None,
            precision: Precision::F32,
            input_size: None,
            bev: None,
            norm: None,
        }
    }
}

/// A model ready to embed one frame at a time: a batch-1, 1-channel [`Engine`], the
/// model's input normalisation and a BEV projection. Does not borrow the [`Model`].
pub struct Pipeline {
    engine: Engine,
    norm: InputNorm,
    bev: BevConfig,
    dim: usize,
}

impl Pipeline {
    /// Plans `model` for single frames with `opts`.
    pub fn new(model: &Model, opts: PipelineOptions) -> Result<Pipeline> {
        let s = model.input_size();
        let (height, width) = opts.input_size.unwrap_or((s, s));
        let norm = match opts.norm {
            Some(n) => n,
            None => InputNorm::from_metadata(model.metadata())
                .map_err(|e| Error::model(format!("{}: {e}", model.source())))?,
        };
        let bev = opts.bev.unwrap_or_else(|| bevplace_config(height));
        bev.validate().map_err(Error::input)?;
        let engine = Engine::new(
            model,
            EngineOptions {
                batch: 1,
                in_channels: 1,
                height,
                width,
                threads: opts.threads,
                isa: opts.isa,
                keep_taps: false,
                precision: opts.precision,
            },
        )?;
        Ok(Pipeline {
            engine,
            norm,
            bev,
            dim: model.descriptor_dim(),
        })
    }

    /// Descriptor dimension d.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The network's input size, `(height, width)`.
    pub fn input_size(&self) -> (usize, usize) {
        let o = self.engine.plan().options;
        (o.height, o.width)
    }

    /// The input normalisation applied to images.
    pub fn norm(&self) -> &InputNorm {
        &self.norm
    }

    /// The BEV projection applied to scans.
    pub fn bev_config(&self) -> &BevConfig {
        &self.bev
    }

    /// The engine (plan, ISA, arena size).
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// Projects a scan with [`bev_config`](Pipeline::bev_config).
    pub fn project(&self, scan: &PointCloud) -> GrayImage {
        project(scan, &self.bev).into_gray()
    }

    /// The L2-normalised descriptor (`dim()` values) of a BEV image, resized to the
    /// input size if it differs.
    pub fn embed_image(&mut self, img: &GrayImage) -> Result<Vec<f32>> {
        Ok(self.engine.embed_image(img, &self.norm)?.l2)
    }

    /// [`embed_image`](Pipeline::embed_image) of a scan's projection.
    pub fn embed_scan(&mut self, scan: &PointCloud) -> Result<Vec<f32>> {
        let img = self.project(scan);
        self.embed_image(&img)
    }

    /// Reads a scan file in `format` and embeds it.
    pub fn embed_scan_file(
        &mut self,
        path: impl AsRef<Path>,
        format: PointFormat,
    ) -> Result<Vec<f32>> {
        let scan = format.read_file(path.as_ref())?;
        self.embed_scan(&scan)
    }
}
