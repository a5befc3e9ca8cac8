//! Video4Linux cameras (cargo feature `v4l2`): two devices paired by buffer timestamp within a
//! tolerance, or one side-by-side device; MJPEG (its buffers decoded by the pipeline's decode
//! stage, from their luma plane), YUYV or GREY (converted here); the size and rate asked for are
//! read back from the device and a difference is warned about. Devices are named by path
//! (`/dev/video0`) or stable link (`/dev/v4l/by-id/...`). A read error fails the source; the
//! pipeline reopens it with backoff.
//!
//! Buffer timestamps are the driver's monotonic clock; they are mapped to the system clock with
//! one offset taken at open, so every frame keeps the time it was exposed, not when we read it.

use super::convert::{to_gray, Pairer, PixelFormat, Stamped};
use super::{Encoded, EncodedFrame, Images, Next, Source, SourceError};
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
}

impl Camera {
    fn open(
        name: &str,
        format: PixelFormat,
        width: u32,
        height: u32,
        rate: f64,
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
        })
    }

    /// The next buffer with its monotonic stamp: MJPEG as its bytes, for the pipeline's decode
    /// stage; GREY and YUYV converted to grey here, while the driver's buffer is held. `Ok(Err)`
    /// for a buffer that does not convert, skipped without failing the camera.
    fn read(&mut self) -> Result<Result<(Duration, Encoded), String>, String> {
        let (buf, meta) = self
            .stream
            .next()
            .map_err(|e| format!("{}: {e}", self.name))?;
        let stamp = Duration::from(meta.timestamp);
        let bytes = &buf[..(meta.bytesused as usize).min(buf.len())];
        if self.format == PixelFormat::Mjpeg {
            let camera = self.name.clone();
            let bytes = bytes.to_vec();
            return Ok(Ok((stamp, Encoded::Jpeg { bytes, camera })));
        }
        let mut g = GrayImage::new(0, 0);
        Ok(to_gray(
            self.format,
            bytes,
            self.width,
            self.height,
            self.stride,
            &mut g,
        )
        .map(|()| (stamp, Encoded::Gray(g)))
        .map_err(|e| format!("{}: {e}", self.name)))
    }

    /// [`read`](Self::read) for a side-by-side camera: a GREY or YUYV buffer straight into the
    /// two camera images (each half from its place in the buffer, its rows a buffer row apart).
    fn read_side_by_side(&mut self) -> Result<Result<(Duration, Images), String>, String> {
        if self.format == PixelFormat::Mjpeg {
            return Ok(self.read()?.map(|(t, both)| (t, Images::SideBySide(both))));
        }
        let (buf, meta) = self
            .stream
            .next()
            .map_err(|e| format!("{}: {e}", self.name))?;
        let stamp = Duration::from(meta.timestamp);
        let bytes = &buf[..(meta.bytesused as usize).min(buf.len())];
        let bpp = if self.format == PixelFormat::Yuyv {
            2
        } else {
            1
        };
        let (w, h) = (self.width / 2, self.height);
        let stride = if self.stride == 0 {
            self.width as usize * bpp
        } else {
            self.stride
        };
        let right_bytes = bytes.get(w as usize * bpp..).unwrap_or(&[]);
        let (mut l, mut r) = (GrayImage::new(0, 0), GrayImage::new(0, 0));
        Ok(to_gray(self.format, bytes, w, h, stride, &mut l)
            .and_then(|()| to_gray(self.format, right_bytes, w, h, stride, &mut r))
            .map(|()| (stamp, Images::Pair(Encoded::Gray(l), Encoded::Gray(r))))
            .map_err(|e| format!("{}: {e}", self.name)))
    }
}

/// See the module documentation.
pub struct V4l2Source {
    cfg: V4l2Config,
    cams: Vec<Camera>,
    pairer: Pairer<Encoded>,
    offset: Duration,
    seq: u64,
    name: String,
    _stop: Arc<AtomicBool>,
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
            _stop: stop,
        };
        s.open_cameras()?;
        Ok(s)
    }

    fn open_cameras(&mut self) -> Result<(), SourceError> {
        self.cams.clear();
        self.pairer.clear();
        let c = &self.cfg;
        let open = |d: &str, w: u32| {
            Camera::open(d, c.format, w, c.height, c.rate_hz).map_err(|reason| SourceError::Open {
                source_name: self.name.clone(),
                reason,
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
            let r = self.cams[0].read_side_by_side().map_err(|e| self.fail(e))?;
            self.seq += 1;
            return Ok(match r {
                Ok((stamp, images)) => Next::Encoded(EncodedFrame {
                    seq,
                    capture: self.stamp(stamp),
                    images,
                }),
                Err(reason) => Next::Skipped { seq, reason },
            });
        }
        // Alternate between the cameras until two buffers pair up.
        for k in (0..2).cycle() {
            match self.cams[k].read().map_err(|e| self.fail(e))? {
                Ok((time, item)) => {
                    if let Some((l, r)) = self.pairer.push(k, Stamped { time, item }) {
                        self.seq += 1;
                        // The pair's stamp is the earlier exposure.
                        let capture = self.stamp(l.time.min(r.time));
                        return Ok(Next::Encoded(EncodedFrame {
                            seq,
                            capture,
                            images: Images::Pair(l.item, r.item),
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
