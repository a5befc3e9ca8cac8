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

/// Boards laid onto a flat gel lie on the contact plane, whose offset from the refracting
/// surfaces the design knows: holding the corners to it gives UMMR the absolute reference that
/// distances and angles lack. Measured (test profile): Tip 3.97x -> 1.41x and 4.83x -> 1.78x the
/// oracle, Palm2.0 2.83x -> 1.06x and 3.16x -> 1.58x (seeds 1, 2). Short of the 1.15x target: the
/// plane still leaves a weak (mu1, d_xy) direction, reported by the deviations.
#[test]
fn boards_on_the_contact_plane_pin_the_depth_shift_on_tip() {
    use gelstereo::calibration::mbsc::{self, MbscOptions, Method};
    let design = PaperDesign::Tip;
    let cfg = SensorConfig::builtin(design.name()).unwrap();
    let square = cfg.board.unwrap().square;
    for seed in [1u64, 2] {
        let (truth, obs) = true_sensor(&cfg, seed);
        let views = boards_on_contact(&cfg, &truth, 20, seed);
        let pts = probe_points(&cfg, &truth, design, seed);
        let oracle = mede(&cfg.model_at(&truth).unwrap(), &pts);
        let run = |on: bool, markers: &[gelstereo::calibration::mbsc::Observation]| {
            let opts = UmmrOptions {
                board_on_contact: on,
                ..Default::default()
            };
            let o = ummr::calibrate_joint(
                &cfg,
                &views,
                square,
                Weights::full(&cfg),
                markers,
                &opts,
                |_, _| {},
            )
            .unwrap();
            (mede(&cfg.model_at(&o.values).unwrap(), &pts), o)
        };
        let (plain, _) = run(false, &[]);
        let (plane, o) = run(true, &[]);
        let (joint, _) = run(true, &obs);
        let alone = mbsc::calibrate(
            &cfg,
            &obs,
            Method::Absolute,
            &MbscOptions::default(),
            |_, _| {},
        )
        .unwrap();
        let alone = mede(&cfg.model_at(&alone.values).unwrap(), &pts);
        eprintln!(
            "Tip seed {seed}: oracle {oracle:.4}, UMMR {plain:.4} ({:.2}x), on the plane {plane:.4} \
             ({:.2}x), with the rest markers {joint:.4} ({:.2}x), our MBSC alone {alone:.4} ({:.2}x)",
            plain / oracle,
            plane / oracle,
            joint / oracle,
            alone / oracle
        );
        assert!(plane <= 0.5 * plain, "seed {seed}: {plane} vs {plain}");
        assert!(
            plane <= 2.0 * oracle,
            "seed {seed}: {plane} vs oracle {oracle}"
        );
        assert!(
            joint <= 2.0 * oracle && joint < alone,
            "seed {seed}: joint {joint}"
        );
        // The remaining weak direction is reported, not hidden: d_xy is known to tens of microns.
        let k = o
            .parameterisation
            .names()
            .position(|n| n == "d_xy")
            .unwrap();
        assert!(o.std[k] > 0.005 && o.std[k] < 0.1, "d_xy std {}", o.std[k]);
    }
}

/// Boards pressed into a flat gel measure the gel's index directly (a wrong one stretches a tilted
/// board in depth), which the rest markers cannot: jointly they pick the truth's floor of the
/// (mu1, mu2) valley that the markers alone leave open (`tests/ambiguity.rs`). Measured (seeds
/// 1-3): Tip 1.02x, 1.62x, 1.09x the oracle, Palm2.0 1.70x, 1.08x, 1.12x, mu2 within 0.004 of the
/// truth. Short of 1.15x on Tip seed 2 and Palm2.0 seed 1: the plate's distance against its index
/// is left to the markers, and the reported deviations are too small there (d_xy 0.005 mm for a
/// 0.03 mm error, mu2 0.0004 for 0.003): the board terms are weighted as if independent.
#[test]
fn pressed_boards_with_the_rest_markers_pin_the_gel_index_on_flat_designs() {
    for (design, tilt, depth) in [
        (PaperDesign::Tip, 10.0, 2.5),
        (PaperDesign::Palm2, 8.0, 1.5),
    ] {
        let cfg = SensorConfig::builtin(design.name()).unwrap();
        let square = cfg.board.unwrap().square;
        for seed in 1..=3u64 {
            let (truth, obs) = true_sensor(&cfg, seed);
            let pts = probe_points(&cfg, &truth, design, seed);
            let oracle = mede(&cfg.model_at(&truth).unwrap(), &pts);
            let views = board_views(&cfg, &truth, 20, tilt, depth, seed);
            let o = ummr::calibrate_joint(
                &cfg,
                &views,
                square,
                Weights::full(&cfg),
                &obs,
                &UmmrOptions::default(),
                |_, _| {},
            )
            .unwrap();
            let ratio = mede(&cfg.model_at(&o.values).unwrap(), &pts) / oracle;
            let mu2 = o.values.get("mu2").unwrap() - truth.get("mu2").unwrap();
            eprintln!(
                "{design:?} seed {seed}: joint (pressed boards + rest markers) {ratio:.3}x the \
                 oracle, mu2 off by {mu2:+.5}, {:.2} s",
                o.seconds
            );
            assert!(mu2.abs() < 0.005, "{design:?} seed {seed}: mu2 {mu2}");
            assert!(ratio < 2.0, "{design:?} seed {seed}: {ratio}");
        }
    }
}
