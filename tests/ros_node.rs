//! `ros::RosNode` seen from a second DDS participant (ros2-client) in the same process:
//! `~/markers` reaches a best-effort subscriber, a late reliable transient-local subscriber
//! still gets `/tf_static`, `~/recalibrate` returns the pipeline's reply, and a command the
//! pipeline never answers comes back `success=false` after the configured timeout.
//! (rclpy over Fast DDS is tested by `tests/interop/run.sh`.)
//!
//! DDS discovers peers by multicast on every interface, so each test re-executes itself in a
//! network namespace with only loopback (`unshare -n`, as root) and never starts a participant
//! in the host's namespace. The re-executed test runs with `ROS_DOMAIN_ID=17`, which the peer
//! uses too: a node that ignored it would not be found.

use std::process::Command as Process;
use std::time::{Duration, Instant, SystemTime};

use gelstereo::config::SensorConfig;
use gelstereo::pipeline::config::DaemonConfig;
use gelstereo::pipeline::output::{Command, CommandReply, MarkerCloud, MarkerPoint, Output};
use gelstereo::ros::msg::{PointCloud2, TfMessage, TriggerRequest, TriggerResponse};
use gelstereo::ros::{RosArgs, RosConfig, RosNode};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, Node, NodeName, NodeOptions, QosProfile,
    ServiceMapping, ServiceTypeName,
};
use tokio::sync::mpsc;

const REEXEC_ENV: &str = "GELSTEREO_ROS_TEST_IN_NETNS";
const CHILD_TIMEOUT: Duration = Duration::from_secs(120);

fn loopback_only() -> bool {
    // /proc/net/dev follows the network namespace of the process.
    std::fs::read_to_string("/proc/net/dev")
        .map(|t| {
            let names: Vec<_> = t
                .lines()
                .skip(2)
                .filter_map(|l| l.split(':').next())
                .map(str::trim)
                .collect();
            names == ["lo"]
        })
        .unwrap_or(false)
}

/// Runs `body` in a loopback-only network namespace: here if already inside one, otherwise by
/// re-executing this test binary for `test` alone under `unshare -n`, with a deadline.
fn in_loopback_namespace(test: &str, body: impl FnOnce()) {
    if loopback_only() {
        body();
        return;
    }
    assert!(
        std::env::var_os(REEXEC_ENV).is_none(),
        "re-executed under unshare -n but the namespace is not loopback-only"
    );
    let exe = std::env::current_exe().unwrap();
    let mut child = Process::new("unshare")
        .args([
            "-n",
            "sh",
            "-c",
            "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec \"$0\" \"$@\"",
        ])
        .arg(&exe)
        .args([test, "--exact", "--nocapture", "--test-threads=1"])
        .env(REEXEC_ENV, "1")
        // Not the default domain: the node must honour ROS_DOMAIN_ID to be found by the peer.
        .env("ROS_DOMAIN_ID", "17")
        .spawn()
        .unwrap_or_else(|e| {
            panic!("cannot run unshare ({e}): these tests need util-linux and root to keep DDS on loopback")
        });
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            assert!(
                status.success(),
                "{test} in a loopback-only namespace: {status} (unshare -n needs root)"
            );
            return;
        }
        if start.elapsed() > CHILD_TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{test} did not finish within {CHILD_TIMEOUT:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn cloud(cfg: &SensorConfig, seq: u64) -> MarkerCloud {
    let points = cfg
        .markers_at(&cfg.values)
        .unwrap()
        .iter()
        .map(|m| MarkerPoint {
            id: m.id,
            position: Some(m.position),
            displacement: Some(m.position * 0.0),
            gap: 0.001,
        })
        .collect();
    MarkerCloud {
        seq,
        capture: SystemTime::now(),
        points,
        contact: false,
        stamp: None,
        images: None,
    }
}

/// A client-side participant with its spinner running on `rt`.
fn peer(rt: &tokio::runtime::Runtime) -> Node {
    let domain = gelstereo::ros::domain_id_from_env().unwrap();
    let ctx = Context::with_options(ContextOptions::new().domain_id(domain)).unwrap();
    let mut node = ctx
        .new_node(
            NodeName::new("/", "peer").unwrap(),
            NodeOptions::new().enable_rosout(false),
        )
        .unwrap();
    rt.spawn(node.spinner().unwrap().spin());
    node
}

async fn within<T>(what: &str, secs: u64, f: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(Duration::from_secs(secs), f)
        .await
        .unwrap_or_else(|_| panic!("{what}: nothing within {secs} s"))
}

#[test]
fn markers_tf_static_and_services_reach_another_participant() {
    in_loopback_namespace(
        "markers_tf_static_and_services_reach_another_participant",
        || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .unwrap();
            let cfg = SensorConfig::builtin("tip").unwrap();
            let ros = RosConfig {
                service_timeout_s: 0.5,
                ..RosConfig::default()
            };
            let args = RosArgs::parse(&[
                "--ros-args".into(),
                "-r".into(),
                "__ns:=/t".into(),
                "-r".into(),
                "__node:=gs".into(),
            ])
            .unwrap();
            let (tx, mut rx) = mpsc::channel(4);
            let daemon = DaemonConfig {
                ros,
                ..DaemonConfig::embedded()
            };
            let mut node = RosNode::new(&daemon, &args, tx).unwrap();
            // The pipeline: recalibrations succeed, reference resets are never answered.
            let pipeline = rt.spawn(async move {
                let mut held = Vec::new();
                while let Some(cmd) = rx.recv().await {
                    match cmd {
                        Command::Recalibrate { reply } => {
                            let _ = reply.send(CommandReply {
                                success: true,
                                message: "residual 0.0123 mm".into(),
                            });
                        }
                        Command::ResetReference { reply } => held.push(reply),
                    }
                }
            });

            let mut peer = peer(&rt);
            let markers_topic = peer
                .create_topic(
                    &Name::new("/t/gs", "markers").unwrap(),
                    MessageTypeName::new("sensor_msgs", "PointCloud2"),
                    &QosProfile::subscription_default().reliability_best_effort(),
                )
                .unwrap();
            let markers = peer
                .create_subscription::<PointCloud2>(&markers_topic, None)
                .unwrap();
            let tf_qos = QosProfile::subscription_default()
                .reliability_reliable(WhenFull::DEFAULT)
                .durability(Durability::TransientLocal)
                .history(History::KeepLast { depth: 1 });
            let tf_topic = peer
                .create_topic(
                    &Name::new("/", "tf_static").unwrap(),
                    MessageTypeName::new("tf2_msgs", "TFMessage"),
                    &tf_qos,
                )
                .unwrap();
            let tf = peer
                .create_subscription::<TfMessage>(&tf_topic, None)
                .unwrap();
            let srv_qos = QosProfile::publisher_default()
                .reliability_reliable(WhenFull::DEFAULT)
                .history(History::KeepLast { depth: 10 });
            let mut client = |base: &str| {
                peer.create_client::<TriggerRequest, TriggerResponse>(
                    ServiceMapping::Enhanced,
                    &Name::new("/t/gs", base).unwrap(),
                    &ServiceTypeName::new("std_srvs", "Trigger"),
                    srv_qos.clone(),
                    srv_qos.clone(),
                )
                .unwrap()
            };
            let (recal, reset) = (client("recalibrate"), client("reset_reference"));

            // Publish from the "pipeline" thread until the subscriber has a cloud.
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            let s2 = stop.clone();
            let cfg2 = cfg.clone();
            let publisher = std::thread::spawn(move || {
                let mut seq = 0;
                while !s2.load(std::sync::atomic::Ordering::Relaxed) {
                    node.publish_cloud(&cloud(&cfg2, seq)).unwrap();
                    seq += 1;
                    std::thread::sleep(Duration::from_millis(20));
                }
                node.finish().unwrap();
            });

            rt.block_on(async {
                let (pc, _) = within("~/markers", 30, markers.async_take()).await.unwrap();
                assert_eq!(pc.header.frame_id, "t_gs_left_optical_frame");
                assert_eq!(pc.width as usize, cfg.reference_markers.len());
                assert!(pc.is_dense);
                let want = PointCloud2::from_markers(&cloud(&cfg, 0), "x");
                assert_eq!(pc.data.0.len(), want.data.0.len());
                assert_eq!(pc.fields, want.fields);

                let (t, _) = within("/tf_static", 30, tf.async_take()).await.unwrap();
                assert_eq!(t.transforms.len(), 2);
                assert_eq!(t.transforms[0].header.frame_id, "t_gs_sensor");

                within("~/recalibrate discovery", 30, recal.wait_for_service(&peer)).await;
                let r = within(
                    "~/recalibrate",
                    30,
                    recal.async_call_service(TriggerRequest::default()),
                )
                .await
                .unwrap();
                assert!(r.success && r.message.contains("0.0123"), "{r:?}");

                within(
                    "~/reset_reference discovery",
                    30,
                    reset.wait_for_service(&peer),
                )
                .await;
                let t0 = Instant::now();
                let r = within(
                    "~/reset_reference",
                    30,
                    reset.async_call_service(TriggerRequest::default()),
                )
                .await
                .unwrap();
                assert!(!r.success && r.message.contains("no answer"), "{r:?}");
                assert!(
                    t0.elapsed() >= Duration::from_millis(450),
                    "{:?}",
                    t0.elapsed()
                );
            });
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            publisher.join().unwrap();
            // The node is gone: its command sender with it, so the pipeline task ends.
            rt.block_on(async { within("pipeline end", 10, pipeline).await.unwrap() });
        },
    );
}

#[test]
fn bad_ros_configuration_is_an_error_not_a_node() {
    // No participant is created: the checks come first.
    let cfg = SensorConfig::builtin("tip").unwrap();
    let (tx, _rx) = mpsc::channel(1);
    let bad = RosConfig {
        reliability: "mostly".into(),
        ..RosConfig::default()
    };
    let daemon = |ros: RosConfig| DaemonConfig {
        ros,
        sensor: cfg.clone(),
        ..DaemonConfig::embedded()
    };
    let e = RosNode::new(&daemon(bad), &RosArgs::default(), tx.clone())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("reliability") && e.contains("mostly"), "{e}");
    let args = RosArgs {
        node: Some("bad name".into()),
        ..RosArgs::default()
    };
    let e = RosNode::new(&daemon(RosConfig::default()), &args, tx)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("ros.node"), "{e}");
}
