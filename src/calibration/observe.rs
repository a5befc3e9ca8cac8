//! From recordings to calibration inputs: the rest markers of a rest recording (detected,
//! identified, tracked and averaged over its frames) for MBSC, and the board corners of a
//! checkerboard recording for UMMR.

use super::mbsc::Observation;
use super::ummr::{BoardCorner, BoardView};
use crate::config::sensor::BoardSpec;
use crate::config::SensorConfig;
use crate::detect::checkerboard::{detect_stereo, Board, DetectOptions};
use crate::detect::markers::{Blob, Detector, DetectorParams};
use crate::geometry::{Side, StereoModel, Vec2};
use crate::recording::{Recording, RecordingError};
use crate::sensor::Values;
use crate::track::{Identifier, IdentifyParams, RimBias, Tracker, TrackerParams};
use rayon::prelude::*;
use std::collections::BTreeMap;

#[derive(Debug, thiserror::Error)]
pub enum ObserveError {
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("{0}")]
    Setup(String),
    #[error("frame {frame}: {message}")]
    Frame { frame: usize, message: String },
    #[error("the recording has no frames")]
    Empty,
}

/// Rest markers averaged over the frames of a rest recording.
#[derive(Clone, Debug, Default)]
pub struct RestMarkers {
    pub observations: Vec<Observation>,
    /// Frames whose markers could be identified.
    pub frames_used: usize,
    pub frames: usize,
    /// Markers whose centres moved more than [`MAX_REST_MOTION_PX`] (RMS) between the frames,
    /// by id: the gel was not at rest (touched, pressed), and their means are no rest shape.
    pub moving: Vec<u32>,
}

/// A rest marker's centres scatter by detection noise only, a few hundredths of a pixel; more
/// than this (RMS over the frames, both images together) is motion.
pub const MAX_REST_MOTION_PX: f64 = 0.5;

/// A marker must be found in both images of at least this fraction of the usable frames to be
/// averaged: one seen rarely is likely a wrong match.
const MIN_PRESENCE: f64 = 0.5;

/// Detects, identifies and tracks the markers of every frame (at most `max_frames`) and averages
/// each marker's centres over the frames it was found in both images. `progress` is called once
/// per frame.
pub fn rest_markers(
    rec: &Recording,
    cfg: &SensorConfig,
    values: &Values,
    model: &StereoModel,
    max_frames: usize,
    mut progress: impl FnMut(usize),
) -> Result<RestMarkers, ObserveError> {
    let n = rec.len().min(max_frames.max(1));
    if n == 0 {
        return Err(ObserveError::Empty);
    }
    let size = rec.image_size();
    let cam = model.camera(Side::Left);
    if (cam.width, cam.height) != (size.width, size.height) {
        return Err(ObserveError::Setup(format!(
            "the recording's images are {}x{} but the configuration's cameras are {}x{}",
            size.width, size.height, cam.width, cam.height
        )));
    }
    let setup = |e: &dyn std::fmt::Display| ObserveError::Setup(e.to_string());
    let identifier =
        Identifier::new(cfg, model, values, IdentifyParams::default()).map_err(|e| setup(&e))?;
    let bias = RimBias::new(cfg, model, values).map_err(|e| setup(&e))?;
    let mut tracker = Tracker::new(identifier, bias, TrackerParams::default());
    let mut detector =
        Detector::new(size.width, size.height, DetectorParams::default()).map_err(|e| setup(&e))?;
    let (mut bl, mut br): (Vec<Blob>, Vec<Blob>) = (Vec::new(), Vec::new());
    // Per id: sums of the left and right centres, of their squared norms, and the count.
    let mut sums: BTreeMap<u32, (Vec2, Vec2, f64, usize)> = BTreeMap::new();
    let mut used = 0;
    let mut last_error = None;
    for i in 0..n {
        let frame = rec.frame(i)?;
        let err = |e: &dyn std::fmt::Display| ObserveError::Frame {
            frame: i,
            message: e.to_string(),
        };
        detector.detect(&frame.left, &mut bl).map_err(|e| err(&e))?;
        detector
            .detect(&frame.right, &mut br)
            .map_err(|e| err(&e))?;
        progress(i);
        match tracker.update(&bl, &br) {
            Ok(markers) => {
                used += 1;
                for m in markers {
                    if let (Some(l), Some(r)) = (m.left, m.right) {
                        let e = sums
                            .entry(m.id)
                            .or_insert((Vec2::zeros(), Vec2::zeros(), 0.0, 0));
                        e.0 += l;
                        e.1 += r;
                        e.2 += l.norm_squared() + r.norm_squared();
                        e.3 += 1;
                    }
                }
            }
            Err(e) => last_error = Some(err(&e)),
        }
    }
    if used == 0 {
        return Err(last_error.unwrap_or(ObserveError::Empty));
    }
    let need = ((used as f64 * MIN_PRESENCE).ceil() as usize).max(1);
    let mut moving = Vec::new();
    let observations = sums
        .into_iter()
        .filter(|(_, s)| s.3 >= need)
        .map(|(id, (l, r, sq, k))| {
            let k = k as f64;
            let (left, right) = (l / k, r / k);
            // Variance about the mean, summed over the four coordinates.
            let var = sq / k - left.norm_squared() - right.norm_squared();
            if var.max(0.0).sqrt() > MAX_REST_MOTION_PX {
                moving.push(id);
            }
            Observation { id, left, right }
        })
        .collect();
    Ok(RestMarkers {
        observations,
        frames_used: used,
        frames: n,
        moving,
    })
}

/// Board corners of a checkerboard recording.
#[derive(Clone, Debug, Default)]
pub struct BoardViews {
    pub views: Vec<BoardView>,
    /// (frame, reason) of each frame without the board in both images.
    pub rejected: Vec<(usize, String)>,
}

/// The detection board of a configuration (`cols x rows` squares, so one fewer inner corners).
pub fn board_of(cfg: &SensorConfig) -> Result<Board, ObserveError> {
    detection_board(cfg.board, "board")
}

/// The board of a configuration's in-air recordings (`air_board`, else `board`).
pub fn air_board_of(cfg: &SensorConfig) -> Result<Board, ObserveError> {
    detection_board(cfg.air_board, "air_board")
}

fn detection_board(spec: Option<BoardSpec>, key: &str) -> Result<Board, ObserveError> {
    let spec = spec.ok_or_else(|| {
        ObserveError::Setup(
            "the configuration names no board ([calibration] board = { cols, rows, square })"
                .into(),
        )
    })?;
    Board::new(
        (spec.cols as usize).saturating_sub(1),
        (spec.rows as usize).saturating_sub(1),
        spec.square,
    )
    .map_err(|e| ObserveError::Setup(format!("[calibration] {key}: {e}")))
}

/// Finds the board in both images of every frame (in parallel); `progress` is called once per
/// frame, from any thread.
pub fn board_views(
    rec: &Recording,
    board: &Board,
    progress: impl Fn() + Sync,
) -> Result<BoardViews, ObserveError> {
    if rec.is_empty() {
        return Err(ObserveError::Empty);
    }
    let opts = DetectOptions::default();
    let per_frame: Vec<Result<Result<BoardView, String>, RecordingError>> = (0..rec.len())
        .into_par_iter()
        .map(|i| {
            let f = rec.frame(i)?;
            let (l, r) = detect_stereo(&f.left, &f.right, board, &opts);
            progress();
            Ok(match (l, r) {
                (Ok(l), Ok(r)) if l.points.len() == r.points.len() && l.cols == r.cols => {
                    let corners = (0..l.points.len())
                        .map(|k| BoardCorner {
                            row: (k / l.cols) as u32,
                            col: (k % l.cols) as u32,
                            left: l.points[k],
                            right: r.points[k],
                        })
                        .collect();
                    Ok(BoardView { corners })
                }
                (Ok(_), Ok(_)) => Err("the two images' boards differ in shape".to_string()),
                (Err(e), _) => Err(format!("left: {e}")),
                (_, Err(e)) => Err(format!("right: {e}")),
            })
        })
        .collect();
    let mut out = BoardViews::default();
    for (i, r) in per_frame.into_iter().enumerate() {
        match r? {
            Ok(v) => out.views.push(v),
            Err(reason) => out.rejected.push((i, reason)),
        }
    }
    Ok(out)
}
