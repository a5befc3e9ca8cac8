//! Identification and tracking: ids right for sensors anywhere inside the calibration bounds (from
//! exact projections and from rendered frames), stable ids through the simulator's press scene
//! and through a deepest-press worst case with fast moves, vanished markers flagged and
//! re-acquired, and re-identification when tracking is lost.

mod common;
use common::alloc::Counting;
use common::synth;

#[global_allocator]
static GLOBAL: Counting = Counting;

use gelstereo::config::SensorConfig;
use gelstereo::detect::markers::{Blob, Detector, DetectorParams};
use gelstereo::geometry::{Rng, Side, Vec2};
use gelstereo::recording::FrameTruth;
use gelstereo::sensor::{PaperDesign, Values};
use gelstereo::sim::deform::Indenter;
use gelstereo::sim::{FrameSpec, Indentation, Paint, Scene, View};
use gelstereo::track::{Identifier, IdentifyParams, RimBias, TrackState, Tracker, TrackerParams};

/// A tracked centre farther than this fraction of the marker pitch from its own marker's truth
/// is an id swap (a neighbour is a pitch away; the worst centroid error of a marker deformed at
/// an indenter's edge is a fifth of a pitch).
const SWAP_FRACTION: f64 = 0.4;

/// Blobs at given centres, of a typical marker's area.
fn blobs_at(points: &[Vec2]) -> Vec<Blob> {
    points
        .iter()
        .map(|p| Blob {
            x: p.x,
            y: p.y,
            area: 40,
            contrast: 0.8,
            cov: [3.0, 0.0, 3.0],
            bbox: [0, 0, 0, 0],
        })
        .collect()
}

/// The calibration parameters at random inside the bounds (even frames) or at a random corner
/// of the box (odd frames).
fn draw_values(cfg: &SensorConfig, rng: &mut Rng, k: usize) -> Values {
    let p = &cfg.parameterisation;
    let mut x = p.sample(rng, 0.0);
    if k % 2 == 1 {
        for (v, q) in x.iter_mut().zip(&p.params) {
            *v = if rng.uniform() < 0.5 {
                q.lower
            } else {
                q.upper
            };
        }
    }
    p.apply(&cfg.values, &x)
}

fn identifier(cfg: &SensorConfig) -> Identifier {
    Identifier::new(cfg, &cfg.model(), &cfg.values, IdentifyParams::default()).unwrap()
}

#[test]
fn identification_is_right_for_sensors_anywhere_in_the_bounds() {
    const SENSORS: usize = 12;
    for design in PaperDesign::ALL {
        let cfg = synth::config(design.name());
        let ident = identifier(&cfg);
        let mut rng = Rng::new(40 + design as u64);
        let (mut right, mut real, mut wrong, mut stray_ids, mut strays) = (0, 0, 0, 0, 0);
        for k in 0..SENSORS {
            let values = draw_values(&cfg, &mut rng, k);
            let Ok(model) = cfg.model_at(&values) else {
                continue;
            };
            let markers = cfg.markers_at(&values).unwrap();
            // Exact projections, a little noise, 2 % not detected, three stray blobs per image.
            let mut pts = [Vec::new(), Vec::new()];
            let mut ids = [Vec::new(), Vec::new()];
            for m in &markers {
                for (s, side) in [Side::Left, Side::Right].into_iter().enumerate() {
                    let Some(p) = model.project(side, &m.position) else {
                        continue;
                    };
                    if synth::fully_in_view(&p, 640, 480) && rng.uniform() > 0.02 {
                        pts[s].push(p + Vec2::new(rng.normal(), rng.normal()) * 0.02);
                        ids[s].push(Some(m.id));
                    }
                }
            }
            for s in 0..2 {
                for _ in 0..3 {
                    pts[s].push(Vec2::new(rng.range(10.0, 630.0), rng.range(10.0, 470.0)));
                    ids[s].push(None);
                }
            }
            let got = ident.identify_points(&pts[0], &pts[1]).unwrap();
            for (s, m) in [&got.left, &got.right].into_iter().enumerate() {
                for (b, id) in m.id_of_blob.iter().enumerate() {
                    match (ids[s][b], id) {
                        (Some(t), Some(g)) if t == *g => right += 1,
                        (Some(_), Some(_)) => wrong += 1,
                        (None, Some(_)) => stray_ids += 1,
                        _ => {}
                    }
                    real += ids[s][b].is_some() as usize;
                    strays += ids[s][b].is_none() as usize;
                }
            }
        }
        println!(
            "{}: {SENSORS} sensors, {right} of {real} blobs identified right, {wrong} wrong, \
             {stray_ids} of {strays} stray blobs given an id",
            design.name()
        );
        assert_eq!(wrong, 0);
        assert!(right as f64 >= 0.99 * real as f64);
        assert!(stray_ids <= 2);
    }
}

/// The marker nearest a point, and how far (`every`: all marker pixels of one image).
fn nearest_marker(every: &[(u32, Vec2)], p: Vec2) -> Option<(u32, f64)> {
    every
        .iter()
        .map(|&(id, q)| (id, (q - p).norm()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

#[test]
fn identification_on_rendered_frames_of_sensors_at_the_bounds() {
    for design in PaperDesign::ALL {
        let cfg = synth::config(design.name());
        let ident = identifier(&cfg);
        let mut rng = Rng::new(7 + design as u64);
        let values = draw_values(&cfg, &mut rng, 1);
        let (sim, frame) = synth::rest_frame(&cfg, Some(&values), 3);
        let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
        let (mut bl, mut br) = (Vec::new(), Vec::new());
        det.detect(&frame.left, &mut bl).unwrap();
        det.detect(&frame.right, &mut br).unwrap();
        let got = ident.identify(&bl, &br).unwrap();
        for (side, blobs, m) in [(Side::Left, &bl, &got.left), (Side::Right, &br, &got.right)] {
            let every = synth::all_marker_pixels(&sim, &frame.truth, side);
            let mut right = 0;
            for (b, id) in blobs.iter().zip(&m.id_of_blob) {
                if let Some(id) = id {
                    let (tid, d) = nearest_marker(&every, b.center()).unwrap();
                    assert_eq!((tid, d < 0.5), (*id, true), "{} {side:?}", design.name());
                    right += 1;
                }
            }
            println!(
                "{} {side:?} at {:?}: {right} of {} blobs identified, all right",
                design.name(),
                cfg.parameterisation.to_vector(&values),
                blobs.len()
            );
            assert!(right as f64 >= 0.99 * blobs.len() as f64);
        }
    }
}

/// Tallies of a tracked sequence against its truth.
#[derive(Default, Debug)]
struct Tally {
    frames: usize,
    in_view: usize,
    tracked: usize,
    swaps: usize,
    deepest: f64,
    reidentified: usize,
    /// The smallest fraction of an image's markers found where predicted (the tracker's loss
    /// test fires below 0.4).
    least_confident: f64,
}

fn check_frame(
    tally: &mut Tally,
    tracker: &Tracker,
    truth: &FrameTruth,
    pitch: [f64; 2],
    what: &str,
) {
    tally.frames += 1;
    let r = tracker.report();
    if r.reidentified {
        tally.reidentified += 1;
    }
    for k in 0..2 {
        let f = r.confident[k] as f64 / r.tracked[k].max(1) as f64;
        if tally.frames == 1 || f < tally.least_confident {
            tally.least_confident = f;
        }
    }
    for ind in &truth.indenters {
        tally.deepest = tally.deepest.max(ind.depth_mm);
    }
    let markers = tracker.markers();
    for m in &truth.markers {
        let tm = &markers[m.id as usize];
        for (s, side) in [Side::Left, Side::Right].into_iter().enumerate() {
            let got = if s == 0 { tm.left } else { tm.right };
            let Some(want) = synth::truth_px(m, side) else {
                continue;
            };
            if synth::fully_in_view(&want, 640, 480) {
                tally.in_view += 1;
                tally.tracked += got.is_some() as usize;
            }
            if let Some(g) = got {
                if (g - want).norm() > SWAP_FRACTION * pitch[s] {
                    tally.swaps += 1;
                    println!(
                        "{what}: id {} {side:?} at {g:?}, its truth at {want:?}",
                        m.id
                    );
                }
            }
        }
    }
}

fn tracker_for(cfg: &SensorConfig) -> (Tracker, [f64; 2]) {
    let ident = identifier(cfg);
    let pitch = [ident.view(Side::Left).pitch, ident.view(Side::Right).pitch];
    let bias = RimBias::new(cfg, &cfg.model(), &cfg.values).unwrap();
    (Tracker::new(ident, bias, TrackerParams::default()), pitch)
}

#[test]
fn ids_stay_put_through_the_simulated_press_scene() {
    // The scene's first three presses: a slow sphere, a fast one (down in two frames, the next
    // press starting elsewhere at once), and a flat punch.
    const FRAMES: usize = 40;
    for design in PaperDesign::ALL {
        let cfg = synth::config(design.name());
        let sim = synth::simulation(&cfg, Scene::Press, FRAMES, 2, false, true);
        let (mut tracker, pitch) = tracker_for(&cfg);
        let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
        let (mut bl, mut br) = (Vec::new(), Vec::new());
        let mut tally = Tally::default();
        for i in 0..sim.len() {
            let f = sim.render(i).unwrap();
            det.detect(&f.left, &mut bl).unwrap();
            det.detect(&f.right, &mut br).unwrap();
            tracker.update(&bl, &br).unwrap();
            check_frame(&mut tally, &tracker, &f.truth, pitch, design.name());
        }
        let recall = tally.tracked as f64 / tally.in_view as f64;
        println!(
            "{}: {tally:?}, {recall:.4} of the markers in view tracked",
            design.name()
        );
        assert_eq!(tally.swaps, 0, "{}", design.name());
        assert_eq!(tally.reidentified, 1, "only the first frame is identified");
        assert!(recall >= 0.98, "{}: {recall}", design.name());
    }
}

#[test]
fn ids_stay_put_through_the_deepest_fast_presses() {
    for design in PaperDesign::ALL {
        let cfg = synth::config(design.name());
        let sim = synth::simulation(&cfg, Scene::Rest, 1, 4, false, true);
        let shape = &sim.sensor.contact;
        let dmax = gelstereo::sim::scene::max_depth(&cfg);
        let visible: Vec<_> = sim
            .sensor
            .markers
            .iter()
            .filter(|m| {
                let (l, r) = (
                    sim.sensor.project(Side::Left, &m.position),
                    sim.sensor.project(Side::Right, &m.position),
                );
                l.is_some() && r.is_some()
            })
            .map(|m| m.position)
            .collect();
        let mean = visible.iter().sum::<gelstereo::geometry::Vec3>() / visible.len() as f64;
        let spread = (visible
            .iter()
            .map(|p| (p - mean).norm_squared())
            .sum::<f64>()
            / visible.len() as f64)
            .sqrt();
        // Two spots a third of the spread either side of the middle.
        let far = visible
            .iter()
            .copied()
            .max_by(|a, b| (a - mean).norm().total_cmp(&(b - mean).norm()))
            .unwrap();
        let dir = (far - mean).normalize();
        let (a, b) = (mean + dir * 0.35 * spread, mean - dir * 0.35 * spread);
        let sphere = Indenter::Sphere {
            radius: 0.45 * spread,
        };
        let press = |at, depth, slide: f64| {
            let ind =
                Indentation::new(shape, sphere, at, depth, gelstereo::geometry::Vec3::zeros())
                    .unwrap();
            let shear = dir.cross(&ind.normal) * (slide * 0.35 * ind.contact_radius());
            let ind = Indentation::new(shape, sphere, at, depth, shear).unwrap();
            FrameSpec {
                view: View::Contact {
                    indentation: Some(ind),
                },
                paint: Paint::Markers,
                exposure: 1.0,
            }
        };
        let rest = FrameSpec {
            view: View::Contact { indentation: None },
            paint: Paint::Markers,
            exposure: 1.0,
        };
        // The simulator's fast press at the deepest depth: down in two frames, a slide, up in
        // two; the next press elsewhere starts as this one lifts (a half-depth release and a
        // half-depth onset in the same frame), down to full depth, up in one frame, rest.
        let script = [
            rest.clone(),
            press(a, 0.5 * dmax, 0.0),
            press(a, dmax, 0.0),
            press(a, dmax, 0.5),
            press(a, dmax, 1.0),
            press(a, 0.5 * dmax, 1.0),
            press(b, 0.5 * dmax, 0.0),
            press(b, dmax, 0.0),
            press(b, dmax, 0.0),
            press(b, 0.3 * dmax, 0.0),
            rest.clone(),
            rest,
        ];
        let (mut tracker, pitch) = tracker_for(&cfg);
        let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
        let (mut bl, mut br) = (Vec::new(), Vec::new());
        let mut tally = Tally::default();
        for (i, spec) in script.iter().enumerate() {
            let pair = sim.renderer.render(spec, 100 + i as u64);
            let truth = sim.truth(spec, i);
            det.detect(&pair.left, &mut bl).unwrap();
            det.detect(&pair.right, &mut br).unwrap();
            tracker.update(&bl, &br).unwrap();
            let mut t = Tally::default();
            check_frame(
                &mut t,
                &tracker,
                &truth,
                pitch,
                &format!("{} frame {i}", design.name()),
            );
            if i == script.len() - 1 {
                // At rest again, every marker in view is back under its own id.
                assert_eq!(
                    t.tracked,
                    t.in_view,
                    "{}: not all re-acquired",
                    design.name()
                );
            }
            tally.frames += t.frames;
            tally.in_view += t.in_view;
            tally.tracked += t.tracked;
            tally.swaps += t.swaps;
            tally.reidentified += t.reidentified;
            tally.deepest = tally.deepest.max(t.deepest);
            if i == 0 || t.least_confident < tally.least_confident {
                tally.least_confident = t.least_confident;
            }
        }
        let recall = tally.tracked as f64 / tally.in_view as f64;
        println!(
            "{}: {tally:?}, {recall:.4} of the markers in view tracked",
            design.name()
        );
        assert!((tally.deepest - dmax).abs() < 1e-9);
        assert_eq!(tally.swaps, 0, "{}", design.name());
        assert!(recall >= 0.97, "{}: {recall}", design.name());
    }
}

/// The nominal sensor's exact projections as blob centres, per image.
fn nominal_points(cfg: &SensorConfig) -> [Vec<(u32, Vec2)>; 2] {
    let model = cfg.model();
    let mut out = [Vec::new(), Vec::new()];
    for m in cfg.markers_at(&cfg.values).unwrap() {
        for (s, side) in [Side::Left, Side::Right].into_iter().enumerate() {
            if let Some(p) = model.project(side, &m.position) {
                if synth::fully_in_view(&p, 640, 480) {
                    out[s].push((m.id, p));
                }
            }
        }
    }
    out
}

#[test]
fn vanished_markers_are_flagged_and_reacquired_under_their_ids() {
    let cfg = synth::config("tip");
    let (mut tracker, _) = tracker_for(&cfg);
    let pts = nominal_points(&cfg);
    let centre = Vec2::new(320.0, 240.0);
    // Frames 0-2 all; 3-7 a disk of 60 px radius hidden (occluded) while everything drifts
    // right; 8-10 all again.
    let mut hidden_ids = Vec::new();
    for frame in 0..11 {
        let drift = Vec2::new(1.5 * frame as f64, 0.5 * frame as f64);
        let hide = (3..8).contains(&frame);
        let mut sides: [Vec<Vec2>; 2] = [Vec::new(), Vec::new()];
        for s in 0..2 {
            for &(id, p) in &pts[s] {
                if hide && (p - centre).norm() < 60.0 {
                    if s == 0 && frame == 3 {
                        hidden_ids.push(id);
                    }
                    continue;
                }
                sides[s].push(p + drift);
            }
        }
        let (bl, br) = (blobs_at(&sides[0]), blobs_at(&sides[1]));
        let markers = tracker.update(&bl, &br).unwrap().to_vec();
        assert!(!tracker.report().reidentified || frame == 0);
        for &(id, p) in &pts[0] {
            let m = &markers[id as usize];
            let gone = hide && hidden_ids.contains(&id);
            if gone {
                assert!(matches!(m.left_state, TrackState::Missing(k) if k == frame - 2));
                assert_eq!(m.left, None);
                // Its estimate moves with its neighbours.
                let (q, _) = tracker.estimate(id, Side::Left).unwrap();
                assert!((q - (p + drift)).norm() < 0.5, "estimate {q:?} of {id}");
            } else {
                assert_eq!(m.left_state, TrackState::Tracked, "frame {frame} id {id}");
                let got = m.left.unwrap();
                assert!((got - (p + drift)).norm() < 0.05, "frame {frame} id {id}");
            }
        }
    }
    assert!(hidden_ids.len() > 30);
}

#[test]
fn tracking_allocates_nothing_once_warm() {
    let cfg = synth::config("tip");
    let (mut tracker, _) = tracker_for(&cfg);
    let pts = nominal_points(&cfg);
    let frame = |k: usize| {
        let d = Vec2::new(0.7 * k as f64, -0.3 * k as f64);
        let l: Vec<Vec2> = pts[0].iter().map(|x| x.1 + d).collect();
        let r: Vec<Vec2> = pts[1].iter().map(|x| x.1 + d).collect();
        (blobs_at(&l), blobs_at(&r))
    };
    let frames: Vec<_> = (0..8).map(frame).collect();
    for (l, r) in &frames[..3] {
        tracker.update(l, r).unwrap();
    }
    let before = common::alloc::allocations();
    for (l, r) in &frames[3..] {
        tracker.update(l, r).unwrap();
    }
    assert_eq!(common::alloc::allocations() - before, 0);
    assert!(
        tracker
            .markers()
            .iter()
            .filter(|m| m.left.is_some())
            .count()
            > 300
    );
}

#[test]
fn a_lost_tracker_identifies_again_from_scratch() {
    let cfg = synth::config("palm1");
    let (mut tracker, pitch) = tracker_for(&cfg);
    let pts = nominal_points(&cfg);
    let frame = |shift: Vec2| {
        let l: Vec<Vec2> = pts[0].iter().map(|x| x.1 + shift).collect();
        let r: Vec<Vec2> = pts[1].iter().map(|x| x.1 + shift).collect();
        (blobs_at(&l), blobs_at(&r))
    };
    let (l, r) = frame(Vec2::zeros());
    tracker.update(&l, &r).unwrap();
    // The sensor is knocked: the whole pattern jumps by 2.6 pitches between two frames.
    let jump = Vec2::new(2.6 * pitch[0], 0.0);
    let (l, r) = frame(jump);
    let markers = tracker.update(&l, &r).unwrap().to_vec();
    println!("after the jump: {:?}", tracker.report());
    assert!(tracker.report().reidentified);
    let mut checked = 0;
    for &(id, p) in &pts[0] {
        if let Some(got) = markers[id as usize].left {
            assert!((got - (p + jump)).norm() < 0.05, "id {id}");
            checked += 1;
        }
    }
    assert!(checked > 250, "{checked}");
    // An empty frame is an error, and tracking carries on with the next good one.
    assert!(tracker.update(&[], &[]).is_err());
    tracker.update(&l, &r).unwrap();
    assert!(
        tracker
            .markers()
            .iter()
            .filter(|m| m.left.is_some())
            .count()
            > 250
    );
}
