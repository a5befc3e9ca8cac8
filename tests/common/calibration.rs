//! Shared ground-truth fixtures for the calibration tests: true sensors drawn inside the bounds,
//! noisy observations from the true model, probe points in the gel, and the MEDE metric.
#![allow(dead_code)]

use gelstereo::calibration::mbsc::{self, MbscOptions, Method, Observation, Outcome};
use gelstereo::calibration::ummr::{BoardCorner, BoardView};
use gelstereo::config::SensorConfig;
use gelstereo::geometry::{Rng, StereoModel, Vec2, Vec3};
use gelstereo::sensor::{PaperDesign, Values};

pub const PIXEL_NOISE: f64 = 0.05;
/// Self-calibration averages the detections of this many rest frames (as the daemon does).
pub const REST_FRAMES: usize = 16;

pub fn noisy(rng: &mut Rng, p: Vec2) -> Vec2 {
    p + Vec2::new(rng.normal(), rng.normal()) * PIXEL_NOISE
}

/// A "true" sensor inside the bounds and its rest-frame marker observations.
pub fn true_sensor(cfg: &SensorConfig, seed: u64) -> (Values, Vec<Observation>) {
    true_sensor_frames(cfg, seed, REST_FRAMES)
}

/// [`true_sensor`] with the detections of `frames` rest frames averaged.
pub fn true_sensor_frames(
    cfg: &SensorConfig,
    seed: u64,
    frames: usize,
) -> (Values, Vec<Observation>) {
    let mut rng = Rng::new(seed);
    let x = cfg.parameterisation.sample(&mut rng, 0.15);
    let truth = cfg.parameterisation.apply(&cfg.values, &x);
    let obs = observations_with(cfg, &truth, &mut rng, frames);
    (truth, obs)
}

/// Rest observations of the markers of a sensor at `truth`: exact projections, the detector's
/// noise (from `seed`) averaged over `frames` rest frames.
pub fn rest_observations(
    cfg: &SensorConfig,
    truth: &Values,
    seed: u64,
    frames: usize,
) -> Vec<Observation> {
    observations_with(cfg, truth, &mut Rng::new(seed), frames)
}

fn observations_with(
    cfg: &SensorConfig,
    truth: &Values,
    rng: &mut Rng,
    frames: usize,
) -> Vec<Observation> {
    let model = cfg.model_at(truth).unwrap();
    cfg.markers_at(truth)
        .unwrap()
        .iter()
        .filter_map(|m| {
            let (l, r) = model.project_pair(&m.position);
            let (l, r) = (l?, r?);
            let mean = |rng: &mut Rng, p: Vec2| {
                (0..frames).map(|_| noisy(rng, p)).sum::<Vec2>() / frames as f64
            };
            Some(Observation {
                id: m.id,
                left: mean(rng, l),
                right: mean(rng, r),
            })
        })
        .collect()
}

/// Probe-like test points pressed into the gel, and their noisy pixels under the true model.
pub fn probe_points(
    cfg: &SensorConfig,
    truth: &Values,
    design: PaperDesign,
    seed: u64,
) -> Vec<(Vec3, [f64; 4])> {
    let model = cfg.model_at(truth).unwrap();
    let depth = match design {
        PaperDesign::Tip | PaperDesign::Palm2 => 3.0,
        PaperDesign::Palm1 => 2.8,
        PaperDesign::Biotip => 1.2,
    };
    let mut rng = Rng::new(seed ^ 0xABCD);
    let markers = cfg.markers_at(truth).unwrap();
    let mut out = Vec::new();
    for m in markers.iter().step_by(3) {
        let x = m.position - m.position.normalize() * rng.range(0.0, depth);
        if let (Some(l), Some(r)) = model.project_pair(&x) {
            let (l, r) = (noisy(&mut rng, l), noisy(&mut rng, r));
            out.push((x, [l.x, l.y, r.x, r.y]));
        }
    }
    out
}

pub fn mede(model: &StereoModel, pts: &[(Vec3, [f64; 4])]) -> f64 {
    pts.iter()
        .map(|(x, px)| model.reconstruct(px).map_or(10.0, |p| (p.point - x).norm()))
        .sum::<f64>()
        / pts.len() as f64
}

/// Board views pressed into the gel of a true sensor: a board tangent to the contact surface at a
/// random marker, pressed in by 0.3 mm to `max_depth` and tilted by up to `tilt_deg`, turned in its plane;
/// corners with noisy pixels in both images (averaged over a few frames, as a held board gives).
pub fn board_views(
    cfg: &SensorConfig,
    truth: &Values,
    views: usize,
    tilt_deg: f64,
    max_depth: f64,
    seed: u64,
) -> Vec<BoardView> {
    let board = cfg.board.expect("configuration has a board");
    let model = cfg.model_at(truth).unwrap();
    let contact = cfg.contact_at(truth).unwrap();
    let markers = cfg.markers_at(truth).unwrap();
    let mut rng = Rng::new(seed ^ 0xB0A2D);
    let mut out = Vec::new();
    let (nc, nr) = board.inner_corners();
    while out.len() < views {
        let m = markers[rng.below(markers.len())].position;
        // Surface normal at the marker, pointing into the gel (towards the cameras).
        let Some(hit) =
            contact.intersect(&gelstereo::geometry::Ray::new(Vec3::zeros(), m.normalize()))
        else {
            continue;
        };
        let n_in = -hit.normal;
        let depth = rng.range(0.3, max_depth);
        let centre = hit.point + n_in * depth;
        // Board axes: tangent plane, turned and tilted.
        let a0 = n_in.cross(&Vec3::y()).normalize();
        let b0 = n_in.cross(&a0);
        let turn = rng.range(0.0, std::f64::consts::TAU);
        let (ca, sa) = (turn.cos(), turn.sin());
        let (mut ax, mut bx) = (a0 * ca + b0 * sa, -a0 * sa + b0 * ca);
        let t1 = rng.range(-tilt_deg, tilt_deg).to_radians();
        let t2 = rng.range(-tilt_deg, tilt_deg).to_radians();
        ax = (ax + n_in * t1.tan()).normalize();
        bx = (bx + n_in * t2.tan() - ax * ax.dot(&(bx + n_in * t2.tan()))).normalize();
        let mut corners = Vec::new();
        for r in 0..nr {
            for c in 0..nc {
                let x = (c as f64 - (nc - 1) as f64 / 2.0) * board.square;
                let y = (r as f64 - (nr - 1) as f64 / 2.0) * board.square;
                let p = centre + ax * x + bx * y;
                if let (Some(l), Some(rr)) = model.project_pair(&p) {
                    let mean =
                        |rng: &mut Rng, q: Vec2| (0..4).map(|_| noisy(rng, q)).sum::<Vec2>() / 4.0;
                    corners.push(BoardCorner {
                        row: r,
                        col: c,
                        left: mean(&mut rng, l),
                        right: mean(&mut rng, rr),
                    });
                }
            }
        }
        if corners.len() == (nr * nc) as usize {
            // Each corner is the mean of four draws: independent noise of half the pixels'.
            out.push(BoardView {
                corners,
                noise_floor_px: Some(PIXEL_NOISE / 2.0),
            });
        }
    }
    out
}

/// Boards laid flat onto a flat contact surface (as the simulator's checkerboard scene does on the
/// flat designs with `board_tilt_deg` 0): in the contact plane at random places and turns, corners
/// with noisy pixels.
pub fn boards_on_contact(
    cfg: &SensorConfig,
    truth: &Values,
    views: usize,
    seed: u64,
) -> Vec<BoardView> {
    let board = cfg.board.expect("configuration has a board");
    let model = cfg.model_at(truth).unwrap();
    let (n, d) = cfg
        .contact_at(truth)
        .unwrap()
        .as_plane()
        .expect("flat contact");
    let markers = cfg.markers_at(truth).unwrap();
    let mut rng = Rng::new(seed ^ 0xF1A7);
    let a0 = n.cross(&Vec3::y()).normalize();
    let b0 = n.cross(&a0);
    let (nc, nr) = board.inner_corners();
    let mut out = Vec::new();
    while out.len() < views {
        let m = markers[rng.below(markers.len())].position;
        let centre = m - n * (n.dot(&m) - d);
        let turn = rng.range(0.0, std::f64::consts::TAU);
        let (ax, bx) = (
            a0 * turn.cos() + b0 * turn.sin(),
            -a0 * turn.sin() + b0 * turn.cos(),
        );
        let mut corners = Vec::new();
        for r in 0..nr {
            for c in 0..nc {
                let x = (c as f64 - (nc - 1) as f64 / 2.0) * board.square;
                let y = (r as f64 - (nr - 1) as f64 / 2.0) * board.square;
                let p = centre + ax * x + bx * y;
                if let (Some(l), Some(rr)) = model.project_pair(&p) {
                    let mean =
                        |rng: &mut Rng, q: Vec2| (0..4).map(|_| noisy(rng, q)).sum::<Vec2>() / 4.0;
                    corners.push(BoardCorner {
                        row: r,
                        col: c,
                        left: mean(&mut rng, l),
                        right: mean(&mut rng, rr),
                    });
                }
            }
        }
        if corners.len() == (nr * nc) as usize {
            // Each corner is the mean of four draws: independent noise of half the pixels'.
            out.push(BoardView {
                corners,
                noise_floor_px: Some(PIXEL_NOISE / 2.0),
            });
        }
    }
    out
}

/// Our MBSC with its defaults, as `calibrate mbsc` runs it.
pub fn ours(cfg: &SensorConfig, obs: &[Observation]) -> Outcome {
    mbsc::calibrate(
        cfg,
        obs,
        Method::Absolute,
        &MbscOptions::default(),
        |_, _| {},
    )
    .unwrap()
}
