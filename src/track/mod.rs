//! Which reference marker each detected blob is, at start-up and from frame to frame.
//!
//! - [`identify`]: identification at start-up (or after tracking is lost): the configuration's
//!   layout projected with the nominal model, aligned to the blobs of each image; the two images'
//!   ids are the left/right correspondences.
//! - [`tracker`]: [`Tracker`] identifies the first frame, then follows every marker from frame to
//!   frame with a stable id, flags the ones it loses and re-acquires them.
//! - [`bias`]: the predicted offset between a marker's blob centroid and the projection of its
//!   centre, and its removal.
//! - [`frontend`]: [`FrontEnd`], the detector pair, identification, rim bias and tracker as one,
//!   and the one rule that averages rest frames into calibration observations ([`RestMarkers`]).
//! - [`fit`], [`grid`]: plane transforms fitted to point pairs; a nearest-neighbour grid.

pub mod bias;
pub mod fit;
pub mod frontend;
pub mod grid;
pub mod identify;
pub mod overlay;
pub mod tracker;

pub use bias::RimBias;
pub use frontend::{average_rest, FrontEnd, FrontEndError, Observation, RestMarkers};
pub use identify::{Identification, Identifier, IdentifyError, IdentifyParams};
pub use tracker::{TrackState, TrackedMarker, Tracker, TrackerParams, UpdateReport};
