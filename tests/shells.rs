//! Shell deviations (issue 6, item 8): the model's deviated surfaces against the simulator's own
//! deviated sensor, and MBSC with and without shape-deviation terms on simulated shells with
//! deviations. The MBSC comparisons are slow in debug builds: run
//! `cargo test --release --test shells -- --nocapture` for the numbers.

use gelstereo::calibration::mbsc::Observation;
use gelstereo::config::SensorConfig;
use gelstereo::geometry::deviation::ShellDeviation;
use gelstereo::geometry::trace::closest_approach;
use gelstereo::geometry::{Rng, Side, Vec2, Vec3};
use gelstereo::sensor::design::deviation_value_name;
use gelstereo::sensor::{PaperDesign, Values};
use gelstereo::sim::{Deviation, SimSensor};

mod common;
use common::calibration::*;

/// Bound (mm) on each deviation coefficient when the terms are on.
const BOUND: f64 = 0.1;

struct Fixture {
    cfg: SensorConfig,
    truth: Values,
    sim: SimSensor,
    obs: Vec<Observation>,
    /// Probe points in the gel and their noisy pixels (as `tests/common`'s `probe_points`).
    pts: Vec<(Vec3, [f64; 4])>,
}

/// A true sensor inside the bounds whose curved surfaces (shells and contact) deviate by `rms`
/// mm, its averaged rest observations and probe points, all from the simulator's exact tracer.
fn fixture(design: PaperDesign, rms: f64, seed: u64) -> Fixture {
    let cfg = SensorConfig::builtin(design.name()).unwrap();
    let mut rng = Rng::new(seed);
    let x = cfg.parameterisation.sample(&mut rng, 0.15);
    let truth = cfg.parameterisation.apply(&cfg.values, &x);
    let sim = SimSensor::new(&cfg, &truth, rms, &mut Rng::new(seed ^ 0x5E11)).unwrap();
    let pair = |p: &Vec3| Some((sim.project(Side::Left, p)?, sim.project(Side::Right, p)?));
    let obs = sim
        .markers
        .iter()
        .filter_map(|m| {
            let (l, r) = pair(&m.position)?;
            let mean = |rng: &mut Rng, p: Vec2| {
                (0..REST_FRAMES).map(|_| noisy(rng, p)).sum::<Vec2>() / REST_FRAMES as f64
            };
            Some(Observation {
                id: m.id,
                left: mean(&mut rng, l),
                right: mean(&mut rng, r),
            })
        })
        .collect();
    let depth = match design {
        PaperDesign::Palm1 => 2.8,
        _ => 1.2,
    };
    let centre = sim.s_pose.translation.vector;
    let mut prng = Rng::new(seed ^ 0xABCD);
    let mut pts = Vec::new();
    for m in sim.markers.iter().step_by(3) {
        let x = m.position - (m.position - centre).normalize() * prng.range(0.0, depth);
        if let Some((l, r)) = pair(&x) {
            let (l, r) = (noisy(&mut prng, l), noisy(&mut prng, r));
            pts.push((x, [l.x, l.y, r.x, r.y]));
        }
    }
    Fixture {
        cfg,
        truth,
        sim,
        obs,
        pts,
    }
}

/// MEDE of the oracle: the simulator's own deviated sensor, same noisy pixels.
fn oracle(f: &Fixture) -> f64 {
    f.pts
        .iter()
        .map(|(x, px)| {
            let a = f.sim.gel_ray(Side::Left, px[0], px[1]);
            let b = f.sim.gel_ray(Side::Right, px[2], px[3]);
            match (a, b) {
                (Some(a), Some(b)) => {
                    closest_approach(&a, &b).map_or(10.0, |(p, _)| (p - x).norm())
                }
                _ => 10.0,
            }
        })
        .sum::<f64>()
        / f.pts.len() as f64
}

/// The truth values with the simulator's refracting-surface deviations as model values.
fn truth_with_deviations(f: &Fixture) -> Values {
    let mut v = f.truth.clone();
    for (i, d) in f.sim.deviations().0.iter().enumerate() {
        if let Some(d) = d {
            for (k, c) in d.coefficients.iter().enumerate() {
                v.set(&deviation_value_name(i, k), *c);
            }
        }
    }
    v
}

#[test]
fn basis_is_the_simulators() {
    let mut rng = Rng::new(4);
    for _ in 0..200 {
        let c: [f64; 12] = std::array::from_fn(|_| rng.normal());
        let w = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
        let a = Deviation { coefficients: c }.at(&w);
        let b = ShellDeviation::new(c).eval(&w).0;
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }
}

#[test]
fn the_deviated_model_traces_as_the_simulator() {
    for design in [PaperDesign::Palm1, PaperDesign::Biotip] {
        let f = fixture(design, 0.05, 7);
        let model = f.cfg.model_at(&truth_with_deviations(&f)).unwrap();
        let plain = f.cfg.model_at(&f.truth).unwrap();
        let (mut n, mut moved) = (0, 0.0f64);
        for (x, px) in &f.pts {
            for (side, u, v) in [(Side::Left, px[0], px[1]), (Side::Right, px[2], px[3])] {
                let (Some(a), Some(b)) =
                    (f.sim.gel_ray(side, u, v), model.back_project(side, u, v))
                else {
                    continue;
                };
                assert!(
                    (a.origin - b.origin).norm() < 1e-9,
                    "{design:?}: origins differ"
                );
                assert!(
                    (a.dir - b.dir).norm() < 1e-9,
                    "{design:?}: directions differ"
                );
                // Forward projection then back-projection returns the point.
                let p = model.project(side, x).expect("visible");
                let r = model.back_project(side, p.x, p.y).unwrap();
                let w = x - r.origin;
                assert!(
                    (w - r.dir * r.dir.dot(&w)).norm() < 1e-8,
                    "round trip misses"
                );
                if let Some(q) = plain.project(side, x) {
                    moved = moved.max((p - q).norm());
                }
                n += 1;
            }
        }
        assert!(n > 100, "{design:?}: {n} rays compared");
        // The deviation matters to the images: the comparison above is not vacuous.
        assert!(
            moved > 0.05,
            "{design:?}: deviations move images by {moved} px only"
        );
        // And the model's reconstruction with the true deviations is the oracle's.
        let (a, b) = (oracle(&f), mede(&model, &f.pts));
        assert!(
            (a - b).abs() < 1e-9,
            "{design:?}: oracle {a} vs deviated model {b}"
        );
    }
}

struct Run {
    oracle: f64,
    without: f64,
    with: f64,
    determined: usize,
    terms: usize,
    seconds: [f64; 2],
}

fn run_with(design: PaperDesign, rms: f64, seed: u64, surfaces: Option<(Vec<usize>, bool)>) -> Run {
    let f = fixture(design, rms, seed);
    let without = ours(&f.cfg, &f.obs);
    let mut cfg = f.cfg.clone();
    cfg.enable_shell_deviation(BOUND).unwrap();
    if let Some((s, c)) = surfaces {
        let spec = cfg.shell_deviation.as_mut().unwrap();
        spec.surfaces = s;
        spec.contact = c;
    }
    let with = ours(&cfg, &f.obs);
    let dev: Vec<f64> = with
        .parameterisation
        .params
        .iter()
        .zip(&with.std)
        .filter(|(p, _)| p.name.starts_with("dev"))
        .map(|(_, s)| *s)
        .collect();
    let r = Run {
        oracle: oracle(&f),
        without: mede(&f.cfg.model_at(&without.values).unwrap(), &f.pts),
        with: mede(&cfg.model_at(&with.values).unwrap(), &f.pts),
        determined: dev.iter().filter(|s| s.is_finite()).count(),
        terms: dev.len(),
        seconds: [without.seconds, with.seconds],
    };
    eprintln!(
        "{design:?} rms {rms} seed {seed}: MEDE oracle {:.4} without terms {:.4} ({:.2}x) with terms {:.4} ({:.2}x) mm; {}/{} terms kept; {:.2} s / {:.2} s",
        r.oracle, r.without, r.without / r.oracle, r.with, r.with / r.oracle, r.determined, r.terms, r.seconds[0], r.seconds[1]
    );
    r
}

/// Deviation terms recover most of what deviated shells cost MBSC, and change nothing on a sensor
/// without deviations. `surfaces`: which refracting surfaces get terms (None: all curved ones).
fn check(design: PaperDesign, surfaces: Option<Vec<usize>>, seeds: &[u64]) {
    let (mut with, mut without, mut oracle) = (0.0, 0.0, 0.0);
    for &seed in seeds {
        let r = run_with(design, RMS, seed, surfaces.clone().map(|s| (s, true)));
        assert!(
            r.with < r.without,
            "{design:?} seed {seed}: with terms {} vs without {}",
            r.with,
            r.without
        );
        assert!(
            r.determined > 0,
            "{design:?} seed {seed}: no term determined"
        );
        (with, without, oracle) = (with + r.with, without + r.without, oracle + r.oracle);
        let r0 = run_with(design, 0.0, seed, surfaces.clone().map(|s| (s, true)));
        assert!(
            r0.with <= 1.01 * r0.without,
            "{design:?} seed {seed} without deviations: with terms {} vs without {}",
            r0.with,
            r0.without
        );
    }
    let n = seeds.len() as f64;
    eprintln!(
        "{design:?} rms {RMS}: mean MEDE oracle {:.4} without terms {:.4} with terms {:.4} mm: {:.0}% of the excess over the oracle recovered",
        oracle / n,
        without / n,
        with / n,
        100.0 * (without - with) / (without - oracle)
    );
    assert!(
        with <= 0.8 * without,
        "{design:?}: mean with terms {} vs without {}",
        with / n,
        without / n
    );
}

/// RMS shell deviation (mm) of the simulated sensors.
const RMS: f64 = 0.04;

/// Palm1.0's three concentric faces deviate in nearly the same ways, and terms on all of them
/// trade against each other (worse than without on one seed of two, 25-55 s); terms on the
/// air-side face, whose index step is largest, with the contact's, recover most of the loss.
#[test]
fn deviation_terms_recover_mede_on_palm1() {
    check(PaperDesign::Palm1, Some(vec![0]), &[1, 2, 3]);
}

#[test]
fn deviation_terms_recover_mede_on_biotip() {
    check(PaperDesign::Biotip, None, &[1, 2, 3]);
}
