//! `ros::McapRecorder`: clouds of the tip sensor's marker layout and health snapshots written as
//! ROS 2 messages, read back with the mcap crate's reader and decoded with the CDR decoder.
//! (The Python readers, mcap + mcap-ros2-support and rosbags, read the files of
//! `tests/interop/run.sh`.)

use std::collections::HashMap;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use gelstereo::config::SensorConfig;
use gelstereo::geometry::Vec3;
use gelstereo::pipeline::output::{
    CalibrationSource, CalibrationStatus, Health, Level, MarkerCloud, MarkerPoint, Output,
};
use gelstereo::ros::msg::{decode_cdr, DiagnosticArray, PointCloud2, TfMessage};
use gelstereo::ros::{McapRecorder, NodeNames, RosArgs, RosConfig};

/// Frame `k` of a press: markers near the centre pushed in by up to 0.8 mm, every 17th marker
/// lost in odd frames.
fn cloud(cfg: &SensorConfig, k: u64) -> MarkerCloud {
    let rest = cfg.markers_at(&cfg.values).unwrap();
    let depth = 0.1 * k as f64;
    let points = rest
        .iter()
        .map(|m| {
            let r = (m.position.x.powi(2) + m.position.y.powi(2)).sqrt();
            let d = Vec3::new(0.0, 0.0, depth * (-r * r / 8.0).exp());
            let lost = k % 2 == 1 && m.id % 17 == 0;
            MarkerPoint {
                id: m.id,
                position: (!lost).then_some(m.position + d),
                displacement: (!lost).then_some(d),
                gap: if lost { f64::NAN } else { 0.002 },
            }
        })
        .collect();
    MarkerCloud {
        seq: k,
        capture: UNIX_EPOCH + Duration::from_millis(1_765_000_000_000 + 33 * k),
        points,
        contact: depth > 0.0,
        stamp: None,
        images: None,
    }
}

fn health(k: u64) -> Health {
    Health {
        level: Level::Ok,
        message: "ok".into(),
        source: "sim".into(),
        frame_rate_hz: 30.0,
        latency_p50: Duration::from_micros(900),
        latency_p99: Duration::from_micros(2100),
        frames_captured: 30 * k,
        frames_published: 30 * k,
        frames_dropped: 0,
        frames_skipped: 0,
        markers_tracked: 300,
        markers_total: 300,
        calibration: CalibrationStatus {
            source: CalibrationSource::Fresh,
            method: "mbsc".into(),
            residual: 0.012,
            predicted_error_mm: 0.02,
            created: SystemTime::now(),
        },
        recalibrating: false,
        log_writes_dropped: 0,
        starting: false,
    }
}

#[test]
fn recorded_messages_read_back_as_published() {
    let cfg = SensorConfig::builtin("tip").unwrap();
    let dir = std::env::temp_dir().join(format!("gelstereo-ros-mcap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("rec.mcap");
    let ros = RosConfig {
        namespace: "/hand".into(),
        ..RosConfig::default()
    };
    let names = NodeNames::resolve(&ros, &RosArgs::default()).unwrap();
    let topics = names.topics(&RosArgs::default()).unwrap();
    let mut rec = McapRecorder::create(&path, &ros, &names, &topics, &cfg.rig).unwrap();
    let clouds: Vec<_> = (0..8).map(|k| cloud(&cfg, k)).collect();
    for (k, c) in clouds.iter().enumerate() {
        rec.publish_cloud(c).unwrap();
        if k % 4 == 0 {
            rec.publish_health(&health(k as u64)).unwrap();
        }
    }
    rec.finish().unwrap();
    assert_eq!(rec.messages(), 1 + 8 + 2);
    // Publishing after finish is an error that names the file, not a panic.
    let e = rec.publish_cloud(&clouds[0]).unwrap_err().to_string();
    assert!(e.contains("rec.mcap"), "{e}");

    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a summary: finished properly");
    assert_eq!(summary.stats.as_ref().unwrap().message_count, 11);
    let mut by_topic: HashMap<String, Vec<mcap::Message>> = HashMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "ros2msg");
        assert_eq!(m.channel.message_encoding, "cdr");
        let text = std::str::from_utf8(&schema.data).unwrap();
        assert!(text.contains("MSG: std_msgs/Header") || schema.name == "tf2_msgs/msg/TFMessage");
        by_topic.entry(m.channel.topic.clone()).or_default().push(m);
    }
    let mut topics: Vec<_> = by_topic.keys().cloned().collect();
    topics.sort();
    assert_eq!(
        topics,
        ["/diagnostics", "/hand/gelstereo/markers", "/tf_static"]
    );

    let markers = &by_topic["/hand/gelstereo/markers"];
    assert_eq!(markers.len(), 8);
    for (m, c) in markers.iter().zip(&clouds) {
        assert_eq!(
            m.channel.schema.as_ref().unwrap().name,
            "sensor_msgs/msg/PointCloud2"
        );
        let pc: PointCloud2 = decode_cdr(&m.data).unwrap();
        assert_eq!(
            pc,
            PointCloud2::from_markers(c, "hand_gelstereo_left_optical_frame")
        );
        assert_eq!(m.log_time, pc.header.stamp.nanos());
        assert_eq!(pc.is_dense, c.seq % 2 == 0);
        // Spot-check one marker's x in metres against the millimetre input.
        let i = 5;
        let x = f32::from_le_bytes(pc.data.0[28 * i..28 * i + 4].try_into().unwrap());
        let want = c.points[i].position.map(|p| p.x * 1e-3);
        match want {
            Some(w) => assert!((x as f64 - w).abs() < 1e-7, "{x} vs {w}"),
            None => assert!(x.is_nan()),
        }
    }
    let diags = &by_topic["/diagnostics"];
    assert_eq!(diags.len(), 2);
    let d: DiagnosticArray = decode_cdr(&diags[0].data).unwrap();
    assert_eq!(d.status[0].name, "/hand/gelstereo: pipeline");
    let kv: HashMap<_, _> = d.status[0]
        .values
        .iter()
        .map(|k| (k.key.as_str(), k.value.as_str()))
        .collect();
    assert_eq!(kv["calibration method"], "mbsc");
    assert_eq!(kv["calibration residual (mm)"], "0.0120");
    assert_eq!(kv["calibration predicted error (mm)"], "0.0200");
    let tf: TfMessage = decode_cdr(&by_topic["/tf_static"][0].data).unwrap();
    assert_eq!(tf.transforms.len(), 2);
    assert_eq!(
        tf.transforms[1].child_frame_id,
        "hand_gelstereo_right_optical_frame"
    );
    // Each channel says what QoS its writer offers, as ros2 bag writes it.
    let qos = |t: &str| by_topic[t][0].channel.metadata["offered_qos_profiles"].clone();
    assert!(
        qos("/tf_static").contains("durability: 1"),
        "{}",
        qos("/tf_static")
    );
    assert!(qos("/hand/gelstereo/markers").contains("durability: 2"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_file_that_cannot_be_created_is_an_error_naming_it() {
    let cfg = SensorConfig::builtin("tip").unwrap();
    let ros = RosConfig::default();
    let names = NodeNames::resolve(&ros, &RosArgs::default()).unwrap();
    let topics = names.topics(&RosArgs::default()).unwrap();
    let e = McapRecorder::create("/nonexistent-dir/x.mcap", &ros, &names, &topics, &cfg.rig)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("/nonexistent-dir/x.mcap") && e.contains("cannot create"),
        "{e}"
    );
    let bad = RosConfig {
        durability: "forever".into(),
        ..RosConfig::default()
    };
    let e = McapRecorder::create(
        std::env::temp_dir().join("never.mcap"),
        &bad,
        &names,
        &topics,
        &cfg.rig,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("durability"), "{e}");
}

#[test]
fn images_and_camera_info_are_recorded_under_the_remapped_names() {
    use gelstereo::pipeline::output::FrameImages;
    use gelstereo::recording::GrayImage;
    use gelstereo::ros::msg::{CameraInfo, Header, Image, Time};
    use std::sync::Arc;

    let cfg = SensorConfig::builtin("tip").unwrap();
    let dir = std::env::temp_dir().join(format!("gelstereo-ros-mcap-img-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("images.mcap");
    let ros = RosConfig::default();
    let args = RosArgs::parse(
        &[
            "--ros-args",
            "-r",
            "__ns:=/hand",
            "-r",
            "__node:=thumb",
            "-r",
            "markers:=/hand/thumb/points",
            "-r",
            "left/image_raw:=/cameras/left",
        ]
        .map(String::from),
    )
    .unwrap();
    let names = NodeNames::resolve(&ros, &args).unwrap();
    let topics = names.topics(&args).unwrap();
    let mut rec = McapRecorder::create(&path, &ros, &names, &topics, &cfg.rig).unwrap();
    let (w, h) = (cfg.rig.left.width, cfg.rig.left.height);
    let image = |k: u64, side: u8| {
        GrayImage::from_fn(w, h, |x, y| {
            image::Luma([(x as u64 + 3 * y as u64 + 7 * k + side as u64) as u8])
        })
    };
    // Images on every other frame, as a rate limit leaves them.
    let clouds: Vec<MarkerCloud> = (0..6)
        .map(|k| MarkerCloud {
            images: (k % 2 == 0).then(|| {
                Arc::new(FrameImages {
                    left: image(k, 0),
                    right: image(k, 1),
                    raw: true,
                    overlay: None,
                    drawn: Default::default(),
                })
            }),
            ..cloud(&cfg, k)
        })
        .collect();
    for c in &clouds {
        rec.publish_cloud(c).unwrap();
        if c.images.is_some() {
            rec.publish_images(c).unwrap();
        }
    }
    rec.finish().unwrap();
    assert_eq!(rec.images_dropped(), 0);
    // tf, 6 clouds, 3 frames of 2 images and 2 camera_info.
    assert_eq!(rec.messages(), 1 + 6 + 3 * 4);

    let bytes = std::fs::read(&path).unwrap();
    let mut by_topic: HashMap<String, Vec<mcap::Message>> = HashMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        by_topic.entry(m.channel.topic.clone()).or_default().push(m);
    }
    let mut got: Vec<_> = by_topic.keys().cloned().collect();
    got.sort();
    assert_eq!(
        got,
        [
            "/cameras/left",
            "/hand/thumb/left/camera_info",
            "/hand/thumb/points",
            "/hand/thumb/right/camera_info",
            "/hand/thumb/right/image_raw",
            "/tf_static"
        ]
    );
    let frames = ros.frames(&names);
    assert_eq!(frames.left, "hand_thumb_left_optical_frame");
    let with_images: Vec<&MarkerCloud> = clouds.iter().filter(|c| c.images.is_some()).collect();
    for (side, (img_topic, info_topic, frame)) in [
        (
            "/cameras/left",
            "/hand/thumb/left/camera_info",
            &frames.left,
        ),
        (
            "/hand/thumb/right/image_raw",
            "/hand/thumb/right/camera_info",
            &frames.right,
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let imgs = &by_topic[img_topic];
        let infos = &by_topic[info_topic];
        assert_eq!((imgs.len(), infos.len()), (3, 3));
        for ((m, i), c) in imgs.iter().zip(infos).zip(&with_images) {
            assert_eq!(
                m.channel.schema.as_ref().unwrap().name,
                "sensor_msgs/msg/Image"
            );
            let header = Header {
                stamp: Time::from_system(c.stamp()),
                frame_id: frame.clone(),
            };
            let img: Image = decode_cdr(&m.data).unwrap();
            let src = c.images.as_ref().unwrap();
            let want = if side == 0 { &src.left } else { &src.right };
            assert_eq!(img, Image::mono8(want, header.clone()));
            assert_eq!(m.log_time, Time::from_system(c.stamp()).nanos());
            let info: CameraInfo = decode_cdr(&i.data).unwrap();
            let (lh, rh) = (
                Header {
                    frame_id: frames.left.clone(),
                    ..header.clone()
                },
                Header {
                    frame_id: frames.right.clone(),
                    ..header.clone()
                },
            );
            assert_eq!(info, CameraInfo::stereo(&cfg.rig, lh, rh)[side].clone());
        }
        let q = &imgs[0].channel.metadata["offered_qos_profiles"];
        assert!(
            q.contains("depth: 2") && q.contains("reliability: 1") && q.contains("durability: 2"),
            "{q}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
