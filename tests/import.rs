//! The calibration importers against hand-written files in each tool's real format
//! (tests/data/camera, see its README): every good file describes the same rig, [`truth`].

use gelstereo::config::import::{
    load_kalibr, load_opencv, load_ros_pair, opencv_stereo_yaml, ros_camera_info_yaml, ImportError,
};
use gelstereo::config::SensorConfig;
use gelstereo::geometry::math::Rot3;
use gelstereo::geometry::{Camera, Distortion, Mat3, StereoRig, Vec3};
use std::path::{Path, PathBuf};

mod common;
use common::configs;
use configs::tip_toml_with;

/// The rig every sample file describes: the tip sensor's cameras (config/tip.toml) with k3 = 0,
/// since Kalibr's radtan model has no k3.
fn truth() -> StereoRig {
    let deg = |x: f64| x.to_radians();
    StereoRig {
        left: Camera {
            width: 640,
            height: 480,
            fx: 452.0,
            fy: 451.2,
            cx: 321.3,
            cy: 238.2,
            distortion: Distortion {
                k1: -0.152,
                k2: 0.061,
                p1: 0.0006,
                p2: -0.0004,
                k3: 0.0,
            },
        },
        right: Camera {
            width: 640,
            height: 480,
            fx: 449.6,
            fy: 449.9,
            cx: 317.8,
            cy: 241.6,
            distortion: Distortion {
                k1: -0.148,
                k2: 0.057,
                p1: -0.0003,
                p2: 0.0005,
                k3: 0.0,
            },
        },
        // Right camera to left camera: X_left = R X_right + T, T in mm.
        rotation: Rot3::from_euler_angles(deg(0.21), deg(-0.35), deg(0.12)).into_inner(),
        translation: Vec3::new(8.0, 0.04, -0.06),
    }
}

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/camera")
        .join(name)
}

/// A fresh scratch directory for one test.
fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("import")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

struct Tol {
    /// Relative, on fx, fy, cx, cy.
    intrinsics: f64,
    /// Absolute, on the distortion coefficients.
    distortion: f64,
    /// Absolute, on rotation matrix entries.
    rotation: f64,
    /// Absolute, mm.
    translation: f64,
}

const EXACT: Tol = Tol {
    intrinsics: 1e-9,
    distortion: 1e-12,
    rotation: 1e-9,
    translation: 1e-6,
};

fn assert_camera(side: &str, got: &Camera, want: &Camera, tol: &Tol) {
    assert_eq!(
        (got.width, got.height),
        (want.width, want.height),
        "{side} size"
    );
    for (name, g, w) in [
        ("fx", got.fx, want.fx),
        ("fy", got.fy, want.fy),
        ("cx", got.cx, want.cx),
        ("cy", got.cy, want.cy),
    ] {
        assert!(
            ((g - w) / w).abs() < tol.intrinsics,
            "{side} {name}: {g} vs {w}"
        );
    }
    let (g, w) = (got.distortion.to_array(), want.distortion.to_array());
    for i in 0..5 {
        assert!(
            (g[i] - w[i]).abs() < tol.distortion,
            "{side} distortion[{i}]: {g:?} vs {w:?}"
        );
    }
}

fn assert_rig(got: &StereoRig, want: &StereoRig, tol: &Tol) {
    assert_camera("left", &got.left, &want.left, tol);
    assert_camera("right", &got.right, &want.right, tol);
    let dr = (got.rotation - want.rotation).amax();
    assert!(
        dr < tol.rotation,
        "rotation off by {dr:e}:\n{}\nvs\n{}",
        got.rotation,
        want.rotation
    );
    let dt = (got.translation - want.translation).amax();
    assert!(
        dt < tol.translation,
        "translation off by {dt:e} mm: {:?} vs {:?}",
        got.translation,
        want.translation
    );
}

/// An error's message, checked to name the file and (when given) the key.
fn message(err: ImportError, file: &str, key: Option<&str>) -> String {
    let msg = err.to_string();
    assert!(msg.contains(file), "message does not name {file}: {msg}");
    assert!(
        err.file().ends_with(file),
        "file() is {}",
        err.file().display()
    );
    if let Some(k) = key {
        assert!(
            msg.contains(&format!("key {k}:")),
            "message does not name key {k}: {msg}"
        );
        assert_eq!(err.key(), Some(k), "{msg}");
    }
    msg
}

// ------------------------------------------------------------------------------------------------
// Each loader recovers the rig

#[test]
fn opencv_filestorage_yaml_recovers_the_rig() {
    let rig = load_opencv(&data("opencv_stereo.yaml"), None, 1.0).unwrap();
    assert_rig(&rig, &truth(), &EXACT);
}

#[test]
fn opencv_filestorage_json_recovers_the_rig() {
    let rig = load_opencv(&data("opencv_stereo.json"), None, 1.0).unwrap();
    assert_rig(&rig, &truth(), &EXACT);
}

#[test]
fn opencv_sample_names_in_metres_with_eight_coefficients_and_no_size() {
    // M1/M2 names, D with 8 entries (k4..k6 zero), T in metres, no image size in the file.
    let path = data("opencv_stereo_calib_m.yml");
    let rig = load_opencv(&path, Some((640, 480)), 1000.0).unwrap();
    assert_rig(&rig, &truth(), &EXACT);

    let msg = message(
        load_opencv(&path, None, 1000.0).unwrap_err(),
        "opencv_stereo_calib_m.yml",
        Some("imageSize"),
    );
    assert!(msg.contains("`width` and `height`"), "{msg}");

    // Read as millimetres, the baseline is 8 micrometres: nothing guesses the unit.
    let rig = load_opencv(&path, Some((640, 480)), 1.0).unwrap();
    assert!((rig.baseline() - 0.008000325).abs() < 1e-8);
}

#[test]
fn plain_nested_lists_with_lower_case_keys() {
    let rig = load_opencv(&data("stereo_plain.yaml"), None, 1.0).unwrap();
    assert_rig(&rig, &truth(), &EXACT);
}

#[test]
fn opencv_size_in_the_file_must_agree_with_the_configuration() {
    let path = data("opencv_stereo.yaml");
    assert!(load_opencv(&path, Some((640, 480)), 1.0).is_ok());
    let msg = message(
        load_opencv(&path, Some((1280, 960)), 1.0).unwrap_err(),
        "opencv_stereo.yaml",
        Some("imageSize"),
    );
    assert!(msg.contains("1280"), "{msg}");
}

#[test]
fn kalibr_camchain_recovers_the_rig() {
    let rig = load_kalibr(&data("camchain-gelstereo.yaml")).unwrap();
    assert_rig(&rig, &truth(), &EXACT);
}

#[test]
fn ros_rectified_pair_recovers_the_rig() {
    // camera_info_manager style (yaml-cpp, 17 significant digits).
    let rig = load_ros_pair(&data("ros_left.yaml"), &data("ros_right.yaml"), None).unwrap();
    assert_rig(&rig, &truth(), &EXACT);
}

/// An independent check of the ROS convention on the sample files themselves: with the rig the
/// loader returns, any point projects to the same rectified row in both images
/// (`p = P [R X; 1]` per camera, sensor_msgs/CameraInfo), with positive disparity.
#[test]
fn ros_rectification_makes_rows_equal_with_the_loaded_rig() {
    let rig = load_ros_pair(&data("ros_left.yaml"), &data("ros_right.yaml"), None).unwrap();
    let matrix = |file: &str, key: &str| -> Vec<f64> {
        let text = std::fs::read_to_string(data(file)).unwrap();
        let v: serde_yaml_ng::Value = serde_yaml_ng::from_str(&text).unwrap();
        v[key]["data"]
            .as_sequence()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let project = |file: &str, x: Vec3| {
        let (r, p) = (
            matrix(file, "rectification_matrix"),
            matrix(file, "projection_matrix"),
        );
        let r = Mat3::from_row_slice(&r);
        let y = r * x / 1000.0; // metres, like P's Tx
        let h = [y.x, y.y, y.z, 1.0];
        let row = |i: usize| (0..4).map(|j| p[4 * i + j] * h[j]).sum::<f64>();
        (row(0) / row(2), row(1) / row(2))
    };
    for x_left in [
        Vec3::new(0.0, 0.0, 25.0),
        Vec3::new(-6.0, 4.0, 18.0),
        Vec3::new(9.0, -7.5, 30.0),
    ] {
        let (ul, vl) = project("ros_left.yaml", x_left);
        let (ur, vr) = project("ros_right.yaml", rig.to_right(x_left));
        assert!((vl - vr).abs() < 1e-9, "rows {vl} vs {vr}");
        assert!(ul - ur > 0.0, "disparity {}", ul - ur);
    }
}

#[test]
fn ros_pair_from_camera_calibration_with_six_decimals() {
    // camera_calibration writes `%8f`: rectification matrices are orthonormal to only ~1e-6 and
    // Tx has six decimals, so the rig is recovered to that precision.
    let rig = load_ros_pair(&data("ost_left.yaml"), &data("ost_right.yaml"), None).unwrap();
    let tol = Tol {
        intrinsics: 1e-9,
        distortion: 1e-12,
        rotation: 1e-5,
        translation: 1e-4,
    };
    assert_rig(&rig, &truth(), &tol);
    // The result is an exact rotation all the same.
    let r = rig.rotation;
    assert!((r.transpose() * r - Mat3::identity()).amax() < 1e-12);
}

#[test]
fn ros_pair_with_an_extrinsics_file() {
    // Two monocular calibrations plus OpenCV R, T (millimetres unless `unit: m`).
    let (l, r) = (
        data("bad/ros_mono_left.yaml"),
        data("bad/ros_mono_right.yaml"),
    );
    let want = truth();
    let rig = load_ros_pair(&l, &r, Some(&data("opencv_stereo.yaml"))).unwrap();
    assert_camera("left", &rig.left, &want.left, &EXACT);
    assert_camera("right", &rig.right, &want.right, &EXACT);
    assert!((rig.rotation - want.rotation).amax() < 1e-9);
    assert!((rig.translation - want.translation).amax() < 1e-6);

    // The same extrinsics in metres, declared.
    let dir = scratch("ros_extrinsics_m");
    let r_cv = want.rotation.transpose();
    let t_cv = -(want.rotation.transpose() * want.translation) / 1000.0;
    let row = |i: usize| {
        format!(
            "[{:?}, {:?}, {:?}]",
            r_cv[(i, 0)],
            r_cv[(i, 1)],
            r_cv[(i, 2)]
        )
    };
    let text = format!(
        "unit: m\nR: [{}, {}, {}]\nT: [{:?}, {:?}, {:?}]\n",
        row(0),
        row(1),
        row(2),
        t_cv.x,
        t_cv.y,
        t_cv.z
    );
    let ext = dir.join("extrinsics.yaml");
    std::fs::write(&ext, &text).unwrap();
    let rig_m = load_ros_pair(&l, &r, Some(&ext)).unwrap();
    assert!((rig_m.translation - want.translation).amax() < 1e-9);

    // Without the `unit` key the same file is read as millimetres (a 8 micrometre baseline).
    std::fs::write(&ext, text.replace("unit: m\n", "")).unwrap();
    let rig_mm = load_ros_pair(&l, &r, Some(&ext)).unwrap();
    assert!((rig_mm.baseline() - want.baseline() / 1000.0).abs() < 1e-12);
}

// ------------------------------------------------------------------------------------------------
// Writers

#[test]
fn opencv_writer_round_trips() {
    let want = truth();
    let text = opencv_stereo_yaml(&want);
    assert!(text.starts_with("%YAML:1.0\n---\n"), "{text}");
    for key in [
        "imageSize:",
        "K1: !!opencv-matrix",
        "D1:",
        "K2:",
        "D2:",
        "R:",
        "T:",
    ] {
        assert!(text.contains(key), "no {key} in\n{text}");
    }
    assert!(text.contains("   dt: d\n"), "{text}");
    let dir = scratch("opencv_writer");
    let path = dir.join("stereo.yaml");
    std::fs::write(&path, &text).unwrap();
    let rig = load_opencv(&path, None, 1.0).unwrap();
    assert_rig(&rig, &want, &EXACT);
    // In OpenCV's convention: T is the left camera centre seen from the right camera, about -8 mm.
    let opencv = load_opencv(&data("opencv_stereo.yaml"), None, 1.0).unwrap();
    assert_rig(&opencv, &rig, &EXACT);

    // The file says mm; an import that says metres is refused, naming the key.
    let msg = message(
        load_opencv(&path, None, 1000.0).unwrap_err(),
        "stereo.yaml",
        Some("unit"),
    );
    assert!(msg.contains("unit = \"mm\""), "{msg}");

    // Cameras of different sizes survive too.
    let mut odd = want;
    odd.right.width = 800;
    odd.right.height = 600;
    std::fs::write(&path, opencv_stereo_yaml(&odd)).unwrap();
    assert_rig(&load_opencv(&path, None, 1.0).unwrap(), &odd, &EXACT);
}

#[test]
fn ros_writer_round_trips_with_the_opencv_writer_as_extrinsics() {
    let want = truth();
    let dir = scratch("ros_writer");
    let (l, r, e) = (
        dir.join("left.yaml"),
        dir.join("right.yaml"),
        dir.join("extrinsics.yaml"),
    );
    let left_text = ros_camera_info_yaml(&want.left, "gelstereo/left");
    assert!(
        left_text.contains("camera_name: gelstereo/left\n"),
        "{left_text}"
    );
    assert!(
        left_text.contains("distortion_model: plumb_bob\n"),
        "{left_text}"
    );
    std::fs::write(&l, left_text).unwrap();
    std::fs::write(&r, ros_camera_info_yaml(&want.right, "gelstereo/right")).unwrap();
    std::fs::write(&e, opencv_stereo_yaml(&want)).unwrap();
    let rig = load_ros_pair(&l, &r, Some(&e)).unwrap();
    assert_rig(&rig, &want, &EXACT);

    // Identity rectification and P = [K | 0] carry no extrinsics by themselves.
    let msg = message(load_ros_pair(&l, &r, None).unwrap_err(), "right.yaml", None);
    assert!(msg.contains("no extrinsics available"), "{msg}");

    // Odd camera names are quoted.
    let text = ros_camera_info_yaml(&want.left, "left: #1");
    std::fs::write(&l, &text).unwrap();
    assert!(load_ros_pair(&l, &r, Some(&e)).is_ok(), "{text}");
}

// ------------------------------------------------------------------------------------------------
// Bad files

#[test]
fn missing_k2_names_file_and_key() {
    let msg = message(
        load_opencv(&data("bad/opencv_missing_k2.yaml"), None, 1.0).unwrap_err(),
        "opencv_missing_k2.yaml",
        Some("K2"),
    );
    assert!(msg.contains("missing"), "{msg}");
}

#[test]
fn eight_number_camera_matrix_names_file_and_key() {
    let err = load_ros_pair(
        &data("bad/ros_left_camera_matrix_8.yaml"),
        &data("ros_right.yaml"),
        None,
    )
    .unwrap_err();
    let msg = message(
        err,
        "ros_left_camera_matrix_8.yaml",
        Some("camera_matrix.data"),
    );
    assert!(
        msg.ends_with(
            "ros_left_camera_matrix_8.yaml: key camera_matrix.data: expected 9 numbers, got 8"
        ),
        "{msg}"
    );
}

#[test]
fn equidistant_model_names_file_and_key() {
    let msg = message(
        load_kalibr(&data("bad/camchain_equidistant.yaml")).unwrap_err(),
        "camchain_equidistant.yaml",
        Some("cam1.distortion_model"),
    );
    assert!(msg.contains("equidistant"), "{msg}");
}

#[test]
fn non_orthonormal_rotation_names_file_and_key() {
    let msg = message(
        load_opencv(&data("bad/opencv_bad_rotation.yaml"), None, 1.0).unwrap_err(),
        "opencv_bad_rotation.yaml",
        Some("R"),
    );
    assert!(msg.contains("orthonormal"), "{msg}");
}

#[test]
fn truncated_file_names_file_and_key() {
    let msg = message(
        load_opencv(&data("bad/opencv_truncated.yaml"), None, 1.0).unwrap_err(),
        "opencv_truncated.yaml",
        Some("T"),
    );
    assert!(msg.contains("truncated"), "{msg}");
}

#[test]
fn rational_model_with_non_zero_k4_is_refused() {
    let msg = message(
        load_opencv(&data("bad/opencv_rational.yaml"), None, 1.0).unwrap_err(),
        "opencv_rational.yaml",
        Some("D1"),
    );
    assert!(msg.contains("k4 = 0.012"), "{msg}");
}

#[test]
fn monocular_ros_pair_has_no_extrinsics() {
    let msg = message(
        load_ros_pair(
            &data("bad/ros_mono_left.yaml"),
            &data("bad/ros_mono_right.yaml"),
            None,
        )
        .unwrap_err(),
        "ros_mono_right.yaml",
        None,
    );
    assert!(msg.contains("no extrinsics available"), "{msg}");
    assert!(msg.contains("ros_mono_left.yaml"), "{msg}");
}

#[test]
fn wrong_format_and_unreadable_files() {
    // A Kalibr file given to the OpenCV importer says what it looks like.
    let msg = message(
        load_opencv(&data("camchain-gelstereo.yaml"), None, 1.0).unwrap_err(),
        "camchain-gelstereo.yaml",
        Some("K1"),
    );
    assert!(msg.contains("import = \"kalibr\""), "{msg}");

    let msg = message(
        load_kalibr(&data("opencv_stereo.yaml")).unwrap_err(),
        "opencv_stereo.yaml",
        Some("cam0"),
    );
    assert!(msg.contains("import = \"opencv\""), "{msg}");

    let missing = data("no_such_file.yaml");
    let msg = message(
        load_opencv(&missing, None, 1.0).unwrap_err(),
        "no_such_file.yaml",
        None,
    );
    assert!(msg.contains("cannot read"), "{msg}");

    let dir = scratch("wrong_format");
    let xml = dir.join("stereo.xml");
    std::fs::write(
        &xml,
        "<?xml version=\"1.0\"?>\n<opencv_storage>\n</opencv_storage>\n",
    )
    .unwrap();
    let msg = message(
        load_opencv(&xml, None, 1.0).unwrap_err(),
        "stereo.xml",
        None,
    );
    assert!(msg.contains("XML"), "{msg}");

    let empty = dir.join("empty.yaml");
    std::fs::write(&empty, "").unwrap();
    message(load_kalibr(&empty).unwrap_err(), "empty.yaml", None);
}

#[test]
fn bad_values_name_their_keys() {
    let dir = scratch("bad_values");
    let good = std::fs::read_to_string(data("opencv_stereo.yaml")).unwrap();
    let cases: &[(&str, &str, &str, &str)] = &[
        // (what to replace, replacement, key, part of the message)
        (
            "data: [ 452., 0.,",
            "data: [ -452., 0.,",
            "K1",
            "focal length fx = -452 must be positive",
        ),
        (
            "   data: [ -7.9995504496151995e+00, -2.2845585668863074e-02,\n       1.0895266530340786e-01 ]",
            "   data: [ 0., 0., 0. ]",
            "T",
            "baseline is zero",
        ),
        (
            "   data: [ -7.9995504496151995e+00, -2.2845585668863074e-02,\n       1.0895266530340786e-01 ]",
            "   data: [ -7.9995504496151995e+00, .Nan, 1. ]",
            "T.data[1]",
            "not a finite number",
        ),
        (
            "imageSize: [ 640, 480 ]",
            "imageSize: [ 320, 240 ]",
            "K1",
            "outside the image width 320",
        ),
        (
            "D2: !!opencv-matrix\n   rows: 1\n   cols: 5",
            "D2: !!opencv-matrix\n   rows: 1\n   cols: 6",
            "D2",
            "rows 1 x cols 6 do not match its 5 numbers",
        ),
    ];
    for (i, (from, to, key, part)) in cases.iter().enumerate() {
        assert!(good.contains(from), "case {i}: {from}");
        let path = dir.join(format!("case{i}.yaml"));
        std::fs::write(&path, good.replacen(from, to, 1)).unwrap();
        let err = load_opencv(&path, None, 1.0).unwrap_err();
        let msg = message(err, &format!("case{i}.yaml"), Some(key));
        assert!(msg.contains(part), "case {i}: {msg}");
    }

    // D with 6 coefficients is no OpenCV model.
    let d = "   data: [ -1.4799999999999999e-01, 5.7000000000000002e-02,\n       -2.9999999999999997e-04, 5.0000000000000001e-04, 0. ]";
    assert!(good.contains(d));
    let path = dir.join("d6.yaml");
    std::fs::write(
        &path,
        good.replace(d, "   data: [ -0.148, 0.057, -0.0003, 0.0005, 0., 0. ]")
            .replace(
                "D2: !!opencv-matrix\n   rows: 1\n   cols: 5",
                "D2: !!opencv-matrix\n   rows: 1\n   cols: 6",
            ),
    )
    .unwrap();
    let msg = message(
        load_opencv(&path, None, 1.0).unwrap_err(),
        "d6.yaml",
        Some("D2"),
    );
    assert!(msg.contains("got 6"), "{msg}");
}

/// Truncated files fail with the file's name (every single cut is tried in memory by the unit
/// tests in src/config/import/mod.rs; this goes through the file system at a coarser stride).
#[test]
fn truncations_are_errors_naming_the_file_not_panics() {
    let dir = scratch("truncations");
    for name in [
        "opencv_stereo.yaml",
        "opencv_stereo.json",
        "camchain-gelstereo.yaml",
        "ros_right.yaml",
    ] {
        let text = std::fs::read_to_string(data(name)).unwrap();
        let path = dir.join(name);
        let mut ok = 0;
        for cut in (0..text.len()).step_by(23) {
            std::fs::write(&path, &text[..cut]).unwrap();
            let result = match name {
                "camchain-gelstereo.yaml" => load_kalibr(&path),
                "ros_right.yaml" => load_ros_pair(&data("ros_left.yaml"), &path, None),
                _ => load_opencv(&path, None, 1.0),
            };
            match result {
                Ok(_) => ok += 1,
                Err(e) => {
                    let msg = e.to_string();
                    assert!(msg.contains(name), "cut {cut}: {msg}");
                }
            }
        }
        // Only cuts inside the unused trailing keys (or the last digits of a number) still load.
        assert!(ok < text.len() / 23 / 2, "{name}: {ok} truncations loaded");
    }
}

// ------------------------------------------------------------------------------------------------
// Through the sensor configuration

#[test]
fn sensor_config_imports_an_opencv_calibration_and_builds_a_model() {
    let dir = scratch("sensor_opencv");
    std::fs::copy(data("opencv_stereo.yaml"), dir.join("stereo.yaml")).unwrap();
    let toml = tip_toml_with("[cameras]\nimport = \"opencv\"\nfile = \"stereo.yaml\"\n");
    assert!(!toml.contains("[cameras.left]") && !toml.contains("rotation_rpy_deg"));
    let path = dir.join("tip.toml");
    std::fs::write(&path, &toml).unwrap();

    let cfg = SensorConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
    assert_rig(&cfg.rig, &truth(), &EXACT);

    // The model works: every reference marker projects into both images and reconstructs.
    let model = cfg.model();
    let markers = cfg.markers_at(&cfg.values).unwrap();
    assert!(!markers.is_empty());
    for m in &markers {
        let (l, r) = model.project_pair(&m.position);
        let (l, r) = (l.expect("left pixel"), r.expect("right pixel"));
        assert!(cfg.rig.left.contains(l) && cfg.rig.right.contains(r));
        let p = model
            .reconstruct(&[l.x, l.y, r.x, r.y])
            .expect("reconstruct");
        assert!(
            (p.point - m.position).norm() < 1e-6,
            "marker {}: {:?} vs {:?}",
            m.id,
            p.point,
            m.position
        );
    }
}

#[test]
fn sensor_config_reports_an_import_error_with_file_and_key() {
    let dir = scratch("sensor_kalibr_bad");
    std::fs::copy(
        data("bad/camchain_equidistant.yaml"),
        dir.join("camchain.yaml"),
    )
    .unwrap();
    let path = dir.join("tip.toml");
    std::fs::write(
        &path,
        tip_toml_with("[cameras]\nimport = \"kalibr\"\nfile = \"camchain.yaml\"\n"),
    )
    .unwrap();
    let msg = SensorConfig::load(&path).unwrap_err().to_string();
    assert!(msg.contains("tip.toml"), "{msg}");
    assert!(msg.contains("camchain.yaml"), "{msg}");
    assert!(msg.contains("key cam1.distortion_model:"), "{msg}");
}
