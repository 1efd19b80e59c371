//! Static post-training int8 quantisation: calibration statistics, range choice, the
//! quantised model ([`QuantModel`]) and its int8 plan ([`qplan`]).

pub mod bias_correct;
pub mod calib;
pub mod collect;
pub mod equalize;
pub mod qmodel;
pub mod qplan;
pub mod report;

pub use calib::{Histogram, Method, QParams};
pub use collect::Images;
pub use qmodel::{
    calibrate, int8_graph, quantised_file, save, CalibOptions, QLayer, QuantModel, WeightScales,
};
pub use report::{most_sensitive, sensitivity, LayerSensitivity, SensitivityReport};
