//! Streaming loop-closure detection: frames arrive one by one, each is compared with
//! the places visited before it.
//!
//! # Semantics
//!
//! Frames are numbered `0, 1, 2, ...` in the order they are pushed. When frame `i` is
//! pushed (a scan, a BEV image or a ready descriptor), the detector
//!
//! 1. embeds it (scans and images go through the [`Pipeline`]),
//! 2. searches the frames `j` with `j + exclude_recent < i` — every earlier frame except
//!    the `exclude_recent` most recent ones, which are near the robot because it just
//!    drove through them, not because it came back;
//! 3. keeps the `top_k` nearest of them whose descriptor distance is `<= max_distance`,
//! 4. stores frame `i`'s descriptor, so later frames can close a loop with it,
//!
//! and returns those candidates, nearest first (ties: the older frame first). An empty
//! result means "no loop closure at this frame". The frame's own number is
//! [`len()`](LoopDetector::len)` - 1` after the call.
//!
//! Distances are Euclidean between L2-normalised descriptors (`sqrt(2 - 2 cos)`, 0..2),
//! as [`DescriptorIndex`] computes them; the search is exact (brute force), so a push
//! costs `O(frames x d)`: about 0.1 ms per 1,000 stored frames at d = 256.
//!
//! This is the online protocol of [`crate::eval::online_protocol`] (frame `i` searches
//! `[0, i - exclusion)`), with a threshold instead of a PR sweep.
//!
//! ```
//! use edgelpr::loop_detector::{LoopDetector, LoopDetectorOptions};
//! let opts = LoopDetectorOptions { exclude_recent: 2, max_distance: 0.5, top_k: 1, ..Default::default() };
//! let mut det = LoopDetector::descriptors_only(2, opts)?;
//! assert!(det.push_descriptor(&[1.0, 0.0])?.is_empty()); // frame 0: nothing before it
//! assert!(det.push_descriptor(&[0.0, 1.0])?.is_empty()); // frame 1
//! assert!(det.push_descriptor(&[0.0, -1.0])?.is_empty()); // frame 2: 0 is too recent
//! let c = det.push_descriptor(&[0.995, 0.0998])?; // frame 3: back at frame 0
//! assert_eq!(c.len(), 1);
//! assert_eq!(c[0].frame, 0);
//! assert!(c[0].distance < 0.11);
//! # Ok::<(), edgelpr::Error>(())
//! ```
//!
//! With a model, scans or BEV images go in directly:
//!
//! ```
//! use edgelpr::image::GrayImage;
//! use edgelpr::loop_detector::{LoopDetector, LoopDetectorOptions};
//! use edgelpr::pipeline::{Pipeline, PipelineOptions};
//! use edgelpr::Model;
//! # let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_shufflenet_v2.safetensors");
//! let model = Model::load(path)?;
//! let pipeline = Pipeline::new(&model, PipelineOptions::default())?;
//! let opts = LoopDetectorOptions { exclude_recent: 1, max_distance: 0.1, ..Default::default() };
//! let mut det = LoopDetector::new(pipeline, opts)?;
//! let place_a = GrayImage { w: 64, h: 64, data: (0..64 * 64).map(|i| (i % 7) as f32 / 7.0).collect() };
//! let place_b = GrayImage { w: 64, h: 64, data: (0..64 * 64).map(|i| (i % 13) as f32 / 13.0).collect() };
//! det.push_bev(&place_a)?;
//! det.push_bev(&place_b)?;
//! let candidates = det.push_bev(&place_a)?; // frame 2 sees frame 0 again
//! assert_eq!(candidates[0].frame, 0);
//! assert!(candidates[0].distance < 1e-3);
//! # Ok::<(), edgelpr::Error>(())
//! ```

use crate::error::{Error, Result};
use crate::image::GrayImage;
use crate::model::Model;
use crate::pipeline::{Pipeline, PipelineOptions};
use crate::pointcloud::{PointCloud, PointFormat};
use crate::retrieval::{DescriptorIndex, Storage};
use std::path::Path;

/// What the detector reports as a loop closure (see the [module docs](self)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopDetectorOptions {
    /// The most recent frames not to search (default 100: 10 s of a 10 Hz LiDAR).
    pub exclude_recent: usize,
    /// Largest descriptor distance reported. Unit descriptors are 0..2 apart, and where
    /// true and false matches separate depends on the model: calibrate it on a sequence
    /// with ground truth (the `loop_detection` example prints precision and recall).
    /// The default, 0.12, is that calibration for the shared trained ShuffleNetV2 on
    /// KITTI 05 (84 of 85 reported loops true there, 98.8%; measured with the
    /// `loop_detection` example). `f32::INFINITY` reports the `top_k` nearest frames
    /// whatever their distance.
    pub max_distance: f32,
    /// At most this many candidates per frame (default 1, at least 1).
    pub top_k: usize,
    /// How descriptors are stored (default f32; f16 / i8 halve / quarter the memory).
    pub storage: Storage,
}

impl Default for LoopDetectorOptions {
    fn default() -> Self {
        LoopDetectorOptions {
            exclude_recent: 100,
            max_distance: 0.12,
            top_k: 1,
            storage: Storage::F32,
        }
    }
}

impl LoopDetectorOptions {
    /// Checks `top_k >= 1` and that `max_distance` is not NaN or negative.
    pub fn validate(&self) -> Result<()> {
        if self.top_k == 0 {
            return Err(Error::input("loop detector top_k must be at least 1"));
        }
        if self.max_distance.is_nan() || self.max_distance < 0.0 {
            return Err(Error::input(format!(
                "loop detector max_distance {} must be >= 0",
                self.max_distance
            )));
        }
        Ok(())
    }
}

/// A loop-closure candidate: an earlier frame that looks like the current one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopCandidate {
    /// The earlier frame's number (0-based push order).
    pub frame: usize,
    /// Euclidean distance between the two L2-normalised descriptors.
    pub distance: f32,
}

/// The streaming loop detector (see the [module docs](self) for the semantics).
pub struct LoopDetector {
    opts: LoopDetectorOptions,
    index: DescriptorIndex,
    pipeline: Option<Pipeline>,
}

impl LoopDetector {
    /// A detector that embeds scans and BEV images with `pipeline`.
    pub fn new(pipeline: Pipeline, opts: LoopDetectorOptions) -> Result<LoopDetector> {
        opts.validate()?;
        if pipeline.dim() == 0 {
            return Err(Error::model("the model's descriptor dimension is 0"));
        }
        Ok(LoopDetector {
            opts,
            index: DescriptorIndex::new(pipeline.dim(), opts.storage),
            pipeline: Some(pipeline),
        })
    }

    /// [`new`](LoopDetector::new) with a [`Pipeline`] planned from `model`.
    pub fn from_model(
        model: &Model,
        pipeline: PipelineOptions,
        opts: LoopDetectorOptions,
    ) -> Result<LoopDetector> {
        LoopDetector::new(Pipeline::new(model, pipeline)?, opts)
    }

    /// A detector fed ready descriptors of dimension `dim` ([`push_descriptor`]
    /// only; the scan and image pushes return an error).
    ///
    /// [`push_descriptor`]: LoopDetector::push_descriptor
    pub fn descriptors_only(dim: usize, opts: LoopDetectorOptions) -> Result<LoopDetector> {
        opts.validate()?;
        if dim == 0 {
            return Err(Error::input("descriptor dimension must be positive"));
        }
        Ok(LoopDetector {
            opts,
            index: DescriptorIndex::new(dim, opts.storage),
            pipeline: None,
        })
    }

    /// The options.
    pub fn options(&self) -> &LoopDetectorOptions {
        &self.opts
    }

    /// Descriptor dimension.
    pub fn dim(&self) -> usize {
        self.index.dim()
    }

    /// Frames pushed so far (the next frame's number).
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// True before the first push.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// The stored descriptors, frame `i` at index `i`.
    pub fn index(&self) -> &DescriptorIndex {
        &self.index
    }

    /// The embedding pipeline, if the detector has one.
    pub fn pipeline(&self) -> Option<&Pipeline> {
        self.pipeline.as_ref()
    }

    /// The candidates the next frame with descriptor `descriptor` would get, without
    /// storing it.
    pub fn query(&self, descriptor: &[f32]) -> Result<Vec<LoopCandidate>> {
        self.check(descriptor)?;
        let upto = self.len().saturating_sub(self.opts.exclude_recent);
        Ok(self
            .index
            .search_before(descriptor, self.opts.top_k, upto)
            .into_iter()
            .filter(|&(_, d)| d <= self.opts.max_distance)
            .map(|(frame, distance)| LoopCandidate { frame, distance })
            .collect())
    }

    fn check(&self, descriptor: &[f32]) -> Result<()> {
        if descriptor.len() != self.dim() {
            return Err(Error::input(format!(
                "descriptor has {} values, the detector's dimension is {}",
                descriptor.len(),
                self.dim()
            )));
        }
        if descriptor.iter().any(|v| !v.is_finite()) {
            return Err(Error::input("descriptor has a non-finite value"));
        }
        Ok(())
    }

    /// Pushes the next frame as a descriptor (normally L2-normalised; it is stored as
    /// given) and returns its loop-closure candidates. A rejected descriptor (wrong
    /// length, non-finite value) is not stored and does not take a frame number.
    pub fn push_descriptor(&mut self, descriptor: &[f32]) -> Result<Vec<LoopCandidate>> {
        let found = self.query(descriptor)?;
        self.index.add(descriptor).map_err(Error::input)?;
        Ok(found)
    }

    fn pipeline_mut(&mut self) -> Result<&mut Pipeline> {
        self.pipeline.as_mut().ok_or_else(|| {
            Error::input("this loop detector has no model (descriptors_only): push descriptors")
        })
    }

    /// Embeds a BEV image (resized to the model's input) and pushes it.
    pub fn push_bev(&mut self, img: &GrayImage) -> Result<Vec<LoopCandidate>> {
        let d = self.pipeline_mut()?.embed_image(img)?;
        self.push_descriptor(&d)
    }

    /// Projects and embeds a scan and pushes it.
    pub fn push_scan(&mut self, scan: &PointCloud) -> Result<Vec<LoopCandidate>> {
        let d = self.pipeline_mut()?.embed_scan(scan)?;
        self.push_descriptor(&d)
    }

    /// Reads a scan file in `format` and pushes it. A file that cannot be read is an
    /// error and takes no frame number.
    pub fn push_scan_file(
        &mut self,
        path: impl AsRef<Path>,
        format: PointFormat,
    ) -> Result<Vec<LoopCandidate>> {
        let d = self.pipeline_mut()?.embed_scan_file(path, format)?;
        self.push_descriptor(&d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(a: f32) -> [f32; 2] {
        [a.cos(), a.sin()]
    }

    #[test]
    fn exclusion_threshold_and_top_k() {
        let opts = LoopDetectorOptions {
            exclude_recent: 3,
            max_distance: 0.3,
            top_k: 2,
            storage: Storage::F32,
        };
        let mut det = LoopDetector::descriptors_only(2, opts).unwrap();
        // Frames 0..=3 at angles 0, 0.1, 2, 3: frame 4 at 0.05 may only see frame 0.
        for a in [0.0, 0.1, 2.0, 3.0] {
            det.push_descriptor(&unit(a)).unwrap();
        }
        let c = det.push_descriptor(&unit(0.05)).unwrap();
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].frame, 0);
        // Frame 5 at 0.08: frames 0 and 1 are searchable, both within 0.3, 1 nearer.
        let c = det.push_descriptor(&unit(0.08)).unwrap();
        assert_eq!(c.iter().map(|c| c.frame).collect::<Vec<_>>(), vec![1, 0]);
        assert!(c[0].distance <= c[1].distance);
        // Far from everything: threshold drops it.
        assert!(det.push_descriptor(&unit(-1.5)).unwrap().is_empty());
        assert_eq!(det.len(), 7);
    }

    #[test]
    fn rejects_bad_input_without_taking_a_frame() {
        let mut det = LoopDetector::descriptors_only(2, LoopDetectorOptions::default()).unwrap();
        assert!(det.push_descriptor(&[1.0]).is_err());
        assert!(det.push_descriptor(&[f32::NAN, 0.0]).is_err());
        assert!(det.push_bev(&GrayImage::zeros(4, 4)).is_err());
        assert!(det.is_empty());
        for bad in [
            LoopDetectorOptions {
                top_k: 0,
                ..Default::default()
            },
            LoopDetectorOptions {
                max_distance: f32::NAN,
                ..Default::default()
            },
        ] {
            assert!(LoopDetector::descriptors_only(2, bad).is_err());
        }
        assert!(LoopDetector::descriptors_only(0, LoopDetectorOptions::default()).is_err());
    }
}
