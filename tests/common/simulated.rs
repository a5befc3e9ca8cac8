//! Simulated recordings for the detector and calibration tests (the simulator of `gelstereo::sim`).

#![allow(dead_code)]

use gelstereo::config::SensorConfig;
use gelstereo::detect::checkerboard::Board;
use gelstereo::geometry::Vec2;
use gelstereo::recording::FrameTruth;
use gelstereo::sim::{Scene, SimConfig, SimFrame, Simulation};
use rayon::prelude::*;

/// The configuration and `n` rendered frames of a scene (default noise, 2 grey levels).
pub fn frames(design: &str, scene: Scene, n: usize, seed: u64) -> (SensorConfig, Vec<SimFrame>) {
    frames_tilted(design, scene, n, seed, None)
}

/// [`frames`] with the checkerboard scene's board tilt (`None`: the design's default).
pub fn frames_tilted(
    design: &str,
    scene: Scene,
    n: usize,
    seed: u64,
    board_tilt_deg: Option<f64>,
) -> (SensorConfig, Vec<SimFrame>) {
    let cfg = SensorConfig::builtin(design).expect("built-in design");
    let sim = Simulation::new(
        &cfg,
        SimConfig {
            scene,
            frames: Some(n),
            seed,
            board_tilt_deg,
            ..SimConfig::default()
        },
    )
    .expect("simulation");
    let frames = (0..sim.len())
        .into_par_iter()
        .map(|i| sim.render(i).expect("frame"))
        .collect();
    (cfg, frames)
}

/// The board of a scene as inner corners (the configuration counts squares): the in-air board
/// for `Scene::Air`, else the one pressed into the gel.
pub fn board(cfg: &SensorConfig, scene: Scene) -> Board {
    let b = if scene == Scene::Air {
        cfg.air_board
    } else {
        cfg.board
    }
    .expect("configuration with a board");
    Board::of_spec(&b).expect("board")
}

/// The exact projections of the board's corners in one camera, row-major.
pub fn exact(t: &FrameTruth, board: &Board, left: bool) -> Vec<Option<Vec2>> {
    (0..board.len())
        .map(|k| {
            t.corners
                .iter()
                .find(|q| {
                    q.row as usize == k / board.corners_x && q.col as usize == k % board.corners_x
                })
                .and_then(|q| if left { q.left } else { q.right })
        })
        .collect()
}

/// Sum of squared errors and count of detected corners against the truth, taking the ordering
/// (as is, or half a turn for symmetric boards) that fits; and whether it was turned.
pub fn errors(points: &[Vec2], exact: &[Option<Vec2>]) -> (f64, usize, bool) {
    let e = |rev: bool| {
        let (mut s, mut m) = (0.0, 0);
        for (k, p) in points.iter().enumerate() {
            let j = if rev { points.len() - 1 - k } else { k };
            if let Some(q) = exact[j] {
                s += (p - q).norm_squared();
                m += 1;
            }
        }
        (s, m)
    };
    let (a, b) = (e(false), e(true));
    if a.0 <= b.0 {
        (a.0, a.1, false)
    } else {
        (b.0, b.1, true)
    }
}
