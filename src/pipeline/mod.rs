//! The daemon's pipeline: frame source, detection and tracking, reconstruction, publishing.
//!
//! [`config`] is the daemon configuration (`config/daemon.toml`), validated once into
//! [`config::DaemonConfig`]; it composes the sources' own configurations and the `[ros]` table.
//!
//! [`output`] is the contract between the pipeline and whatever publishes its results (ROS 2,
//! MCAP recording): the pipeline produces [`output::MarkerCloud`]s and [`output::Health`]
//! snapshots and takes [`output::Command`]s back.
//!
//! # Stages
//! Four threads joined by [`queue::DropQueue`]s, so that the stages overlap: while the worker
//! detects one frame, the next is decoded. The queue after the source drops the oldest frame when
//! full (and counts it), so overload costs frames, never latency; the stages after it hold a frame
//! each at most:
//! 1. **source**: reads the [`crate::source::Source`], counts skipped frames, and reopens a failed
//!    source with backoff (an error in [`output::Health`] meanwhile);
//! 2. **decode**: turns the frame's images to grey ([`crate::source::Encoded::decode`]: PNG files
//!    of a recording, a camera's MJPEG buffers), the right image on a second thread of its own
//!    (`helper`) while this one decodes the left; an undecodable frame is skipped and counted; the
//!    decoded frame waits for the worker, one frame ahead of it;
//! 3. **worker** (`worker`): detection (the right image on its own persistent thread), tracking,
//!    reconstruction (a batch into buffers the worker owns), displacements and contact; the
//!    start-up calibration and the commands;
//! 4. **publisher**: hands each cloud to every output, measures capture-to-publish latency, and
//!    publishes a health snapshot about once a second.
//!
//! [`run`] is async only to wait: for its shutdown future, for commands, and for the threads to
//! drain. CPU work never runs on the async threads.
//!
//! # Start-up
//! The first `startup.rest_frames` frames are the rest shape. By policy, MBSC runs on their mean
//! marker pixels (the front end's one averaging rule); a result passing the quality gate
//! ([`calibrate::judge`]) is used and saved atomically. One the gate doubts (a predicted error
//! above its limit) is used (and saved) only where it predicts a smaller error than the fallback:
//! the last good calibration file, else the reference, else the nominal values, taken with a
//! warning in the log and a `Warn` level in every health snapshot. Clouds are published from
//! then on.

pub mod calibrate;
pub mod config;
mod helper;
pub mod log;
pub mod output;
pub mod queue;
pub mod tunables;
mod worker;

use crate::recording::GrayImage;
use crate::source::convert::DecodeError;
use crate::source::{Backoff, Encoded, EncodedFrame, Frame, Next, Source};
use config::{DaemonConfig, SourceConfig};
use output::{CalibrationStatus, Command, Health, Level, MarkerCloud, Output};
use queue::{DropQueue, Pop};
use std::future::Future;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::mpsc;
use worker::lock;
pub use worker::WorkerError;

/// Health snapshots are this far apart.
pub const HEALTH_INTERVAL: Duration = Duration::from_secs(1);
/// After shutdown, the threads get this long to drain before `run` gives up on them: the daemon
/// must be gone within 2 s of a SIGTERM, well inside systemd's `TimeoutStopSec` (the start-up
/// calibration is cancelled at once, the queues hold a few frames, sources wake every 50 ms).
pub const DRAIN_DEADLINE: Duration = Duration::from_millis(1500);

/// Why the pipeline could not run: the configuration cannot work (bad input,
/// [`PipelineError::is_bad_input`]), or the pipeline itself failed.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The simulated source cannot start.
    #[error("simulated source: {0}")]
    SimSource(#[source] crate::sim::SimError),
    /// The replayed recording cannot be opened.
    #[error("{0}")]
    Replay(#[source] crate::recording::RecordingError),
    /// The cameras cannot be opened.
    #[error("{0}")]
    Cameras(#[source] crate::source::SourceError),
    /// `source.kind = "v4l2"` in a build without the `v4l2` feature.
    #[error(
        "{}: source.kind = \"v4l2\": this gelstereo was built without the `v4l2` feature \
         (cargo build --features v4l2)",
        config.display()
    )]
    NoV4l2 { config: PathBuf },
    /// The source's images are not the size of the sensor configuration's cameras.
    #[error(
        "{source_name}: images are {}x{}, but the sensor configuration's cameras are {}x{}",
        images.0,
        images.1,
        cameras.0,
        cameras.1
    )]
    ImageSize {
        source_name: String,
        images: (u32, u32),
        cameras: (u32, u32),
    },
    /// The worker cannot be set up for the sensor configuration (file `sensor`).
    #[error("{}: {source}", sensor.display())]
    Worker {
        sensor: PathBuf,
        #[source]
        source: WorkerError,
    },
    /// A thread of the pipeline cannot be started.
    #[error("cannot start the {thread} thread: {source}")]
    Thread {
        thread: String,
        #[source]
        source: std::io::Error,
    },
    /// A thread died.
    #[error("a pipeline thread panicked")]
    Panicked,
    /// The threads would not stop within `deadline` of shutdown.
    #[error("the pipeline did not drain within {:.1} s", deadline.as_secs_f64())]
    Drain { deadline: Duration },
}

impl PipelineError {
    /// Whether the configuration is at fault (exit code 2), not the pipeline. A worker that
    /// cannot be set up counts as the configuration's, its helper thread included, as it
    /// always has.
    pub fn is_bad_input(&self) -> bool {
        !matches!(
            self,
            PipelineError::Thread { .. } | PipelineError::Panicked | PipelineError::Drain { .. }
        )
    }
}

/// What a run did.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    pub frames_captured: u64,
    pub frames_published: u64,
    pub frames_dropped: u64,
    pub frames_skipped: u64,
    /// Times the source failed and was reopened.
    pub source_failures: u64,
    pub markers_total: usize,
    pub calibration: CalibrationStatus,
    /// The run ended because its source did (a recording), not by shutdown.
    pub source_ended: bool,
    /// Why nothing was published, when the start-up never finished.
    pub startup_failure: Option<String>,
}

/// State the stages share: counters, the calibration status, errors.
pub(crate) struct Shared {
    stop: Arc<AtomicBool>,
    source_name: String,
    captured: AtomicU64,
    published: AtomicU64,
    dropped: AtomicU64,
    skipped: AtomicU64,
    source_failures: AtomicU64,
    source_error: Mutex<Option<String>>,
    calibration: Mutex<CalibrationStatus>,
    calibration_warning: Mutex<Option<String>>,
    startup: Startup,
    recalibrating: AtomicBool,
    markers_total: AtomicUsize,
    /// The source waits for the pipeline (a replay as fast as possible): then no stage drops
    /// anything, the clouds wait for the publisher as the frames wait for the worker.
    lossless: bool,
}

/// The start-up as the other threads see it, in one place; only the worker writes it. What it
/// is doing until it has finished (collecting rest frames, waiting for a still gel: the health
/// line's status), whether it still runs (an atomic beside the text, since a source that can
/// wait for the start-up reads it every frame), and why it never finished (the worker's frames
/// ended first).
#[derive(Debug)]
struct Startup {
    status: Mutex<Option<String>>,
    running: AtomicBool,
    failure: Mutex<Option<String>>,
}

impl Startup {
    fn new() -> Self {
        Self {
            status: Mutex::new(Some("starting".into())),
            running: AtomicBool::new(true),
            failure: Mutex::new(None),
        }
    }

    /// What the start-up is doing now.
    fn report(&self, what: String) {
        *worker::lock(&self.status) = Some(what);
    }

    /// The start-up has finished: sources that held back for it run at their own pace.
    fn finish(&self) {
        *worker::lock(&self.status) = None;
        self.running.store(false, Ordering::Relaxed);
    }

    /// The start-up never finished, and why.
    fn fail(&self, why: String) {
        *worker::lock(&self.failure) = Some(why);
    }

    fn running(&self) -> bool {
        self.running.load(Ordering::Relaxed)
    }

    fn status(&self) -> Option<String> {
        worker::lock(&self.status).clone()
    }

    fn failure(&self) -> Option<String> {
        worker::lock(&self.failure).clone()
    }
}

/// Opens the configured frame source; `stop` interrupts its waits at shutdown.
pub fn open_source(
    cfg: &DaemonConfig,
    stop: Arc<AtomicBool>,
) -> Result<Box<dyn Source>, PipelineError> {
    Ok(match &cfg.source {
        SourceConfig::Sim(s) => Box::new(
            crate::source::sim::SimSource::new(&cfg.sensor, s.clone(), stop)
                .map_err(PipelineError::SimSource)?,
        ),
        SourceConfig::Replay(r) => Box::new(
            crate::source::replay::ReplaySource::from_config(r, stop)
                .map_err(PipelineError::Replay)?,
        ),
        #[cfg(feature = "v4l2")]
        SourceConfig::V4l2(v) => Box::new(
            crate::source::v4l2::V4l2Source::open(v.clone(), cfg.tunables.clone(), stop)
                .map_err(PipelineError::Cameras)?,
        ),
        #[cfg(not(feature = "v4l2"))]
        SourceConfig::V4l2(_) => {
            return Err(PipelineError::NoV4l2 {
                config: cfg.path.clone(),
            })
        }
    })
}

/// Runs the configured pipeline until `shutdown` completes (or a recording source ends), then
/// drains: frames in the queues are processed and published, outputs are finished.
pub async fn run(
    config: DaemonConfig,
    outputs: Vec<Box<dyn Output>>,
    commands: mpsc::Receiver<Command>,
    shutdown: impl Future<Output = ()>,
) -> Result<Summary, PipelineError> {
    let stop = Arc::new(AtomicBool::new(false));
    let source = open_source(&config, stop.clone())?;
    run_with_source(config, source, stop, outputs, commands, shutdown).await
}

/// [`run`] with a source of the caller's (tests, other cameras). `stop` is set at shutdown;
/// give the same flag to the source so that it can stop waiting.
pub async fn run_with_source(
    config: DaemonConfig,
    source: Box<dyn Source>,
    stop: Arc<AtomicBool>,
    outputs: Vec<Box<dyn Output>>,
    mut commands: mpsc::Receiver<Command>,
    shutdown: impl Future<Output = ()>,
) -> Result<Summary, PipelineError> {
    let size = source.image_size();
    let cam = config.sensor.rig.left;
    if size != (cam.width, cam.height) {
        return Err(PipelineError::ImageSize {
            source_name: source.name(),
            images: size,
            cameras: (cam.width, cam.height),
        });
    }
    let cfg = Arc::new(config);
    let shared = Arc::new(Shared {
        stop: stop.clone(),
        source_name: source.name(),
        captured: AtomicU64::new(0),
        published: AtomicU64::new(0),
        dropped: AtomicU64::new(0),
        skipped: AtomicU64::new(0),
        source_failures: AtomicU64::new(0),
        source_error: Mutex::new(None),
        calibration: Mutex::new(calibrate::nominal(&cfg.sensor).status),
        calibration_warning: Mutex::new(None),
        startup: Startup::new(),
        recalibrating: AtomicBool::new(false),
        markers_total: AtomicUsize::new(0),
        lossless: source.can_wait(),
    });
    let raw = Arc::new(DropQueue::new(cfg.frame_queue));
    // One decoded frame waits for the worker while it works on the one before.
    let frames = Arc::new(DropQueue::new(1));
    let clouds = Arc::new(DropQueue::new(cfg.cloud_queue));
    let (cmd_tx, cmd_rx) = std::sync::mpsc::channel();
    let worker = worker::Worker::new(
        cfg.clone(),
        shared.clone(),
        size,
        cmd_rx,
        frames.clone(),
        clouds.clone(),
    )
    .map_err(|source| PipelineError::Worker {
        sensor: cfg.sensor.path.clone(),
        source,
    })?;
    let thread = |thread: &str| {
        let thread = thread.to_string();
        move |source| PipelineError::Thread { thread, source }
    };
    let decode_right =
        helper::Helper::spawn("decode-right", move |e: Encoded| e.decode(size.0, size.1))
            .map_err(thread("decode-right"))?;
    tracing::info!("pipeline: {} -> {}", shared.source_name, cfg.sensor.name);

    let spawn = |name: &str, f: Box<dyn FnOnce() + Send>| {
        std::thread::Builder::new()
            .name(format!("gelstereo-{name}"))
            .spawn(f)
            .map_err(thread(name))
    };
    let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
    let threads = [
        spawn("source", {
            let (sh, q) = (shared.clone(), raw.clone());
            Box::new(move || source_loop(source, &sh, &q))
        })?,
        spawn("decode", {
            let (sh, input, output) = (shared.clone(), raw.clone(), frames.clone());
            Box::new(move || decode_loop(&input, &output, size, &decode_right, &sh))
        })?,
        spawn("worker", Box::new(move || worker.run()))?,
        spawn("publish", {
            let (sh, q) = (shared.clone(), clouds.clone());
            Box::new(move || {
                publish_loop(outputs, &sh, &q);
                let _ = done_tx.send(());
            })
        })?,
    ];

    let forward = async move {
        while let Some(c) = commands.recv().await {
            if cmd_tx.send(c).is_err() {
                break;
            }
        }
        // No more commands is no reason to stop.
        std::future::pending::<()>().await
    };
    let source_ended = tokio::select! {
        _ = shutdown => {
            tracing::info!("shutting down: draining the pipeline");
            false
        }
        _ = done_rx => {
            tracing::info!("the source ended");
            true
        }
        _ = forward => false,
    };
    stop.store(true, Ordering::Relaxed);
    let joined = tokio::time::timeout(
        DRAIN_DEADLINE,
        tokio::task::spawn_blocking(move || {
            // Every thread joined, even after one that panicked.
            threads
                .into_iter()
                .map(|t| t.join().is_ok())
                .collect::<Vec<_>>()
                .into_iter()
                .all(|ok| ok)
        }),
    )
    .await;
    match joined {
        Ok(Ok(true)) => {}
        Ok(_) => return Err(PipelineError::Panicked),
        Err(_) => {
            return Err(PipelineError::Drain {
                deadline: DRAIN_DEADLINE,
            })
        }
    }
    let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
    let calibration = lock(&shared.calibration).clone();
    let startup_failure = shared.startup.failure();
    Ok(Summary {
        frames_captured: n(&shared.captured),
        frames_published: n(&shared.published),
        frames_dropped: n(&shared.dropped),
        frames_skipped: n(&shared.skipped),
        source_failures: n(&shared.source_failures),
        markers_total: shared.markers_total.load(Ordering::Relaxed),
        calibration,
        source_ended,
        startup_failure,
    })
}

/// The source stage: reads frames into the queue, skips unreadable ones, reopens a failed
/// source with backoff, until stopped or the source ends.
fn source_loop(mut source: Box<dyn Source>, sh: &Shared, q: &DropQueue<EncodedFrame>) {
    let _close = q.closer();
    let mut backoff = Backoff::default();
    let can_wait = source.can_wait();
    let can_wait_at_startup = source.can_wait_at_startup();
    while !sh.stop.load(Ordering::Relaxed) {
        let f: EncodedFrame = match source.next() {
            Ok(Next::Frame(f)) => f.into(),
            Ok(Next::Encoded(f)) => f,
            Ok(Next::Skipped { seq, reason }) => {
                tracing::warn!("{}: frame {seq} skipped: {reason}", sh.source_name);
                sh.skipped.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            Ok(Next::End) => break,
            Err(e) => {
                tracing::error!("{e}; reopening");
                sh.source_failures.fetch_add(1, Ordering::Relaxed);
                *lock(&sh.source_error) = Some(e.to_string());
                loop {
                    let wait = backoff.next_delay();
                    if !crate::source::sleep_until(
                        Instant::now() + wait,
                        &sh.stop,
                        Duration::from_millis(50),
                    ) {
                        break;
                    }
                    match source.reopen() {
                        Ok(()) => {
                            tracing::warn!("{}: reopened", sh.source_name);
                            *lock(&sh.source_error) = None;
                            backoff.reset();
                            break;
                        }
                        Err(e) => {
                            tracing::warn!("{e}; next attempt in {:?}", backoff.upcoming());
                            *lock(&sh.source_error) = Some(e.to_string());
                        }
                    }
                }
                continue;
            }
        };
        sh.captured.fetch_add(1, Ordering::Relaxed);
        if can_wait {
            if q.push_wait(f, &sh.stop).is_err() {
                break;
            }
        } else if can_wait_at_startup && sh.startup.running() {
            let t = Instant::now();
            if q.push_wait(f, &sh.stop).is_err() {
                break;
            }
            source.held_back(t.elapsed());
        } else if q.push(f).is_some() {
            sh.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The decode stage: every frame's images to grey, the right image on the helper thread while
/// this one decodes the left; a frame that does not decode is skipped and counted. Each decoded
/// frame waits for the worker to take it (it is not dropped: the source's queue did the
/// dropping), until the source's queue is closed and drained or the worker has ended.
fn decode_loop(
    input: &DropQueue<EncodedFrame>,
    output: &DropQueue<Frame>,
    (w, h): (u32, u32),
    right: &helper::Helper<Encoded, Result<GrayImage, DecodeError>>,
    sh: &Shared,
) {
    let (_close_in, _close_out) = (input.closer(), output.closer());
    loop {
        let f = match input.pop(Duration::from_secs(1)) {
            Pop::Item(f) => f,
            Pop::Empty => continue,
            Pop::Closed => break,
        };
        let seq = f.seq;
        let decoded = f.decode((w, h), |l, r| {
            right.start(r);
            let l = l.decode(w, h);
            (l, right.finish())
        });
        match decoded {
            Ok(frame) => {
                if output.push_until_closed(frame).is_err() {
                    break;
                }
            }
            Err(reason) => {
                // A frame that does not decode was not captured after all, as one the source
                // could not read.
                tracing::warn!("{}: frame {seq} skipped: {reason}", sh.source_name);
                sh.captured.fetch_sub(1, Ordering::Relaxed);
                sh.skipped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

/// Capture-to-publish latencies of one health interval.
#[derive(Default)]
struct Window {
    latencies: Vec<Duration>,
    published_at_start: u64,
    skipped_at_start: u64,
    start: Option<Instant>,
    tracked: usize,
}

fn percentile(sorted: &[Duration], q: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    let k = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[k.min(sorted.len() - 1)]
}

impl Shared {
    fn health(&self, w: &mut Window) -> Health {
        let now = Instant::now();
        let n = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let published = n(&self.published);
        let skipped = n(&self.skipped);
        let dt = w
            .start
            .map_or(HEALTH_INTERVAL, |s| now - s)
            .as_secs_f64()
            .max(1e-3);
        w.latencies.sort_unstable();
        let calibration = lock(&self.calibration).clone();
        let startup = self.startup.status();
        let (level, message) = if let Some(e) = lock(&self.source_error).clone() {
            (Level::Error, e)
        } else if let Some(s) = startup.clone() {
            (Level::Ok, s)
        } else if let Some(w) = lock(&self.calibration_warning).clone() {
            (Level::Warn, w)
        } else if skipped > w.skipped_at_start {
            (
                Level::Warn,
                format!("{} unreadable frames skipped", skipped - w.skipped_at_start),
            )
        } else {
            (Level::Ok, "ok".to_string())
        };
        let h = Health {
            level,
            message,
            source: self.source_name.clone(),
            frame_rate_hz: (published - w.published_at_start) as f64 / dt,
            latency_p50: percentile(&w.latencies, 0.5),
            latency_p99: percentile(&w.latencies, 0.99),
            frames_captured: n(&self.captured),
            frames_published: published,
            frames_dropped: n(&self.dropped),
            frames_skipped: skipped,
            markers_tracked: w.tracked,
            markers_total: self.markers_total.load(Ordering::Relaxed),
            calibration,
            recalibrating: self.recalibrating.load(Ordering::Relaxed),
            log_writes_dropped: log::dropped_writes(),
            starting: startup.is_some(),
        };
        w.latencies.clear();
        w.published_at_start = published;
        w.skipped_at_start = skipped;
        w.start = Some(now);
        h
    }
}

/// The publishing stage: every cloud to every output, latency measured at hand-off, a health
/// snapshot every [`HEALTH_INTERVAL`]; outputs are finished when the cloud queue closes.
fn publish_loop(mut outputs: Vec<Box<dyn Output>>, sh: &Shared, q: &DropQueue<MarkerCloud>) {
    let _close = q.closer();
    let mut w = Window {
        start: Some(Instant::now()),
        ..Window::default()
    };
    let mut next_health = Instant::now() + HEALTH_INTERVAL;
    // One warning per output and interval, so a broken output does not flood the log.
    let mut warned = vec![false; outputs.len()];
    let health_to_all = |outputs: &mut Vec<Box<dyn Output>>, h: &Health| {
        for o in outputs.iter_mut() {
            if let Err(e) = o.publish_health(h) {
                tracing::warn!("{e}");
            }
        }
    };
    loop {
        let wait = next_health.saturating_duration_since(Instant::now());
        match q.pop(wait) {
            Pop::Item(c) => {
                for (o, warned) in outputs.iter_mut().zip(warned.iter_mut()) {
                    if let Err(e) = o.publish_cloud(&c) {
                        if !*warned {
                            tracing::warn!("{e}");
                            *warned = true;
                        }
                    }
                }
                // The markers' latency is measured before the images are handed on.
                let latency = SystemTime::now()
                    .duration_since(c.capture)
                    .unwrap_or(Duration::ZERO);
                if c.images.is_some() {
                    for o in outputs.iter_mut() {
                        if let Err(e) = o.publish_images(&c) {
                            tracing::debug!("{e}");
                        }
                    }
                }
                w.latencies.push(latency);
                w.tracked = c.tracked();
                sh.published.fetch_add(1, Ordering::Relaxed);
            }
            Pop::Empty => {}
            Pop::Closed => break,
        }
        if Instant::now() >= next_health {
            let h = sh.health(&mut w);
            health_to_all(&mut outputs, &h);
            warned.iter_mut().for_each(|x| *x = false);
            next_health += HEALTH_INTERVAL;
            if next_health < Instant::now() {
                next_health = Instant::now() + HEALTH_INTERVAL;
            }
        }
    }
    let h = sh.health(&mut w);
    health_to_all(&mut outputs, &h);
    for o in outputs.iter_mut() {
        if let Err(e) = o.finish() {
            tracing::warn!("{e}");
        }
    }
}
