//! gelstereo: calibrated 3D tactile point clouds from GelStereo-type visuotactile sensors.
//!
//! # Entry points
//! - [`config::SensorConfig::load`] reads a sensor configuration (`config/*.toml`) and builds the
//!   [`geometry::StereoModel`] that back-projects pixel pairs to 3D points and projects 3D points to
//!   pixels through the refracting layers.
//! - [`sensor::Parameterisation`] maps a calibration parameter vector to a sensor geometry and back.
//! - [`pipeline::run`] is the daemon (`gelstereo run`): source, marker front end, start-up
//!   self-calibration and its gate, reconstruction and the outputs.
//! - [`calibration::mbsc::calibrate`] (from rest markers), [`calibration::ummr`] (from pressed
//!   boards) and [`calibration::zhang`] (in air) are the calibrations; [`track::frontend`] turns
//!   images into their marker observations.
//!
//! # Conventions
//! - Millimetres and f64 everywhere inside the library; metres only in ROS messages.
//! - Everything is expressed in the left camera's optical frame {C_L}: x right, y down, z forward.
//! - Stereo extrinsics take right-camera coordinates to left-camera coordinates
//!   (`X_left = R X_right + T`).
//! - Pixel (0, 0) is the centre of the top-left pixel; pixels are raw (distorted) unless named
//!   otherwise.
//! - Refractive indices: air in front of the first surface is 1; each interface carries the index
//!   of the medium behind it (further from the camera).

pub mod calibration;
pub mod cli;
pub mod config;
pub mod detect;
pub mod eval;
pub mod geometry;
pub mod limits;
pub mod pipeline;
pub mod recording;
pub mod ros;
pub mod sensor;
pub mod sim;
pub mod source;
pub mod track;
