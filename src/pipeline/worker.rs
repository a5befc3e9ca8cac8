//! The processing stage: detection, tracking, reconstruction and displacements for each frame;
//! the start-up calibration; and the commands (recalibrate, reset the reference). Runs on its own
//! thread, with the right image's detection on a persistent helper thread; a recalibration's MBSC
//! runs on another one while this one keeps publishing with the old model.

use super::calibrate::{self, Active};
use super::helper::Helper;
use super::output::{
    CalibrationSource, CalibrationStatus, Command, CommandReply, FrameImages, MarkerCloud,
    MarkerPoint,
};
use super::queue::{DropQueue, Pop};
use super::Shared;

use super::config::{DaemonConfig, StartupPolicy};
use crate::calibration::{CalibrationFile, Kept};
use crate::detect::markers::{Blob, DetectError, Detector};
use crate::geometry::{PixelPair, StereoPoint, Vec3};
use crate::recording::GrayImage;
use crate::source::Frame;
use crate::track::frontend::{FrontEnd, FrontEndError};
use crate::track::overlay::Overlay;
use crate::track::{average_rest, Tracker};
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

/// How long the worker waits for a frame before looking at commands again.
const POLL: Duration = Duration::from_millis(50);

/// A recalibration in progress.
enum Recal {
    Idle,
    /// Collecting fresh rest frames.
    Collecting {
        reply: tokio::sync::oneshot::Sender<CommandReply>,
        frames: Vec<Vec<Option<PixelPair>>>,
    },
    /// MBSC running on another thread.
    Running {
        reply: tokio::sync::oneshot::Sender<CommandReply>,
        result: mpsc::Receiver<Result<Fresh, NotFresh>>,
        thread: std::thread::JoinHandle<()>,
    },
}

/// The right image's detection on the helper thread: the image and the blob vector go there and
/// come back (moved, not copied) with the result.
type RightDetection =
    Helper<(GrayImage, Vec<Blob>), (GrayImage, Vec<Blob>, Result<(), DetectError>)>;

pub(super) struct Worker {
    cfg: Arc<DaemonConfig>,
    shared: Arc<Shared>,
    /// The left image's detector; the right image's lives on `right`'s thread.
    detector: Detector,
    right: RightDetection,
    blobs: [Vec<Blob>; 2],
    tracker: Tracker,
    active: Active,
    /// Start-up rest frames (a sliding window while the gel is in contact); `None` once running.
    startup: Option<Vec<Vec<Option<PixelPair>>>>,
    /// The shutdown cancelled the start-up calibration: the frames still queued are dropped, not
    /// published on the nominal values (which would be the worst calibration at hand).
    cancelled: bool,
    /// When the start-up saw its first frame (its wait for a still gel is bounded from there).
    startup_began: Option<Instant>,
    /// Why the start-up is still waiting for still frames (the gel is in contact), if it is.
    startup_contact: Option<String>,
    /// Start-up frames taken from the queue, and how many had their markers identified.
    startup_frames: u64,
    startup_identified: u64,
    /// Why the markers were last not identified.
    identify_error: Option<String>,
    /// Ids published in every cloud (identified at start-up).
    ids: Vec<u32>,
    rest_px: Vec<Option<PixelPair>>,
    rest_pos: Vec<Option<Vec3>>,
    /// This frame's pixel pairs by id.
    pairs: Vec<Option<PixelPair>>,
    /// The batch reconstructed for a cloud: the pixel pairs of the published markers seen in
    /// this frame, their places in `ids`, and their points (reused from frame to frame).
    batch_pixels: Vec<PixelPair>,
    batch_slots: Vec<usize>,
    batch_points: Vec<Option<StereoPoint>>,
    contact: bool,
    /// When the raw images and the overlay were last handed on (capture times).
    last_raw: Option<SystemTime>,
    last_overlay: Option<SystemTime>,
    recal: Recal,
    commands: mpsc::Receiver<Command>,
    frames: Arc<DropQueue<Frame>>,
    clouds: Arc<DropQueue<MarkerCloud>>,
}

/// Why the worker cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// The marker front end (detectors, tracker) does not fit the sensor configuration.
    #[error("{0}")]
    FrontEnd(#[from] FrontEndError),
    /// The right image's detection thread cannot be started.
    #[error("cannot start the detect-right thread: {0}")]
    Thread(#[source] std::io::Error),
}

impl Worker {
    pub(super) fn new(
        cfg: Arc<DaemonConfig>,
        shared: Arc<Shared>,
        size: (u32, u32),
        commands: mpsc::Receiver<Command>,
        frames: Arc<DropQueue<Frame>>,
        clouds: Arc<DropQueue<MarkerCloud>>,
    ) -> Result<Self, WorkerError> {
        let s = &cfg.sensor;
        let nominal = calibrate::nominal(s);
        // The front end's detectors and tracker (track::frontend), with the right image's
        // detection on a persistent thread of ours.
        let detector = FrontEnd::new_detector(size)?;
        let mut right_detector = FrontEnd::new_detector(size)?;
        let right = Helper::spawn("detect-right", move |(img, mut blobs): (GrayImage, _)| {
            let r = right_detector.detect(&img, &mut blobs);
            (img, blobs, r)
        })
        .map_err(WorkerError::Thread)?;
        // Identification and the rim bias only need the nominal model: they locate markers to a
        // fraction of their spacing, far coarser than any calibration changes.
        let tracker = FrontEnd::new_tracker(s, &nominal.model, &s.values, false)?;
        let n = tracker.markers().len();
        Ok(Self {
            detector,
            right,
            blobs: [Vec::new(), Vec::new()],
            tracker,
            active: nominal,
            startup: Some(Vec::with_capacity(cfg.startup_rest_frames)),
            cancelled: false,
            startup_began: None,
            startup_contact: None,
            startup_frames: 0,
            startup_identified: 0,
            identify_error: None,
            ids: Vec::new(),
            rest_px: vec![None; n],
            rest_pos: vec![None; n],
            pairs: vec![None; n],
            batch_pixels: Vec::with_capacity(n),
            batch_slots: Vec::with_capacity(n),
            batch_points: Vec::with_capacity(n),
            contact: false,
            last_raw: None,
            last_overlay: None,
            recal: Recal::Idle,
            cfg,
            shared,
            commands,
            frames,
            clouds,
        })
    }

    /// Processes frames until the frame queue is closed and drained.
    pub(super) fn run(mut self) {
        // Closed however the worker ends, so the decode stage never waits for it in vain.
        let frames = self.frames.clone();
        let _close = frames.closer();
        loop {
            self.poll_commands();
            self.poll_recalibration();
            match self.frames.pop(POLL) {
                Pop::Item(f) => self.process(f),
                Pop::Empty => {}
                Pop::Closed => break,
            }
        }
        if let (Some(f), false) = (&self.startup, self.cancelled) {
            let skipped = self.shared.skipped.load(Ordering::Relaxed);
            let why = if self.startup_frames == 0 {
                format!("the source gave no readable frames ({skipped} skipped)")
            } else if self.startup_identified == 0 {
                format!(
                    "the markers were never identified in the {} frames received ({})",
                    self.startup_frames,
                    self.identify_error.as_deref().unwrap_or("no reason given")
                )
            } else if let Some(c) = &self.startup_contact {
                format!("{c}, and the source ended before the gel was still")
            } else {
                format!(
                    "the source ended after {} of the {} rest frames the start-up needs",
                    f.len(),
                    self.cfg.startup_rest_frames
                )
            };
            tracing::warn!("nothing was published: {why}");
            self.shared.startup.fail(why);
        }
        // A recalibration still running finishes (and writes its file whole) before we go.
        if let Recal::Running { thread, .. } = std::mem::replace(&mut self.recal, Recal::Idle) {
            let _ = thread.join();
        }
        self.clouds.close();
    }

    /// Whether an image stream limited to `rate_hz` (0: every frame) is due at `capture`,
    /// given when it was last sent. A tenth of an interval of slack keeps a 30 fps camera's
    /// jitter from turning 10 Hz into 7.5 Hz.
    fn due(last: Option<SystemTime>, capture: SystemTime, rate_hz: f64) -> bool {
        if rate_hz <= 0.0 {
            return true;
        }
        last.is_none_or(|t| {
            capture
                .duration_since(t)
                .is_ok_and(|d| d.as_secs_f64() >= 0.9 / rate_hz)
        })
    }

    fn process(&mut self, mut f: Frame) {
        if self.cancelled {
            return;
        }
        // The right image on the helper thread, not rayon's pool: the sim source keeps that busy
        // rendering, and a frame's detection must not queue behind it.
        let right = std::mem::replace(&mut f.right, GrayImage::new(0, 0));
        self.right
            .start((right, std::mem::take(&mut self.blobs[1])));
        let a = self.detector.detect(&f.left, &mut self.blobs[0]);
        let (right, blobs, b) = self.right.finish();
        (f.right, self.blobs[1]) = (right, blobs);
        if let Err(e) = a.and(b) {
            tracing::warn!("frame {}: {e}", f.seq);
            self.shared.skipped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        match self.tracker.update(&self.blobs[0], &self.blobs[1]) {
            Ok(markers) => {
                for (slot, m) in self.pairs.iter_mut().zip(markers) {
                    *slot = m.pixel_pair();
                }
            }
            Err(e) => {
                tracing::debug!("frame {}: markers not identified: {e}", f.seq);
                self.pairs.iter_mut().for_each(|p| *p = None);
                if self.startup.is_some() {
                    self.startup_frames += 1;
                    self.identify_error = Some(e.to_string());
                    return;
                }
            }
        }
        if let Some(frames) = self.startup.as_mut() {
            self.startup_frames += 1;
            self.startup_identified += 1;
            self.startup_began.get_or_insert_with(Instant::now);
            frames.push(self.pairs.clone());
            if self.startup_contact.is_none() {
                self.shared.startup.report(format!(
                    "calibrating: {} of {} rest frames",
                    frames.len(),
                    self.cfg.startup_rest_frames
                ));
            }
            if frames.len() >= self.cfg.startup_rest_frames {
                self.try_finish_startup();
            }
            return;
        }
        let mut cloud = self.cloud(&f);
        self.contact = cloud.contact;
        // Images go on only when an image output is due; otherwise they are dropped with the
        // frame here, before any copy, so the markers path never pays for them.
        let img = self.cfg.tunables.snapshot().images;
        let raw = img.raw && Self::due(self.last_raw, f.capture, img.raw_rate_hz);
        let overlay = img.overlay && Self::due(self.last_overlay, f.capture, img.overlay_rate_hz);
        if raw || overlay {
            if raw {
                self.last_raw = Some(f.capture);
            }
            let overlay = overlay.then(|| {
                self.last_overlay = Some(f.capture);
                let thr = self.cfg.tunables.snapshot().contact.threshold_mm;
                let pressed: Vec<u32> = cloud
                    .points
                    .iter()
                    .filter(|p| p.displacement.is_some_and(|d| d.norm() > thr))
                    .map(|p| p.id)
                    .collect();
                Overlay::capture(
                    &self.tracker,
                    self.tracker.markers(),
                    &self.blobs[0],
                    &self.blobs[1],
                    &pressed,
                )
            });
            cloud.images = Some(std::sync::Arc::new(FrameImages {
                left: f.left,
                right: f.right,
                raw,
                overlay,
                drawn: std::sync::OnceLock::new(),
            }));
        }
        let dropped = if self.shared.lossless {
            // Only a shutdown while the publisher is behind loses a cloud here.
            self.clouds.push_wait(cloud, &self.shared.stop).is_err()
        } else {
            self.clouds.push(cloud).is_some()
        };
        if dropped {
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
        }
        self.collect_recalibration();
    }

    /// Reconstructs this frame's markers with the active model: the pairs seen in this frame
    /// as one batch into the worker's buffers, then a point for every published id.
    fn cloud(&mut self, f: &Frame) -> MarkerCloud {
        let (px, slots, out) = (
            &mut self.batch_pixels,
            &mut self.batch_slots,
            &mut self.batch_points,
        );
        px.clear();
        slots.clear();
        for (k, &id) in self.ids.iter().enumerate() {
            if let Some(p) = self.pairs[id as usize] {
                px.push(p);
                slots.push(k);
            }
        }
        out.clear();
        out.resize(px.len(), None);
        self.active.model.reconstruct_batch(px, out);
        let contact = self.cfg.tunables.snapshot().contact;
        let thr = contact.threshold_mm;
        let mut points: Vec<MarkerPoint> = self
            .ids
            .iter()
            .map(|&id| MarkerPoint {
                id,
                position: None,
                displacement: None,
                gap: f64::NAN,
            })
            .collect();
        let mut pressed = 0;
        for (&k, sp) in slots.iter().zip(out.iter()) {
            let (Some(sp), Some(rest)) = (sp, self.rest_pos[points[k].id as usize]) else {
                continue;
            };
            let d = sp.point - rest;
            if d.norm() > thr {
                pressed += 1;
            }
            points[k] = MarkerPoint {
                position: Some(sp.point),
                displacement: Some(d),
                gap: sp.gap,
                ..points[k]
            };
        }
        MarkerCloud {
            seq: f.seq,
            capture: f.capture,
            points,
            contact: pressed >= contact.min_markers,
            stamp: f.stamp,
            images: None,
        }
    }

    fn set_rest(&mut self, rest: Vec<Option<PixelPair>>) {
        self.rest_px = rest;
        self.rest_px.resize(self.pairs.len(), None);
        self.update_rest_positions();
    }

    /// Rest positions from the rest pixels with the active model (after every model change, so
    /// displacements never mix two calibrations).
    fn update_rest_positions(&mut self) {
        // Rows without pixels are NaN pairs, which reconstruct to nothing.
        let px: Vec<PixelPair> = self
            .rest_px
            .iter()
            .map(|p| p.unwrap_or([f64::NAN; 4]))
            .collect();
        let mut out = vec![None; px.len()];
        self.active.model.reconstruct_batch(&px, &mut out);
        self.rest_pos = out.into_iter().map(|s| s.map(|s| s.point)).collect();
    }

    fn set_active(&mut self, a: Active, warning: Option<String>) {
        *lock(&self.shared.calibration) = a.status.clone();
        *lock(&self.shared.calibration_warning) = warning;
        self.active = a;
        self.update_rest_positions();
    }

    /// Finishes the start-up on a full window of frames if the gel is still in it. Markers
    /// moving between the frames mean a touched gel, which must not be taken as the rest shape
    /// nor calibrated on: the window slides on, for at most `startup.max_wait_s`, after which
    /// the start-up falls back without calibrating.
    fn try_finish_startup(&mut self) {
        let Some(frames) = self.startup.as_mut() else {
            return;
        };
        let moving = average_rest(frames).moving;
        if moving.len() < self.cfg.contact.min_markers {
            if self.startup_contact.take().is_some() {
                tracing::info!("start-up: the gel is still now");
            }
            let frames = self.startup.take().unwrap_or_default();
            self.finish_startup(&frames, None);
            return;
        }
        let what = format!(
            "gel appears to be in contact at start-up: {} markers moved more than {} px \
             across {} frames",
            moving.len(),
            crate::track::frontend::MAX_REST_MOTION_PX,
            frames.len()
        );
        let waited = self.startup_began.map_or(Duration::ZERO, |t| t.elapsed());
        let max = self.cfg.startup_max_wait;
        if waited >= max {
            let frames = self.startup.take().unwrap_or_default();
            let why = format!("{what}, still after {:.1} s", waited.as_secs_f64());
            self.finish_startup(&frames, Some(why));
            return;
        }
        if self.startup_contact.is_none() {
            tracing::warn!(
                "{what}: not calibrating on a touched gel; waiting up to {:.1} s for still frames",
                max.as_secs_f64()
            );
        }
        self.shared
            .startup
            .report(format!("starting: {what}; waiting for still frames"));
        self.startup_contact = Some(what);
        // The oldest frame goes: the next full window is the latest frames.
        frames.remove(0);
    }

    /// Ends the start-up on `frames`: rest shape, calibration by policy. `in_contact` says the
    /// gel never came to rest in time: no self-calibration then, the fallbacks instead.
    fn finish_startup(&mut self, frames: &[Vec<Option<PixelPair>>], in_contact: Option<String>) {
        let found = average_rest(frames);
        let rest = if in_contact.is_some() {
            found.latest.clone()
        } else {
            found.pixels()
        };
        self.ids = (0..rest.len() as u32)
            .filter(|&id| rest[id as usize].is_some())
            .collect();
        self.shared
            .markers_total
            .store(self.ids.len(), Ordering::Relaxed);
        self.shared
            .startup
            .report(format!("calibrating: {} markers at rest", self.ids.len()));
        tracing::info!(
            "start-up: {} markers at rest in {} frames",
            self.ids.len(),
            frames.len()
        );
        let cfg = self.cfg.clone();
        let s = &cfg.sensor;
        let path = &cfg.calibration_file;
        let fallback = |why: String| -> (Active, Option<String>) {
            match calibrate::last_good(s, path) {
                Ok(a) => {
                    let w = format!("{why}; using the last good calibration {}", path.display());
                    tracing::warn!("{w}");
                    (a, Some(w))
                }
                Err(e) => {
                    let reference = cfg.reference.as_ref().and_then(|r| {
                        let mut status = calibrate::file_status(
                            &r.path,
                            &r.method,
                            f64::NAN,
                            crate::pipeline::output::CalibrationSource::Reference,
                        );
                        status.predicted_error_mm = r.predicted_error_mm;
                        calibrate::active(s, &r.values, status)
                            .ok()
                            .map(|a| (a, r.path.display().to_string()))
                    });
                    let (active, w) = match reference {
                        Some((a, path)) => (
                            a,
                            format!(
                                "{why}; no last good calibration ({e}): using the reference \
                                 calibration {path}"
                            ),
                        ),
                        None => (
                            calibrate::nominal(s),
                            format!(
                                "{why}; no last good calibration ({e}): using the \
                                 configuration's NOMINAL values, reconstruction may be off by a \
                                 millimetre or more"
                            ),
                        ),
                    };
                    tracing::warn!("{w}");
                    (active, Some(w))
                }
            }
        };
        let (active, warning) = match (cfg.startup, in_contact) {
            (_, Some(why)) => {
                let why = format!(
                    "{why}: not calibrating on a touched gel, and displacements are relative to \
                     the touched shape until ~/reset_reference"
                );
                match cfg.startup {
                    StartupPolicy::Nominal => {
                        let w = format!("{why}; start-up policy `nominal`: nominal values");
                        tracing::warn!("{w}");
                        (calibrate::nominal(s), Some(w))
                    }
                    _ => fallback(why),
                }
            }
            (StartupPolicy::Nominal, None) => {
                let w = "start-up policy `nominal`: using the configuration's nominal values"
                    .to_string();
                tracing::warn!("{w}");
                (calibrate::nominal(s), Some(w))
            }
            (StartupPolicy::LastGood, None) => match calibrate::last_good(s, path) {
                Ok(a) => {
                    tracing::info!(
                        "using the calibration {} ({})",
                        path.display(),
                        a.status.method
                    );
                    (a, None)
                }
                Err(e) => fallback(format!("start-up policy `last_good`: {e}")),
            },
            (StartupPolicy::SelfCalibrate, None) => {
                match fresh(
                    &cfg,
                    &found,
                    calibrate::fallback_prediction(&cfg),
                    &self.shared.stop,
                ) {
                    Ok(f) => {
                        let o = &f.judged.outcome;
                        tracing::info!(
                            "self-calibration {}: residual {:.4} mm, reprojection {:.4} px \
                             (noise floor {:.4} px), {} markers, predicted error {}, {:.2} s",
                            if f.warning.is_none() {
                                "passed the gate"
                            } else {
                                "used"
                            },
                            f.active.status.residual,
                            o.residuals
                                .get("reprojection_rms_px")
                                .copied()
                                .unwrap_or(f64::NAN),
                            f.judged.noise_floor_px,
                            o.markers_used,
                            crate::pipeline::log::predicted_text(&f.active.status),
                            o.seconds
                        );
                        (f.active, f.warning)
                    }
                    Err(NotFresh::Cancelled) => {
                        tracing::info!(
                            "start-up self-calibration cancelled by shutdown: nothing saved, \
                             nothing published"
                        );
                        self.cancelled = true;
                        return;
                    }
                    Err(e) => fallback(format!("self-calibration failed: {e}")),
                }
            }
        };
        self.rest_px = rest;
        self.set_active(active, warning);
        self.set_rest(self.rest_px.clone());
        self.shared.startup.finish();
    }

    fn poll_commands(&mut self) {
        while let Ok(c) = self.commands.try_recv() {
            match c {
                Command::Recalibrate { reply } => self.recalibrate(reply),
                Command::ResetReference { reply } => {
                    let n = self
                        .ids
                        .iter()
                        .filter(|&&id| self.pairs[id as usize].is_some())
                        .count();
                    let r = if self.startup.is_some() {
                        refuse("the start-up calibration is still running")
                    } else if 2 * n < self.ids.len() {
                        refuse(&format!(
                            "only {n} of {} markers are tracked in this frame",
                            self.ids.len()
                        ))
                    } else {
                        // A marker not seen in this frame keeps its old rest position.
                        let rest = self
                            .pairs
                            .iter()
                            .zip(&self.rest_px)
                            .map(|(now, old)| now.or(*old))
                            .collect();
                        // Accepted in contact too: after a start-up on a touched gel the
                        // released gel reads as touched against the old reference, and this is
                        // the way out. The reply says so, in case the gel is touched now.
                        let touched = if self.contact {
                            "; the gel read as in contact against the old reference: if it is \
                             touched now, reset again once it is released"
                        } else {
                            ""
                        };
                        self.set_rest(rest);
                        tracing::info!("reference reset: {n} markers{touched}");
                        CommandReply {
                            success: true,
                            message: format!(
                                "the current shape is the rest shape ({n} markers){touched}"
                            ),
                        }
                    };
                    let _ = reply.send(r);
                }
            }
        }
    }

    fn recalibrate(&mut self, reply: tokio::sync::oneshot::Sender<CommandReply>) {
        let why = if self.startup.is_some() {
            Some("the start-up calibration is still running")
        } else if !matches!(self.recal, Recal::Idle) {
            Some("a calibration is already running")
        } else if self.contact {
            Some("the gel is in contact: release it and try again")
        } else {
            None
        };
        if let Some(why) = why {
            tracing::info!("recalibration refused: {why}");
            let _ = reply.send(refuse(why));
            return;
        }
        tracing::info!("recalibration: collecting rest frames");
        self.shared.recalibrating.store(true, Ordering::Relaxed);
        self.recal = Recal::Collecting {
            reply,
            frames: Vec::with_capacity(self.cfg.startup_rest_frames),
        };
    }

    /// Adds this frame to a recalibration collecting rest frames; starts MBSC when enough.
    fn collect_recalibration(&mut self) {
        let Recal::Collecting { frames, .. } = &mut self.recal else {
            return;
        };
        if self.contact {
            if let Recal::Collecting { reply, .. } = std::mem::replace(&mut self.recal, Recal::Idle)
            {
                self.shared.recalibrating.store(false, Ordering::Relaxed);
                let _ = reply.send(refuse(
                    "the gel was touched while collecting rest frames: release it and try again",
                ));
            }
            return;
        }
        frames.push(self.pairs.clone());
        if frames.len() < self.cfg.startup_rest_frames {
            return;
        }
        let Recal::Collecting { reply, frames } = std::mem::replace(&mut self.recal, Recal::Idle)
        else {
            return;
        };
        let rest = average_rest(&frames);
        let cfg = self.cfg.clone();
        let stop = self.shared.stop.clone();
        let current = (
            "the current calibration".to_string(),
            self.active.status.predicted_error_mm,
        );
        let (tx, rx) = mpsc::channel();
        let spawned = std::thread::Builder::new()
            .name("gelstereo-recal".into())
            .spawn(move || {
                let _ = tx.send(fresh(&cfg, &rest, current, &stop));
            });
        match spawned {
            Ok(thread) => {
                self.recal = Recal::Running {
                    reply,
                    result: rx,
                    thread,
                };
            }
            Err(e) => {
                self.shared.recalibrating.store(false, Ordering::Relaxed);
                let _ = reply.send(refuse(&format!("cannot start the calibration: {e}")));
            }
        }
    }

    /// Swaps in a finished recalibration (or reports its failure).
    fn poll_recalibration(&mut self) {
        let Recal::Running { result, .. } = &self.recal else {
            return;
        };
        let r = match result.try_recv() {
            Ok(r) => r,
            Err(mpsc::TryRecvError::Empty) => return,
            Err(mpsc::TryRecvError::Disconnected) => Err(NotFresh::ThreadDied),
        };
        let Recal::Running { reply, thread, .. } = std::mem::replace(&mut self.recal, Recal::Idle)
        else {
            return;
        };
        let _ = thread.join();
        self.shared.recalibrating.store(false, Ordering::Relaxed);
        let answer = match r {
            Ok(f) => {
                let o = &f.judged.outcome;
                let msg = format!(
                    "recalibrated: residual {:.4} mm, reprojection {:.4} px, {} markers, \
                     predicted error {}{}",
                    f.active.status.residual,
                    o.residuals
                        .get("reprojection_rms_px")
                        .copied()
                        .unwrap_or(f64::NAN),
                    o.markers_used,
                    crate::pipeline::log::predicted_text(&f.active.status),
                    f.warning
                        .as_ref()
                        .map_or(String::new(), |w| format!(" ({w})"))
                );
                tracing::info!("{msg}");
                self.set_active(f.active, f.warning);
                CommandReply {
                    success: true,
                    message: msg,
                }
            }
            Err(e) => {
                tracing::warn!("recalibration failed, keeping the current calibration: {e}");
                refuse(&format!(
                    "recalibration failed, the current calibration is kept: {e}"
                ))
            }
        };
        let _ = reply.send(answer);
    }
}

/// Why a fresh calibration gave nothing.
#[derive(Debug, thiserror::Error)]
enum NotFresh {
    /// Shutdown cancelled it: nothing to use, nothing saved, nothing to warn about.
    #[error("cancelled by shutdown")]
    Cancelled,
    /// MBSC itself failed.
    #[error("{0}")]
    Mbsc(#[source] crate::calibration::mbsc::MbscError),
    /// The quality gate finds it unfit.
    #[error("the quality gate rejects it: {why}")]
    Rejected { why: String },
    /// The gate doubts it and the fallback predicts no larger an error.
    #[error(
        "the quality gate doubts it ({why}), and it predicts no smaller an error \
         ({predicted_mm:.4} mm) than {fallback} ({fallback_mm:.4} mm)"
    )]
    NotBetter {
        why: String,
        predicted_mm: f64,
        fallback: String,
        fallback_mm: f64,
    },
    /// Its values do not make a sensor.
    #[error("{0}")]
    Invalid(#[from] calibrate::InvalidValues),
    /// The recalibration's thread ended without an answer.
    #[error("the calibration thread died")]
    ThreadDied,
}

/// A self-calibration the daemon uses.
struct Fresh {
    active: Active,
    judged: calibrate::Judged,
    /// Why it is used although the gate doubts it (it predicts better than the fallback).
    warning: Option<String>,
}

/// MBSC, the gate, the choice against the fallback (named, with its predicted error in mm), and
/// persisting a good result: the active calibration it gives. The daemon's stop flag cancels it.
fn fresh(
    cfg: &DaemonConfig,
    rest: &crate::track::RestMarkers,
    fallback: (String, f64),
    stop: &Arc<std::sync::atomic::AtomicBool>,
) -> Result<Fresh, NotFresh> {
    let obs = &rest.observations;
    let s = &cfg.sensor;
    let anchor = cfg.reference.as_ref().map(|r| {
        tracing::info!(
            "self-calibration anchored to the reference calibration {} ({})",
            r.path.display(),
            r.method
        );
        &r.anchor
    });
    let cancel = crate::calibration::Cancel::on(stop.clone());
    let o = match calibrate::self_calibrate(s, obs, rest.noise_floor_px(), anchor, &cancel) {
        Ok(o) => o,
        Err(crate::calibration::mbsc::MbscError::Cancelled) => return Err(NotFresh::Cancelled),
        Err(e) => return Err(NotFresh::Mbsc(e)),
    };
    let o = if o.alternatives.is_empty() {
        o
    } else {
        let last = calibrate::last_good_file(s, &cfg.calibration_file).ok();
        // A last good file that lists other solutions was itself an ambiguous self-calibration.
        let undecided = last
            .as_ref()
            .is_some_and(|(_, f)| f.parameters.iter().any(|p| !p.alternatives.is_empty()));
        let reference = last.map(|(a, _)| a);
        calibrate::resolve_ambiguity(
            o,
            reference.as_ref().map(|a| calibrate::Reference {
                values: &a.values,
                name: format!(
                    "the last good calibration ({})",
                    cfg.calibration_file.display()
                ),
                undecided,
            }),
        )
    };
    let judged = calibrate::judge(s, o, rest, &cfg.tunables.snapshot().gate);
    let (fallback_name, fallback_mm) = fallback;
    let predicted = judged.predicted_mm();
    let warning = match &judged.verdict {
        calibrate::Verdict::Pass => None,
        calibrate::Verdict::Unfit(why) => {
            return Err(NotFresh::Rejected { why: why.clone() });
        }
        calibrate::Verdict::Doubtful(why) if !calibrate::use_fresh(&judged, fallback_mm) => {
            return Err(NotFresh::NotBetter {
                why: why.clone(),
                predicted_mm: predicted,
                fallback: fallback_name,
                fallback_mm,
            });
        }
        calibrate::Verdict::Doubtful(why) => Some(format!(
            "self-calibration used although {why}: that is still below the predicted error of \
             {fallback_name} ({fallback_mm:.4} mm), so it is the best calibration available"
        )),
    };
    // A shutdown that came during the last stage: the result is whole, but the daemon is
    // leaving; it is not saved, so no file is written while the process is being stopped.
    if cancel.is_cancelled() {
        return Err(NotFresh::Cancelled);
    }
    let o = &judged.outcome;
    let a = calibrate::active(
        s,
        &o.values,
        CalibrationStatus {
            source: CalibrationSource::Fresh,
            method: o.method.to_string(),
            residual: calibrate::residual_of(&o.residuals),
            predicted_error_mm: predicted,
            created: SystemTime::now(),
        },
    )?;
    if let Some(w) = &warning {
        tracing::warn!("{w}");
    }
    // Saved whenever used: a doubtful one is used only where it predicts better than the file
    // it replaces (which is kept as `.prev`).
    if cfg.persist {
        let path = &cfg.calibration_file;
        // A good calibration is used even when it cannot be saved; the next start-up redoes it.
        match CalibrationFile::from_outcome(&s.id, o)
            .with_prediction(judged.predicted)
            .write_atomic_keeping(path)
        {
            // Where the file it replaces went is said: it may be one the user made offline.
            Ok(Some(Kept::Prev(kept))) => tracing::info!(
                "calibration saved to {}, the file it replaces kept as {}",
                path.display(),
                kept.display()
            ),
            Ok(Some(Kept::Unreadable(kept))) => tracing::warn!(
                "calibration saved to {}; the file there was not a calibration, kept as {}",
                path.display(),
                kept.display()
            ),
            Ok(None) => tracing::info!("calibration saved to {}", path.display()),
            Err(e) => tracing::error!("the calibration is used but not saved: {e}"),
        }
    }
    Ok(Fresh {
        active: a,
        judged,
        warning,
    })
}

fn refuse(why: &str) -> CommandReply {
    CommandReply {
        success: false,
        message: why.to_string(),
    }
}

pub(super) fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}
