//! The daemon's pipeline on a replayed 60 fps simulated Tip recording (about 350 markers):
//!
//! 1. **real time** (the recording's own pace), start-up self-calibration included: the time from
//!    calling `pipeline::run` to the first published cloud (recording opened, markers identified,
//!    rest frames averaged, MBSC, gate, calibration saved), and the capture-to-publish latency
//!    p50 / p99 of every published cloud;
//! 2. **as fast as possible** (looped, the last good calibration from run 1): clouds published per
//!    second, sustained over `--seconds`;
//! 3. resident memory: the process's high-water mark (VmHWM) after both runs. The recording is
//!    rendered by a child process, so the simulator's memory is not counted. Runs 1 and 2 have
//!    the images off;
//! 4. **real time with images on** (issue 15): the markers' latency while a thread builds and
//!    CDR-encodes the image messages as the ROS node's image thread does (without DDS), at the
//!    default rates and with every frame's images and overlay.
//!
//! `cargo bench --bench pipeline [-- --seconds S --frames N]`. Targets (issue 7): latency p50
//! <= 2 ms, p99 <= 5 ms; >= 300 fps; <= 80 MB; first cloud <= 2 s; issue 15: p99 <= 5 ms with
//! images on.

use gelstereo::config::daemon::{DaemonConfig, RawDaemonConfig};
use gelstereo::config::SensorConfig;
use gelstereo::pipeline::output::{Health, MarkerCloud, Output, OutputError};
use gelstereo::ros::msg::{encode_cdr, ImageMessages};
use gelstereo::ros::Frames;
use gelstereo::source::sim::{SimScript, SimSourceConfig};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

const TIP: &str = include_str!("../config/tip.toml");
const REST_FRAMES: usize = 30;
const FPS: f64 = 60.0;
/// Clouds that can be waiting when the start-up calibration ends: the default queue depths
/// (2 frames, 4 clouds) and the frame in hand.
const STARTUP_BACKLOG: usize = 7;
/// `[ros]` keys: no images (runs 1 and 2: the markers path alone).
const IMAGES_OFF: &str = "publish_image_raw = false\npublish_markers_image = false\n";
/// `[ros]` keys of run 3: the default image rates, then every frame's images and overlay.
const IMAGES_ON: [(&str, &str); 2] = [
    (
        "the defaults (image_raw 10 Hz, markers/image 5 Hz)",
        "publish_image_raw = true\nimage_rate_hz = 10.0\npublish_markers_image = true\n\
         markers_image_rate_hz = 5.0\n",
    ),
    (
        "every frame (image_raw and markers/image at 60 Hz)",
        "publish_image_raw = true\nimage_rate_hz = 0.0\npublish_markers_image = true\n\
         markers_image_rate_hz = 0.0\n",
    ),
];

#[derive(Clone, Default)]
struct Probe {
    latencies: Arc<Mutex<Vec<Duration>>>,
    first: Arc<Mutex<Option<Instant>>>,
    markers: Arc<Mutex<usize>>,
    /// Images handed to the image thread, as the ROS node hands them to its own.
    images: Option<ImageThread>,
}

/// What the ROS node's image thread does with a frame's images, without DDS: the messages built
/// (the overlay drawn) and CDR-encoded. Frames are dropped while it is busy, as the node drops
/// them.
#[derive(Clone)]
struct ImageThread {
    tx: std::sync::mpsc::SyncSender<MarkerCloud>,
    /// Frames whose images were encoded, messages, bytes, and frames dropped.
    done: Arc<Mutex<(u64, u64, u64, u64)>>,
}

impl ImageThread {
    fn start() -> ImageThread {
        let (tx, rx) = std::sync::mpsc::sync_channel::<MarkerCloud>(2);
        let done = Arc::new(Mutex::new((0, 0, 0, 0)));
        let d = done.clone();
        let rig = SensorConfig::builtin("tip").unwrap().rig;
        let frames = Frames {
            sensor: "gelstereo_sensor".into(),
            left: "gelstereo_left_optical_frame".into(),
            right: "gelstereo_right_optical_frame".into(),
        };
        std::thread::spawn(move || {
            for c in rx {
                let Some(m) = ImageMessages::of(&c, c.stamp(), &frames, &rig) else {
                    continue;
                };
                let (mut n, mut bytes) = (0, 0);
                let mut add = |b: Vec<u8>| {
                    n += 1;
                    bytes += b.len() as u64;
                };
                if let Some([(l, li), (r, ri)]) = &m.raw {
                    add(encode_cdr(l).unwrap());
                    add(encode_cdr(li).unwrap());
                    add(encode_cdr(r).unwrap());
                    add(encode_cdr(ri).unwrap());
                }
                if let Some(o) = &m.overlay {
                    add(encode_cdr(o).unwrap());
                }
                let mut d = d.lock().unwrap();
                d.0 += 1;
                d.1 += n;
                d.2 += bytes;
            }
        });
        ImageThread { tx, done }
    }
}

impl Output for Probe {
    fn publish_cloud(&mut self, c: &MarkerCloud) -> Result<(), OutputError> {
        let lat = SystemTime::now()
            .duration_since(c.capture)
            .unwrap_or_default();
        self.latencies.lock().unwrap().push(lat);
        self.first.lock().unwrap().get_or_insert_with(Instant::now);
        *self.markers.lock().unwrap() = c.tracked();
        Ok(())
    }
    fn publish_health(&mut self, _: &Health) -> Result<(), OutputError> {
        Ok(())
    }
    fn publish_images(&mut self, c: &MarkerCloud) -> Result<(), OutputError> {
        if let Some(t) = &self.images {
            if t.tx.try_send(c.clone()).is_err() {
                t.done.lock().unwrap().3 += 1;
            }
        }
        Ok(())
    }
}

fn arg(name: &str) -> Option<String> {
    let a: Vec<String> = std::env::args().collect();
    a.iter()
        .position(|x| x == name)
        .and_then(|i| a.get(i + 1).cloned())
}

fn vm_hwm_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

/// CPU time of the whole process (all threads), user + system, from /proc/self/stat (clock
/// ticks of 10 ms).
fn cpu_seconds() -> f64 {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            // Fields after the command name in parentheses: utime and stime are the 12th and 13th.
            let rest = &s[s.rfind(')')? + 2..];
            let f: Vec<&str> = rest.split_whitespace().collect();
            let t = |k: usize| f.get(k)?.parse::<f64>().ok();
            Some((t(11)? + t(12)?) / 100.0)
        })
        .unwrap_or(f64::NAN)
}

fn generate(dir: &Path, frames: usize) {
    let cfg = SensorConfig::builtin("tip").unwrap();
    let script = SimScript::new(
        &cfg,
        SimSourceConfig {
            rest_frames: REST_FRAMES,
            press_frames: frames - REST_FRAMES,
            rate_hz: Some(FPS),
            ..SimSourceConfig::default()
        },
    )
    .unwrap();
    script
        .write_recording(TIP.to_string(), dir, frames)
        .unwrap();
}

fn config(dir: &Path, rec: &Path, extra: &str) -> DaemonConfig {
    let text = format!(
        "sensor = \"tip\"\ncalibration_file = \"{}\"\n[ros]\nenabled = false\n{extra}\n\
         [source]\nkind = \"replay\"\npath = \"{}\"\n",
        dir.join("cal.json").display(),
        rec.display()
    );
    let p = Path::new("bench.toml");
    DaemonConfig::validate(RawDaemonConfig::from_toml(&text, p).unwrap(), p).unwrap()
}

fn pct(v: &mut [Duration], q: f64) -> f64 {
    v.sort_unstable();
    v[((v.len() - 1) as f64 * q).round() as usize].as_secs_f64() * 1e3
}

fn main() {
    let frames: usize = arg("--frames").and_then(|s| s.parse().ok()).unwrap_or(180);
    if let Ok(dir) = std::env::var("GELSTEREO_BENCH_GENERATE") {
        generate(Path::new(&dir), frames);
        return;
    }
    let seconds: f64 = arg("--seconds").and_then(|s| s.parse().ok()).unwrap_or(5.0);
    let work =
        std::env::temp_dir().join(format!("gelstereo-bench-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&work);
    std::fs::create_dir_all(&work).unwrap();
    let rec: PathBuf = work.join("rec");
    let t = Instant::now();
    let st = std::process::Command::new(std::env::current_exe().unwrap())
        .env("GELSTEREO_BENCH_GENERATE", &rec)
        .args(["--frames", &frames.to_string()])
        .status()
        .unwrap();
    assert!(st.success(), "generating the recording failed");
    eprintln!(
        "recording: {frames} frames at {FPS} fps ({REST_FRAMES} at rest), rendered in {:.1} s",
        t.elapsed().as_secs_f64()
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();

    // 1. Real time with the start-up self-calibration.
    let probe = Probe::default();
    let cfg = config(
        &work,
        &rec,
        &format!("{IMAGES_OFF}[startup]\ncalibration = \"self\"\n"),
    );
    let (_tx, rx) = tokio::sync::mpsc::channel(1);
    let t0 = Instant::now();
    let s = rt
        .block_on(gelstereo::pipeline::run(
            cfg,
            vec![Box::new(probe.clone())],
            rx,
            std::future::pending(),
        ))
        .unwrap();
    let first = probe.first.lock().unwrap().map(|f| f - t0);
    let mut lat = probe.latencies.lock().unwrap().clone();
    // The first clouds after the start-up are the frames that waited in the queues during MBSC.
    let mut steady: Vec<Duration> = lat.iter().skip(STARTUP_BACKLOG).copied().collect();
    println!(
        "real time: {} published, {} dropped, {} markers; calibration {} ({:?}, residual {:.4} mm)",
        s.frames_published,
        s.frames_dropped,
        *probe.markers.lock().unwrap(),
        s.calibration.method,
        s.calibration.source,
        s.calibration.residual
    );
    println!(
        "  start-up to first cloud {:.3} s (target 2 s)\n  latency after the start-up backlog: p50 {:.3} ms (target 2), p99 {:.3} ms (target 5), max {:.3} ms\n  latency of all clouds: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
        first.map_or(f64::NAN, |d| d.as_secs_f64()),
        pct(&mut steady, 0.5),
        pct(&mut steady, 0.99),
        pct(&mut steady, 1.0),
        pct(&mut lat, 0.5),
        pct(&mut lat, 0.99),
        pct(&mut lat, 1.0),
    );

    // 2. As fast as possible, looped, for `seconds`.
    let probe = Probe::default();
    let cfg = config(
        &work,
        &rec,
        &format!("{IMAGES_OFF}[startup]\ncalibration = \"last_good\"\n"),
    );
    let cfg = DaemonConfig {
        source: match cfg.source {
            gelstereo::config::daemon::SourceConfig::Replay { dir, stamps, .. } => {
                gelstereo::config::daemon::SourceConfig::Replay {
                    dir,
                    pace: gelstereo::source::replay::Pace::Fast,
                    looped: true,
                    stamps,
                }
            }
            other => other,
        },
        ..cfg
    };
    let (_tx, rx) = tokio::sync::mpsc::channel(1);
    let p2 = probe.clone();
    let measured = Arc::new(Mutex::new((0usize, 0.0f64, 0.0f64)));
    let m2 = measured.clone();
    let shutdown = async move {
        // Count from the first cloud, so the start-up is not in the rate.
        while p2.first.lock().unwrap().is_none() {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let n0 = p2.latencies.lock().unwrap().len();
        let (t, c0) = (Instant::now(), cpu_seconds());
        tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
        let n1 = p2.latencies.lock().unwrap().len();
        *m2.lock().unwrap() = (n1 - n0, t.elapsed().as_secs_f64(), cpu_seconds() - c0);
    };
    let s = rt
        .block_on(gelstereo::pipeline::run(
            cfg,
            vec![Box::new(probe.clone())],
            rx,
            shutdown,
        ))
        .unwrap();
    let (n, dt, cpu) = *measured.lock().unwrap();
    let mut lat = probe.latencies.lock().unwrap().clone();
    println!(
        "as fast as possible: {:.0} clouds/s over {dt:.1} s (target 300); {} captured, {} dropped; latency p50 {:.3} ms p99 {:.3} ms",
        n as f64 / dt,
        s.frames_captured,
        s.frames_dropped,
        pct(&mut lat, 0.5),
        pct(&mut lat, 0.99),
    );
    // CPU time per frame does not depend on what else the machine runs: the rate two idle
    // cores could reach if the stages kept both busy.
    let per_frame = cpu / n.max(1) as f64;
    println!(
        "  CPU {:.2} ms per published frame (all threads): at most {:.0} fps on 2 idle cores",
        per_frame * 1e3,
        2.0 / per_frame
    );
    println!(
        "resident memory high-water mark (VmHWM): {:.1} MB (target 80)",
        vm_hwm_kb() as f64 / 1024.0
    );
    images_on(&rt, &work, &rec);
    stages(&rec);
    let _ = std::fs::remove_dir_all(&work);
}

/// 3. Real time with images on (the last good calibration from run 1): the markers' latency while
///    an image thread builds and encodes the image messages as the ROS node's does.
fn images_on(rt: &tokio::runtime::Runtime, work: &Path, rec: &Path) {
    for (what, keys) in IMAGES_ON {
        let images = ImageThread::start();
        let probe = Probe {
            images: Some(images.clone()),
            ..Probe::default()
        };
        let cfg = config(
            work,
            rec,
            &format!("{keys}[startup]\ncalibration = \"last_good\"\n"),
        );
        let (_tx, rx) = tokio::sync::mpsc::channel(1);
        let s = rt
            .block_on(gelstereo::pipeline::run(
                cfg,
                vec![Box::new(probe.clone())],
                rx,
                std::future::pending(),
            ))
            .unwrap();
        // Let the image thread finish its last frames.
        drop(probe.images);
        std::thread::sleep(Duration::from_millis(200));
        let mut lat = probe.latencies.lock().unwrap().clone();
        let mut steady: Vec<Duration> = lat.iter().skip(STARTUP_BACKLOG).copied().collect();
        let (frames, msgs, bytes, dropped) = *images.done.lock().unwrap();
        println!(
            "real time, images on, {what}: {} published, {} dropped\n  markers latency after \
             the start-up backlog: p50 {:.3} ms, p99 {:.3} ms (target 5), max {:.3} ms; all \
             clouds p99 {:.3} ms\n  images of {frames} frames encoded ({msgs} messages, {:.1} MB), \
             {dropped} frames' images dropped by the busy image thread",
            s.frames_published,
            s.frames_dropped,
            pct(&mut steady, 0.5),
            pct(&mut steady, 0.99),
            pct(&mut steady, 1.0),
            pct(&mut lat, 0.99),
            bytes as f64 / 1e6,
        );
    }
}

/// Where a frame's time goes, stage by stage on one thread (medians over the recording).
fn stages(rec: &Path) {
    use gelstereo::detect::markers::{Detector, DetectorParams};
    use gelstereo::track::{Identifier, IdentifyParams, RimBias, Tracker, TrackerParams};
    let r = gelstereo::recording::Recording::open(rec).unwrap();
    let cfg = r.config();
    let model = cfg.model();
    let mut tracker = Tracker::new(
        Identifier::new(&cfg, &model, &cfg.values, IdentifyParams::default()).unwrap(),
        RimBias::new(&cfg, &model, &cfg.values).unwrap(),
        TrackerParams::default(),
    );
    let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
    let (mut bl, mut br) = (Vec::new(), Vec::new());
    let mut t: [Vec<f64>; 4] = Default::default();
    for i in 0..r.len() {
        let a = Instant::now();
        let f = r.frame(i).unwrap();
        let b = Instant::now();
        det.detect(&f.left, &mut bl).unwrap();
        det.detect(&f.right, &mut br).unwrap();
        let c = Instant::now();
        let pairs: Vec<[f64; 4]> = match tracker.update(&bl, &br) {
            Ok(m) => m.iter().filter_map(|m| m.pixel_pair()).collect(),
            Err(_) => Vec::new(),
        };
        let d = Instant::now();
        let n = pairs
            .iter()
            .filter(|p| model.reconstruct(p).is_some())
            .count();
        std::hint::black_box(n);
        let e = Instant::now();
        if i > 0 {
            // Frame 0 identifies from scratch; the daemon does that once.
            for (k, (x, y)) in [(a, b), (b, c), (c, d), (d, e)].into_iter().enumerate() {
                t[k].push((y - x).as_secs_f64() * 1e3);
            }
        }
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "one thread, median ms per frame: PNG decode (2 images) {:.3}, detection (2 images) {:.3}, tracking {:.3}, reconstruction {:.3}",
        med(&mut t[0]),
        med(&mut t[1]),
        med(&mut t[2]),
        med(&mut t[3])
    );
}
