//! UMMR against ground truth: boards pressed into the gel of true sensors drawn inside the bounds,
//! compared with the oracle on the same noisy probe pixels; and the paper's ablations.

mod common;
use common::calibration::*;
use gelstereo::calibration::mbsc;
use gelstereo::calibration::ummr::{self, UmmrOptions, Weights};
use gelstereo::calibration::CalibrationFile;
use gelstereo::config::SensorConfig;
use gelstereo::geometry::Rng;
use gelstereo::pipeline::calibrate::self_calibrate;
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
        // The deviations are the boards' own bundle adjustment's, which counts the corners'
        // noise once (the UMMR terms count every corner pair as independent): they cover the
        // errors.
        for (k, p) in full.parameterisation.params.iter().enumerate() {
            let t = truth.get(&p.name).unwrap();
            assert!(
                (full.x[k] - t).abs() <= 3.0 * full.std[k],
                "{design:?} seed {seed}: {} {} vs truth {t}, reported std {}",
                p.name,
                full.x[k],
                full.std[k]
            );
        }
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
        let alone = ours(&cfg, &obs);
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
/// board in depth), which the rest markers cannot; the markers fix where the stack sits, which a
/// board of free pose cannot. What neither sees well is the plate's distance against its index
/// (their paraxial combination d + t/mu1 is all an image of a flat stack shows): that direction is
/// set by the angle dependence of refraction alone, so it takes enough marker frames. The bundle
/// adjustment of boards and markers (`calibration::bundle`) uses all of it and reports honest
/// deviations. Measured (seeds 1-4, 20 pressed boards): with 256 rest frames Tip 0.99-1.004x and
/// Palm2.0 1.00-1.03x the oracle; with 16, 1.00-1.56x and 1.03-2.01x, the worst 0.9 and 2.3
/// deviations off; the squared UMMR terms alone were 1.02-1.62x and 1.08-1.70x at 16.
/// Anchored to that calibration (`mbsc::Anchor`), the daemon's start-up self-calibration of 10
/// frames is 0.99-1.03x (1.02-7.6x alone), and after a 10 K warming of both indices 1.00-1.04x,
/// where keeping the old calibration would give up to 1.43x.
#[test]
fn pressed_boards_and_enough_rest_frames_match_the_oracle_on_flat_designs() {
    for (design, tilt, depth) in [
        (PaperDesign::Tip, 10.0, 2.5),
        (PaperDesign::Palm2, 8.0, 1.5),
    ] {
        let cfg = SensorConfig::builtin(design.name()).unwrap();
        let square = cfg.board.unwrap().square;
        for seed in 1..=4u64 {
            let (truth, obs) = true_sensor_frames(&cfg, seed, 256);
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
            let truth_x = cfg.parameterisation.to_vector(&truth);
            let z: Vec<String> = o
                .parameterisation
                .names()
                .zip(&truth_x)
                .enumerate()
                .map(|(k, (n, t))| format!("{n} {:+.2}", (o.x[k] - t) / o.std[k]))
                .collect();
            eprintln!(
                "{design:?} seed {seed}: boards + 256 rest frames, bundle adjusted: {ratio:.3}x \
                 the oracle, {:.2} s; errors in deviations: {}",
                o.seconds,
                z.join(", ")
            );
            assert!(o.residuals.contains_key("board_reprojection_rms_px"));
            assert!(ratio <= 1.15, "{design:?} seed {seed}: {ratio}");
            // The deviations are honest: every error within four of them.
            for (k, (x, t)) in o.x.iter().zip(&truth_x).enumerate() {
                let e = (x - t) / o.std[k];
                assert!(e.abs() < 4.0, "{design:?} seed {seed}: parameter {k} {e}");
            }
            // The daemon's start-up self-calibration (10 fresh rest frames) anchored to this
            // calibration keeps its accuracy; alone it cannot (the bound of 10 frames).
            let file = CalibrationFile::from_outcome(&cfg.id, &o);
            let anchor = mbsc::Anchor::from_file(&cfg, &file).unwrap();
            let fresh = rest_observations(&cfg, &truth, seed + 100, 10);
            // As the daemon runs it.
            let start_up = |obs: &[mbsc::Observation], anchor: Option<&mbsc::Anchor>| {
                self_calibrate(&cfg, obs, None, anchor, &Default::default())
                    .unwrap()
                    .values
            };
            let ratio =
                |v: &gelstereo::sensor::Values| mede(&cfg.model_at(v).unwrap(), &pts) / oracle;
            let alone = ratio(&start_up(&fresh, None));
            let anchored = ratio(&start_up(&fresh, Some(&anchor)));
            // Ten kelvin warmer since (dn/dT about -1.3e-4/K for acrylic, -4e-4/K for silicone):
            // the anchored self-calibration follows what the markers see of it, where keeping
            // the anchor's values would not.
            let mut warm = truth.clone();
            warm.set("mu1", truth.get("mu1").unwrap() - 0.0013);
            warm.set("mu2", truth.get("mu2").unwrap() - 0.004);
            let warm_model = cfg.model_at(&warm).unwrap();
            let warm_pts = probe_points(&cfg, &warm, design, seed);
            let warm_oracle = mede(&warm_model, &warm_pts);
            let warm_obs = rest_observations(&cfg, &warm, seed + 200, 10);
            let m = start_up(&warm_obs, Some(&anchor));
            let followed = mede(&cfg.model_at(&m).unwrap(), &warm_pts) / warm_oracle;
            let stale = mede(&cfg.model_at(&o.values).unwrap(), &warm_pts) / warm_oracle;
            eprintln!(
                "{design:?} seed {seed}: start-up MBSC of 10 frames {alone:.3}x alone, \
                 {anchored:.3}x anchored; 10 K warmer: {followed:.3}x anchored, {stale:.3}x with \
                 the old calibration kept"
            );
            assert!(
                anchored <= 1.15,
                "{design:?} seed {seed}: anchored {anchored}"
            );
            assert!(
                followed <= 1.15,
                "{design:?} seed {seed}: 10 K warmer {followed}"
            );
        }
    }
}

/// Issue 14, item 6: boards pressed in at shallow tilts, as a hand may press them, do not
/// determine the gel's index, and the joint calibration must say so from the information in the
/// data instead of returning the index with a small deviation; boards at the scene's default tilt
/// do determine it. Tip, seed 1, 20 boards, 32 rest frames.
#[test]
fn the_joint_calibration_says_whether_the_boards_determine_the_gel_index() {
    let cfg = SensorConfig::builtin("tip").unwrap();
    let square = cfg.board.unwrap().square;
    let (truth, obs) = true_sensor_frames(&cfg, 1, 32);
    let mu2_true = truth.get("mu2").unwrap();
    let gel = |tilt: f64| {
        let views = board_views(&cfg, &truth, 20, tilt, 2.5, 1);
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
        let k = o.parameterisation.names().position(|n| n == "mu2").unwrap();
        let (_, boards_sd, determined) = ummr::board_determinacy(&o)
            .into_iter()
            .find(|r| r.0 == "mu2")
            .unwrap();
        let tilt_seen = o.residuals["boards_max_tilt_deg"];
        eprintln!(
            "tilt {tilt}: mu2 {:.5} (truth {mu2_true:.5}, reported std {:.5}), boards alone \
             {boards_sd:.5}, seen tilt {tilt_seen:.1} deg, determined {determined}",
            o.x[k], o.std[k]
        );
        // Whatever the boards determine, the reported deviation covers the error.
        assert!(
            (o.x[k] - mu2_true).abs() <= 3.0 * o.std[k],
            "tilt {tilt}: mu2 {} vs {mu2_true}, std {}",
            o.x[k],
            o.std[k]
        );
        assert!(
            tilt_seen <= 2.0 * tilt + 1.0 && tilt_seen >= 0.5 * tilt,
            "{tilt_seen} vs {tilt}"
        );
        determined
    };
    assert!(gel(10.0), "boards at 10 degrees determine the gel index");
    assert!(!gel(1.0), "boards within 1 degree do not");
}

/// The corners' residuals above their noise floor are bias, correlated over neighbouring corners,
/// and weaken what the boards report knowing: with a smooth bias of 0.1 px amplitude on every
/// corner (a detector's or a lens model's, alike on neighbours), the boards' deviations widen by
/// the square root of the bias factor and still cover the errors, which they do not without the
/// floor; at the floor they stay as they were.
#[test]
fn corner_bias_above_the_noise_floor_widens_the_boards_deviations() {
    let cfg = SensorConfig::builtin("biotip").unwrap();
    let square = cfg.board.unwrap().square;
    let mut rng = Rng::new(5);
    let truth = cfg
        .parameterisation
        .apply(&cfg.values, &cfg.parameterisation.sample(&mut rng, 0.15));
    let clean = board_views(&cfg, &truth, 16, 10.0, 2.0, 5);
    let mut biased = clean.clone();
    for v in &mut biased {
        for c in &mut v.corners {
            let (a, b) = (c.row as f64, c.col as f64);
            c.left += gelstereo::geometry::Vec2::new((0.7 * b).cos(), (0.5 * a).sin()) * 0.1;
            c.right += gelstereo::geometry::Vec2::new((0.6 * a).sin(), (0.8 * b).cos()) * 0.1;
        }
    }
    let run = |views: &[gelstereo::calibration::ummr::BoardView]| {
        ummr::calibrate(
            &cfg,
            views,
            square,
            Weights::full(&cfg),
            &UmmrOptions::default(),
            |_, _| {},
        )
        .unwrap()
    };
    let worst = |o: &mbsc::Outcome| {
        o.parameterisation
            .params
            .iter()
            .enumerate()
            .map(|(k, p)| (o.x[k] - truth.get(&p.name).unwrap()).abs() / o.std[k])
            .fold(0.0, f64::max)
    };
    let at_floor = run(&clean);
    let with_bias = run(&biased);
    let mut unknown = biased.clone();
    unknown.iter_mut().for_each(|v| v.noise_floor_px = None);
    let no_floor = run(&unknown);
    let factor = |o: &mbsc::Outcome| o.residuals["board_bias_factor"];
    eprintln!(
        "bias factor at the floor {:.2}, biased {:.2}; worst error / std: {:.2}, {:.2} (without a floor {:.2})",
        factor(&at_floor),
        factor(&with_bias),
        worst(&at_floor),
        worst(&with_bias),
        worst(&no_floor)
    );
    assert!(factor(&at_floor) < 1.5, "{}", factor(&at_floor));
    assert!((at_floor.residuals["board_noise_floor_px"] - PIXEL_NOISE / 2.0).abs() < 1e-12);
    assert!(factor(&with_bias) > 3.0, "{}", factor(&with_bias));
    assert_eq!(factor(&no_floor), 1.0);
    assert!(worst(&no_floor) > 3.0, "{}", worst(&no_floor));
    assert!(worst(&with_bias) <= 3.0, "{}", worst(&with_bias));
    assert!(worst(&at_floor) <= 3.0, "{}", worst(&at_floor));
}
