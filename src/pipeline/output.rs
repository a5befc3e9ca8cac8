//! What the pipeline hands to its outputs, and the commands outputs hand back.
//!
//! Outputs (the ROS 2 node, the MCAP recorder) implement [`Output`]; they never block the
//! pipeline for long, because `publish_*` is called from the publishing stage for every frame.
//! Everything here is in the library's units (mm, the left camera's optical frame); outputs
//! convert to metres and REP 103 frames themselves.

use std::sync::{Arc, OnceLock};
use std::time::{Duration, SystemTime};

use image::RgbImage;

use tokio::sync::oneshot;

use crate::geometry::Vec3;
use crate::recording::GrayImage;
use crate::track::overlay::Overlay;

/// One marker of a reconstructed frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MarkerPoint {
    /// The marker's id in the sensor configuration's layout; stable across frames.
    pub id: u32,
    /// Position in mm in the left camera's optical frame; `None` when the marker is lost in
    /// this frame (occluded, out of view, or no ray intersection).
    pub position: Option<Vec3>,
    /// Displacement from the rest shape in mm; `None` exactly when `position` is.
    pub displacement: Option<Vec3>,
    /// Closest-approach gap of the two rays in mm (a per-point quality figure); NaN when lost.
    pub gap: f64,
}

/// One reconstructed frame, every marker of the layout that was identified at start-up, in id
/// order.
#[derive(Clone, Debug, PartialEq)]
pub struct MarkerCloud {
    /// The source's sequence number of the frame.
    pub seq: u64,
    /// When the frame was captured (the header stamp of published messages).
    pub capture: SystemTime,
    /// The markers, lost ones included with `position: None`.
    pub points: Vec<MarkerPoint>,
    /// Whether the gel is judged to be in contact (displacements above the rest noise).
    pub contact: bool,
    /// The source's own time stamp, when it is not `capture` (a replay's recorded stamps).
    pub stamp: Option<SystemTime>,
    /// The frame's images, when an image output is due for this frame (see
    /// [`crate::pipeline::tunables::ImageSettings`]); other frames' images were dropped before
    /// any copy.
    pub images: Option<Arc<FrameImages>>,
}

/// A frame's camera images, moved (not copied) out of the frame, and what its overlay shows.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameImages {
    pub left: GrayImage,
    pub right: GrayImage,
    /// The raw images are due (`image_raw`, `camera_info`).
    pub raw: bool,
    /// The overlay is due (`markers/image`), with what it shows.
    pub overlay: Option<Overlay>,
    /// The overlay once drawn ([`FrameImages::overlay_image`]): drawn once for every output.
    pub drawn: OnceLock<RgbImage>,
}

impl FrameImages {
    /// The overlay drawn (on the first call; the calling output's thread pays for it), titled
    /// with the frame's sequence number; `None` when it is not due.
    pub fn overlay_image(&self, seq: u64) -> Option<&RgbImage> {
        let o = self.overlay.as_ref()?;
        Some(
            self.drawn
                .get_or_init(|| o.draw(&format!("FRAME {seq}"), &self.left, &self.right)),
        )
    }
}

impl MarkerCloud {
    /// The header stamp of this frame's messages: the source's own, else the capture time.
    pub fn stamp(&self) -> SystemTime {
        self.stamp.unwrap_or(self.capture)
    }

    /// Markers with a position in this frame.
    pub fn tracked(&self) -> usize {
        self.points.iter().filter(|p| p.position.is_some()).count()
    }
}

/// Where the calibration in use came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CalibrationSource {
    /// Self-calibrated from the markers at start-up or on request (passed the quality gate).
    Fresh,
    /// The last good calibration file, because self-calibration failed or was not run.
    LastGood,
    /// The `[startup] reference` calibration, because there was neither a fresh nor a last good
    /// one.
    Reference,
    /// The configuration's nominal values: no calibration is available (a loud warning).
    Nominal,
}

/// The calibration the pipeline reconstructs with.
#[derive(Clone, Debug, PartialEq)]
pub struct CalibrationStatus {
    pub source: CalibrationSource,
    /// Method name as in the calibration file ("mbsc", "ummr", "nominal", ...).
    pub method: String,
    /// Residual of the calibration (RMS, mm for MBSC); NaN when there is none.
    pub residual: f64,
    /// The mean 3D error (mm) the calibration's own uncertainty puts on points of the gel
    /// ([`crate::calibration::predict`]); NaN where it is not known (a file without it), infinite
    /// where unbounded.
    pub predicted_error_mm: f64,
    /// When the calibration was made (its file's timestamp; start-up for nominal).
    pub created: SystemTime,
}

/// Severity of a health snapshot, as diagnostic_msgs/DiagnosticStatus levels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Ok,
    Warn,
    Error,
}

/// A snapshot of the pipeline's health, published about once a second.
#[derive(Clone, Debug, PartialEq)]
pub struct Health {
    pub level: Level,
    /// One line for a person: what is wrong, or "ok".
    pub message: String,
    /// Name of the frame source (`"sim"`, `"replay <dir>"`, `"v4l2 /dev/video0+/dev/video2"`).
    pub source: String,
    /// Published frames per second over the last interval.
    pub frame_rate_hz: f64,
    /// Capture-to-publish latency over the last interval.
    pub latency_p50: Duration,
    pub latency_p99: Duration,
    /// Counters since start-up.
    pub frames_captured: u64,
    pub frames_published: u64,
    /// Dropped because a stage was busy (bounded queues drop the oldest frame).
    pub frames_dropped: u64,
    /// Skipped because the frame was unreadable (truncated, corrupt) or the source failed.
    pub frames_skipped: u64,
    pub markers_tracked: usize,
    pub markers_total: usize,
    pub calibration: CalibrationStatus,
    pub recalibrating: bool,
    /// Log writes dropped because standard error could not be written (see
    /// [`super::log::LogWriter`]).
    pub log_writes_dropped: u64,
    /// The start-up has not finished (no rest shape, no calibration yet): `message` says what
    /// it is doing, and the rates and markers mean nothing yet.
    pub starting: bool,
}

/// The answer to a [`Command`], as std_srvs/Trigger's response.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CommandReply {
    pub success: bool,
    pub message: String,
}

/// A request from an output (a ROS service) to the pipeline.
#[derive(Debug)]
pub enum Command {
    /// Run MBSC in the background on fresh rest frames, keep publishing with the old
    /// calibration, and swap the new one in atomically. Refused while the gel is in contact or a
    /// calibration is running. The reply comes when the calibration has finished (or was
    /// refused) and names the new residual.
    Recalibrate {
        reply: oneshot::Sender<CommandReply>,
    },
    /// Take the current shape as the rest shape for displacements.
    ResetReference {
        reply: oneshot::Sender<CommandReply>,
    },
}

/// Why an output could not publish.
#[derive(Debug, thiserror::Error)]
#[error("{output}: {reason}")]
pub struct OutputError {
    /// Which output (`"ros"`, `"mcap <file>"`).
    pub output: String,
    pub reason: String,
}

/// A consumer of the pipeline's results.
pub trait Output: Send {
    /// Publishes one frame. Must not block for long; an output that cannot keep up drops.
    fn publish_cloud(&mut self, cloud: &MarkerCloud) -> Result<(), OutputError>;
    /// Publishes a health snapshot (about 1 Hz).
    fn publish_health(&mut self, health: &Health) -> Result<(), OutputError>;
    /// Publishes a frame's images (called after [`Output::publish_cloud`] for clouds that
    /// carry them). Must not block: an output that publishes them hands them to a thread of
    /// its own.
    fn publish_images(&mut self, _cloud: &MarkerCloud) -> Result<(), OutputError> {
        Ok(())
    }
    /// Flushes and closes (end of an MCAP file). Called once on shutdown.
    fn finish(&mut self) -> Result<(), OutputError> {
        Ok(())
    }
}
