//! Calibration: the methods that estimate a sensor's geometry values, and the file they go in.
//!
//! - `file`: the calibration file (versioned JSON, written atomically, the last good one kept,
//!   checked against the configuration it is applied to).
//! - `zhang`: in-air camera and stereo calibration from checkerboard views (Zhang's method).
//! - `report`: the in-air calibration's output files (ROS `camera_info`, OpenCV stereo, quality
//!   figures) and the summary table `calibrate stereo` prints.
//! - `cpam`: the CPAM baseline, cameras calibrated through the gel and no refraction modelled.
//! - `ummr`: refractive calibration from checkerboards pressed onto the gel.
//! - `bundle`: the joint UMMR + MBSC bundle adjustment of board poses, corners and rest markers.
//! - `mbsc`: marker-based self-calibration from one rest frame of the markers (paper's and ours).
//! - `evolution`: the global search, seeded differential evolution inside box bounds.
//! - `solve`: the one bounded Levenberg-Marquardt every calibration polishes with, its finite
//!   differences and the parameters' covariance.
//! - `polish`: the scan of a polished cost along its least-determined direction for other floors.
//! - `observe`: recordings turned into calibration inputs (rest markers, board corners).
//! - `predict`: a calibration's covariance carried to points of the gel, its predicted error.
//! - `crb`: the Cramer-Rao bound of our MBSC's bundle adjustment, the information limit.

pub mod bundle;
pub mod cpam;
pub mod crb;
pub mod evolution;
pub mod file;
pub mod mbsc;
pub mod observe;
pub mod polish;
pub mod predict;
pub mod report;
pub mod solve;
pub mod ummr;
pub mod zhang;

pub use file::{CalibrationFile, CalibrationFileError, Kept};

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A cancellation token: a cheap clone of one shared flag. Whoever owns the run (the daemon, at
/// shutdown) sets it; the algorithms check it once per differential-evolution generation, once
/// per Levenberg-Marquardt iteration and between the ambiguity scan's polishes, and end early
/// with a result marked cancelled, which is neither used nor saved. The default is never
/// cancelled (nobody else holds its flag).
#[derive(Clone, Debug, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    /// A token on an existing flag (the daemon's stop flag).
    pub fn on(flag: Arc<AtomicBool>) -> Self {
        Self(flag)
    }

    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}
