//! The on-disk recording format that every tool reads: stereo frames from a real sensor or the
//! simulator, with optional ground truth.
//!
//! # Recording format (version 1)
//!
//! A recording is a directory:
//!
//! ```text
//! my-recording/
//!   manifest.json          what the recording is (below)
//!   frames/000000_left.png  frame 0, left camera   (layout "pair")
//!   frames/000000_right.png frame 0, right camera
//!   frames/000001_left.png  ...
//!   truth/000000.json       optional ground truth of frame 0 (simulated recordings)
//! ```
//!
//! Frame files are numbered from 0 with six digits. With layout `"side_by_side"`, as single-device
//! stereo cameras deliver, each frame is one image `frames/NNNNNN.png` twice as wide as a camera
//! image, the left camera in the left half. Images are 8-bit PNGs; colour or 16-bit PNGs are
//! accepted and converted to 8-bit grey on read. Every frame image must have the size given in the
//! manifest (which must match the cameras of the embedded configuration).
//!
//! `manifest.json`:
//!
//! ```json
//! {
//!   "format": "gelstereo-recording",
//!   "version": 1,
//!   "sensor_config": "[sensor]\nname = \"GelStereo Tip\"\n...",
//!   "image": { "width": 640, "height": 480 },
//!   "frame_rate": 30.0,
//!   "layout": "pair",
//!   "frames": [ { "index": 0, "stamp_s": 0.0 }, { "index": 1, "stamp_s": 0.0333 } ],
//!   "scene": "press",
//!   "true_values": { "mu1": 1.468, "mu2": 1.405, "d_xy": 21.0, "z_x": -0.011, "z_y": 0.0157 },
//!   "simulation": { "seed": 1, "perturbed": false, "noise_sigma": 2.0, "...": "..." }
//! }
//! ```
//!
//! - `format` and `version` identify the file; readers reject other formats and newer versions.
//! - `sensor_config` is a full copy of the sensor configuration TOML text the recording was made
//!   with, so a recording is self-contained (a configuration that imports its cameras from other
//!   files still refers to them, relative to the recording directory).
//! - `image` is the size of one camera image; `frame_rate` is nominal (frames per second).
//! - `frames` lists every frame with its time stamp in seconds from the start of the recording
//!   (or from the Unix epoch), non-decreasing and bounded ([`stamp_problem`]); indices run 0, 1,
//!   2, ... in order.
//! - `scene` (`rest`, `press`, `checkerboard`, `air`, `probe`), `true_values` (the geometry values
//!   the simulator rendered with) and `simulation` (the simulator's settings) are present for
//!   simulated recordings and absent or `null` for real sensors. A checkerboard recording's
//!   `simulation` also says how its boards were posed: `boards_on_contact` (laid flat on a flat
//!   contact, which `calibrate ummr --on-contact` needs) and, on flat designs,
//!   `board_tilt_max_deg` and `board_depth_max_mm`.
//!
//! `truth/NNNNNN.json` (optional, one per frame):
//!
//! ```json
//! {
//!   "index": 0,
//!   "markers": [ { "id": 17, "position": [1.0, -2.0, 27.1], "left": [301.2, 198.7], "right": null } ],
//!   "corners": [ { "row": 0, "col": 0, "position": [..], "left": [..], "right": [..] } ],
//!   "probe": { "position": [..], "left": [..], "right": [..], "depth_mm": 1.5, "surface_point": [..] },
//!   "indenters": [ { "kind": "sphere", "size_mm": 4.0, "contact_point": [..], "normal": [..],
//!                    "depth_mm": 2.0, "shear": [0.1, 0.0, 0.0] } ],
//!   "board_pose": { "rotation": [[..],[..],[..]], "translation": [..] }
//! }
//! ```
//!
//! Positions are millimetres in the left camera frame (x right, y down, z forward); `left` and
//! `right` are the exact sub-pixel projections (raw, distorted pixels, (0, 0) the centre of the
//! top-left pixel), `null` where the point is not visible in that camera. Markers carry their id in
//! the configuration's marker layout; corners their (row, col) among the board's inner corners.
//! Every list may be empty and every object may be missing.
//!
//! Readers work on recordings without any truth (real sensors). A missing, truncated or
//! mismatched frame (wrong size, unreadable PNG) is an error naming the frame and the file.
//!
//! [`Recording::read_files`] is the one reader of frame files (each capped at what a PNG of its
//! size needs), which [`Recording::frame`] decodes and the daemon's replay source paces; the
//! [`Frame`] it gives is the one frame type, which the daemon's sources hand on too.

pub mod harness;

use crate::config::{ConfigError, SensorConfig};
use crate::geometry::math::{Mat3, Real, Vec2, Vec3};
use crate::limits;
use crate::sensor::Values;
use image::ImageEncoder;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

pub use image::GrayImage;

/// The `format` string of a manifest.
pub const FORMAT: &str = "gelstereo-recording";
/// The newest format version this crate reads and the one it writes.
pub const VERSION: u32 = 1;

/// How the two camera images of a frame are stored.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// `frames/NNNNNN_left.png` and `frames/NNNNNN_right.png`.
    #[default]
    Pair,
    /// One image `frames/NNNNNN.png`, left camera in the left half.
    SideBySide,
}

/// Size of one camera image.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageSize {
    pub width: u32,
    pub height: u32,
}

/// One frame's entry in the manifest.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameEntry {
    pub index: usize,
    pub stamp_s: Real,
}

/// `manifest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    /// Full text of the sensor configuration (TOML).
    pub sensor_config: String,
    pub image: ImageSize,
    pub frame_rate: Real,
    #[serde(default)]
    pub layout: Layout,
    pub frames: Vec<FrameEntry>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub true_values: Option<Values>,
    /// Free-form simulator settings (seed, noise, perturbation, shell deviation...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simulation: Option<serde_json::Value>,
}

/// Ground truth of one marker.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MarkerTruth {
    pub id: u32,
    pub position: Vec3,
    pub left: Option<Vec2>,
    pub right: Option<Vec2>,
}

/// Ground truth of one inner board corner.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CornerTruth {
    pub row: u32,
    pub col: u32,
    pub position: Vec3,
    pub left: Option<Vec2>,
    pub right: Option<Vec2>,
}

/// Ground truth of the probe dot.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProbeTruth {
    pub position: Vec3,
    pub left: Option<Vec2>,
    pub right: Option<Vec2>,
    /// Indentation depth along the inward surface normal (mm).
    pub depth_mm: Real,
    /// Where the probe touches the undeformed surface.
    pub surface_point: Vec3,
}

/// An indenter pressing the gel in this frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IndenterTruth {
    /// `sphere` or `flat`.
    pub kind: String,
    /// Sphere radius or flat face radius (mm).
    pub size_mm: Real,
    /// Contact point on the undeformed surface.
    pub contact_point: Vec3,
    /// Outward surface normal there (the indenter presses along its opposite).
    pub normal: Vec3,
    pub depth_mm: Real,
    /// Tangential slide of the indenter while pressed (mm).
    pub shear: Vec3,
}

/// A rigid pose (board frame to left camera frame).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseTruth {
    /// Row-major rotation.
    pub rotation: [[Real; 3]; 3],
    pub translation: Vec3,
}

impl PoseTruth {
    pub fn new(rotation: &Mat3, translation: Vec3) -> Self {
        Self {
            rotation: std::array::from_fn(|i| std::array::from_fn(|j| rotation[(i, j)])),
            translation,
        }
    }
}

/// `truth/NNNNNN.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameTruth {
    pub index: usize,
    #[serde(default)]
    pub markers: Vec<MarkerTruth>,
    #[serde(default)]
    pub corners: Vec<CornerTruth>,
    #[serde(default)]
    pub probe: Option<ProbeTruth>,
    #[serde(default)]
    pub indenters: Vec<IndenterTruth>,
    #[serde(default)]
    pub board_pose: Option<PoseTruth>,
}

/// One stereo frame: what [`Recording::frame`] gives the recording tools and what the daemon's
/// sources hand through its pipeline (`source` re-exports it), so a frame keeps one shape from
/// the file or camera to the published cloud. The images are the frame's own, moved from stage
/// to stage, never copied.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Position in the stream, from 0: a recording's frame index. A replayed recording numbers
    /// frames by their index (plus the recording's length per completed loop), skipped frames
    /// included, so `seq % len` is the frame's index in the recording.
    pub seq: u64,
    /// When the frame was captured (read, rendered): what latency is measured from, and the
    /// stamp of every downstream message unless `stamp` gives another.
    pub capture: SystemTime,
    /// The frame's own time stamp when it has one that is not the capture time: a recording's
    /// ([`stamp_time`] of the manifest's `stamp_s`, when a system time can hold it).
    pub stamp: Option<SystemTime>,
    pub left: GrayImage,
    pub right: GrayImage,
}

/// Why a frame's time stamp `stamp_s` cannot follow the previous frame's (`None` for the first
/// frame), or `None` when it can: stamps are finite, 0 to [`limits::MAX_FRAME_STAMP_S`], and
/// non-decreasing by at most [`limits::MAX_FRAME_GAP_S`] a frame. The reader and the writer both
/// ask it, so a recording we write is one we read.
pub fn stamp_problem(previous: Option<Real>, stamp_s: Real) -> Option<String> {
    if !stamp_s.is_finite() {
        return Some(format!("{stamp_s:?} is not a finite number of seconds"));
    }
    if !(0.0..=limits::MAX_FRAME_STAMP_S).contains(&stamp_s) {
        return Some(format!(
            "{stamp_s:?} is outside 0 to {:e} s",
            limits::MAX_FRAME_STAMP_S
        ));
    }
    let p = previous?;
    if stamp_s < p {
        return Some(format!(
            "{stamp_s:?} is earlier than the previous frame's {p:?}: stamps must not decrease"
        ));
    }
    if stamp_s - p > limits::MAX_FRAME_GAP_S {
        return Some(format!(
            "{stamp_s:?} is {:?} s after the previous frame's {p:?}, more than the {} s a replay would wait",
            stamp_s - p,
            limits::MAX_FRAME_GAP_S
        ));
    }
    None
}

/// A manifest time stamp (seconds from the start of the recording) as a time from the Unix
/// epoch, as recorded frames are stamped (a stamp before the start is the start); `None` for a
/// stamp no system time can hold (the manifest's stamps are bounded, [`stamp_problem`], but a
/// replay adds a pass per loop), which leaves the frame stamped with its capture time.
pub fn stamp_time(stamp_s: Real) -> Option<SystemTime> {
    let d = Duration::try_from_secs_f64(stamp_s.max(0.0)).ok()?;
    SystemTime::UNIX_EPOCH.checked_add(d)
}

/// One image file of a frame as read, not yet decoded ([`FrameFile::decode`]); its frame index
/// and path name it in errors.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameFile {
    pub index: usize,
    pub file: PathBuf,
    pub bytes: Vec<u8>,
}

impl FrameFile {
    /// The file's PNG as 8-bit grey of `width` x `height` ([`decode_gray`]).
    pub fn decode(&self, width: u32, height: u32) -> Result<GrayImage, RecordingError> {
        decode_gray(self.index, &self.file, &self.bytes, width, height)
    }
}

/// The image files of one frame, as the recording's layout stores them.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameFiles {
    Pair(FrameFile, FrameFile),
    /// One file twice as wide as a camera image, the left camera in its left half.
    SideBySide(FrameFile),
}

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{}: not a recording directory: {reason}", dir.display())]
    NotARecording { dir: PathBuf, reason: String },
    #[error("{}: {reason}", file.display())]
    Manifest { file: PathBuf, reason: String },
    #[error("{}: the embedded sensor configuration is invalid: {source}", file.display())]
    Config {
        file: PathBuf,
        #[source]
        source: ConfigError,
    },
    #[error("frame {index}: {}: {reason}", file.display())]
    Frame {
        index: usize,
        file: PathBuf,
        reason: String,
    },
    #[error("frame {index}: no such frame (the recording has {len})")]
    OutOfRange { index: usize, len: usize },
    #[error("truth of frame {index}: {}: {reason}", file.display())]
    Truth {
        index: usize,
        file: PathBuf,
        reason: String,
    },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Write(String),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RecordingError + '_ {
    move |source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Path of a frame image inside a recording directory: `side` is `Some("left")`, `Some("right")`
/// or `None` for a side-by-side image.
pub fn frame_path(dir: &Path, index: usize, side: Option<&str>) -> PathBuf {
    match side {
        Some(s) => dir.join("frames").join(format!("{index:06}_{s}.png")),
        None => dir.join("frames").join(format!("{index:06}.png")),
    }
}

/// Path of a frame's truth file.
pub fn truth_path(dir: &Path, index: usize) -> PathBuf {
    dir.join("truth").join(format!("{index:06}.json"))
}

/// A recording opened for reading.
#[derive(Clone, Debug)]
pub struct Recording {
    dir: PathBuf,
    manifest: Manifest,
    config: SensorConfig,
}

impl Recording {
    /// Opens a recording directory: reads and checks the manifest and the embedded configuration,
    /// and checks that every frame file exists (decoding happens in [`frame`](Self::frame)).
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, RecordingError> {
        let dir = dir.as_ref().to_path_buf();
        let file = dir.join("manifest.json");
        if !dir.is_dir() {
            return Err(RecordingError::NotARecording {
                dir,
                reason: "no such directory".into(),
            });
        }
        let text = match limits::read_to_string(&file, limits::MAX_MANIFEST_BYTES) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(RecordingError::NotARecording {
                    dir,
                    reason: match limits::not_a_file(&file) {
                        Some(why) if why != "file is missing" => format!("manifest.json {why}"),
                        _ => "manifest.json is missing".into(),
                    },
                })
            }
            Err(source) => return Err(RecordingError::Io { path: file, source }),
        };
        let bad = |reason: String| RecordingError::Manifest {
            file: file.clone(),
            reason,
        };
        let manifest: Manifest =
            limits::json_from_str(&text).map_err(|e| bad(format!("not a valid manifest: {e}")))?;
        if manifest.format != FORMAT {
            return Err(bad(format!(
                "format is `{}`, expected `{FORMAT}`",
                manifest.format
            )));
        }
        if manifest.version == 0 || manifest.version > VERSION {
            return Err(bad(format!(
                "format version {} is not supported (this reader knows 1 to {VERSION})",
                manifest.version
            )));
        }
        if manifest.image.width == 0 || manifest.image.height == 0 {
            return Err(bad("image size must be positive".into()));
        }
        // The embedded configuration caps its cameras, and the sizes must agree (below); this
        // says so before that configuration is parsed.
        if manifest.image.width > limits::MAX_IMAGE_SIDE
            || manifest.image.height > limits::MAX_IMAGE_SIDE
        {
            return Err(bad(format!(
                "image size {}x{} is larger than {} pixels a side",
                manifest.image.width,
                manifest.image.height,
                limits::MAX_IMAGE_SIDE
            )));
        }
        if !(manifest.frame_rate > 0.0 && manifest.frame_rate.is_finite()) {
            return Err(bad(format!(
                "frame_rate {} must be positive",
                manifest.frame_rate
            )));
        }
        if manifest.frames.len() > limits::MAX_RECORDING_FRAMES {
            return Err(bad(format!(
                "{} frames, more than the {} a recording may have",
                manifest.frames.len(),
                limits::MAX_RECORDING_FRAMES
            )));
        }
        for (k, f) in manifest.frames.iter().enumerate() {
            if f.index != k {
                return Err(bad(format!(
                    "frames[{k}] has index {}; indices must run 0, 1, 2, ...",
                    f.index
                )));
            }
            let previous = k.checked_sub(1).map(|j| manifest.frames[j].stamp_s);
            if let Some(reason) = stamp_problem(previous, f.stamp_s) {
                return Err(bad(format!("frames[{k}].stamp_s {reason}")));
            }
        }
        let cfg_name = file.with_file_name("manifest.json#sensor_config");
        let config =
            SensorConfig::from_toml(&manifest.sensor_config, &cfg_name).map_err(|source| {
                RecordingError::Config {
                    file: file.clone(),
                    source,
                }
            })?;
        for (side, cam) in [("left", &config.rig.left), ("right", &config.rig.right)] {
            if (cam.width, cam.height) != (manifest.image.width, manifest.image.height) {
                return Err(bad(format!(
                    "image size {}x{} differs from the {side} camera's {}x{} in the embedded configuration",
                    manifest.image.width, manifest.image.height, cam.width, cam.height
                )));
            }
        }
        let rec = Self {
            dir,
            manifest,
            config,
        };
        for i in 0..rec.len() {
            for p in rec.frame_files(i) {
                if let Some(reason) = limits::not_a_file(&p) {
                    return Err(RecordingError::Frame {
                        index: i,
                        file: p,
                        reason,
                    });
                }
            }
        }
        Ok(rec)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.manifest.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.manifest.frames.is_empty()
    }

    /// The sensor configuration parsed from the embedded copy.
    pub fn config(&self) -> SensorConfig {
        self.config.clone()
    }

    /// The embedded configuration without cloning.
    pub fn config_ref(&self) -> &SensorConfig {
        &self.config
    }

    pub fn image_size(&self) -> ImageSize {
        self.manifest.image
    }

    pub fn frame_rate(&self) -> Real {
        self.manifest.frame_rate
    }

    pub fn layout(&self) -> Layout {
        self.manifest.layout
    }

    pub fn scene(&self) -> Option<&str> {
        self.manifest.scene.as_deref()
    }

    /// The geometry values a simulated recording was rendered with.
    pub fn true_values(&self) -> Option<&Values> {
        self.manifest.true_values.as_ref()
    }

    /// Time stamp of a frame (seconds from the start).
    pub fn stamp(&self, index: usize) -> Result<Real, RecordingError> {
        self.entry(index).map(|e| e.stamp_s)
    }

    fn entry(&self, index: usize) -> Result<&FrameEntry, RecordingError> {
        self.manifest
            .frames
            .get(index)
            .ok_or(RecordingError::OutOfRange {
                index,
                len: self.len(),
            })
    }

    /// The image files of a frame.
    pub fn frame_files(&self, index: usize) -> Vec<PathBuf> {
        match self.manifest.layout {
            Layout::Pair => vec![
                frame_path(&self.dir, index, Some("left")),
                frame_path(&self.dir, index, Some("right")),
            ],
            Layout::SideBySide => vec![frame_path(&self.dir, index, None)],
        }
    }

    /// Reads frame `index`'s image files without decoding them: the one reader of frames, which
    /// [`frame`](Self::frame) decodes and a replay hands to the daemon's decode stage. Each file
    /// is capped at what a PNG of its size needs ([`read_frame_file`]).
    pub fn read_files(&self, index: usize) -> Result<FrameFiles, RecordingError> {
        self.entry(index)?;
        Ok(match self.manifest.layout {
            Layout::Pair => FrameFiles::Pair(
                self.read_file(index, Some("left"))?,
                self.read_file(index, Some("right"))?,
            ),
            Layout::SideBySide => FrameFiles::SideBySide(self.read_file(index, None)?),
        })
    }

    /// One image file of a frame (`side` as in [`frame_path`]), read.
    fn read_file(&self, index: usize, side: Option<&str>) -> Result<FrameFile, RecordingError> {
        let ImageSize { width, height } = self.manifest.image;
        let width = if side.is_some() { width } else { 2 * width };
        let file = frame_path(&self.dir, index, side);
        let bytes = read_frame_file(index, &file, width, height)?;
        Ok(FrameFile { index, file, bytes })
    }

    /// Reads and decodes a frame: `seq` is its index, `capture` now, `stamp` the recorded one.
    pub fn frame(&self, index: usize) -> Result<Frame, RecordingError> {
        let stamp = stamp_time(self.entry(index)?.stamp_s);
        let capture = SystemTime::now();
        let ImageSize { width, height } = self.manifest.image;
        let (left, right) = match self.manifest.layout {
            // Each image read and decoded in turn, so a bad left image is the error even when
            // the right one is bad too.
            Layout::Pair => {
                let l = self.read_file(index, Some("left"))?.decode(width, height)?;
                let r = self
                    .read_file(index, Some("right"))?
                    .decode(width, height)?;
                (l, r)
            }
            Layout::SideBySide => {
                let img = self.read_file(index, None)?.decode(2 * width, height)?;
                let (mut l, mut r) = (GrayImage::new(width, height), GrayImage::new(width, height));
                split_side_by_side(&img, &mut l, &mut r);
                (l, r)
            }
        };
        Ok(Frame {
            seq: index as u64,
            capture,
            stamp,
            left,
            right,
        })
    }

    /// The ground truth of a frame, `None` if the recording has none for it.
    pub fn truth(&self, index: usize) -> Result<Option<FrameTruth>, RecordingError> {
        self.entry(index)?;
        let file = truth_path(&self.dir, index);
        let text = match limits::read_to_string(&file, limits::MAX_TRUTH_BYTES) {
            Ok(t) => t,
            // No truth for this frame; a link to nothing is a broken truth file, said below.
            Err(e)
                if e.kind() == std::io::ErrorKind::NotFound
                    && std::fs::symlink_metadata(&file).is_err() =>
            {
                return Ok(None)
            }
            Err(e) => {
                return Err(RecordingError::Truth {
                    index,
                    file,
                    reason: e.to_string(),
                })
            }
        };
        let t: FrameTruth = limits::json_from_str(&text).map_err(|e| RecordingError::Truth {
            index,
            file: file.clone(),
            reason: format!("not valid ground truth: {e}"),
        })?;
        if t.index != index {
            return Err(RecordingError::Truth {
                index,
                file,
                reason: format!("it says it is frame {}", t.index),
            });
        }
        Ok(Some(t))
    }
}

/// Splits a side-by-side image (left camera in the left half) into two camera images, into
/// the caller's (reallocated only if their size differs): the one split of recordings and of
/// live side-by-side cameras (`source::convert` re-exports it).
pub fn split_side_by_side(both: &GrayImage, left: &mut GrayImage, right: &mut GrayImage) {
    let w = (both.width() / 2) as usize;
    let h = both.height();
    for img in [&mut *left, &mut *right] {
        if img.width() != w as u32 || img.height() != h {
            *img = GrayImage::new(w as u32, h);
        }
    }
    let full = both.width() as usize;
    for (y, row) in both.as_raw().chunks_exact(full).enumerate() {
        left.as_mut()[y * w..(y + 1) * w].copy_from_slice(&row[..w]);
        right.as_mut()[y * w..(y + 1) * w].copy_from_slice(&row[w..2 * w]);
    }
}

/// Reads frame `index`'s PNG `file` as 8-bit grey of `width` x `height`
/// ([`read_frame_file`], then [`decode_gray`]).
pub fn read_frame_png(
    index: usize,
    file: &Path,
    width: u32,
    height: u32,
) -> Result<GrayImage, RecordingError> {
    let bytes = read_frame_file(index, file, width, height)?;
    decode_gray(index, file, &bytes, width, height)
}

/// The bytes of frame `index`'s file, a PNG of `width` x `height`: a regular file of at most
/// [`limits::png_file_cap`] bytes, with the errors [`Recording::frame`] gives (what the path is
/// when it is not a regular file).
pub fn read_frame_file(
    index: usize,
    file: &Path,
    width: u32,
    height: u32,
) -> Result<Vec<u8>, RecordingError> {
    let cap = limits::png_file_cap(u64::from(width) * u64::from(height));
    limits::read(file, cap).map_err(|e| RecordingError::Frame {
        index,
        file: file.to_path_buf(),
        reason: limits::not_a_file(file).unwrap_or_else(|| format!("cannot read: {e}")),
    })
}

/// A frame file's PNG bytes as 8-bit grey of `width` x `height`, with the errors
/// [`Recording::frame`] gives. The header's size is checked before anything is allocated (so a
/// small file claiming a huge image allocates nothing), and the decoders may allocate no more
/// than that size needs. An 8-bit grey PNG (what recordings hold) decodes straight into the
/// image; any other kind through the `image` crate, by its luma.
pub fn decode_gray(
    index: usize,
    file: &Path,
    bytes: &[u8],
    width: u32,
    height: u32,
) -> Result<GrayImage, RecordingError> {
    let err = |reason: String| RecordingError::Frame {
        index,
        file: file.to_path_buf(),
        reason,
    };
    let unreadable = |e: &dyn std::fmt::Display| err(format!("not a readable PNG: {e}"));
    let cap = limits::png_file_cap(u64::from(width) * u64::from(height));
    let png_limits = png::Limits {
        bytes: usize::try_from(cap).unwrap_or(usize::MAX),
    };
    let mut decoder = png::Decoder::new_with_limits(std::io::Cursor::new(bytes), png_limits);
    decoder.set_transformations(png::Transformations::IDENTITY);
    let info = decoder.read_header_info().map_err(|e| unreadable(&e))?;
    if (info.width, info.height) != (width, height) {
        let (w, h) = (info.width, info.height);
        return Err(err(format!("image is {w}x{h}, expected {width}x{height}")));
    }
    let mut reader = decoder.read_info().map_err(|e| unreadable(&e))?;
    if reader.output_color_type() == (png::ColorType::Grayscale, png::BitDepth::Eight) {
        let mut img = GrayImage::new(width, height);
        reader.next_frame(&mut img).map_err(|e| unreadable(&e))?;
        return Ok(img);
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    let decoder = image::codecs::png::PngDecoder::with_limits(std::io::Cursor::new(bytes), limits)
        .map_err(|e| unreadable(&e))?;
    let img = image::DynamicImage::from_decoder(decoder).map_err(|e| unreadable(&e))?;
    Ok(img.into_luma8())
}

/// Encodes an 8-bit grey image as PNG bytes. The `Up` filter for every row: on the simulator's
/// noisy frames it compresses within 5% of the adaptive choice, and it is the cheapest to undo,
/// so frames decode about a third faster (replay's main cost; BENCHMARKS.md, issue 18).
pub fn encode_png(img: &GrayImage) -> Result<Vec<u8>, RecordingError> {
    let mut out = Vec::with_capacity(img.as_raw().len() / 2);
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Up,
    )
    .write_image(
        img.as_raw(),
        img.width(),
        img.height(),
        image::ExtendedColorType::L8,
    )
    .map_err(|e| RecordingError::Write(format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

/// What a new recording is, apart from its frames.
#[derive(Clone, Debug)]
pub struct RecordingHeader {
    pub sensor_config: String,
    pub image: ImageSize,
    pub frame_rate: Real,
    pub layout: Layout,
    pub scene: Option<String>,
    pub true_values: Option<Values>,
    pub simulation: Option<serde_json::Value>,
}

/// Writes a recording: frames as they come, the manifest at [`finish`](Self::finish) (and an
/// empty one at creation, so a directory being written is recognisable).
#[derive(Debug)]
pub struct RecordingWriter {
    dir: PathBuf,
    manifest: Manifest,
}

impl RecordingWriter {
    /// Creates the directory (and its parents). An existing recording there is an error unless
    /// `overwrite`, which removes its manifest, frames and truth first.
    pub fn create(
        dir: impl AsRef<Path>,
        header: RecordingHeader,
        overwrite: bool,
    ) -> Result<Self, RecordingError> {
        let dir = dir.as_ref().to_path_buf();
        if dir.join("manifest.json").exists() {
            if !overwrite {
                return Err(RecordingError::Write(format!(
                    "{}: already holds a recording (use --force to replace it)",
                    dir.display()
                )));
            }
            for sub in ["frames", "truth"] {
                let p = dir.join(sub);
                if p.exists() {
                    std::fs::remove_dir_all(&p).map_err(io_err(&p))?;
                }
            }
        }
        for sub in ["frames", "truth"] {
            let p = dir.join(sub);
            std::fs::create_dir_all(&p).map_err(io_err(&p))?;
        }
        let manifest = Manifest {
            format: FORMAT.to_string(),
            version: VERSION,
            sensor_config: header.sensor_config,
            image: header.image,
            frame_rate: header.frame_rate,
            layout: header.layout,
            frames: Vec::new(),
            scene: header.scene,
            true_values: header.true_values,
            simulation: header.simulation,
        };
        let w = Self { dir, manifest };
        w.write_manifest()?;
        Ok(w)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Frames written so far.
    pub fn len(&self) -> usize {
        self.manifest.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.manifest.frames.is_empty()
    }

    /// Appends a frame; returns its index.
    pub fn write_frame(
        &mut self,
        stamp_s: Real,
        left: &GrayImage,
        right: &GrayImage,
        truth: Option<&FrameTruth>,
    ) -> Result<usize, RecordingError> {
        let index = self.manifest.frames.len();
        let previous = self.manifest.frames.last().map(|f| f.stamp_s);
        if let Some(reason) = stamp_problem(previous, stamp_s) {
            return Err(RecordingError::Write(format!(
                "frame {index}: time stamp {reason}"
            )));
        }
        let ImageSize { width, height } = self.manifest.image;
        for (name, img) in [("left", left), ("right", right)] {
            if (img.width(), img.height()) != (width, height) {
                return Err(RecordingError::Write(format!(
                    "frame {index}: {name} image is {}x{}, the recording's size is {width}x{height}",
                    img.width(),
                    img.height()
                )));
            }
        }
        match self.manifest.layout {
            Layout::Pair => {
                for (side, img) in [("left", left), ("right", right)] {
                    let p = frame_path(&self.dir, index, Some(side));
                    std::fs::write(&p, encode_png(img)?).map_err(io_err(&p))?;
                }
            }
            Layout::SideBySide => {
                let mut both = GrayImage::new(2 * width, height);
                for y in 0..height {
                    for x in 0..width {
                        both.put_pixel(x, y, *left.get_pixel(x, y));
                        both.put_pixel(x + width, y, *right.get_pixel(x, y));
                    }
                }
                let p = frame_path(&self.dir, index, None);
                std::fs::write(&p, encode_png(&both)?).map_err(io_err(&p))?;
            }
        }
        if let Some(t) = truth {
            let mut t = t.clone();
            t.index = index;
            let p = truth_path(&self.dir, index);
            let text = serde_json::to_string(&t)
                .map_err(|e| RecordingError::Write(format!("frame {index}: truth: {e}")))?;
            std::fs::write(&p, text).map_err(io_err(&p))?;
        }
        self.manifest.frames.push(FrameEntry { index, stamp_s });
        Ok(index)
    }

    fn write_manifest(&self) -> Result<(), RecordingError> {
        let text = serde_json::to_string_pretty(&self.manifest)
            .map_err(|e| RecordingError::Write(format!("manifest: {e}")))?;
        let tmp = self.dir.join("manifest.json.tmp");
        let dst = self.dir.join("manifest.json");
        std::fs::write(&tmp, text + "\n").map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, &dst).map_err(io_err(&dst))
    }

    /// Writes the manifest listing every frame.
    pub fn finish(self) -> Result<PathBuf, RecordingError> {
        self.write_manifest()?;
        Ok(self.dir)
    }
}
