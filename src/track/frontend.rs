//! The marker front end: the detector pair, identification, the rim-bias correction, the tracker,
//! and the one rule that turns rest frames into calibration observations. The daemon, `gelstereo
//! detect` and the calibrations all see markers through it, so they see the same observations of
//! the same frames.

use super::{Identifier, IdentifyError, IdentifyParams, RimBias, TrackedMarker, Tracker};
use super::{TrackerParams, UpdateReport};
use crate::config::SensorConfig;
use crate::detect::markers::{Blob, DetectError, Detector, DetectorParams};
use crate::geometry::{PixelPair, Side, StereoModel, Vec2};
use crate::recording::GrayImage;
use crate::sensor::design::DesignError;
use crate::sensor::Values;

/// A marker must be found in both images of at least this fraction of the rest frames to be used:
/// one found in fewer is likely cut by the image border or the rim, where its centre is biased.
pub const SEEN_FRACTION: f64 = 0.8;
/// A rest marker's centres scatter by detection noise only, a few hundredths of a pixel; more
/// than this (RMS over the frames, the four coordinates together) is motion: the gel is touched.
pub const MAX_REST_MOTION_PX: f64 = 0.5;

/// One marker seen in both images at rest: its id and raw pixel centres (rim bias removed), the
/// input of the self-calibrations.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    pub id: u32,
    pub left: Vec2,
    pub right: Vec2,
}

#[derive(Debug, thiserror::Error)]
pub enum FrontEndError {
    #[error("marker detector: {0}")]
    Detector(#[from] DetectError),
    #[error("marker layout: {0}")]
    Layout(#[from] DesignError),
    #[error("markers not identified: {0}")]
    Identify(#[from] IdentifyError),
}

/// Detection and tracking of one sensor's markers, frame by frame.
#[derive(Clone, Debug)]
pub struct FrontEnd {
    detectors: [Detector; 2],
    blobs: [Vec<Blob>; 2],
    tracker: Tracker,
}

impl FrontEnd {
    /// The front end for images of `size`, identifying the configuration's layout as the model
    /// at `values` projects it (nominal values suffice: identification needs a fraction of the
    /// markers' spacing), with the rim-bias correction of that model unless `raw` centroids are
    /// asked for.
    pub fn new(
        cfg: &SensorConfig,
        model: &StereoModel,
        values: &Values,
        size: (u32, u32),
        raw: bool,
    ) -> Result<Self, FrontEndError> {
        Ok(Self {
            detectors: [Self::new_detector(size)?, Self::new_detector(size)?],
            blobs: [Vec::new(), Vec::new()],
            tracker: Self::new_tracker(cfg, model, values, raw)?,
        })
    }

    /// One image's detector, as the front end sets it up (for a caller that runs it on a thread
    /// of its own, as the daemon's worker does for the right image).
    pub fn new_detector(size: (u32, u32)) -> Result<Detector, FrontEndError> {
        Ok(Detector::new(size.0, size.1, DetectorParams::default())?)
    }

    /// The tracker as the front end sets it up: identification of the configuration's layout as
    /// the model at `values` projects it, and the rim-bias correction of that model unless `raw`.
    pub fn new_tracker(
        cfg: &SensorConfig,
        model: &StereoModel,
        values: &Values,
        raw: bool,
    ) -> Result<Tracker, FrontEndError> {
        let identifier = Identifier::new(cfg, model, values, IdentifyParams::default())?;
        let bias = if raw {
            RimBias::none()
        } else {
            RimBias::new(cfg, model, values)?
        };
        Ok(Tracker::new(identifier, bias, TrackerParams::default()))
    }

    /// Each image's detector and its blobs, for a caller that runs the two detections on threads
    /// of its own before [`track`](Self::track).
    pub fn sides_mut(&mut self) -> [(&mut Detector, &mut Vec<Blob>); 2] {
        let [dl, dr] = &mut self.detectors;
        let [bl, br] = &mut self.blobs;
        [(dl, bl), (dr, br)]
    }

    /// Detects the markers of both images (the right one on another of rayon's threads) and
    /// tracks them: [`detect`](Self::detect) then [`track`](Self::track).
    pub fn process(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<&[TrackedMarker], FrontEndError> {
        self.detect(left, right)?;
        self.track()
    }

    /// Detects the markers of both images, without tracking them.
    pub fn detect(&mut self, left: &GrayImage, right: &GrayImage) -> Result<(), FrontEndError> {
        let [(dl, bl), (dr, br)] = self.sides_mut();
        let (a, b) = rayon::join(|| dl.detect(left, bl), || dr.detect(right, br));
        a.and(b).map_err(FrontEndError::from)
    }

    /// Tracks this frame's detected blobs: every marker of the layout, by id, where it was found
    /// in each image (rim bias removed).
    pub fn track(&mut self) -> Result<&[TrackedMarker], FrontEndError> {
        let [l, r] = &self.blobs;
        Ok(self.tracker.update(l, r)?)
    }

    /// The blobs of the last frame in one image.
    pub fn blobs(&self, side: Side) -> &[Blob] {
        &self.blobs[side as usize]
    }

    pub fn tracker(&self) -> &Tracker {
        &self.tracker
    }

    /// What the last update did.
    pub fn report(&self) -> UpdateReport {
        self.tracker.report()
    }
}

/// Rest frames averaged into calibration observations by the one rule: a marker found in both
/// images of at least [`SEEN_FRACTION`] of the frames is at rest if its centres move less than
/// [`MAX_REST_MOTION_PX`] (RMS) across them, and then observed at their mean.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RestMarkers {
    /// The markers at rest, by id.
    pub observations: Vec<Observation>,
    /// Markers seen often enough that moved: the gel was not at rest there.
    pub moving: Vec<u32>,
    /// Per id, the latest pixels of every marker seen often enough (at rest or not): the rest
    /// shape to publish displacements against when the gel never came to rest.
    pub latest: Vec<Option<PixelPair>>,
    /// The detection noise of one frame (px per coordinate, RMS about each marker's mean), from
    /// the markers at rest; 0 with a single frame.
    pub noise_px: f64,
    /// The frames averaged.
    pub frames: usize,
}

impl RestMarkers {
    /// The residual a perfect model would leave on the averaged pixels: one frame's noise over
    /// the square root of the frames; `None` with a single frame (no noise estimate).
    pub fn noise_floor_px(&self) -> Option<f64> {
        (self.frames > 1 && self.noise_px > 0.0)
            .then(|| self.noise_px / (self.frames as f64).sqrt())
    }

    /// The averaged pixels by id (`None` for markers not at rest).
    pub fn pixels(&self) -> Vec<Option<PixelPair>> {
        let n = self.latest.len().max(
            self.observations
                .iter()
                .map(|o| o.id as usize + 1)
                .max()
                .unwrap_or(0),
        );
        let mut out = vec![None; n];
        for o in &self.observations {
            out[o.id as usize] = Some([o.left.x, o.left.y, o.right.x, o.right.y]);
        }
        out
    }
}

/// [`RestMarkers`] of rest frames given as per-id pixel pairs (`frames[k][id]`, both images).
pub fn average_rest(frames: &[Vec<Option<PixelPair>>]) -> RestMarkers {
    let ids = frames.iter().map(Vec::len).max().unwrap_or(0);
    let need = ((frames.len() as f64 * SEEN_FRACTION).ceil() as usize).max(1);
    let mut out = RestMarkers {
        latest: vec![None; ids],
        frames: frames.len(),
        ..Default::default()
    };
    // Pooled squared deviations of the markers at rest and their degrees of freedom.
    let (mut ss, mut dof) = (0.0, 0usize);
    for id in 0..ids {
        let seen: Vec<&PixelPair> = frames
            .iter()
            .filter_map(|f| f.get(id).and_then(Option::as_ref))
            .collect();
        if seen.len() < need {
            continue;
        }
        out.latest[id] = seen.last().map(|p| **p);
        let n = seen.len() as f64;
        let mut mean = [0.0; 4];
        for p in &seen {
            for k in 0..4 {
                mean[k] += p[k] / n;
            }
        }
        let dev: f64 = seen
            .iter()
            .map(|p| (0..4).map(|k| (p[k] - mean[k]).powi(2)).sum::<f64>())
            .sum();
        if (dev / n).sqrt() > MAX_REST_MOTION_PX {
            out.moving.push(id as u32);
            continue;
        }
        ss += dev;
        dof += 4 * (seen.len() - 1);
        out.observations.push(Observation {
            id: id as u32,
            left: Vec2::new(mean[0], mean[1]),
            right: Vec2::new(mean[2], mean[3]),
        });
    }
    out.noise_px = if dof > 0 {
        (ss / dof as f64).sqrt()
    } else {
        0.0
    };
    out
}

/// One frame's tracked markers as per-id pixel pairs (found in both images), into `out`.
pub fn pixel_pairs(markers: &[TrackedMarker], out: &mut Vec<Option<PixelPair>>) {
    out.clear();
    let n = markers.iter().map(|m| m.id as usize + 1).max().unwrap_or(0);
    out.resize(n, None);
    for m in markers {
        out[m.id as usize] = m.pixel_pair();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(n: usize, f: impl Fn(usize) -> Option<PixelPair>) -> Vec<Option<PixelPair>> {
        (0..n).map(f).collect()
    }

    #[test]
    fn one_rule_for_rest_markers_noise_and_motion() {
        // Marker 0 at rest with noise of 0.01 px, 1 moving by a pixel a frame, 2 seen in half the
        // frames only.
        let frames: Vec<Vec<Option<PixelPair>>> = (0..10)
            .map(|k| {
                let e = if k % 2 == 0 { 0.01 } else { -0.01 };
                frame(3, |id| match id {
                    0 => Some([10.0 + e, 20.0 - e, 30.0 + e, 40.0 - e]),
                    1 => Some([50.0 + k as f64, 60.0, 70.0 + k as f64, 80.0]),
                    _ => (k < 5).then_some([1.0, 2.0, 3.0, 4.0]),
                })
            })
            .collect();
        let r = average_rest(&frames);
        assert_eq!(r.frames, 10);
        assert_eq!(r.observations.len(), 1);
        assert_eq!(r.observations[0].id, 0);
        assert!((r.observations[0].left.x - 10.0).abs() < 1e-12);
        assert_eq!(r.moving, vec![1]);
        assert!(r.latest[1].is_some() && r.latest[2].is_none());
        // RMS about the mean, with n - 1 degrees of freedom per marker and coordinate.
        let expect = (0.01f64 * 0.01 * 10.0 / 9.0).sqrt();
        assert!((r.noise_px - expect).abs() < 1e-12, "{}", r.noise_px);
        assert_eq!(r.pixels()[0], Some([10.0, 20.0, 30.0, 40.0]));
    }
}
