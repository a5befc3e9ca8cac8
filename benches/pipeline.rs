//! The daemon's pipeline on a replayed 60 fps simulated Tip recording (about 350 markers):
//!
//! 1. **real time** (the recording's own pace), start-up self-calibration included: the time from
//!    calling `pipeline::run` to the first published cloud (recording opened, markers identified,
//!    rest frames averaged, MBSC, gate, calibration saved), and the capture-to-publish latency
//!    p50 / p99 of every published cloud;
//! 2. **as fast as possible** (looped, the last good calibration from run 1): clouds published per
//!    second, sustained over `--seconds`;
//! 3. resident memory: the process's high-water mark (VmHWM) after both runs. The recording is
//!    rendered by a child process, so the simulator's memory is not counted;
//! 4. **real time with images on** (issue 15): the markers' latency while a thread builds and
//!    CDR-encodes the image messages as the ROS node's image thread does (without DDS), at the
//!    default rates and with every frame's images and overlay.
//!
//! `cargo bench --bench pipeline [-- --seconds S --frames N --design D --scale K --mjpeg
//! --daemons N]`:
//!
//! - `--design` (tip, palm2, palm1, biotip; default tip) sets the markers per frame;
//! - `--scale 2` renders 1280x960 images (the cameras' focal lengths and centres scaled);
//! - `--pitch P --dot-radius R` (mm) replace the marker grid's, for more markers per frame
//!   (grid designs: tip, palm2);
//! - `--mjpeg` adds a fast run in which every frame arrives as two colour JPEGs, encoded as a
//!   camera sends them (quality 90, 4:2:0), decoded by the pipeline from their luma planes;
//! - `--daemons N` adds a fast run of N daemons at once, each its own process (sensors per host).
//!
//! Runs 1-3 and the MJPEG and daemon runs have the images off. Targets (issue 18, 357 markers at
//! 640x480): CPU <= 2 ms per frame, latency p50 <= 1 ms, p99 <= 2.5 ms, >= 900 fps, first cloud
//! <= 1.5 s; 1280x960 and MJPEG >= 200 fps; three daemons >= 150 fps each; <= 80 MB; issue 15
//! (run 4): p99 <= 5 ms with images on.

use gelstereo::config::SensorConfig;
use gelstereo::pipeline::config::{DaemonConfig, RawDaemonConfig, SourceConfig};
use gelstereo::pipeline::output::{Health, MarkerCloud, Output, OutputError};
use gelstereo::ros::msg::{encode_cdr, ImageMessages};
use gelstereo::ros::Frames;
use gelstereo::source::sim::{SimScript, SimSourceConfig};
use gelstereo::source::{Encoded, EncodedFrame, Images, Next, SourceError};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

const DESIGNS: [(&str, &str); 4] = [
    ("tip", include_str!("../config/tip.toml")),
    ("palm2", include_str!("../config/palm2.toml")),
    ("palm1", include_str!("../config/palm1.toml")),
    ("biotip", include_str!("../config/biotip.toml")),
];
const REST_FRAMES: usize = 30;
const FPS: f64 = 60.0;
/// Clouds that can be waiting when the start-up calibration ends: the default queue depths
/// (2 frames, 4 clouds) and the frame in hand.
const STARTUP_BACKLOG: usize = 7;
/// `[ros]` keys: no images (every run but 4: the markers path alone).
const IMAGES_OFF: &str = "publish_image_raw = false\npublish_markers_image = false\n";
/// `[ros]` keys of run 4: the default image rates, then every frame's images and overlay.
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
    fn start(rig: gelstereo::geometry::StereoRig) -> ImageThread {
        let (tx, rx) = std::sync::mpsc::sync_channel::<MarkerCloud>(2);
        let done = Arc::new(Mutex::new((0, 0, 0, 0)));
        let d = done.clone();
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

/// The design's configuration text with its cameras' images `scale` times as large, and the
/// marker grid's pitch and dot radius (mm) replaced by `--pitch` and `--dot-radius` if given.
fn sensor_text(design: &str, scale: u32) -> String {
    let pitch = arg("--pitch");
    let dot = arg("--dot-radius");
    let text = DESIGNS
        .iter()
        .find(|(d, _)| *d == design)
        .unwrap_or_else(|| panic!("--design: one of tip, palm2, palm1, biotip, not `{design}`"))
        .1;
    text.lines()
        .map(|l| {
            let key = l.split('=').next().unwrap_or("").trim();
            match key {
                "width" | "height" | "fx" | "fy" | "cx" | "cy" if scale != 1 => {
                    let (k, v) = l.split_once('=').unwrap();
                    let v: f64 = v.split('#').next().unwrap().trim().parse().unwrap();
                    let v = v * scale as f64;
                    if key == "width" || key == "height" {
                        format!("{k}= {v:.0}")
                    } else {
                        format!("{k}= {v}")
                    }
                }
                "pitch" if pitch.is_some() => format!("pitch = {}", pitch.as_ref().unwrap()),
                "dot_radius" if dot.is_some() => format!("dot_radius = {}", dot.as_ref().unwrap()),
                _ => l.to_string(),
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn generate(dir: &Path, frames: usize, text: String) {
    let cfg = SensorConfig::from_toml(&text, Path::new("bench-sensor.toml")).unwrap();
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
    script.write_recording(text, dir, frames).unwrap();
}

fn config(dir: &Path, rec: &Path, extra: &str) -> DaemonConfig {
    let text = format!(
        "sensor = \"{}\"\ncalibration_file = \"{}\"\n[ros]\nenabled = false\n{extra}\n\
         [source]\nkind = \"replay\"\npath = \"{}\"\n",
        dir.join("sensor.toml").display(),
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

/// What a fast run measured.
struct Fast {
    /// Clouds published per second, from the first cloud on.
    fps: f64,
    seconds: f64,
    captured: u64,
    dropped: u64,
    p50_ms: f64,
    p99_ms: f64,
    /// CPU time of the whole process (all threads) per published cloud.
    cpu_ms: f64,
}

impl Fast {
    fn print(&self, what: &str) {
        println!(
            "{what}: {:.0} clouds/s over {:.1} s; {} captured, {} dropped; latency p50 {:.3} ms p99 {:.3} ms",
            self.fps, self.seconds, self.captured, self.dropped, self.p50_ms, self.p99_ms
        );
        // CPU time per frame does not depend on what else the machine runs: the rate two idle
        // cores could reach if the stages kept both busy.
        println!(
            "  CPU {:.2} ms per published frame (all threads): at most {:.0} fps on 2 idle cores",
            self.cpu_ms,
            2e3 / self.cpu_ms
        );
    }
}

/// A grey image as a colour camera's JPEG: the grey in all three channels, quality 90.
fn jpeg(g: &gelstereo::recording::GrayImage) -> Vec<u8> {
    let rgb: Vec<u8> = g.as_raw().iter().flat_map(|&v| [v, v, v]).collect();
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .encode(&rgb, g.width(), g.height(), image::ExtendedColorType::Rgb8)
        .unwrap();
    out
}

/// A camera's MJPEG stream from a recording's frames: each image a colour JPEG (the grey image
/// in all three channels, quality 90), looped as fast as the pipeline takes them.
struct MjpegSource {
    frames: Vec<(Vec<u8>, Vec<u8>)>,
    size: (u32, u32),
    next: u64,
}

impl MjpegSource {
    fn new(rec: &Path) -> Self {
        let r = gelstereo::recording::Recording::open(rec).unwrap();
        let frames: Vec<_> = (0..r.len())
            .map(|i| {
                let f = r.frame(i).unwrap();
                (jpeg(&f.left), jpeg(&f.right))
            })
            .collect();
        let size = r.image_size();
        let kb = frames.iter().map(|(l, r)| l.len() + r.len()).sum::<usize>() as f64
            / frames.len() as f64
            / 2048.0;
        eprintln!(
            "MJPEG: {} frames encoded, {kb:.0} kB per image",
            frames.len()
        );
        Self {
            frames,
            size: (size.width, size.height),
            next: 0,
        }
    }
}

impl gelstereo::source::Source for MjpegSource {
    fn name(&self) -> String {
        "mjpeg bench".into()
    }
    fn image_size(&self) -> (u32, u32) {
        self.size
    }
    fn next(&mut self) -> Result<Next, SourceError> {
        let (l, r) = &self.frames[self.next as usize % self.frames.len()];
        let camera = |c: &str| c.to_string();
        let f = EncodedFrame {
            seq: self.next,
            capture: SystemTime::now(),
            stamp: None,
            images: Images::Pair(
                Encoded::Jpeg {
                    bytes: l.clone(),
                    camera: camera("left"),
                },
                Encoded::Jpeg {
                    bytes: r.clone(),
                    camera: camera("right"),
                },
            ),
        };
        self.next += 1;
        Ok(Next::Encoded(f))
    }
    fn reopen(&mut self) -> Result<(), SourceError> {
        Ok(())
    }
    fn can_wait(&self) -> bool {
        true
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap()
}

/// The recording looped as fast as possible for `seconds` (the last good calibration from the
/// real-time run), from the recording's PNG files or, with `mjpeg`, from that source.
fn fast(
    rt: &tokio::runtime::Runtime,
    dir: &Path,
    rec: &Path,
    seconds: f64,
    mjpeg: Option<MjpegSource>,
) -> Fast {
    let probe = Probe::default();
    let cfg = config(
        dir,
        rec,
        &format!("{IMAGES_OFF}[startup]\ncalibration = \"last_good\"\n"),
    );
    let cfg = DaemonConfig {
        source: match cfg.source {
            SourceConfig::Replay(r) => {
                SourceConfig::Replay(gelstereo::source::replay::ReplayConfig {
                    pace: gelstereo::source::replay::Pace::Fast,
                    looped: true,
                    ..r
                })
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
    let outputs: Vec<Box<dyn Output>> = vec![Box::new(probe.clone())];
    let s = match mjpeg {
        None => rt.block_on(gelstereo::pipeline::run(cfg, outputs, rx, shutdown)),
        Some(src) => {
            let stop = Arc::new(AtomicBool::new(false));
            rt.block_on(gelstereo::pipeline::run_with_source(
                cfg,
                Box::new(src),
                stop,
                outputs,
                rx,
                shutdown,
            ))
        }
    }
    .unwrap();
    let (n, dt, cpu) = *measured.lock().unwrap();
    let mut lat = probe.latencies.lock().unwrap().clone();
    Fast {
        fps: n as f64 / dt,
        seconds: dt,
        captured: s.frames_captured,
        dropped: s.frames_dropped,
        p50_ms: pct(&mut lat, 0.5),
        p99_ms: pct(&mut lat, 0.99),
        cpu_ms: cpu / n.max(1) as f64 * 1e3,
    }
}

fn main() {
    let frames: usize = arg("--frames").and_then(|s| s.parse().ok()).unwrap_or(180);
    let design = arg("--design").unwrap_or_else(|| "tip".into());
    let scale: u32 = arg("--scale").and_then(|s| s.parse().ok()).unwrap_or(1);
    let seconds: f64 = arg("--seconds").and_then(|s| s.parse().ok()).unwrap_or(5.0);
    let daemons: usize = arg("--daemons").and_then(|s| s.parse().ok()).unwrap_or(0);
    let flag = |f: &str| std::env::args().any(|a| a == f);
    if let Ok(dir) = std::env::var("GELSTEREO_BENCH_GENERATE") {
        generate(Path::new(&dir), frames, sensor_text(&design, scale));
        return;
    }
    if let Ok(dir) = std::env::var("GELSTEREO_BENCH_DAEMON") {
        // One of `--daemons` daemons: a fast run on the parent's recording, its result on one line.
        let dir = PathBuf::from(dir);
        let f = fast(&runtime(), &dir, &dir.join("../rec"), seconds, None);
        println!(
            "daemon {} {} {} {} {} {}",
            f.fps,
            f.cpu_ms,
            f.p50_ms,
            f.p99_ms,
            f.dropped,
            vm_hwm_kb()
        );
        return;
    }
    let work =
        std::env::temp_dir().join(format!("gelstereo-bench-pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&work);
    std::fs::create_dir_all(&work).unwrap();
    std::fs::write(work.join("sensor.toml"), sensor_text(&design, scale)).unwrap();
    let rec: PathBuf = work.join("rec");
    let t = Instant::now();
    let st = std::process::Command::new(std::env::current_exe().unwrap())
        .env("GELSTEREO_BENCH_GENERATE", &rec)
        .args(["--frames", &frames.to_string(), "--design", &design])
        .args(["--scale", &scale.to_string()])
        .args(std::env::args().skip_while(|a| a != "--pitch").take(2))
        .args(std::env::args().skip_while(|a| a != "--dot-radius").take(2))
        .status()
        .unwrap();
    assert!(st.success(), "generating the recording failed");
    eprintln!(
        "recording: {design}, {} x {} images, {frames} frames at {FPS} fps ({REST_FRAMES} at rest), rendered in {:.1} s",
        640 * scale,
        480 * scale,
        t.elapsed().as_secs_f64()
    );
    let rt = runtime();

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
        "  start-up to first cloud {:.3} s (target 1.5 s)\n  latency after the start-up backlog: p50 {:.3} ms (target 1), p99 {:.3} ms (target 2.5), max {:.3} ms\n  latency of all clouds: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
        first.map_or(f64::NAN, |d| d.as_secs_f64()),
        pct(&mut steady, 0.5),
        pct(&mut steady, 0.99),
        pct(&mut steady, 1.0),
        pct(&mut lat, 0.5),
        pct(&mut lat, 0.99),
        pct(&mut lat, 1.0),
    );

    // 2. As fast as possible, looped, for `seconds`.
    let target = if scale == 1 { 900 } else { 200 };
    fast(&rt, &work, &rec, seconds, None).print(&format!(
        "as fast as possible (PNG replay; target {target})"
    ));
    // Before the MJPEG run, whose encoded stream (the camera's side) is in this process too.
    println!(
        "resident memory high-water mark (VmHWM): {:.1} MB (target 80)",
        vm_hwm_kb() as f64 / 1024.0
    );
    // The same frames as a camera's MJPEG stream.
    if flag("--mjpeg") {
        let src = MjpegSource::new(&rec);
        fast(&rt, &work, &rec, seconds, Some(src)).print("as fast as possible (MJPEG; target 200)");
    }
    // Several daemons on one host, each a process of its own with a copy of the calibration.
    if daemons > 0 {
        let children: Vec<_> = (0..daemons)
            .map(|k| {
                let d = work.join(format!("daemon{k}"));
                std::fs::create_dir_all(&d).unwrap();
                for f in ["sensor.toml", "cal.json"] {
                    std::fs::copy(work.join(f), d.join(f)).unwrap();
                }
                std::process::Command::new(std::env::current_exe().unwrap())
                    .env("GELSTEREO_BENCH_DAEMON", &d)
                    .args(["--seconds", &seconds.to_string()])
                    .stdout(std::process::Stdio::piped())
                    .spawn()
                    .unwrap()
            })
            .collect();
        let results: Vec<Vec<f64>> = children
            .into_iter()
            .map(|c| {
                let out = c.wait_with_output().unwrap();
                assert!(out.status.success(), "a daemon of --daemons failed");
                let text = String::from_utf8(out.stdout).unwrap();
                let line = text.lines().find(|l| l.starts_with("daemon ")).unwrap();
                line.split_whitespace()
                    .skip(1)
                    .map(|v| v.parse().unwrap())
                    .collect()
            })
            .collect();
        println!("{daemons} daemons at once (PNG replay, fast; target 150 fps each with 3):");
        for (k, r) in results.iter().enumerate() {
            println!(
                "  daemon {k}: {:.0} clouds/s, CPU {:.2} ms per frame, latency p50 {:.3} ms p99 {:.3} ms, {} dropped, VmHWM {:.1} MB",
                r[0],
                r[1],
                r[2],
                r[3],
                r[4],
                r[5] / 1024.0
            );
        }
        println!(
            "  together {:.0} clouds/s",
            results.iter().map(|r| r[0]).sum::<f64>()
        );
    }
    images_on(&rt, &work, &rec);
    stages(&rec, flag("--mjpeg"));
    let _ = std::fs::remove_dir_all(&work);
}

/// 4. Real time with images on (the last good calibration from run 1): the markers' latency while
///    an image thread builds and encodes the image messages as the ROS node's does.
fn images_on(rt: &tokio::runtime::Runtime, work: &Path, rec: &Path) {
    let sensor = work.join("sensor.toml");
    let text = std::fs::read_to_string(&sensor).unwrap();
    let rig = SensorConfig::from_toml(&text, &sensor).unwrap().rig;
    for (what, keys) in IMAGES_ON {
        let images = ImageThread::start(rig);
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
fn stages(rec: &Path, mjpeg: bool) {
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
    let size = r.image_size();
    let mut det = Detector::new(size.width, size.height, DetectorParams::default()).unwrap();
    let (mut bl, mut br) = (Vec::new(), Vec::new());
    let mut t: [Vec<f64>; 4] = Default::default();
    let mut jpeg_ms = Vec::new();
    let mut grey = gelstereo::recording::GrayImage::new(size.width, size.height);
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
        if mjpeg {
            let (jl, jr) = (jpeg(&f.left), jpeg(&f.right));
            let t = Instant::now();
            for j in [&jl, &jr] {
                gelstereo::source::convert::gray_from_jpeg(j, size.width, size.height, &mut grey)
                    .unwrap();
            }
            jpeg_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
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
    if mjpeg {
        println!(
            "  MJPEG decode from the luma plane (2 images) {:.3}",
            med(&mut jpeg_ms)
        );
    }
}
