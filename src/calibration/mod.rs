//! Calibration: the calibration file format (and, as they land, UMMR and MBSC).

pub mod evolution;
pub mod file;
pub mod mbsc;
pub mod polish;
pub mod ummr;

pub use file::{CalibrationFile, CalibrationFileError};
