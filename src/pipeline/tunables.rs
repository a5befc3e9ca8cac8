//! The settings that may change while the pipeline runs (ROS parameters set at run time): the
//! image switches and rates, the quality gate, contact detection and the V4L2 timestamp offset.
//! Built from the validated configuration; the worker and the sources read a snapshot per frame.

use super::config::{ContactParams, QualityGate};
use std::sync::Mutex;

/// Which images go to the outputs, and how often.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImageSettings {
    /// The raw camera images (and their camera_info).
    pub raw: bool,
    /// Largest rate (Hz); 0 is every frame.
    pub raw_rate_hz: f64,
    /// The marker overlay.
    pub overlay: bool,
    pub overlay_rate_hz: f64,
}

impl ImageSettings {
    /// Whether any image is wanted at all.
    pub fn any(&self) -> bool {
        self.raw || self.overlay
    }
}

/// One consistent set of the values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TunableValues {
    pub images: ImageSettings,
    pub gate: QualityGate,
    pub contact: ContactParams,
    /// Added to V4L2 buffer stamps (ns).
    pub timestamp_offset_ns: i64,
}

/// Shared between the pipeline and whoever changes it; see the module documentation.
#[derive(Debug)]
pub struct Tunables(Mutex<TunableValues>);

impl Tunables {
    pub fn new(v: TunableValues) -> Self {
        Self(Mutex::new(v))
    }

    pub fn snapshot(&self) -> TunableValues {
        *self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Changes the values under the lock.
    pub fn update(&self, f: impl FnOnce(&mut TunableValues)) {
        f(&mut self.0.lock().unwrap_or_else(|e| e.into_inner()))
    }
}

/// What a V4L2 source reads of the tunables, per frame.
impl crate::source::TimestampOffset for Tunables {
    fn timestamp_offset_ns(&self) -> i64 {
        self.snapshot().timestamp_offset_ns
    }
}
