//! From recordings to calibration inputs: the rest markers of a rest recording (detected,
//! identified, tracked and averaged over its frames) for MBSC, and the board corners of a
//! checkerboard recording for UMMR.

use super::ummr::{BoardCorner, BoardView};
use crate::config::sensor::BoardSpec;
use crate::config::SensorConfig;
use crate::detect::checkerboard::{
    detect_stereo, noise_floor, Board, BoardError, DetectError, DetectOptions,
};
use crate::geometry::{Side, StereoModel};
use crate::recording::{Recording, RecordingError};
use crate::sensor::Values;
use crate::track::frontend::pixel_pairs;
use crate::track::frontend::FrontEndError;
use crate::track::{average_rest, FrontEnd};
use rayon::prelude::*;

#[derive(Debug, thiserror::Error)]
pub enum ObserveError {
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error(
        "the recording's images are {}x{} but the configuration's cameras are {}x{}",
        images.0, images.1, cameras.0, cameras.1
    )]
    ImageSize {
        images: (u32, u32),
        cameras: (u32, u32),
    },
    /// The marker front end cannot be built for the configuration.
    #[error("{0}")]
    FrontEnd(#[source] FrontEndError),
    #[error("frame {frame}: {source}")]
    Frame {
        frame: usize,
        #[source]
        source: FrontEndError,
    },
    #[error("the configuration names no board ([calibration] board = {{ cols, rows, square }})")]
    NoBoard,
    /// The configuration's board (`key`: `board` or `air_board`) cannot be detected.
    #[error("[calibration] {key}: {source}")]
    Board {
        key: &'static str,
        #[source]
        source: BoardError,
    },
    #[error("the recording has no frames")]
    Empty,
}

/// Why a frame of a checkerboard recording gives no board view.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Rejection {
    #[error("the two images' boards differ in shape")]
    Shapes,
    #[error("left: {0}")]
    Left(DetectError),
    #[error("right: {0}")]
    Right(DetectError),
}

/// Rest markers averaged over the frames of a rest recording.
#[derive(Clone, Debug, Default)]
pub struct RestMarkers {
    /// The markers at rest and the rest of what the one averaging rule found
    /// ([`crate::track::frontend::average_rest`]): markers that moved, the detection noise.
    pub rest: crate::track::RestMarkers,
    /// Frames whose markers could be identified.
    pub frames_used: usize,
    pub frames: usize,
}

/// Detects, identifies and tracks the markers of every frame (at most `max_frames`) through the
/// marker front end, and averages the frames by its one rule, as the daemon's start-up does.
/// `progress` is called once per frame.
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
        return Err(ObserveError::ImageSize {
            images: (size.width, size.height),
            cameras: (cam.width, cam.height),
        });
    }
    let mut front = FrontEnd::new(cfg, model, values, (size.width, size.height), false)
        .map_err(ObserveError::FrontEnd)?;
    let mut frames = Vec::with_capacity(n);
    let mut last_error = None;
    for i in 0..n {
        let frame = rec.frame(i)?;
        let err = |source| ObserveError::Frame { frame: i, source };
        front.detect(&frame.left, &frame.right).map_err(err)?;
        progress(i);
        match front.track() {
            Ok(markers) => {
                let mut pairs = Vec::new();
                pixel_pairs(markers, &mut pairs);
                frames.push(pairs);
            }
            Err(e) => last_error = Some(err(e)),
        }
    }
    if frames.is_empty() {
        return Err(last_error.unwrap_or(ObserveError::Empty));
    }
    Ok(RestMarkers {
        rest: average_rest(&frames),
        frames_used: frames.len(),
        frames: n,
    })
}

/// Board corners of a checkerboard recording.
#[derive(Clone, Debug, Default)]
pub struct BoardViews {
    pub views: Vec<BoardView>,
    /// (frame, reason) of each frame without the board in both images.
    pub rejected: Vec<(usize, Rejection)>,
}

/// The detection board of a configuration (its `board`, which counts squares).
pub fn board_of(cfg: &SensorConfig) -> Result<Board, ObserveError> {
    detection_board(cfg.board, "board")
}

/// The board of a configuration's in-air recordings (`air_board`, else `board`).
pub fn air_board_of(cfg: &SensorConfig) -> Result<Board, ObserveError> {
    detection_board(cfg.air_board, "air_board")
}

fn detection_board(spec: Option<BoardSpec>, key: &'static str) -> Result<Board, ObserveError> {
    let spec = spec.ok_or(ObserveError::NoBoard)?;
    Board::of_spec(&spec).map_err(|source| ObserveError::Board { key, source })
}

/// Whether [`board_views`] measures each view's corner noise floor (`BoardView::noise_floor_px`):
/// it weighs the boards in a refractive calibration's bundle adjustment and costs two more
/// detections per image; an in-air calibration has no use for it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CornerFloor {
    Measure,
    Skip,
}

/// Finds the board in both images of every frame (in parallel), with the corners' noise floor
/// where `floor` asks for it; `progress` is called once per frame, from any thread.
pub fn board_views(
    rec: &Recording,
    board: &Board,
    floor: CornerFloor,
    progress: impl Fn() + Sync,
) -> Result<BoardViews, ObserveError> {
    if rec.is_empty() {
        return Err(ObserveError::Empty);
    }
    let opts = DetectOptions::default();
    let per_frame: Vec<Result<Result<BoardView, Rejection>, RecordingError>> = (0..rec.len())
        .into_par_iter()
        .map(|i| {
            let f = rec.frame(i)?;
            let (l, r) = detect_stereo(&f.left, &f.right, board, &opts);
            progress();
            Ok(match (l, r) {
                (Ok(l), Ok(r))
                    if l.points.len() == r.points.len() && l.corners_x == r.corners_x =>
                {
                    let corners = (0..l.points.len())
                        .map(|k| BoardCorner {
                            row: (k / l.corners_x) as u32,
                            col: (k % l.corners_x) as u32,
                            left: l.points[k],
                            right: r.points[k],
                        })
                        .collect();
                    // Seeded by the frame, so a calibration is the same every run.
                    let seed = 2 * i as u64;
                    let noise_floor_px = match floor {
                        CornerFloor::Measure => noise_floor(&f.left, &l, &opts, seed)
                            .zip(noise_floor(&f.right, &r, &opts, seed + 1))
                            .map(|(a, b)| ((a * a + b * b) / 2.0).sqrt()),
                        CornerFloor::Skip => None,
                    };
                    Ok(BoardView {
                        corners,
                        noise_floor_px,
                    })
                }
                (Ok(_), Ok(_)) => Err(Rejection::Shapes),
                (Err(e), _) => Err(Rejection::Left(e)),
                (_, Err(e)) => Err(Rejection::Right(e)),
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
