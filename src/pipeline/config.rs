//! The daemon configuration (`gelstereo run --config daemon.toml`, example in
//! `config/daemon.toml`): which sensor, which frame source, where the calibration lives, how
//! start-up calibrates, queue sizes, the calibration quality gate, contact detection, recording
//! and the `[ros]` table. Parsed into [`RawDaemonConfig`] (so the command line can override
//! fields), then validated once into [`DaemonConfig`]; every problem names the file and key.

use super::tunables::{ImageSettings, TunableValues, Tunables};
use crate::config::{ConfigError, InvalidValue, SensorConfig};
use crate::limits::{MAX_IMAGE_SIDE, MAX_MARKERS, MAX_REST_FRAMES, MAX_SCRIPT_FRAMES};
use crate::recording::Recording;
use crate::ros::RosConfig;
use crate::source::convert::PixelFormat;
use crate::source::replay::{Pace, ReplayConfig, Stamps};
use crate::source::sim::SimSourceConfig;
use crate::source::{V4l2Config, V4l2Devices};
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The file as written.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawDaemonConfig {
    /// A built-in sensor name (`tip`, ...) or a sensor configuration file. Default: the
    /// recording's own configuration for a replay, else `tip`.
    pub sensor: Option<String>,
    /// The calibration file (default: see [`default_calibration_path`]).
    pub calibration_file: Option<PathBuf>,
    /// An MCAP file to record the published messages to.
    pub record: Option<PathBuf>,
    #[serde(default)]
    pub source: RawSource,
    #[serde(default)]
    pub startup: RawStartup,
    #[serde(default)]
    pub queues: RawQueues,
    #[serde(default)]
    pub gate: RawGate,
    #[serde(default)]
    pub contact: RawContact,
    #[serde(default)]
    pub ros: RosConfig,
}

/// `[source]`: one table for every kind; which keys apply depends on `kind`.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSource {
    /// `sim` (default), `replay` or `v4l2`.
    pub kind: Option<String>,
    // sim
    pub rest_frames: Option<usize>,
    pub press_frames: Option<usize>,
    pub seed: Option<u64>,
    pub noise_sigma: Option<f64>,
    pub perturb: Option<bool>,
    /// Frames per second (sim, v4l2); 0 renders as fast as possible (sim).
    pub rate_hz: Option<f64>,
    // replay
    pub path: Option<PathBuf>,
    /// `realtime` (default) or `fast`.
    pub pace: Option<String>,
    #[serde(rename = "loop")]
    pub looped: Option<bool>,
    /// `recorded` (the recording's time stamps; default with `pace = "fast"`) or `now` (when
    /// read; default in real time).
    pub stamps: Option<String>,
    // v4l2
    pub left: Option<String>,
    pub right: Option<String>,
    /// One side-by-side device instead of `left` and `right`.
    pub device: Option<String>,
    /// `mjpeg` (default), `yuyv` or `grey`.
    pub format: Option<String>,
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub pair_tolerance_ms: Option<f64>,
    /// Added to every V4L2 buffer time stamp (ns), as v4l2_camera's `timestamp_offset`.
    pub timestamp_offset: Option<i64>,
}

#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawStartup {
    /// `self` (MBSC, then fallbacks; default), `last_good` or `nominal`.
    pub calibration: Option<String>,
    /// Rest frames averaged for a self-calibration.
    pub rest_frames: Option<usize>,
    /// Write a calibration that passes the gate to the calibration file.
    pub persist: Option<bool>,
    /// Seconds to wait for the gel to be still (not in contact) before falling back.
    pub max_wait_s: Option<f64>,
    /// A calibration file the self-calibration refines (anchors to) rather than replaces: one
    /// from pressed boards and many rest frames (`gelstereo calibrate ummr --rest`). Read only.
    pub reference: Option<PathBuf>,
}

#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawQueues {
    pub frames: Option<usize>,
    pub clouds: Option<usize>,
}

#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawGate {
    pub max_reprojection_px: Option<f64>,
    pub max_marker_distance_mm: Option<f64>,
    pub min_markers: Option<usize>,
    pub bound_margin: Option<f64>,
    pub max_predicted_error_mm: Option<f64>,
    pub max_residual_excess: Option<f64>,
    /// Replaced by `max_predicted_error_mm`: refused by name rather than silently ignored.
    pub max_std_fraction: Option<f64>,
}

#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawContact {
    pub threshold_mm: Option<f64>,
    pub min_markers: Option<usize>,
}

/// Which frames the daemon reads: each source's own configuration, from the `[source]` table.
#[derive(Clone, Debug, PartialEq)]
pub enum SourceConfig {
    Sim(SimSourceConfig),
    Replay(ReplayConfig),
    V4l2(V4l2Config),
}

/// How the start-up calibration is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StartupPolicy {
    /// Self-calibrate (MBSC) on the first rest frames; on failure the last good file, then the
    /// nominal values.
    SelfCalibrate,
    /// The last good file, else nominal values.
    LastGood,
    /// The configuration's nominal values.
    Nominal,
}

/// Thresholds a self-calibration must pass to be used and saved.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QualityGate {
    /// RMS reprojection error of the markers (pixels).
    pub max_reprojection_px: f64,
    /// Mean distance between reconstructed and predicted markers (mm).
    pub max_marker_distance_mm: f64,
    /// Markers the calibration must have used.
    pub min_markers: usize,
    /// A parameter closer than this fraction of its bound interval to a bound is pinned.
    pub bound_margin: f64,
    /// The predicted reconstruction error (mm, mean 3D error of a point of the gel from the
    /// calibration's uncertainty) a calibration must stay under to be saved as good.
    pub max_predicted_error_mm: f64,
    /// The reprojection RMS may be at most this many times the noise floor (one frame's
    /// detection noise over the square root of the frames averaged); far above it the model
    /// does not describe the markers.
    pub max_residual_excess: f64,
}

impl Default for QualityGate {
    fn default() -> Self {
        Self {
            max_reprojection_px: 0.3,
            max_marker_distance_mm: 0.1,
            min_markers: 50,
            bound_margin: 0.005,
            max_predicted_error_mm: 0.1,
            max_residual_excess: 50.0,
        }
    }
}

/// When the gel counts as in contact.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContactParams {
    /// Displacement from rest above which a marker is pressed (mm).
    pub threshold_mm: f64,
    /// Pressed markers that make a contact (one noisy marker does not).
    pub min_markers: usize,
}

impl Default for ContactParams {
    fn default() -> Self {
        Self {
            threshold_mm: 0.08,
            min_markers: 3,
        }
    }
}

/// The validated daemon configuration.
#[derive(Clone, Debug)]
pub struct DaemonConfig {
    /// The file it came from (or `<embedded default>`).
    pub path: PathBuf,
    pub sensor: SensorConfig,
    pub source: SourceConfig,
    pub calibration_file: PathBuf,
    pub startup: StartupPolicy,
    pub startup_rest_frames: usize,
    /// How long the start-up waits for still rest frames when the gel is in contact, before
    /// it falls back to the last good calibration or the nominal values.
    pub startup_max_wait: Duration,
    pub persist: bool,
    /// `[startup] reference`: the calibration the self-calibration is anchored to.
    pub reference: Option<StartupReference>,
    pub frame_queue: usize,
    pub cloud_queue: usize,
    pub gate: QualityGate,
    pub contact: ContactParams,
    pub record: Option<PathBuf>,
    pub ros: RosConfig,
    /// What may change while running (ROS parameters); the initial values come from `gate`,
    /// `contact`, `[ros]` and `[source]`, which stay as configured.
    pub tunables: std::sync::Arc<Tunables>,
}

/// A reference calibration, read and checked once at start.
#[derive(Clone, Debug)]
pub struct StartupReference {
    pub path: PathBuf,
    /// The method that made it (`ummr+mbsc`, ...), for the log.
    pub method: String,
    /// Its values: what the daemon falls back to when there is no last good calibration.
    pub values: crate::sensor::Values,
    pub anchor: crate::calibration::mbsc::Anchor,
    /// The calibration error its file predicts (mm), NaN where it does not say.
    pub predicted_error_mm: f64,
}

/// Default rest frames averaged for a self-calibration. More help behind flat layers, where the
/// information limit of MBSC's weak direction falls as 1/frames (BENCHMARKS.md,
/// "Self-calibration"), but a replayed recording and the simulated source must then begin with
/// that many still frames.
pub const STARTUP_REST_FRAMES: usize = 10;
/// Default wait for a still gel at start-up (s): a hand let go of, a gripper opened.
pub const STARTUP_MAX_WAIT_S: f64 = 10.0;
/// Default queue depths: short, so latency stays bounded under overload.
pub const FRAME_QUEUE: usize = 2;
pub const CLOUD_QUEUE: usize = 4;
/// Caps of the daemon's keys (the limits README lists, with [`crate::limits`]'s).
pub const MAX_RATE_HZ: f64 = 1000.0;
pub const MAX_WAIT_S: f64 = 3600.0;
pub const MAX_FRAME_QUEUE: usize = 16;
pub const MAX_CLOUD_QUEUE: usize = 64;
/// `[gate] max_residual_excess`: times the noise floor.
pub const MAX_RESIDUAL_EXCESS: f64 = 10_000.0;
/// Largest `source.timestamp_offset` either way (ns): 1e15 ns is 11.6 days, far beyond any clock
/// offset, and keeps the sum with a time stamp from overflowing.
pub const MAX_TIMESTAMP_OFFSET_NS: f64 = 1e15;
/// Name of the embedded default configuration in messages.
pub const EMBEDDED: &str = "<embedded default>";

/// The sensor a `sensor` value names, or why it names none, as one reason for the `sensor`
/// key: the sensor loader's own errors name a command-line option and their file again, which
/// inside the daemon configuration's message would be nested and repeated.
pub(crate) fn sensor_value(arg: &str) -> Result<SensorConfig, SensorValueError> {
    let path = Path::new(arg);
    if !path.exists() {
        if let Some(c) = SensorConfig::builtin(arg) {
            return Ok(c);
        }
        if !arg.contains(['/', '.']) {
            return Err(SensorValueError::Unknown {
                name: arg.to_string(),
            });
        }
    }
    SensorConfig::load(path).map_err(|e| match e {
        ConfigError::Read { file, source } => SensorValueError::Read { file, source },
        ConfigError::Parse { file, message } => SensorValueError::Parse { file, message },
        ConfigError::Invalid { file, problems } => SensorValueError::Invalid { file, problems },
    })
}

/// Why a `sensor` value names no sensor (`sensor_value`): the sensor loader's errors, each
/// saying its file once.
#[derive(Debug, thiserror::Error)]
pub enum SensorValueError {
    /// Neither a built-in name nor a file.
    #[error(
        "`{name}` is neither a built-in sensor (tip, palm2, palm1, biotip) nor a sensor \
         configuration file"
    )]
    Unknown { name: String },
    #[error("cannot read the sensor configuration {}: {source}", file.display())]
    Read {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the sensor configuration {} is not valid: {message}", file.display())]
    Parse { file: PathBuf, message: String },
    #[error(
        "the sensor configuration {} is invalid: {}",
        file.display(),
        problems
            .iter()
            .map(|p| format!("{}: {}", p.key, p.reason))
            .collect::<Vec<_>>()
            .join("; ")
    )]
    Invalid {
        file: PathBuf,
        problems: Vec<InvalidValue>,
    },
}

/// Where a sensor's calibration lives when the configuration does not say:
/// `$STATE_DIRECTORY/<id>.json` under systemd (`StateDirectory=`), else
/// `$XDG_STATE_HOME/gelstereo/<id>.json`, else `~/.local/state/gelstereo/<id>.json`.
pub fn default_calibration_path(sensor_id: &str) -> PathBuf {
    let file = format!("{sensor_id}.json");
    let var = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty());
    if let Some(d) = var("STATE_DIRECTORY") {
        // systemd passes a colon-separated list when several directories are configured.
        let first = d
            .to_string_lossy()
            .split(':')
            .next()
            .unwrap_or("")
            .to_string();
        return PathBuf::from(first).join(file);
    }
    if let Some(d) = var("XDG_STATE_HOME") {
        return PathBuf::from(d).join("gelstereo").join(file);
    }
    let home = var("HOME").map(PathBuf::from).unwrap_or_else(|| ".".into());
    home.join(".local/state/gelstereo").join(file)
}

impl DaemonConfig {
    /// Reads and validates a daemon configuration file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        Self::validate(RawDaemonConfig::load(path)?, path)
    }

    /// The embedded default: the simulated Tip sensor.
    pub fn embedded() -> Self {
        Self::validate(RawDaemonConfig::default(), Path::new(EMBEDDED))
            .expect("the embedded default is valid (tested)")
    }

    /// Validates a raw configuration; `path` names it in messages and anchors relative paths.
    pub fn validate(raw: RawDaemonConfig, path: &Path) -> Result<Self, ConfigError> {
        Self::validate_with_sensor(raw, path, None)
    }

    /// [`Self::validate`], with the sensor `raw.sensor` names already loaded by the caller (the
    /// CLI's `--sensor`, whose problems are the argument's): it is used as given, not read again.
    pub fn validate_with_sensor(
        raw: RawDaemonConfig,
        path: &Path,
        loaded: Option<SensorConfig>,
    ) -> Result<Self, ConfigError> {
        let mut p = Vec::new();
        let base = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() && path != Path::new(EMBEDDED) => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let rel = |q: &Path| {
            if q.is_absolute() {
                q.to_path_buf()
            } else {
                base.join(q)
            }
        };
        let s = &raw.source;
        let kind = s.kind.as_deref().unwrap_or("sim");
        let range = |p: &mut Vec<InvalidValue>, key: &str, v: Option<f64>, hi: f64, unit: &str| {
            if let Some(x) = v {
                p.extend(InvalidValue::range(key, x, 0.0, hi, unit));
            }
        };
        range(&mut p, "source.rate_hz", s.rate_hz, MAX_RATE_HZ, "Hz");
        range(
            &mut p,
            "source.noise_sigma",
            s.noise_sigma,
            255.0,
            "grey levels",
        );
        range(
            &mut p,
            "source.pair_tolerance_ms",
            s.pair_tolerance_ms,
            1000.0,
            "ms",
        );
        if let Some(t) = s.timestamp_offset {
            p.extend(InvalidValue::range(
                "source.timestamp_offset",
                t as f64,
                -MAX_TIMESTAMP_OFFSET_NS,
                MAX_TIMESTAMP_OFFSET_NS,
                "ns",
            ));
        }
        for (k, v) in [("source.width", s.width), ("source.height", s.height)] {
            if let Some(n) = v {
                p.extend(InvalidValue::count(
                    k,
                    n as usize,
                    1,
                    MAX_IMAGE_SIDE as usize,
                ));
            }
        }
        // A script needs a press (a simulator without one never leaves its rest).
        for (k, v, min) in [
            ("source.rest_frames", s.rest_frames, 0),
            ("source.press_frames", s.press_frames, 1),
        ] {
            if let Some(n) = v {
                p.extend(InvalidValue::count(k, n, min, MAX_SCRIPT_FRAMES));
            }
        }
        let unused = |p: &mut Vec<InvalidValue>, keys: &[(&str, bool)]| {
            for (k, set) in keys {
                if *set {
                    p.push(InvalidValue::new(
                        format!("source.{k}"),
                        format!("does not apply to kind = \"{kind}\""),
                    ));
                }
            }
        };
        let sim_keys = [
            ("rest_frames", s.rest_frames.is_some()),
            ("press_frames", s.press_frames.is_some()),
            ("seed", s.seed.is_some()),
            ("noise_sigma", s.noise_sigma.is_some()),
            ("perturb", s.perturb.is_some()),
        ];
        let replay_keys = [
            ("path", s.path.is_some()),
            ("pace", s.pace.is_some()),
            ("loop", s.looped.is_some()),
            ("stamps", s.stamps.is_some()),
        ];
        let v4l2_keys = [
            ("left", s.left.is_some()),
            ("right", s.right.is_some()),
            ("device", s.device.is_some()),
            ("format", s.format.is_some()),
            ("width", s.width.is_some()),
            ("height", s.height.is_some()),
            ("pair_tolerance_ms", s.pair_tolerance_ms.is_some()),
            ("timestamp_offset", s.timestamp_offset.is_some()),
        ];
        let mut recording_config = None;
        let source = match kind {
            "sim" => {
                unused(&mut p, &replay_keys);
                unused(&mut p, &v4l2_keys);
                let d = SimSourceConfig::default();
                let press = s.press_frames.unwrap_or(d.press_frames);
                Some(SourceConfig::Sim(SimSourceConfig {
                    rest_frames: s.rest_frames.unwrap_or(d.rest_frames),
                    press_frames: press,
                    rate_hz: match s.rate_hz {
                        Some(0.0) => None,
                        Some(x) => Some(x),
                        None => d.rate_hz,
                    },
                    seed: s.seed.unwrap_or(d.seed),
                    noise_sigma: s.noise_sigma.unwrap_or(d.noise_sigma),
                    perturb: s.perturb.unwrap_or(d.perturb),
                }))
            }
            "replay" => {
                unused(&mut p, &sim_keys);
                unused(&mut p, &v4l2_keys);
                if s.rate_hz.is_some() {
                    p.push(InvalidValue::new(
                        "source.rate_hz",
                        "does not apply to kind = \"replay\" (the recording's time stamps set the pace)",
                    ));
                }
                let pace = match s.pace.as_deref() {
                    None | Some("realtime") => Some(Pace::RealTime),
                    Some("fast") => Some(Pace::Fast),
                    Some(x) => {
                        p.push(InvalidValue::new(
                            "source.pace",
                            format!("unknown pace `{x}` (expected realtime or fast)"),
                        ));
                        None
                    }
                };
                let stamps = match (s.stamps.as_deref(), pace) {
                    (None, Some(Pace::Fast)) => Some(Stamps::Recorded),
                    (None, _) => Some(Stamps::Now),
                    (Some(x), _) => match Stamps::from_name(x) {
                        Some(st) => Some(st),
                        None => {
                            p.push(InvalidValue::new(
                                "source.stamps",
                                format!("unknown stamps `{x}` (expected recorded or now)"),
                            ));
                            None
                        }
                    },
                };
                match &s.path {
                    None => {
                        p.push(InvalidValue::new(
                            "source.path",
                            "missing: kind = \"replay\" needs a recording directory",
                        ));
                        None
                    }
                    Some(dir) => {
                        let dir = rel(dir);
                        match Recording::open(&dir) {
                            Ok(r) => recording_config = Some(r.config()),
                            Err(e) => p.push(InvalidValue::new("source.path", e.to_string())),
                        }
                        pace.zip(stamps).map(|(pace, stamps)| {
                            SourceConfig::Replay(ReplayConfig {
                                dir,
                                pace,
                                looped: s.looped.unwrap_or(false),
                                stamps,
                            })
                        })
                    }
                }
            }
            "v4l2" => {
                unused(&mut p, &sim_keys);
                unused(&mut p, &replay_keys);
                let devices = match (&s.left, &s.right, &s.device) {
                    (Some(l), Some(r), None) => Some(V4l2Devices::Pair {
                        left: l.clone(),
                        right: r.clone(),
                    }),
                    (None, None, Some(d)) => Some(V4l2Devices::SideBySide(d.clone())),
                    _ => {
                        p.push(InvalidValue::new(
                            "source",
                            "kind = \"v4l2\" needs either `left` and `right` (two cameras) or \
                             `device` (one side-by-side camera)",
                        ));
                        None
                    }
                };
                let format = match s.format.as_deref() {
                    None => Some(PixelFormat::Mjpeg),
                    Some(f) => match PixelFormat::from_name(f) {
                        Some(x) => Some(x),
                        None => {
                            p.push(InvalidValue::new(
                                "source.format",
                                format!("unknown format `{f}` (expected mjpeg, yuyv or grey)"),
                            ));
                            None
                        }
                    },
                };
                if s.rate_hz == Some(0.0) {
                    p.push(InvalidValue::new(
                        "source.rate_hz",
                        "0 (as fast as possible) is for the simulator; a camera needs its frame \
                         rate, above 0",
                    ));
                }
                match (devices, format) {
                    (Some(devices), Some(format)) => Some(SourceConfig::V4l2(V4l2Config {
                        devices,
                        format,
                        // Size 0 means: the sensor configuration's camera size (below).
                        width: s.width.unwrap_or(0),
                        height: s.height.unwrap_or(0),
                        rate_hz: s.rate_hz.unwrap_or(30.0),
                        // In range (checked above), or the default.
                        pair_tolerance: Duration::from_secs_f64(
                            s.pair_tolerance_ms
                                .filter(|t| (0.0..=1000.0).contains(t))
                                .unwrap_or(8.0)
                                / 1e3,
                        ),
                    })),
                    _ => None,
                }
            }
            other => {
                p.push(InvalidValue::new(
                    "source.kind",
                    format!("unknown source `{other}` (expected sim, replay or v4l2)"),
                ));
                None
            }
        };

        let sensor = match (&raw.sensor, recording_config) {
            (Some(_), _) if loaded.is_some() => loaded,
            (Some(name), _) => {
                let arg = if Path::new(name).exists() || !name.contains(['/', '.']) {
                    name.clone()
                } else {
                    rel(Path::new(name)).to_string_lossy().into_owned()
                };
                match sensor_value(&arg) {
                    Ok(c) => Some(c),
                    Err(reason) => {
                        p.push(InvalidValue::new("sensor", reason.to_string()));
                        None
                    }
                }
            }
            (None, Some(c)) => Some(c),
            (None, None) => SensorConfig::builtin("tip"),
        };

        let startup = match raw.startup.calibration.as_deref() {
            None | Some("self") => StartupPolicy::SelfCalibrate,
            Some("last_good") => StartupPolicy::LastGood,
            Some("nominal") => StartupPolicy::Nominal,
            Some(x) => {
                p.push(InvalidValue::new(
                    "startup.calibration",
                    format!("unknown policy `{x}` (expected self, last_good or nominal)"),
                ));
                StartupPolicy::SelfCalibrate
            }
        };
        let startup_rest_frames = raw.startup.rest_frames.unwrap_or(STARTUP_REST_FRAMES);
        p.extend(InvalidValue::count(
            "startup.rest_frames",
            startup_rest_frames,
            1,
            MAX_REST_FRAMES,
        ));
        let max_wait_s = raw.startup.max_wait_s.unwrap_or(STARTUP_MAX_WAIT_S);
        p.extend(InvalidValue::range(
            "startup.max_wait_s",
            max_wait_s,
            0.0,
            MAX_WAIT_S,
            "s",
        ));
        let (frame_queue, cloud_queue) = (
            raw.queues.frames.unwrap_or(FRAME_QUEUE),
            raw.queues.clouds.unwrap_or(CLOUD_QUEUE),
        );
        // Checked before any queue exists: each slot of the frame queue may hold a whole frame.
        p.extend(InvalidValue::count(
            "queues.frames",
            frame_queue,
            1,
            MAX_FRAME_QUEUE,
        ));
        p.extend(InvalidValue::count(
            "queues.clouds",
            cloud_queue,
            1,
            MAX_CLOUD_QUEUE,
        ));
        let dg = QualityGate::default();
        let g = &raw.gate;
        let gate = QualityGate {
            max_reprojection_px: g.max_reprojection_px.unwrap_or(dg.max_reprojection_px),
            max_marker_distance_mm: g
                .max_marker_distance_mm
                .unwrap_or(dg.max_marker_distance_mm),
            min_markers: g.min_markers.unwrap_or(dg.min_markers),
            bound_margin: g.bound_margin.unwrap_or(dg.bound_margin),
            max_predicted_error_mm: g
                .max_predicted_error_mm
                .unwrap_or(dg.max_predicted_error_mm),
            max_residual_excess: g.max_residual_excess.unwrap_or(dg.max_residual_excess),
        };
        if g.max_std_fraction.is_some() {
            p.push(InvalidValue::new(
                "gate.max_std_fraction",
                "is no longer read: the gate judges the predicted reconstruction error instead \
                 of each parameter's deviation (gate.max_predicted_error_mm, in mm); remove it",
            ));
        }
        for (k, v, hi, unit) in [
            (
                "gate.max_reprojection_px",
                gate.max_reprojection_px,
                100.0,
                "px",
            ),
            (
                "gate.max_marker_distance_mm",
                gate.max_marker_distance_mm,
                100.0,
                "mm",
            ),
            (
                "gate.max_predicted_error_mm",
                gate.max_predicted_error_mm,
                100.0,
                "mm",
            ),
            (
                "gate.max_residual_excess",
                gate.max_residual_excess,
                MAX_RESIDUAL_EXCESS,
                "",
            ),
        ] {
            p.extend(InvalidValue::range(k, v, 0.0, hi, unit));
        }
        if !(gate.bound_margin >= 0.0 && gate.bound_margin < 0.5) {
            p.push(InvalidValue::new(
                "gate.bound_margin",
                format!(
                    "{} is outside 0 to 0.5 (a fraction of the bound interval, below 0.5)",
                    gate.bound_margin
                ),
            ));
        }
        p.extend(InvalidValue::count(
            "gate.min_markers",
            gate.min_markers,
            0,
            MAX_MARKERS,
        ));
        let dc = ContactParams::default();
        let contact = ContactParams {
            threshold_mm: raw.contact.threshold_mm.unwrap_or(dc.threshold_mm),
            min_markers: raw.contact.min_markers.unwrap_or(dc.min_markers),
        };
        p.extend(InvalidValue::positive(
            "contact.threshold_mm",
            contact.threshold_mm,
            100.0,
            "mm",
        ));
        p.extend(InvalidValue::count(
            "contact.min_markers",
            contact.min_markers,
            1,
            MAX_MARKERS,
        ));
        // Checked here, with or without ROS (`--no-ros` today, ROS tomorrow), so that a bad
        // value is a configuration error naming this file, exit code 2.
        for (k, reason) in raw.ros.problems() {
            p.push(InvalidValue::new(format!("ros.{k}"), reason));
        }
        if let Err(crate::ros::RosError::Config { key, reason }) =
            crate::ros::NodeNames::resolve(&raw.ros, &crate::ros::RosArgs::default())
        {
            p.push(InvalidValue::new(key, reason));
        }

        let reference = match (&raw.startup.reference, &sensor) {
            (Some(path), Some(sensor)) => {
                let path = rel(path);
                match crate::calibration::mbsc::Anchor::read(sensor, &path) {
                    Ok((f, anchor)) => Some(StartupReference {
                        path,
                        predicted_error_mm: f.predicted_calibration_mm(),
                        method: f.method,
                        values: f.values,
                        anchor,
                    }),
                    Err(e) => {
                        p.push(InvalidValue::new("startup.reference", e.to_string()));
                        None
                    }
                }
            }
            _ => None,
        };

        match (sensor, source) {
            (Some(sensor), Some(mut source)) if p.is_empty() => {
                if let SourceConfig::V4l2(v) = &mut source {
                    let cam = sensor.rig.left;
                    if v.width == 0 {
                        v.width = cam.width;
                    }
                    if v.height == 0 {
                        v.height = cam.height;
                    }
                }
                let calibration_file = raw
                    .calibration_file
                    .as_deref()
                    .map(rel)
                    .unwrap_or_else(|| default_calibration_path(&sensor.id));
                let tunables = std::sync::Arc::new(Tunables::new(TunableValues {
                    images: ImageSettings {
                        raw: raw.ros.publish_image_raw,
                        raw_rate_hz: raw.ros.image_rate_hz,
                        overlay: raw.ros.publish_markers_image,
                        overlay_rate_hz: raw.ros.markers_image_rate_hz,
                    },
                    gate,
                    contact,
                    timestamp_offset_ns: raw.source.timestamp_offset.unwrap_or(0),
                }));
                Ok(DaemonConfig {
                    tunables,
                    path: path.to_path_buf(),
                    sensor,
                    source,
                    calibration_file,
                    startup,
                    startup_rest_frames,
                    startup_max_wait: Duration::from_secs_f64(max_wait_s),
                    persist: raw.startup.persist.unwrap_or(true),
                    reference,
                    frame_queue,
                    cloud_queue,
                    gate,
                    contact,
                    record: raw.record.as_deref().map(rel),
                    ros: raw.ros,
                })
            }
            _ => Err(ConfigError::Invalid {
                file: path.to_path_buf(),
                problems: p,
            }),
        }
    }
}

impl RawDaemonConfig {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = ConfigError::read_text(path)?;
        Self::from_toml(&text, path)
    }

    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::toml(path, text, &e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<DaemonConfig, ConfigError> {
        DaemonConfig::validate(
            RawDaemonConfig::from_toml(text, Path::new("d.toml"))?,
            Path::new("d.toml"),
        )
    }

    #[test]
    fn the_embedded_default_is_the_simulated_tip() {
        let c = DaemonConfig::embedded();
        assert_eq!(c.sensor.id, "tip-sim-0001");
        assert!(matches!(c.source, SourceConfig::Sim(_)));
        assert_eq!(c.startup, StartupPolicy::SelfCalibrate);
        assert!(c
            .calibration_file
            .to_string_lossy()
            .ends_with("tip-sim-0001.json"));
    }

    #[test]
    fn the_example_file_is_valid_and_states_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/daemon.toml");
        let c = DaemonConfig::load(&path).unwrap();
        let d = DaemonConfig::embedded();
        assert_eq!(c.source, d.source);
        assert_eq!(c.gate, d.gate);
        assert_eq!(c.contact, d.contact);
        assert_eq!(c.ros, d.ros);
        assert_eq!(
            (c.startup, c.startup_rest_frames, c.persist),
            (d.startup, d.startup_rest_frames, d.persist)
        );
        assert_eq!(
            (c.frame_queue, c.cloud_queue),
            (d.frame_queue, d.cloud_queue)
        );
    }

    #[test]
    fn problems_name_their_keys() {
        let e = parse(
            "[source]\nkind = \"replay\"\nseed = 3\n[gate]\nbound_margin = 0.7\n[startup]\ncalibration = \"maybe\"\n",
        )
        .unwrap_err()
        .to_string();
        for want in [
            "d.toml: source.path: missing",
            "d.toml: source.seed: does not apply",
            "d.toml: gate.bound_margin",
            "d.toml: startup.calibration: unknown policy `maybe`",
        ] {
            assert!(e.contains(want), "{want} not in {e}");
        }
        let e = parse("[source]\nkind = \"v4l2\"\nleft = \"/dev/video0\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`left` and `right`"), "{e}");
        let e = parse("[sourc]\n").unwrap_err().to_string();
        assert!(e.contains("d.toml") && e.contains("unknown field"), "{e}");
    }

    #[test]
    fn v4l2_defaults_to_the_sensor_camera_size() {
        let c = parse("[source]\nkind = \"v4l2\"\ndevice = \"/dev/video0\"\nformat = \"yuyv\"\n")
            .unwrap();
        let SourceConfig::V4l2(v) = c.source else {
            panic!("not v4l2")
        };
        assert_eq!((v.width, v.height, v.format), (640, 480, PixelFormat::Yuyv));
    }
}
