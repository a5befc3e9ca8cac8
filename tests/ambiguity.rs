//! Self-calibration that cannot choose: on Palm1.0, and behind the flat plates of Tip and Palm2.0,
//! the rest markers fit two (mu1, mu2) pairs equally well, many local standard deviations apart.
//! The result must say so (a second solution next to the local deviations), and one of the
//! reported solutions must be the truth.

use gelstereo::config::SensorConfig;
use gelstereo::sensor::{PaperDesign, Values};

mod common;
use common::calibration::*;

/// The perturbed Palm1.0 of `gelstereo simulate --config palm1 --perturb --seed 1`, whose
/// rendered rest recording first showed the two floors.
fn palm1_truth(cfg: &SensorConfig) -> Values {
    let mut v = cfg.values.clone();
    for (k, x) in [
        ("mu1", 1.4663334518919422),
        ("mu2", 1.4151810798075604),
        ("d_x", 8.85495974687927),
        ("d_y", 0.058894353293339585),
        ("d_z", 23.40698168809172),
    ] {
        v.set(k, x);
    }
    v
}

#[test]
fn palm1_reports_the_second_solution_and_one_of_the_two_is_the_truth() {
    let cfg = SensorConfig::builtin("palm1").unwrap();
    let truth = palm1_truth(&cfg);
    let pts = probe_points(&cfg, &truth, PaperDesign::Palm1, 1);
    let oracle = mede(&cfg.model_at(&truth).unwrap(), &pts);
    for seed in [1, 2] {
        let obs = rest_observations(&cfg, &truth, seed, REST_FRAMES);
        let o = ours(&cfg, &obs);
        let names: Vec<&str> = o.parameterisation.names().collect();
        let k1 = names.iter().position(|n| *n == "mu1").unwrap();
        let true_mu1 = truth.get("mu1").unwrap();
        let mut solutions = vec![(o.x[k1], o.values.clone())];
        solutions.extend(o.alternatives.iter().map(|a| (a.x[k1], a.values.clone())));
        let line: Vec<String> = solutions
            .iter()
            .map(|(m, v)| {
                format!(
                    "mu1 {m:.4} MEDE {:.4}",
                    mede(&cfg.model_at(v).unwrap(), &pts)
                )
            })
            .collect();
        eprintln!(
            "seed {seed}: oracle {oracle:.4}; local std mu1 {:.4}; solutions: {}",
            o.std[k1],
            line.join(", ")
        );
        assert!(
            !o.alternatives.is_empty(),
            "seed {seed}: no second solution reported"
        );
        let a = &o.alternatives[0];
        assert!(a.delta_chi2 < 9.0, "{}", a.delta_chi2);
        // The two floors are far apart in units of the local deviation: the std alone misleads.
        assert!(
            (a.x[k1] - o.x[k1]).abs() > 5.0 * o.std[k1],
            "seed {seed}: {} vs {} (std {})",
            a.x[k1],
            o.x[k1],
            o.std[k1]
        );
        // One of the reported solutions is the truth's basin and reconstructs like the oracle.
        let (m, v) = solutions
            .iter()
            .min_by(|a, b| (a.0 - true_mu1).abs().total_cmp(&(b.0 - true_mu1).abs()))
            .unwrap();
        assert!((m - true_mu1).abs() < 0.01, "seed {seed}: mu1 {m}");
        let e = mede(&cfg.model_at(v).unwrap(), &pts);
        assert!(e <= 1.15 * oracle, "seed {seed}: {e} vs oracle {oracle}");
    }
}

#[test]
fn a_well_determined_calibration_reports_no_second_solution() {
    let cfg = SensorConfig::builtin("biotip").unwrap();
    for seed in [1, 2] {
        let (_, obs) = true_sensor(&cfg, seed);
        let o = ours(&cfg, &obs);
        assert!(
            o.alternatives.is_empty(),
            "seed {seed}: {:?}",
            o.alternatives
                .iter()
                .map(|a| (&a.x, a.delta_chi2))
                .collect::<Vec<_>>()
        );
    }
}

/// Behind a flat plate the plate's and the gel's index trade along a valley with two floors far
/// apart (Tip seed 1: mu1 1.26 and 1.56), which more rest frames do not separate: at 256 frames
/// their chi-square still differs by less than 1. The search must reach the far floor, and one of
/// the reported solutions must reconstruct the probe points near the truth's floor.
#[test]
fn flat_designs_report_the_far_floor_of_the_index_valley() {
    for (design, seed, frames) in [(PaperDesign::Tip, 1, 256), (PaperDesign::Palm2, 3, 16)] {
        let cfg = SensorConfig::builtin(design.name()).unwrap();
        let (truth, obs) = true_sensor_frames(&cfg, seed, frames);
        let pts = probe_points(&cfg, &truth, design, seed);
        let oracle = mede(&cfg.model_at(&truth).unwrap(), &pts);
        let o = ours(&cfg, &obs);
        let k1 = o.parameterisation.names().position(|n| n == "mu1").unwrap();
        let true_mu1 = truth.get("mu1").unwrap();
        let mut solutions = vec![(o.x[k1], o.values.clone(), 0.0)];
        solutions.extend(
            o.alternatives
                .iter()
                .map(|a| (a.x[k1], a.values.clone(), a.delta_chi2)),
        );
        let ratios: Vec<f64> = solutions
            .iter()
            .map(|(_, v, _)| mede(&cfg.model_at(v).unwrap(), &pts) / oracle)
            .collect();
        eprintln!(
            "{design:?} seed {seed}, {frames} frames: true mu1 {true_mu1:.4}; local std {:.4}; \
             solutions (mu1, chi-square above the best, MEDE / oracle): {:?}",
            o.std[k1],
            solutions
                .iter()
                .zip(&ratios)
                .map(|((m, _, c), r)| format!("{m:.4} {c:.2} {r:.2}x"))
                .collect::<Vec<_>>()
        );
        assert!(
            !o.alternatives.is_empty(),
            "{design:?} seed {seed}: no second solution"
        );
        assert!(o.alternatives.iter().all(|a| a.delta_chi2 < 9.0));
        // The floors are far apart in units of the local deviation (which the layout's free
        // placement on a flat gel widens by a tenth)...
        let far = o
            .alternatives
            .iter()
            .map(|a| (a.x[k1] - o.x[k1]).abs())
            .fold(0.0, f64::max);
        assert!(far > 4.0 * o.std[k1], "{far} vs std {}", o.std[k1]);
        // ...and the one nearest the truth reconstructs like its basin allows.
        let (k, _) = solutions
            .iter()
            .enumerate()
            .min_by(|a, b| {
                (a.1 .0 - true_mu1)
                    .abs()
                    .total_cmp(&(b.1 .0 - true_mu1).abs())
            })
            .unwrap();
        assert!(
            (solutions[k].0 - true_mu1).abs() < 0.03,
            "{}",
            solutions[k].0
        );
        assert!(ratios[k] < 1.5, "{design:?} seed {seed}: {}", ratios[k]);
    }
}

#[test]
fn the_daemon_takes_the_solution_nearest_its_last_good_calibration() {
    use gelstereo::pipeline::calibrate::{resolve_ambiguity, Reference};
    let cfg = SensorConfig::builtin("palm1").unwrap();
    let truth = palm1_truth(&cfg);
    let obs = rest_observations(&cfg, &truth, 1, REST_FRAMES);
    let o = ours(&cfg, &obs);
    assert!(!o.alternatives.is_empty());
    let k1 = o.parameterisation.names().position(|n| n == "mu1").unwrap();
    let true_mu1 = truth.get("mu1").unwrap();
    let mut candidates: Vec<f64> = vec![o.x[k1]];
    candidates.extend(o.alternatives.iter().map(|a| a.x[k1]));
    let count = candidates.len();
    // A last good calibration near the truth (an earlier UMMR, say) picks the truth's floor...
    let mut near = truth.clone();
    near.set("mu1", true_mu1 + 0.003);
    let r = resolve_ambiguity(
        o.clone(),
        Some(Reference {
            values: &near,
            name: "the last good calibration".into(),
            undecided: false,
        }),
    );
    assert!((r.x[k1] - true_mu1).abs() < 0.01, "{}", r.x[k1]);
    assert_eq!(r.alternatives.len() + 1, count, "no solution is lost");
    assert_eq!(r.values.get("mu1").unwrap(), r.x[k1]);
    // ...and without one the best fit stays.
    let r = resolve_ambiguity(o.clone(), None);
    assert_eq!(r.x, o.x);
}
