//! The Kalibr reader: a camchain's `cam0` and `cam1` (pinhole, radtan or no distortion) and
//! `cam1.T_cn_cnm1`.

use super::document::{Doc, Format, Node};
use super::values::{build_camera, matrix, numbers, positive, size_pair};
use super::ImportError;
use crate::config::error::InvalidValue;
use crate::geometry::camera::{Camera, Distortion, StereoRig};
use crate::geometry::math::{check_rotation, Mat3, Vec3};
use std::path::Path;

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

pub(super) fn kalibr_from_doc(doc: &Doc) -> Result<StereoRig, ImportError> {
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

fn kalibr_camera(doc: &Doc, cam: &str, problems: &mut Vec<InvalidValue>) -> Option<Camera> {
    let Some((_, node)) = doc.find(&[cam]) else {
        problems.push(InvalidValue::new(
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
                problems.push(InvalidValue::new(format!("{cam}.{name}"), "missing"));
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
            other => problems.push(InvalidValue::new(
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
            problems.push(InvalidValue::new(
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
                    problems.push(InvalidValue::new(
                        ckey,
                        format!(
                            "radtan needs 4 coefficients [k1, k2, r1, r2], got {}",
                            c.len()
                        ),
                    ));
                    None
                }
                Some(c) if s == "none" && c.iter().any(|x| *x != 0.0) => {
                    problems.push(InvalidValue::new(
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
            problems.push(InvalidValue::new(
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

fn kalibr_extrinsics(doc: &Doc, problems: &mut Vec<InvalidValue>) -> Option<(Mat3, Vec3)> {
    let (_, cam1) = doc.find(&["cam1"])?;
    let Some((k, n)) = cam1.get(&["T_cn_cnm1"]) else {
        problems.push(InvalidValue::new(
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
        problems.push(InvalidValue::new(
            &key,
            format!("the last row must be [0, 0, 0, 1], got {last:?}"),
        ));
        return None;
    }
    let r = Mat3::from_fn(|i, j| m[4 * i + j]);
    if let Err(e) = check_rotation(&r) {
        problems.push(InvalidValue::new(&key, e));
        return None;
    }
    // X1 = R X0 + t (metres)  =>  X0 = R^T X1 - R^T t, in mm.
    let t = Vec3::new(m[3], m[7], m[11]) * 1000.0;
    if !positive(t.norm()) {
        problems.push(InvalidValue::new(&key, "the stereo baseline is zero"));
        return None;
    }
    Some((r.transpose(), -(r.transpose() * t)))
}
