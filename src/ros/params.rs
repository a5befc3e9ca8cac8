//! The daemon's configuration as ROS 2 parameters: names, types, descriptors, and the
//! `--params-file` / `-p` overrides applied above the TOML file.
//!
//! **Names.** Every key of the daemon's TOML file is a parameter: the `[ros]` table's keys by
//! their own name (`frame_id`, `image_rate_hz`), the other tables' as `table.key`
//! (`gate.min_markers`, `source.timestamp_offset`), the top-level keys as they are (`sensor`,
//! `calibration_file`, `record`); plus rcl's `use_sim_time`. Only the `[source]` keys of the
//! configured kind exist. `[ros]` `enabled`, `node` and `namespace` are not parameters (the
//! node's name and namespace are `-r __node:=` and `-r __ns:=`).
//!
//! **Precedence**, lowest first: the TOML file (or the embedded default), each
//! `--params-file` in the order given, each `-p` in the order given, then `gelstereo run`'s own
//! flags (`--source`, `--sensor`, `--calibration`, ...). A parameter file lists parameters
//! under `NODE: ros__parameters:` with NODE the node's full name (`/hand/thumb`), its base name
//! (`thumb`) or a wildcard (`/**`, `/hand/*`, `/**/thumb`); nested maps are dotted names. A
//! name that is not a parameter, a value of the wrong type, or a file with nothing for this
//! node is an error naming the file (or `-p`) and the parameter.
//!
//! **Read-only or settable.** [`Spec::settable`] parameters can be changed at run time with
//! `ros2 param set` (image switches and rates, gate thresholds, contact detection, frame ids,
//! service timeout, V4L2 timestamp offset, `use_sim_time`); the rest need a restart and are
//! described as read-only.

use std::path::{Path, PathBuf};

use super::args::{NodeNames, RosArgs};
use crate::pipeline::config::{DaemonConfig, SourceConfig, StartupPolicy};
use crate::source::V4l2Devices;

/// A parameter's type (rcl_interfaces/ParameterType).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Bool,
    Int,
    Double,
    Str,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::Bool => "bool",
            Kind::Int => "integer",
            Kind::Double => "double",
            Kind::Str => "string",
        }
    }
}

/// A parameter value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Bool(bool),
    Int(i64),
    Double(f64),
    Str(String),
}

impl Value {
    pub fn kind(&self) -> Kind {
        match self {
            Value::Bool(_) => Kind::Bool,
            Value::Int(_) => Kind::Int,
            Value::Double(_) => Kind::Double,
            Value::Str(_) => Kind::Str,
        }
    }

    /// This value as a parameter of `kind`: an integer is also a double (`-p image_rate_hz:=5`).
    pub fn coerce(self, kind: Kind) -> Result<Value, String> {
        match (self, kind) {
            (Value::Int(i), Kind::Double) => Ok(Value::Double(i as f64)),
            (v, k) if v.kind() == k => Ok(v),
            (v, k) => Err(format!(
                "expected a {}, got the {} {v}",
                k.name(),
                v.kind().name()
            )),
        }
    }

    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Double(x) => Some(*x),
            Value::Int(i) => Some(*i as f64),
            _ => None,
        }
    }
}

impl std::fmt::Display for Value {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Value::Bool(b) => write!(f, "{b}"),
            Value::Int(i) => write!(f, "{i}"),
            Value::Double(x) => write!(f, "{x}"),
            Value::Str(s) => write!(f, "{s:?}"),
        }
    }
}

/// One parameter's descriptor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Spec {
    pub name: &'static str,
    pub kind: Kind,
    /// Changeable at run time; otherwise read-only (a change needs a restart).
    pub settable: bool,
    pub description: &'static str,
    /// For numbers: the inclusive range of valid values.
    pub range: Option<(f64, f64)>,
}

const fn spec(name: &'static str, kind: Kind, settable: bool, description: &'static str) -> Spec {
    Spec {
        name,
        kind,
        settable,
        description,
        range: None,
    }
}

const fn ranged(
    name: &'static str,
    kind: Kind,
    lo: f64,
    hi: f64,
    description: &'static str,
) -> Spec {
    Spec {
        name,
        kind,
        settable: true,
        description,
        range: Some((lo, hi)),
    }
}

use Kind::{Bool, Double, Int, Str};
// The ranges are the daemon configuration's (pipeline::config), so that a value `ros2 param set`
// accepts at run time is one the configuration file would have accepted.
use crate::limits::MAX_MARKERS;
use crate::pipeline::config::MAX_RESIDUAL_EXCESS;

/// Every parameter but the `source.*` ones; see the module documentation.
pub const SPECS: &[Spec] = &[
    spec("use_sim_time", Bool, true, "stamp messages with the /clock topic's time instead of the system clock"),
    spec("sensor", Str, false, "the sensor: a built-in configuration (tip, palm2, palm1, biotip) or a sensor configuration file"),
    spec("calibration_file", Str, false, "the daemon's calibration file (last good calibration, and where a fresh one is saved)"),
    spec("record", Str, false, "an MCAP file the published messages are recorded to (empty: none)"),
    spec("startup.calibration", Str, false, "start-up calibration policy: self, last_good or nominal"),
    spec("startup.rest_frames", Int, false, "rest frames averaged for a self-calibration"),
    spec("startup.persist", Bool, false, "save a calibration that passes the gate"),
    spec("startup.max_wait_s", Double, false, "how long the start-up waits for a still gel (s)"),
    spec("startup.reference", Str, false, "a calibration file the self-calibration refines (empty: none)"),
    spec("queues.frames", Int, false, "frames between source and processing (the oldest is dropped when full)"),
    spec("queues.clouds", Int, false, "clouds between processing and publishing"),
    ranged("gate.max_reprojection_px", Double, 0.0, 100.0, "quality gate: largest RMS reprojection error of the markers (px)"),
    ranged("gate.max_marker_distance_mm", Double, 0.0, 100.0, "quality gate: largest mean distance between reconstructed and predicted markers (mm)"),
    ranged("gate.min_markers", Int, 0.0, MAX_MARKERS as f64, "quality gate: fewest markers a calibration must use"),
    ranged("gate.bound_margin", Double, 0.0, 0.4999, "quality gate: a parameter this close to a bound (fraction of its interval) is pinned"),
    ranged("gate.max_predicted_error_mm", Double, 0.0, 100.0, "quality gate: largest predicted mean 3D error of a point of the gel from the calibration's uncertainty (mm)"),
    ranged("gate.max_residual_excess", Double, 0.0, MAX_RESIDUAL_EXCESS, "quality gate: the reprojection RMS at most this many times the noise floor"),
    ranged("contact.threshold_mm", Double, 1e-6, 100.0, "a marker displaced more than this from rest is pressed (mm)"),
    ranged("contact.min_markers", Int, 1.0, MAX_MARKERS as f64, "pressed markers that make a contact"),
    spec("frame_id", Str, true, "frame of the point clouds and the left images: the left camera's optical frame"),
    spec("right_frame_id", Str, true, "frame of the right images: the right camera's optical frame"),
    spec("sensor_frame", Str, true, "the sensor's body frame, parent of both optical frames in /tf_static"),
    spec("reliability", Str, false, "QoS reliability of ~/markers: reliable or best_effort"),
    spec("durability", Str, false, "QoS durability of ~/markers: volatile or transient_local"),
    spec("depth", Int, false, "QoS history depth of ~/markers"),
    ranged("service_timeout_s", Double, 0.001, super::MAX_SERVICE_TIMEOUT_S, "how long a service call waits for the pipeline before answering success=false (s)"),
    spec("publish_image_raw", Bool, true, "publish ~/left/image_raw, ~/right/image_raw and their camera_info"),
    ranged("image_rate_hz", Double, 0.0, super::MAX_IMAGE_RATE_HZ, "largest rate of ~/*/image_raw and camera_info (Hz; 0: every frame); frames in between are dropped before any copy"),
    spec("publish_markers_image", Bool, true, "publish ~/markers/image, the overlay of markers and contact"),
    ranged("markers_image_rate_hz", Double, 0.0, super::MAX_IMAGE_RATE_HZ, "largest rate of ~/markers/image (Hz; 0: every frame)"),
];

/// The `source.*` parameters, with the kinds of source each applies to.
pub const SOURCE_SPECS: &[(Spec, &[&str])] = &[
    (
        spec(
            "source.kind",
            Str,
            false,
            "frame source: sim, replay or v4l2",
        ),
        &["sim", "replay", "v4l2"],
    ),
    (
        spec(
            "source.rest_frames",
            Int,
            false,
            "simulated rest frames at the start",
        ),
        &["sim"],
    ),
    (
        spec(
            "source.press_frames",
            Int,
            false,
            "simulated press script frames",
        ),
        &["sim"],
    ),
    (spec("source.seed", Int, false, "simulator seed"), &["sim"]),
    (
        spec(
            "source.noise_sigma",
            Double,
            false,
            "simulated sensor noise (grey levels)",
        ),
        &["sim"],
    ),
    (
        spec(
            "source.perturb",
            Bool,
            false,
            "simulate a sensor drawn inside the calibration bounds",
        ),
        &["sim"],
    ),
    (
        spec(
            "source.rate_hz",
            Double,
            false,
            "frames per second (sim: 0 renders as fast as it can)",
        ),
        &["sim", "v4l2"],
    ),
    (
        spec("source.path", Str, false, "the recording directory"),
        &["replay"],
    ),
    (
        spec("source.pace", Str, false, "realtime or fast"),
        &["replay"],
    ),
    (
        spec("source.loop", Bool, false, "replay in a loop"),
        &["replay"],
    ),
    (
        spec(
            "source.stamps",
            Str,
            false,
            "header stamps of a replay: recorded (the recording's own) or now (when read)",
        ),
        &["replay"],
    ),
    (
        spec("source.left", Str, false, "left camera device"),
        &["v4l2"],
    ),
    (
        spec("source.right", Str, false, "right camera device"),
        &["v4l2"],
    ),
    (
        spec(
            "source.device",
            Str,
            false,
            "one side-by-side camera device",
        ),
        &["v4l2"],
    ),
    (
        spec(
            "source.format",
            Str,
            false,
            "pixel format: mjpeg, yuyv or grey",
        ),
        &["v4l2"],
    ),
    (
        spec("source.width", Int, false, "one camera image's width (px)"),
        &["v4l2"],
    ),
    (
        spec(
            "source.height",
            Int,
            false,
            "one camera image's height (px)",
        ),
        &["v4l2"],
    ),
    (
        spec(
            "source.pair_tolerance_ms",
            Double,
            false,
            "largest capture time difference of a stereo pair (ms)",
        ),
        &["v4l2"],
    ),
    (
        ranged(
            "source.timestamp_offset",
            Int,
            -crate::pipeline::config::MAX_TIMESTAMP_OFFSET_NS,
            crate::pipeline::config::MAX_TIMESTAMP_OFFSET_NS,
            "added to the V4L2 buffer time stamps (ns), as v4l2_camera's timestamp_offset",
        ),
        &["v4l2"],
    ),
];

/// The `[ros]` keys that are parameters by their own name.
const ROS_KEYS: [&str; 11] = [
    "frame_id",
    "right_frame_id",
    "sensor_frame",
    "reliability",
    "durability",
    "depth",
    "service_timeout_s",
    "publish_image_raw",
    "image_rate_hz",
    "publish_markers_image",
    "markers_image_rate_hz",
];

/// Parameters whose values are paths: relative ones given with `-p` or in a parameter file are
/// relative to the working directory (a parameter file is not the daemon's configuration).
const PATHS: [&str; 5] = [
    "sensor",
    "calibration_file",
    "record",
    "startup.reference",
    "source.path",
];

/// The descriptor of `name` for a source of `kind`, if it is a parameter.
pub fn find(name: &str, kind: &str) -> Option<Spec> {
    SPECS.iter().copied().find(|s| s.name == name).or_else(|| {
        SOURCE_SPECS
            .iter()
            .find(|(s, kinds)| s.name == name && kinds.contains(&kind))
            .map(|(s, _)| *s)
    })
}

/// Why `name` is not a parameter here.
fn not_a_parameter(name: &str, kind: &str) -> String {
    match name {
        "enabled" | "ros.enabled" => {
            "not a parameter: the ROS node is turned off with --no-ros or [ros] enabled = false"
                .into()
        }
        "node" | "namespace" | "ros.node" | "ros.namespace" => {
            "not a parameter: the node's name and namespace are -r __node:=NAME and -r __ns:=/NS"
                .into()
        }
        n if n.starts_with("ros.") => format!(
            "no such parameter: [ros] keys are parameters by their own name ({})",
            &n[4..]
        ),
        n if SOURCE_SPECS.iter().any(|(s, _)| s.name == n) => {
            format!("does not apply to source.kind = \"{kind}\"")
        }
        "gate.max_std_fraction" => "no such parameter: the gate no longer judges each \
             parameter's deviation but the predicted reconstruction error \
             (gate.max_predicted_error_mm, mm)"
            .into(),
        n => {
            let near = SPECS
                .iter()
                .map(|s| s.name)
                .chain(SOURCE_SPECS.iter().map(|(s, _)| s.name))
                .map(|c| (edit_distance(n, c), c))
                .min();
            let hint = match near {
                Some((d, c)) if d <= 3 => format!("; did you mean {c}?"),
                _ => String::new(),
            };
            format!(
                "no such parameter{hint} (every key of the daemon configuration is one, as \
                 table.key: `gelstereo run --print-config` lists them; README, \"ROS 2\", \
                 Parameters)"
            )
        }
    }
}

/// Levenshtein distance, for the nearest parameter name of a mistyped one.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diag = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let up = row[j + 1];
            row[j + 1] = (diag + usize::from(ca != cb)).min(row[j] + 1).min(up + 1);
            diag = up;
        }
    }
    row[b.len()]
}

/// The TOML path of a parameter.
fn toml_path(name: &str) -> Vec<&str> {
    if ROS_KEYS.contains(&name) {
        vec!["ros", name]
    } else {
        name.split('.').collect()
    }
}

/// A parameter given on the command line or in a file, where it came from.
#[derive(Clone, Debug, PartialEq)]
pub struct Override {
    pub name: String,
    pub value: Value,
    /// `-p NAME:=VALUE` or `FILE` for messages.
    pub origin: String,
}

/// A bad parameter override: where, which, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{origin}: {}{reason}", parameter(name))]
pub struct ParamError {
    pub origin: String,
    /// Empty for a problem of the whole parameter file (unreadable, not YAML, nothing for this
    /// node), which names no parameter.
    pub name: String,
    pub reason: String,
}

fn parameter(name: &str) -> String {
    if name.is_empty() {
        String::new()
    } else {
        format!("parameter {name}: ")
    }
}

/// Largest parameter file read (bytes): a parameter file is a few kilobytes.
pub const MAX_PARAMS_FILE: u64 = 1 << 20;

/// A YAML scalar as a parameter value (`None` for what has no parameter type).
fn from_yaml(v: &serde_yaml_ng::Value) -> Option<Value> {
    use serde_yaml_ng::Value as Y;
    Some(match v {
        Y::Bool(b) => Value::Bool(*b),
        Y::Number(n) => match n.as_i64() {
            Some(i) => Value::Int(i),
            None => Value::Double(n.as_f64()?),
        },
        Y::String(s) => Value::Str(s.clone()),
        _ => return None,
    })
}

/// Whether a parameter file's node key names this node: its full name, its base name, or a
/// pattern of `/`-separated tokens where `*` is any one token and `**` any number of them.
fn node_key_matches(key: &str, names: &NodeNames) -> bool {
    if key == names.node {
        return true;
    }
    let fqn = names.fully_qualified();
    let want: Vec<&str> = fqn.split('/').filter(|t| !t.is_empty()).collect();
    let pat: Vec<&str> = key.split('/').filter(|t| !t.is_empty()).collect();
    fn m(p: &[&str], w: &[&str]) -> bool {
        match (p.first(), w.first()) {
            (None, None) => true,
            (Some(&"**"), _) => m(&p[1..], w) || (!w.is_empty() && m(p, &w[1..])),
            (Some(&"*"), Some(_)) => m(&p[1..], &w[1..]),
            (Some(a), Some(b)) if a == b => m(&p[1..], &w[1..]),
            _ => false,
        }
    }
    key.starts_with('/') && m(&pat, &want)
}

/// The parameters a `--params-file` gives this node, in file order.
pub fn read_params_file(path: &Path, names: &NodeNames) -> Result<Vec<Override>, ParamError> {
    let origin = path.display().to_string();
    let fail = |reason: String| ParamError {
        origin: origin.clone(),
        name: String::new(),
        reason,
    };
    let meta = std::fs::metadata(path).map_err(|e| fail(format!("cannot read: {e}")))?;
    if meta.len() > MAX_PARAMS_FILE {
        return Err(fail(format!(
            "{} bytes: larger than the {MAX_PARAMS_FILE} bytes a parameter file may have",
            meta.len()
        )));
    }
    let text = std::fs::read_to_string(path).map_err(|e| fail(format!("cannot read: {e}")))?;
    let doc: serde_yaml_ng::Value =
        serde_yaml_ng::from_str(&text).map_err(|e| fail(format!("not YAML: {e}")))?;
    let serde_yaml_ng::Value::Mapping(top) = doc else {
        return Err(fail(
            "expected a map of node names to `ros__parameters:`".into(),
        ));
    };
    let mut out = Vec::new();
    let mut keys = Vec::new();
    let mut matched = false;
    for (k, v) in &top {
        let key = k.as_str().unwrap_or_default().to_string();
        keys.push(key.clone());
        if !node_key_matches(&key, names) {
            continue;
        }
        matched = true;
        let params = v
            .get("ros__parameters")
            .ok_or_else(|| fail(format!("{key}: no `ros__parameters:` map")))?;
        flatten(params, "", &origin, &mut out)?;
    }
    if !matched {
        return Err(fail(format!(
            "nothing for node {} (its keys: {}); use its name, or /** for every node",
            names.fully_qualified(),
            keys.join(", ")
        )));
    }
    Ok(out)
}

fn flatten(
    v: &serde_yaml_ng::Value,
    prefix: &str,
    origin: &str,
    out: &mut Vec<Override>,
) -> Result<(), ParamError> {
    let serde_yaml_ng::Value::Mapping(m) = v else {
        return Err(ParamError {
            origin: origin.into(),
            name: prefix.into(),
            reason: "expected a map of parameter names to values".into(),
        });
    };
    for (k, v) in m {
        let Some(k) = k.as_str() else {
            return Err(ParamError {
                origin: origin.into(),
                name: format!("{prefix}?"),
                reason: "a parameter name must be a string".into(),
            });
        };
        let name = if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        };
        if v.is_mapping() {
            flatten(v, &name, origin, out)?;
            continue;
        }
        let value = from_yaml(v).ok_or_else(|| ParamError {
            origin: origin.into(),
            name: name.clone(),
            reason: "not a bool, integer, double or string (no parameter of gelstereo is a list)"
                .into(),
        })?;
        out.push(Override {
            name,
            value,
            origin: origin.into(),
        });
    }
    Ok(())
}

/// Every override of `args` for this node: the parameter files in order, then `-p` in order.
/// Names are not checked here ([`apply`] does).
pub fn overrides(args: &RosArgs, names: &NodeNames) -> Result<Vec<Override>, ParamError> {
    let mut out = Vec::new();
    for f in &args.params_files {
        out.extend(read_params_file(f, names)?);
    }
    for p in &args.params {
        let origin = format!("-p {}:={}", p.name, p.value);
        if let Some(n) = &p.node {
            if *n != names.node {
                return Err(ParamError {
                    origin,
                    name: p.name.clone(),
                    reason: format!(
                        "the parameter is for node {n:?}, and this process's node is {:?}",
                        names.node
                    ),
                });
            }
        }
        let yaml: serde_yaml_ng::Value =
            serde_yaml_ng::from_str(&p.value).map_err(|e| ParamError {
                origin: origin.clone(),
                name: p.name.clone(),
                reason: format!("the value is not YAML: {e}"),
            })?;
        // An empty value is an empty string, as rcl reads `-p name:=`.
        let value = if p.value.is_empty() {
            Value::Str(String::new())
        } else {
            from_yaml(&yaml).ok_or_else(|| ParamError {
                origin: origin.clone(),
                name: p.name.clone(),
                reason: "not a bool, integer, double or string".into(),
            })?
        };
        out.push(Override {
            name: p.name.clone(),
            value,
            origin,
        });
    }
    Ok(out)
}

/// What applying the overrides leaves for the node itself (not in the TOML file).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NodeOverrides {
    pub use_sim_time: Option<bool>,
}

/// Applies `overs` to the daemon's TOML table (`toml`, as read from its file or empty for the
/// embedded default), checking each name and type. Returns the parameters the TOML file has no
/// key for, and, per TOML key set, where it came from (for the validation's messages).
pub fn apply(
    toml: &mut toml::Table,
    overs: &[Override],
) -> Result<(NodeOverrides, Vec<(String, String)>), ParamError> {
    let mut node = NodeOverrides::default();
    let mut origins = Vec::new();
    for o in overs {
        let err = |reason: String| ParamError {
            origin: o.origin.clone(),
            name: o.name.clone(),
            reason,
        };
        // The kind of source decides which source keys exist; it may be set in the same list.
        let kind = toml
            .get("source")
            .and_then(|s| s.get("kind"))
            .and_then(|k| k.as_str())
            .unwrap_or("sim")
            .to_string();
        let spec = find(&o.name, &kind).ok_or_else(|| err(not_a_parameter(&o.name, &kind)))?;
        let value = o.value.clone().coerce(spec.kind).map_err(err)?;
        if let (Some((lo, hi)), Some(x)) = (spec.range, value.as_f64()) {
            if !(x >= lo && x <= hi) {
                return Err(err(format!("{x} is outside {lo} to {hi}")));
            }
        }
        if o.name == "use_sim_time" {
            node.use_sim_time = matches!(value, Value::Bool(true))
                .then_some(true)
                .or(Some(false));
            continue;
        }
        let t = match value {
            Value::Bool(b) => toml::Value::Boolean(b),
            Value::Int(i) => toml::Value::Integer(i),
            Value::Double(x) => toml::Value::Float(x),
            Value::Str(s) if PATHS.contains(&spec.name) && !s.is_empty() => {
                let p = PathBuf::from(&s);
                let abs = if p.is_absolute() || !s.contains(['/', '.']) {
                    // A built-in sensor name is not a path.
                    p
                } else {
                    std::env::current_dir().map(|d| d.join(&p)).unwrap_or(p)
                };
                toml::Value::String(abs.to_string_lossy().into_owned())
            }
            Value::Str(s) => toml::Value::String(s),
        };
        let path = toml_path(spec.name);
        let (last, tables) = path.split_last().expect("a name has a key");
        let mut at = &mut *toml;
        for t in tables {
            at = at
                .entry(t.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .ok_or_else(|| err(format!("the TOML key `{t}` is not a table")))?;
        }
        // An empty string unsets an optional path (`-p record:=`).
        if matches!(&t, toml::Value::String(s) if s.is_empty()) && PATHS.contains(&spec.name) {
            at.remove(*last);
        } else {
            at.insert(last.to_string(), t);
        }
        origins.push((path.join("."), o.origin.clone()));
    }
    Ok((node, origins))
}

/// One declared parameter and its current value.
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    pub spec: Spec,
    pub value: Value,
}

fn path_text(p: &Path) -> Value {
    Value::Str(p.display().to_string())
}

/// The node's parameters with their values in `cfg`, the frames the node publishes, and
/// `use_sim_time`.
pub fn declared(cfg: &DaemonConfig, frames: &super::Frames, use_sim_time: bool) -> Vec<Param> {
    let r = &cfg.ros;
    let t = cfg.tunables.snapshot();
    let kind = match &cfg.source {
        SourceConfig::Sim(_) => "sim",
        SourceConfig::Replay(_) => "replay",
        SourceConfig::V4l2(_) => "v4l2",
    };
    let mut out = Vec::new();
    let opt_path = |p: &Option<PathBuf>| p.as_deref().map_or(Value::Str(String::new()), path_text);
    for s in SPECS {
        let v = match s.name {
            "use_sim_time" => Value::Bool(use_sim_time),
            "sensor" => path_text(&cfg.sensor.path),
            "calibration_file" => path_text(&cfg.calibration_file),
            "record" => opt_path(&cfg.record),
            "startup.calibration" => Value::Str(
                match cfg.startup {
                    StartupPolicy::SelfCalibrate => "self",
                    StartupPolicy::LastGood => "last_good",
                    StartupPolicy::Nominal => "nominal",
                }
                .into(),
            ),
            "startup.rest_frames" => Value::Int(cfg.startup_rest_frames as i64),
            "startup.persist" => Value::Bool(cfg.persist),
            "startup.max_wait_s" => Value::Double(cfg.startup_max_wait.as_secs_f64()),
            "startup.reference" => opt_path(&cfg.reference.as_ref().map(|r| r.path.clone())),
            "queues.frames" => Value::Int(cfg.frame_queue as i64),
            "queues.clouds" => Value::Int(cfg.cloud_queue as i64),
            "gate.max_reprojection_px" => Value::Double(t.gate.max_reprojection_px),
            "gate.max_marker_distance_mm" => Value::Double(t.gate.max_marker_distance_mm),
            "gate.min_markers" => Value::Int(t.gate.min_markers as i64),
            "gate.bound_margin" => Value::Double(t.gate.bound_margin),
            "gate.max_predicted_error_mm" => Value::Double(t.gate.max_predicted_error_mm),
            "gate.max_residual_excess" => Value::Double(t.gate.max_residual_excess),
            "contact.threshold_mm" => Value::Double(t.contact.threshold_mm),
            "contact.min_markers" => Value::Int(t.contact.min_markers as i64),
            "frame_id" => Value::Str(frames.left.clone()),
            "right_frame_id" => Value::Str(frames.right.clone()),
            "sensor_frame" => Value::Str(frames.sensor.clone()),
            "reliability" => Value::Str(r.reliability.clone()),
            "durability" => Value::Str(r.durability.clone()),
            "depth" => Value::Int(r.depth as i64),
            "service_timeout_s" => Value::Double(r.service_timeout_s),
            "publish_image_raw" => Value::Bool(t.images.raw),
            "image_rate_hz" => Value::Double(t.images.raw_rate_hz),
            "publish_markers_image" => Value::Bool(t.images.overlay),
            "markers_image_rate_hz" => Value::Double(t.images.overlay_rate_hz),
            other => unreachable!("parameter {other} has no value"),
        };
        out.push(Param { spec: *s, value: v });
    }
    for (s, kinds) in SOURCE_SPECS {
        if !kinds.contains(&kind) {
            continue;
        }
        let v = match (&cfg.source, s.name) {
            (_, "source.kind") => Value::Str(kind.into()),
            (SourceConfig::Sim(c), n) => match n {
                "source.rest_frames" => Value::Int(c.rest_frames as i64),
                "source.press_frames" => Value::Int(c.press_frames as i64),
                "source.seed" => Value::Int(c.seed as i64),
                "source.noise_sigma" => Value::Double(c.noise_sigma),
                "source.perturb" => Value::Bool(c.perturb),
                "source.rate_hz" => Value::Double(c.rate_hz.unwrap_or(0.0)),
                _ => continue,
            },
            (SourceConfig::Replay(c), n) => match n {
                "source.path" => path_text(&c.dir),
                "source.pace" => Value::Str(
                    match c.pace {
                        crate::source::replay::Pace::RealTime => "realtime",
                        crate::source::replay::Pace::Fast => "fast",
                    }
                    .into(),
                ),
                "source.loop" => Value::Bool(c.looped),
                "source.stamps" => Value::Str(c.stamps.name().into()),
                _ => continue,
            },
            (SourceConfig::V4l2(v), n) => match n {
                "source.left" | "source.right" | "source.device" => {
                    let d = match (&v.devices, n) {
                        (V4l2Devices::Pair { left, .. }, "source.left") => left.clone(),
                        (V4l2Devices::Pair { right, .. }, "source.right") => right.clone(),
                        (V4l2Devices::SideBySide(d), "source.device") => d.clone(),
                        _ => String::new(),
                    };
                    Value::Str(d)
                }
                "source.format" => Value::Str(v.format.name().into()),
                "source.width" => Value::Int(v.width as i64),
                "source.height" => Value::Int(v.height as i64),
                "source.rate_hz" => Value::Double(v.rate_hz),
                "source.pair_tolerance_ms" => Value::Double(v.pair_tolerance.as_secs_f64() * 1e3),
                "source.timestamp_offset" => Value::Int(t.timestamp_offset_ns),
                _ => continue,
            },
        };
        out.push(Param { spec: *s, value: v });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::RosConfig;

    fn names(ns: &str, node: &str) -> NodeNames {
        NodeNames {
            node: node.into(),
            namespace: ns.into(),
        }
    }

    fn args(s: &str) -> RosArgs {
        let v: Vec<String> = s.split_whitespace().map(String::from).collect();
        RosArgs::parse(&v).unwrap()
    }

    #[test]
    fn node_keys_match_names_and_wildcards() {
        let n = names("/hand", "thumb");
        for k in [
            "/**",
            "/hand/thumb",
            "thumb",
            "/hand/*",
            "/**/thumb",
            "/*/thumb",
        ] {
            assert!(node_key_matches(k, &n), "{k}");
        }
        for k in ["/hand", "/other/thumb", "index", "/*", "/hand/thumb/x"] {
            assert!(!node_key_matches(k, &n), "{k}");
        }
    }

    #[test]
    fn params_files_then_p_override_the_toml_in_order() {
        let dir = std::env::temp_dir().join(format!("gelstereo-params-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("p.yaml");
        std::fs::write(
            &f,
            "/**:\n  ros__parameters:\n    image_rate_hz: 2.5\n    gate:\n      min_markers: 40\n\
             other_node:\n  ros__parameters:\n    image_rate_hz: 99\n",
        )
        .unwrap();
        let n = names("/", "gelstereo");
        let a = args(&format!(
            "--ros-args --params-file {} -p image_rate_hz:=5 -p use_sim_time:=true -p frame_id:=left",
            f.display()
        ));
        let o = overrides(&a, &n).unwrap();
        assert_eq!(o.len(), 5);
        let mut t: toml::Table = toml::from_str("[ros]\nimage_rate_hz = 1.0\n").unwrap();
        let (node, origins) = apply(&mut t, &o).unwrap();
        assert_eq!(node.use_sim_time, Some(true));
        assert_eq!(t["ros"]["image_rate_hz"].as_float(), Some(5.0));
        assert_eq!(t["gate"]["min_markers"].as_integer(), Some(40));
        assert_eq!(t["ros"]["frame_id"].as_str(), Some("left"));
        assert!(origins
            .iter()
            .any(|(k, o)| k == "gate.min_markers" && o.ends_with("p.yaml")));

        // Unknown names, wrong types, other nodes' files and source keys of another kind are
        // errors naming the parameter and where it came from.
        let bad = |s: &str| {
            let o = overrides(&args(s), &n).and_then(|o| apply(&mut toml::Table::new(), &o));
            o.unwrap_err()
        };
        let e = bad("--ros-args -p image_rate:=5");
        assert!(
            e.to_string().contains("-p image_rate:=5")
                && e.reason.contains("no such")
                && e.reason.contains("did you mean image_rate_hz?"),
            "{e}"
        );
        let e = bad("--ros-args -p zzz:=5");
        assert!(
            !e.reason.contains("did you mean") && e.reason.contains("--print-config"),
            "{e}"
        );
        let e = bad("--ros-args -p gate.max_std_fraction:=0.3");
        assert!(e.reason.contains("gate.max_predicted_error_mm"), "{e}");
        let e = bad("--ros-args -p depth:=deep");
        assert!(
            e.reason.contains("expected a integer") || e.reason.contains("integer"),
            "{e}"
        );
        let e = bad("--ros-args -p source.device:=/dev/video0");
        assert!(e.reason.contains("does not apply"), "{e}");
        let e = bad("--ros-args -p node:=x");
        assert!(e.reason.contains("__node"), "{e}");
        let e = bad("--ros-args -p gate.bound_margin:=0.7");
        assert!(e.reason.contains("outside"), "{e}");
        std::fs::write(&f, "other:\n  ros__parameters:\n    depth: 3\n").unwrap();
        let e = bad(&format!("--ros-args --params-file {}", f.display()));
        assert!(e.reason.contains("nothing for node /gelstereo"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
        // The kind set by a parameter decides which source keys exist.
        let mut t = toml::Table::new();
        let o = overrides(
            &args("--ros-args -p source.kind:=v4l2 -p source.device:=/dev/video0"),
            &n,
        )
        .unwrap();
        apply(&mut t, &o).unwrap();
        assert_eq!(t["source"]["device"].as_str(), Some("/dev/video0"));
        let _ = RosConfig::default();
    }
}
