//! ROS 2 output (ros2-client) and MCAP recording of the same messages.
//!
//! - [`RosConfig`] is the `[ros]` table of the daemon configuration;
//! - [`RosArgs`] reads `--ros-args` (node name and namespace remaps from `ros2 launch`);
//! - [`msg`] owns the ROS wire types, their CDR encoding and `ros2msg` schemas, shared by
//! - `RosNode` (cargo feature `ros`), the live node: `~/markers`, `/diagnostics`,
//!   `/tf_static`, and the `~/recalibrate` and `~/reset_reference` services, and by
//! - [`McapRecorder`], which writes the same messages into an MCAP file.
//!
//! Inside the library everything is mm in the left camera's optical frame; only here do values
//! become metres, and the frame is named (`frame_id`, by default the left optical frame).

use serde::Deserialize;

pub mod args;
pub mod mcap;
pub mod msg;
#[cfg(feature = "ros")]
pub mod node;

pub use args::{NodeNames, RosArgs, RosArgsError};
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
    /// frame_id of the point clouds (default: the left camera's optical frame).
    pub frame_id: String,
    /// The sensor's body frame, parent of the camera optical frames in /tf_static.
    pub sensor_frame: String,
    /// frame_id of the right camera's optical frame in /tf_static.
    pub right_frame_id: String,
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
}

/// Deepest history of `~/markers` (each kept cloud costs a DDS writer's memory).
pub const MAX_DEPTH: usize = 1000;
/// Longest wait for the pipeline's answer to a service call (s).
pub const MAX_SERVICE_TIMEOUT_S: f64 = 3600.0;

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
            if v.is_empty() || v.starts_with('/') || v.contains(char::is_whitespace) {
                out.push((
                    key,
                    format!("{v:?}: a tf2 frame id is non-empty, without a leading '/' or spaces"),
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
            frame_id: "gelstereo_left_optical_frame".into(),
            sensor_frame: "gelstereo_sensor".into(),
            right_frame_id: "gelstereo_right_optical_frame".into(),
            reliability: "reliable".into(),
            depth: 5,
            durability: "volatile".into(),
            service_timeout_s: 30.0,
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
            frame_id: "/left".into(),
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
