//! Video4Linux cameras (cargo feature `v4l2`, on by default): two devices paired by buffer
//! timestamp within a tolerance, or one side-by-side device; MJPEG (its buffers decoded by the
//! pipeline's decode stage, from their luma plane), YUYV or GREY (converted here). The format,
//! size and rate asked for are read back from the device: another pixel format it offers
//! instead is converted if gelstereo reads it, another size is an error (the calibration is for
//! the configured size), another rate a warning. Devices are named by path (`/dev/video0`) or
//! stable link (`/dev/v4l/by-id/...`). A read error fails the source; the pipeline reopens it
//! with backoff.
//!
//! Everything above the device goes through the [`Camera`] and [`Devices`] traits: [`V4lDevices`]
//! is the kernel's (the `v4l` crate), and a test can put a fake device behind the same
//! interface (`tests/v4l2.rs` runs the whole source and pipeline on one).
//!
//! Buffer timestamps are the driver's monotonic clock. Each is mapped to the system clock with
//! the offset between the two clocks at the time it is read (so a clock step or slew is
//! followed), plus `source.timestamp_offset` (ns, settable at run time), so every frame keeps
//! the time it was exposed, not when we read it.

use super::convert::{to_gray, ConvertError, Pairer, PixelFormat, Stamped};
use super::{Encoded, EncodedFrame, Images, Next, Source, SourceError};
use super::{TimestampOffset, V4l2Config, V4l2Devices};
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
/// `offset = system now - monotonic now` and the configured extra offset (ns); `None` for
/// drivers that leave the stamp zero.
pub fn capture_time(offset: Duration, mono: Duration, extra_ns: i64) -> Option<SystemTime> {
    if mono.is_zero() {
        return None;
    }
    let t = SystemTime::UNIX_EPOCH + offset + mono;
    let d = Duration::from_nanos(extra_ns.unsigned_abs());
    Some(if extra_ns >= 0 {
        t + d
    } else {
        t.checked_sub(d).unwrap_or(t)
    })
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

/// The system clock minus the monotonic clock, now.
pub fn clock_offset() -> Duration {
    let now = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap_or_default();
    now.saturating_sub(monotonic_now())
}

/// A device name as given and the node it resolves to (stable links followed), for messages.
pub fn resolve(name: &str) -> Result<PathBuf, CameraError> {
    let p = Path::new(name);
    std::fs::canonicalize(p).map_err(|source| CameraError::Resolve {
        device: name.to_string(),
        source,
    })
}

/// What went wrong with one camera; each names its device as configured. What the device
/// itself says ([`Camera`], [`Devices`]) is its own text, as the driver gives it.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// The name leads to no device node.
    #[error("{device}: {source}")]
    Resolve {
        device: String,
        #[source]
        source: std::io::Error,
    },
    /// The device refused: opening, setting the format, streaming, waiting or reading.
    #[error("{device}: {reason}")]
    Device { device: String, reason: String },
    /// The device offers a pixel format gelstereo does not read.
    #[error(
        "{device}: the device offers {} instead of {}, which gelstereo does not read \
         (it reads MJPG, YUYV and GREY)",
        fourcc_text(*offered),
        fourcc_text(*wanted)
    )]
    Format {
        device: String,
        offered: [u8; 4],
        wanted: [u8; 4],
    },
    /// The device gives another image size than the calibration's.
    #[error(
        "{device}: asked for {}x{}, the device gives {}x{}: the sensor's \
         calibration is for {}x{} (`gelstereo devices` lists its sizes)",
        wanted.0, wanted.1, got.0, got.1, wanted.0, wanted.1
    )]
    Size {
        device: String,
        wanted: (u32, u32),
        got: (u32, u32),
    },
    /// No buffer came within `timeout`.
    #[error("{device}: no frame within {} s", timeout.as_secs_f64())]
    Timeout { device: String, timeout: Duration },
    /// A buffer did not convert to grey (skipped, the camera goes on).
    #[error("{device}: {source}")]
    Convert {
        device: String,
        #[source]
        source: ConvertError,
    },
}

/// `gelstereo devices` found no video node.
#[derive(Debug, thiserror::Error)]
#[error("no video devices (/dev/video*) found")]
pub struct NoDevices;

/// A capture format: size, four-character code and bytes per row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CaptureFormat {
    pub width: u32,
    pub height: u32,
    pub fourcc: [u8; 4],
    /// Bytes per row (0 for compressed formats).
    pub stride: u32,
}

/// One capture device as the source uses it (VIDIOC_S_FMT, VIDIOC_S_PARM, streaming).
pub trait Camera: Send {
    /// Asks for `want`; returns what the device gives (which may differ, as with S_FMT).
    fn set_format(&mut self, want: CaptureFormat) -> Result<CaptureFormat, String>;
    /// Asks for `fps` frames per second; returns the rate the device gives.
    fn set_rate(&mut self, fps: u32) -> Result<f64, String>;
    /// Starts streaming.
    fn start(&mut self) -> Result<(), String>;
    /// Waits at most `timeout` for a filled buffer: whether one is ready. A device that cannot
    /// wait without reading answers `true`, and its `next` does the waiting.
    fn ready(&mut self, timeout: Duration) -> Result<bool, String> {
        let _ = timeout;
        Ok(true)
    }
    /// The next filled buffer (its used bytes) and its monotonic time stamp; waits for it.
    fn next(&mut self) -> Result<(&[u8], Duration), String>;
}

/// Opens capture devices by name.
pub trait Devices: Send + Sync {
    fn open(&self, name: &str) -> Result<Box<dyn Camera>, String>;
}

/// The kernel's Video4Linux devices.
pub struct V4lDevices;

struct V4lCamera {
    dev: Device,
    stream: Option<MmapStream<'static>>,
    /// The first `next` has queued the buffers and started the stream: before it, there is
    /// nothing to poll.
    streaming: bool,
}

impl Devices for V4lDevices {
    fn open(&self, name: &str) -> Result<Box<dyn Camera>, String> {
        let node = resolve(name).map_err(|e| e.to_string())?;
        let dev = Device::with_path(&node).map_err(|e| format!("cannot open: {e}"))?;
        Ok(Box::new(V4lCamera {
            dev,
            stream: None,
            streaming: false,
        }))
    }
}

impl Camera for V4lCamera {
    fn set_format(&mut self, want: CaptureFormat) -> Result<CaptureFormat, String> {
        let f = Format::new(want.width, want.height, FourCC::new(&want.fourcc));
        let got = self
            .dev
            .set_format(&f)
            .map_err(|e| format!("cannot set the format: {e}"))?;
        Ok(CaptureFormat {
            width: got.width,
            height: got.height,
            fourcc: got.fourcc.repr,
            stride: got.stride,
        })
    }

    fn set_rate(&mut self, fps: u32) -> Result<f64, String> {
        let p = self
            .dev
            .set_params(&Parameters::with_fps(fps))
            .map_err(|e| format!("cannot set {fps} fps: {e}"))?;
        Ok(p.interval.denominator as f64 / p.interval.numerator.max(1) as f64)
    }

    fn start(&mut self) -> Result<(), String> {
        let mut s = MmapStream::with_buffers(&self.dev, Type::VideoCapture, BUFFERS)
            .map_err(|e| format!("cannot start streaming: {e}"))?;
        s.set_timeout(READ_TIMEOUT);
        self.stream = Some(s);
        Ok(())
    }

    fn ready(&mut self, timeout: Duration) -> Result<bool, String> {
        let Some(s) = self.stream.as_ref().filter(|_| self.streaming) else {
            return Ok(true);
        };
        let ms = (timeout.as_millis() as i32).max(1);
        match s.handle().poll(libc::POLLIN, ms) {
            Ok(0) => Ok(false),
            Ok(_) => Ok(true),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => Ok(false),
            Err(e) => Err(e.to_string()),
        }
    }

    fn next(&mut self) -> Result<(&[u8], Duration), String> {
        let s = self.stream.as_mut().ok_or("not streaming")?;
        self.streaming = true;
        let (buf, meta) = s.next().map_err(|e| e.to_string())?;
        let used = (meta.bytesused as usize).min(buf.len());
        Ok((&buf[..used], Duration::from(meta.timestamp)))
    }
}

fn fourcc_text(c: [u8; 4]) -> String {
    String::from_utf8_lossy(&c).into_owned()
}

/// A camera's read: `Err` fails the camera; `Ok(None)` when stopped while waiting; `Ok(Some(Err))`
/// for a buffer that does not convert, skipped without failing the camera; else the buffer's
/// monotonic stamp and what it holds.
type Buffer<T> = Result<Option<Result<(Duration, T), CameraError>>, CameraError>;

/// One open, streaming camera.
struct OpenCamera {
    name: String,
    cam: Box<dyn Camera>,
    format: PixelFormat,
    width: u32,
    height: u32,
    stride: usize,
    stop: Arc<AtomicBool>,
}

impl OpenCamera {
    fn open(
        devices: &dyn Devices,
        name: &str,
        format: PixelFormat,
        width: u32,
        height: u32,
        rate: f64,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, CameraError> {
        let refused = |reason: String| CameraError::Device {
            device: name.to_string(),
            reason,
        };
        let mut cam = devices.open(name).map_err(refused)?;
        let want = CaptureFormat {
            width,
            height,
            fourcc: format.fourcc(),
            stride: 0,
        };
        let got = cam.set_format(want).map_err(refused)?;
        let got_format =
            PixelFormat::from_fourcc(&got.fourcc).ok_or_else(|| CameraError::Format {
                device: name.to_string(),
                offered: got.fourcc,
                wanted: want.fourcc,
            })?;
        if (got.width, got.height) != (width, height) {
            return Err(CameraError::Size {
                device: name.to_string(),
                wanted: (width, height),
                got: (got.width, got.height),
            });
        }
        if got_format != format {
            tracing::warn!(
                "{name}: asked for {}, the device gives {}: converting that instead",
                fourcc_text(want.fourcc),
                fourcc_text(got.fourcc)
            );
        }
        let fps = rate.round().max(1.0) as u32;
        match cam.set_rate(fps) {
            Ok(got_fps) if (got_fps - rate).abs() > 0.5 => {
                tracing::warn!("{name}: asked for {rate} fps, the device gives {got_fps:.2}")
            }
            Ok(_) => {}
            Err(e) => tracing::warn!("{name}: {e}"),
        }
        cam.start().map_err(refused)?;
        tracing::info!(
            "{name}: {}x{} {}",
            got.width,
            got.height,
            fourcc_text(got.fourcc)
        );
        Ok(Self {
            name: name.to_string(),
            cam,
            format: got_format,
            width: got.width,
            height: got.height,
            stride: got.stride as usize,
            stop,
        })
    }

    /// What the device said when it refused, naming it.
    fn refused(&self, reason: String) -> CameraError {
        CameraError::Device {
            device: self.name.clone(),
            reason,
        }
    }

    /// Waits for a filled buffer: `false` when stopped while waiting. Waits in slices of
    /// [`STOP_POLL`], so that the stop flag is seen, and fails after [`READ_TIMEOUT`] without a
    /// frame.
    fn wait(&mut self) -> Result<bool, CameraError> {
        let until = std::time::Instant::now() + READ_TIMEOUT;
        loop {
            if self.stop.load(std::sync::atomic::Ordering::Relaxed) {
                return Ok(false);
            }
            let now = std::time::Instant::now();
            if now >= until {
                return Err(CameraError::Timeout {
                    device: self.name.clone(),
                    timeout: READ_TIMEOUT,
                });
            }
            let slice = STOP_POLL.min(until - now);
            if self
                .cam
                .ready(slice)
                .map_err(|reason| self.refused(reason))?
            {
                return Ok(true);
            }
        }
    }

    /// The next buffer with its monotonic stamp: MJPEG as its bytes, for the pipeline's decode
    /// stage; GREY and YUYV converted to grey here, while the driver's buffer is held. `Ok(Err)`
    /// for a buffer that does not convert, skipped without failing the camera; `None` when
    /// stopped while waiting ([`wait`](Self::wait)).
    fn read(&mut self) -> Buffer<Encoded> {
        if !self.wait()? {
            return Ok(None);
        }
        let (format, w, h, stride) = (self.format, self.width, self.height, self.stride);
        let (bytes, stamp) = self.cam.next().map_err(|reason| CameraError::Device {
            device: self.name.clone(),
            reason,
        })?;
        if format == PixelFormat::Mjpeg {
            let camera = self.name.clone();
            let bytes = bytes.to_vec();
            return Ok(Some(Ok((stamp, Encoded::Jpeg { bytes, camera }))));
        }
        let mut g = GrayImage::new(0, 0);
        Ok(Some(
            to_gray(format, bytes, w, h, stride, &mut g)
                .map(|()| (stamp, Encoded::Gray(g)))
                .map_err(|source| CameraError::Convert {
                    device: self.name.clone(),
                    source,
                }),
        ))
    }

    /// [`read`](Self::read) for a side-by-side camera: a GREY or YUYV buffer straight into the
    /// two camera images (each half from its place in the buffer, its rows a buffer row apart);
    /// an MJPEG buffer whole, split by the decode stage.
    fn read_side_by_side(&mut self) -> Buffer<Images> {
        if self.format == PixelFormat::Mjpeg {
            return Ok(self
                .read()?
                .map(|r| r.map(|(t, both)| (t, Images::SideBySide(both)))));
        }
        if !self.wait()? {
            return Ok(None);
        }
        let (format, width, h, stride) = (self.format, self.width, self.height, self.stride);
        let (bytes, stamp) = self.cam.next().map_err(|reason| CameraError::Device {
            device: self.name.clone(),
            reason,
        })?;
        let bpp = if format == PixelFormat::Yuyv { 2 } else { 1 };
        let w = width / 2;
        let stride = if stride == 0 {
            width as usize * bpp
        } else {
            stride
        };
        let right_bytes = bytes.get(w as usize * bpp..).unwrap_or(&[]);
        let (mut l, mut r) = (GrayImage::new(0, 0), GrayImage::new(0, 0));
        Ok(Some(
            to_gray(format, bytes, w, h, stride, &mut l)
                .and_then(|()| to_gray(format, right_bytes, w, h, stride, &mut r))
                .map(|()| (stamp, Images::Pair(Encoded::Gray(l), Encoded::Gray(r))))
                .map_err(|source| CameraError::Convert {
                    device: self.name.clone(),
                    source,
                }),
        ))
    }
}

/// See the module documentation.
pub struct V4l2Source {
    cfg: V4l2Config,
    devices: Arc<dyn Devices>,
    cams: Vec<OpenCamera>,
    pairer: Pairer<Encoded>,
    offset: Arc<dyn TimestampOffset>,
    seq: u64,
    name: String,
    stop: Arc<AtomicBool>,
}

impl V4l2Source {
    /// Opens the configured cameras of the kernel.
    pub fn open(
        cfg: V4l2Config,
        offset: Arc<dyn TimestampOffset>,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, SourceError> {
        Self::open_with(cfg, Arc::new(V4lDevices), offset, stop)
    }

    /// Opens the configured cameras of `devices` (the kernel's, or a test's).
    pub fn open_with(
        cfg: V4l2Config,
        devices: Arc<dyn Devices>,
        offset: Arc<dyn TimestampOffset>,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, SourceError> {
        let name = match &cfg.devices {
            V4l2Devices::Pair { left, right } => format!("v4l2 {left}+{right}"),
            V4l2Devices::SideBySide(d) => format!("v4l2 {d}"),
        };
        let mut s = Self {
            pairer: Pairer::new(cfg.pair_tolerance),
            cfg,
            devices,
            cams: Vec::new(),
            offset,
            seq: 0,
            name,
            stop,
        };
        s.open_cameras()?;
        Ok(s)
    }

    /// Buffers dropped because their partner from the other camera never came.
    pub fn unpaired(&self) -> u64 {
        self.pairer.unpaired
    }

    fn open_cameras(&mut self) -> Result<(), SourceError> {
        self.cams.clear();
        self.pairer.clear();
        let c = &self.cfg;
        let devices = self.devices.as_ref();
        let open = |d: &str, w: u32| {
            OpenCamera::open(
                devices,
                d,
                c.format,
                w,
                c.height,
                c.rate_hz,
                self.stop.clone(),
            )
            .map_err(|e| SourceError::Open {
                source_name: self.name.clone(),
                reason: e.to_string(),
            })
        };
        self.cams = match &c.devices {
            V4l2Devices::Pair { left, right } => vec![open(left, c.width)?, open(right, c.width)?],
            V4l2Devices::SideBySide(d) => vec![open(d, 2 * c.width)?],
        };
        Ok(())
    }

    fn stamp(&self, mono: Duration) -> SystemTime {
        let extra = self.offset.timestamp_offset_ns();
        capture_time(clock_offset(), mono, extra).unwrap_or_else(SystemTime::now)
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
        if self.cams.is_empty() {
            return Err(self.fail("not open".into()));
        }
        if self.cams.len() == 1 {
            let Some(r) = self.cams[0]
                .read_side_by_side()
                .map_err(|e| self.fail(e.to_string()))?
            else {
                return Ok(Next::End);
            };
            self.seq += 1;
            return Ok(match r {
                Ok((stamp, images)) => Next::Encoded(EncodedFrame {
                    seq,
                    capture: self.stamp(stamp),
                    stamp: None,
                    images,
                }),
                Err(e) => Next::Skipped {
                    seq,
                    reason: e.to_string(),
                },
            });
        }
        // Alternate between the cameras until two buffers pair up.
        for k in (0..2).cycle() {
            let Some(r) = self.cams[k].read().map_err(|e| self.fail(e.to_string()))? else {
                return Ok(Next::End);
            };
            match r {
                Ok((time, item)) => {
                    if let Some((l, r)) = self.pairer.push(k, Stamped { time, item }) {
                        self.seq += 1;
                        // The pair's stamp is the earlier exposure.
                        let capture = self.stamp(l.time.min(r.time));
                        return Ok(Next::Encoded(EncodedFrame {
                            seq,
                            capture,
                            stamp: None,
                            images: Images::Pair(l.item, r.item),
                        }));
                    }
                }
                Err(e) => {
                    self.seq += 1;
                    return Ok(Next::Skipped {
                        seq,
                        reason: e.to_string(),
                    });
                }
            }
        }
        unreachable!("the cycle never ends")
    }

    fn reopen(&mut self) -> Result<(), SourceError> {
        self.cams.clear();
        self.open_cameras()
    }
}

/// `gelstereo devices`: every video node, its stable names, driver and card, and its formats
/// with their frame sizes and rates.
pub fn list_devices() -> Result<String, NoDevices> {
    use std::fmt::Write;
    let mut out = String::new();
    let mut nodes = v4l::context::enum_devices();
    nodes.sort_by_key(|n| n.index());
    if nodes.is_empty() {
        return Err(NoDevices);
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
        let t = capture_time(offset, mono, 0).unwrap();
        let now = SystemTime::now();
        let d = now.duration_since(t).unwrap_or_else(|e| e.duration());
        assert!(d < Duration::from_millis(50), "{d:?}");
        assert_eq!(capture_time(offset, Duration::ZERO, 0), None);
        // The configured offset moves the stamp, either way.
        let later = capture_time(offset, mono, 5_000_000).unwrap();
        assert_eq!(later.duration_since(t).unwrap(), Duration::from_millis(5));
        let earlier = capture_time(offset, mono, -5_000_000).unwrap();
        assert_eq!(t.duration_since(earlier).unwrap(), Duration::from_millis(5));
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
        let e = resolve("/dev/v4l/by-id/no-such-camera")
            .unwrap_err()
            .to_string();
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
        let offset = Arc::new(std::sync::atomic::AtomicI64::new(0));
        let e = V4l2Source::open(cfg, offset, Arc::new(AtomicBool::new(false)))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("no-left") && e.contains("cannot open"), "{e}");
    }
}
