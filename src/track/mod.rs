//! Which reference marker each detected blob is, at start-up and from frame to frame.
//!
//! - [`identify`]: identification at start-up (or after tracking is lost): the configuration's
//!   layout projected with the nominal model, aligned to the blobs of each image.
//! - [`bias`]: the predicted offset between a marker's blob centroid and the projection of its
//!   centre, and its removal.

pub mod bias;
pub mod fit;
pub mod grid;
pub mod identify;
