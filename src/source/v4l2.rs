//! Video4Linux cameras (cargo feature `v4l2`): two devices paired by buffer timestamp within a
//! tolerance, or one side-by-side device; MJPEG, YUYV or GREY; the size and rate asked for are
//! read back from the device and a difference is warned about. Devices are named by path
//! (`/dev/video0`) or stable link (`/dev/v4l/by-id/...`). A read error fails the source; the
//! pipeline reopens it with backoff.
//!
//! Buffer timestamps are the driver's monotonic clock; they are mapped to the system clock with
//! one offset taken at open, so every frame keeps the time it was exposed, not when we read it.

use super::convert::{split_side_by_side, to_gray, Pairer, PixelFormat, Stamped};
use super::{Frame, Next, Source, SourceError};
use crate::config::daemon::{V4l2Config, V4l2Devices};
use crate::recording::GrayImage;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, SystemTime};
use v4l::buffer::Type;
use v4l::io::traits::CaptureStream;
use v4l::prelude::*;
use v4l::video::capture::Parameters;
use v4l::video::Capture;
use v4l::{Format, FourCC};

/// Buffers per stream: enough to absorb a slow read without the driver dropping frames.
const BUFFERS: u32 = 4;
/// A read waits this long for a frame before the camera counts as failed.
const READ_TIMEOUT: Duration = Duration::from_secs(2);
/// A read wakes this often to look at the stop flag, so a shutdown never waits on a camera.
const STOP_POLL: Duration = Duration::from_millis(50);

/// The system time of a buffer stamped `mono` on the monotonic clock, given
/// `offset = system now - monotonic now` taken once; `None` for drivers that leave it zero.
pub fn capture_time(offset: Duration, mono: Duration) -> Option<SystemTime> {
    (!mono.is_zero()).then(|| SystemTime::UNIX_EPOCH + offset + mono)
}

/// The monotonic clock now (the clock V4L2 stamps buffers with).
fn monotonic_now() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the valid pointer it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    Duration::new(
        ts.tv_sec.max(0) as u64,
        ts.tv_nsec.clamp(0, 999_999_999) as u32,
    )
}

fn clock_offset() -> Duration {
    let now = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap_or_default();
    now.saturating_sub(monotonic_now())
}

/// A device name as given and the node it resolves to (stable links followed), for messages.
pub fn resolve(name: &str) -> Result<PathBuf, String> {
    let p = Path::new(name);
    std::fs::canonicalize(p).map_err(|e| format!("{name}: {e}"))
}

/// One open camera.
struct Camera {
    name: String,
    stream: MmapStream<'static>,
    format: PixelFormat,
    width: u32,
    height: u32,
    stride: usize,
    /// Streaming has begun (the first read queues the buffers and starts it).
    started: bool,
    stop: Arc<AtomicBool>,
}

/// What waiting for a camera's next buffer gave.
enum Wait {
    Ready,
    Stopped,
}

impl Camera {
    fn open(
        name: &str,
        format: PixelFormat,
        width: u32,
        height: u32,
        rate: f64,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, String> {
        let node = resolve(name)?;
        let dev = Device::with_path(&node).map_err(|e| format!("{name}: cannot open: {e}"))?;
        let want = Format::new(width, height, FourCC::new(&format.fourcc()));
        let got = dev
            .set_format(&want)
            .map_err(|e| format!("{name}: cannot set the format: {e}"))?;
        let got_format = PixelFormat::from_fourcc(&got.fourcc.repr).ok_or_else(|| {
            format!(
                "{name}: the device offers {} instead of {}, which gelstereo does not read",
                got.fourcc, want.fourcc
            )
        })?;
        if (got.width, got.height) != (width, height) || got_format != format {
            tracing::warn!(
                "{name}: asked for {width}x{height} {}, the device gives {}x{} {}",
                want.fourcc,
                got.width,
                got.height,
                got.fourcc
            );
        }
        let fps = rate.round().max(1.0) as u32;
        match dev.set_params(&Parameters::with_fps(fps)) {
            Ok(p) => {
                let i = p.interval;
                let got_fps = i.denominator as f64 / i.numerator.max(1) as f64;
                if (got_fps - rate).abs() > 0.5 {
                    tracing::warn!("{name}: asked for {rate} fps, the device gives {got_fps:.2}");
                }
            }
            Err(e) => tracing::warn!("{name}: cannot set {fps} fps: {e}"),
        }
        let mut stream = MmapStream::with_buffers(&dev, Type::VideoCapture, BUFFERS)
            .map_err(|e| format!("{name}: cannot start streaming: {e}"))?;
        stream.set_timeout(READ_TIMEOUT);
        tracing::info!(
            "{name} ({}): {}x{} {}",
            node.display(),
            got.width,
            got.height,
            got.fourcc
        );
        Ok(Self {
            name: name.to_string(),
            stream,
            format: got_format,
            width: got.width,
            height: got.height,
            stride: got.stride as usize,
            started: false,
            stop,
        })
    }

    /// Waits until a filled buffer is ready, in slices of [`STOP_POLL`] so that the stop flag
    /// is seen; fails after [`READ_TIMEOUT`]. Before streaming starts there is nothing to wait
    /// on: the first read starts it and waits in the driver (with the stream's own timeout).
    fn wait(&self) -> Result<Wait, String> {
        if !self.started {
            return Ok(Wait::Ready);
        }
        let handle = self.stream.handle();
        let until = std::time::Instant::now() + READ_TIMEOUT;
        loop {
            if self.stop.load(std::sync::atomic::Ordering::Relaxed) {
                return Ok(Wait::Stopped);
            }
            let now = std::time::Instant::now();
            if now >= until {
                return Err(format!(
                    "{}: no frame within {} s",
                    self.name,
                    READ_TIMEOUT.as_secs_f64()
                ));
            }
            let slice = STOP_POLL.min(until - now).as_millis() as i32;
            match handle.poll(libc::POLLIN, slice.max(1)) {
                Ok(0) => {}
                Ok(_) => return Ok(Wait::Ready),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(format!("{}: {e}", self.name)),
            }
        }
    }

    /// The next buffer as grey with its monotonic stamp; `Ok(Err)` for a buffer that does not
    /// convert (a corrupt JPEG), skipped without failing the camera.
    /// `None` when stopped while waiting.
    fn read(&mut self, out: &mut GrayImage) -> Result<Option<Result<Duration, String>>, String> {
        if let Wait::Stopped = self.wait()? {
            return Ok(None);
        }
        self.started = true;
        let (buf, meta) = self
            .stream
            .next()
            .map_err(|e| format!("{}: {e}", self.name))?;
        let used = (meta.bytesused as usize).min(buf.len());
        let stamp = Duration::from(meta.timestamp);
        Ok(Some(
            to_gray(
                self.format,
                &buf[..used],
                self.width,
                self.height,
                self.stride,
                out,
            )
            .map(|()| stamp)
            .map_err(|e| format!("{}: {e}", self.name)),
        ))
    }
}

/// See the module documentation.
pub struct V4l2Source {
    cfg: V4l2Config,
    cams: Vec<Camera>,
    pairer: Pairer<GrayImage>,
    offset: Duration,
    seq: u64,
    name: String,
    /// Images the cameras convert into (reused).
    scratch: [GrayImage; 2],
    stop: Arc<AtomicBool>,
}

impl V4l2Source {
    pub fn open(cfg: V4l2Config, stop: Arc<AtomicBool>) -> Result<Self, SourceError> {
        let name = match &cfg.devices {
            V4l2Devices::Pair { left, right } => format!("v4l2 {left}+{right}"),
            V4l2Devices::SideBySide(d) => format!("v4l2 {d}"),
        };
        let mut s = Self {
            pairer: Pairer::new(cfg.pair_tolerance),
            cfg,
            cams: Vec::new(),
            offset: clock_offset(),
            seq: 0,
            name,
            scratch: [GrayImage::new(1, 1), GrayImage::new(1, 1)],
            stop,
        };
        s.open_cameras()?;
        Ok(s)
    }

    fn open_cameras(&mut self) -> Result<(), SourceError> {
        self.cams.clear();
        self.pairer.clear();
        let c = &self.cfg;
        let open = |d: &str, w: u32| {
            Camera::open(d, c.format, w, c.height, c.rate_hz, self.stop.clone()).map_err(|reason| {
                SourceError::Open {
                    source_name: self.name.clone(),
                    reason,
                }
            })
        };
        self.cams = match &c.devices {
            V4l2Devices::Pair { left, right } => vec![open(left, c.width)?, open(right, c.width)?],
            V4l2Devices::SideBySide(d) => vec![open(d, 2 * c.width)?],
        };
        self.offset = clock_offset();
        Ok(())
    }

    fn stamp(&self, mono: Duration) -> SystemTime {
        capture_time(self.offset, mono).unwrap_or_else(SystemTime::now)
    }

    fn fail(&self, reason: String) -> SourceError {
        SourceError::Read {
            source_name: self.name.clone(),
            reason,
        }
    }
}

impl Source for V4l2Source {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn image_size(&self) -> (u32, u32) {
        (self.cfg.width, self.cfg.height)
    }

    fn next(&mut self) -> Result<Next, SourceError> {
        let seq = self.seq;
        if self.cams.len() == 1 {
            let mut both = std::mem::replace(&mut self.scratch[0], GrayImage::new(1, 1));
            let r = self.cams[0].read(&mut both).map_err(|e| self.fail(e))?;
            let Some(r) = r else {
                self.scratch[0] = both;
                return Ok(Next::End);
            };
            self.seq += 1;
            let stamp = match r {
                Ok(s) => s,
                Err(reason) => {
                    self.scratch[0] = both;
                    return Ok(Next::Skipped { seq, reason });
                }
            };
            let (mut l, mut r) = (GrayImage::new(1, 1), GrayImage::new(1, 1));
            split_side_by_side(&both, &mut l, &mut r);
            self.scratch[0] = both;
            return Ok(Next::Frame(Frame {
                seq,
                capture: self.stamp(stamp),
                left: l,
                right: r,
            }));
        }
        // Alternate between the cameras until two buffers pair up.
        for k in (0..2).cycle() {
            let mut img = GrayImage::new(self.cfg.width, self.cfg.height);
            let Some(r) = self.cams[k].read(&mut img).map_err(|e| self.fail(e))? else {
                return Ok(Next::End);
            };
            match r {
                Ok(time) => {
                    if let Some((l, r)) = self.pairer.push(k, Stamped { time, item: img }) {
                        self.seq += 1;
                        // The pair's stamp is the earlier exposure.
                        let capture = self.stamp(l.time.min(r.time));
                        return Ok(Next::Frame(Frame {
                            seq,
                            capture,
                            left: l.item,
                            right: r.item,
                        }));
                    }
                }
                Err(reason) => {
                    self.seq += 1;
                    return Ok(Next::Skipped { seq, reason });
                }
            }
        }
        unreachable!("the cycle never ends")
    }

    fn reopen(&mut self) -> Result<(), SourceError> {
        self.open_cameras()
    }
}

/// `gelstereo devices`: every video node, its stable names, driver and card, and its formats
/// with their frame sizes and rates.
pub fn list_devices() -> Result<String, String> {
    use std::fmt::Write;
    let mut out = String::new();
    let mut nodes = v4l::context::enum_devices();
    nodes.sort_by_key(|n| n.index());
    if nodes.is_empty() {
        return Err("no video devices (/dev/video*) found".into());
    }
    let links: Vec<(PathBuf, PathBuf)> = ["/dev/v4l/by-id", "/dev/v4l/by-path"]
        .iter()
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flatten()
        .filter_map(|e| {
            let p = e.ok()?.path();
            let target = std::fs::canonicalize(&p).ok()?;
            Some((p, target))
        })
        .collect();
    for node in nodes {
        let path = node.path().to_path_buf();
        let _ = writeln!(out, "{}", path.display());
        for (link, target) in &links {
            if *target == path {
                let _ = writeln!(out, "  also {}", link.display());
            }
        }
        let dev = match Device::with_path(&path) {
            Ok(d) => d,
            Err(e) => {
                let _ = writeln!(out, "  cannot open: {e}");
                continue;
            }
        };
        if let Ok(c) = dev.query_caps() {
            let _ = writeln!(out, "  {} ({}, {})", c.card, c.driver, c.bus);
        }
        let formats = dev.enum_formats().unwrap_or_default();
        if formats.is_empty() {
            let _ = writeln!(out, "  no capture formats (a metadata node?)");
        }
        for f in formats {
            let usable = PixelFormat::from_fourcc(&f.fourcc.repr).is_some();
            let _ = writeln!(
                out,
                "  {} ({}){}",
                f.fourcc,
                f.description,
                if usable {
                    ""
                } else {
                    " - not read by gelstereo"
                }
            );
            for s in dev.enum_framesizes(f.fourcc).unwrap_or_default() {
                for d in s.size.to_discrete() {
                    let rates: Vec<String> = dev
                        .enum_frameintervals(f.fourcc, d.width, d.height)
                        .unwrap_or_default()
                        .into_iter()
                        .filter_map(|i| match i.interval {
                            v4l::frameinterval::FrameIntervalEnum::Discrete(q) => Some(format!(
                                "{:.0}",
                                q.denominator as f64 / q.numerator.max(1) as f64
                            )),
                            _ => None,
                        })
                        .collect();
                    let _ = writeln!(
                        out,
                        "    {}x{} @ {} fps",
                        d.width,
                        d.height,
                        rates.join("/")
                    );
                }
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffer_stamps_map_to_the_system_clock() {
        let offset = clock_offset();
        let mono = monotonic_now();
        let t = capture_time(offset, mono).unwrap();
        let now = SystemTime::now();
        let d = now.duration_since(t).unwrap_or_else(|e| e.duration());
        assert!(d < Duration::from_millis(50), "{d:?}");
        assert_eq!(capture_time(offset, Duration::ZERO), None);
    }

    #[test]
    fn stable_device_names_resolve_to_their_node() {
        let dir = std::env::temp_dir().join(format!("gelstereo-v4l-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let node = dir.join("video7");
        std::fs::write(&node, b"").unwrap();
        let link = dir.join("usb-Cam_Left-video-index0");
        std::os::unix::fs::symlink(&node, &link).unwrap();
        assert_eq!(
            resolve(link.to_str().unwrap()).unwrap(),
            std::fs::canonicalize(&node).unwrap()
        );
        let e = resolve("/dev/v4l/by-id/no-such-camera").unwrap_err();
        assert!(e.contains("no-such-camera"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_missing_camera_is_an_open_error_naming_it() {
        let cfg = V4l2Config {
            devices: V4l2Devices::Pair {
                left: "/dev/v4l/by-id/no-left".into(),
                right: "/dev/v4l/by-id/no-right".into(),
            },
            format: PixelFormat::Yuyv,
            width: 640,
            height: 480,
            rate_hz: 30.0,
            pair_tolerance: Duration::from_millis(8),
        };
        let e = V4l2Source::open(cfg, Arc::new(AtomicBool::new(false)))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("no-left") && e.contains("cannot open"), "{e}");
    }
}
