//! Importers for in-air stereo calibrations that people already have, and writers for the same
//! formats.
//!
//! | Loader            | Format                                   | Extrinsics convention in the file      | Units |
//! |-------------------|------------------------------------------|----------------------------------------|-------|
//! | [`load_opencv`]   | `cv::FileStorage` YAML or JSON, or plain YAML lists (`stereoCalibrate`'s K1 D1 K2 D2 R T) | `X2 = R X1 + T` (left to right) | mm unless told (`unit_scale`) |
//! | [`load_kalibr`]   | Kalibr camchain YAML (`cam0`, `cam1`)     | `T_cn_cnm1`: cam0 to cam1 coordinates   | m     |
//! | [`load_ros_pair`] | two ROS `camera_info` YAML files          | from the rectification, or an extrinsics file | m (P's Tx) |
//!
//! Everything is converted to the crate's convention ([`StereoRig`]): the rotation and translation
//! take right-camera coordinates to left-camera coordinates, `X_left = R X_right + T`, with `T` the
//! right camera centre in the left frame in millimetres.
//!
//! Every error names the file, and the key where there is one
//! (`left.yaml: key camera_matrix.data: expected 9 numbers, got 8`). Nothing here panics on a
//! user's file.
//!
//! Format notes worth knowing:
//! - `cv::FileStorage` YAML starts with `%YAML:1.0`, which YAML 1.2 parsers reject; the line is
//!   blanked (not removed, so error line numbers stay right). Matrices are tagged
//!   `!!opencv-matrix`; tags are ignored. Integral doubles are written `452.` (valid YAML 1.2).
//!   OpenCV XML storage is not supported.
//! - OpenCV's JSON writer uses `452.0` and `%.16e`; YAML vs JSON is chosen by content (a first
//!   non-blank `{` means JSON), not by the file extension.
//! - ROS's `camera_calibration` writes every number with `%8f` (six decimals), so its rectification
//!   matrices are orthonormal only to a few 1e-6. They are accepted to 1e-5 and projected onto the
//!   nearest rotation. It also writes `cols: 5` for eight rational-model coefficients, so the
//!   declared shape of `distortion_coefficients` is not checked against its data.

// `Problem`: this file's old name for `InvalidValue`, until it is renamed here too.
use super::error::InvalidValue as Problem;
use crate::geometry::camera::{Camera, Distortion, StereoRig};
use crate::geometry::math::{check_rotation, Mat3, Real, Rot3, Vec3};
use std::fmt::{self, Write as _};
use std::path::{Path, PathBuf};

// ------------------------------------------------------------------------------------------------
// Errors

/// An import failure. The message always names the file, and the key where there is one.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The file could not be read.
    #[error("{}: cannot read: {source}", file.display())]
    Read {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file is not valid YAML / JSON (or is truncated); `key` is the top-level key the error
    /// is in, when it can be told.
    #[error("{}: {}{message}", file.display(), KeyPrefix(key.as_deref()))]
    Syntax {
        file: PathBuf,
        key: Option<String>,
        message: String,
    },
    /// One or more bad or missing values, each with its dotted key.
    #[error("{}", ProblemList(file, problems))]
    Invalid {
        file: PathBuf,
        problems: Vec<Problem>,
    },
    /// A problem that belongs to no single key.
    #[error("{}: {reason}", file.display())]
    Bad { file: PathBuf, reason: String },
}

impl ImportError {
    /// The file the error is about.
    pub fn file(&self) -> &Path {
        match self {
            ImportError::Read { file, .. }
            | ImportError::Syntax { file, .. }
            | ImportError::Invalid { file, .. }
            | ImportError::Bad { file, .. } => file,
        }
    }

    /// The (first) key the error is about, if any.
    pub fn key(&self) -> Option<&str> {
        match self {
            ImportError::Syntax { key, .. } => key.as_deref(),
            ImportError::Invalid { problems, .. } => problems.first().map(|p| p.key.as_str()),
            _ => None,
        }
    }

    fn invalid(file: &Path, key: impl Into<String>, reason: impl Into<String>) -> Self {
        ImportError::Invalid {
            file: file.to_path_buf(),
            problems: vec![Problem::new(key, reason)],
        }
    }

    fn bad(file: &Path, reason: impl Into<String>) -> Self {
        ImportError::Bad {
            file: file.to_path_buf(),
            reason: reason.into(),
        }
    }
}

struct KeyPrefix<'a>(Option<&'a str>);

impl fmt::Display for KeyPrefix<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Some(k) => write!(f, "key {k}: "),
            None => Ok(()),
        }
    }
}

struct ProblemList<'a>(&'a PathBuf, &'a [Problem]);

impl fmt::Display for ProblemList<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: ", self.0.display())?;
        for (i, p) in self.1.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(f, "key {}: {}", p.key, p.reason)?;
        }
        Ok(())
    }
}

// ------------------------------------------------------------------------------------------------
// Public loaders

/// Loads an OpenCV `stereoCalibrate` result: `K1`, `D1`, `K2`, `D2`, `R`, `T`.
///
/// Accepted:
/// - `cv::FileStorage` YAML (`%YAML:1.0`, `!!opencv-matrix` with `rows`, `cols`, `dt`, `data`) and
///   JSON (`{"K1": {"type_id": "opencv-matrix", ...}}`), told apart by content;
/// - plain YAML: nested lists (`K1: [[..], [..], [..]]`) or flat lists of 9 / 3 numbers;
/// - the names `M1`/`M2` (OpenCV's `stereo_calib` sample), `cameraMatrix1`/`distCoeffs1`, and any
///   letter case (`k1`, `r`, `t`);
/// - `R` as a 3x3 matrix or a Rodrigues 3-vector;
/// - `D` with 4 or 5 coefficients, or 8 / 12 / 14 if every coefficient past k3 is zero (the
///   rational, thin-prism and tilted models are not supported).
///
/// `R`, `T` follow OpenCV (`X2 = R X1 + T`, camera 1 = left) and are inverted here. `T` is
/// multiplied by `unit_scale` (1 for a file in mm, 1000 for metres); a file with a `unit` key
/// (`mm` or `m`) must agree with it. The image size is read from `imageSize` / `image_size`
/// (`[width, height]`), `width` + `height` or `image_width` + `image_height`, else taken from
/// `image_size`, which must agree with the file when both are given. `imageSize2` may give a
/// different right-camera size.
pub fn load_opencv(
    path: &Path,
    image_size: Option<(u32, u32)>,
    unit_scale: f64,
) -> Result<StereoRig, ImportError> {
    opencv_from_doc(&Doc::load(path)?, image_size, unit_scale)
}

fn opencv_from_doc(
    doc: &Doc,
    image_size: Option<(u32, u32)>,
    unit_scale: f64,
) -> Result<StereoRig, ImportError> {
    let path = doc.file.as_path();
    if !(unit_scale > 0.0 && unit_scale.is_finite()) {
        return Err(ImportError::bad(
            path,
            format!("unit scale {unit_scale} must be positive"),
        ));
    }
    if let Some(scale) = doc.unit_key()? {
        if (scale - unit_scale).abs() > 1e-12 * unit_scale {
            let (file_unit, given) = (unit_name(scale), unit_name(unit_scale));
            return Err(ImportError::invalid(
                path,
                doc.key_as_written("unit", &["unit"]),
                format!(
                    "the file says its translation is in {file_unit} but the import says {given} \
                     (set `unit = \"{file_unit}\"` in the [cameras] table)"
                ),
            ));
        }
    }
    if doc.find(&K_NAMES[0]).is_none() && doc.find(&K_NAMES[1]).is_none() {
        return Err(ImportError::invalid(
            path,
            "K1",
            format!(
                "missing: no camera matrices K1 and K2 (or M1 and M2): not an OpenCV stereo \
                 calibration{}",
                doc.format_hint(Format::OpenCv)
            ),
        ));
    }
    // Size problems are listed after the cameras'.
    let mut size_problems = Vec::new();
    let size = opencv_image_size(doc, image_size, &mut size_problems);
    let size2 = doc
        .find(&["imageSize2", "image_size_2", "image_size2"])
        .and_then(|(k, n)| match size_pair(k, n) {
            Ok(s) => Some(s),
            Err(p) => {
                size_problems.push(p);
                None
            }
        });
    let mut problems = Vec::new();
    let left = opencv_camera(doc, 1, size, &mut problems);
    let right = opencv_camera(doc, 2, size2.or(size), &mut problems);
    let ext = opencv_extrinsics(doc, unit_scale, &mut problems);
    problems.append(&mut size_problems);
    if !problems.is_empty() {
        return Err(doc.problems(problems));
    }
    match (left, right, ext) {
        (Some(left), Some(right), Some((rotation, translation))) => Ok(StereoRig {
            left,
            right,
            rotation,
            translation,
        }),
        _ => Err(ImportError::bad(path, "incomplete calibration")),
    }
}

/// Loads a Kalibr camchain (`camchain.yaml` or `camchain-imucam.yaml`): `cam0` is the left camera,
/// `cam1` the right.
///
/// Each camera needs `camera_model: pinhole`, `intrinsics: [fu, fv, pu, pv]`,
/// `distortion_model: radtan` (`distortion_coeffs: [k1, k2, r1, r2]`, read as k1, k2, p1, p2 with
/// k3 = 0) or `none`, and `resolution: [w, h]`. `cam1.T_cn_cnm1` (4x4, metres) maps cam0
/// coordinates to cam1 coordinates and is inverted here. Other keys (`cam_overlaps`, `rostopic`,
/// `T_cam_imu`, ...) and further cameras are ignored.
pub fn load_kalibr(path: &Path) -> Result<StereoRig, ImportError> {
    kalibr_from_doc(&Doc::load(path)?)
}

fn kalibr_from_doc(doc: &Doc) -> Result<StereoRig, ImportError> {
    let path = doc.file.as_path();
    if doc.find(&["cam0"]).is_none() && doc.find(&["cam1"]).is_none() {
        return Err(ImportError::invalid(
            path,
            "cam0",
            format!(
                "missing: no cameras cam0 and cam1: not a Kalibr camchain{}",
                doc.format_hint(Format::Kalibr)
            ),
        ));
    }
    let mut problems = Vec::new();
    let left = kalibr_camera(doc, "cam0", &mut problems);
    let right = kalibr_camera(doc, "cam1", &mut problems);
    let ext = kalibr_extrinsics(doc, &mut problems);
    if !problems.is_empty() {
        return Err(doc.problems(problems));
    }
    match (left, right, ext) {
        (Some(left), Some(right), Some((rotation, translation))) => Ok(StereoRig {
            left,
            right,
            rotation,
            translation,
        }),
        _ => Err(ImportError::bad(path, "incomplete camchain")),
    }
}

/// Loads two ROS `camera_info` YAML files (as written by `camera_calibration` or
/// `camera_info_manager`): `image_width`, `image_height`, `camera_matrix`, `distortion_model`
/// (`plumb_bob`, or `rational_polynomial` whose k4..k6 are zero; a file without the key is read as
/// `plumb_bob`), `distortion_coefficients`, `rectification_matrix`, `projection_matrix`.
///
/// The extrinsics come from `extrinsics` when given: `R` and `T` in any form [`load_opencv`]
/// accepts, in OpenCV's convention (left to right), in **millimetres** unless the file has the key
/// `unit: m` (no guessing from the magnitude). Otherwise they are derived from a rectified stereo
/// calibration: with `R1`, `R2` the rectification matrices and `t_i = K_i'^-1 P_i[:, 3]` (for the
/// usual `P_right = [fx' 0 cx' Tx; 0 fy' cy' 0; 0 0 1 0]`, `t_right = (Tx / fx', 0, 0)` and the
/// baseline is `B = -Tx / fx'` metres), the right-to-left rotation is `R1^T R2` and the
/// translation `R1^T (t_left - t_right)`, converted to mm. Identity rectifications with `Tx = 0`
/// (two monocular calibrations) carry no extrinsics, which is an error.
pub fn load_ros_pair(
    left: &Path,
    right: &Path,
    extrinsics: Option<&Path>,
) -> Result<StereoRig, ImportError> {
    let l = Doc::load(left)?;
    let r = Doc::load(right)?;
    let e = extrinsics.map(Doc::load).transpose()?;
    ros_from_docs(&l, &r, e.as_ref())
}

fn ros_from_docs(l: &Doc, r: &Doc, e: Option<&Doc>) -> Result<StereoRig, ImportError> {
    let l = RosInfo::from_doc(l)?;
    let r = RosInfo::from_doc(r)?;
    let (rotation, translation) = match e {
        Some(doc) => {
            let scale = doc.unit_key()?.unwrap_or(1.0);
            let mut problems = Vec::new();
            match opencv_extrinsics(doc, scale, &mut problems) {
                Some(x) if problems.is_empty() => x,
                _ => return Err(doc.problems(problems)),
            }
        }
        None => ros_extrinsics(&l, &r)?,
    };
    Ok(StereoRig {
        left: l.camera,
        right: r.camera,
        rotation,
        translation,
    })
}

// ------------------------------------------------------------------------------------------------
// Public writers

/// A ROS `camera_info` YAML file for one camera, with identity rectification and `P = [K | 0]`
/// (what `camera_calibration` writes for a monocular calibration). Numbers are written to full
/// precision; [`load_ros_pair`] reads two of these back given an extrinsics file.
pub fn ros_camera_info_yaml(cam: &Camera, camera_name: &str) -> String {
    let k = cam.k();
    let km: Vec<Real> = (0..9).map(|i| k[(i / 3, i % 3)]).collect();
    let p = [
        cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
    ];
    let ident = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let list = |v: &[Real]| {
        v.iter()
            .map(|&x| yaml_float(x))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut s = String::new();
    let _ = writeln!(s, "image_width: {}", cam.width);
    let _ = writeln!(s, "image_height: {}", cam.height);
    let _ = writeln!(s, "camera_name: {}", yaml_string(camera_name));
    let _ = writeln!(
        s,
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{}]",
        list(&km)
    );
    let _ = writeln!(s, "distortion_model: plumb_bob");
    let _ = writeln!(
        s,
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [{}]",
        list(&cam.distortion.to_array())
    );
    let _ = writeln!(
        s,
        "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [{}]",
        list(&ident)
    );
    let _ = writeln!(
        s,
        "projection_matrix:\n  rows: 3\n  cols: 4\n  data: [{}]",
        list(&p)
    );
    s
}

/// An OpenCV `cv::FileStorage` YAML stereo calibration (`%YAML:1.0`, `imageSize`, `K1`, `D1`,
/// `K2`, `D2`, `R`, `T`) in OpenCV's convention (`X2 = R X1 + T`) with `T` in millimetres, plus
/// `unit: mm`. Numbers are written as OpenCV writes them (`%.16e`, exact). [`load_opencv`] reads it
/// back; it also serves as the extrinsics file of [`load_ros_pair`].
pub fn opencv_stereo_yaml(rig: &StereoRig) -> String {
    let r = rig.rotation.transpose();
    let t = -(rig.rotation.transpose() * rig.translation);
    let mut s = String::from("%YAML:1.0\n---\n");
    let size = |w: u32, h: u32| format!("[ {w}, {h} ]");
    let _ = writeln!(s, "imageSize: {}", size(rig.left.width, rig.left.height));
    if (rig.right.width, rig.right.height) != (rig.left.width, rig.left.height) {
        let _ = writeln!(s, "imageSize2: {}", size(rig.right.width, rig.right.height));
    }
    let row_major = |m: &Mat3| (0..9).map(|i| m[(i / 3, i % 3)]).collect::<Vec<_>>();
    opencv_matrix(&mut s, "K1", 3, 3, &row_major(&rig.left.k()));
    opencv_matrix(&mut s, "D1", 1, 5, &rig.left.distortion.to_array());
    opencv_matrix(&mut s, "K2", 3, 3, &row_major(&rig.right.k()));
    opencv_matrix(&mut s, "D2", 1, 5, &rig.right.distortion.to_array());
    opencv_matrix(&mut s, "R", 3, 3, &row_major(&r));
    opencv_matrix(&mut s, "T", 3, 1, t.as_slice());
    s.push_str("unit: mm\n");
    s
}

// ------------------------------------------------------------------------------------------------
// A parsed document: YAML or JSON, as a small tree.

#[derive(Clone, Debug)]
enum Node {
    Null,
    Bool(bool),
    Num(f64),
    Str(String),
    Seq(Vec<Node>),
    Map(Vec<(String, Node)>),
}

impl Node {
    fn describe(&self) -> String {
        match self {
            Node::Null => "nothing".into(),
            Node::Bool(b) => format!("`{b}`"),
            Node::Num(x) => format!("the number {x}"),
            Node::Str(s) => format!("the string `{s}`"),
            Node::Seq(v) => format!("a list of {}", v.len()),
            Node::Map(_) => "a mapping".into(),
        }
    }

    fn get(&self, names: &[&str]) -> Option<(&str, &Node)> {
        let Node::Map(entries) = self else {
            return None;
        };
        for n in names {
            if let Some((k, v)) = entries.iter().find(|(k, _)| k == n) {
                return Some((k, v));
            }
        }
        for n in names {
            if let Some((k, v)) = entries.iter().find(|(k, _)| k.eq_ignore_ascii_case(n)) {
                return Some((k, v));
            }
        }
        None
    }

    fn from_yaml(v: serde_yaml_ng::Value) -> Node {
        use serde_yaml_ng::Value as V;
        match v {
            V::Null => Node::Null,
            V::Bool(b) => Node::Bool(b),
            V::Number(n) => Node::Num(n.as_f64().unwrap_or(f64::NAN)),
            V::String(s) => Node::Str(s),
            V::Sequence(s) => Node::Seq(s.into_iter().map(Node::from_yaml).collect()),
            V::Mapping(m) => Node::Map(
                m.into_iter()
                    .map(|(k, v)| (yaml_key(k), Node::from_yaml(v)))
                    .collect(),
            ),
            // `!!opencv-matrix` and any other tag: the tag carries nothing we need.
            V::Tagged(t) => Node::from_yaml(t.value),
        }
    }

    fn from_json(v: serde_json::Value) -> Node {
        use serde_json::Value as V;
        match v {
            V::Null => Node::Null,
            V::Bool(b) => Node::Bool(b),
            V::Number(n) => Node::Num(n.as_f64().unwrap_or(f64::NAN)),
            V::String(s) => Node::Str(s),
            V::Array(a) => Node::Seq(a.into_iter().map(Node::from_json).collect()),
            V::Object(o) => Node::Map(
                o.into_iter()
                    .map(|(k, v)| (k, Node::from_json(v)))
                    .collect(),
            ),
        }
    }
}

fn yaml_key(k: serde_yaml_ng::Value) -> String {
    use serde_yaml_ng::Value as V;
    match k {
        V::String(s) => s,
        V::Number(n) => n.to_string(),
        V::Bool(b) => b.to_string(),
        V::Tagged(t) => yaml_key(t.value),
        other => format!("{other:?}"),
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Format {
    OpenCv,
    Kalibr,
    Ros,
}

/// A loaded file: its path (for messages) and its top-level mapping.
struct Doc {
    file: PathBuf,
    root: Node,
}

impl Doc {
    fn load(path: &Path) -> Result<Doc, ImportError> {
        let text = crate::limits::read_to_string(path, crate::limits::MAX_CONFIG_BYTES).map_err(
            |source| ImportError::Read {
                file: path.to_path_buf(),
                source,
            },
        )?;
        Self::parse(path, &text)
    }

    fn parse(path: &Path, text: &str) -> Result<Doc, ImportError> {
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let root = match text.trim_start().chars().next() {
            None => return Err(ImportError::bad(path, "the file is empty")),
            Some('{') => parse_json(path, text)?,
            Some('<') => {
                return Err(ImportError::bad(
                    path,
                    "XML is not supported: save the OpenCV FileStorage as .yaml or .json",
                ))
            }
            Some(_) => parse_yaml(path, text)?,
        };
        match root {
            Node::Map(_) => Ok(Doc {
                file: path.to_path_buf(),
                root,
            }),
            Node::Null => Err(ImportError::bad(path, "the file holds no values")),
            other => Err(ImportError::bad(
                path,
                format!(
                    "expected a mapping of keys at the top level, found {}",
                    other.describe()
                ),
            )),
        }
    }

    fn find(&self, names: &[&str]) -> Option<(&str, &Node)> {
        self.root.get(names)
    }

    /// The key as the file spells it, or the first name.
    fn key_as_written(&self, default: &str, names: &[&str]) -> String {
        self.find(names)
            .map(|(k, _)| k.to_string())
            .unwrap_or_else(|| default.to_string())
    }

    fn problems(&self, problems: Vec<Problem>) -> ImportError {
        ImportError::Invalid {
            file: self.file.clone(),
            problems,
        }
    }

    /// The scale to mm named by a `unit` key (`mm` or `m`), if the file has one.
    fn unit_key(&self) -> Result<Option<f64>, ImportError> {
        match self.find(&["unit", "units"]) {
            None => Ok(None),
            Some((_, Node::Str(s))) if s == "mm" || s == "millimetres" || s == "millimeters" => {
                Ok(Some(1.0))
            }
            Some((_, Node::Str(s))) if s == "m" || s == "metres" || s == "meters" => {
                Ok(Some(1000.0))
            }
            Some((k, other)) => Err(ImportError::invalid(
                &self.file,
                k,
                format!("expected `mm` or `m`, found {}", other.describe()),
            )),
        }
    }

    /// A hint when the file looks like one of the other formats.
    fn format_hint(&self, expected: Format) -> &'static str {
        let looks = [
            (Format::Kalibr, self.find(&["cam0", "cam1"]).is_some()),
            (Format::Ros, self.find(&["camera_matrix"]).is_some()),
            (
                Format::OpenCv,
                self.find(&K_NAMES[0]).is_some() || self.find(&K_NAMES[1]).is_some(),
            ),
        ];
        match looks.iter().find(|(f, yes)| *yes && *f != expected) {
            Some((Format::Kalibr, _)) => {
                " (this looks like a Kalibr camchain: use import = \"kalibr\")"
            }
            Some((Format::Ros, _)) => {
                " (this looks like a ROS camera_info file: use import = \"ros\")"
            }
            Some((Format::OpenCv, _)) => {
                " (this looks like an OpenCV stereo file: use import = \"opencv\")"
            }
            None => "",
        }
    }
}

fn parse_json(path: &Path, text: &str) -> Result<Node, ImportError> {
    match serde_json::from_str::<serde_json::Value>(text) {
        Ok(v) => Ok(Node::from_json(v)),
        Err(e) => {
            let truncated = e.classify() == serde_json::error::Category::Eof;
            Err(syntax_error(
                path,
                text,
                "JSON",
                Some(e.line()),
                &e.to_string(),
                truncated,
            ))
        }
    }
}

fn parse_yaml(path: &Path, text: &str) -> Result<Node, ImportError> {
    use serde::Deserialize;
    // cv::FileStorage writes a `%YAML:1.0` directive that YAML 1.2 parsers reject. Blank `%YAML`
    // lines before the first document (keeping the line count, so error positions stay right).
    let mut cleaned = String::with_capacity(text.len());
    let mut in_header = true;
    for line in text.split_inclusive('\n') {
        if in_header && line.starts_with("%YAML") {
            cleaned.push_str(if line.ends_with('\n') { "\n" } else { "" });
            continue;
        }
        let t = line.trim();
        if !(t.is_empty() || t.starts_with('#')) {
            in_header = false;
        }
        cleaned.push_str(line);
    }
    // cv::FileStorage may write several documents ("streams"); OpenCV looks keys up in all of
    // them in order, so merge their top-level keys, earlier documents first.
    let mut merged: Option<Node> = None;
    for de in serde_yaml_ng::Deserializer::from_str(&cleaned) {
        let value = serde_yaml_ng::Value::deserialize(de).map_err(|e| {
            let loc = e.location();
            // At the end of the text: the file stops in the middle of a value.
            let truncated = loc.as_ref().is_some_and(|l| {
                cleaned
                    .get(l.index()..)
                    .is_some_and(|r| r.trim().is_empty())
            });
            syntax_error(
                path,
                &cleaned,
                "YAML",
                loc.map(|l| l.line()),
                &e.to_string(),
                truncated,
            )
        })?;
        let node = Node::from_yaml(value);
        merged = Some(match (merged, node) {
            (None, n) => n,
            (Some(Node::Map(mut a)), Node::Map(b)) => {
                for (k, v) in b {
                    if !a.iter().any(|(ka, _)| *ka == k) {
                        a.push((k, v));
                    }
                }
                Node::Map(a)
            }
            (Some(Node::Null), n) => n,
            (Some(a), _) => a,
        });
    }
    Ok(merged.unwrap_or(Node::Null))
}

/// A syntax error, naming the top-level key it falls in when that can be told from the text.
fn syntax_error(
    path: &Path,
    text: &str,
    what: &str,
    line: Option<usize>,
    message: &str,
    truncated: bool,
) -> ImportError {
    let key = line.and_then(|l| enclosing_key(text, l));
    let hint = if truncated {
        " (the file ends early: is it truncated?)"
    } else {
        ""
    };
    ImportError::Syntax {
        file: path.to_path_buf(),
        key,
        message: format!("not valid {what}: {message}{hint}"),
    }
}

/// The outermost key whose line is at or before `line` (1-based): the top-level entry a syntax
/// error falls in.
fn enclosing_key(text: &str, line: usize) -> Option<String> {
    let key_of = |l: &str| -> Option<(usize, String)> {
        let indent = l.len() - l.trim_start().len();
        let t = l.trim_start();
        let t = t.strip_prefix("- ").unwrap_or(t);
        let (name, rest) = if let Some(q) = t.strip_prefix('"') {
            let end = q.find('"')?;
            (&q[..end], q[end + 1..].trim_start())
        } else {
            let end = t.find(':')?;
            (&t[..end], &t[end..])
        };
        let ok = rest.starts_with(':')
            && !name.is_empty()
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == ' ');
        ok.then(|| (indent, name.to_string()))
    };
    let keys: Vec<(usize, usize, String)> = text
        .lines()
        .enumerate()
        .filter_map(|(i, l)| key_of(l).map(|(ind, k)| (i + 1, ind, k)))
        .collect();
    let top = keys.iter().map(|k| k.1).min()?;
    keys.iter()
        .rev()
        .find(|(l, ind, _)| *l <= line && *ind == top)
        .map(|(_, _, k)| k.clone())
}

// ------------------------------------------------------------------------------------------------
// Numbers, matrices and sizes

/// A list of numbers found under a key, with its declared shape when the file gives one.
struct Array {
    /// `(rows, cols)` from `rows`/`cols` or from nested lists.
    shape: Option<(usize, usize)>,
    data: Vec<f64>,
    /// The key the numbers themselves are under (`K1.data` for a matrix mapping).
    data_key: String,
}

fn number(n: &Node, key: &str) -> Result<f64, Problem> {
    match n {
        Node::Num(x) if x.is_finite() => Ok(*x),
        Node::Num(x) => Err(Problem::new(key, format!("{x} is not a finite number"))),
        // cv::FileStorage writes `.Nan` / `.Inf`, which YAML 1.2 reads as strings.
        Node::Str(s)
            if matches!(
                s.to_ascii_lowercase().as_str(),
                ".nan" | ".inf" | "-.inf" | "+.inf"
            ) =>
        {
            Err(Problem::new(key, format!("{s} is not a finite number")))
        }
        other => Err(Problem::new(
            key,
            format!("expected a number, found {}", other.describe()),
        )),
    }
}

fn count(n: &Node, key: &str) -> Result<usize, Problem> {
    match n {
        Node::Num(x) if *x >= 0.0 && x.fract() == 0.0 && *x < 1e9 => Ok(*x as usize),
        other => Err(Problem::new(
            key,
            format!(
                "expected a non-negative whole number, found {}",
                other.describe()
            ),
        )),
    }
}

fn numbers(node: &Node, key: &str) -> Result<Array, Problem> {
    match node {
        Node::Map(_) => {
            let Some((dk, data)) = node.get(&["data"]) else {
                return Err(Problem::new(
                    format!("{key}.data"),
                    "missing: expected a matrix with rows, cols and data, or a list of numbers",
                ));
            };
            let data_key = format!("{key}.{dk}");
            let inner = numbers(data, &data_key)?;
            let dim = |name: &str| -> Result<Option<usize>, Problem> {
                node.get(&[name])
                    .map(|(k, v)| count(v, &format!("{key}.{k}")))
                    .transpose()
            };
            let (rows, cols) = (dim("rows")?, dim("cols")?);
            // Multi-channel OpenCV matrices ("3d") hold `channels` numbers per element.
            let channels = match node.get(&["dt"]) {
                Some((_, Node::Str(dt))) => dt
                    .chars()
                    .take_while(|c| c.is_ascii_digit())
                    .collect::<String>()
                    .parse::<usize>()
                    .unwrap_or(1)
                    .max(1),
                _ => 1,
            };
            let shape = match (rows, cols) {
                (Some(r), Some(c)) => Some((r, c * channels)),
                _ => inner.shape,
            };
            Ok(Array {
                shape,
                data: inner.data,
                data_key,
            })
        }
        Node::Seq(items)
            if items.iter().all(|i| matches!(i, Node::Seq(_))) && !items.is_empty() =>
        {
            let mut data = Vec::new();
            let mut cols = None;
            for (r, row) in items.iter().enumerate() {
                let Node::Seq(row) = row else { continue };
                if *cols.get_or_insert(row.len()) != row.len() {
                    return Err(Problem::new(
                        format!("{key}[{r}]"),
                        format!(
                            "rows of different lengths ({} and {})",
                            cols.unwrap_or(0),
                            row.len()
                        ),
                    ));
                }
                for (c, x) in row.iter().enumerate() {
                    data.push(number(x, &format!("{key}[{r}][{c}]"))?);
                }
            }
            Ok(Array {
                shape: Some((items.len(), cols.unwrap_or(0))),
                data,
                data_key: key.to_string(),
            })
        }
        Node::Seq(items) => {
            let data = items
                .iter()
                .enumerate()
                .map(|(i, x)| number(x, &format!("{key}[{i}]")))
                .collect::<Result<Vec<_>, _>>()?;
            Ok(Array {
                shape: None,
                data,
                data_key: key.to_string(),
            })
        }
        other => Err(Problem::new(
            key,
            format!(
                "expected a matrix (rows, cols, data) or a list of numbers, found {}",
                other.describe()
            ),
        )),
    }
}

/// A `rows x cols` matrix, row-major. Vectors (one row or one column) may be given either way.
fn matrix(node: &Node, key: &str, rows: usize, cols: usize) -> Result<Vec<f64>, Problem> {
    let a = numbers(node, key)?;
    let n = rows * cols;
    if a.data.len() != n {
        return Err(Problem::new(
            &a.data_key,
            format!("expected {n} numbers, got {}", a.data.len()),
        ));
    }
    if let Some((r, c)) = a.shape {
        let vector = (rows == 1 || cols == 1) && (r == 1 || c == 1);
        if r * c != n {
            return Err(Problem::new(
                key,
                format!("rows {r} x cols {c} do not match its {n} numbers"),
            ));
        }
        if (r, c) != (rows, cols) && !vector {
            return Err(Problem::new(
                key,
                format!("expected a {rows} x {cols} matrix, got {r} x {c}"),
            ));
        }
    }
    Ok(a.data)
}

fn mat3(d: &[f64]) -> Mat3 {
    Mat3::from_fn(|i, j| d[3 * i + j])
}

fn dimension(n: &Node, key: &str) -> Result<u32, Problem> {
    match n {
        Node::Num(x) if *x >= 1.0 && x.fract() == 0.0 && *x <= u32::MAX as f64 => Ok(*x as u32),
        other => Err(Problem::new(
            key,
            format!(
                "expected a positive whole number of pixels, found {}",
                other.describe()
            ),
        )),
    }
}

/// `[width, height]` or `{width, height}`.
fn size_pair(key: &str, n: &Node) -> Result<(u32, u32), Problem> {
    match n {
        Node::Seq(v) if v.len() == 2 => Ok((
            dimension(&v[0], &format!("{key}[0]"))?,
            dimension(&v[1], &format!("{key}[1]"))?,
        )),
        Node::Map(_) => {
            let w = n
                .get(&["width", "w"])
                .ok_or_else(|| Problem::new(format!("{key}.width"), "missing"))?;
            let h = n
                .get(&["height", "h"])
                .ok_or_else(|| Problem::new(format!("{key}.height"), "missing"))?;
            Ok((
                dimension(w.1, &format!("{key}.{}", w.0))?,
                dimension(h.1, &format!("{key}.{}", h.0))?,
            ))
        }
        other => Err(Problem::new(
            key,
            format!("expected [width, height], found {}", other.describe()),
        )),
    }
}

// ------------------------------------------------------------------------------------------------
// Cameras

/// Builds and validates a camera from K (row-major), plumb_bob coefficients and a size.
fn build_camera(
    k: &[f64],
    k_key: &str,
    distortion: Distortion,
    (width, height): (u32, u32),
    size_key: &str,
    problems: &mut Vec<Problem>,
) -> Option<Camera> {
    let before = problems.len();
    let (fx, skew, cx, fy, cy) = (k[0], k[1], k[2], k[4], k[5]);
    if k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || (k[8] - 1.0).abs() > 1e-12 {
        problems.push(Problem::new(
            k_key,
            format!(
                "not a camera matrix [fx 0 cx; 0 fy cy; 0 0 1]: got [{}, {}, {}; {}, {}, {}; {}, {}, {}]",
                k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8]
            ),
        ));
    }
    for (name, f) in [("fx", fx), ("fy", fy)] {
        if !positive(f) {
            problems.push(Problem::new(
                k_key,
                format!("focal length {name} = {f} must be positive"),
            ));
        }
    }
    if skew.abs() > 1e-9 * fx.abs().max(1.0) {
        problems.push(Problem::new(
            k_key,
            format!("skew K[0][1] = {skew} is not supported (cameras have square pixel axes)"),
        ));
    }
    if !(0.0..=width as Real).contains(&cx) {
        problems.push(Problem::new(
            k_key,
            format!(
                "principal point cx = {cx} is outside the image width {width} (is `{size_key}` right?)"
            ),
        ));
    }
    if !(0.0..=height as Real).contains(&cy) {
        problems.push(Problem::new(
            k_key,
            format!(
                "principal point cy = {cy} is outside the image height {height} (is `{size_key}` right?)"
            ),
        ));
    }
    (problems.len() == before).then_some(Camera {
        width,
        height,
        fx,
        fy,
        cx,
        cy,
        distortion,
    })
}

const EXTRA_COEFFS: [&str; 9] = ["k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y"];

/// plumb_bob coefficients from a list of 4 or 5, or a longer OpenCV list whose extras are zero.
fn plumb_bob(d: &[f64], key: &str, lengths: &[usize], fix: &str) -> Result<Distortion, Problem> {
    if !lengths.contains(&d.len()) {
        let mut list = lengths.iter().map(|n| n.to_string()).collect::<Vec<_>>();
        let last = list.pop().unwrap_or_default();
        let list = if list.is_empty() {
            last
        } else {
            format!("{} or {last}", list.join(", "))
        };
        return Err(Problem::new(
            key,
            format!(
                "expected {list} coefficients (k1, k2, p1, p2[, k3[, k4, ...]]), got {}",
                d.len()
            ),
        ));
    }
    if let Some((i, v)) = d.iter().enumerate().skip(5).find(|(_, v)| **v != 0.0) {
        let name = EXTRA_COEFFS.get(i - 5).copied().unwrap_or("?");
        return Err(Problem::new(
            key,
            format!(
                "coefficient {name} = {v} is not zero: only k1, k2, p1, p2, k3 are supported \
                 ({fix})"
            ),
        ));
    }
    Ok(Distortion::from_slice(d))
}

fn opencv_image_size(
    doc: &Doc,
    given: Option<(u32, u32)>,
    problems: &mut Vec<Problem>,
) -> Option<(u32, u32)> {
    let mut from_file = None;
    if let Some((k, n)) = doc.find(&["imageSize", "image_size"]) {
        match size_pair(k, n) {
            Ok(s) => from_file = Some((k.to_string(), s)),
            Err(p) => {
                problems.push(p);
                return None;
            }
        }
    } else {
        for (wn, hn) in [("width", "height"), ("image_width", "image_height")] {
            if let (Some((wk, w)), Some((hk, h))) = (doc.find(&[wn]), doc.find(&[hn])) {
                match (dimension(w, wk), dimension(h, hk)) {
                    (Ok(w), Ok(h)) => from_file = Some((wk.to_string(), (w, h))),
                    (Err(p), _) | (_, Err(p)) => {
                        problems.push(p);
                        return None;
                    }
                }
                break;
            }
        }
    }
    match (from_file, given) {
        (Some((k, s)), Some(g)) if s != g => {
            problems.push(Problem::new(
                k,
                format!(
                    "the file's image size {} x {} disagrees with width = {}, height = {} in the \
                     [cameras] table",
                    s.0, s.1, g.0, g.1
                ),
            ));
            None
        }
        (Some((_, s)), _) => Some(s),
        (None, Some(g)) => Some(g),
        (None, None) => {
            problems.push(Problem::new(
                "imageSize",
                "missing: the file does not store the image size; give `width` and `height` in \
                 the [cameras] table",
            ));
            None
        }
    }
}

/// Names of the camera matrices and distortion coefficients of cameras 1 and 2, preferred first.
const K_NAMES: [[&str; 4]; 2] = [
    ["K1", "M1", "cameraMatrix1", "camera_matrix_1"],
    ["K2", "M2", "cameraMatrix2", "camera_matrix_2"],
];
const D_NAMES: [[&str; 4]; 2] = [
    ["D1", "distCoeffs1", "dist_coeffs_1", "distortion_1"],
    ["D2", "distCoeffs2", "dist_coeffs_2", "distortion_2"],
];

fn opencv_camera(
    doc: &Doc,
    i: u8,
    size: Option<(u32, u32)>,
    problems: &mut Vec<Problem>,
) -> Option<Camera> {
    let (k_names, d_names) = (K_NAMES[usize::from(i - 1)], D_NAMES[usize::from(i - 1)]);
    let k = match doc.find(&k_names) {
        Some((key, n)) => match matrix(n, key, 3, 3) {
            Ok(k) => Some((key.to_string(), k)),
            Err(p) => {
                problems.push(p);
                None
            }
        },
        None => {
            problems.push(Problem::new(
                k_names[0],
                format!(
                    "missing: the camera {i} matrix (also looked for {})",
                    k_names[1..].join(", "),
                ),
            ));
            None
        }
    };
    let d = match doc.find(&d_names) {
        Some((key, n)) => match numbers(n, key).and_then(|a| {
            // cv::FileStorage always writes a consistent shape (unlike ROS camera_calibration).
            match a.shape {
                Some((r, c)) if r * c != a.data.len() => Err(Problem::new(
                    key,
                    format!(
                        "rows {r} x cols {c} do not match its {} numbers",
                        a.data.len()
                    ),
                )),
                _ => plumb_bob(
                    &a.data,
                    key,
                    &[4, 5, 8, 12, 14],
                    "recalibrate without CALIB_RATIONAL_MODEL, CALIB_THIN_PRISM_MODEL or \
                     CALIB_TILTED_MODEL",
                ),
            }
        }) {
            Ok(d) => Some(d),
            Err(p) => {
                problems.push(p);
                None
            }
        },
        None => {
            problems.push(Problem::new(
                d_names[0],
                format!(
                    "missing: the camera {i} distortion coefficients (also looked for {})",
                    d_names[1..].join(", ")
                ),
            ));
            None
        }
    };
    let (k_key, k) = k?;
    let size_key = if i == 2 && doc.find(&["imageSize2"]).is_some() {
        "imageSize2"
    } else {
        "imageSize"
    };
    build_camera(&k, &k_key, d?, size?, size_key, problems)
}

/// R and T of an OpenCV file (`X2 = R X1 + T`), returned right-to-left with T scaled to mm.
fn opencv_extrinsics(
    doc: &Doc,
    unit_scale: f64,
    problems: &mut Vec<Problem>,
) -> Option<(Mat3, Vec3)> {
    let before = problems.len();
    let hint = " (OpenCV's stereo_calib sample writes R and T to a separate extrinsics.yml)";
    let r = match doc.find(&["R", "rotation"]) {
        None => {
            problems.push(Problem::new(
                "R",
                format!("missing: the rotation from camera 1 to camera 2{hint}"),
            ));
            None
        }
        Some((key, n)) => {
            let read = numbers(n, key).and_then(|a| match a.data.len() {
                3 => Ok(
                    Rot3::from_scaled_axis(Vec3::new(a.data[0], a.data[1], a.data[2])).into_inner(),
                ),
                _ => matrix(n, key, 3, 3).map(|d| mat3(&d)),
            });
            match read {
                Ok(m) => match check_rotation(&m) {
                    Ok(()) => Some(m),
                    Err(e) => {
                        problems.push(Problem::new(key, e));
                        None
                    }
                },
                Err(p) => {
                    problems.push(p);
                    None
                }
            }
        }
    };
    let t = match doc.find(&["T", "translation"]) {
        None => {
            problems.push(Problem::new(
                "T",
                format!("missing: the translation from camera 1 to camera 2{hint}"),
            ));
            None
        }
        Some((key, n)) => match matrix(n, key, 3, 1) {
            Ok(d) => {
                let t = Vec3::new(d[0], d[1], d[2]) * unit_scale;
                if t.norm() > 0.0 {
                    Some(t)
                } else {
                    problems.push(Problem::new(key, "the stereo baseline is zero"));
                    None
                }
            }
            Err(p) => {
                problems.push(p);
                None
            }
        },
    };
    if problems.len() != before {
        return None;
    }
    let (r, t) = (r?, t?);
    // X2 = R X1 + T  =>  X1 = R^T X2 - R^T T.
    Some((r.transpose(), -(r.transpose() * t)))
}

fn unit_name(scale: f64) -> String {
    if scale == 1.0 {
        "mm".into()
    } else if scale == 1000.0 {
        "m".into()
    } else {
        format!("units of {scale} mm")
    }
}

/// `x > 0`, false for NaN.
fn positive(x: f64) -> bool {
    x > 0.0
}

// ------------------------------------------------------------------------------------------------
// Kalibr

fn kalibr_camera(doc: &Doc, cam: &str, problems: &mut Vec<Problem>) -> Option<Camera> {
    let Some((_, node)) = doc.find(&[cam]) else {
        problems.push(Problem::new(
            cam,
            "missing: a stereo camchain needs cam0 (left) and cam1 (right)",
        ));
        return None;
    };
    let before = problems.len();
    let mut get = |name: &str| -> Option<(String, &Node)> {
        match node.get(&[name]) {
            Some((k, v)) => Some((format!("{cam}.{k}"), v)),
            None => {
                problems.push(Problem::new(format!("{cam}.{name}"), "missing"));
                None
            }
        }
    };
    let model = get("camera_model");
    let intrinsics = get("intrinsics");
    let resolution = get("resolution");
    let dist_model = node.get(&["distortion_model"]);
    let coeffs = node.get(&["distortion_coeffs"]);
    if let Some((key, m)) = &model {
        match m {
            Node::Str(s) if s == "pinhole" => {}
            other => problems.push(Problem::new(
                key,
                format!(
                    "{} is not supported: only `pinhole` cameras (Kalibr's pinhole-radtan or \
                     pinhole-none models)",
                    other.describe()
                ),
            )),
        }
    }
    let distortion = match dist_model {
        None => {
            problems.push(Problem::new(
                format!("{cam}.distortion_model"),
                "missing (radtan or none)",
            ));
            None
        }
        Some((dk, Node::Str(s))) if s == "radtan" || s == "none" => {
            let dkey = format!("{cam}.{dk}");
            let ckey = format!("{cam}.distortion_coeffs");
            let c = match coeffs {
                Some((ck, n)) => match numbers(n, &format!("{cam}.{ck}")) {
                    Ok(a) => Some(a.data),
                    Err(p) => {
                        problems.push(p);
                        None
                    }
                },
                None => Some(Vec::new()),
            };
            match c {
                Some(c) if s == "radtan" && c.len() != 4 => {
                    problems.push(Problem::new(
                        ckey,
                        format!(
                            "radtan needs 4 coefficients [k1, k2, r1, r2], got {}",
                            c.len()
                        ),
                    ));
                    None
                }
                Some(c) if s == "none" && c.iter().any(|x| *x != 0.0) => {
                    problems.push(Problem::new(
                        ckey,
                        format!("coefficients {c:?} given with distortion_model `none` ({dkey})"),
                    ));
                    None
                }
                Some(c) if s == "radtan" => Some(Distortion::from_slice(&c)),
                Some(_) => Some(Distortion::default()),
                None => None,
            }
        }
        Some((dk, other)) => {
            let what = match other {
                Node::Str(s) if s == "equidistant" || s == "equi" => {
                    format!("`{s}` (Kannala-Brandt fisheye)")
                }
                Node::Str(s) => format!("`{s}`"),
                o => o.describe(),
            };
            problems.push(Problem::new(
                format!("{cam}.{dk}"),
                format!(
                    "{what} is not supported: only radtan (plumb_bob) or none; recalibrate with \
                     Kalibr's pinhole-radtan model"
                ),
            ));
            None
        }
    };
    let k = intrinsics.and_then(|(key, n)| match matrix(n, &key, 4, 1) {
        Ok(v) => Some((key, v)),
        Err(p) => {
            problems.push(p);
            None
        }
    });
    let size = resolution.and_then(|(key, n)| match size_pair(&key, n) {
        Ok(s) => Some((key, s)),
        Err(p) => {
            problems.push(p);
            None
        }
    });
    if problems.len() != before {
        return None;
    }
    let ((k_key, k), (size_key, size)) = (k?, size?);
    let kmat = [k[0], 0.0, k[2], 0.0, k[1], k[3], 0.0, 0.0, 1.0];
    build_camera(&kmat, &k_key, distortion?, size, &size_key, problems)
}

fn kalibr_extrinsics(doc: &Doc, problems: &mut Vec<Problem>) -> Option<(Mat3, Vec3)> {
    let (_, cam1) = doc.find(&["cam1"])?;
    let Some((k, n)) = cam1.get(&["T_cn_cnm1"]) else {
        problems.push(Problem::new(
            "cam1.T_cn_cnm1",
            "missing: the cam0-to-cam1 transformation",
        ));
        return None;
    };
    let key = format!("cam1.{k}");
    let m = match matrix(n, &key, 4, 4) {
        Ok(m) => m,
        Err(p) => {
            problems.push(p);
            return None;
        }
    };
    let last = [m[12], m[13], m[14], m[15]];
    if last != [0.0, 0.0, 0.0, 1.0] {
        problems.push(Problem::new(
            &key,
            format!("the last row must be [0, 0, 0, 1], got {last:?}"),
        ));
        return None;
    }
    let r = Mat3::from_fn(|i, j| m[4 * i + j]);
    if let Err(e) = check_rotation(&r) {
        problems.push(Problem::new(&key, e));
        return None;
    }
    // X1 = R X0 + t (metres)  =>  X0 = R^T X1 - R^T t, in mm.
    let t = Vec3::new(m[3], m[7], m[11]) * 1000.0;
    if !positive(t.norm()) {
        problems.push(Problem::new(&key, "the stereo baseline is zero"));
        return None;
    }
    Some((r.transpose(), -(r.transpose() * t)))
}

// ------------------------------------------------------------------------------------------------
// ROS camera_info

/// Tolerance on `|R^T R - I|` for ROS rectification matrices, which `camera_calibration` writes
/// with six decimals.
const ROS_RECT_TOL: Real = 1e-5;

struct RosInfo {
    file: PathBuf,
    camera: Camera,
    /// The rectification rotation (projected onto SO(3)) and whether the file's was the identity.
    rect: Mat3,
    rect_identity: bool,
    /// The projection matrix, row-major, if given.
    proj: Option<Vec<f64>>,
}

impl RosInfo {
    fn from_doc(doc: &Doc) -> Result<RosInfo, ImportError> {
        let path = doc.file.as_path();
        if doc.find(&["camera_matrix", "K"]).is_none() && doc.find(&["image_width"]).is_none() {
            return Err(ImportError::invalid(
                path,
                "camera_matrix",
                format!(
                    "missing: not a ROS camera_info file{}",
                    doc.format_hint(Format::Ros)
                ),
            ));
        }
        let mut problems = Vec::new();
        let mut req = |names: &[&str], what: &str| match doc.find(names) {
            Some((k, n)) => Some((k.to_string(), n)),
            None => {
                problems.push(Problem::new(names[0], format!("missing: {what}")));
                None
            }
        };
        let w = req(&["image_width", "width"], "the image width in pixels");
        let h = req(&["image_height", "height"], "the image height in pixels");
        let k = req(&["camera_matrix", "K"], "the 3x3 camera matrix");
        let d = req(
            &["distortion_coefficients", "D"],
            "the distortion coefficients",
        );
        let width = w.and_then(|(k, n)| dimension(n, &k).map_err(|p| problems.push(p)).ok());
        let height = h.and_then(|(k, n)| dimension(n, &k).map_err(|p| problems.push(p)).ok());
        let k = k.and_then(|(key, n)| {
            matrix(n, &key, 3, 3)
                .map(|v| (key, v))
                .map_err(|p| problems.push(p))
                .ok()
        });
        let model = match doc.find(&["distortion_model"]) {
            None => Some("plumb_bob".to_string()),
            Some((_, Node::Str(s))) if s == "plumb_bob" || s == "rational_polynomial" => {
                Some(s.clone())
            }
            Some((key, other)) => {
                let what = match other {
                    Node::Str(s) => format!("`{s}`"),
                    o => o.describe(),
                };
                problems.push(Problem::new(
                    key,
                    format!(
                        "{what} is not supported: only plumb_bob (or rational_polynomial with \
                         k4 = k5 = k6 = 0)"
                    ),
                ));
                None
            }
        };
        let distortion = match (d, &model) {
            (Some((key, n)), Some(model)) => {
                let lengths: &[usize] = if model == "plumb_bob" {
                    &[0, 4, 5, 8]
                } else {
                    &[8]
                };
                numbers(n, &key)
                    .and_then(|a| {
                        plumb_bob(
                            &a.data,
                            &a.data_key,
                            lengths,
                            "recalibrate without the rational model",
                        )
                    })
                    .map_err(|p| problems.push(p))
                    .ok()
            }
            _ => None,
        };
        let rect = match doc.find(&["rectification_matrix", "R"]) {
            None => Some((Mat3::identity(), true)),
            Some((key, n)) => match matrix(n, key, 3, 3) {
                Ok(v) => {
                    let m = mat3(&v);
                    let identity = m == Mat3::identity();
                    match nearest_rotation(&m) {
                        Ok(r) => Some((r, identity)),
                        Err(e) => {
                            problems.push(Problem::new(key, e));
                            None
                        }
                    }
                }
                Err(p) => {
                    problems.push(p);
                    None
                }
            },
        };
        let proj = match doc.find(&["projection_matrix", "P"]) {
            None => None,
            Some((key, n)) => match matrix(n, key, 3, 4) {
                Ok(v) if v[0] > 0.0 && v[5] > 0.0 && v[8] == 0.0 && v[9] == 0.0 && v[10] == 1.0 => {
                    Some(v)
                }
                Ok(v) => {
                    problems.push(Problem::new(
                        key,
                        format!(
                            "not a rectified projection [fx' 0 cx' Tx; 0 fy' cy' Ty; 0 0 1 0]: \
                             got {v:?}"
                        ),
                    ));
                    None
                }
                Err(p) => {
                    problems.push(p);
                    None
                }
            },
        };
        let camera = match (width, height, k, distortion) {
            (Some(w), Some(h), Some((kkey, k)), Some(d)) => {
                build_camera(&k, &kkey, d, (w, h), "image_width", &mut problems)
            }
            _ => None,
        };
        match (camera, rect) {
            (Some(camera), Some((rect, rect_identity))) if problems.is_empty() => Ok(RosInfo {
                file: path.to_path_buf(),
                camera,
                rect,
                rect_identity,
                proj,
            }),
            _ => Err(doc.problems(problems)),
        }
    }

    /// `K'^-1 P[:, 3]`: where this camera's rectified frame sits relative to the reference one,
    /// in metres (the camera centre is at minus this).
    fn offset(&self) -> Result<Vec3, ImportError> {
        let Some(p) = &self.proj else {
            return Err(ImportError::invalid(
                &self.file,
                "projection_matrix",
                "missing: needed to derive the stereo baseline when no extrinsics file is given",
            ));
        };
        let kp = Mat3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]);
        let col = Vec3::new(p[3], p[7], p[11]);
        kp.try_inverse().map(|ki| ki * col).ok_or_else(|| {
            ImportError::invalid(
                &self.file,
                "projection_matrix",
                "its left 3x3 block is singular",
            )
        })
    }
}

/// Checks a matrix is a rotation to [`ROS_RECT_TOL`] and returns the nearest exact rotation.
fn nearest_rotation(m: &Mat3) -> Result<Mat3, String> {
    let err = (m.transpose() * m - Mat3::identity()).amax();
    if !positive(ROS_RECT_TOL - err) {
        return Err(format!(
            "rotation is not orthonormal (|R^T R - I| = {err:.2e})"
        ));
    }
    if m.determinant() < 0.0 {
        return Err("rotation has determinant -1 (a reflection)".into());
    }
    let svd = m.svd(true, true);
    match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => {
            let r = u * vt;
            check_rotation(&r).map(|_| r)
        }
        _ => Err("rotation could not be orthonormalised".into()),
    }
}

fn ros_extrinsics(l: &RosInfo, r: &RosInfo) -> Result<(Mat3, Vec3), ImportError> {
    let no_extrinsics = || {
        ImportError::bad(
            &r.file,
            format!(
                "no extrinsics available: this file and {} have identity rectification matrices \
                 and no baseline in projection_matrix (Tx = 0), as monocular calibrations do; give \
                 an extrinsics file (`extrinsics_file`, OpenCV R and T) or a rectified stereo \
                 calibration",
                l.file.display()
            ),
        )
    };
    if l.rect_identity && r.rect_identity && (l.proj.is_none() || r.proj.is_none()) {
        return Err(no_extrinsics());
    }
    let t = l.offset()? - r.offset()?;
    if !positive(t.norm()) {
        if l.rect_identity && r.rect_identity {
            return Err(no_extrinsics());
        }
        return Err(ImportError::invalid(
            &r.file,
            "projection_matrix",
            "Tx = 0: the stereo baseline is zero",
        ));
    }
    // X_rect_l = X_rect_r + t; X_rect_i = R_i X_i  =>  X_l = R1^T R2 X_r + R1^T t.
    let rotation = l.rect.transpose() * r.rect;
    let translation = l.rect.transpose() * t * 1000.0;
    check_rotation(&rotation)
        .map_err(|e| ImportError::invalid(&r.file, "rectification_matrix", e))?;
    Ok((rotation, translation))
}

// ------------------------------------------------------------------------------------------------
// Writing

/// A YAML float that round-trips exactly and that YAML 1.1 readers (PyYAML, rospy) also take as a
/// float: always a `.` in the mantissa and a signed exponent.
fn yaml_float(x: f64) -> String {
    if !x.is_finite() {
        return if x.is_nan() {
            ".nan".into()
        } else if x > 0.0 {
            ".inf".into()
        } else {
            "-.inf".into()
        };
    }
    let s = format!("{x:?}");
    match s.split_once('e') {
        Some((m, e)) => {
            let m = if m.contains('.') {
                m.to_string()
            } else {
                format!("{m}.0")
            };
            let e = e
                .strip_prefix('-')
                .map_or(format!("+{e}"), |e| format!("-{e}"));
            format!("{m}e{e}")
        }
        None => s,
    }
}

/// A number as `cv::FileStorage` writes it: `452.` for whole numbers, else `%.16e` (exact).
fn opencv_float(x: f64) -> String {
    if !x.is_finite() {
        return if x.is_nan() {
            ".Nan".into()
        } else if x > 0.0 {
            ".Inf".into()
        } else {
            "-.Inf".into()
        };
    }
    if x == x.round() && x.abs() < 2.0e9 {
        return format!("{}.", x as i64);
    }
    let s = format!("{x:.16e}");
    match s.split_once('e') {
        Some((m, e)) => {
            let (sign, digits) = e.strip_prefix('-').map_or(('+', e), |d| ('-', d));
            format!("{m}e{sign}{digits:0>2}")
        }
        None => s,
    }
}

fn opencv_matrix(out: &mut String, name: &str, rows: usize, cols: usize, data: &[f64]) {
    let _ = writeln!(
        out,
        "{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d"
    );
    let mut line = String::from("   data: [ ");
    for (i, x) in data.iter().enumerate() {
        let item = format!(
            "{}{}",
            opencv_float(*x),
            if i + 1 == data.len() { " ]" } else { "," }
        );
        if line.len() + item.len() > 72 && !line.ends_with("[ ") {
            let _ = writeln!(out, "{}", line.trim_end());
            line = String::from("       ");
        }
        line.push_str(&item);
        line.push(' ');
    }
    let _ = writeln!(out, "{}", line.trim_end());
}

/// A plain scalar when safe, else a double-quoted string (JSON escapes are valid YAML).
fn yaml_string(s: &str) -> String {
    let plain = !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '/' | '-' | '.'))
        && s.starts_with(|c: char| c.is_ascii_alphabetic() || c == '_' || c == '/');
    if plain {
        s.to_string()
    } else {
        serde_json::to_string(s).unwrap_or_else(|_| "\"\"".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floats_are_written_exactly_and_in_each_tools_style() {
        for x in [
            452.0, 321.3, -0.152, 6e-4, 1e-5, -2.5e-7, 1e20, 0.0, -0.0, 3.0e-310,
        ] {
            let y: f64 = yaml_float(x).parse().unwrap();
            assert_eq!(y.to_bits(), x.to_bits(), "{x} -> {}", yaml_float(x));
            let o = opencv_float(x);
            let back: f64 = o.trim_end_matches('.').parse().unwrap();
            assert_eq!(back, x, "{x} -> {o}");
        }
        assert_eq!(yaml_float(1e-5), "1.0e-5");
        assert_eq!(yaml_float(1e20), "1.0e+20");
        assert_eq!(opencv_float(452.0), "452.");
        assert_eq!(opencv_float(321.3), "3.2130000000000001e+02");
        assert_eq!(opencv_float(-1e-5), "-1.0000000000000001e-05");
    }

    #[test]
    fn syntax_errors_name_the_enclosing_top_level_key() {
        let text = "%YAML:1.0\n---\nK1: !!opencv-matrix\n   rows: 3\n   data: [ 1., 2.,\n";
        let e = Doc::parse(Path::new("s.yaml"), text).err().unwrap();
        assert_eq!(e.key(), Some("K1"), "{e}");
        assert!(e.to_string().contains("truncated"), "{e}");
        let json = "{\n    \"K1\": {\n        \"data\": [ 1.0, 2.0,\n";
        let e = Doc::parse(Path::new("s.json"), json).err().unwrap();
        assert_eq!(e.key(), Some("K1"), "{e}");
    }

    /// Every prefix of every sample file loads or fails with a message naming the file; none
    /// panics. (In memory: the integration tests cover the file path with a coarser stride.)
    #[test]
    fn every_truncation_of_the_samples_fails_cleanly() {
        let samples: [(&str, &str); 5] = [
            (
                "opencv_stereo.yaml",
                include_str!("../../tests/data/camera/opencv_stereo.yaml"),
            ),
            (
                "opencv_stereo.json",
                include_str!("../../tests/data/camera/opencv_stereo.json"),
            ),
            (
                "stereo_plain.yaml",
                include_str!("../../tests/data/camera/stereo_plain.yaml"),
            ),
            (
                "camchain-gelstereo.yaml",
                include_str!("../../tests/data/camera/camchain-gelstereo.yaml"),
            ),
            (
                "ros_right.yaml",
                include_str!("../../tests/data/camera/ros_right.yaml"),
            ),
        ];
        let left = include_str!("../../tests/data/camera/ros_left.yaml");
        let left = Doc::parse(Path::new("ros_left.yaml"), left).unwrap();
        for (name, text) in samples {
            let path = Path::new(name);
            let mut loaded = 0;
            for cut in (0..=text.len()).filter(|&c| text.is_char_boundary(c)) {
                let result = Doc::parse(path, &text[..cut]).and_then(|doc| match name {
                    "camchain-gelstereo.yaml" => kalibr_from_doc(&doc),
                    "ros_right.yaml" => ros_from_docs(&left, &doc, None),
                    _ => opencv_from_doc(&doc, None, 1.0),
                });
                match result {
                    Ok(_) => loaded += 1,
                    Err(e) => {
                        let msg = e.to_string();
                        assert!(msg.starts_with(name), "{name} cut at {cut}: {msg}");
                    }
                }
            }
            // Only the complete file, cuts in unused trailing keys or the last digits of a number
            // still load.
            assert!(
                loaded < text.len() / 3,
                "{name}: {loaded} truncations loaded"
            );
        }
    }

    #[test]
    fn camera_names_are_quoted_when_needed() {
        assert_eq!(yaml_string("narrow_stereo/left"), "narrow_stereo/left");
        assert_eq!(yaml_string("my: cam"), "\"my: cam\"");
        assert_eq!(yaml_string(""), "\"\"");
        assert_eq!(yaml_string("0"), "\"0\"");
    }
}
