//! Calibration: the calibration file format (and, as they land, UMMR and MBSC).

pub mod file;

pub use file::{CalibrationFile, CalibrationFileError};
