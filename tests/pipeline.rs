//! The daemon's pipeline on simulated input:
//! - replay of a simulated recording: published points match the ground truth;
//! - truncated and corrupt frames are skipped and counted, the stream goes on;
//! - a source that fails and recovers (an error in health meanwhile);
//! - a source faster than the pipeline: drops counted, latency bounded by the queues;
//! - recalibration: swapped in with its residual, a second request refused while one runs,
//!   refused while the gel is in contact; reset of the reference;
//! - shutdown (through the future, and SIGTERM to `gelstereo run`) during a calibration write
//!   leaves a whole valid calibration file;
//! - a restarted daemon reuses the last good calibration when self-calibration fails the gate
//!   or is not run;
//! - bad configurations: a message naming file and key, exit code 2.

use gelstereo::calibration::CalibrationFile;
use gelstereo::config::SensorConfig;
use gelstereo::pipeline::config::{DaemonConfig, RawDaemonConfig};
use gelstereo::pipeline::output::{
    CalibrationSource, Command, CommandReply, Health, Level, MarkerCloud, Output, OutputError,
};
use gelstereo::pipeline::{run, run_with_source, Summary};
use gelstereo::recording::{GrayImage, Recording};
use gelstereo::source::sim::{SimScript, SimSourceConfig};
use gelstereo::source::{Frame, Next, Source, SourceError};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::{mpsc, oneshot};

const TIP: &str = include_str!("../config/tip.toml");
/// Rest frames at the start of the test recordings and fake sources.
const REST: usize = 8;
/// Rest frames the tests' daemons average at start-up.
const STARTUP_REST: usize = 6;
/// A fast replay drops nothing whatever the queue depths (the source and the worker wait): the
/// default queues, so that every frame's cloud can be compared with its truth.
const LOSSLESS: &str = "";
/// Every run must end within this (a hang is a failure, not a stuck CI).
const RUN_LIMIT: Duration = Duration::from_secs(120);

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gelstereo-pipe-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The simulated Tip: rest frames, then presses.
fn script() -> &'static SimScript {
    static S: OnceLock<SimScript> = OnceLock::new();
    S.get_or_init(|| {
        SimScript::new(
            &SensorConfig::builtin("tip").unwrap(),
            SimSourceConfig {
                rest_frames: REST,
                press_frames: 40,
                rate_hz: Some(60.0),
                ..SimSourceConfig::default()
            },
        )
        .unwrap()
    })
}

/// A recording of the script's first frames, with truth (made once per test binary).
fn recording() -> &'static Path {
    static R: OnceLock<PathBuf> = OnceLock::new();
    R.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("gelstereo-pipe-{}-rec", std::process::id()));
        script()
            .write_recording(TIP.to_string(), &dir, REST + 40)
            .unwrap()
    })
}

/// Rendered rest frames and one deeply pressed frame, in memory.
struct Frames {
    rest: Vec<(GrayImage, GrayImage)>,
    pressed: (GrayImage, GrayImage),
}

fn frames() -> &'static Frames {
    static F: OnceLock<Frames> = OnceLock::new();
    F.get_or_init(|| {
        let s = script();
        let rest = (0..REST as u64)
            .map(|k| {
                let p = s.render(k);
                (p.left, p.right)
            })
            .collect();
        // The deepest press of the script.
        let deepest = (REST as u64..REST as u64 + 40)
            .max_by(|&a, &b| depth(s, a).total_cmp(&depth(s, b)))
            .unwrap();
        let p = s.render(deepest);
        Frames {
            rest,
            pressed: (p.left, p.right),
        }
    })
}

fn depth(s: &SimScript, k: u64) -> f64 {
    match &s.spec(k).view {
        gelstereo::sim::View::Contact {
            indentation: Some(i),
        } => i.depth,
        _ => 0.0,
    }
}

fn config(toml: &str) -> DaemonConfig {
    let path = Path::new("test.toml");
    DaemonConfig::validate(RawDaemonConfig::from_toml(toml, path).unwrap(), path).unwrap()
}

/// A daemon configuration with the tests' start-up and a calibration file in `dir`.
fn base_toml(dir: &Path, startup: &str) -> String {
    format!(
        "sensor = \"tip\"\ncalibration_file = \"{}\"\n[startup]\ncalibration = \"{startup}\"\n\
         rest_frames = {STARTUP_REST}\n[ros]\nenabled = false\n",
        dir.join("cal.json").display()
    )
}

/// An output that keeps everything it is given.
#[derive(Clone, Default)]
struct Collect {
    clouds: Arc<Mutex<Vec<(MarkerCloud, Duration)>>>,
    health: Arc<Mutex<Vec<Health>>>,
    finished: Arc<AtomicBool>,
}

impl Output for Collect {
    fn publish_cloud(&mut self, c: &MarkerCloud) -> Result<(), OutputError> {
        let lat = SystemTime::now()
            .duration_since(c.capture)
            .unwrap_or_default();
        self.clouds.lock().unwrap().push((c.clone(), lat));
        Ok(())
    }
    fn publish_health(&mut self, h: &Health) -> Result<(), OutputError> {
        self.health.lock().unwrap().push(h.clone());
        Ok(())
    }
    fn finish(&mut self) -> Result<(), OutputError> {
        self.finished.store(true, Ordering::SeqCst);
        Ok(())
    }
}

impl Collect {
    fn clouds(&self) -> Vec<(MarkerCloud, Duration)> {
        self.clouds.lock().unwrap().clone()
    }
    fn last_contact(&self) -> Option<bool> {
        self.clouds.lock().unwrap().last().map(|c| c.0.contact)
    }
}

/// An in-memory source: rest frames in a loop (or the pressed frame while `press` is set), at a
/// set interval or as fast as taken; it can fail once at `fail_at` and refuse `reopen_failures`
/// reopens.
struct FakeSource {
    seq: u64,
    limit: u64,
    interval: Option<Duration>,
    next_due: Option<Instant>,
    press: Arc<AtomicBool>,
    fail_at: Option<u64>,
    reopen_failures: usize,
    failed: bool,
    /// Ends after this long (for sources as fast as possible).
    run_for: Option<Duration>,
    started: Option<Instant>,
}

impl FakeSource {
    fn new(limit: u64, interval: Option<Duration>) -> Self {
        Self {
            seq: 0,
            limit,
            interval,
            next_due: None,
            press: Arc::new(AtomicBool::new(false)),
            fail_at: None,
            reopen_failures: 0,
            failed: false,
            run_for: None,
            started: None,
        }
    }
}

impl Source for FakeSource {
    fn name(&self) -> String {
        "fake".into()
    }
    fn image_size(&self) -> (u32, u32) {
        (640, 480)
    }
    fn next(&mut self) -> Result<Next, SourceError> {
        let started = *self.started.get_or_insert_with(Instant::now);
        if self.seq >= self.limit || self.run_for.is_some_and(|d| started.elapsed() > d) {
            return Ok(Next::End);
        }
        if self.failed {
            return Err(SourceError::Read {
                source_name: "fake".into(),
                reason: "still unplugged".into(),
            });
        }
        if Some(self.seq) == self.fail_at {
            self.failed = true;
            self.fail_at = None;
            return Err(SourceError::Read {
                source_name: "fake".into(),
                reason: "device unplugged".into(),
            });
        }
        if let Some(iv) = self.interval {
            let due = *self.next_due.get_or_insert_with(Instant::now);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
            // A late source does not catch up in a burst: the next frame is an interval away.
            self.next_due = Some((due + iv).max(Instant::now()));
        }
        let f = frames();
        let (l, r) = if self.press.load(Ordering::Relaxed) {
            &f.pressed
        } else {
            &f.rest[self.seq as usize % f.rest.len()]
        };
        let seq = self.seq;
        self.seq += 1;
        Ok(Next::Frame(Frame {
            seq,
            capture: SystemTime::now(),
            stamp: None,
            left: l.clone(),
            right: r.clone(),
        }))
    }
    fn reopen(&mut self) -> Result<(), SourceError> {
        if self.reopen_failures > 0 {
            self.reopen_failures -= 1;
            return Err(SourceError::Open {
                source_name: "fake".into(),
                reason: "no such device".into(),
            });
        }
        self.failed = false;
        Ok(())
    }
}

/// Runs a pipeline on a source until it ends or `shutdown` completes.
async fn run_fake(
    cfg: DaemonConfig,
    source: FakeSource,
    out: &Collect,
    commands: mpsc::Receiver<Command>,
    shutdown: impl std::future::Future<Output = ()>,
) -> Summary {
    let stop = Arc::new(AtomicBool::new(false));
    tokio::time::timeout(
        RUN_LIMIT,
        run_with_source(
            cfg,
            Box::new(source),
            stop,
            vec![Box::new(out.clone())],
            commands,
            shutdown,
        ),
    )
    .await
    .expect("the pipeline ends")
    .expect("the pipeline runs")
}

fn never() -> impl std::future::Future<Output = ()> {
    std::future::pending()
}

/// Published points against the truth of the frame each came from.
fn errors_against_truth(rec: &Recording, clouds: &[(MarkerCloud, Duration)]) -> Vec<f64> {
    let mut errs = Vec::new();
    for (c, _) in clouds {
        let truth = rec.truth(c.seq as usize).unwrap().unwrap();
        for p in &c.points {
            let (Some(x), Some(t)) = (p.position, truth.markers.iter().find(|m| m.id == p.id))
            else {
                continue;
            };
            errs.push((x - t.position).norm());
        }
    }
    errs
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// The simulated sensor is the nominal one, so with nominal values any error is detection and
/// tracking: centres good to about 0.02 px (rim bias removed) give about 0.004 mm in depth on
/// Tip (z^2 / (f b) = 0.2 mm per pixel of disparity); pressed markers are seen obliquely and
/// their centres are worse. Tolerances: 0.01 mm on the median, 0.05 mm (a quarter pixel of
/// disparity) on the 99th percentile. Measured: 0.002 and 0.015 mm.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replayed_points_match_the_truth() {
    let dir = tmp("truth");
    let rec_dir = recording();
    let cfg = config(&format!(
        "{}\n[source]\nkind = \"replay\"\npath = \"{}\"\npace = \"fast\"\n{LOSSLESS}",
        base_toml(&dir, "nominal"),
        rec_dir.display()
    ));
    let out = Collect::default();
    let (_tx, rx) = mpsc::channel(1);
    let s = tokio::time::timeout(
        RUN_LIMIT,
        run(cfg, vec![Box::new(out.clone())], rx, never()),
    )
    .await
    .unwrap()
    .unwrap();
    let rec = Recording::open(rec_dir).unwrap();
    assert_eq!(s.frames_captured, rec.len() as u64);
    assert_eq!(s.frames_skipped, 0);
    assert_eq!(s.frames_dropped, 0, "a fast replay loses nothing");
    assert!(out.finished.load(Ordering::SeqCst));
    let clouds = out.clouds();
    assert_eq!(clouds.len() as u64 + STARTUP_REST as u64, rec.len() as u64);
    assert!(clouds.len() >= 20, "{} clouds", clouds.len());
    assert!(s.markers_total >= 250, "{} markers", s.markers_total);
    assert!(clouds.iter().any(|c| c.0.contact), "no press seen");
    let mut e = errors_against_truth(&rec, &clouds);
    let (p50, p99) = (quantile(&mut e, 0.5), quantile(&mut e, 0.99));
    eprintln!("{} points: error p50 {p50:.4} mm, p99 {p99:.4} mm", e.len());
    assert!(p50 < 0.01 && p99 < 0.05, "p50 {p50} p99 {p99}");
}

/// An output slower than the worker, on the default (short) queues: a fast replay waits for it
/// instead of dropping clouds (issue 16: 1 of 12 fast replays reported "1 dropped").
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fast_replay_waits_for_a_slow_output_and_drops_nothing() {
    #[derive(Clone, Default)]
    struct Slow(Collect);
    impl Output for Slow {
        fn publish_cloud(&mut self, c: &MarkerCloud) -> Result<(), OutputError> {
            std::thread::sleep(Duration::from_millis(15));
            self.0.publish_cloud(c)
        }
        fn publish_health(&mut self, h: &Health) -> Result<(), OutputError> {
            self.0.publish_health(h)
        }
    }
    let dir = tmp("slow-output");
    let cfg = config(&format!(
        "{}\n[source]\nkind = \"replay\"\npath = \"{}\"\npace = \"fast\"\n",
        base_toml(&dir, "nominal"),
        recording().display()
    ));
    let out = Slow::default();
    let (_tx, rx) = mpsc::channel(1);
    let s = tokio::time::timeout(
        RUN_LIMIT,
        run(cfg, vec![Box::new(out.clone())], rx, never()),
    )
    .await
    .unwrap()
    .unwrap();
    let frames = Recording::open(recording()).unwrap().len() as u64;
    assert_eq!(s.frames_dropped, 0, "{s:?}");
    assert_eq!(s.frames_published, frames - STARTUP_REST as u64, "{s:?}");
    assert_eq!(out.0.clouds().len() as u64, s.frames_published);
}

/// The same replay with the start-up self-calibration (MBSC) instead of the nominal values: the
/// calibration's own error (a weak direction on flat designs) comes on top, so twice the
/// tolerances. Measured: 0.004 and 0.015 mm.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_self_calibrates_and_saves_the_calibration() {
    let dir = tmp("selfcal");
    let cfg = config(&format!(
        "{}\n[source]\nkind = \"replay\"\npath = \"{}\"\npace = \"fast\"\n{LOSSLESS}",
        base_toml(&dir, "self"),
        recording().display()
    ));
    let out = Collect::default();
    let (_tx, rx) = mpsc::channel(1);
    let s = run(cfg, vec![Box::new(out.clone())], rx, never())
        .await
        .unwrap();
    assert_eq!(s.calibration.source, CalibrationSource::Fresh, "{s:?}");
    let f = CalibrationFile::read_for(&dir.join("cal.json"), "tip-sim-0001").unwrap();
    assert_eq!(f.method, "mbsc");
    let rec = Recording::open(recording()).unwrap();
    let mut e = errors_against_truth(&rec, &out.clouds());
    let (p50, p99) = (quantile(&mut e, 0.5), quantile(&mut e, 0.99));
    eprintln!("self-calibrated: error p50 {p50:.4} mm, p99 {p99:.4} mm");
    assert!(p50 < 0.02 && p99 < 0.1, "p50 {p50} p99 {p99}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn truncated_and_corrupt_frames_are_skipped_and_counted() {
    let dir = tmp("corrupt");
    let rec_dir = dir.join("rec");
    std::fs::create_dir_all(rec_dir.join("frames")).unwrap();
    std::fs::create_dir_all(rec_dir.join("truth")).unwrap();
    for sub in ["frames", "truth"] {
        for e in std::fs::read_dir(recording().join(sub)).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), rec_dir.join(sub).join(e.file_name())).unwrap();
        }
    }
    std::fs::copy(
        recording().join("manifest.json"),
        rec_dir.join("manifest.json"),
    )
    .unwrap();
    let truncated = gelstereo::recording::frame_path(&rec_dir, 12, Some("left"));
    let bytes = std::fs::read(&truncated).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let corrupt = gelstereo::recording::frame_path(&rec_dir, 20, Some("right"));
    std::fs::write(&corrupt, b"\x89PNG\r\n\x1a\nthis is not an image").unwrap();
    let cfg = config(&format!(
        "{}\n[source]\nkind = \"replay\"\npath = \"{}\"\npace = \"fast\"\n{LOSSLESS}",
        base_toml(&dir, "nominal"),
        rec_dir.display()
    ));
    let out = Collect::default();
    let (_tx, rx) = mpsc::channel(1);
    let s = run(cfg, vec![Box::new(out.clone())], rx, never())
        .await
        .unwrap();
    assert_eq!(s.frames_skipped, 2, "{s:?}");
    assert_eq!(s.frames_captured, (REST + 40 - 2) as u64);
    let seqs: Vec<u64> = out.clouds().iter().map(|c| c.0.seq).collect();
    assert!(!seqs.contains(&12) && !seqs.contains(&20));
    assert!(seqs.contains(&13) && seqs.contains(&21), "{seqs:?}");
    let last = out.health.lock().unwrap().last().cloned().unwrap();
    assert_eq!(last.frames_skipped, 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_source_is_reopened_with_backoff_and_recovers() {
    let dir = tmp("recover");
    frames(); // rendered before the clock starts
    let mut src = FakeSource::new(120, Some(Duration::from_millis(10)));
    src.fail_at = Some(60);
    // 100 + 200 + 400 + 800 ms of backoff: more than a health interval.
    src.reopen_failures = 3;
    let out = Collect::default();
    let (_tx, rx) = mpsc::channel(1);
    let t = Instant::now();
    let s = run_fake(config(&base_toml(&dir, "nominal")), src, &out, rx, never()).await;
    assert!(t.elapsed() >= Duration::from_millis(1400), "no backoff");
    assert_eq!(s.source_failures, 1);
    // The failed read loses no frame: the source goes on where it stopped.
    assert_eq!(s.frames_captured, 120, "{s:?}");
    let seqs: Vec<u64> = out.clouds().iter().map(|c| c.0.seq).collect();
    assert!(
        seqs.iter().any(|&q| q < 60),
        "nothing before the failure: {seqs:?}"
    );
    assert!(seqs.contains(&60) && seqs.contains(&119), "{seqs:?}");
    let health = out.health.lock().unwrap().clone();
    assert!(
        health
            .iter()
            .any(|h| h.level == Level::Error && h.message.contains("no such device")),
        "{health:?}"
    );
    // Recovered: the last snapshot has no error.
    assert_ne!(health.last().unwrap().level, Level::Error);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_source_faster_than_the_pipeline_drops_the_oldest_frames() {
    let dir = tmp("fast");
    let mut src = FakeSource::new(u64::MAX, None);
    src.run_for = Some(Duration::from_secs(3));
    let out = Collect::default();
    let (_tx, rx) = mpsc::channel(1);
    let s = run_fake(config(&base_toml(&dir, "nominal")), src, &out, rx, never()).await;
    let clouds = out.clouds();
    assert!(s.frames_dropped > 0, "{s:?}");
    assert_eq!(
        s.frames_published + s.frames_dropped + STARTUP_REST as u64,
        s.frames_captured,
        "every frame is published, dropped, or part of the start-up: {s:?}"
    );
    assert_eq!(clouds.len() as u64, s.frames_published);
    // Latency is bounded by the queues (2 frames + 4 clouds), not by the 400 frames offered.
    let mut lat: Vec<f64> = clouds.iter().map(|c| c.1.as_secs_f64()).collect();
    let p99 = quantile(&mut lat, 0.99);
    let per_frame = 1.0 / s.frames_published.max(1) as f64;
    eprintln!(
        "{} published, {} dropped; latency p99 {:.1} ms",
        s.frames_published,
        s.frames_dropped,
        p99 * 1e3
    );
    assert!(p99 < 0.25, "latency p99 {p99} s");
    // Newest frames win: the last frame offered is published.
    assert_eq!(
        clouds.last().unwrap().0.seq,
        s.frames_captured - 1,
        "{per_frame}"
    );
}

async fn command(
    tx: &mpsc::Sender<Command>,
    make: impl FnOnce(oneshot::Sender<CommandReply>) -> Command,
) -> oneshot::Receiver<CommandReply> {
    let (rtx, rrx) = oneshot::channel();
    tx.send(make(rtx)).await.unwrap();
    rrx
}

async fn wait_for(what: &str, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < Duration::from_secs(60), "timed out: {what}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn recalibration_swaps_in_and_refuses_while_running_or_in_contact() {
    let dir = tmp("recal");
    let src = FakeSource::new(u64::MAX, Some(Duration::from_millis(15)));
    let press = src.press.clone();
    let out = Collect::default();
    let (tx, rx) = mpsc::channel(4);
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let cfg = config(&base_toml(&dir, "nominal"));
    let o2 = out.clone();
    let daemon = tokio::spawn(async move {
        run_fake(cfg, src, &o2, rx, async {
            let _ = stop_rx.await;
        })
        .await
    });
    // Before start-up is done, a recalibration is refused.
    let early = command(&tx, |reply| Command::Recalibrate { reply }).await;
    let r = early.await.unwrap();
    assert!(!r.success && r.message.contains("start-up"), "{r:?}");
    wait_for("clouds", || !out.clouds().is_empty()).await;

    // Two requests at once: the second is refused, the first answers with its residual.
    let first = command(&tx, |reply| Command::Recalibrate { reply }).await;
    let second = command(&tx, |reply| Command::Recalibrate { reply }).await;
    let r2 = second.await.unwrap();
    assert!(
        !r2.success && r2.message.contains("already running"),
        "{r2:?}"
    );
    let published_before = out.clouds().len();
    let r1 = first.await.unwrap();
    assert!(r1.success && r1.message.contains("residual"), "{r1:?}");
    // Publishing went on during the calibration.
    assert!(out.clouds().len() > published_before + STARTUP_REST);
    let cal = CalibrationFile::read_for(&dir.join("cal.json"), "tip-sim-0001").unwrap();
    assert_eq!(cal.method, "mbsc");
    wait_for("the fresh calibration in health", || {
        out.health
            .lock()
            .unwrap()
            .last()
            .is_some_and(|h| h.calibration.source == CalibrationSource::Fresh && !h.recalibrating)
    })
    .await;
    // At rest after a recalibration: no contact (the rest shape moved with the model).
    wait_for("a cloud after the swap", || {
        out.last_contact() == Some(false)
    })
    .await;

    // In contact: refused.
    press.store(true, Ordering::Relaxed);
    wait_for("contact", || out.last_contact() == Some(true)).await;
    let r = command(&tx, |reply| Command::Recalibrate { reply })
        .await
        .await
        .unwrap();
    assert!(!r.success && r.message.contains("contact"), "{r:?}");

    // Reset the reference while pressed: the pressed shape is the new rest, so no contact; the
    // reply says the gel read as touched.
    let r = command(&tx, |reply| Command::ResetReference { reply })
        .await
        .await
        .unwrap();
    assert!(r.success && r.message.contains("in contact"), "{r:?}");
    wait_for("no contact after the reset", || {
        out.last_contact() == Some(false)
    })
    .await;
    let _ = stop_tx.send(());
    let s = daemon.await.unwrap();
    assert_eq!(s.calibration.source, CalibrationSource::Fresh);
}

/// The calibration file, if there is one, is whole and valid.
fn check_file(path: &Path) {
    if path.exists() {
        CalibrationFile::read_for(path, "tip-sim-0001")
            .unwrap_or_else(|e| panic!("torn calibration file: {e}"));
    }
    for e in std::fs::read_dir(path.parent().unwrap()).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        if name.ends_with(".prev") {
            CalibrationFile::read(&path.with_file_name(&name)).unwrap();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_during_calibration_leaves_a_whole_calibration_file() {
    let dir = tmp("shutdown");
    let path = dir.join("cal.json");
    for (k, delay_ms) in [0u64, 60, 120, 200, 300, 450, 700].into_iter().enumerate() {
        let src = FakeSource::new(u64::MAX, Some(Duration::from_millis(5)));
        let out = Collect::default();
        let (tx, rx) = mpsc::channel(4);
        let recal = k % 2 == 1;
        let out2 = out.clone();
        let shutdown = async move {
            if recal {
                // Stop during a recalibration's MBSC or write, not the start-up's.
                wait_for("clouds", || !out2.clouds().is_empty()).await;
                let (rtx, _rrx) = oneshot::channel();
                tx.send(Command::Recalibrate { reply: rtx }).await.unwrap();
            }
            tokio::time::sleep(Duration::from_millis(delay_ms)).await;
        };
        let cfg = config(&base_toml(&dir, "self"));
        let s = run_fake(cfg, src, &out, rx, shutdown).await;
        assert!(out.finished.load(Ordering::SeqCst));
        check_file(&path);
        eprintln!(
            "stop after {delay_ms} ms (recalibrating: {recal}): {} published, file {}",
            s.frames_published,
            if path.exists() { "valid" } else { "absent" }
        );
    }
    assert!(path.exists(), "no run got as far as saving a calibration");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_daemon_reuses_the_last_good_calibration() {
    let dir = tmp("restart");
    let path = dir.join("cal.json");
    frames(); // rendered before the sources start
    let go = |toml: String| async move {
        let out = Collect::default();
        let (_tx, rx) = mpsc::channel(1);
        let s = run_fake(
            config(&toml),
            FakeSource::new(60, Some(Duration::from_millis(10))),
            &out,
            rx,
            never(),
        )
        .await;
        (s, out)
    };
    // First run: a fresh self-calibration, saved.
    let (s, out) = go(base_toml(&dir, "self")).await;
    let msg = out.health.lock().unwrap().last().unwrap().message.clone();
    assert_eq!(s.calibration.source, CalibrationSource::Fresh, "{msg}");
    let saved = CalibrationFile::read(&path).unwrap();
    // "Killed" and restarted with a gate no calibration passes: the last good file is used,
    // loudly, and not overwritten.
    let (s, out) = go(format!(
        "{}[gate]\nmax_reprojection_px = 0.0\n",
        base_toml(&dir, "self")
    ))
    .await;
    assert_eq!(s.calibration.source, CalibrationSource::LastGood, "{s:?}");
    assert_eq!(s.calibration.method, "mbsc");
    let h = out.health.lock().unwrap().last().cloned().unwrap();
    assert_eq!(h.level, Level::Warn);
    assert!(h.message.contains("last good"), "{}", h.message);
    assert_eq!(CalibrationFile::read(&path).unwrap(), saved);
    // Self-calibration disabled: the last good file.
    let (s, _) = go(base_toml(&dir, "last_good")).await;
    assert_eq!(s.calibration.source, CalibrationSource::LastGood);
    // No file at all and a failing gate: nominal values, loudly.
    std::fs::remove_file(&path).unwrap();
    let (s, out) = go(format!(
        "{}[gate]\nmax_reprojection_px = 0.0\n",
        base_toml(&dir, "self")
    ))
    .await;
    assert_eq!(s.calibration.source, CalibrationSource::Nominal);
    let h = out.health.lock().unwrap().last().cloned().unwrap();
    assert!(h.message.contains("NOMINAL"), "{}", h.message);
}

fn bin() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_gelstereo"))
}

#[test]
fn sigterm_during_calibration_leaves_a_whole_file_and_exits_0() {
    let dir = tmp("sigterm");
    let path = dir.join("cal.json");
    let conf = dir.join("daemon.toml");
    std::fs::write(
        &conf,
        format!(
            "{}\n[source]\nkind = \"sim\"\nrest_frames = 90\npress_frames = 4\nrate_hz = 0\n",
            base_toml(&dir, "self")
        ),
    )
    .unwrap();
    let mut saved = 0;
    // The signal at set delays (a start-up calibration cut short is cancelled and not saved),
    // then once the calibration file has appeared, while it may be rewritten.
    for delay_ms in [300u64, 900, 1500, 2200, 3000, 4500, 0] {
        let mut child = bin()
            .args(["run", "--config"])
            .arg(&conf)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        if delay_ms > 0 {
            std::thread::sleep(Duration::from_millis(delay_ms));
        } else {
            let t = Instant::now();
            while !path.exists() && t.elapsed() < RUN_LIMIT {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        let st = std::process::Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status()
            .unwrap();
        assert!(st.success());
        let t = Instant::now();
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "gelstereo run did not stop"
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut err = String::new();
        use std::io::Read;
        child
            .stderr
            .take()
            .unwrap()
            .read_to_string(&mut err)
            .unwrap();
        // A SIGTERM before the handler is installed kills the process outright; after, exit 0.
        if err.contains("pipeline:") {
            assert_eq!(status.code(), Some(0), "{err}");
        }
        check_file(&path);
        saved += err.contains("calibration saved") as usize;
    }
    assert!(saved > 0, "no run saved a calibration");
}

#[test]
fn bad_configurations_name_file_and_key_with_exit_code_2() {
    let dir = tmp("badconf");
    let conf = dir.join("daemon.toml");
    std::fs::write(
        &conf,
        "[source]\nkind = \"replay\"\npath = \"no/such/recording\"\n[queues]\nframes = 0\n",
    )
    .unwrap();
    let o = bin().args(["run", "--config"]).arg(&conf).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("daemon.toml: source.path:"), "{err}");
    assert!(
        err.contains("daemon.toml: queues.frames: 0 is outside 1 to 16"),
        "{err}"
    );
    std::fs::write(&conf, "sensor = \"nonesuch\"\n[ros]\ndepth = 0\n").unwrap();
    let o = bin().args(["run", "--config"]).arg(&conf).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("daemon.toml") && err.contains("ros.depth"),
        "{err}"
    );
    let o = bin()
        .args(["run", "--config", "/no/such/daemon.toml"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/no/such/daemon.toml"));
    let o = bin().args(["run", "--source", "replay"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    let o = bin().args(["run", "--source", "tape"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
}

#[cfg(not(feature = "v4l2"))]
#[test]
fn devices_without_the_v4l2_feature_says_so() {
    let o = bin().arg("devices").output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("`v4l2` feature"));
}

#[test]
fn run_replays_a_recording_and_accepts_ros_args() {
    let dir = tmp("cli-replay");
    let o = bin()
        .args([
            "run",
            "--no-ros",
            "--source",
            "replay",
            "--fast",
            "--calibration",
        ])
        .arg(dir.join("cal.json"))
        .arg(recording())
        .args(["--ros-args", "-r", "__ns:=/left", "-r", "__node:=tip"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(
        err.contains(&format!("{} frames captured", REST + 40)),
        "{err}"
    );
    assert!(err.contains("fps"), "no health line: {err}");
}
