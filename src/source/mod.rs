//! Frame sources of the daemon: where stereo frames come from, behind one interface.
//!
//! A [`Source`] hands out [`Frame`]s: two 8-bit grey images stamped with the system time at
//! capture and a sequence number; or [`EncodedFrame`]s, whose images are still compressed (a
//! recording's PNG files, a camera's MJPEG buffers), which the pipeline decodes on threads of
//! its own, left and right in parallel, while the previous frame is detected. Sources block (they
//! wait for a camera, a render, or the recording's clock), so the pipeline drives each one from a
//! dedicated thread.
//!
//! - [`sim`]: the live simulated sensor (rest frames, then a looping press script).
//! - [`replay`]: a recording directory, in real time, as fast as possible, or looped; unreadable
//!   frames are skipped and reported ([`Next::Skipped`]).
//! - [`convert`]: camera pixel formats (YUYV, GREY, MJPEG) to grey, side-by-side splitting and
//!   the pairing of two cameras' buffers by timestamp; pure functions, testable without cameras.
//! - `v4l2` (cargo feature `v4l2`): Video4Linux cameras.
//!
//! A source that fails ([`SourceError`]) is reopened with [`Backoff`] by the pipeline.
//!
//! Each source's configuration lives with it: [`sim::SimSourceConfig`],
//! [`replay::ReplayConfig`], and [`V4l2Config`] here (so that every build reads a `v4l2`
//! configuration, with or without the feature); the daemon configuration
//! (`crate::pipeline::config`) composes them. What a source reads while running comes through
//! a trait of its own ([`TimestampOffset`]), so that sources import nothing of the pipeline.

pub mod convert;
pub mod replay;
pub mod sim;
#[cfg(feature = "v4l2")]
pub mod v4l2;

/// The one frame type, from the recording format: sources stamp it at capture
/// ([`Frame::capture`]) and number it ([`Frame::seq`]).
pub use crate::recording::Frame;

use crate::recording::{FrameFile, GrayImage};
use convert::PixelFormat;
use std::sync::atomic::{AtomicI64, Ordering};
use std::time::{Duration, SystemTime};

/// Cameras of a `v4l2` source (the daemon configuration's `[source] kind = "v4l2"`). Here and
/// not in `v4l2`, which is behind its cargo feature: a configuration naming V4L2 cameras is
/// read and checked by every build.
#[derive(Clone, Debug, PartialEq)]
pub struct V4l2Config {
    pub devices: V4l2Devices,
    pub format: PixelFormat,
    /// Size of one camera image (the device's is twice as wide when side by side).
    pub width: u32,
    pub height: u32,
    pub rate_hz: f64,
    pub pair_tolerance: Duration,
}

#[derive(Clone, Debug, PartialEq)]
pub enum V4l2Devices {
    Pair { left: String, right: String },
    SideBySide(String),
}

/// The offset (ns) a V4L2 source adds to every buffer time stamp (`source.timestamp_offset`),
/// read per frame because it may change at run time: the pipeline's `Tunables` (set from a ROS
/// parameter) is one, a plain [`AtomicI64`] another.
pub trait TimestampOffset: Send + Sync {
    fn timestamp_offset_ns(&self) -> i64;
}

impl TimestampOffset for AtomicI64 {
    fn timestamp_offset_ns(&self) -> i64 {
        self.load(Ordering::Relaxed)
    }
}

/// One camera image as a source read it.
#[derive(Debug)]
pub enum Encoded {
    /// Already grey (rendered, or a GREY or YUYV buffer converted while the camera held it).
    Gray(GrayImage),
    /// A recording's PNG file, as [`crate::recording::Recording::read_files`] read it.
    Png(FrameFile),
    /// One MJPEG buffer of the named camera.
    Jpeg { bytes: Vec<u8>, camera: String },
}

/// The images of an [`EncodedFrame`].
#[derive(Debug)]
pub enum Images {
    Pair(Encoded, Encoded),
    /// One image with the left camera's in its left half.
    SideBySide(Encoded),
}

/// A stereo frame as read, before decoding ([`Encoded::decode`] turns each image to grey).
#[derive(Debug)]
pub struct EncodedFrame {
    /// As [`Frame::seq`].
    pub seq: u64,
    /// As [`Frame::capture`].
    pub capture: SystemTime,
    /// As [`Frame::stamp`].
    pub stamp: Option<SystemTime>,
    pub images: Images,
}

impl From<Frame> for EncodedFrame {
    fn from(f: Frame) -> Self {
        Self {
            seq: f.seq,
            capture: f.capture,
            stamp: f.stamp,
            images: Images::Pair(Encoded::Gray(f.left), Encoded::Gray(f.right)),
        }
    }
}

/// What a source produced.
#[derive(Debug)]
pub enum Next {
    Frame(Frame),
    /// A frame whose images the pipeline decodes.
    Encoded(EncodedFrame),
    /// A frame could not be used (truncated, corrupt); the stream goes on.
    Skipped {
        seq: u64,
        reason: String,
    },
    /// The stream ended (a recording played once).
    End,
}

/// A source failed as a whole (device unplugged, recording gone); the pipeline reopens it.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("{source_name}: cannot open: {reason}")]
    Open { source_name: String, reason: String },
    #[error("{source_name}: read failed: {reason}")]
    Read { source_name: String, reason: String },
}

/// A blocking producer of stereo frames.
pub trait Source: Send {
    /// A name for logs and health ("sim tip", "replay DIR", "v4l2 /dev/video0+/dev/video2").
    fn name(&self) -> String;
    /// Size of one camera image.
    fn image_size(&self) -> (u32, u32);
    /// The next frame, waiting for it as the source's pace requires.
    fn next(&mut self) -> Result<Next, SourceError>;
    /// Closes and opens again after a failure; an error means try again later.
    fn reopen(&mut self) -> Result<(), SourceError>;
    /// Whether the source can wait for the pipeline (a recording replayed as fast as possible):
    /// then a full queue holds the source back instead of dropping frames. Live sources cannot
    /// wait, so they drop the oldest frame.
    fn can_wait(&self) -> bool {
        false
    }
    /// Whether the source can wait for the pipeline's start-up (a recording, or the simulator,
    /// even in real time): the start-up's rest frames must all reach it, or a recording that
    /// begins with just enough of them is pressed before they are in. Live cameras cannot.
    fn can_wait_at_startup(&self) -> bool {
        self.can_wait()
    }
    /// The pipeline held the source back this long: a real-time source shifts its schedule by
    /// it, instead of catching up in a burst that would be dropped.
    fn held_back(&mut self, _by: std::time::Duration) {}
}

/// Exponential backoff between reopen attempts: `initial`, doubled each failure up to `max`,
/// back to `initial` after a success.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Backoff {
    pub initial: Duration,
    pub max: Duration,
    current: Duration,
}

impl Backoff {
    pub fn new(initial: Duration, max: Duration) -> Self {
        Self {
            initial,
            max: max.max(initial),
            current: initial,
        }
    }

    /// The wait before the next attempt (and doubles the one after).
    pub fn next_delay(&mut self) -> Duration {
        let d = self.current;
        self.current = (self.current * 2).min(self.max);
        d
    }

    /// The wait [`Backoff::next_delay`] will give, without advancing.
    pub fn upcoming(&self) -> Duration {
        self.current
    }

    /// After a success.
    pub fn reset(&mut self) {
        self.current = self.initial;
    }
}

impl Default for Backoff {
    fn default() -> Self {
        Self::new(Duration::from_millis(100), Duration::from_secs(5))
    }
}

/// Sleeps until `deadline`, waking every `step` to check `stop`; returns false if stopped.
pub fn sleep_until(
    deadline: std::time::Instant,
    stop: &std::sync::atomic::AtomicBool,
    step: Duration,
) -> bool {
    loop {
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            return false;
        }
        let now = std::time::Instant::now();
        if now >= deadline {
            return true;
        }
        std::thread::sleep((deadline - now).min(step));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_to_its_cap_and_resets() {
        let mut b = Backoff::new(Duration::from_millis(10), Duration::from_millis(35));
        let d: Vec<u128> = (0..4).map(|_| b.next_delay().as_millis()).collect();
        assert_eq!(d, vec![10, 20, 35, 35]);
        b.reset();
        assert_eq!(b.next_delay().as_millis(), 10);
    }
}
