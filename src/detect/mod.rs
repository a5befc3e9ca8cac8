//! Feature detection in 8-bit grey images: checkerboard corners (for in-air and through-gel
//! calibration).

pub mod checkerboard;
