//! Calibration: the calibration file format (`file`), in-air stereo calibration from
//! checkerboards (`zhang`), the CPAM baseline (`cpam`), UMMR (`ummr`, and `bundle`, the joint
//! bundle adjustment of boards and rest markers) and MBSC (`mbsc`); the global search
//! (`evolution`); the one bounded Levenberg-Marquardt they all polish with, its finite
//! differences and the covariance (`solve`), and the scan of a polished cost for other floors
//! (`polish`); recordings turned into their inputs (`observe`); the covariance carried to points
//! of the gel (`predict`) and the Cramer-Rao bound of the rest markers (`crb`).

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

pub use file::{CalibrationFile, CalibrationFileError};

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
