//! The writers: a ROS `camera_info` file per camera and an OpenCV `cv::FileStorage` stereo file,
//! numbers written exactly and in each tool's own style.

use crate::geometry::camera::{Camera, StereoRig};
use crate::geometry::math::{Mat3, Real};
use std::fmt::Write as _;

/// A ROS `camera_info` YAML file for one camera, with identity rectification and `P = [K | 0]`
/// (what `camera_calibration` writes for a monocular calibration). Numbers are written to full
/// precision; [`load_ros_pair`] reads two of these back given an extrinsics file.
///
/// [`load_ros_pair`]: super::load_ros_pair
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
///
/// [`load_opencv`]: super::load_opencv
/// [`load_ros_pair`]: super::load_ros_pair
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
    fn camera_names_are_quoted_when_needed() {
        assert_eq!(yaml_string("narrow_stereo/left"), "narrow_stereo/left");
        assert_eq!(yaml_string("my: cam"), "\"my: cam\"");
        assert_eq!(yaml_string(""), "\"\"");
        assert_eq!(yaml_string("0"), "\"0\"");
    }
}
