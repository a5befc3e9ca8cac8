//! Replay of a recording directory ([`crate::recording`]) as a live source: in real time (the
//! manifest's time stamps), as fast as possible, or looped: pacing, loops and stamps on top of
//! the recording's one frame reader ([`Recording::read_files`]), whose files the pipeline's
//! decode stage decodes; a frame that cannot be read or decoded (missing,
//! truncated, corrupt, wrong size) is skipped with its reason, not fatal.

use super::{sleep_until, Encoded, EncodedFrame, Images, Next, Source, SourceError};
use crate::recording::{stamp_time, FrameFiles, Recording, RecordingError};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

/// A real-time replay's wait for its next frame beyond which it logs why nothing comes.
const LONG_WAIT: Duration = Duration::from_secs(5);

/// How fast a recording is played.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pace {
    /// At the manifest's time stamps.
    RealTime,
    /// As fast as the pipeline takes frames.
    Fast,
}

/// What a replayed frame is stamped with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stamps {
    /// The recording's own time stamps (seconds from its start, as times from the Unix epoch,
    /// plus one pass per completed loop), so that published stamps can be compared with the
    /// recording.
    Recorded,
    /// When the frame is read.
    Now,
}

impl Stamps {
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "recorded" => Some(Stamps::Recorded),
            "now" => Some(Stamps::Now),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Stamps::Recorded => "recorded",
            Stamps::Now => "now",
        }
    }
}

/// A replay source (the daemon configuration's `[source] kind = "replay"`).
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayConfig {
    /// The recording directory.
    pub dir: PathBuf,
    pub pace: Pace,
    /// Start again from the first frame after the last.
    pub looped: bool,
    pub stamps: Stamps,
}

/// A recording played as a source.
#[derive(Debug)]
pub struct ReplaySource {
    dir: PathBuf,
    rec: Recording,
    pace: Pace,
    looped: bool,
    stamps: Stamps,
    /// Next frame index and completed loops.
    index: usize,
    loops: u64,
    /// When frame 0 of the current loop is due.
    start: Option<Instant>,
    stop: Arc<AtomicBool>,
}

impl ReplaySource {
    /// Opens a recording; `stop` interrupts the real-time waits.
    pub fn open(
        dir: impl AsRef<Path>,
        pace: Pace,
        looped: bool,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, RecordingError> {
        let dir = dir.as_ref().to_path_buf();
        let rec = Recording::open(&dir)?;
        if rec.is_empty() {
            return Err(RecordingError::NotARecording {
                dir,
                reason: "the recording has no frames".into(),
            });
        }
        Ok(Self {
            dir,
            rec,
            pace,
            looped,
            stamps: Stamps::Now,
            index: 0,
            loops: 0,
            start: None,
            stop,
        })
    }

    /// Opens the configured recording; `stop` interrupts the real-time waits.
    pub fn from_config(cfg: &ReplayConfig, stop: Arc<AtomicBool>) -> Result<Self, RecordingError> {
        Ok(Self::open(&cfg.dir, cfg.pace, cfg.looped, stop)?.with_stamps(cfg.stamps))
    }

    /// Stamps frames with the recording's time stamps instead of when they are read.
    pub fn with_stamps(mut self, stamps: Stamps) -> Self {
        self.stamps = stamps;
        self
    }

    pub fn recording(&self) -> &Recording {
        &self.rec
    }

    /// Length of one pass in seconds (last stamp plus one frame interval).
    fn pass_seconds(&self) -> f64 {
        let last = self.rec.stamp(self.rec.len() - 1).unwrap_or(0.0);
        let first = self.rec.stamp(0).unwrap_or(0.0);
        last - first + 1.0 / self.rec.frame_rate().max(1e-3)
    }
}

impl Source for ReplaySource {
    fn can_wait(&self) -> bool {
        // "As fast as possible" means as fast as the pipeline takes frames: none is dropped.
        self.pace != Pace::RealTime
    }

    fn held_back(&mut self, by: Duration) {
        if let Some(s) = self.start.as_mut() {
            *s += by;
        }
    }

    fn can_wait_at_startup(&self) -> bool {
        true
    }

    fn name(&self) -> String {
        format!("replay {}", self.dir.display())
    }

    fn image_size(&self) -> (u32, u32) {
        let s = self.rec.image_size();
        (s.width, s.height)
    }

    fn next(&mut self) -> Result<Next, SourceError> {
        if self.index >= self.rec.len() {
            if !self.looped {
                return Ok(Next::End);
            }
            self.index = 0;
            self.loops += 1;
            let pass = Duration::from_secs_f64(self.pass_seconds());
            if let Some(s) = self.start.as_mut() {
                *s += pass;
            }
        }
        let i = self.index;
        self.index += 1;
        let seq = self.loops * self.rec.len() as u64 + i as u64;
        if self.pace == Pace::RealTime {
            let t0 = self.rec.stamp(0).unwrap_or(0.0);
            let due = self.rec.stamp(i).unwrap_or(t0) - t0;
            let start = *self.start.get_or_insert_with(Instant::now);
            let deadline = start + Duration::from_secs_f64(due.max(0.0));
            let wait = deadline.saturating_duration_since(Instant::now());
            // Stamps may step up to an hour (limits::MAX_FRAME_GAP_S): say why nothing comes.
            if wait > LONG_WAIT {
                tracing::info!(
                    "replay: frame {i} is due in {:.1} s, by the recording's time stamps",
                    wait.as_secs_f64()
                );
            }
            if !sleep_until(deadline, &self.stop, Duration::from_millis(50)) {
                return Ok(Next::End);
            }
        }
        // The files are read here and decoded by the pipeline's decode stage.
        let images = self.rec.read_files(i).map(|files| match files {
            FrameFiles::Pair(l, r) => Images::Pair(Encoded::Png(l), Encoded::Png(r)),
            FrameFiles::SideBySide(both) => Images::SideBySide(Encoded::Png(both)),
        });
        let stamp = match self.stamps {
            Stamps::Recorded => stamp_time(
                self.rec.stamp(i).unwrap_or(0.0) + self.loops as f64 * self.pass_seconds(),
            ),
            Stamps::Now => None,
        };
        match images {
            Ok(images) => Ok(Next::Encoded(EncodedFrame {
                seq,
                capture: SystemTime::now(),
                stamp,
                images,
            })),
            // A frame's own problem skips it; anything else (the directory gone) fails the source.
            Err(e @ RecordingError::Frame { .. }) => Ok(Next::Skipped {
                seq,
                reason: e.to_string(),
            }),
            Err(e) => Err(SourceError::Read {
                source_name: self.name(),
                reason: e.to_string(),
            }),
        }
    }

    fn reopen(&mut self) -> Result<(), SourceError> {
        self.rec = Recording::open(&self.dir).map_err(|e| SourceError::Open {
            source_name: format!("replay {}", self.dir.display()),
            reason: e.to_string(),
        })?;
        if self.index > self.rec.len() {
            self.index = self.rec.len();
        }
        Ok(())
    }
}
