//! Calibration: the calibration file format, in-air stereo calibration from checkerboards
//! (Zhang's method) and the CPAM baseline (and, as they land, UMMR and MBSC).

pub mod cpam;
pub mod file;
pub mod lm;
pub mod zhang;

pub use file::{CalibrationFile, CalibrationFileError};
