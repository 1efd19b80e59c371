//! The one public error type: a kind a program can match on and a message a person can read.

use std::fmt;

/// What went wrong, coarsely, for programs that want to react.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
    /// A weight, image, scan or input file could not be read or is malformed.
    InvalidFile,
    /// The weights do not describe a network this engine can build.
    UnsupportedModel,
    /// An input tensor or option does not fit the model or the plan.
    InvalidInput,
    /// An I/O failure while writing results.
    Io,
}

/// An EdgeLPR error: a kind and a one-line message naming the file, tensor or option.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Error {
    /// The coarse category.
    pub kind: ErrorKind,
    /// A human-readable, single-line description.
    pub message: String,
}

impl Error {
    /// Builds an error of `kind` with `message`.
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Error {
        Error {
            kind,
            message: message.into(),
        }
    }

    /// An [`ErrorKind::UnsupportedModel`] error.
    pub fn model(message: impl Into<String>) -> Error {
        Error::new(ErrorKind::UnsupportedModel, message)
    }

    /// An [`ErrorKind::InvalidInput`] error.
    pub fn input(message: impl Into<String>) -> Error {
        Error::new(ErrorKind::InvalidInput, message)
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Error {}

impl From<edgelpr_weights::WeightError> for Error {
    fn from(e: edgelpr_weights::WeightError) -> Error {
        Error::new(ErrorKind::InvalidFile, e.to_string())
    }
}

impl From<crate::pointcloud::PointCloudError> for Error {
    /// A scan that could not be read or parsed: [`ErrorKind::InvalidFile`], the message
    /// naming the file and the reader's error kind.
    fn from(e: crate::pointcloud::PointCloudError) -> Error {
        Error::new(ErrorKind::InvalidFile, e.to_string())
    }
}

impl From<crate::image::ImageError> for Error {
    /// An image that could not be read, decoded or written: [`ErrorKind::InvalidFile`].
    fn from(e: crate::image::ImageError) -> Error {
        Error::new(ErrorKind::InvalidFile, e.to_string())
    }
}

impl From<crate::dataset::DatasetError> for Error {
    /// A dataset directory or frame that could not be opened: [`ErrorKind::InvalidFile`].
    fn from(e: crate::dataset::DatasetError) -> Error {
        Error::new(ErrorKind::InvalidFile, e.to_string())
    }
}

/// Shorthand for results in this crate.
pub type Result<T> = std::result::Result<T, Error>;
