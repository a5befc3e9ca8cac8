//! Which reference marker each detected blob is, at start-up and from frame to frame.
//!
//! - [`identify`]: identification at start-up (or after tracking is lost): the configuration's
//!   layout projected with the nominal model, aligned to the blobs of each image; the two images'
//!   ids are the left/right correspondences.
//! - [`tracker`]: [`Tracker`] identifies the first frame, then follows every marker from frame to
//!   frame with a stable id, flags the ones it loses and re-acquires them.
//! - [`bias`]: the predicted offset between a marker's blob centroid and the projection of its
//!   centre, and its removal.
//! - [`fit`], [`grid`]: plane transforms fitted to point pairs; a nearest-neighbour grid.

pub mod bias;
pub mod fit;
pub mod grid;
pub mod identify;
pub mod overlay;
pub mod tracker;

pub use bias::RimBias;
pub use identify::{Identification, Identifier, IdentifyError, IdentifyParams};
pub use tracker::{TrackState, TrackedMarker, Tracker, TrackerParams, UpdateReport};
