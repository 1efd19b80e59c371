//! Static post-training int8 quantisation: calibration statistics and range choice.

pub mod calib;
pub mod collect;

pub use calib::{Histogram, Method, QParams};
