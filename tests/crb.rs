//! The information limit of self-calibration on the flat designs, shown rather than claimed: the
//! Cramer-Rao bound of our MBSC's bundle adjustment, propagated to the MEDE on the fixture's probe
//! points, against what our MBSC achieves on the same sensors.

mod common;
use common::calibration::*;
use gelstereo::calibration::crb;
use gelstereo::config::SensorConfig;
use gelstereo::geometry::Rng;
use gelstereo::sensor::PaperDesign;

/// Rest frames averaged, for the bound's table and for our estimator's runs.
const FRAMES: [usize; 8] = [1, 4, 16, 30, 64, 256, 1024, 4096];
const OURS_FRAMES: [usize; 3] = [16, 64, 256];
/// Parameter draws from the bound's covariance per sensor.
const DRAWS: usize = 40;

/// One true sensor: the bound's expected MEDE ratio (to the oracle) per entry of FRAMES, and our
/// MBSC's ratio per entry of OURS_FRAMES.
struct Row {
    bound: Vec<f64>,
    ours: Vec<f64>,
    /// Of ours and the alternatives it reports, the solution nearest the truth: what choosing
    /// the floor by other knowledge (the last good calibration, boards) gives.
    nearest: Vec<f64>,
}

fn row(cfg: &SensorConfig, design: PaperDesign, seed: u64) -> Row {
    let (truth, obs) = true_sensor(cfg, seed);
    let x = cfg.parameterisation.to_vector(&truth);
    let ids: Vec<u32> = obs.iter().map(|o| o.id).collect();
    let pts = probe_points(cfg, &truth, design, seed);
    let oracle = mede(&cfg.model_at(&truth).unwrap(), &pts);
    // Our MBSC has no layout nuisance by default; the bound is for the same estimator.
    let b = crb::mbsc_bound(cfg, &x, &ids, None).unwrap();
    let (lo, hi) = (cfg.parameterisation.lower(), cfg.parameterisation.upper());
    let mut rng = Rng::new(seed ^ 0xC4B);
    let bound = FRAMES
        .iter()
        .map(|&f| {
            let sigma = PIXEL_NOISE / (f as f64).sqrt();
            let draws = b.draws(sigma, DRAWS, &mut rng).unwrap();
            draws
                .iter()
                .map(|d| {
                    // Our estimator stays inside the bounds: so do the draws.
                    let d: Vec<f64> = (0..d.len()).map(|k| d[k].clamp(lo[k], hi[k])).collect();
                    let v = cfg.parameterisation.apply(&truth, &d);
                    mede(&cfg.model_at(&v).unwrap(), &pts) / oracle
                })
                .sum::<f64>()
                / DRAWS as f64
        })
        .collect();
    let runs: Vec<(f64, f64)> = OURS_FRAMES
        .iter()
        .map(|&f| {
            let (_, obs) = true_sensor_frames(cfg, seed, f);
            let o = ours(cfg, &obs);
            let ratio =
                |v: &gelstereo::sensor::Values| mede(&cfg.model_at(v).unwrap(), &pts) / oracle;
            let gap = |y: &[f64]| -> f64 {
                y.iter()
                    .zip(&x)
                    .zip(lo.iter().zip(&hi))
                    .map(|((a, b), (l, h))| ((a - b) / (h - l)).powi(2))
                    .sum()
            };
            let nearest = o
                .alternatives
                .iter()
                .filter(|a| gap(&a.x) < gap(&o.x))
                .min_by(|a, b| gap(&a.x).total_cmp(&gap(&b.x)))
                .map_or(o.values.clone(), |a| a.values.clone());
            (ratio(&o.values), ratio(&nearest))
        })
        .collect();
    Row {
        bound,
        ours: runs.iter().map(|r| r.0).collect(),
        nearest: runs.iter().map(|r| r.1).collect(),
    }
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0), |(s, n), x| (s + x, n + 1));
    s / n as f64
}

/// The bound explains our MBSC on a flat design at the fixture's 16 frames: there ours is the
/// maximum-likelihood estimate (Levenberg-Marquardt started from the truth lands where ours does,
/// or in a second basin of equal cost), its MEDE ratio follows the bound's, and neither reaches
/// 1.15x. With more frames the bound falls as it should, but ours does not always follow: the
/// likelihood keeps a second basin along the weak direction and the global search (on 3D marker
/// distances, not the likelihood) sometimes hands the polish the wrong one (Tip seed 1 at 64 and
/// 256 frames: 14x). Those runs are printed, not asserted: that gap is open.
fn check(design: PaperDesign, seeds: &[u64]) -> (Vec<f64>, Vec<f64>) {
    let cfg = SensorConfig::builtin(design.name()).unwrap();
    let rows: Vec<Row> = seeds.iter().map(|&s| row(&cfg, design, s)).collect();
    for (s, r) in seeds.iter().zip(&rows) {
        eprintln!(
            "{design:?} seed {s}: bound ratio by frames {FRAMES:?}: {}; ours at {OURS_FRAMES:?}: {}; \
             its solution nearest the truth: {}",
            r.bound.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>().join(" "),
            r.ours.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>().join(" "),
            r.nearest.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>().join(" "),
        );
    }
    let bound: Vec<f64> = (0..FRAMES.len())
        .map(|k| mean(rows.iter().map(|r| r.bound[k])))
        .collect();
    let ours: Vec<f64> = (0..OURS_FRAMES.len())
        .map(|k| mean(rows.iter().map(|r| r.ours[k])))
        .collect();
    let nearest: Vec<f64> = (0..OURS_FRAMES.len())
        .map(|k| mean(rows.iter().map(|r| r.nearest[k])))
        .collect();
    eprintln!(
        "{design:?} mean over seeds {seeds:?}: bound {}; ours {}; nearest the truth {}",
        bound
            .iter()
            .map(|v| format!("{v:.3}"))
            .collect::<Vec<_>>()
            .join(" "),
        ours.iter()
            .map(|v| format!("{v:.3}"))
            .collect::<Vec<_>>()
            .join(" "),
        nearest
            .iter()
            .map(|v| format!("{v:.3}"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    // At 16 frames ours agrees with the bound within a factor of 2: the limit there is the
    // information in the rest markers, not the estimator.
    let b = bound[FRAMES.iter().position(|&g| g == 16).unwrap()];
    assert!(
        ours[0] <= 2.0 * b && ours[0] >= 0.5 * b.max(1.0),
        "{design:?} 16 frames: ours {} vs bound {b}",
        ours[0]
    );
    // More frames help: the bound's ratio falls with the frames averaged.
    assert!(
        bound.windows(2).all(|w| w[1] <= w[0] * 1.02),
        "{design:?}: {bound:?}"
    );
    (bound, ours)
}

#[test]
fn the_bound_limits_self_calibration_on_tip() {
    let (bound, _) = check(PaperDesign::Tip, &[1, 2, 3]);
    // At the fixture's 16 frames even an efficient estimator is far from 1.15x the oracle, and
    // still above it at 1024.
    assert!(bound[2] > 1.5 && bound[6] > 1.15, "{bound:?}");
}

#[test]
fn the_bound_limits_self_calibration_on_palm2() {
    let (bound, _) = check(PaperDesign::Palm2, &[1, 2, 3]);
    // Palm2.0 needs about 256 frames for 1.15x.
    assert!(bound[2] > 1.15 && bound[5] <= 1.15, "{bound:?}");
}

/// What boards pressed into the gel could add: the gel index (mu2) known to 0.0003, as a prior
/// on the bound. It lowers the bound on every seed but not to 1.15x on all at 16 frames: the
/// plate's distance against its index is still left to the markers' angle dependence.
#[test]
fn knowing_the_gel_index_leaves_the_plate_distance_to_the_markers() {
    for design in [PaperDesign::Tip, PaperDesign::Palm2] {
        let cfg = SensorConfig::builtin(design.name()).unwrap();
        let (lo, hi) = (cfg.parameterisation.lower(), cfg.parameterisation.upper());
        let k2 = cfg
            .parameterisation
            .names()
            .position(|n| n == "mu2")
            .unwrap();
        let mut worst: f64 = 0.0;
        for seed in 1..=3u64 {
            let (truth, obs) = true_sensor(&cfg, seed);
            let x = cfg.parameterisation.to_vector(&truth);
            let ids: Vec<u32> = obs.iter().map(|o| o.id).collect();
            let pts = probe_points(&cfg, &truth, design, seed);
            let oracle = mede(&cfg.model_at(&truth).unwrap(), &pts);
            let ratio = |b: &crb::Bound, frames: usize| {
                let sigma = PIXEL_NOISE / (frames as f64).sqrt();
                let mut rng = Rng::new(seed);
                let draws = b.draws(sigma, DRAWS, &mut rng).unwrap();
                mean(draws.iter().map(|d| {
                    let d: Vec<f64> = (0..d.len()).map(|k| d[k].clamp(lo[k], hi[k])).collect();
                    let v = cfg.parameterisation.apply(&truth, &d);
                    mede(&cfg.model_at(&v).unwrap(), &pts) / oracle
                }))
            };
            let plain = crb::mbsc_bound(&cfg, &x, &ids, None).unwrap();
            let mut known = plain.clone();
            known.prior[k2] = 1.0 / (0.0003f64 * 0.0003);
            let (p16, k16, k64) = (ratio(&plain, 16), ratio(&known, 16), ratio(&known, 64));
            eprintln!(
                "{design:?} seed {seed}: bound at 16 frames {p16:.2}x; with mu2 known to 0.0003: \
                 {k16:.2}x at 16 frames, {k64:.2}x at 64"
            );
            assert!(k16 <= p16 * 1.02, "{design:?} seed {seed}: {k16} vs {p16}");
            assert!(k64 <= k16 * 1.02, "{design:?} seed {seed}: {k64} vs {k16}");
            worst = worst.max(k16);
        }
        assert!(worst > 1.15, "{design:?}: {worst}");
    }
}
