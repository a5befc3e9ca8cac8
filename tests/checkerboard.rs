//! Checkerboard detection on synthetic views rendered by `common/render.rs` (independent of the
//! simulator): sub-pixel accuracy against exact projections, ordering, and rejections.

mod common;
use common::render;

use gelstereo::detect::checkerboard::{
    detect, detect_stereo, noise_floor, Board, DetectError, DetectOptions, OrderingRule,
};
use gelstereo::geometry::{Distortion, Rng, Vec2};
use nalgebra::{Rotation3, Vector3};
use render::*;

fn rms(a: &[Vec2], b: &[Vec2]) -> f64 {
    assert_eq!(a.len(), b.len());
    (a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).norm_squared())
        .sum::<f64>()
        / a.len() as f64)
        .sqrt()
}

#[test]
fn corners_are_within_0_05_px_rms_of_the_exact_projections_at_default_noise() {
    let rig = rig();
    let board = board();
    let mut rng = Rng::new(11);
    let opts = DetectOptions::default();
    let mut sq = 0.0;
    let mut n = 0;
    let mut worst: f64 = 0.0;
    for _ in 0..12 {
        let pose = random_pose(&rig, &board, &mut rng, 15.0);
        let img = render(&rig.left, &board, &pose, 2.0, 0.0, &mut rng);
        let c = detect(&img, &board, &opts).expect("detected");
        assert_eq!(c.rule, OrderingRule::Colour);
        let t = truth(&rig.left, &board, &pose);
        for (p, q) in c.points.iter().zip(&t) {
            sq += (p - q).norm_squared();
            n += 1;
            worst = worst.max((p - q).norm());
        }
    }
    let e = (sq / n as f64).sqrt();
    eprintln!("corner RMS {e:.4} px, worst {worst:.4} px over {n} corners");
    assert!(e < 0.05, "corner RMS {e} px");
    assert!(worst < 0.25, "worst corner {worst} px");
}

/// The corners' noise floor, predicted from one image, against the scatter of the corners of
/// the same view over fresh noise: the floor must be what independent noise does to them, since
/// a calibration counts everything above it as bias.
#[test]
fn the_noise_floor_predicts_the_corners_scatter_over_fresh_noise() {
    let rig = rig();
    let board = board();
    let mut rng = Rng::new(21);
    let opts = DetectOptions::default();
    for sigma in [1.0, 3.0, 6.0] {
        let pose = random_pose(&rig, &board, &mut rng, 15.0);
        let clean = render(&rig.left, &board, &pose, 0.0, 0.8, &mut rng);
        let noisy = |rng: &mut Rng| {
            image::GrayImage::from_fn(clean.width(), clean.height(), |x, y| {
                let v = clean.get_pixel(x, y)[0] as f64 + sigma * rng.normal();
                image::Luma([v.round().clamp(0.0, 255.0) as u8])
            })
        };
        let runs: Vec<Vec<Vec2>> = (0..24)
            .map(|_| {
                detect(&noisy(&mut rng), &board, &opts)
                    .expect("detected")
                    .points
            })
            .collect();
        let n = board.len();
        let mut sq = 0.0;
        for k in 0..n {
            let mean = runs.iter().map(|r| r[k]).sum::<Vec2>() / runs.len() as f64;
            sq += runs
                .iter()
                .map(|r| (r[k] - mean).norm_squared())
                .sum::<f64>();
        }
        let scatter = (sq / (2 * n * (runs.len() - 1)) as f64).sqrt();
        let img = noisy(&mut rng);
        let c = detect(&img, &board, &opts).expect("detected");
        let floor = noise_floor(&img, &c, &opts, 1).expect("a floor");
        eprintln!("noise {sigma} DN: floor {floor:.5} px, scatter {scatter:.5} px");
        assert!(
            (floor / scatter - 1.0).abs() < 0.2,
            "noise {sigma} DN: floor {floor} px against a scatter of {scatter} px"
        );
    }
}

#[test]
fn ordering_follows_the_board_in_both_cameras_even_upside_down() {
    let rig = rig();
    let board = board();
    let mut rng = Rng::new(5);
    let opts = DetectOptions::default();
    for k in 0..4 {
        let mut pose = random_pose(&rig, &board, &mut rng, 15.0);
        if k % 2 == 1 {
            // Turn the board half a turn about its centre.
            let c = Vector3::new(80.0, 50.0, 0.0);
            let flip = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI);
            let centre = pose.rot * c + pose.t;
            pose.rot *= flip;
            pose.t = centre - pose.rot * c;
            if random_inside(&rig, &board, &pose).is_none() {
                continue;
            }
        }
        let l = render(&rig.left, &board, &pose, 2.0, 0.0, &mut rng);
        let pr = pose.in_right(&rig);
        let r = render(&rig.right, &board, &pr, 2.0, 0.0, &mut rng);
        let (cl, cr) = detect_stereo(&l, &r, &board, &opts);
        let (cl, cr) = (cl.expect("left"), cr.expect("right"));
        assert!(rms(&cl.points, &truth(&rig.left, &board, &pose)) < 0.1);
        assert!(rms(&cr.points, &truth(&rig.right, &board, &pr)) < 0.1);
    }
}

/// Some(()) when every corner is inside both images.
fn random_inside(rig: &gelstereo::geometry::StereoRig, board: &Board, pose: &Pose) -> Option<()> {
    for (cam, p) in [(&rig.left, *pose), (&rig.right, pose.in_right(rig))] {
        for q in board.points() {
            let px = cam.project(p.apply(q))?;
            if px.x < 15.0 || px.y < 15.0 || px.x > 625.0 || px.y > 465.0 {
                return None;
            }
        }
    }
    Some(())
}

#[test]
fn symmetric_boards_agree_between_left_and_right() {
    let rig = rig();
    let board = Board::new(8, 6, 20.0).unwrap();
    assert!(!board.is_asymmetric());
    let mut rng = Rng::new(8);
    let opts = DetectOptions::default();
    let mut seen = 0;
    for _ in 0..6 {
        let pose = random_pose(&rig, &board, &mut rng, 15.0);
        let pr = pose.in_right(&rig);
        let l = render(&rig.left, &board, &pose, 2.0, 0.0, &mut rng);
        let r = render(&rig.right, &board, &pr, 2.0, 0.0, &mut rng);
        let (cl, cr) = detect_stereo(&l, &r, &board, &opts);
        let (Ok(cl), Ok(cr)) = (cl, cr) else { continue };
        seen += 1;
        let tl = truth(&rig.left, &board, &pose);
        let tr = truth(&rig.right, &board, &pr);
        // Either both match the truth's ordering or both match it turned half a turn.
        let rev = |v: &[Vec2]| v.iter().rev().cloned().collect::<Vec<_>>();
        let direct = rms(&cl.points, &tl) < 0.1 && rms(&cr.points, &tr) < 0.1;
        let turned = rms(&cl.points, &rev(&tl)) < 0.1 && rms(&cr.points, &rev(&tr)) < 0.1;
        assert!(direct || turned, "left and right disagree");
        assert!(matches!(
            cl.rule,
            OrderingRule::Image | OrderingRule::Stereo
        ));
    }
    assert!(seen >= 4, "only {seen} of 6 symmetric views detected");
}

#[test]
fn boards_partly_outside_the_image_are_partial() {
    let rig = rig();
    let board = board();
    let mut rng = Rng::new(3);
    let mut pose = random_pose(&rig, &board, &mut rng, 15.0);
    pose.t.x += 150.0; // slide the board off the right edge
    let img = render(&rig.left, &board, &pose, 2.0, 0.0, &mut rng);
    match detect(&img, &board, &DetectOptions::default()) {
        Err(DetectError::Partial { found, expected }) => {
            assert_eq!(expected, 54);
            assert!((9..54).contains(&found), "found {found}");
        }
        other => panic!("expected a partial board, got {other:?}"),
    }
}

#[test]
fn blurred_views_are_rejected_with_the_blur() {
    let rig = rig();
    let board = board();
    let mut rng = Rng::new(4);
    let pose = random_pose(&rig, &board, &mut rng, 15.0);
    let sharp = render(&rig.left, &board, &pose, 2.0, 1.0, &mut rng);
    let c = detect(&sharp, &board, &DetectOptions::default()).expect("1 px blur is fine");
    assert!(
        (c.blur_px - 1.0).abs() < 0.35,
        "blur estimate {}",
        c.blur_px
    );
    let img = render(&rig.left, &board, &pose, 2.0, 4.5, &mut rng);
    match detect(&img, &board, &DetectOptions::default()) {
        Err(DetectError::TooBlurred { blur_px, .. }) => assert!(blur_px > 3.0),
        other => panic!("expected too blurred, got {other:?}"),
    }
}

#[test]
fn empty_and_wrong_size_views_are_rejected() {
    let rig = rig();
    let board = board();
    let mut rng = Rng::new(6);
    let blank = image::GrayImage::from_fn(640, 480, |x, y| {
        image::Luma([(100.0 + 2.0 * rng.normal() + (x + y) as f64 * 0.05) as u8])
    });
    assert_eq!(
        detect(&blank, &board, &DetectOptions::default()),
        Err(DetectError::NotFound)
    );
    let pose = random_pose(&rig, &board, &mut rng, 15.0);
    let img = render(&rig.left, &board, &pose, 2.0, 0.0, &mut rng);
    let smaller = Board::new(7, 5, 20.0).unwrap();
    assert!(matches!(
        detect(&img, &smaller, &DetectOptions::default()),
        Err(DetectError::Ambiguous(_))
    ));
}

#[test]
fn strongly_warped_boards_are_found_without_a_homography() {
    // A lens far from a homography (strong barrel distortion), standing in for the gel's warp.
    let mut cam = left_camera();
    cam.distortion = Distortion {
        k1: -0.42,
        k2: 0.17,
        p1: 0.002,
        p2: 0.0,
        k3: -0.03,
    };
    let board = board();
    let mut rng = Rng::new(9);
    let rig = gelstereo::geometry::StereoRig {
        left: cam,
        right: cam,
        rotation: nalgebra::Matrix3::identity(),
        translation: gelstereo::geometry::Vec3::zeros(),
    };
    let mut pose = random_pose(&rig, &board, &mut rng, 20.0);
    pose.t.z *= 0.75; // closer: the board fills more of the warped field
    let img = render(&cam, &board, &pose, 2.0, 0.0, &mut rng);
    let c = detect(&img, &board, &DetectOptions::default()).expect("warped board");
    let e = rms(&c.points, &truth(&cam, &board, &pose));
    assert!(e < 0.06, "warped corner RMS {e}");
}

#[test]
#[ignore]
fn timing() {
    let rig = rig();
    let board = board();
    let mut rng = Rng::new(11);
    let pose = random_pose(&rig, &board, &mut rng, 15.0);
    let t = std::time::Instant::now();
    let img = render(&rig.left, &board, &pose, 2.0, 0.0, &mut rng);
    eprintln!("render {:?}", t.elapsed());
    let t = std::time::Instant::now();
    for _ in 0..5 {
        detect(&img, &board, &DetectOptions::default()).unwrap();
    }
    eprintln!("detect {:?}", t.elapsed() / 5);
}

// ------------------------------------------------------------------------------------------------
// On the simulator's images (its own renderer: vignetting, illumination gradient, refraction).

use common::simulated;

fn simulated_rms(
    design: &str,
    scene: gelstereo::sim::Scene,
    n: usize,
    board_tilt_deg: Option<f64>,
) -> (f64, usize, usize) {
    let (cfg, frames) = simulated::frames_tilted(design, scene, n, 3, board_tilt_deg);
    let board = simulated::board(&cfg, scene);
    let (mut sq, mut count, mut found) = (0.0, 0, 0);
    for f in &frames {
        let (l, r) = detect_stereo(&f.left, &f.right, &board, &DetectOptions::default());
        let mut turned = Vec::new();
        for (res, left) in [(l, true), (r, false)] {
            let Ok(c) = res else { continue };
            let (s, m, t) = simulated::errors(&c.points, &simulated::exact(&f.truth, &board, left));
            assert_eq!(m, board.len());
            sq += s;
            count += m;
            found += 1;
            turned.push(t);
        }
        // Both images of a pair name the same physical corner alike.
        assert!(
            turned.windows(2).all(|w| w[0] == w[1]),
            "left and right disagree"
        );
    }
    ((sq / count.max(1) as f64).sqrt(), found, 2 * frames.len())
}

#[test]
fn simulated_in_air_corners_are_within_0_05_px_of_the_truth() {
    for design in ["tip", "palm2"] {
        let (rms, found, n) = simulated_rms(design, gelstereo::sim::Scene::Air, 8, None);
        eprintln!("{design} air: corner RMS {rms:.4} px, {found} of {n} images");
        assert!(rms < 0.05, "{design}: corner RMS {rms} px");
        // The `air` scene poses the board with a detection margin: every image counts.
        assert_eq!(found, n, "{design}: only {found} of {n} images");
    }
}

#[test]
fn simulated_boards_laid_on_the_gel_are_found_through_the_refraction() {
    // Laid flat on the contact (`--board-tilt 0`); the tilted boards are tested below.
    let (rms, found, n) = simulated_rms("tip", gelstereo::sim::Scene::Checkerboard, 8, Some(0.0));
    eprintln!("tip laid on the gel: corner RMS {rms:.4} px, {found} of {n} images");
    assert!(rms < 0.05, "corner RMS {rms} px");
    assert!(found + 3 >= n, "only {found} of {n} images");
}

/// Detection on boards pressed into the flat gels at a tilt (the checkerboard scene's default on
/// Tip and Palm2.0): every image found, its corners at the truth's refractive projections.
#[test]
fn simulated_tilted_boards_pressed_into_flat_gels_are_found_at_their_projections() {
    use gelstereo::config::SensorConfig;
    use gelstereo::geometry::Vec3;
    use gelstereo::sim::{RestShape, Scene, SimConfig, Simulation};
    use rayon::prelude::*;
    for design in ["tip", "palm2"] {
        let cfg = SensorConfig::builtin(design).unwrap();
        let sim = Simulation::new(
            &cfg,
            SimConfig {
                scene: Scene::Checkerboard,
                frames: Some(6),
                seed: 4,
                perturb: true,
                ..SimConfig::default()
            },
        )
        .unwrap();
        let RestShape::Plane { origin, normal } = sim.sensor.contact else {
            panic!("{design}: flat contact");
        };
        let board = simulated::board(&cfg, Scene::Checkerboard);
        let frames: Vec<_> = (0..sim.len())
            .into_par_iter()
            .map(|i| sim.render(i).unwrap())
            .collect();
        let (mut sq, mut count, mut worst, mut found) = (0.0, 0, 0.0f64, 0);
        let (mut tilts, mut depths) = (Vec::new(), Vec::new());
        for f in &frames {
            let pose = f.truth.board_pose.as_ref().expect("board pose");
            let z = Vec3::new(
                pose.rotation[0][2],
                pose.rotation[1][2],
                pose.rotation[2][2],
            );
            tilts.push(z.dot(&normal).clamp(-1.0, 1.0).acos().to_degrees());
            // Depth of the shallowest inner corner below the rest surface.
            depths.push(
                f.truth
                    .corners
                    .iter()
                    .map(|c| (origin - c.position).dot(&normal))
                    .fold(f64::INFINITY, f64::min),
            );
            let (l, r) = detect_stereo(&f.left, &f.right, &board, &DetectOptions::default());
            for (res, left) in [(l, true), (r, false)] {
                let c = res.unwrap_or_else(|e| panic!("{design} frame {}: {e}", f.index));
                let exact = simulated::exact(&f.truth, &board, left);
                let (s, m, turned) = simulated::errors(&c.points, &exact);
                assert_eq!(m, board.len());
                for (k, p) in c.points.iter().enumerate() {
                    let j = if turned { board.len() - 1 - k } else { k };
                    worst = worst.max((p - exact[j].unwrap()).norm());
                }
                sq += s;
                count += m;
                found += 1;
            }
        }
        let rms = (sq / count as f64).sqrt();
        eprintln!(
            "{design} tilted boards: corner RMS {rms:.4} px, worst {worst:.4} px, {found} images; \
             tilts {tilts:.1?} deg, shallowest corner {depths:.2?} mm in"
        );
        assert_eq!(found, 2 * frames.len());
        assert!(rms < TILTED_RMS_PX, "{design}: corner RMS {rms} px");
        assert!(worst < TILTED_WORST_PX, "{design}: worst corner {worst} px");
        assert!(tilts.iter().filter(|t| **t > 1.0).count() >= 4, "{tilts:?}");
        assert!(
            depths.iter().all(|d| *d > 0.0),
            "a corner off the gel: {depths:?}"
        );
        let spread = depths.iter().copied().fold(f64::NEG_INFINITY, f64::max)
            - depths.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(spread > 0.3, "{design}: boards at one depth: {depths:?}");
    }
}

/// Corner accuracy on tilted pressed boards (default noise of 2 grey levels): the flat boards'
/// and in-air RMS bound; twice the worst corner measured (Tip 0.045, Palm2.0 0.076 px, seed 4).
/// Measured RMS: Tip 0.021, Palm2.0 0.023 px, as laid flat (0.020) and in air (0.021).
const TILTED_RMS_PX: f64 = 0.05;
const TILTED_WORST_PX: f64 = 0.15;
