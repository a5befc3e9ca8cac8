//! Zhang stereo calibration on independently rendered views (`common/render.rs`): detected
//! corners in, intrinsics, distortion and extrinsics against the truth out; and the CPAM baseline.

mod common;
use common::render;

use gelstereo::calibration::cpam::calibrate_cpam;
use gelstereo::calibration::zhang::{calibrate_stereo, StereoView, ZhangOptions};
use gelstereo::detect::checkerboard::{detect_stereo, Board, DetectOptions};
use gelstereo::geometry::{Rng, StereoRig, Vec2};
use nalgebra::Rotation3;
use render::*;

fn views(rig: &StereoRig, n: usize, seed: u64) -> Vec<StereoView> {
    let board = board();
    let mut rng = Rng::new(seed);
    let poses: Vec<Pose> = (0..n)
        .map(|_| random_pose(rig, &board, &mut rng, 15.0))
        .collect();
    use rayon::prelude::*;
    let imgs: Vec<_> = poses
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let mut rng = Rng::new(seed * 1000 + i as u64);
            (
                render(&rig.left, &board, p, 2.0, 0.0, &mut rng),
                render(&rig.right, &board, &p.in_right(rig), 2.0, 0.0, &mut rng),
            )
        })
        .collect();
    imgs.par_iter()
        .map(|(l, r)| {
            let (a, b) = detect_stereo(l, r, &board, &DetectOptions::default());
            StereoView::from_detections(a.ok().as_ref(), b.ok().as_ref())
        })
        .collect()
}

/// The exact corners of `board` at `pose` in both cameras of `rig`.
fn exact_view(rig: &StereoRig, board: &Board, pose: &Pose) -> StereoView {
    StereoView {
        left: Some(render::truth(&rig.left, board, pose)),
        right: Some(render::truth(&rig.right, board, &pose.in_right(rig))),
    }
}

/// `n` exact views of `board` at random poses.
fn exact_views(rig: &StereoRig, board: &Board, n: usize, rng: &mut Rng) -> Vec<StereoView> {
    (0..n)
        .map(|_| exact_view(rig, board, &random_pose(rig, board, rng, 15.0)))
        .collect()
}

/// Every corner of the view at least 10 px inside both 640 x 480 images.
fn well_inside(v: &StereoView) -> bool {
    [&v.left, &v.right].into_iter().flatten().all(|pts| {
        pts.iter()
            .all(|q| q.x > 10.0 && q.y > 10.0 && q.x < 630.0 && q.y < 470.0)
    })
}

fn rotation_error_deg(a: &nalgebra::Matrix3<f64>, b: &nalgebra::Matrix3<f64>) -> f64 {
    Rotation3::from_matrix_unchecked(a.transpose() * b)
        .angle()
        .to_degrees()
}

#[test]
fn twenty_in_air_views_recover_the_rig() {
    let truth = rig();
    let v = views(&truth, 20, 21);
    assert!(v.iter().all(|v| v.left.is_some() && v.right.is_some()));
    let c = calibrate_stereo(
        &board(),
        &v,
        (640, 480),
        (640, 480),
        &ZhangOptions::default(),
    )
    .expect("calibration");
    eprintln!("{}", gelstereo::calibration::report::summary_table(&c));
    for (est, tru) in [(&c.rig.left, &truth.left), (&c.rig.right, &truth.right)] {
        let df = ((est.fx - tru.fx) / tru.fx)
            .abs()
            .max(((est.fy - tru.fy) / tru.fy).abs());
        let dc = (est.cx - tru.cx).abs().max((est.cy - tru.cy).abs());
        eprintln!("focal rel err {df:.2e}, principal point err {dc:.3} px");
        assert!(df < 1e-3, "focal length off by {df}");
        assert!(dc < 0.5, "principal point off by {dc} px");
    }
    let dt = (c.rig.translation - truth.translation).norm();
    let dr = rotation_error_deg(&c.rig.rotation, &truth.rotation);
    eprintln!(
        "translation err {dt:.4} mm, rotation err {dr:.5} deg, rms {:.4} px",
        c.rms_px
    );
    assert!(dt < 0.05, "translation off by {dt} mm");
    assert!(dr < 0.01, "rotation off by {dr} deg");
    assert!(c.rms_px < 0.06, "rms {}", c.rms_px);
    // The standard deviations are of the size of the errors.
    assert!(c.left_std.fx > 0.0 && c.left_std.fx < 2.0);
    assert!(c.translation_std_mm.iter().all(|s| *s > 0.0 && *s < 0.1));
    assert!(!c.principal_point_fixed);
}

#[test]
fn exact_corners_give_an_exact_calibration() {
    let truth = rig();
    let board = board();
    let mut rng = Rng::new(2);
    let v = exact_views(&truth, &board, 8, &mut rng);
    let c = calibrate_stereo(&board, &v, (640, 480), (640, 480), &ZhangOptions::default()).unwrap();
    assert!(c.rms_px < 1e-6, "rms {}", c.rms_px);
    assert!((c.rig.left.fx - truth.left.fx).abs() < 1e-5);
    assert!((c.rig.right.distortion.k1 - truth.right.distortion.k1).abs() < 1e-7);
    assert!((c.rig.translation - truth.translation).norm() < 1e-6);
}

#[test]
fn views_seen_by_one_camera_only_still_count() {
    let truth = rig();
    let board = board();
    let mut rng = Rng::new(12);
    let mut v: Vec<StereoView> = (0..7)
        .map(|_| {
            let p = random_pose(&truth, &board, &mut rng, 15.0);
            let mut v = exact_view(&truth, &board, &p);
            // Left then right, as the views' noise was always drawn.
            for q in [&mut v.left, &mut v.right].into_iter().flatten().flatten() {
                *q += Vec2::new(0.02 * rng.normal(), 0.02 * rng.normal());
            }
            v
        })
        .collect();
    v[1].right = None;
    v[4].left = None;
    let c = calibrate_stereo(&board, &v, (640, 480), (640, 480), &ZhangOptions::default()).unwrap();
    assert!(c.views[1].rms_right_px.is_none() && c.views[4].rms_left_px.is_none());
    assert!((c.rig.translation - truth.translation).norm() < 0.1);
}

#[test]
fn cpam_on_single_plane_views_holds_the_principal_point_and_triangulates_the_plane() {
    // Stand-in for the board pressed on a flat gel: every view has the board in one plane (moved
    // and turned within it), so the closed form is degenerate.
    let truth = rig();
    let board = board();
    let mut rng = Rng::new(31);
    let base = Rotation3::from_euler_angles(0.15, -0.1, 0.0);
    let mut v = Vec::new();
    while v.len() < 10 {
        let spin = Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), rng.range(-0.4, 0.4));
        let rot = base * spin;
        let centre =
            nalgebra::Vector3::new(30.0 + rng.range(-40.0, 40.0), rng.range(-30.0, 30.0), 0.0);
        // Points on the plane z' = 400 of the tilted frame `base`.
        let c = base * nalgebra::Vector3::new(centre.x, centre.y, 0.0)
            + nalgebra::Vector3::new(0.0, 0.0, 400.0);
        let t = c - rot * nalgebra::Vector3::new(80.0, 50.0, 0.0);
        let p = Pose { rot, t };
        let view = exact_view(&truth, &board, &p);
        if well_inside(&view) {
            v.push(view);
        }
    }
    let (c, model) = calibrate_cpam(
        &board,
        &v,
        (640, 480),
        (640, 480),
        &ZhangOptions::default(),
        None,
    )
    .unwrap();
    assert!(c.principal_point_fixed);
    assert!(model.stack.interfaces.is_empty());
    // Corners of the views triangulate to a board of the right size.
    let l = v[0].left.as_ref().unwrap();
    let r = v[0].right.as_ref().unwrap();
    let p0 = model
        .reconstruct(&[l[0].x, l[0].y, r[0].x, r[0].y])
        .unwrap()
        .point;
    let p8 = model
        .reconstruct(&[l[8].x, l[8].y, r[8].x, r[8].y])
        .unwrap()
        .point;
    let len = (p8 - p0).norm();
    assert!((len - 160.0).abs() < 1.0, "board row length {len} mm");
}

#[test]
fn outputs_load_back_through_the_importers() {
    let truth = rig();
    let board = board();
    let mut rng = Rng::new(7);
    let v = exact_views(&truth, &board, 6, &mut rng);
    let c = calibrate_stereo(&board, &v, (640, 480), (640, 480), &ZhangOptions::default()).unwrap();
    let dir = std::env::temp_dir().join(format!("gelstereo-zhang-{}", std::process::id()));
    let files = gelstereo::calibration::report::write_outputs(&c, &dir).unwrap();
    let a = gelstereo::config::import::load_opencv(&files.stereo, None, 1.0).unwrap();
    let b =
        gelstereo::config::import::load_ros_pair(&files.left, &files.right, Some(&files.stereo))
            .unwrap();
    for r in [a, b] {
        assert!((r.left.fx - c.rig.left.fx).abs() < 1e-9);
        assert!((r.right.distortion.k1 - c.rig.right.distortion.k1).abs() < 1e-12);
        assert!((r.translation - c.rig.translation).norm() < 1e-9);
        assert!((r.rotation - c.rig.rotation).amax() < 1e-9);
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&files.report).unwrap()).unwrap();
    assert!(report["rms_px"].as_f64().unwrap() < 1e-6);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cpam_on_fronto_parallel_views_needs_and_holds_initial_cameras() {
    // A board on a flat plate square to the cameras: the focal length is undetermined.
    let truth = rig();
    let board = board();
    let mut rng = Rng::new(41);
    let mut v = Vec::new();
    while v.len() < 8 {
        let rot = Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), rng.range(-0.5, 0.5));
        let c =
            nalgebra::Vector3::new(30.0 + rng.range(-50.0, 50.0), rng.range(-40.0, 40.0), 380.0);
        let p = Pose {
            rot,
            t: c - rot * nalgebra::Vector3::new(80.0, 50.0, 0.0),
        };
        let view = exact_view(&truth, &board, &p);
        if well_inside(&view) {
            v.push(view);
        }
    }
    let opts = ZhangOptions::default();
    assert!(calibrate_cpam(&board, &v, (640, 480), (640, 480), &opts, None).is_err());
    let (c, model) =
        calibrate_cpam(&board, &v, (640, 480), (640, 480), &opts, Some(&truth)).unwrap();
    assert!(c.focal_fixed && c.principal_point_fixed);
    assert_eq!(c.rig.left.fx, truth.left.fx);
    assert!(c.rms_px < 1e-3, "rms {}", c.rms_px);
    let l = v[0].left.as_ref().unwrap();
    let r = v[0].right.as_ref().unwrap();
    let p0 = model
        .reconstruct(&[l[0].x, l[0].y, r[0].x, r[0].y])
        .unwrap()
        .point;
    let p8 = model
        .reconstruct(&[l[8].x, l[8].y, r[8].x, r[8].y])
        .unwrap()
        .point;
    assert!(((p8 - p0).norm() - 160.0).abs() < 0.5);
}

// ------------------------------------------------------------------------------------------------
// On the simulator's recordings.

use common::simulated;

use gelstereo::calibration::zhang::{StereoCalibration, REFINE_ROUNDS};
use gelstereo::sim::Scene;

/// In air, as `gelstereo calibrate stereo` does: calibrated, then the corners refined with the
/// calibrated lenses and calibrated again, `REFINE_ROUNDS` times.
fn simulated_calibration_seeded(
    design: &str,
    scene: Scene,
    n: usize,
    seed: u64,
) -> (StereoRig, StereoCalibration) {
    simulated_calibration_tilted(design, scene, n, seed, None)
}

/// [`simulated_calibration_seeded`] with the checkerboard scene's board tilt.
fn simulated_calibration_tilted(
    design: &str,
    scene: Scene,
    n: usize,
    seed: u64,
    board_tilt_deg: Option<f64>,
) -> (StereoRig, StereoCalibration) {
    use rayon::prelude::*;
    let (cfg, frames) = simulated::frames_tilted(design, scene, n, seed, board_tilt_deg);
    let board = simulated::board(&cfg, scene);
    let opts = DetectOptions::default();
    let mut views: Vec<StereoView> = frames
        .par_iter()
        .map(|f| {
            let (l, r) = detect_stereo(&f.left, &f.right, &board, &opts);
            StereoView::from_detections(l.ok().as_ref(), r.ok().as_ref())
        })
        .collect();
    let size = (cfg.rig.left.width, cfg.rig.left.height);
    // Corner RMS against the exact projections.
    let rms = |views: &[StereoView]| {
        let (mut sq, mut m) = (0.0, 0);
        for (v, f) in views.iter().zip(&frames) {
            for (left, pts) in [(true, &v.left), (false, &v.right)] {
                if let Some(p) = pts {
                    let (s, k, _) = simulated::errors(p, &simulated::exact(&f.truth, &board, left));
                    sq += s;
                    m += k;
                }
            }
        }
        (sq / m.max(1) as f64).sqrt()
    };
    let c = if scene == Scene::Air {
        let zo = ZhangOptions::default();
        let detected = rms(&views);
        let mut c = calibrate_stereo(&board, &views, size, size, &zo);
        for _ in 0..REFINE_ROUNDS {
            let Ok(rig) = c.as_ref().map(|c| c.rig) else {
                break;
            };
            views = frames
                .par_iter()
                .zip(&views)
                .map(|(f, v)| v.refined(&board, &f.left, &f.right, &rig, &opts))
                .collect();
            c = calibrate_stereo(&board, &views, size, size, &zo);
        }
        let refined = rms(&views);
        eprintln!(
            "{design} seed {seed}: corner RMS {detected:.4} px detected, {refined:.4} px refined"
        );
        assert!(
            refined <= detected && refined < 0.05,
            "{design} seed {seed}: refined corner RMS {refined} px, detected {detected} px"
        );
        c
    } else {
        calibrate_cpam(
            &board,
            &views,
            size,
            size,
            &ZhangOptions::default(),
            Some(&cfg.rig),
        )
        .map(|(c, _)| c)
    }
    .expect("calibration");
    (cfg.rig, c)
}

/// (max relative focal error, max principal point error px, translation error mm, rotation
/// error degrees).
fn rig_errors(est: &StereoRig, truth: &StereoRig) -> (f64, f64, f64, f64) {
    let mut f: f64 = 0.0;
    let mut c: f64 = 0.0;
    for (e, t) in [(&est.left, &truth.left), (&est.right, &truth.right)] {
        f = f
            .max(((e.fx - t.fx) / t.fx).abs())
            .max(((e.fy - t.fy) / t.fy).abs());
        c = c.max((e.cx - t.cx).abs()).max((e.cy - t.cy).abs());
    }
    (
        f,
        c,
        (est.translation - truth.translation).norm(),
        rotation_error_deg(&est.rotation, &truth.rotation),
    )
}

/// Issue 5's targets on 20 simulated in-air views: focal lengths within 0.1%, principal points
/// within 0.5 px, stereo translation within 0.05 mm and rotation within 0.01 degree.
fn assert_in_air_targets(design: &str, seed: u64) {
    let (truth, c) = simulated_calibration_seeded(design, Scene::Air, 20, seed);
    let (f, pp, t, r) = rig_errors(&c.rig, &truth);
    let r_std = c.rotation_std_deg.iter().map(|s| s * s).sum::<f64>().sqrt();
    let both = c
        .views
        .iter()
        .filter(|v| v.rms_left_px.is_some() && v.rms_right_px.is_some())
        .count();
    eprintln!(
        "{design} air seed {seed}: {both} views in both, focal {:.4}%, principal point {pp:.3} px, T {t:.4} mm, R {r:.5} deg (std {r_std:.5}), rms {:.4} px",
        100.0 * f,
        c.rms_px
    );
    // The simulator poses the board with a detection margin: no view is lost.
    assert_eq!(
        both, 20,
        "{design} seed {seed}: views detected in both images"
    );
    assert!(f < 1e-3, "{design} seed {seed}: focal length off by {f}");
    assert!(
        pp < 0.5,
        "{design} seed {seed}: principal point off by {pp} px"
    );
    assert!(t < 0.05, "{design} seed {seed}: translation off by {t} mm");
    assert!(
        r < 0.01,
        "{design} seed {seed}: rotation off by {r} deg, std {r_std}"
    );
    assert!(c.rms_px < 0.05, "{design} seed {seed}: rms {} px", c.rms_px);
}

#[test]
fn twenty_simulated_in_air_views_meet_the_targets() {
    // Palm2.0's board: 9 x 7 inner corners of 2 mm. Rotation errors 0.0023 to 0.0075 degrees,
    // its std 0.0074 to 0.0077 (BENCHMARKS.md, issue 5).
    for seed in 1..=4 {
        assert_in_air_targets("palm2", seed);
    }
}

#[test]
fn twenty_simulated_in_air_views_of_the_tip_meet_the_targets() {
    // The Tip's in-air board (`air_board`): 11 x 8 inner corners of 1.5 mm. Its 7 x 5 gel board
    // gave a rotation std of about 0.010 degrees on 20 views, missing 0.01 on 3 of these 4
    // seeds; this one gives 0.0049 to 0.0058 and errors of 0.0031 to 0.0086 (BENCHMARKS.md).
    for seed in 1..=4 {
        assert_in_air_targets("tip", seed);
    }
}

#[test]
fn cpam_from_simulated_views_through_the_gel() {
    // Boards laid flat on the Tip's contact, which is square to the cameras: one fronto-parallel
    // plane, so the focal length is held.
    let (_, c) = simulated_calibration_tilted("tip", Scene::Checkerboard, 15, 1, Some(0.0));
    assert!(c.focal_fixed);
    assert!(c.rms_px < 0.05, "rms {}", c.rms_px);
    // Pressed in at a tilt (the scene's default) the planes differ and the focal length is free.
    let (_, c) = simulated_calibration_tilted("tip", Scene::Checkerboard, 15, 1, None);
    eprintln!("cpam on tilted boards: rms {:.4} px", c.rms_px);
    assert!(!c.focal_fixed);
    assert!(c.rms_px < 0.05, "rms {}", c.rms_px);
}

// ------------------------------------------------------------------------------------------------
// The command line.

fn gelstereo(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_gelstereo"))
        .args(args)
        .output()
        .expect("run gelstereo")
}

#[test]
fn calibrate_stereo_on_a_simulated_recording_writes_loadable_files() {
    let dir = std::env::temp_dir().join(format!("gelstereo-cal-cli-{}", std::process::id()));
    let rec = dir.join("air");
    let out = dir.join("cal");
    let rec_s = rec.to_string_lossy().to_string();
    let out_s = out.to_string_lossy().to_string();
    let o = gelstereo(&[
        "simulate", "-c", "palm2", "--scene", "air", "--frames", "12", "--out", &rec_s, "--force",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = gelstereo(&["calibrate", "stereo", &rec_s, "--out", &out_s]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(text.contains("RMS reprojection error"), "{text}");
    assert!(text.contains("corners in both images of 12"), "{text}");
    let rig = gelstereo::config::import::load_opencv(&out.join("stereo.yaml"), None, 1.0).unwrap();
    let truth = gelstereo::config::SensorConfig::builtin("palm2")
        .unwrap()
        .rig;
    let (f, pp, t, _) = rig_errors(&rig, &truth);
    assert!(f < 2e-3 && pp < 1.0 && t < 0.1, "{f} {pp} {t}");
    for name in ["left.yaml", "right.yaml", "calibration.json"] {
        assert!(out.join(name).exists(), "{name}");
    }
    // Bad input is a usage error (exit code 2).
    let o = gelstereo(&[
        "calibrate",
        "stereo",
        &rec_s,
        "--out",
        &out_s,
        "--board",
        "9x7",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let missing = dir.join("nothing").to_string_lossy().to_string();
    let o = gelstereo(&["calibrate", "stereo", &missing, "--out", &out_s]);
    assert_eq!(o.status.code(), Some(2));
    // A board the views do not show: every view rejected, the calibration fails, the input's
    // fault (exit code 2).
    let o = gelstereo(&[
        "calibrate",
        "stereo",
        &rec_s,
        "--out",
        &out_s,
        "--board",
        "5x4x2",
    ]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `calibrate stereo`'s output used as a user would: a sensor configuration whose `[cameras]`
/// table imports the written `stereo.yaml` (the lines README shows), then `reconstruct` of pixels
/// of known points in the gel. The in-air calibration's small errors move the points by
/// hundredths of a millimetre at most.
const END_TO_END_MM: f64 = 0.05;

#[test]
fn calibrate_stereo_output_feeds_reconstruct() {
    let dir = std::env::temp_dir().join(format!("gelstereo-cal-e2e-{}", std::process::id()));
    let (rec, cal) = (dir.join("air"), dir.join("cal"));
    let s = |p: &std::path::Path| p.to_string_lossy().to_string();
    let o = gelstereo(&[
        "simulate",
        "-c",
        "palm2",
        "--scene",
        "air",
        "--out",
        &s(&rec),
        "--force",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = gelstereo(&["calibrate", "stereo", &s(&rec), "--out", &s(&cal)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // config/palm2.toml with its inline camera tables replaced by the import (a path relative
    // to the configuration's folder).
    let toml = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/palm2.toml"),
    )
    .unwrap();
    let mut cfg_text = String::new();
    let (mut skipping, mut inserted) = (false, false);
    for line in toml.lines() {
        if line.trim_start().starts_with('[') {
            skipping = line.trim_start().starts_with("[cameras");
            if skipping && !inserted {
                cfg_text.push_str("[cameras]\nimport = \"opencv\"\nfile = \"cal/stereo.yaml\"\n");
                cfg_text.push_str("unit = \"mm\"\n\n");
                inserted = true;
            }
        }
        if !skipping {
            cfg_text.push_str(line);
            cfg_text.push('\n');
        }
    }
    assert!(inserted);
    let cfg_path = dir.join("palm2-calibrated.toml");
    std::fs::write(&cfg_path, cfg_text).unwrap();
    let o = gelstereo(&["info", "--config", &s(&cfg_path)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Points in the gel: the markers, and the same a millimetre deeper; their pixels in the true
    // sensor (the simulated one: the built-in configuration).
    let truth = gelstereo::config::SensorConfig::builtin("palm2").unwrap();
    let markers = truth.markers_at(&truth.values).unwrap();
    let mut points = vec![];
    for m in markers.iter().step_by(7) {
        points.push(m.position);
        points.push(m.position - m.position.normalize());
    }
    let mut csv = String::from("x,y,z\n");
    for p in &points {
        csv.push_str(&format!("{},{},{}\n", p.x, p.y, p.z));
    }
    let pts_path = dir.join("points.csv");
    std::fs::write(&pts_path, csv).unwrap();
    let o = gelstereo(&["project", "--config", "palm2", &s(&pts_path)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let px_path = dir.join("pixels.csv");
    std::fs::write(&px_path, &o.stdout).unwrap();
    let o = gelstereo(&["reconstruct", "--config", &s(&cfg_path), &s(&px_path)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    let (mut worst, mut n): (f64, usize) = (0.0, 0);
    for (line, p) in text.lines().skip(1).zip(&points) {
        let f: Vec<f64> = line.split(',').filter_map(|x| x.parse().ok()).collect();
        if f.len() < 3 {
            continue; // not visible in both cameras
        }
        worst = worst.max((gelstereo::geometry::Vec3::new(f[0], f[1], f[2]) - p).norm());
        n += 1;
    }
    eprintln!(
        "calibrated stereo -> reconstruct: {n} of {} points, worst error {worst:.4} mm",
        points.len()
    );
    assert!(n * 2 >= points.len(), "only {n} points reconstructed");
    assert!(worst < END_TO_END_MM, "worst error {worst} mm");
    let _ = std::fs::remove_dir_all(&dir);
}
