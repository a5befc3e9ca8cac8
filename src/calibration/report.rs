//! The in-air stereo calibration's output, apart from the calibration itself ([`super::zhang`]):
//! its files (ROS `camera_info`, OpenCV stereo, the quality figures), in the formats of
//! [`crate::config::import`], whose loaders read them back, and the summary table
//! `calibrate stereo` prints.

use super::zhang::{CameraStd, StereoCalibration};
use crate::geometry::camera::Camera;
use crate::geometry::math::Real;
use nalgebra::Rotation3;
use std::fmt::Write as _;

/// The files [`write_outputs`] writes.
#[derive(Clone, Debug, PartialEq)]
pub struct OutputFiles {
    /// ROS `camera_info` of the left camera (`left.yaml`).
    pub left: std::path::PathBuf,
    /// ROS `camera_info` of the right camera (`right.yaml`).
    pub right: std::path::PathBuf,
    /// OpenCV `stereoCalibrate`-style K1 D1 K2 D2 R T (`stereo.yaml`, mm), the file a sensor
    /// configuration imports with `import = "opencv"`.
    pub stereo: std::path::PathBuf,
    /// The quality figures (`calibration.json`): RMS errors, standard deviations, per-view fits.
    pub report: std::path::PathBuf,
}

/// Writes a stereo calibration into `dir` (created if missing): see [`OutputFiles`].
pub fn write_outputs(c: &StereoCalibration, dir: &std::path::Path) -> std::io::Result<OutputFiles> {
    use crate::config::import::{opencv_stereo_yaml, ros_camera_info_yaml};
    std::fs::create_dir_all(dir)?;
    let files = OutputFiles {
        left: dir.join("left.yaml"),
        right: dir.join("right.yaml"),
        stereo: dir.join("stereo.yaml"),
        report: dir.join("calibration.json"),
    };
    std::fs::write(&files.left, ros_camera_info_yaml(&c.rig.left, "left"))?;
    std::fs::write(&files.right, ros_camera_info_yaml(&c.rig.right, "right"))?;
    std::fs::write(&files.stereo, opencv_stereo_yaml(&c.rig))?;
    let report = serde_json::json!({
        "rms_px": c.rms_px,
        "rms_left_px": c.rms_left_px,
        "rms_right_px": c.rms_right_px,
        "left_std": c.left_std,
        "right_std": c.right_std,
        "rotation_std_deg": c.rotation_std_deg,
        "translation_std_mm": c.translation_std_mm,
        "principal_point_fixed": c.principal_point_fixed,
        "focal_fixed": c.focal_fixed,
        "iterations": c.iterations,
        "views": c.views,
    });
    let text = serde_json::to_string_pretty(&report).map_err(std::io::Error::other)?;
    std::fs::write(&files.report, text + "\n")?;
    Ok(files)
}

/// A plain-text summary table of a stereo calibration.
pub fn summary_table(c: &StereoCalibration) -> String {
    let mut s = String::new();
    let cams = [
        ("left", &c.rig.left, &c.left_std),
        ("right", &c.rig.right, &c.right_std),
    ];
    let _ = writeln!(
        s,
        "{:<10} {:>14} {:>14}   {:>12} {:>12}",
        "parameter", "left", "right", "left std", "right std"
    );
    let row = |s: &mut String, name: &str, f: &dyn Fn(&Camera, &CameraStd) -> (Real, Real)| {
        let (a, sa) = f(cams[0].1, cams[0].2);
        let (b, sb) = f(cams[1].1, cams[1].2);
        let _ = writeln!(
            s,
            "{name:<10} {a:>14.6} {b:>14.6}   {sa:>12.2e} {sb:>12.2e}"
        );
    };
    row(&mut s, "fx (px)", &|c, d| (c.fx, d.fx));
    row(&mut s, "fy (px)", &|c, d| (c.fy, d.fy));
    row(&mut s, "cx (px)", &|c, d| (c.cx, d.cx));
    row(&mut s, "cy (px)", &|c, d| (c.cy, d.cy));
    for (k, name) in ["k1", "k2", "p1", "p2", "k3"].iter().enumerate() {
        row(&mut s, name, &|c, d| {
            (c.distortion.to_array()[k], d.distortion[k])
        });
    }
    let _ = writeln!(
        s,
        "{:<10} {:>14.6} {:>14.6}",
        "RMS (px)", c.rms_left_px, c.rms_right_px
    );
    let rv = Rotation3::from_matrix_unchecked(c.rig.rotation).scaled_axis()
        * (180.0 / std::f64::consts::PI);
    let _ = writeln!(s, "\nstereo (X_left = R X_right + T)   value        std");
    for (a, name) in ["x", "y", "z"].iter().enumerate() {
        let _ = writeln!(
            s,
            "  R rotation vector {name} (deg) {:>12.6} {:>10.2e}",
            rv[a], c.rotation_std_deg[a]
        );
    }
    for (a, name) in ["x", "y", "z"].iter().enumerate() {
        let _ = writeln!(
            s,
            "  T {name} (mm)                 {:>12.6} {:>10.2e}",
            c.rig.translation[a], c.translation_std_mm[a]
        );
    }
    let _ = writeln!(
        s,
        "  baseline (mm)               {:>12.6}",
        c.rig.translation.norm()
    );
    let _ = writeln!(
        s,
        "\nRMS reprojection error {:.4} px over {} views ({} iterations){}",
        c.rms_px,
        c.views.len(),
        c.iterations,
        match (c.principal_point_fixed, c.focal_fixed) {
            (_, true) => "; focal lengths and principal points held at the initial cameras'",
            (true, false) => "; principal points held at the image centres (single-plane views)",
            _ => "",
        }
    );
    s
}
