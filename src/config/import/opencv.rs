//! The OpenCV reader: `stereoCalibrate` results as `cv::FileStorage` YAML or JSON, or plain YAML
//! lists, and the OpenCV `R`, `T` extrinsics that the ROS reader also takes.

use super::document::{Doc, Format};
use super::values::{build_camera, dimension, mat3, matrix, numbers, plumb_bob, size_pair};
use super::ImportError;
use crate::config::error::InvalidValue;
use crate::geometry::camera::{Camera, StereoRig};
use crate::geometry::math::{check_rotation, Mat3, Rot3, Vec3};
use std::path::Path;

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

pub(super) fn opencv_from_doc(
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

fn opencv_image_size(
    doc: &Doc,
    given: Option<(u32, u32)>,
    problems: &mut Vec<InvalidValue>,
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
            problems.push(InvalidValue::new(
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
            problems.push(InvalidValue::new(
                "imageSize",
                "missing: the file does not store the image size; give `width` and `height` in \
                 the [cameras] table",
            ));
            None
        }
    }
}

/// Names of the camera matrices and distortion coefficients of cameras 1 and 2, preferred first.
pub(super) const K_NAMES: [[&str; 4]; 2] = [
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
    problems: &mut Vec<InvalidValue>,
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
            problems.push(InvalidValue::new(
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
                Some((r, c)) if r * c != a.data.len() => Err(InvalidValue::new(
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
            problems.push(InvalidValue::new(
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
pub(super) fn opencv_extrinsics(
    doc: &Doc,
    unit_scale: f64,
    problems: &mut Vec<InvalidValue>,
) -> Option<(Mat3, Vec3)> {
    let before = problems.len();
    let hint = " (OpenCV's stereo_calib sample writes R and T to a separate extrinsics.yml)";
    let r = match doc.find(&["R", "rotation"]) {
        None => {
            problems.push(InvalidValue::new(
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
                        problems.push(InvalidValue::new(key, e));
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
            problems.push(InvalidValue::new(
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
                    problems.push(InvalidValue::new(key, "the stereo baseline is zero"));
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
