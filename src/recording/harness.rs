//! Recordings of the independent simulation harness (`../shared/harness`, a NumPy renderer written
//! apart from gelstereo) converted into ours, so that every accuracy figure can also be measured on
//! images we did not render.
//!
//! What is read from its `scene.json`, and what is not:
//! - **Read:** the cameras (`K`, `dist`, the stereo `R`, `T`: an in-air stereo calibration a user
//!   would have), the design constants (`design`: plate and gel thickness, cap radius, shell radii
//!   and semi-axes, the dome's axis), the marker layout in its sensor frame (`markers.Q_sensor`,
//!   `radius_mm`) and the board (`checkerboard`). That is the sensor's drawing.
//! - **Not read into the configuration:** `true_params`, `layers`, `contact_surface` and
//!   `sensor_to_left` (the assembled sensor's poses and indices). The configuration takes its
//!   nominal values, bounds and UMMR weights from our built-in configuration of the same design,
//!   exactly as a user would start. `true_params` go only into the recording's `true_values`,
//!   which evaluation uses for the oracle and nothing else.
//!
//! Where the harness's sensor frame depends on the assembled sensor (the flat designs put its
//! origin on the contact surface "between the views", which moves with the true plate pose), the
//! layout is placed by the same rule at the nominal values: the mean of the two optical axes' hits
//! on the contact (Tip) or apex (Palm2.0) plane. The remaining in-plane offset, of the order of the
//! plate's tilt times its distance, is the layout placement that self-calibration estimates (a flat
//! stack does not change under an in-plane shift, so nothing else absorbs it).
//!
//! Conventions of the harness that match ours and need no conversion: the left camera frame (x
//! right, y down, z forward, mm), `p_left = R p_right + T`, pixel (0, 0) at the centre of the
//! top-left pixel, OpenCV's five distortion coefficients, and frame files named
//! `frames/NNNNNN_left.png` / `_right.png`.

use super::{
    CornerTruth, FrameTruth, ImageSize, Layout, MarkerTruth, PoseTruth, ProbeTruth,
    RecordingHeader, RecordingWriter,
};
use crate::config::SensorConfig;
use crate::geometry::math::{Mat3, Real, Vec2, Vec3};
use crate::sensor::Values;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Largest `scene.json` or truth file read (bytes): a scene of a few thousand markers is well
/// under a megabyte.
pub const MAX_JSON_BYTES: u64 = 64 << 20;
/// Most frames converted from one harness run.
pub const MAX_FRAMES: usize = 100_000;

#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    #[error("{}: {reason}", path.display())]
    File { path: PathBuf, reason: String },
    #[error("{}: {reason}", path.display())]
    Scene { path: PathBuf, reason: String },
    #[error("frame {index}: {reason}")]
    Frame { index: usize, reason: String },
    #[error(transparent)]
    Recording(#[from] super::RecordingError),
}

#[derive(Debug, Deserialize)]
struct Scene {
    sensor: String,
    scene: String,
    #[serde(default)]
    seed: Option<i64>,
    cameras: Vec<Camera>,
    stereo: Stereo,
    design: BTreeMap<String, serde_json::Value>,
    markers: Markers,
    checkerboard: Board,
    #[serde(default)]
    true_params: BTreeMap<String, Real>,
    frames: Vec<FrameFiles>,
    #[serde(default)]
    render: Option<serde_json::Value>,
}

#[derive(Debug, Deserialize)]
struct Camera {
    #[serde(rename = "K")]
    k: [[Real; 3]; 3],
    dist: Vec<Real>,
    width: u32,
    height: u32,
}

#[derive(Debug, Deserialize)]
struct Stereo {
    #[serde(rename = "R")]
    r: [[Real; 3]; 3],
    #[serde(rename = "T")]
    t: [Real; 3],
}

#[derive(Debug, Deserialize)]
struct Markers {
    #[serde(rename = "Q_sensor")]
    q_sensor: Vec<[Real; 3]>,
    radius_mm: Real,
}

#[derive(Debug, Deserialize)]
struct Board {
    squares: [u32; 2],
    square_mm: Real,
}

#[derive(Debug, Deserialize)]
struct FrameFiles {
    left: String,
    right: String,
    truth: String,
}

#[derive(Debug, Deserialize)]
struct Truth {
    #[serde(default)]
    points: Vec<TruthPoint>,
    #[serde(default)]
    board_pose: Option<BoardPose>,
}

#[derive(Debug, Deserialize)]
struct TruthPoint {
    id: u32,
    xyz: [Real; 3],
    left: Option<[Real; 2]>,
    right: Option<[Real; 2]>,
    #[serde(default)]
    ij: Option<[u32; 2]>,
    #[serde(default)]
    depth_mm: Option<Real>,
    #[serde(default)]
    surface_point: Option<[Real; 3]>,
}

#[derive(Debug, Deserialize)]
struct BoardPose {
    #[serde(rename = "R")]
    r: [[Real; 3]; 3],
    t: [Real; 3],
}

/// A converted harness run: our sensor configuration (TOML) and what the recording holds.
#[derive(Clone, Debug)]
pub struct Converted {
    /// The sensor configuration, as TOML text (also embedded in the recording).
    pub config: String,
    pub scene: String,
    pub frames: usize,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, HarnessError> {
    let file_err = |reason: String| HarnessError::File {
        path: path.to_path_buf(),
        reason,
    };
    let text = crate::limits::read_to_string(path, MAX_JSON_BYTES)
        .map_err(|e| file_err(format!("cannot read: {e}")))?;
    crate::limits::json_from_str(&text).map_err(|e| file_err(format!("not a harness file: {e}")))
}

fn mat(m: &[[Real; 3]; 3]) -> Mat3 {
    Mat3::from_fn(|i, j| m[i][j])
}

/// Our built-in configuration of a harness sensor's design, for its nominal values.
fn design_of(sensor: &str) -> Option<&'static str> {
    match sensor {
        "tip" => Some("tip"),
        "palm2" => Some("palm2"),
        "palm1" => Some("palm1"),
        "biotip" => Some("biotip"),
        _ => None,
    }
}

/// A value of the harness's `design` table that is missing or not what it must be.
#[derive(Debug, thiserror::Error)]
enum DesignValue {
    #[error("`design.{0}` is missing or not a finite number")]
    Number(String),
    #[error("`design.{0}` is missing or not three finite numbers")]
    Vector(String),
}

fn num(design: &BTreeMap<String, serde_json::Value>, key: &str) -> Result<Real, DesignValue> {
    design
        .get(key)
        .and_then(serde_json::Value::as_f64)
        .filter(|x| x.is_finite())
        .ok_or_else(|| DesignValue::Number(key.to_string()))
}

fn vec3(design: &BTreeMap<String, serde_json::Value>, key: &str) -> Result<Vec3, DesignValue> {
    let v: Option<[Real; 3]> = design
        .get(key)
        .and_then(|v| serde_json::from_value(v.clone()).ok());
    v.filter(|a| a.iter().all(|x| x.is_finite()))
        .map(Vec3::from)
        .ok_or_else(|| DesignValue::Vector(key.to_string()))
}

/// `z` axis `zdir`, `x` axis the camera's x projected (the harness's `rotation_from_z_axis`, which
/// is also how our plane frame builds {S}).
fn frame_from_z(zdir: &Vec3) -> Mat3 {
    let z = zdir.normalize();
    let x = (Vec3::x() - z * z.x).normalize();
    let y = z.cross(&x);
    Mat3::from_columns(&[x, y, z])
}

/// Where the two cameras' optical axes meet the plane `n . p = d`, averaged (in air): the flat
/// designs' "between the views".
fn between_the_views(n: &Vec3, d: Real, right_r: &Mat3, right_t: &Vec3) -> Vec3 {
    let hit = |o: Vec3, dir: Vec3| o + dir * ((d - n.dot(&o)) / n.dot(&dir));
    let left = hit(Vec3::zeros(), Vec3::z());
    let right = hit(*right_t, right_r * Vec3::z());
    0.5 * (left + right)
}

fn fmt3(v: &Vec3) -> String {
    format!("[{:?}, {:?}, {:?}]", v.x, v.y, v.z)
}

/// The sensor configuration of a harness scene (see the module documentation for what it reads).
fn config_toml(s: &Scene, path: &Path) -> Result<String, HarnessError> {
    let bad = |reason: String| HarnessError::Scene {
        path: path.to_path_buf(),
        reason,
    };
    let design = design_of(&s.sensor).ok_or_else(|| {
        bad(format!(
            "sensor `{}` is not one of the designs this adapter knows (tip, palm2, palm1, biotip)",
            s.sensor
        ))
    })?;
    let nominal = SensorConfig::builtin(design).expect("built-in design");
    if s.cameras.len() != 2 {
        return Err(bad(format!(
            "{} cameras; a stereo pair has 2",
            s.cameras.len()
        )));
    }
    let mut text = format!(
        "# Sensor `{}` of the independent simulation harness, converted by `gelstereo convert`:\n\
         # cameras, design constants and marker layout from its scene.json; nominal values,\n\
         # bounds and weights from gelstereo's built-in `{design}` configuration.\n\n\
         [sensor]\nname = \"harness {}\"\nid = \"harness-{}\"\ndesign = \"{design}\"\n\n",
        s.sensor, s.sensor, s.sensor
    );
    for (side, c) in ["left", "right"].iter().zip(&s.cameras) {
        if c.k[0][1] != 0.0 || c.k[1][0] != 0.0 || c.k[2] != [0.0, 0.0, 1.0] {
            return Err(bad(format!(
                "the {side} camera's K has skew or is not a pinhole matrix"
            )));
        }
        if c.dist.len() > 5 || c.dist.iter().any(|x| !x.is_finite()) {
            return Err(bad(format!(
                "the {side} camera's distortion is not OpenCV's five coefficients"
            )));
        }
        text += &format!(
            "[cameras.{side}]\nwidth = {}\nheight = {}\nfx = {:?}\nfy = {:?}\ncx = {:?}\ncy = {:?}\n\
             distortion = {:?}\n\n",
            c.width, c.height, c.k[0][0], c.k[1][1], c.k[0][2], c.k[1][2], c.dist
        );
    }
    let r = mat(&s.stereo.r);
    let t = Vec3::from(s.stereo.t);
    text += &format!(
        "[cameras.extrinsics]\nrotation = [{}, {}, {}]\ntranslation = {}\n\n",
        fmt3(&r.row(0).transpose()),
        fmt3(&r.row(1).transpose()),
        fmt3(&r.row(2).transpose()),
        fmt3(&t)
    );
    let values = &nominal.values;
    let mut values_toml = String::new();
    for name in nominal.design.frame.value_names() {
        if let Ok(x) = values.get(name) {
            values_toml += &format!("{name} = {x:?}\n");
        }
    }
    for name in nominal.design.index_names() {
        values_toml += &format!("{name} = {:?}\n", values.get(&name).expect("index value"));
    }
    let d = &s.design;
    let q: Vec<Vec3> = s.markers.q_sensor.iter().map(|p| Vec3::from(*p)).collect();
    if q.iter().any(|p| !p.iter().all(|x| x.is_finite())) {
        return Err(bad(
            "`markers.Q_sensor` holds a number that is not finite".into()
        ));
    }
    // Surfaces, contact and the layout in {S}.
    let (frame, surfaces, contact, layout): (&str, String, String, Vec<Vec3>) = match design {
        "tip" | "palm2" => {
            let tp = num(d, "plate_thickness").map_err(|e| bad(e.to_string()))?;
            let (zx, zy, dxy) = (
                values.get("z_x").expect("z_x"),
                values.get("z_y").expect("z_y"),
                values.get("d_xy").expect("d_xy"),
            );
            let n = Vec3::new(zx, zy, (1.0 - zx * zx - zy * zy).sqrt());
            let surfaces = format!(
                "[[refraction.surfaces]]\nname = \"plate inner face\"\n\
                 shape = {{ type = \"plane\", offset = 0.0 }}\nmedium = \"mu1\"\n\n\
                 [[refraction.surfaces]]\nname = \"plate outer face / gel\"\n\
                 shape = {{ type = \"plane\", offset = {tp:?} }}\nmedium = \"mu2\"\n\n"
            );
            // The origin of the harness's sensor frame in ours: on the contact (Tip) or apex
            // (Palm2.0) plane, between the views, at the nominal values.
            let (top, contact) = if design == "tip" {
                let tg = num(d, "gel_thickness").map_err(|e| bad(e.to_string()))?;
                let top = tp + tg;
                (
                    top,
                    format!("shape = {{ type = \"plane\", offset = {top:?} }}"),
                )
            } else {
                let tg = num(d, "gel_thickness_at_apex").map_err(|e| bad(e.to_string()))?;
                (tp + tg, String::new())
            };
            let origin_c = between_the_views(&n, dxy + top, &r, &t);
            let s_rot = frame_from_z(&n);
            let origin = s_rot.transpose() * (origin_c - n * dxy);
            let contact = if design == "tip" {
                contact
            } else {
                let rc = num(d, "cap_radius").map_err(|e| bad(e.to_string()))?;
                let c = Vec3::new(origin.x, origin.y, top - rc);
                format!(
                    "shape = {{ type = \"sphere\", radius = {rc:?}, center = {}, hemisphere = true }}",
                    fmt3(&c)
                )
            };
            let layout = q.iter().map(|p| p + origin).collect();
            ("plane", surfaces, contact, layout)
        }
        "palm1" => {
            let axis = vec3(d, "dome_axis_left").map_err(|e| bad(e.to_string()))?;
            let rd = frame_from_z(&axis);
            let a = rd.column(2).into_owned();
            let clip = format!("clips = [{{ normal = {}, offset = 0.0 }}]", fmt3(&(-a)));
            let mut surfaces = String::new();
            for (key, name, medium) in [
                ("r1", "inner layer inner face", "mu1"),
                ("r2", "acrylic shell inner face", "mu2"),
                ("r3", "acrylic shell outer face / gel", "mu1"),
            ] {
                let radius = num(d, key).map_err(|e| bad(e.to_string()))?;
                surfaces += &format!(
                    "[[refraction.surfaces]]\nname = \"{name}\"\n\
                     shape = {{ type = \"sphere\", radius = {radius:?}, {clip} }}\nmedium = \"{medium}\"\n\n"
                );
            }
            let rc = num(d, "r_contact").map_err(|e| bad(e.to_string()))?;
            let contact = format!("shape = {{ type = \"sphere\", radius = {rc:?}, {clip} }}");
            let layout = q.iter().map(|p| rd * p).collect();
            ("origin", surfaces, contact, layout)
        }
        _ => {
            let e1 = vec3(d, "inner_semi_axes").map_err(|e| bad(e.to_string()))?;
            let e2 = vec3(d, "shell_outer_semi_axes").map_err(|e| bad(e.to_string()))?;
            let e3 = vec3(d, "contact_semi_axes").map_err(|e| bad(e.to_string()))?;
            let surfaces = format!(
                "[[refraction.surfaces]]\nname = \"shell inner face\"\n\
                 shape = {{ type = \"ellipsoid\", semi_axes = {}, hemisphere = true }}\nmedium = \"mu1\"\n\n\
                 [[refraction.surfaces]]\nname = \"shell outer face / gel\"\n\
                 shape = {{ type = \"ellipsoid\", semi_axes = {}, hemisphere = true }}\nmedium = \"mu2\"\n\n",
                fmt3(&e1),
                fmt3(&e2)
            );
            let contact = format!(
                "shape = {{ type = \"ellipsoid\", semi_axes = {}, hemisphere = true }}",
                fmt3(&e3)
            );
            // Its sensor frame is the ellipsoids' own, as ours.
            ("origin", surfaces, contact, q.clone())
        }
    };
    text += &format!("[refraction]\nframe = \"{frame}\"\n\n[refraction.values]\n{values_toml}\n");
    text += &surfaces;
    text += &format!("[contact]\n{contact}\n\n");
    text += "[markers]\nlayout = \"list\"\n";
    text += &format!("dot_radius = {:?}\npositions = [\n", s.markers.radius_mm);
    for p in &layout {
        text += &format!("  {},\n", fmt3(p));
    }
    text += "]\n\n";
    let (w1, w2) = nominal.ummr_weights;
    text += &format!(
        "[calibration]\nummr_weights = [{w1:?}, {w2:?}]\nboard = {{ cols = {}, rows = {}, square = {:?} }}\n",
        s.checkerboard.squares[0], s.checkerboard.squares[1], s.checkerboard.square_mm
    );
    Ok(text)
}

fn frame_truth(t: Truth, scene: &str) -> FrameTruth {
    let v2 = |p: Option<[Real; 2]>| p.map(|p| Vec2::new(p[0], p[1]));
    let mut out = FrameTruth::default();
    match scene {
        "checkerboard" => {
            out.corners = t
                .points
                .iter()
                .filter_map(|p| {
                    let [col, row] = p.ij?;
                    Some(CornerTruth {
                        row,
                        col,
                        position: Vec3::from(p.xyz),
                        left: v2(p.left),
                        right: v2(p.right),
                    })
                })
                .collect();
            out.board_pose = t
                .board_pose
                .map(|b| PoseTruth::new(&mat(&b.r), Vec3::from(b.t)));
        }
        "probe" => {
            out.probe = t.points.first().map(|p| ProbeTruth {
                position: Vec3::from(p.xyz),
                left: v2(p.left),
                right: v2(p.right),
                depth_mm: p.depth_mm.unwrap_or(0.0),
                surface_point: p.surface_point.map_or(Vec3::from(p.xyz), Vec3::from),
            });
        }
        _ => {
            out.markers = t
                .points
                .iter()
                .map(|p| MarkerTruth {
                    id: p.id,
                    position: Vec3::from(p.xyz),
                    left: v2(p.left),
                    right: v2(p.right),
                })
                .collect();
        }
    }
    out
}

/// Converts the harness run in `dir` into a recording at `out` (replacing one there if
/// `overwrite`), frames and truth included; at most `max_frames` frames.
pub fn convert(
    dir: &Path,
    out: &Path,
    max_frames: usize,
    overwrite: bool,
    mut progress: impl FnMut(usize, usize),
) -> Result<Converted, HarnessError> {
    let scene_path = dir.join("scene.json");
    if !dir.exists() {
        return Err(HarnessError::Scene {
            path: dir.to_path_buf(),
            reason: "no such file or directory".into(),
        });
    }
    if !dir.is_dir() || !scene_path.is_file() {
        return Err(HarnessError::Scene {
            path: dir.to_path_buf(),
            reason: "not a run of the harness (a directory with scene.json, frames/ and truth/, \
                     from `sim.py --out DIR`)"
                .into(),
        });
    }
    let s: Scene = read_json(&scene_path)?;
    let config = config_toml(&s, &scene_path)?;
    // Our own reader must take what we wrote.
    let cfg = SensorConfig::from_toml(&config, &scene_path).map_err(|e| HarnessError::Scene {
        path: scene_path.clone(),
        reason: format!("the converted configuration is invalid: {e}"),
    })?;
    let n = s.frames.len().min(max_frames).min(MAX_FRAMES);
    if n == 0 {
        return Err(HarnessError::Scene {
            path: scene_path,
            reason: "it lists no frames".into(),
        });
    }
    let cam = cfg.rig.left;
    let mut true_values = Values::default();
    for (k, v) in &s.true_params {
        true_values.set(k, *v);
    }
    let header = RecordingHeader {
        sensor_config: config.clone(),
        image: ImageSize {
            width: cam.width,
            height: cam.height,
        },
        frame_rate: 30.0,
        layout: Layout::Pair,
        scene: Some(s.scene.clone()),
        true_values: Some(true_values),
        simulation: Some({
            let mut sim = serde_json::json!({
                "renderer": "independent harness (../shared/harness)",
                "harness_dir": dir.display().to_string(),
                "seed": s.seed,
                "render": s.render,
            });
            // The harness's checkerboard scene presses its boards into the gel at a pose of
            // its own (its README), never laid on the contact: the joint calibration must free
            // their poses rather than hold them to a flat contact plane.
            if s.scene == "checkerboard" {
                sim["boards_on_contact"] = serde_json::Value::Bool(false);
            }
            sim
        }),
    };
    let mut w = RecordingWriter::create(out, header, overwrite)?;
    for (i, f) in s.frames.iter().take(n).enumerate() {
        let frame_err = |reason: String| HarnessError::Frame { index: i, reason };
        // Read as our own frames are: a regular PNG file of the cameras' size, capped.
        let load = |name: &str| -> Result<image::GrayImage, HarnessError> {
            super::read_frame_png(i, &dir.join(name), cam.width, cam.height).map_err(|e| match e {
                super::RecordingError::Frame { file, reason, .. } => {
                    frame_err(format!("{}: {reason}", file.display()))
                }
                e => frame_err(e.to_string()),
            })
        };
        let (left, right) = (load(&f.left)?, load(&f.right)?);
        let truth: Truth = read_json(&dir.join(&f.truth))?;
        let truth = frame_truth(truth, &s.scene);
        w.write_frame(i as Real / 30.0, &left, &right, Some(&truth))?;
        progress(i + 1, n);
    }
    w.finish()?;
    Ok(Converted {
        config,
        scene: s.scene,
        frames: n,
    })
}
