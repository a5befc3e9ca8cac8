//! Calibration: the calibration file format, in-air stereo calibration from checkerboards
//! (Zhang's method), the CPAM baseline, UMMR and MBSC.

pub mod bundle;
pub mod cpam;
pub mod crb;
pub mod evolution;
pub mod file;
pub mod lm;
pub mod mbsc;
pub mod observe;
pub mod polish;
pub mod predict;
pub mod solve;
pub mod ummr;
pub mod zhang;

pub use file::{CalibrationFile, CalibrationFileError};
