//! The ROS reader: two `camera_info` files, with the extrinsics from an OpenCV file or derived
//! from a rectified stereo calibration (rectification matrices and the right `P`'s `Tx`).

use super::document::{Doc, Format, Node};
use super::opencv::opencv_extrinsics;
use super::values::{build_camera, dimension, mat3, matrix, numbers, plumb_bob, positive};
use super::ImportError;
use crate::config::error::InvalidValue;
use crate::geometry::camera::{Camera, StereoRig};
use crate::geometry::math::{check_rotation, Mat3, Real, Vec3};
use std::path::{Path, PathBuf};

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
///
/// [`load_opencv`]: super::load_opencv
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

pub(super) fn ros_from_docs(l: &Doc, r: &Doc, e: Option<&Doc>) -> Result<StereoRig, ImportError> {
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
                problems.push(InvalidValue::new(names[0], format!("missing: {what}")));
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
                problems.push(InvalidValue::new(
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
                            problems.push(InvalidValue::new(key, e));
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
                    problems.push(InvalidValue::new(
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
