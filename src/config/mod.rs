//! Configuration files: sensor configurations (`config/*.toml`) parsed into raw serde structs,
//! validated once into [`SensorConfig`], and importers for in-air stereo calibrations that people
//! already have (ROS `camera_info`, OpenCV `stereoCalibrate`, Kalibr camchain).
//!
//! A low layer: it imports only `geometry`, `sensor` and `limits`, so that the recording, the
//! simulator, tracking and the calibrations can use it. The daemon's configuration, which
//! composes sources, ROS and calibration files, is `crate::pipeline::config`.

pub mod error;
pub mod import;
pub mod sensor;

pub use error::{ConfigError, InvalidValue};
pub use sensor::SensorConfig;
