//! The live ROS 2 node ([`RosNode`]): publishes the pipeline's output and serves its commands
//! and parameters.
//!
//! Topics (names relative to the node as `~/` is in rcl; every one can be remapped with
//! `-r FROM:=TO`, [`NodeNames::resolve_remaps`]):
//! - `~/markers`, `sensor_msgs/PointCloud2` ([`PointCloud2::from_markers`]), the QoS of
//!   [`super::RosConfig`] (default reliable, volatile, keep last 5: RViz and best-effort sensor-data
//!   subscribers both match a reliable writer);
//! - `~/left/image_raw`, `~/right/image_raw` (`sensor_msgs/Image`, mono8) with
//!   `~/left/camera_info`, `~/right/camera_info` ([`CameraInfo::stereo`]), and
//!   `~/markers/image` (rgb8, [`crate::track::overlay`]), each switched and rate-limited by
//!   parameters; reliable (never waiting), volatile, keep last 2; serialised and sent by a
//!   thread of their own, so the markers never wait for them;
//! - `/diagnostics`, `diagnostic_msgs/DiagnosticArray`, reliable, volatile, keep last 10, status
//!   `"<node's full name>: pipeline"`;
//! - `/tf_static`, `tf2_msgs/TFMessage`, reliable, transient local, keep last 1 (what tf2's
//!   static broadcaster uses, so late listeners get it), sent at start and again when a frame
//!   id parameter changes;
//! - `/rosout` ([`super::rosout`]) and `/parameter_events`.
//!
//! Services (the Enhanced service mapping of rmw_fastrtps on Humble and later):
//! `~/recalibrate` and `~/reset_reference` (`std_srvs/Trigger`) forward a [`Command`] to the
//! pipeline and answer with its [`CommandReply`], or `success=false` after `service_timeout_s`;
//! each call is handled as it comes (a second recalibration is refused by the pipeline while
//! one runs, not queued behind it). The six `rcl_interfaces` parameter services serve
//! [`super::params`]' parameters with their descriptors; settable ones take effect at once.
//!
//! Discovery reaches as far as `ROS_AUTOMATIC_DISCOVERY_RANGE` / `ROS_LOCALHOST_ONLY` say
//! ([`super::discovery`]). With `use_sim_time` the stamps are on the `/clock` topic's clock: a
//! frame captured `d` ago is stamped `clock now - d`.
//!
//! DDS discovery, the services and the parameters run on a thread of their own with a
//! single-threaded tokio runtime, so the node works whether or not the caller runs one, and
//! the pipeline's publishing stage only ever does a non-blocking write.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime};

use ros2_client::parameters::raw as rawp;
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::rcl_interfaces as rcl;
use ros2_client::{
    Context, MessageTypeName, Name, Node, NodeName, NodeOptions, ParameterValue, Publisher,
    QosProfile, Server, ServiceMapping, ServiceTypeName, Subscription, WriteError,
};
use tokio::sync::{mpsc, oneshot};

use super::args::{NodeNames, RosArgs};
use super::discovery::DiscoveryRange;
use super::msg::{
    CameraInfo, Clock, DiagnosticArray, Image, ImageMessages, KeyValue, PointCloud2, TfMessage,
    TriggerRequest, TriggerResponse,
};
use super::params::{self, Param, Value};
use super::{Frames, RosError};
use crate::geometry::camera::StereoRig;
use crate::pipeline::config::DaemonConfig;
use crate::pipeline::output::{Command, CommandReply, Health, MarkerCloud, Output, OutputError};
use crate::pipeline::tunables::Tunables;

impl ros2_client::Message for PointCloud2 {}
impl ros2_client::Message for DiagnosticArray {}
impl ros2_client::Message for TfMessage {}
impl ros2_client::Message for TriggerRequest {}
impl ros2_client::Message for TriggerResponse {}
impl ros2_client::Message for Image {}
impl ros2_client::Message for CameraInfo {}

/// The ROS 2 distribution this build speaks (the `ros-*` cargo feature).
pub fn distribution() -> &'static str {
    ros2_client::COMPILED_ROS_DISTRO.as_str()
}

/// `ROS_DOMAIN_ID` as rcl reads it: unset or empty is domain 0.
pub fn domain_id_from_env() -> Result<u16, RosError> {
    domain_id_from(std::env::var("ROS_DOMAIN_ID").ok().as_deref())
}

/// The largest domain id whose RTPS ports fit in 16 bits (the DDS port mapping).
const MAX_DOMAIN_ID: u16 = 232;

fn domain_id_from(value: Option<&str>) -> Result<u16, RosError> {
    match value.map(str::trim) {
        None | Some("") => Ok(0),
        Some(v) => match v.parse::<u16>() {
            Ok(id) if id <= MAX_DOMAIN_ID => Ok(id),
            _ => Err(RosError::Domain(format!(
                "ROS_DOMAIN_ID={v:?}: expected an integer from 0 to {MAX_DOMAIN_ID}"
            ))),
        },
    }
}

fn dds(what: &str, e: impl std::fmt::Display) -> RosError {
    RosError::Dds(format!("{what}: {e}"))
}

/// The DDS participant for `domain`, its discovery limited to `range`.
fn participant(domain: u16, range: DiscoveryRange) -> Result<Context, RosError> {
    use ros2_client::dds::rustdds::DomainParticipantBuilder;
    use std::net::{IpAddr, Ipv4Addr};
    let b = DomainParticipantBuilder::new(domain);
    let b = match range {
        DiscoveryRange::Subnet => b,
        DiscoveryRange::Localhost => b.with_only_networks([IpAddr::V4(Ipv4Addr::LOCALHOST)]),
        // No interface at all, and no announcements to localhost peers either.
        DiscoveryRange::Off => b
            .with_only_networks(Vec::<IpAddr>::new())
            .same_host_loopback(false),
    };
    let dp = b
        .build()
        .map_err(|e| dds("creating the DDS participant", e))?;
    Context::from_domain_participant(dp).map_err(|e| dds("creating the ROS context", e))
}

/// What the node's threads share: what parameters change.
struct Shared {
    frames: Mutex<Frames>,
    timeout: Mutex<Duration>,
    params: Mutex<Vec<Param>>,
    tunables: Arc<Tunables>,
    use_sim_time: AtomicBool,
    /// The latest `/clock` time (ns since the epoch; 0 before the first message).
    sim_clock_ns: AtomicU64,
    /// A frame id changed: `/tf_static` is to be sent again.
    tf_dirty: AtomicBool,
}

impl Shared {
    /// The `/clock` topic's time now (the epoch before its first message, as rclcpp's).
    fn sim_now(&self) -> SystemTime {
        SystemTime::UNIX_EPOCH + Duration::from_nanos(self.sim_clock_ns.load(Ordering::Relaxed))
    }

    /// Sets a settable parameter (checked like the configuration file), or says why not.
    fn set(&self, name: &str, value: Value) -> Result<(), String> {
        let mut params = self.params.lock().unwrap_or_else(|e| e.into_inner());
        let Some(p) = params.iter_mut().find(|p| p.spec.name == name) else {
            return Err(format!("parameter '{name}' is not declared"));
        };
        if !p.spec.settable {
            return Err(format!(
                "parameter '{name}' is read-only: it takes effect at start-up (set it with -p, \
                 --params-file or the configuration file, and restart)"
            ));
        }
        let value = value.coerce(p.spec.kind)?;
        if let (Some((lo, hi)), Some(x)) = (p.spec.range, value.as_f64()) {
            if !(x >= lo && x <= hi) {
                return Err(format!("{x} is outside {lo} to {hi}"));
            }
        }
        let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
        let b = |v: &Value| matches!(v, Value::Bool(true));
        match (name, &value) {
            ("frame_id" | "right_frame_id" | "sensor_frame", Value::Str(s)) => {
                super::check_frame_id(s)?;
                let mut fr = self.frames.lock().unwrap_or_else(|e| e.into_inner());
                match name {
                    "frame_id" => fr.left = s.clone(),
                    "right_frame_id" => fr.right = s.clone(),
                    _ => fr.sensor = s.clone(),
                }
                self.tf_dirty.store(true, Ordering::Relaxed);
            }
            ("service_timeout_s", v) => {
                *self.timeout.lock().unwrap_or_else(|e| e.into_inner()) =
                    Duration::from_secs_f64(f(v))
            }
            ("use_sim_time", v) => self.use_sim_time.store(b(v), Ordering::Relaxed),
            (n, v) => {
                let (x, on) = (f(v), b(v));
                self.tunables.update(|t| match n {
                    "publish_image_raw" => t.images.raw = on,
                    "image_rate_hz" => t.images.raw_rate_hz = x,
                    "publish_markers_image" => t.images.overlay = on,
                    "markers_image_rate_hz" => t.images.overlay_rate_hz = x,
                    "gate.max_reprojection_px" => t.gate.max_reprojection_px = x,
                    "gate.max_marker_distance_mm" => t.gate.max_marker_distance_mm = x,
                    "gate.min_markers" => t.gate.min_markers = x as usize,
                    "gate.bound_margin" => t.gate.bound_margin = x,
                    "gate.max_predicted_error_mm" => t.gate.max_predicted_error_mm = x,
                    "gate.max_residual_excess" => t.gate.max_residual_excess = x,
                    "contact.threshold_mm" => t.contact.threshold_mm = x,
                    "contact.min_markers" => t.contact.min_markers = x as usize,
                    "source.timestamp_offset" => t.timestamp_offset_ns = x as i64,
                    _ => {}
                });
            }
        }
        tracing::info!("parameter {name} set to {value}");
        p.value = value;
        Ok(())
    }
}

fn to_ros(v: &Value) -> ParameterValue {
    match v {
        Value::Bool(b) => ParameterValue::Boolean(*b),
        Value::Int(i) => ParameterValue::Integer(*i),
        Value::Double(x) => ParameterValue::Double(*x),
        Value::Str(s) => ParameterValue::String(s.clone()),
    }
}

fn from_ros(v: ParameterValue) -> Option<Value> {
    Some(match v {
        ParameterValue::Boolean(b) => Value::Bool(b),
        ParameterValue::Integer(i) => Value::Int(i),
        ParameterValue::Double(x) => Value::Double(x),
        ParameterValue::String(s) => Value::Str(s),
        _ => return None,
    })
}

fn descriptor(p: &Param) -> rawp::ParameterDescriptor {
    use params::Kind;
    let (mut fr, mut ir) = (vec![], vec![]);
    if let Some((lo, hi)) = p.spec.range {
        match p.spec.kind {
            Kind::Int => ir.push(rawp::IntegerRange {
                from_value: lo as i64,
                to_value: hi as i64,
                step: 0,
            }),
            _ => fr.push(rawp::FloatingPointRange {
                from_value: lo,
                to_value: hi,
                step: 0.0,
            }),
        }
    }
    rawp::ParameterDescriptor {
        name: p.spec.name.into(),
        r#type: ParameterValue::to_parameter_type_raw(&to_ros(&p.value)),
        description: p.spec.description.into(),
        additional_constraints: if p.spec.settable {
            String::new()
        } else {
            "takes effect at start-up: set it with -p, --params-file or the configuration file"
                .into()
        },
        read_only: !p.spec.settable,
        dynamic_typing: false,
        floating_point_range: fr,
        integer_range: ir,
    }
}

/// One frame's images, with their stamp and frames, for the image thread.
struct ImageJob {
    cloud: MarkerCloud,
    stamp: SystemTime,
    frames: Frames,
}

/// The image publishers, owned by the image thread.
struct ImagePublishers {
    left: Publisher<Image>,
    right: Publisher<Image>,
    left_info: Publisher<CameraInfo>,
    right_info: Publisher<CameraInfo>,
    overlay: Publisher<Image>,
    rig: StereoRig,
}

impl ImagePublishers {
    fn publish(&self, job: ImageJob) {
        let Some(msgs) = ImageMessages::of(&job.cloud, job.stamp, &job.frames, &self.rig) else {
            return;
        };
        fn send<T>(r: Result<(), WriteError<T>>, what: &str) {
            match r {
                Ok(()) | Err(WriteError::WouldBlock { .. }) => {}
                Err(e) => tracing::debug!("ros: {what}: {e}"),
            }
        }
        if let Some([(l, li), (r, ri)]) = msgs.raw {
            send(self.left.publish(l), "left image");
            send(self.left_info.publish(li), "left camera_info");
            send(self.right.publish(r), "right image");
            send(self.right_info.publish(ri), "right camera_info");
        }
        if let Some(o) = msgs.overlay {
            send(self.overlay.publish(o), "markers image");
        }
    }
}

/// Image jobs waiting for the image thread: one, so a slow subscriber costs images, never
/// latency (a newer frame replaces a waiting one).
const IMAGE_QUEUE: usize = 1;

/// A ROS 2 node publishing the pipeline's output; see the module documentation.
pub struct RosNode {
    names: NodeNames,
    status_name: String,
    shared: Arc<Shared>,
    /// `None` once shut down.
    live: Option<Live>,
    clouds_dropped: u64,
    images_dropped: u64,
    first_cloud: bool,
    sim_time_applied: bool,
}

/// What `RosNode::shutdown` takes apart, in order: the servers (on the spinner's thread), the
/// writers, then the node, whose drop stops the spinner, and last the thread; so every entity is
/// removed while the participant's event loop and the spinner still run.
struct Live {
    markers: Publisher<PointCloud2>,
    diagnostics: Publisher<DiagnosticArray>,
    // Kept so the transient-local sample stays available to late subscribers.
    tf_static: Publisher<TfMessage>,
    rig: StereoRig,
    images: Option<(SyncSender<ImageJob>, JoinHandle<()>)>,
    node: Node,
    stop: oneshot::Sender<()>,
    services_down: std::sync::mpsc::Receiver<()>,
    thread: JoinHandle<()>,
    // The last owner of the DDS participant: the spinner drops its own entities after its
    // reference to the context, which would otherwise stop the participant first.
    context: Context,
}

/// How long shutdown waits for each step on the spinner's thread.
const SHUTDOWN_STEP: Duration = Duration::from_secs(2);

impl RosNode {
    /// Creates the node for the daemon configuration `daemon` in `ROS_DOMAIN_ID`'s domain, with
    /// the names, remaps, parameters and logging of `args`, publishes `/tf_static` and starts
    /// the spinner, the services and the image thread. Commands go to `commands`; the pipeline
    /// owns the receiver.
    pub fn new(
        daemon: &DaemonConfig,
        args: &RosArgs,
        commands: mpsc::Sender<Command>,
    ) -> Result<RosNode, RosError> {
        let cfg = &daemon.ros;
        cfg.check()?;
        let names = NodeNames::resolve(cfg, args)?;
        let topics = names.topics(args)?;
        let node_overrides =
            params::apply(&mut toml::Table::new(), &only_node_params(args, &names)?)?.0;
        let use_sim_time = node_overrides.use_sim_time.unwrap_or(false);
        let domain = domain_id_from_env()?;
        let range = super::discovery::from_env()?;
        let context = participant(domain, range)?;
        let mut node = context
            .new_node(
                NodeName::new(&names.namespace, &names.node).map_err(|e| dds("node name", e))?,
                NodeOptions::new()
                    .enable_rosout(false)
                    .start_parameter_services(false),
            )
            .map_err(|e| dds("creating the node", e))?;
        let spinner = node.spinner().map_err(|e| dds("node spinner", e))?;
        if use_sim_time {
            node.set_parameter("use_sim_time", ParameterValue::Boolean(true))
                .map_err(|e| dds("use_sim_time", e))?;
        }

        let frames = cfg.frames(&names);
        let shared = Arc::new(Shared {
            frames: Mutex::new(frames.clone()),
            timeout: Mutex::new(Duration::from_secs_f64(cfg.service_timeout_s)),
            params: Mutex::new(params::declared(daemon, &frames, use_sim_time)),
            tunables: daemon.tunables.clone(),
            use_sim_time: AtomicBool::new(use_sim_time),
            sim_clock_ns: AtomicU64::new(0),
            tf_dirty: AtomicBool::new(false),
        });

        // `topics` holds fully qualified names: split each into namespace and base name.
        let name = |full: &str| -> Result<Name, RosError> {
            let (ns, base) = full.rsplit_once('/').unwrap_or(("", full));
            let ns = if ns.is_empty() { "/" } else { ns };
            Name::new(ns, base).map_err(|e| dds(full, e))
        };
        let markers_qos = cfg.markers_qos();
        let topic = |node: &mut Node, full: &str, ty: (&str, &str), qos: &QosProfile| {
            node.create_topic(&name(full)?, MessageTypeName::new(ty.0, ty.1), qos)
                .map_err(|e| dds(full, e))
        };
        let t = topic(
            &mut node,
            &topics.markers,
            ("sensor_msgs", "PointCloud2"),
            &markers_qos,
        )?;
        let markers = node
            .create_publisher(&t, None)
            .map_err(|e| dds("~/markers publisher", e))?;

        let diag_qos = QosProfile::publisher_default()
            .reliability_reliable(WhenFull::Fail)
            .durability(Durability::Volatile)
            .history(History::KeepLast { depth: 10 });
        let t = topic(
            &mut node,
            &topics.diagnostics,
            ("diagnostic_msgs", "DiagnosticArray"),
            &diag_qos,
        )?;
        let diagnostics = node
            .create_publisher(&t, None)
            .map_err(|e| dds("/diagnostics publisher", e))?;

        let t = topic(
            &mut node,
            &topics.tf_static,
            ("tf2_msgs", "TFMessage"),
            &tf_static_qos(),
        )?;
        let tf_static = node
            .create_publisher(&t, None)
            .map_err(|e| dds("/tf_static publisher", e))?;
        tf_static
            .publish(TfMessage::sensor_frames(
                &daemon.sensor.rig,
                &frames.sensor,
                &frames.left,
                &frames.right,
                ros_clock(&node),
            ))
            .map_err(|e| dds("/tf_static publish", e))?;

        // Images: reliable for RViz and rqt_image_view, but never waiting; kept short.
        let image_qos = QosProfile::publisher_default()
            .reliability_reliable(WhenFull::Fail)
            .durability(Durability::Volatile)
            .history(History::KeepLast { depth: 2 });
        let mut image_pub = |full: &str| -> Result<Publisher<Image>, RosError> {
            let t = topic(&mut node, full, ("sensor_msgs", "Image"), &image_qos)?;
            node.create_publisher(&t, None).map_err(|e| dds(full, e))
        };
        let (left, right, overlay) = (
            image_pub(&topics.left_image)?,
            image_pub(&topics.right_image)?,
            image_pub(&topics.markers_image)?,
        );
        let mut info_pub = |full: &str| -> Result<Publisher<CameraInfo>, RosError> {
            let t = topic(&mut node, full, ("sensor_msgs", "CameraInfo"), &image_qos)?;
            node.create_publisher(&t, None).map_err(|e| dds(full, e))
        };
        let (left_info, right_info) = (info_pub(&topics.left_info)?, info_pub(&topics.right_info)?);
        let pubs = ImagePublishers {
            left,
            right,
            left_info,
            right_info,
            overlay,
            rig: daemon.sensor.rig,
        };
        let (img_tx, img_rx): (SyncSender<ImageJob>, Receiver<ImageJob>) =
            sync_channel(IMAGE_QUEUE);
        let image_thread = std::thread::Builder::new()
            .name("ros-images".into())
            .spawn(move || {
                for job in img_rx {
                    pubs.publish(job);
                }
            })
            .map_err(|e| dds("starting the image thread", e))?;

        // /rosout, published by our own writer (the node's would log every record again).
        if args.rosout != Some(false) {
            // rcl's rosout QoS: a late rqt_console still gets the last 1000 records of the
            // last 10 s (ros2-client's topic default keeps one).
            let rosout_qos = QosProfile::publisher_default()
                .reliability_reliable(WhenFull::Fail)
                .durability(Durability::TransientLocal)
                .history(History::KeepLast { depth: 1000 })
                .lifespan(Some(Duration::from_secs(10)));
            let rosout = node
                .create_publisher(&context.get_rosout_topic(), Some(rosout_qos))
                .map_err(|e| dds("/rosout publisher", e))?;
            let level = match args.log_level {
                Some(l) if l > super::args::LogLevel::Warn => tracing::Level::ERROR,
                _ => tracing::Level::WARN,
            };
            super::rosout::attach(rosout, names.logger_name(), level)
                .map_err(|e| dds("starting the rosout thread", e))?;
        }

        let param_events = node
            .create_publisher::<rawp::ParameterEvent>(&context.get_parameter_events_topic(), None)
            .map_err(|e| dds("/parameter_events publisher", e))?;

        // rclpy's and rclcpp's default service QoS.
        let srv_qos = QosProfile::publisher_default()
            .reliability_reliable(WhenFull::Wait(Duration::from_millis(100)))
            .durability(Durability::Volatile)
            .history(History::KeepLast { depth: 10 });
        let trigger = ServiceTypeName::new("std_srvs", "Trigger");
        let recalibrate = node
            .create_server(
                ServiceMapping::Enhanced,
                &name(&topics.recalibrate)?,
                &trigger,
                srv_qos.clone(),
                srv_qos.clone(),
            )
            .map_err(|e| dds(&topics.recalibrate, e))?;
        let reset = node
            .create_server(
                ServiceMapping::Enhanced,
                &name(&topics.reset_reference)?,
                &trigger,
                srv_qos.clone(),
                srv_qos.clone(),
            )
            .map_err(|e| dds(&topics.reset_reference, e))?;
        let param_servers = ParamServers::new(&mut node, &names, &srv_qos)?;
        // `/clock` is read here: ros2-client's own reader asks for builtin_interfaces/Time, which
        // no clock publisher offers (rosgraph_msgs/Clock), so its clock would stay at 0. Best
        // effort, as rclcpp's clock subscription: it matches reliable and best-effort clocks.
        let clock_qos = QosProfile::publisher_default()
            .reliability_best_effort()
            .durability(Durability::Volatile)
            .history(History::KeepLast { depth: 1 });
        let t = topic(&mut node, "/clock", ("rosgraph_msgs", "Clock"), &clock_qos)?;
        let clock: Subscription<Clock> = node
            .create_subscription(&t, None)
            .map_err(|e| dds("/clock subscription", e))?;

        let (stop, stopped) = oneshot::channel();
        let (services_down, services_down_rx) = std::sync::mpsc::channel();
        let fqn = names.fully_qualified();
        let sh = shared.clone();
        let thread = std::thread::Builder::new()
            .name("ros-spin".into())
            .spawn(move || {
                let rt = match tokio::runtime::Builder::new_current_thread()
                    .enable_time()
                    .build()
                {
                    Ok(rt) => rt,
                    Err(e) => {
                        tracing::error!("ros: cannot start the spinner's runtime: {e}");
                        return;
                    }
                };
                rt.block_on(async move {
                    let spin = spinner.spin();
                    tokio::pin!(spin);
                    let tasks = vec![
                        tokio::spawn(serve(recalibrate, commands.clone(), sh.clone(), |reply| {
                            Command::Recalibrate { reply }
                        })),
                        tokio::spawn(serve(reset, commands, sh.clone(), |reply| {
                            Command::ResetReference { reply }
                        })),
                    ]
                    .into_iter()
                    .chain(std::iter::once(tokio::spawn(read_clock(clock, sh.clone()))))
                    .chain(param_servers.spawn(sh, param_events, fqn))
                    .collect::<Vec<_>>();
                    // The servers go first, while the spinner and the participant still run;
                    // the spinner then runs until the node is dropped.
                    tokio::select! {
                        r = &mut spin => {
                            if let Err(e) = r {
                                tracing::error!("ros: spinner stopped: {e}");
                            }
                            return;
                        }
                        _ = stopped => {}
                    }
                    for t in &tasks {
                        t.abort();
                    }
                    for t in tasks {
                        let _ = t.await;
                    }
                    let _ = services_down.send(());
                    if let Err(e) = spin.await {
                        tracing::error!("ros: spinner stopped: {e}");
                    }
                });
            })
            .map_err(|e| dds("starting the spinner thread", e))?;

        tracing::info!(
            "ros: node {} ({}, domain {domain}, discovery {}{}): {} every frame, images {} {} \
             {}, services {} and {}",
            names.private(),
            distribution(),
            range.name(),
            if use_sim_time { ", sim time" } else { "" },
            topics.markers,
            topics.left_image,
            topics.right_image,
            topics.markers_image,
            topics.recalibrate,
            topics.reset_reference,
        );
        Ok(RosNode {
            status_name: format!("{}: pipeline", names.fully_qualified()),
            names,
            shared,
            live: Some(Live {
                markers,
                diagnostics,
                tf_static,
                rig: daemon.sensor.rig,
                images: Some((img_tx, image_thread)),
                node,
                stop,
                services_down: services_down_rx,
                thread,
                context,
            }),
            clouds_dropped: 0,
            images_dropped: 0,
            first_cloud: true,
            sim_time_applied: use_sim_time,
        })
    }

    /// The node's resolved name and namespace.
    pub fn names(&self) -> &NodeNames {
        &self.names
    }

    /// The frames the node publishes now.
    pub fn frames(&self) -> Frames {
        self.shared
            .frames
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Clouds not sent because a reliable subscriber's send window was full.
    pub fn clouds_dropped(&self) -> u64 {
        self.clouds_dropped
    }

    /// A ROS time for a frame captured at `capture` (system clock): itself, or with
    /// `use_sim_time` the `/clock` time as long ago as the capture is.
    fn ros_time(&mut self, capture: SystemTime) -> SystemTime {
        let Some(live) = &self.live else {
            return capture;
        };
        let sim = self.shared.use_sim_time.load(Ordering::Relaxed);
        if sim != self.sim_time_applied {
            if let Err(e) = live
                .node
                .set_parameter("use_sim_time", ParameterValue::Boolean(sim))
            {
                tracing::warn!("ros: use_sim_time: {e}");
            }
            self.sim_time_applied = sim;
        }
        if !sim {
            return capture;
        }
        let age = SystemTime::now()
            .duration_since(capture)
            .unwrap_or(Duration::ZERO);
        let now = self.shared.sim_now();
        now.checked_sub(age).unwrap_or(SystemTime::UNIX_EPOCH)
    }

    /// The stamp of a cloud's messages: the source's own (a replay's recorded stamps), else
    /// the capture on the node's clock.
    fn stamp_of(&mut self, cloud: &MarkerCloud) -> SystemTime {
        match cloud.stamp {
            Some(s) => s,
            None => self.ros_time(cloud.capture),
        }
    }

    fn shutdown(&mut self) {
        let Some(mut live) = self.live.take() else {
            return;
        };
        super::rosout::detach();
        if let Some((tx, t)) = live.images.take() {
            drop(tx);
            let _ = t.join();
        }
        let _ = live.stop.send(());
        let _ = live.services_down.recv_timeout(SHUTDOWN_STEP);
        drop((live.markers, live.diagnostics, live.tf_static));
        drop(live.node);
        let deadline = std::time::Instant::now() + SHUTDOWN_STEP;
        while !live.thread.is_finished() && std::time::Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        if live.thread.is_finished() {
            if live.thread.join().is_err() {
                tracing::error!("ros: the spinner thread panicked");
            }
        } else {
            // Never hang a shutdown on DDS: the thread ends with the process.
            tracing::warn!("ros: the spinner did not stop within {SHUTDOWN_STEP:?}");
        }
        drop(live.context);
    }
}

/// The parameter overrides of `args` that the node itself keeps (`use_sim_time`); the others
/// were applied to the configuration already, so only their names matter here.
fn only_node_params(args: &RosArgs, names: &NodeNames) -> Result<Vec<params::Override>, RosError> {
    Ok(params::overrides(args, names)?
        .into_iter()
        .filter(|o| o.name == "use_sim_time")
        .collect())
}

/// Keeps the latest `/clock` time in `sh` until the node stops.
async fn read_clock(clock: Subscription<Clock>, sh: Arc<Shared>) {
    loop {
        match clock.async_take().await {
            Ok((c, _)) => {
                let ns = u64::try_from(c.clock.sec).unwrap_or(0) * 1_000_000_000
                    + u64::from(c.clock.nanosec);
                sh.sim_clock_ns.store(ns, Ordering::Relaxed);
            }
            Err(e) => {
                tracing::debug!("ros: /clock: {e:?}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

/// The node's clock now: the system clock, or with `use_sim_time` the `/clock` topic's.
fn ros_clock(node: &Node) -> SystemTime {
    let ns = node.time_now().to_nanos().max(0) as u64;
    SystemTime::UNIX_EPOCH + Duration::from_nanos(ns)
}

/// `/tf_static`'s QoS: what tf2's static broadcaster uses.
fn tf_static_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::Wait(Duration::from_millis(100)))
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1 })
}

impl Drop for RosNode {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Answers one Trigger service until the node stops. Each call is forwarded as it comes (the
/// pipeline refuses a second recalibration while one runs) and answered within the service
/// timeout, whatever the pipeline does.
async fn serve(
    server: Server<TriggerRequest, TriggerResponse>,
    commands: mpsc::Sender<Command>,
    shared: Arc<Shared>,
    make: fn(oneshot::Sender<CommandReply>) -> Command,
) {
    let (done_tx, mut done_rx) = mpsc::unbounded_channel();
    loop {
        tokio::select! {
            r = server.async_receive_request() => {
                let (id, _req) = match r {
                    Ok(r) => r,
                    Err(e) => {
                        tracing::warn!("ros: bad service request: {e}");
                        continue;
                    }
                };
                let timeout = *shared.timeout.lock().unwrap_or_else(|e| e.into_inner());
                let (commands, done) = (commands.clone(), done_tx.clone());
                tokio::spawn(async move {
                    let reply = ask(&commands, timeout, make).await;
                    let _ = done.send((id, reply));
                });
            }
            Some((id, reply)) = done_rx.recv() => {
                let resp = TriggerResponse {
                    success: reply.success,
                    message: reply.message,
                };
                if let Err(e) = server.async_send_response(id, resp).await {
                    tracing::warn!("ros: cannot send a service response: {e}");
                }
            }
        }
    }
}

async fn ask(
    commands: &mpsc::Sender<Command>,
    timeout: Duration,
    make: fn(oneshot::Sender<CommandReply>) -> Command,
) -> CommandReply {
    let (tx, rx) = oneshot::channel();
    let refused = |message: String| CommandReply {
        success: false,
        message,
    };
    let asked = async {
        if commands.send(make(tx)).await.is_err() {
            return refused("the pipeline is not running".into());
        }
        rx.await
            .unwrap_or_else(|_| refused("the pipeline dropped the request".into()))
    };
    match tokio::time::timeout(timeout, asked).await {
        Ok(r) => r,
        Err(_) => refused(format!(
            "no answer from the pipeline within {:.1} s (service_timeout_s)",
            timeout.as_secs_f64()
        )),
    }
}

/// The six `rcl_interfaces` parameter services of the node.
struct ParamServers {
    list: Server<rcl::ListParametersRequest, rcl::ListParametersResponse>,
    get: Server<rcl::GetParametersRequest, rcl::GetParametersResponse>,
    types: Server<rcl::GetParameterTypesRequest, rcl::GetParameterTypesResponse>,
    set: Server<rcl::SetParametersRequest, rcl::SetParametersResponse>,
    atomically: Server<rcl::SetParametersRequest, rcl::SetParametersAtomicallyResponse>,
    describe: Server<rcl::DescribeParametersRequest, rcl::DescribeParametersResponse>,
}

impl ParamServers {
    fn new(node: &mut Node, names: &NodeNames, qos: &QosProfile) -> Result<Self, RosError> {
        let fqn = names.fully_qualified();
        macro_rules! server {
            ($base:literal, $ty:literal) => {
                node.create_server(
                    ServiceMapping::Enhanced,
                    &Name::new(&fqn, $base).map_err(|e| dds($base, e))?,
                    &ServiceTypeName::new("rcl_interfaces", $ty),
                    qos.clone(),
                    qos.clone(),
                )
                .map_err(|e| dds(concat!("~/", $base), e))?
            };
        }
        Ok(ParamServers {
            list: server!("list_parameters", "ListParameters"),
            get: server!("get_parameters", "GetParameters"),
            types: server!("get_parameter_types", "GetParameterTypes"),
            set: server!("set_parameters", "SetParameters"),
            atomically: server!("set_parameters_atomically", "SetParametersAtomically"),
            describe: server!("describe_parameters", "DescribeParameters"),
        })
    }

    /// A task per service, answering from `shared`'s parameters.
    fn spawn(
        self,
        shared: Arc<Shared>,
        events: Publisher<rawp::ParameterEvent>,
        node: String,
    ) -> Vec<tokio::task::JoinHandle<()>> {
        let events = Arc::new(Mutex::new(events));
        let values = |sh: &Shared, names: &[String]| -> Vec<Option<Param>> {
            let p = sh.params.lock().unwrap_or_else(|e| e.into_inner());
            names
                .iter()
                .map(|n| p.iter().find(|q| q.spec.name == n).cloned())
                .collect()
        };
        let raw_value = |p: &Option<Param>| {
            rawp::ParameterValue::from(
                p.as_ref()
                    .map_or(ParameterValue::NotSet, |p| to_ros(&p.value)),
            )
        };
        // Sets each parameter; publishes the changes as one ParameterEvent.
        let set_all = {
            let events = events.clone();
            move |sh: &Shared,
                  ps: Vec<rawp::Parameter>,
                  atomic: bool|
                  -> Vec<rawp::SetParametersResult> {
                let mut results = Vec::new();
                let mut changed = Vec::new();
                if atomic {
                    // All or nothing: check every one against a copy first.
                    let first_bad = ps.iter().find_map(|p| {
                        let v = from_ros(ros2_client::Parameter::from(p.clone()).value);
                        let spec = sh
                            .params
                            .lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .iter()
                            .find(|q| q.spec.name == p.name)
                            .map(|q| q.spec);
                        match (spec, v) {
                            (Some(s), Some(v))
                                if s.settable && v.clone().coerce(s.kind).is_ok() =>
                            {
                                None
                            }
                            (Some(s), _) if !s.settable => {
                                Some(format!("parameter '{}' is read-only", p.name))
                            }
                            (None, _) => Some(format!("parameter '{}' is not declared", p.name)),
                            _ => Some(format!("parameter '{}': wrong type", p.name)),
                        }
                    });
                    if let Some(why) = first_bad {
                        return vec![rawp::SetParametersResult {
                            successful: false,
                            reason: why,
                        }];
                    }
                }
                for p in ps {
                    let name = p.name.clone();
                    let r = match from_ros(ros2_client::Parameter::from(p.clone()).value) {
                        Some(v) => sh.set(&name, v),
                        None => Err(format!(
                            "parameter '{name}': only bool, integer, double and string values"
                        )),
                    };
                    if r.is_ok() {
                        changed.push(p);
                    }
                    results.push(match r {
                        Ok(()) => rawp::SetParametersResult {
                            successful: true,
                            reason: String::new(),
                        },
                        Err(reason) => rawp::SetParametersResult {
                            successful: false,
                            reason,
                        },
                    });
                }
                if !changed.is_empty() {
                    let ev = rawp::ParameterEvent {
                        stamp: ros2_client::builtin_interfaces::Time::now(),
                        node: node.clone(),
                        new_parameters: vec![],
                        changed_parameters: changed,
                        deleted_parameters: vec![],
                    };
                    let _ = events.lock().unwrap_or_else(|e| e.into_inner()).publish(ev);
                }
                results
            }
        };
        let set_all = Arc::new(set_all);
        let mut tasks = Vec::new();
        let ParamServers {
            list,
            get,
            types,
            set,
            atomically,
            describe,
        } = self;
        macro_rules! task {
            ($server:ident, |$sh:ident, $req:ident, $set:ident| $answer:expr) => {{
                let $sh = shared.clone();
                let $set = set_all.clone();
                tasks.push(tokio::spawn(async move {
                    loop {
                        match $server.async_receive_request().await {
                            Ok((id, $req)) => {
                                let resp = $answer;
                                if let Err(e) = $server.async_send_response(id, resp).await {
                                    tracing::warn!("ros: parameter service response: {e}");
                                }
                            }
                            Err(e) => tracing::warn!("ros: bad parameter request: {e}"),
                        }
                    }
                }));
            }};
        }
        task!(list, |sh, req, _set| {
            let p = sh.params.lock().unwrap_or_else(|e| e.into_inner());
            let within = |n: &str, base: usize| {
                req.depth == 0 || (n[base..].matches('.').count() as u64) < req.depth
            };
            let mut names = Vec::new();
            let mut prefixes: Vec<String> = Vec::new();
            for q in p.iter() {
                let n = q.spec.name;
                let ok = if req.prefixes.is_empty() {
                    within(n, 0)
                } else {
                    req.prefixes.iter().any(|pre| {
                        n == pre
                            || n.strip_prefix(pre.as_str())
                                .is_some_and(|r| r.starts_with('.') && within(n, pre.len() + 1))
                    })
                };
                if ok {
                    names.push(n.to_string());
                    if let Some((ns, _)) = n.rsplit_once('.') {
                        if !prefixes.iter().any(|x| x == ns) {
                            prefixes.push(ns.to_string());
                        }
                    }
                }
            }
            rcl::ListParametersResponse {
                result: rcl::ListParametersResult { names, prefixes },
            }
        });
        task!(get, |sh, req, _set| rcl::GetParametersResponse {
            values: values(&sh, &req.names).iter().map(raw_value).collect(),
        });
        task!(types, |sh, req, _set| rcl::GetParameterTypesResponse {
            values: values(&sh, &req.names)
                .iter()
                .map(|p| {
                    ParameterValue::to_parameter_type_raw(
                        &p.as_ref()
                            .map_or(ParameterValue::NotSet, |p| to_ros(&p.value)),
                    )
                })
                .collect(),
        });
        task!(describe, |sh, req, _set| rcl::DescribeParametersResponse {
            values: values(&sh, &req.names)
                .iter()
                .zip(&req.names)
                .map(|(p, n)| match p {
                    Some(p) => descriptor(p),
                    None => rawp::ParameterDescriptor {
                        name: n.clone(),
                        r#type: 0,
                        description: "not a parameter of this node".into(),
                        additional_constraints: String::new(),
                        read_only: true,
                        dynamic_typing: false,
                        floating_point_range: vec![],
                        integer_range: vec![],
                    },
                })
                .collect(),
        });
        task!(set, |sh, req, set_all| rcl::SetParametersResponse {
            results: set_all(&sh, req.parameter, false),
        });
        task!(atomically, |sh, req, set_all| {
            let r = set_all(&sh, req.parameter, true);
            let failed = r.iter().find(|x| !x.successful).cloned();
            rcl::SetParametersAtomicallyResponse {
                result: failed.unwrap_or(rawp::SetParametersResult {
                    successful: true,
                    reason: String::new(),
                }),
            }
        });
        tasks
    }
}

fn output_error(reason: String) -> OutputError {
    OutputError {
        output: "ros".into(),
        reason,
    }
}

impl Output for RosNode {
    fn publish_cloud(&mut self, cloud: &MarkerCloud) -> Result<(), OutputError> {
        let stamp = self.stamp_of(cloud);
        let frames = self.frames();
        let Some(live) = &self.live else {
            return Err(output_error("~/markers: the node is shut down".into()));
        };
        if self.shared.tf_dirty.swap(false, Ordering::Relaxed) {
            let tf = TfMessage::sensor_frames(
                &live.rig,
                &frames.sensor,
                &frames.left,
                &frames.right,
                stamp,
            );
            if let Err(e) = live.tf_static.publish(tf) {
                tracing::warn!("ros: /tf_static: {e}");
            }
        }
        let r = live
            .markers
            .publish(PointCloud2::from_markers_at(cloud, &frames.left, stamp));
        if self.first_cloud {
            self.first_cloud = false;
            super::rosout::startup_done();
        }
        match r {
            Ok(()) => Ok(()),
            // A reliable subscriber that cannot keep up: drop this frame rather than wait.
            Err(WriteError::WouldBlock { .. }) => {
                self.clouds_dropped += 1;
                if self.clouds_dropped.is_power_of_two() {
                    tracing::warn!(
                        "ros: {} clouds dropped: a reliable ~/markers subscriber is slow",
                        self.clouds_dropped
                    );
                }
                Ok(())
            }
            Err(e) => Err(output_error(format!("~/markers: {e}"))),
        }
    }

    fn publish_images(&mut self, cloud: &MarkerCloud) -> Result<(), OutputError> {
        let stamp = self.stamp_of(cloud);
        let frames = self.frames();
        let Some((tx, _)) = self.live.as_ref().and_then(|l| l.images.as_ref()) else {
            return Ok(());
        };
        // A clone of the cloud shares its images (an Arc), it does not copy them.
        let job = ImageJob {
            cloud: cloud.clone(),
            stamp,
            frames,
        };
        match tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => self.images_dropped += 1,
            Err(TrySendError::Disconnected(_)) => {
                return Err(output_error("the image thread stopped".into()))
            }
        }
        Ok(())
    }

    fn publish_health(&mut self, health: &Health) -> Result<(), OutputError> {
        let now = self.ros_time(SystemTime::now());
        let mut msg = DiagnosticArray::from_health(health, &self.status_name, now);
        // The pipeline's counters cannot see what this output dropped for slow subscribers.
        msg.status[0].values.extend([
            KeyValue {
                key: "ros clouds dropped".into(),
                value: self.clouds_dropped.to_string(),
            },
            KeyValue {
                key: "ros images dropped".into(),
                value: self.images_dropped.to_string(),
            },
        ]);
        let Some(live) = &self.live else {
            return Err(output_error("/diagnostics: the node is shut down".into()));
        };
        match live.diagnostics.publish(msg) {
            Ok(()) | Err(WriteError::WouldBlock { .. }) => Ok(()),
            Err(e) => Err(output_error(format!("/diagnostics: {e}"))),
        }
    }

    fn finish(&mut self) -> Result<(), OutputError> {
        self.shutdown();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::RosConfig;

    #[test]
    fn domain_id_follows_rcl() {
        assert_eq!(domain_id_from(None).unwrap(), 0);
        assert_eq!(domain_id_from(Some("")).unwrap(), 0);
        assert_eq!(domain_id_from(Some(" 42 ")).unwrap(), 42);
        let e = domain_id_from(Some("233")).unwrap_err().to_string();
        assert!(e.contains("ROS_DOMAIN_ID") && e.contains("233"), "{e}");
        assert!(domain_id_from(Some("two")).is_err());
    }

    #[test]
    fn ros_args_override_the_configuration() {
        let cfg = RosConfig {
            namespace: "robot/hand/".into(),
            ..RosConfig::default()
        };
        let n = NodeNames::resolve(&cfg, &RosArgs::default()).unwrap();
        assert_eq!(n.namespace, "/robot/hand");
        assert_eq!(n.private_name("markers"), "/robot/hand/gelstereo/markers");
        let args = RosArgs {
            node: Some("thumb".into()),
            namespace: Some("/".into()),
            ..RosArgs::default()
        };
        let n = NodeNames::resolve(&cfg, &args).unwrap();
        assert_eq!(n.private_name("recalibrate"), "/thumb/recalibrate");
        let bad = RosConfig {
            node: "has-dash".into(),
            ..RosConfig::default()
        };
        let e = NodeNames::resolve(&bad, &RosArgs::default()).unwrap_err();
        assert!(e.to_string().contains("ros.node"), "{e}");
    }

    #[test]
    fn settable_parameters_change_what_the_pipeline_reads() {
        let daemon = DaemonConfig::embedded();
        let frames = daemon
            .ros
            .frames(&NodeNames::resolve(&daemon.ros, &RosArgs::default()).unwrap());
        let sh = Shared {
            frames: Mutex::new(frames.clone()),
            timeout: Mutex::new(Duration::from_secs(30)),
            params: Mutex::new(params::declared(&daemon, &frames, false)),
            tunables: daemon.tunables.clone(),
            use_sim_time: AtomicBool::new(false),
            sim_clock_ns: AtomicU64::new(0),
            tf_dirty: AtomicBool::new(false),
        };
        sh.set("image_rate_hz", Value::Int(5)).unwrap();
        assert_eq!(daemon.tunables.snapshot().images.raw_rate_hz, 5.0);
        sh.set("gate.min_markers", Value::Int(40)).unwrap();
        assert_eq!(daemon.tunables.snapshot().gate.min_markers, 40);
        sh.set("frame_id", Value::Str("thumb_left".into())).unwrap();
        assert!(sh.tf_dirty.load(Ordering::Relaxed));
        assert_eq!(sh.frames.lock().unwrap().left, "thumb_left");
        let e = sh.set("depth", Value::Int(3)).unwrap_err();
        assert!(e.contains("read-only"), "{e}");
        assert!(sh.set("frame_id", Value::Str("/bad".into())).is_err());
        assert!(sh.set("image_rate_hz", Value::Str("fast".into())).is_err());
        assert!(sh.set("gate.bound_margin", Value::Double(0.9)).is_err());
        assert!(sh
            .set("nope", Value::Int(1))
            .unwrap_err()
            .contains("not declared"));
        let p = sh.params.lock().unwrap();
        let d = descriptor(p.iter().find(|q| q.spec.name == "depth").unwrap());
        assert!(d.read_only && !d.description.is_empty());
        let d = descriptor(p.iter().find(|q| q.spec.name == "image_rate_hz").unwrap());
        assert!(!d.read_only && d.floating_point_range.len() == 1);
    }
}
