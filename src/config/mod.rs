//! Configuration files: sensor configurations (`config/*.toml`) parsed into raw serde structs,
//! validated once into [`SensorConfig`], and importers for in-air stereo calibrations that people
//! already have (ROS `camera_info`, OpenCV `stereoCalibrate`, Kalibr camchain).

pub mod error;
pub mod import;
pub mod sensor;

pub use error::{ConfigError, Problem};
pub use sensor::SensorConfig;
