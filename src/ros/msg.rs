//! ROS 2 wire types and their CDR encoding, shared by the live node and the MCAP recorder.
//!
//! The structs are plain serde types in the field order of their `.msg` definitions: CDR has no
//! field names, so order and types are the whole contract. They are built from the pipeline's
//! types here, at the edge (mm to m, [`SystemTime`] to `builtin_interfaces/Time`), and nowhere
//! else. [`schema`] gives the `ros2msg` definition text (with dependencies) that MCAP readers
//! need to decode them.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::de::{Deserializer, SeqAccess, Visitor};
use serde::ser::Serializer;
use serde::{Deserialize, Serialize};

use crate::geometry::camera::StereoRig;
use crate::geometry::math::UnitQuat;
use crate::geometry::{Mat3, Vec3};
use crate::pipeline::output::{CalibrationSource, Health, Level, MarkerCloud};

/// `builtin_interfaces/Time`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

/// `rosgraph_msgs/Clock`: the simulated time of `/clock` (`use_sim_time`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Clock {
    pub clock: Time,
}

impl Time {
    /// A system time as ROS time (seconds since the Unix epoch); times before the epoch are 0.
    pub fn from_system(t: SystemTime) -> Time {
        let d = t.duration_since(UNIX_EPOCH).unwrap_or(Duration::ZERO);
        Time {
            sec: i32::try_from(d.as_secs()).unwrap_or(i32::MAX),
            nanosec: d.subsec_nanos(),
        }
    }

    /// Nanoseconds since the epoch (MCAP's log and publish times).
    pub fn nanos(&self) -> u64 {
        self.sec.max(0) as u64 * 1_000_000_000 + u64::from(self.nanosec)
    }
}

/// `std_msgs/Header`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/PointField`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

/// `sensor_msgs/PointField` datatype constants used here.
pub const POINT_FIELD_UINT32: u8 = 6;
pub const POINT_FIELD_FLOAT32: u8 = 7;

/// A CDR `uint8[]`, serialized as serde bytes: cdr-encoding (0.11, the version RustDDS uses)
/// writes those as a u32 length then the raw bytes, the CDR sequence of octets, in one go
/// rather than byte by byte.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ByteSeq(pub Vec<u8>);

impl Serialize for ByteSeq {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(&self.0)
    }
}

impl<'de> Deserialize<'de> for ByteSeq {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = ByteSeq;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a sequence of bytes")
            }
            fn visit_bytes<E: serde::de::Error>(self, v: &[u8]) -> Result<ByteSeq, E> {
                Ok(ByteSeq(v.to_vec()))
            }
            fn visit_byte_buf<E: serde::de::Error>(self, v: Vec<u8>) -> Result<ByteSeq, E> {
                Ok(ByteSeq(v))
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<ByteSeq, A::Error> {
                let mut v = Vec::with_capacity(seq.size_hint().unwrap_or(0));
                while let Some(b) = seq.next_element::<u8>()? {
                    v.push(b);
                }
                Ok(ByteSeq(v))
            }
        }
        d.deserialize_byte_buf(V)
    }
}

/// `sensor_msgs/PointCloud2`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2 {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: ByteSeq,
    pub is_dense: bool,
}

/// Bytes per point of `~/markers`: x, y, z, dx, dy, dz as float32, then id as uint32.
pub const MARKER_POINT_STEP: u32 = 28;

const MM_TO_M: f64 = 1e-3;

impl PointCloud2 {
    /// The marker cloud as published on `~/markers`: one point per marker of the layout in id
    /// order, positions and displacements in metres in `frame_id` (the library's frame is the
    /// left camera's optical frame, so nothing is rotated), lost markers as NaN with
    /// `is_dense = false`.
    pub fn from_markers(cloud: &MarkerCloud, frame_id: &str) -> PointCloud2 {
        Self::from_markers_at(cloud, frame_id, cloud.stamp())
    }

    /// [`Self::from_markers`] with the header stamp `stamp` (a ROS clock's time of the capture).
    pub fn from_markers_at(cloud: &MarkerCloud, frame_id: &str, stamp: SystemTime) -> PointCloud2 {
        let n = cloud.points.len();
        let mut data = Vec::with_capacity(n * MARKER_POINT_STEP as usize);
        let mut dense = true;
        for p in &cloud.points {
            let (pos, disp) = match (p.position, p.displacement) {
                (Some(pos), Some(disp)) => (pos * MM_TO_M, disp * MM_TO_M),
                (Some(pos), None) => (pos * MM_TO_M, Vec3::repeat(f64::NAN)),
                _ => {
                    dense = false;
                    (Vec3::repeat(f64::NAN), Vec3::repeat(f64::NAN))
                }
            };
            for v in pos.iter().chain(disp.iter()) {
                data.extend_from_slice(&(*v as f32).to_le_bytes());
            }
            data.extend_from_slice(&p.id.to_le_bytes());
        }
        let field = |name: &str, offset: u32, datatype: u8| PointField {
            name: name.into(),
            offset,
            datatype,
            count: 1,
        };
        PointCloud2 {
            header: Header {
                stamp: Time::from_system(stamp),
                frame_id: frame_id.into(),
            },
            height: 1,
            width: n as u32,
            fields: vec![
                field("x", 0, POINT_FIELD_FLOAT32),
                field("y", 4, POINT_FIELD_FLOAT32),
                field("z", 8, POINT_FIELD_FLOAT32),
                field("dx", 12, POINT_FIELD_FLOAT32),
                field("dy", 16, POINT_FIELD_FLOAT32),
                field("dz", 20, POINT_FIELD_FLOAT32),
                field("id", 24, POINT_FIELD_UINT32),
            ],
            is_bigendian: false,
            point_step: MARKER_POINT_STEP,
            row_step: MARKER_POINT_STEP * n as u32,
            data: ByteSeq(data),
            is_dense: dense,
        }
    }
}

/// `sensor_msgs/Image`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: ByteSeq,
}

impl Image {
    /// An 8-bit grey image as `mono8` (one copy, into the message).
    pub fn mono8(img: &crate::recording::GrayImage, header: Header) -> Image {
        Image {
            header,
            height: img.height(),
            width: img.width(),
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: img.width(),
            data: ByteSeq(img.as_raw().clone()),
        }
    }

    /// An RGB image as `rgb8`, taking its buffer.
    pub fn rgb8(img: image::RgbImage, header: Header) -> Image {
        let (width, height) = img.dimensions();
        Image {
            header,
            height,
            width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 3 * width,
            data: ByteSeq(img.into_raw()),
        }
    }
}

/// One frame's image messages, as the node publishes them and the recorder writes them: the
/// raw images with their camera_info (when due) and the overlay (when due), stamped `stamp`, in
/// the optical frames.
pub struct ImageMessages {
    /// Left and right.
    pub raw: Option<[(Image, CameraInfo); 2]>,
    pub overlay: Option<Image>,
}

impl ImageMessages {
    /// The messages of `cloud`'s images, `None` when it carries none.
    pub fn of(
        cloud: &MarkerCloud,
        stamp: SystemTime,
        frames: &super::Frames,
        rig: &StereoRig,
    ) -> Option<ImageMessages> {
        let img = cloud.images.as_ref()?;
        let header = |frame: &str| Header {
            stamp: Time::from_system(stamp),
            frame_id: frame.into(),
        };
        let raw = img.raw.then(|| {
            let (l, r) = (header(&frames.left), header(&frames.right));
            let [li, ri] = CameraInfo::stereo(rig, l.clone(), r.clone());
            [
                (Image::mono8(&img.left, l), li),
                (Image::mono8(&img.right, r), ri),
            ]
        });
        let overlay = img
            .overlay_image(cloud.seq)
            .map(|rgb| Image::rgb8(rgb.clone(), header(&frames.left)));
        Some(ImageMessages { raw, overlay })
    }
}

/// `sensor_msgs/RegionOfInterest`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

impl CameraInfo {
    /// The `camera_info` of both cameras of `rig`, as a stereo calibration gives them to
    /// `stereo_image_proc`: K and plumb_bob D as configured; R the rectifying rotations (both
    /// cameras turned so that the baseline is their x axis, the left one's optical axis as
    /// little as possible); P the common projection `[f 0 cx Tx; 0 f cy 0; 0 0 1 0]` with the
    /// left camera's focal length and principal point, `Tx = 0` on the left and `-f B` on the
    /// right (B the baseline in metres). `load_ros_pair` reads the rig back from them.
    pub fn stereo(rig: &StereoRig, left: Header, right: Header) -> [CameraInfo; 2] {
        // X_left = R X_right + T: the right camera's centre is at T in the left frame.
        let e1 = rig.translation.normalize();
        let z = Vec3::new(0.0, 0.0, 1.0);
        let e2 = z.cross(&e1).normalize();
        let e3 = e1.cross(&e2);
        let r_rect = Mat3::from_rows(&[e1.transpose(), e2.transpose(), e3.transpose()]);
        let rotations = [r_rect, r_rect * rig.rotation];
        let l = &rig.left;
        let f = 0.5 * (l.fx + l.fy);
        let b = rig.baseline() * MM_TO_M;
        let info = |cam: &crate::geometry::camera::Camera, r: &Mat3, tx: f64, header: Header| {
            let k = cam.k();
            let d = &cam.distortion;
            CameraInfo {
                header,
                height: cam.height,
                width: cam.width,
                distortion_model: "plumb_bob".into(),
                d: vec![d.k1, d.k2, d.p1, d.p2, d.k3],
                k: std::array::from_fn(|i| k[(i / 3, i % 3)]),
                r: std::array::from_fn(|i| r[(i / 3, i % 3)]),
                p: [f, 0.0, l.cx, tx, 0.0, f, l.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
                binning_x: 0,
                binning_y: 0,
                roi: RegionOfInterest::default(),
            }
        };
        [
            info(&rig.left, &rotations[0], 0.0, left),
            info(&rig.right, &rotations[1], -f * b, right),
        ]
    }
}

/// `diagnostic_msgs/KeyValue`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// `diagnostic_msgs/DiagnosticStatus`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    /// 0 OK, 1 WARN, 2 ERROR, 3 STALE.
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

/// `diagnostic_msgs/DiagnosticArray`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

/// The key-value keys of the pipeline's diagnostic status, in the order published.
pub const DIAGNOSTIC_KEYS: [&str; 17] = [
    "source",
    "frame rate (Hz)",
    "latency p50 (ms)",
    "latency p99 (ms)",
    "frames captured",
    "frames published",
    "frames dropped",
    "frames skipped",
    "markers tracked",
    "markers total",
    "calibration method",
    "calibration source",
    "calibration residual (mm)",
    "calibration predicted error (mm)",
    "calibration age (s)",
    "recalibrating",
    "log writes dropped",
];

impl DiagnosticArray {
    /// One status named `"<node name>: pipeline"` (the diagnostic aggregator's convention),
    /// level from [`Level`], stamped `now`.
    pub fn from_health(health: &Health, status_name: &str, now: SystemTime) -> DiagnosticArray {
        let ms = |d: Duration| format!("{:.3}", d.as_secs_f64() * 1e3);
        let cal = &health.calibration;
        let age = now
            .duration_since(cal.created)
            .map(|d| format!("{:.0}", d.as_secs_f64()))
            .unwrap_or_else(|_| "0".into());
        let source = match cal.source {
            CalibrationSource::Fresh => "fresh",
            CalibrationSource::LastGood => "last good file",
            CalibrationSource::Reference => "reference file",
            CalibrationSource::Nominal => "nominal",
        };
        let residual = if cal.residual.is_finite() {
            format!("{:.4}", cal.residual)
        } else {
            "none".into()
        };
        let values = [
            health.source.clone(),
            format!("{:.1}", health.frame_rate_hz),
            ms(health.latency_p50),
            ms(health.latency_p99),
            health.frames_captured.to_string(),
            health.frames_published.to_string(),
            health.frames_dropped.to_string(),
            health.frames_skipped.to_string(),
            health.markers_tracked.to_string(),
            health.markers_total.to_string(),
            cal.method.clone(),
            source.into(),
            residual,
            crate::pipeline::log::predicted_text(cal)
                .trim_end_matches(" mm")
                .to_string(),
            age,
            health.recalibrating.to_string(),
            health.log_writes_dropped.to_string(),
        ];
        DiagnosticArray {
            header: Header {
                stamp: Time::from_system(now),
                frame_id: String::new(),
            },
            status: vec![DiagnosticStatus {
                level: match health.level {
                    Level::Ok => 0,
                    Level::Warn => 1,
                    Level::Error => 2,
                },
                name: status_name.into(),
                message: health.message.clone(),
                hardware_id: health.source.clone(),
                values: DIAGNOSTIC_KEYS
                    .iter()
                    .zip(values)
                    .map(|(k, value)| KeyValue {
                        key: (*k).into(),
                        value,
                    })
                    .collect(),
            }],
        }
    }
}

/// `geometry_msgs/Vector3`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Quaternion`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// `geometry_msgs/Transform`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/TransformStamped`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/TFMessage`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

/// Rotation from the left camera's optical frame (x right, y down, z forward) to the sensor
/// frame (REP 103 body axes: x forward, y left, z up): optical z is body x, optical x is
/// body -y, optical y is body -z. As a quaternion (x, y, z, w) it is (-1/2, 1/2, -1/2, 1/2),
/// the rotation every ROS camera driver publishes between a camera link and its optical frame.
pub fn optical_to_body() -> Mat3 {
    Mat3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0)
}

fn transform(rotation: &Mat3, translation_mm: Vec3) -> Transform {
    let q = UnitQuat::from_matrix(rotation);
    let t = translation_mm * MM_TO_M;
    Transform {
        translation: Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        },
        rotation: Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

impl TfMessage {
    /// The static transforms of the sensor: `sensor_frame` to the left optical frame (the pure
    /// optical rotation: the sensor frame sits at the left camera's centre) and to the right
    /// optical frame (the stereo extrinsics, `X_left = R X_right + T`, then the same rotation).
    pub fn sensor_frames(
        rig: &StereoRig,
        sensor_frame: &str,
        left_frame: &str,
        right_frame: &str,
        stamp: SystemTime,
    ) -> TfMessage {
        let b = optical_to_body();
        let header = Header {
            stamp: Time::from_system(stamp),
            frame_id: sensor_frame.into(),
        };
        TfMessage {
            transforms: vec![
                TransformStamped {
                    header: header.clone(),
                    child_frame_id: left_frame.into(),
                    transform: transform(&b, Vec3::zeros()),
                },
                TransformStamped {
                    header,
                    child_frame_id: right_frame.into(),
                    transform: transform(&(b * rig.rotation), b * rig.translation),
                },
            ],
        }
    }
}

/// `std_srvs/Trigger` request (empty: CDR of an empty struct is one padding byte, which the
/// serde derive of a struct with a `u8` reproduces, as ros2-client's own empty types do).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TriggerRequest {
    pub structure_needs_at_least_one_member: u8,
}

/// `std_srvs/Trigger` response.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TriggerResponse {
    pub success: bool,
    pub message: String,
}

/// A message as MCAP stores it with message encoding `cdr`: the 4-byte encapsulation header
/// (CDR, little-endian) followed by the CDR payload, exactly what DDS puts on the wire.
pub fn encode_cdr<T: Serialize>(msg: &T) -> Result<Vec<u8>, cdr_encoding::Error> {
    let mut out = Vec::with_capacity(256);
    out.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
    cdr_encoding::to_writer::<T, byteorder::LittleEndian, _>(&mut out, msg)?;
    Ok(out)
}

/// Decodes what [`encode_cdr`] wrote (tests and tools).
pub fn decode_cdr<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, cdr_encoding::Error> {
    match bytes {
        [0x00, 0x01, _, _, payload @ ..] => {
            cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(payload).map(|(v, _)| v)
        }
        _ => Err(cdr_encoding::Error::Message(
            "not little-endian plain CDR (encapsulation header 00 01)".into(),
        )),
    }
}

const SEPARATOR: &str =
    "================================================================================\n";

const TIME: &str = "int32 sec\nuint32 nanosec\n";
const HEADER: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const POINT_FIELD: &str = "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\n\
uint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\n\
string name\nuint32 offset\nuint8 datatype\nuint32 count\n";
const POINT_CLOUD2: &str = "std_msgs/Header header\nuint32 height\nuint32 width\n\
sensor_msgs/PointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\n\
uint8[] data\nbool is_dense\n";
const KEY_VALUE: &str = "string key\nstring value\n";
const IMAGE: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n\
uint8 is_bigendian\nuint32 step\nuint8[] data\n";
const REGION_OF_INTEREST: &str =
    "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n";
const CAMERA_INFO: &str = "std_msgs/Header header\nuint32 height\nuint32 width\n\
string distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\n\
uint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n";
const DIAGNOSTIC_STATUS: &str = "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n\
byte level\nstring name\nstring message\nstring hardware_id\n\
diagnostic_msgs/KeyValue[] values\n";
const DIAGNOSTIC_ARRAY: &str =
    "std_msgs/Header header\ndiagnostic_msgs/DiagnosticStatus[] status\n";
const VECTOR3: &str = "float64 x\nfloat64 y\nfloat64 z\n";
const QUATERNION: &str = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
const TRANSFORM: &str = "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n";
const TRANSFORM_STAMPED: &str =
    "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n";
const TF_MESSAGE: &str = "geometry_msgs/TransformStamped[] transforms\n";

/// The `ros2msg` schema of a message type this crate writes: its definition, then each
/// dependency after a line of `=` and `MSG: pkg/Type`, as rosbag2 writes them into MCAP files.
/// `None` for a type not written here.
pub fn schema(type_name: &str) -> Option<String> {
    let (main, deps): (&str, &[(&str, &str)]) = match type_name {
        "sensor_msgs/msg/PointCloud2" => (
            POINT_CLOUD2,
            &[
                ("std_msgs/Header", HEADER),
                ("builtin_interfaces/Time", TIME),
                ("sensor_msgs/PointField", POINT_FIELD),
            ],
        ),
        "sensor_msgs/msg/Image" => (
            IMAGE,
            &[
                ("std_msgs/Header", HEADER),
                ("builtin_interfaces/Time", TIME),
            ],
        ),
        "sensor_msgs/msg/CameraInfo" => (
            CAMERA_INFO,
            &[
                ("std_msgs/Header", HEADER),
                ("builtin_interfaces/Time", TIME),
                ("sensor_msgs/RegionOfInterest", REGION_OF_INTEREST),
            ],
        ),
        "diagnostic_msgs/msg/DiagnosticArray" => (
            DIAGNOSTIC_ARRAY,
            &[
                ("std_msgs/Header", HEADER),
                ("builtin_interfaces/Time", TIME),
                ("diagnostic_msgs/DiagnosticStatus", DIAGNOSTIC_STATUS),
                ("diagnostic_msgs/KeyValue", KEY_VALUE),
            ],
        ),
        "tf2_msgs/msg/TFMessage" => (
            TF_MESSAGE,
            &[
                ("geometry_msgs/TransformStamped", TRANSFORM_STAMPED),
                ("std_msgs/Header", HEADER),
                ("builtin_interfaces/Time", TIME),
                ("geometry_msgs/Transform", TRANSFORM),
                ("geometry_msgs/Vector3", VECTOR3),
                ("geometry_msgs/Quaternion", QUATERNION),
            ],
        ),
        _ => return None,
    };
    let mut text = main.to_string();
    for (name, def) in deps {
        text.push_str(SEPARATOR);
        text.push_str("MSG: ");
        text.push_str(name);
        text.push('\n');
        text.push_str(def);
    }
    Some(text)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::output::{CalibrationStatus, MarkerPoint};

    fn cloud() -> MarkerCloud {
        MarkerCloud {
            seq: 7,
            capture: UNIX_EPOCH + Duration::new(1_700_000_000, 123_456_789),
            points: vec![
                MarkerPoint {
                    id: 3,
                    position: Some(Vec3::new(1.0, -2.0, 25.0)),
                    displacement: Some(Vec3::new(0.0, 0.5, -0.25)),
                    gap: 0.01,
                },
                MarkerPoint {
                    id: 4,
                    position: None,
                    displacement: None,
                    gap: f64::NAN,
                },
            ],
            contact: true,
            stamp: None,
            images: None,
        }
    }

    fn f32_at(data: &[u8], at: usize) -> f32 {
        f32::from_le_bytes(data[at..at + 4].try_into().unwrap())
    }

    #[test]
    fn point_cloud_layout_is_metres_little_endian_with_nan_for_lost() {
        let pc = PointCloud2::from_markers(&cloud(), "left");
        assert_eq!(
            (pc.height, pc.width, pc.point_step, pc.row_step),
            (1, 2, 28, 56)
        );
        assert!(!pc.is_dense && !pc.is_bigendian);
        assert_eq!(
            pc.header.stamp,
            Time {
                sec: 1_700_000_000,
                nanosec: 123_456_789
            }
        );
        let d = &pc.data.0;
        assert_eq!(d.len(), 56);
        let want = [0.001, -0.002, 0.025, 0.0, 0.0005, -0.00025];
        for (i, w) in want.iter().enumerate() {
            assert!((f32_at(d, 4 * i) - *w as f32).abs() < 1e-9, "field {i}");
        }
        assert_eq!(u32::from_le_bytes(d[24..28].try_into().unwrap()), 3);
        for i in 0..6 {
            assert!(f32_at(d, 28 + 4 * i).is_nan());
        }
        assert_eq!(u32::from_le_bytes(d[52..56].try_into().unwrap()), 4);
        let names: Vec<_> = pc.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["x", "y", "z", "dx", "dy", "dz", "id"]);

        let mut all = cloud();
        all.points.truncate(1);
        assert!(PointCloud2::from_markers(&all, "left").is_dense);
    }

    #[test]
    fn cdr_bytes_match_a_hand_encoding() {
        // A header and a two-byte uint8[]: stamp (8), frame_id (len 2 + "a\0", pad to 4), ...
        let pc = PointCloud2 {
            header: Header {
                stamp: Time { sec: 1, nanosec: 2 },
                frame_id: "a".into(),
            },
            height: 1,
            width: 0,
            fields: vec![],
            is_bigendian: false,
            point_step: 28,
            row_step: 0,
            data: ByteSeq(vec![9, 8]),
            is_dense: true,
        };
        let bytes = encode_cdr(&pc).unwrap();
        #[rustfmt::skip]
        let want: Vec<u8> = vec![
            0, 1, 0, 0,             // encapsulation: CDR little-endian
            1, 0, 0, 0, 2, 0, 0, 0, // stamp
            2, 0, 0, 0, b'a', 0,    // frame_id with its terminator
            0, 0,                   // pad to 4
            1, 0, 0, 0, 0, 0, 0, 0, // height, width
            0, 0, 0, 0,             // fields: empty
            0,                      // is_bigendian
            0, 0, 0,                // pad to 4
            28, 0, 0, 0, 0, 0, 0, 0, // point_step, row_step
            2, 0, 0, 0, 9, 8,       // data
            1,                      // is_dense
        ];
        assert_eq!(bytes, want);
        let back: PointCloud2 = decode_cdr(&bytes).unwrap();
        assert_eq!(back, pc);
    }

    #[test]
    fn diagnostics_carry_every_key_and_the_level() {
        let now = UNIX_EPOCH + Duration::from_secs(1_700_000_100);
        let h = Health {
            level: Level::Warn,
            message: "nominal calibration".into(),
            source: "sim".into(),
            frame_rate_hz: 59.94,
            latency_p50: Duration::from_micros(1500),
            latency_p99: Duration::from_micros(4200),
            frames_captured: 100,
            frames_published: 98,
            frames_dropped: 1,
            frames_skipped: 1,
            markers_tracked: 290,
            markers_total: 300,
            calibration: CalibrationStatus {
                source: CalibrationSource::Nominal,
                method: "nominal".into(),
                residual: f64::NAN,
                predicted_error_mm: f64::NAN,
                created: UNIX_EPOCH + Duration::from_secs(1_700_000_000),
            },
            recalibrating: false,
            log_writes_dropped: 0,
            starting: false,
        };
        let a = DiagnosticArray::from_health(&h, "gelstereo: pipeline", now);
        let s = &a.status[0];
        assert_eq!(s.level, 1);
        let get = |k: &str| s.values.iter().find(|v| v.key == k).unwrap().value.clone();
        assert_eq!(get("frame rate (Hz)"), "59.9");
        assert_eq!(get("latency p99 (ms)"), "4.200");
        assert_eq!(get("calibration residual (mm)"), "none");
        assert_eq!(get("calibration predicted error (mm)"), "n/a");
        assert_eq!(get("calibration age (s)"), "100");
        assert_eq!(get("markers tracked"), "290");
        assert_eq!(s.values.len(), DIAGNOSTIC_KEYS.len());
        let back: DiagnosticArray = decode_cdr(&encode_cdr(&a).unwrap()).unwrap();
        assert_eq!(back, a);
    }

    #[test]
    fn sensor_frame_transforms_follow_the_optical_convention() {
        let rig = crate::config::SensorConfig::builtin("tip").unwrap().rig;
        let tf = TfMessage::sensor_frames(&rig, "s", "l", "r", UNIX_EPOCH);
        let q = tf.transforms[0].transform.rotation;
        for (got, want) in [q.x, q.y, q.z, q.w].iter().zip([-0.5, 0.5, -0.5, 0.5]) {
            assert!((got - want).abs() < 1e-12, "{q:?}");
        }
        // The right camera's centre, seen in the sensor frame, is the baseline along -y (a
        // right camera to the right of the left one) in metres.
        let t = tf.transforms[1].transform.translation;
        let b = optical_to_body() * rig.translation * 1e-3;
        assert!((t.x - b.x).abs() < 1e-12 && (t.y - b.y).abs() < 1e-12);
        assert!(rig.translation.x > 0.0 && t.y < 0.0);
        // A point given in the right optical frame lands where the rig puts it.
        let r = &tf.transforms[1].transform;
        let qr = UnitQuat::from_quaternion(nalgebra::Quaternion::new(
            r.rotation.w,
            r.rotation.x,
            r.rotation.y,
            r.rotation.z,
        ));
        let p_right = Vec3::new(0.003, -0.001, 0.02);
        let via_tf = qr * p_right + Vec3::new(t.x, t.y, t.z);
        let via_rig = optical_to_body() * (rig.rotation * p_right + rig.translation * 1e-3);
        assert!((via_tf - via_rig).norm() < 1e-12);
    }

    #[test]
    fn camera_info_reads_back_as_the_rig() {
        let rig = crate::config::SensorConfig::builtin("tip").unwrap().rig;
        let h = |f: &str| Header {
            stamp: Time::default(),
            frame_id: f.into(),
        };
        let [l, r] = CameraInfo::stereo(&rig, h("l"), h("r"));
        assert_eq!(
            (l.width, l.height, l.d.len()),
            (rig.left.width, rig.left.height, 5)
        );
        assert_eq!(l.k[0], rig.left.fx);
        // The baseline from P, as stereo_image_proc computes it.
        let b = -r.p[3] / r.p[0];
        assert!((b - rig.baseline() * 1e-3).abs() < 1e-12, "{b}");
        // R is a rotation, and the rectified baseline is the x axis of both.
        let r1 = Mat3::from_row_slice(&l.r);
        let r2 = Mat3::from_row_slice(&r.r);
        assert!((r1 * r1.transpose() - Mat3::identity()).norm() < 1e-12);
        let t = r1 * rig.translation;
        assert!(t.y.abs() < 1e-12 && t.z.abs() < 1e-12 && t.x > 0.0);
        // The ROS importer recovers the rig from the pair.
        assert!((r1.transpose() * r2 - rig.rotation).norm() < 1e-12);
        let back: CameraInfo = decode_cdr(&encode_cdr(&r).unwrap()).unwrap();
        assert_eq!(back, r);
    }

    #[test]
    fn schemas_name_every_dependency() {
        let pc = schema("sensor_msgs/msg/PointCloud2").unwrap();
        for dep in [
            "MSG: std_msgs/Header",
            "MSG: builtin_interfaces/Time",
            "MSG: sensor_msgs/PointField",
        ] {
            assert!(pc.contains(dep), "{dep}");
        }
        let d = schema("diagnostic_msgs/msg/DiagnosticArray").unwrap();
        assert!(d.contains("MSG: diagnostic_msgs/KeyValue"));
        assert!(schema("tf2_msgs/msg/TFMessage")
            .unwrap()
            .contains("MSG: geometry_msgs/Quaternion"));
        assert!(schema("std_msgs/msg/String").is_none());
    }
}
