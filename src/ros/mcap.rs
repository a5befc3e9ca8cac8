//! [`McapRecorder`]: the pipeline's output as ROS 2 messages in an MCAP file.
//!
//! The file is what `ros2 bag record -s mcap` would write for the live topics: profile `ros2`,
//! schema encoding `ros2msg` (definitions with their dependencies, [`super::msg::schema`]),
//! message encoding `cdr` (the bytes DDS sends, [`super::msg::encode_cdr`]). Channels carry
//! the live topic names: `<node>/markers`, `/diagnostics` and `/tf_static` (written once at the
//! start so a viewer can place the optical frames). Each channel's metadata holds
//! `offered_qos_profiles` as rosbag2 writes it ([`offered_qos_yaml`]), so that a replay keeps
//! `/tf_static` transient local. Log and publish times are the header stamps of clouds and the
//! wall clock for the rest. Chunks are uncompressed (no C libraries).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use mcap::records::MessageHeader;
use mcap::{WriteOptions, Writer};
use serde::Serialize;

use super::args::NodeNames;
use super::msg::{encode_cdr, schema, DiagnosticArray, PointCloud2, TfMessage, Time};
use super::RosConfig;
use crate::geometry::camera::StereoRig;
use crate::pipeline::output::{Health, MarkerCloud, Output, OutputError};

/// The QoS a channel's writer offers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Qos {
    pub reliable: bool,
    pub transient_local: bool,
    pub depth: usize,
}

/// A writer's QoS as rosbag2 stores it in `offered_qos_profiles`: a YAML list of one profile
/// with rmw's numeric policies (history 1 keep last; reliability 1 reliable, 2 best effort;
/// durability 1 transient local, 2 volatile; liveliness 1 automatic) and "infinite" durations,
/// as Humble to Kilted's rosbag2 read them.
pub fn offered_qos_yaml(q: Qos) -> String {
    let inf = "\n    sec: 2147483647\n    nsec: 4294967295";
    format!(
        "- history: 1\n  depth: {}\n  reliability: {}\n  durability: {}\n  deadline:{inf}\n  \
         lifespan:{inf}\n  liveliness: 1\n  liveliness_lease_duration:{inf}\n  \
         avoid_ros_namespace_conventions: false\n",
        q.depth,
        if q.reliable { 1 } else { 2 },
        if q.transient_local { 1 } else { 2 },
    )
}

#[derive(Clone, Copy)]
struct Channel {
    id: u16,
    sequence: u32,
}

/// Indices into [`McapRecorder::channels`].
const MARKERS: usize = 0;
const DIAGNOSTICS: usize = 1;
const TF_STATIC: usize = 2;

/// Records clouds and health snapshots into an MCAP file; see the module documentation.
pub struct McapRecorder {
    path: PathBuf,
    writer: Option<Writer<BufWriter<File>>>,
    frame_id: String,
    status_name: String,
    channels: [Channel; 3],
    messages: u64,
}

impl McapRecorder {
    /// Creates (or replaces) `path` and writes the schemas, channels and `/tf_static`.
    pub fn create(
        path: impl AsRef<Path>,
        cfg: &RosConfig,
        names: &NodeNames,
        rig: &StereoRig,
    ) -> Result<McapRecorder, OutputError> {
        let path = path.as_ref().to_path_buf();
        let err = |reason: String| OutputError {
            output: format!("mcap {}", path.display()),
            reason,
        };
        cfg.check().map_err(|e| err(e.to_string()))?;
        let file = File::create(&path).map_err(|e| err(format!("cannot create: {e}")))?;
        let mut writer = WriteOptions::new()
            .profile("ros2")
            .compression(None)
            .create(BufWriter::new(file))
            .map_err(|e| err(e.to_string()))?;
        let mut channel =
            |topic: &str, type_name: &str, qos: Qos| -> Result<Channel, OutputError> {
                let text =
                    schema(type_name).ok_or_else(|| err(format!("no schema for {type_name}")))?;
                let schema_id = writer
                    .add_schema(type_name, "ros2msg", text.as_bytes())
                    .map_err(|e| err(e.to_string()))?;
                let meta =
                    BTreeMap::from([("offered_qos_profiles".to_string(), offered_qos_yaml(qos))]);
                let id = writer
                    .add_channel(schema_id, topic, "cdr", &meta)
                    .map_err(|e| err(e.to_string()))?;
                Ok(Channel { id, sequence: 0 })
            };
        let markers_qos = Qos {
            reliable: cfg.reliability != "best_effort",
            transient_local: cfg.durability == "transient_local",
            depth: cfg.depth,
        };
        let markers = channel(
            &names.private_name("markers"),
            "sensor_msgs/msg/PointCloud2",
            markers_qos,
        )?;
        let diagnostics = channel(
            "/diagnostics",
            "diagnostic_msgs/msg/DiagnosticArray",
            Qos {
                reliable: true,
                transient_local: false,
                depth: 10,
            },
        )?;
        let tf = channel(
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            Qos {
                reliable: true,
                transient_local: true,
                depth: 1,
            },
        )?;
        let frames = cfg.frames(names);
        let mut rec = McapRecorder {
            path,
            writer: Some(writer),
            frame_id: frames.left.clone(),
            status_name: format!("{}: pipeline", names.fully_qualified()),
            channels: [markers, diagnostics, tf],
            messages: 0,
        };
        let now = SystemTime::now();
        let msg = TfMessage::sensor_frames(rig, &frames.sensor, &frames.left, &frames.right, now);
        rec.write(TF_STATIC, Time::from_system(now), &msg)?;
        Ok(rec)
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    fn error(&self, reason: String) -> OutputError {
        OutputError {
            output: format!("mcap {}", self.path.display()),
            reason,
        }
    }

    fn write<T: Serialize>(
        &mut self,
        channel: usize,
        time: Time,
        msg: &T,
    ) -> Result<(), OutputError> {
        let bytes = encode_cdr(msg).map_err(|e| self.error(format!("CDR encoding: {e}")))?;
        let Some(writer) = self.writer.as_mut() else {
            return Err(self.error("already finished".into()));
        };
        let ch = &mut self.channels[channel];
        let header = MessageHeader {
            channel_id: ch.id,
            sequence: ch.sequence,
            log_time: time.nanos(),
            publish_time: time.nanos(),
        };
        ch.sequence = ch.sequence.wrapping_add(1);
        let r = writer.write_to_known_channel(&header, &bytes);
        r.map_err(|e| self.error(e.to_string()))?;
        self.messages += 1;
        Ok(())
    }
}

impl Output for McapRecorder {
    fn publish_cloud(&mut self, cloud: &MarkerCloud) -> Result<(), OutputError> {
        let msg = PointCloud2::from_markers(cloud, &self.frame_id);
        self.write(MARKERS, msg.header.stamp, &msg)
    }

    fn publish_health(&mut self, health: &Health) -> Result<(), OutputError> {
        let msg = DiagnosticArray::from_health(health, &self.status_name, SystemTime::now());
        self.write(DIAGNOSTICS, msg.header.stamp, &msg)
    }

    /// Writes the summary and footer and flushes the file.
    fn finish(&mut self) -> Result<(), OutputError> {
        let Some(mut w) = self.writer.take() else {
            return Ok(());
        };
        w.finish()
            .map_err(|e| self.error(format!("closing: {e}")))?;
        let mut buf = w.into_inner();
        std::io::Write::flush(&mut buf).map_err(|e| self.error(format!("closing: {e}")))?;
        buf.get_ref()
            .sync_all()
            .map_err(|e| self.error(format!("closing: {e}")))?;
        tracing::info!(
            "mcap: {} messages in {}",
            self.messages,
            self.path.display()
        );
        Ok(())
    }
}

impl Drop for McapRecorder {
    fn drop(&mut self) {
        // The pipeline calls finish(); this keeps an early return from leaving a file without
        // its summary.
        if self.writer.is_some() {
            if let Err(e) = self.finish() {
                tracing::warn!("{e}");
            }
        }
    }
}
