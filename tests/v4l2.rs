//! The V4L2 source end to end without hardware: fake capture devices behind the source's
//! [`Devices`] and [`Camera`] interface (the one the kernel's devices are behind), so everything
//! above the ioctls runs as with cameras:
//! - capture and conversion: GREY, YUYV given instead of the MJPG asked for (converted, with a
//!   warning), MJPG handed on undecoded and decoded as the pipeline's decode stage does it; the
//!   images are the devices' pixels;
//! - format negotiation: a size or a pixel format the device does not give is an open error
//!   naming the device; a missing device too;
//! - pairing by buffer time stamp: a buffer lost on one camera drops its partner, every pair is
//!   of one exposure, the pair's stamp is the earlier buffer's mapped to the system clock plus
//!   `timestamp_offset`, which can change while it runs;
//! - one side-by-side device split into left and right (GREY by the source, MJPG by the decode
//!   stage);
//! - the whole pipeline on fake cameras: a camera unplugged while streaming, absent for a while,
//!   then back: the source is reopened with backoff and the clouds go on.
#![cfg(feature = "v4l2")]

use gelstereo::config::SensorConfig;
use gelstereo::pipeline::config::{DaemonConfig, RawDaemonConfig, SourceConfig};
use gelstereo::pipeline::output::{Health, Level, MarkerCloud, Output, OutputError};
use gelstereo::pipeline::run_with_source;
use gelstereo::recording::GrayImage;
use gelstereo::source::sim::{SimScript, SimSourceConfig};
use gelstereo::source::v4l2::{Camera, CaptureFormat, Devices, V4l2Source};
use gelstereo::source::V4l2Config;
use gelstereo::source::{Encoded, EncodedFrame, Frame, Images, Next, Source};
use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::{mpsc, oneshot};

const INTERVAL: Duration = Duration::from_millis(33);

/// The monotonic clock (V4L2 stamps buffers with it).
fn mono_now() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the valid pointer it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// One fake capture device, shared by the test and the camera opened on it.
struct Device {
    /// Unplugged: open fails, a streaming camera's next read fails.
    present: bool,
    /// The pixel formats it gives: one of them as asked, else the first.
    formats: Vec<[u8; 4]>,
    /// The only size it gives.
    size: (u32, u32),
    /// What it shows, in a loop.
    frames: Vec<GrayImage>,
    /// Buffer k is exposed at `start + k * INTERVAL + skew` (monotonic).
    skew: Duration,
    /// Buffers that never come (lost by the driver).
    lost: Vec<u64>,
    /// In real time: a read waits for the buffer's time (else stamps are synthetic and reads
    /// immediate).
    paced: bool,
    /// Unplugged once this many buffers were read.
    unplug_after: Option<u64>,
    /// Opens refused after an unplug before it is back.
    absent_opens: usize,
    opens: usize,
    /// The rate asked for.
    rate: Option<u32>,
}

impl Device {
    fn new(frames: Vec<GrayImage>, formats: &[&[u8; 4]]) -> Self {
        let size = frames[0].dimensions();
        Device {
            present: true,
            formats: formats.iter().map(|f| **f).collect(),
            size,
            frames,
            skew: Duration::ZERO,
            lost: Vec::new(),
            paced: false,
            unplug_after: None,
            absent_opens: 0,
            opens: 0,
            rate: None,
        }
    }
}

type Shared = Arc<Mutex<Device>>;

#[derive(Clone, Default)]
struct FakeDevices(Arc<Mutex<HashMap<String, Shared>>>);

impl FakeDevices {
    fn add(&self, name: &str, d: Device) -> Shared {
        let d = Arc::new(Mutex::new(d));
        self.0.lock().unwrap().insert(name.into(), d.clone());
        d
    }
}

struct FakeCamera {
    dev: Shared,
    format: Option<[u8; 4]>,
    /// The start of its buffers' clock.
    start: Option<Duration>,
    /// The next buffer and how many were read.
    k: u64,
    read: u64,
    buf: Vec<u8>,
}

impl Devices for FakeDevices {
    fn open(&self, name: &str) -> Result<Box<dyn Camera>, String> {
        let dev = self
            .0
            .lock()
            .unwrap()
            .get(name)
            .cloned()
            .ok_or("cannot open: No such file or directory (os error 2)")?;
        {
            let mut d = dev.lock().unwrap();
            d.opens += 1;
            if !d.present {
                if d.absent_opens == 0 {
                    d.present = true;
                } else {
                    d.absent_opens -= 1;
                    return Err("cannot open: No such device (os error 19)".into());
                }
            }
        }
        Ok(Box::new(FakeCamera {
            dev,
            format: None,
            start: None,
            k: 0,
            read: 0,
            buf: Vec::new(),
        }))
    }
}

fn encode(format: [u8; 4], img: &GrayImage) -> Vec<u8> {
    match &format {
        b"GREY" => img.as_raw().clone(),
        b"YUYV" => img.as_raw().iter().flat_map(|&y| [y, 128]).collect(),
        b"MJPG" => {
            let mut out = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95)
                .encode_image(img)
                .unwrap();
            out
        }
        other => vec![0; img.len() * other.len()],
    }
}

impl Camera for FakeCamera {
    fn set_format(&mut self, want: CaptureFormat) -> Result<CaptureFormat, String> {
        let d = self.dev.lock().unwrap();
        let fourcc = if d.formats.contains(&want.fourcc) {
            want.fourcc
        } else {
            d.formats[0]
        };
        self.format = Some(fourcc);
        let stride = match &fourcc {
            b"YUYV" => 2 * d.size.0,
            b"MJPG" => 0,
            _ => d.size.0,
        };
        Ok(CaptureFormat {
            width: d.size.0,
            height: d.size.1,
            fourcc,
            stride,
        })
    }

    fn set_rate(&mut self, fps: u32) -> Result<f64, String> {
        self.dev.lock().unwrap().rate = Some(fps);
        Ok(fps as f64)
    }

    fn start(&mut self) -> Result<(), String> {
        self.format.ok_or("start before set_format")?;
        self.start = Some(mono_now());
        Ok(())
    }

    fn next(&mut self) -> Result<(&[u8], Duration), String> {
        let start = self.start.ok_or("not streaming")?;
        let format = self.format.ok_or("no format")?;
        let (img, stamp, paced) = {
            let mut d = self.dev.lock().unwrap();
            if d.unplug_after == Some(self.read) {
                d.unplug_after = None;
                d.present = false;
            }
            if !d.present {
                return Err("No such device (os error 19)".into());
            }
            while d.lost.contains(&self.k) {
                self.k += 1;
            }
            let k = self.k;
            self.k += 1;
            self.read += 1;
            let img = d.frames[k as usize % d.frames.len()].clone();
            (img, start + INTERVAL * k as u32 + d.skew, d.paced)
        };
        if paced {
            let now = mono_now();
            if stamp > now {
                std::thread::sleep(stamp - now);
            }
        }
        self.buf = encode(format, &img);
        Ok((&self.buf, stamp))
    }
}

/// Frames whose pixels tell which buffer they are: value `16 * k + 3 * side` plus a gradient.
fn numbered(n: u64, side: u8, (w, h): (u32, u32)) -> Vec<GrayImage> {
    (0..n)
        .map(|k| {
            GrayImage::from_fn(w, h, |x, y| {
                image::Luma([((x / 8 + y / 8) as u64 % 8 + 16 * k + 3 * side as u64) as u8])
            })
        })
        .collect()
}

/// Which of `frames` `img` is (within `tol` per pixel on average).
fn which(img: &GrayImage, frames: &[GrayImage], tol: f64) -> Option<usize> {
    frames.iter().position(|f| {
        f.dimensions() == img.dimensions() && {
            let sum: u64 = f
                .as_raw()
                .iter()
                .zip(img.as_raw())
                .map(|(a, b)| a.abs_diff(*b) as u64)
                .sum();
            (sum as f64 / f.len() as f64) <= tol
        }
    })
}

fn daemon_config(source: &str, dir: &Path) -> DaemonConfig {
    let path = dir.join("daemon.toml");
    let toml = format!(
        "sensor = \"tip\"\ncalibration_file = \"{}\"\n[source]\nkind = \"v4l2\"\n{source}\n\
         [startup]\ncalibration = \"nominal\"\n[ros]\nenabled = false\n",
        dir.join("cal.json").display()
    );
    DaemonConfig::validate(RawDaemonConfig::from_toml(&toml, &path).unwrap(), &path).unwrap()
}

fn v4l2(cfg: &DaemonConfig) -> V4l2Config {
    match &cfg.source {
        SourceConfig::V4l2(v) => v.clone(),
        other => panic!("not a v4l2 source: {other:?}"),
    }
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("gelstereo-v4l2-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn tip_size() -> (u32, u32) {
    let c = SensorConfig::builtin("tip").unwrap();
    (c.rig.left.width, c.rig.left.height)
}

/// The source's next frame as it hands it on: GREY and YUYV converted, MJPEG still encoded.
fn encoded(src: &mut V4l2Source) -> EncodedFrame {
    match src.next().unwrap() {
        Next::Encoded(f) => f,
        other => panic!("not a frame: {other:?}"),
    }
}

/// `f` decoded as the pipeline's decode stage does it.
fn decoded(f: EncodedFrame, (w, h): (u32, u32)) -> Frame {
    f.decode((w, h), |l, r| (l.decode(w, h), r.decode(w, h)))
        .expect("the frame decodes")
}

/// The source's next frame, decoded.
fn frame(src: &mut V4l2Source) -> Frame {
    let size = src.image_size();
    decoded(encoded(src), size)
}

#[test]
fn a_pair_captures_converts_and_pairs_by_buffer_stamp() {
    let dir = tmp("pair");
    let size = tip_size();
    let devices = FakeDevices::default();
    let (lf, rf) = (numbered(12, 0, size), numbered(12, 1, size));
    // The left camera gives YUYV although MJPG is asked for; the right one MJPG, 2 ms later,
    // and loses its buffer 3.
    devices.add("fake-left", Device::new(lf.clone(), &[b"YUYV", b"GREY"]));
    let right = devices.add("fake-right", Device::new(rf.clone(), &[b"MJPG"]));
    {
        let mut r = right.lock().unwrap();
        r.skew = Duration::from_millis(2);
        r.lost = vec![3];
    }
    let cfg = daemon_config(
        "left = \"fake-left\"\nright = \"fake-right\"\nformat = \"mjpeg\"\nrate_hz = 30.0\n\
         timestamp_offset = 1000000",
        &dir,
    );
    let stop = Arc::new(AtomicBool::new(false));
    let mut src =
        V4l2Source::open_with(v4l2(&cfg), Arc::new(devices), cfg.tunables.clone(), stop).unwrap();
    assert_eq!(right.lock().unwrap().rate, Some(30));
    assert_eq!(src.image_size(), size);
    assert_eq!(src.name(), "v4l2 fake-left+fake-right");
    let started = mono_now();
    let mut got = Vec::new();
    for _ in 0..8 {
        let f = encoded(&mut src);
        // YUYV is converted by the source; MJPEG is handed on undecoded, for the decode stage.
        assert!(
            matches!(
                &f.images,
                Images::Pair(Encoded::Gray(_), Encoded::Jpeg { camera, .. }) if camera == "fake-right"
            ),
            "{:?}",
            f.images
        );
        let f = decoded(f, size);
        let l = which(&f.left, &lf, 0.0).expect("the left image is one of the device's frames");
        let r = which(&f.right, &rf, 2.0).expect("the right image is one of the device's frames");
        assert_eq!(l, r, "frame {} pairs left {l} with right {r}", f.seq);
        got.push((f.seq, l, f.capture));
    }
    // Buffer 3 was lost on the right: its left partner is dropped.
    let buffers: Vec<usize> = got.iter().map(|g| g.1).collect();
    assert_eq!(buffers, [0, 1, 2, 4, 5, 6, 7, 8]);
    let seqs: Vec<u64> = got.iter().map(|g| g.0).collect();
    assert_eq!(seqs, (0..8).collect::<Vec<_>>());
    assert_eq!(src.unpaired(), 1);
    // The pair's stamp: the left buffer's (the earlier) on the system clock, plus the 1 ms
    // offset. The fake's buffers are exposed from about `started` on, one INTERVAL apart.
    let now_sys = SystemTime::now();
    let now_mono = mono_now();
    for (_, k, capture) in &got {
        // Synthetic stamps run ahead of the clock (reads do not wait for them).
        let mono = started + INTERVAL * *k as u32;
        let exposed = if mono >= now_mono {
            now_sys + (mono - now_mono)
        } else {
            now_sys - (now_mono - mono)
        };
        let d = capture
            .duration_since(exposed + Duration::from_millis(1))
            .unwrap_or_else(|e| e.duration());
        assert!(d < Duration::from_millis(5), "buffer {k}: {d:?} off");
    }
    // timestamp_offset is read per frame: set at run time, the next stamps move.
    let before = got.last().unwrap().2;
    cfg.tunables
        .update(|t| t.timestamp_offset_ns = 1_000_000 + 500_000_000);
    let f = frame(&mut src);
    let step = f.capture.duration_since(before).unwrap();
    assert!(
        (step.as_secs_f64() - (0.033 + 0.5)).abs() < 0.001,
        "moved by {step:?}"
    );
}

#[test]
fn a_side_by_side_device_is_split() {
    // GREY split by the source, MJPEG by the decode stage after decoding the whole image.
    for (format, fourcc, tol) in [("grey", b"GREY", 0.0), ("mjpeg", b"MJPG", 2.0)] {
        side_by_side(format, fourcc, tol);
    }
}

fn side_by_side(format: &str, fourcc: &[u8; 4], tol: f64) {
    let dir = tmp(&format!("sbs-{format}"));
    let (w, h) = tip_size();
    let (lf, rf) = (numbered(4, 0, (w, h)), numbered(4, 1, (w, h)));
    let both: Vec<GrayImage> = lf
        .iter()
        .zip(&rf)
        .map(|(l, r)| {
            GrayImage::from_fn(2 * w, h, |x, y| {
                *if x < w { l } else { r }.get_pixel(x % w, y)
            })
        })
        .collect();
    let devices = FakeDevices::default();
    devices.add("fake-sbs", Device::new(both, &[fourcc]));
    let cfg = daemon_config(
        &format!("device = \"fake-sbs\"\nformat = \"{format}\""),
        &dir,
    );
    let stop = Arc::new(AtomicBool::new(false));
    let mut src =
        V4l2Source::open_with(v4l2(&cfg), Arc::new(devices), cfg.tunables.clone(), stop).unwrap();
    assert_eq!(src.image_size(), (w, h));
    for k in 0..6 {
        let f = encoded(&mut src);
        let whole = matches!(f.images, Images::SideBySide(Encoded::Jpeg { .. }));
        assert_eq!(whole, fourcc == b"MJPG", "{format}: {:?}", f.images);
        let f = decoded(f, (w, h));
        assert_eq!(f.seq, k as u64);
        assert_eq!(which(&f.left, &lf, tol), Some(k % 4), "{format}");
        assert_eq!(which(&f.right, &rf, tol), Some(k % 4), "{format}");
    }
}

#[test]
fn what_a_device_cannot_give_is_an_open_error_naming_it() {
    let dir = tmp("negotiate");
    let (w, h) = tip_size();
    let open = |left: Device, right_formats: &[&[u8; 4]]| {
        let devices = FakeDevices::default();
        devices.add("fake-left", left);
        devices.add(
            "fake-right",
            Device::new(numbered(1, 1, (w, h)), right_formats),
        );
        let cfg = daemon_config(
            "left = \"fake-left\"\nright = \"fake-right\"\nformat = \"yuyv\"",
            &dir,
        );
        let stop = Arc::new(AtomicBool::new(false));
        V4l2Source::open_with(v4l2(&cfg), Arc::new(devices), cfg.tunables.clone(), stop)
            .err()
            .expect("refused")
            .to_string()
    };
    // Another size: the calibration is for the configured one.
    let e = open(
        Device::new(numbered(1, 0, (w / 2, h / 2)), &[b"YUYV"]),
        &[b"YUYV"],
    );
    assert!(
        e.contains("fake-left")
            && e.contains(&format!("asked for {w}x{h}"))
            && e.contains(&format!("gives {}x{}", w / 2, h / 2)),
        "{e}"
    );
    // A pixel format gelstereo does not read.
    let e = open(Device::new(numbered(1, 0, (w, h)), &[b"YUYV"]), &[b"RGB3"]);
    assert!(
        e.contains("fake-right") && e.contains("RGB3") && e.contains("MJPG, YUYV and GREY"),
        "{e}"
    );
    // No such device.
    let devices = FakeDevices::default();
    devices.add("fake-left", Device::new(numbered(1, 0, (w, h)), &[b"YUYV"]));
    let cfg = daemon_config("left = \"fake-left\"\nright = \"fake-gone\"", &dir);
    let stop = Arc::new(AtomicBool::new(false));
    let e = V4l2Source::open_with(v4l2(&cfg), Arc::new(devices), cfg.tunables.clone(), stop)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("fake-gone") && e.contains("No such file"), "{e}");
}

/// An output that keeps the clouds' sequence numbers and the health snapshots, and says when
/// `want` clouds have come after a reconnection.
struct Collect {
    /// Sequence number and markers of each cloud.
    seqs: Arc<Mutex<Vec<(u64, usize)>>>,
    health: Arc<Mutex<Vec<Health>>>,
    done: Option<oneshot::Sender<()>>,
    want: usize,
}

impl Output for Collect {
    fn publish_cloud(&mut self, c: &MarkerCloud) -> Result<(), OutputError> {
        let mut s = self.seqs.lock().unwrap();
        s.push((c.seq, c.points.len()));
        if s.len() >= self.want {
            if let Some(d) = self.done.take() {
                let _ = d.send(());
            }
        }
        Ok(())
    }
    fn publish_health(&mut self, h: &Health) -> Result<(), OutputError> {
        self.health.lock().unwrap().push(h.clone());
        Ok(())
    }
}

/// The simulated Tip at rest, rendered once.
fn rest_frames() -> &'static (Vec<GrayImage>, Vec<GrayImage>) {
    static F: OnceLock<(Vec<GrayImage>, Vec<GrayImage>)> = OnceLock::new();
    F.get_or_init(|| {
        let s = SimScript::new(
            &SensorConfig::builtin("tip").unwrap(),
            SimSourceConfig {
                rest_frames: 4,
                press_frames: 0,
                rate_hz: Some(30.0),
                ..SimSourceConfig::default()
            },
        )
        .unwrap();
        (0..4)
            .map(|k| {
                let p = s.render(k);
                (p.left, p.right)
            })
            .unzip()
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_pipeline_reconnects_a_camera_that_disappears() {
    let dir = tmp("reconnect");
    let (lf, rf) = rest_frames().clone();
    let devices = FakeDevices::default();
    let left = devices.add("fake-left", Device::new(lf, &[b"GREY"]));
    // The right camera gives MJPG: its buffers go through the pipeline's decode stage.
    let right = devices.add("fake-right", Device::new(rf, &[b"MJPG"]));
    {
        let mut l = left.lock().unwrap();
        l.paced = true;
        // Unplugged after 40 buffers; the next four opens find no device (100 + 200 + 400 +
        // 800 ms of backoff: longer than a health interval), the fifth finds it back.
        l.unplug_after = Some(40);
        l.absent_opens = 4;
    }
    right.lock().unwrap().paced = true;
    let cfg = daemon_config(
        "left = \"fake-left\"\nright = \"fake-right\"\nformat = \"grey\"\nrate_hz = 30.0",
        &dir,
    );
    let stop = Arc::new(AtomicBool::new(false));
    let src = V4l2Source::open_with(
        v4l2(&cfg),
        Arc::new(devices),
        cfg.tunables.clone(),
        stop.clone(),
    )
    .unwrap();
    let (done, finished) = oneshot::channel();
    let seqs = Arc::new(Mutex::new(Vec::new()));
    let health = Arc::new(Mutex::new(Vec::new()));
    let out = Collect {
        seqs: seqs.clone(),
        health: health.clone(),
        done: Some(done),
        want: 70,
    };
    let (_tx, rx) = mpsc::channel(1);
    let t = Instant::now();
    let summary = tokio::time::timeout(
        Duration::from_secs(60),
        run_with_source(cfg, Box::new(src), stop, vec![Box::new(out)], rx, async {
            let _ = finished.await;
        }),
    )
    .await
    .expect("the pipeline ends")
    .expect("the pipeline runs");
    assert!(t.elapsed() >= Duration::from_millis(1500), "no backoff");
    assert_eq!(summary.source_failures, 1, "{summary:?}");
    assert_eq!(
        left.lock().unwrap().opens,
        6,
        "open, four refused reopens, one that worked"
    );
    let clouds = seqs.lock().unwrap().clone();
    assert!(
        clouds.iter().all(|c| c.1 > 0),
        "clouds without markers: {clouds:?}"
    );
    let seqs: Vec<u64> = clouds.iter().map(|c| c.0).collect();
    // Frames before the unplug (40 left buffers) and after the reconnection, in order.
    assert!(seqs.len() >= 70, "{} clouds", seqs.len());
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    assert!(
        seqs.iter().any(|&s| s < 30) && seqs.iter().any(|&s| s > 45),
        "{seqs:?}"
    );
    let health = health.lock().unwrap().clone();
    assert!(
        health
            .iter()
            .any(|h| h.level == Level::Error && h.message.contains("No such device")),
        "{:?}",
        health.iter().map(|h| &h.message).collect::<Vec<_>>()
    );
}
