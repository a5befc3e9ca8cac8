//! Image processing at the front of the pipeline: finding things in raw 8-bit frames.
//!
//! - [`markers`]: the marker detector. Built once for an image size with [`markers::Detector::new`],
//!   it owns every scratch buffer, so [`markers::Detector::detect`] allocates nothing per frame
//!   once warm; it writes sub-pixel marker centres ([`markers::Blob`]) into a caller-owned vector.
//!   Camera buffers become grey in one place, [`crate::source::convert::to_gray`].
//! - [`probe`]: the evaluation probe's single dark dot, in both images.
//! - [`checkerboard`]: checkerboard inner corners, for in-air and through-gel calibration.
//!
//! Identification of markers (which reference marker each blob is) and frame-to-frame tracking
//! are in [`crate::track`].
//!
//! # Conventions
//! Raw (distorted) pixels, (0, 0) the centre of the top-left pixel, u right, v down; centres are
//! f64. Images are [`image::GrayImage`] (8-bit, row-major, no padding).

pub mod checkerboard;
mod lanes;
pub mod markers;
pub mod probe;
