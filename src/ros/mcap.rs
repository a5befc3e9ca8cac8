//! [`McapRecorder`]: the pipeline's output as ROS 2 messages in an MCAP file.
//!
//! The file is what `ros2 bag record -s mcap` would write for the live topics: profile `ros2`,
//! schema encoding `ros2msg` (definitions with their dependencies, [`super::msg::schema`]),
//! message encoding `cdr` (the bytes DDS sends, [`super::msg::encode_cdr`]). Channels carry
//! the live topic names after remapping ([`Topics`]): `~/markers`, `/diagnostics`, `/tf_static`
//! (written once at the start so a viewer can place the optical frames) and, when they are
//! switched on and due, the images with their camera_info and the overlay, at the node's rates
//! ([`ImageMessages`]); a channel is added with its first message, as `ros2 bag` adds a topic
//! when it appears. Each channel's metadata holds `offered_qos_profiles` as rosbag2 writes it
//! ([`offered_qos_yaml`]), so that a replay keeps `/tf_static` transient local. Log and publish
//! times are the header stamps of the messages (the wall clock for diagnostics). Chunks are
//! uncompressed (no C libraries).
//!
//! A thread of its own writes the file, so the pipeline's publishing stage only encodes a cloud
//! (clouds and diagnostics are never dropped: it waits when the writer is behind) and hands
//! images over without copying them (a frame's images are dropped, and counted, while the
//! writer is still busy with earlier ones).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::SystemTime;

use mcap::records::MessageHeader;
use mcap::{WriteOptions, Writer};
use serde::Serialize;

use super::args::{NodeNames, Topics};
use super::msg::{
    encode_cdr, schema, DiagnosticArray, ImageMessages, PointCloud2, TfMessage, Time,
};
use super::{Frames, RosConfig};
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

/// The channels of the file; see the module documentation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Stream {
    Markers,
    Diagnostics,
    TfStatic,
    LeftImage,
    LeftInfo,
    RightImage,
    RightInfo,
    MarkersImage,
}

const STREAMS: usize = 8;

/// What the writer thread is handed.
enum Job {
    /// An encoded message.
    Message {
        stream: Stream,
        time: Time,
        bytes: Vec<u8>,
    },
    /// A frame's images (shared with the cloud, not copied), to encode and write.
    Images {
        cloud: MarkerCloud,
        stamp: SystemTime,
    },
}

/// Jobs waiting for the writer: about a second of clouds at 60 fps plus diagnostics.
const QUEUE: usize = 64;

/// One stream's topic, type and QoS, and its channel id and next sequence once added.
struct StreamSlot {
    topic: String,
    type_name: &'static str,
    qos: Qos,
    channel: Option<(u16, u32)>,
}

/// What the writer thread owns.
struct FileWriter {
    writer: Writer<BufWriter<File>>,
    streams: [StreamSlot; STREAMS],
    frames: Frames,
    rig: StereoRig,
    messages: u64,
}

impl FileWriter {
    fn write(&mut self, stream: Stream, time: Time, bytes: &[u8]) -> Result<(), String> {
        let StreamSlot {
            topic,
            type_name,
            qos,
            channel,
        } = &mut self.streams[stream as usize];
        let (id, sequence) = match channel {
            Some(c) => c,
            None => {
                let text = schema(type_name).ok_or_else(|| format!("no schema for {type_name}"))?;
                let schema_id = self
                    .writer
                    .add_schema(type_name, "ros2msg", text.as_bytes())
                    .map_err(|e| e.to_string())?;
                let meta =
                    BTreeMap::from([("offered_qos_profiles".to_string(), offered_qos_yaml(*qos))]);
                let id = self
                    .writer
                    .add_channel(schema_id, topic, "cdr", &meta)
                    .map_err(|e| e.to_string())?;
                channel.insert((id, 0))
            }
        };
        let header = MessageHeader {
            channel_id: *id,
            sequence: *sequence,
            log_time: time.nanos(),
            publish_time: time.nanos(),
        };
        *sequence = sequence.wrapping_add(1);
        self.writer
            .write_to_known_channel(&header, bytes)
            .map_err(|e| e.to_string())?;
        self.messages += 1;
        Ok(())
    }

    fn encode_and_write<T: Serialize>(
        &mut self,
        stream: Stream,
        time: Time,
        msg: &T,
    ) -> Result<(), String> {
        let bytes = encode_cdr(msg).map_err(|e| format!("CDR encoding: {e}"))?;
        self.write(stream, time, &bytes)
    }

    fn images(&mut self, cloud: &MarkerCloud, stamp: SystemTime) -> Result<(), String> {
        let Some(msgs) = ImageMessages::of(cloud, stamp, &self.frames, &self.rig) else {
            return Ok(());
        };
        let time = Time::from_system(stamp);
        if let Some([(l, li), (r, ri)]) = &msgs.raw {
            self.encode_and_write(Stream::LeftImage, time, l)?;
            self.encode_and_write(Stream::LeftInfo, time, li)?;
            self.encode_and_write(Stream::RightImage, time, r)?;
            self.encode_and_write(Stream::RightInfo, time, ri)?;
        }
        if let Some(o) = &msgs.overlay {
            self.encode_and_write(Stream::MarkersImage, time, o)?;
        }
        Ok(())
    }

    /// Writes the jobs until the recorder hangs up, then the summary and footer; flushes and
    /// syncs. The first error stops the writing and is kept in `failed`.
    fn run(mut self, jobs: Receiver<Job>, failed: &Mutex<Option<String>>) -> Result<u64, String> {
        for job in jobs {
            let r = match job {
                Job::Message {
                    stream,
                    time,
                    bytes,
                } => self.write(stream, time, &bytes),
                Job::Images { cloud, stamp } => self.images(&cloud, stamp),
            };
            if let Err(e) = r {
                *failed.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.clone());
                return Err(e);
            }
        }
        self.writer.finish().map_err(|e| format!("closing: {e}"))?;
        let mut buf = self.writer.into_inner();
        std::io::Write::flush(&mut buf).map_err(|e| format!("closing: {e}"))?;
        buf.get_ref()
            .sync_all()
            .map_err(|e| format!("closing: {e}"))?;
        Ok(self.messages)
    }
}

/// Records the pipeline's output into an MCAP file; see the module documentation.
pub struct McapRecorder {
    path: PathBuf,
    /// The clouds' frame: the node's at start-up (a frame id parameter set later changes the
    /// live topics, not the file, whose `/tf_static` was written at the start).
    frame_id: String,
    status_name: String,
    /// `None` once finished.
    jobs: Option<SyncSender<Job>>,
    writer: Option<JoinHandle<Result<u64, String>>>,
    /// The writer's first error.
    failed: Arc<Mutex<Option<String>>>,
    messages: u64,
    images_dropped: u64,
}

impl McapRecorder {
    /// Creates (or replaces) `path`, writes `/tf_static` and starts the writer thread. `topics`
    /// are the node's (remapped) names.
    pub fn create(
        path: impl AsRef<Path>,
        cfg: &RosConfig,
        names: &NodeNames,
        topics: &Topics,
        rig: &StereoRig,
    ) -> Result<McapRecorder, OutputError> {
        let path = path.as_ref().to_path_buf();
        let err = |reason: String| OutputError {
            output: format!("mcap {}", path.display()),
            reason,
        };
        cfg.check().map_err(|e| err(e.to_string()))?;
        let file = File::create(&path).map_err(|e| err(format!("cannot create: {e}")))?;
        let writer = WriteOptions::new()
            .profile("ros2")
            .compression(None)
            .create(BufWriter::new(file))
            .map_err(|e| err(e.to_string()))?;
        let markers_qos = Qos {
            reliable: cfg.reliability != "best_effort",
            transient_local: cfg.durability == "transient_local",
            depth: cfg.depth,
        };
        // As the node's writers: diagnostics keep 10, /tf_static is tf2's static broadcaster's,
        // the images keep 2.
        let qos = |transient_local, depth| Qos {
            reliable: true,
            transient_local,
            depth,
        };
        let (image, info) = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo");
        let streams = [
            (&topics.markers, "sensor_msgs/msg/PointCloud2", markers_qos),
            (
                &topics.diagnostics,
                "diagnostic_msgs/msg/DiagnosticArray",
                qos(false, 10),
            ),
            (&topics.tf_static, "tf2_msgs/msg/TFMessage", qos(true, 1)),
            (&topics.left_image, image, qos(false, 2)),
            (&topics.left_info, info, qos(false, 2)),
            (&topics.right_image, image, qos(false, 2)),
            (&topics.right_info, info, qos(false, 2)),
            (&topics.markers_image, image, qos(false, 2)),
        ]
        .map(|(t, type_name, qos)| StreamSlot {
            topic: t.clone(),
            type_name,
            qos,
            channel: None,
        });
        let frames = cfg.frames(names);
        let mut fw = FileWriter {
            writer,
            streams,
            frames: frames.clone(),
            rig: *rig,
            messages: 0,
        };
        let now = SystemTime::now();
        let tf = TfMessage::sensor_frames(rig, &frames.sensor, &frames.left, &frames.right, now);
        fw.encode_and_write(Stream::TfStatic, Time::from_system(now), &tf)
            .map_err(err)?;
        let (tx, rx) = sync_channel(QUEUE);
        let failed = Arc::new(Mutex::new(None));
        let f = failed.clone();
        let writer = std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || fw.run(rx, &f))
            .map_err(|e| err(format!("cannot start the writer thread: {e}")))?;
        Ok(McapRecorder {
            path,
            frame_id: frames.left,
            status_name: format!("{}: pipeline", names.fully_qualified()),
            jobs: Some(tx),
            writer: Some(writer),
            failed,
            messages: 0,
            images_dropped: 0,
        })
    }

    /// Messages written, known once the file is finished.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Frames whose images were not recorded because the writer was still busy.
    pub fn images_dropped(&self) -> u64 {
        self.images_dropped
    }

    fn error(&self, reason: String) -> OutputError {
        OutputError {
            output: format!("mcap {}", self.path.display()),
            reason,
        }
    }

    /// The writer's error, if it has stopped on one.
    fn check(&self) -> Result<&SyncSender<Job>, OutputError> {
        if let Some(e) = self
            .failed
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
        {
            return Err(self.error(e));
        }
        self.jobs
            .as_ref()
            .ok_or_else(|| self.error("already finished".into()))
    }

    fn send<T: Serialize>(&self, stream: Stream, time: Time, msg: &T) -> Result<(), OutputError> {
        let bytes = encode_cdr(msg).map_err(|e| self.error(format!("CDR encoding: {e}")))?;
        let job = Job::Message {
            stream,
            time,
            bytes,
        };
        // Waits while the writer is behind: a recording never loses a cloud.
        self.check()?
            .send(job)
            .map_err(|_| self.error("the writer thread stopped".into()))
    }
}

impl Output for McapRecorder {
    fn publish_cloud(&mut self, cloud: &MarkerCloud) -> Result<(), OutputError> {
        let msg = PointCloud2::from_markers(cloud, &self.frame_id);
        self.send(Stream::Markers, msg.header.stamp, &msg)
    }

    fn publish_images(&mut self, cloud: &MarkerCloud) -> Result<(), OutputError> {
        let job = Job::Images {
            cloud: cloud.clone(),
            stamp: cloud.stamp(),
        };
        match self.check()?.try_send(job) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => {
                self.images_dropped += 1;
                Ok(())
            }
            Err(TrySendError::Disconnected(_)) => {
                Err(self.error("the writer thread stopped".into()))
            }
        }
    }

    fn publish_health(&mut self, health: &Health) -> Result<(), OutputError> {
        let msg = DiagnosticArray::from_health(health, &self.status_name, SystemTime::now());
        self.send(Stream::Diagnostics, msg.header.stamp, &msg)
    }

    /// Lets the writer finish the queued messages, then the summary and footer; flushes the file.
    fn finish(&mut self) -> Result<(), OutputError> {
        let Some(tx) = self.jobs.take() else {
            return Ok(());
        };
        drop(tx);
        let r = match self.writer.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err("the writer thread panicked".into()),
            None => Err("no writer thread".into()),
        };
        self.messages = r.map_err(|e| self.error(e))?;
        if self.images_dropped > 0 {
            tracing::warn!(
                "mcap: {} frames' images not recorded: the writer was still busy with earlier \
                 ones",
                self.images_dropped
            );
        }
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
        if self.jobs.is_some() {
            if let Err(e) = self.finish() {
                tracing::warn!("{e}");
            }
        }
    }
}
