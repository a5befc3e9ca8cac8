//! UMMR against ground truth: boards pressed into the gel of true sensors drawn inside the bounds,
//! compared with the oracle on the same noisy probe pixels; and the paper's ablations.

mod common;
use common::*;
use gelstereo::calibration::ummr::{self, UmmrOptions, Weights};
use gelstereo::config::SensorConfig;
use gelstereo::geometry::Rng;
use gelstereo::sensor::PaperDesign;

fn check(design: PaperDesign, seeds: &[u64], tilt_deg: f64, max_depth: f64, max_ratio: f64) {
    let cfg = SensorConfig::builtin(design.name()).unwrap();
    let square = cfg.board.unwrap().square;
    for &seed in seeds {
        let mut rng = Rng::new(seed);
        let truth = cfg
            .parameterisation
            .apply(&cfg.values, &cfg.parameterisation.sample(&mut rng, 0.15));
        let views = board_views(&cfg, &truth, 20, tilt_deg, max_depth, seed);
        let pts = probe_points(&cfg, &truth, design, seed);
        let oracle = mede(&cfg.model_at(&truth).unwrap(), &pts);
        let full = ummr::calibrate(
            &cfg,
            &views,
            square,
            Weights::full(&cfg),
            &UmmrOptions::default(),
            |_, _| {},
        )
        .unwrap();
        let ours = mede(&cfg.model_at(&full.values).unwrap(), &pts);
        let f1 = ummr::calibrate(
            &cfg,
            &views,
            square,
            Weights::F1_ONLY,
            &UmmrOptions::default(),
            |_, _| {},
        )
        .unwrap();
        let f1_mede = mede(&cfg.model_at(&f1.values).unwrap(), &pts);
        eprintln!(
            "{design:?} seed {seed}: MEDE oracle {oracle:.4} UMMR {ours:.4} ({:.2}x) F1-only {f1_mede:.4}; {:.2} s, {} evaluations",
            ours / oracle,
            full.seconds,
            full.evaluations
        );
        assert!(
            ours <= max_ratio * oracle,
            "{design:?} seed {seed}: UMMR {ours} vs oracle {oracle}"
        );
        let ttm = mede(&cfg.model_at(&truth).unwrap().without_refraction(), &pts);
        assert!(
            ttm >= 5.0 * ours,
            "{design:?} seed {seed}: TTM {ttm} vs UMMR {ours}"
        );
    }
}

/// Known gap on the flat designs: distances and angles are blind to a rigid motion of the whole
/// reconstruction, and behind a flat plate a wrong (mu1, d_xy) pair is nearly such a motion (a
/// shift in depth of up to about 0.1 mm). Pressed boards alone cannot pin it; an absolute
/// reference (the board lying on the contact surface, or the rest markers) can.
#[test]
fn ummr_on_tip_is_limited_by_the_rigid_shift_it_cannot_see() {
    check(PaperDesign::Tip, &[1, 2], 10.0, 2.5, 10.0);
}

#[test]
fn ummr_on_palm2_is_limited_by_the_rigid_shift_it_cannot_see() {
    check(PaperDesign::Palm2, &[1, 2], 8.0, 1.5, 10.0);
}

#[test]
fn ummr_matches_the_oracle_on_palm1() {
    check(PaperDesign::Palm1, &[1, 2], 3.0, 1.5, 1.15);
}

#[test]
fn ummr_matches_the_oracle_on_biotip() {
    check(PaperDesign::Biotip, &[1, 2], 3.0, 1.0, 1.15);
}
