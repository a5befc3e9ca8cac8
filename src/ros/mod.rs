//! ROS 2 output (ros2-client) and MCAP recording of the same messages.
//!
//! - [`RosConfig`] is the `[ros]` table of the daemon configuration;
//! - [`RosArgs`] reads `--ros-args` (names, remaps, parameters, logging, as `ros2 launch`
//!   passes them); [`params`] maps the daemon's configuration to ROS parameters;
//! - [`discovery`] reads `ROS_AUTOMATIC_DISCOVERY_RANGE` and `ROS_LOCALHOST_ONLY`;
//! - [`msg`] owns the ROS wire types, their CDR encoding and `ros2msg` schemas, shared by
//! - `RosNode` (cargo feature `ros`), the live node: `~/markers`, the images, `/diagnostics`,
//!   `/tf_static`, the parameters, `/rosout` (`rosout`) and the `~/recalibrate` and
//!   `~/reset_reference` services, and by
//! - [`McapRecorder`], which writes the same messages into an MCAP file.
//!
//! Inside the library everything is mm in the left camera's optical frame; only here do values
//! become metres, and the frame is named (`frame_id`, by default the left optical frame).

use serde::Deserialize;

pub mod args;
pub mod discovery;
pub mod mcap;
pub mod msg;
#[cfg(feature = "ros")]
pub mod node;
pub mod params;
#[cfg(feature = "ros")]
pub mod rosout;

pub use args::{NodeNames, RosArgs, RosArgsError, Topics};
pub use mcap::McapRecorder;
#[cfg(feature = "ros")]
pub use node::{distribution, domain_id_from_env, RosNode};

/// Why the ROS output could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum RosError {
    /// A bad value in the `[ros]` table.
    #[error("[ros] {key}: {reason}")]
    Config { key: String, reason: String },
    #[error(transparent)]
    Args(#[from] RosArgsError),
    #[error(transparent)]
    Param(#[from] params::ParamError),
    #[error("{0}")]
    Domain(String),
    /// The DDS layer refused (participant, topic, writer or service creation).
    #[error("ROS 2: {0}")]
    Dds(String),
}

/// The `[ros]` table of the daemon configuration.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RosConfig {
    /// Publish to ROS 2 at all (off for offline runs that only record).
    pub enabled: bool,
    /// Node name; `--ros-args -r __node:=...` overrides it.
    pub node: String,
    /// Namespace; `--ros-args -r __ns:=...` overrides it.
    pub namespace: String,
    /// frame_id of the point clouds and left images (default: `<prefix>_left_optical_frame`,
    /// the prefix from the node's namespace and name, [`NodeNames::frame_prefix`]).
    pub frame_id: Option<String>,
    /// The sensor's body frame, parent of the camera optical frames in /tf_static (default
    /// `<prefix>_sensor`).
    pub sensor_frame: Option<String>,
    /// frame_id of the right camera's optical frame (default `<prefix>_right_optical_frame`).
    pub right_frame_id: Option<String>,
    /// QoS reliability of `~/markers`: "reliable" (seen by RViz and by best-effort
    /// subscribers alike) or "best_effort".
    pub reliability: String,
    /// History depth of `~/markers`.
    pub depth: usize,
    /// QoS durability of `~/markers`: "volatile" (what RViz and sensor-data subscribers ask
    /// for) or "transient_local" (late joiners get the last `depth` clouds).
    pub durability: String,
    /// How long a service call waits for the pipeline's answer before answering
    /// `success=false` (s). A recalibration answers when it has finished.
    pub service_timeout_s: f64,
    /// Publish `~/left/image_raw`, `~/right/image_raw` and their `camera_info`.
    pub publish_image_raw: bool,
    /// Largest rate of the raw images (Hz; 0: every frame).
    pub image_rate_hz: f64,
    /// Publish `~/markers/image`, the marker overlay.
    pub publish_markers_image: bool,
    /// Largest rate of the overlay (Hz; 0: every frame).
    pub markers_image_rate_hz: f64,
}

/// The tf frame ids the node publishes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frames {
    pub sensor: String,
    pub left: String,
    pub right: String,
}

/// A tf2 frame id: non-empty, no leading '/', no spaces.
pub fn check_frame_id(v: &str) -> Result<(), String> {
    if v.is_empty() || v.starts_with('/') || v.contains(char::is_whitespace) {
        return Err(format!(
            "{v:?}: a tf2 frame id is non-empty, without a leading '/' or spaces"
        ));
    }
    Ok(())
}

/// Deepest history of `~/markers` (each kept cloud costs a DDS writer's memory).
pub const MAX_DEPTH: usize = 1000;
/// Longest wait for the pipeline's answer to a service call (s).
pub const MAX_SERVICE_TIMEOUT_S: f64 = 3600.0;
/// Largest rate limit of the images (Hz); above any camera's rate it means every frame, as 0 does.
pub const MAX_IMAGE_RATE_HZ: f64 = 1000.0;

impl RosConfig {
    /// Every value outside its range or set of meanings, as (key in the `[ros]` table, reason):
    /// the daemon configuration reports them all with its file.
    pub fn problems(&self) -> Vec<(&'static str, String)> {
        let mut out = Vec::new();
        if !["reliable", "best_effort"].contains(&self.reliability.as_str()) {
            out.push((
                "reliability",
                format!(
                    "{:?}: expected \"reliable\" or \"best_effort\"",
                    self.reliability
                ),
            ));
        }
        if !["volatile", "transient_local"].contains(&self.durability.as_str()) {
            out.push((
                "durability",
                format!(
                    "{:?}: expected \"volatile\" or \"transient_local\"",
                    self.durability
                ),
            ));
        }
        if !(1..=MAX_DEPTH).contains(&self.depth) {
            out.push((
                "depth",
                format!("{}: expected 1 to {MAX_DEPTH}", self.depth),
            ));
        }
        // Also keeps Duration::from_secs_f64 from panicking on a huge or NaN value.
        if !(self.service_timeout_s > 0.0 && self.service_timeout_s <= MAX_SERVICE_TIMEOUT_S) {
            out.push((
                "service_timeout_s",
                format!(
                    "{:?}: expected a number of seconds above 0, at most {MAX_SERVICE_TIMEOUT_S}",
                    self.service_timeout_s
                ),
            ));
        }
        for (key, v) in [
            ("frame_id", &self.frame_id),
            ("sensor_frame", &self.sensor_frame),
            ("right_frame_id", &self.right_frame_id),
        ] {
            if let Some(v) = v {
                if let Err(reason) = check_frame_id(v) {
                    out.push((key, reason));
                }
            }
        }
        for (key, v) in [
            ("image_rate_hz", self.image_rate_hz),
            ("markers_image_rate_hz", self.markers_image_rate_hz),
        ] {
            if !(0.0..=MAX_IMAGE_RATE_HZ).contains(&v) {
                out.push((
                    key,
                    format!("{v}: expected a rate in Hz, 0 (every frame) to {MAX_IMAGE_RATE_HZ}"),
                ));
            }
        }
        out
    }

    /// The first of [`problems`](Self::problems), as an error.
    pub fn check(&self) -> Result<(), RosError> {
        match self.problems().into_iter().next() {
            Some((key, reason)) => Err(RosError::Config {
                key: key.into(),
                reason,
            }),
            None => Ok(()),
        }
    }

    /// The frame ids: the configured ones, else derived from the node's names, so that two
    /// sensors on one host never publish the same frames.
    pub fn frames(&self, names: &NodeNames) -> Frames {
        let p = names.frame_prefix();
        let or =
            |v: &Option<String>, suffix: &str| v.clone().unwrap_or_else(|| format!("{p}_{suffix}"));
        Frames {
            sensor: or(&self.sensor_frame, "sensor"),
            left: or(&self.frame_id, "left_optical_frame"),
            right: or(&self.right_frame_id, "right_optical_frame"),
        }
    }

    /// The QoS of `~/markers`. A reliable writer never waits on a full send window: the frame
    /// is dropped instead, so a slow subscriber cannot stall the pipeline.
    #[cfg(feature = "ros")]
    pub fn markers_qos(&self) -> ros2_client::QosProfile {
        use ros2_client::qos::{Durability, History, WhenFull};
        let q = ros2_client::QosProfile::publisher_default();
        let q = if self.reliability == "best_effort" {
            q.reliability_best_effort()
        } else {
            q.reliability_reliable(WhenFull::Fail)
        };
        let d = if self.durability == "transient_local" {
            Durability::TransientLocal
        } else {
            Durability::Volatile
        };
        q.durability(d)
            .history(History::KeepLast { depth: self.depth })
    }
}

impl Default for RosConfig {
    fn default() -> Self {
        RosConfig {
            enabled: true,
            node: "gelstereo".into(),
            namespace: "/".into(),
            frame_id: None,
            sensor_frame: None,
            right_frame_id: None,
            reliability: "reliable".into(),
            depth: 5,
            durability: "volatile".into(),
            service_timeout_s: 30.0,
            publish_image_raw: true,
            image_rate_hz: 10.0,
            publish_markers_image: true,
            markers_image_rate_hz: 5.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_check_names_the_key() {
        assert!(RosConfig::default().check().is_ok());
        let e = RosConfig {
            reliability: "sometimes".into(),
            ..RosConfig::default()
        }
        .check()
        .unwrap_err();
        assert!(e.to_string().contains("reliability"), "{e}");
        let e = RosConfig {
            frame_id: Some("/left".into()),
            ..RosConfig::default()
        }
        .check()
        .unwrap_err();
        assert!(e.to_string().contains("frame_id"), "{e}");
        assert!(RosConfig {
            depth: 0,
            ..RosConfig::default()
        }
        .check()
        .is_err());
        assert!(RosConfig {
            service_timeout_s: -1.0,
            ..RosConfig::default()
        }
        .check()
        .is_err());
    }
}
