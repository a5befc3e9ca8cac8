//! The marker detector: sub-pixel centres on synthetic images with exact centres, the targets on
//! simulated rest frames of all four designs (recall, false detections, centre error, with and
//! without the rim-bias correction), robustness to uneven light, no allocation per frame, input
//! checks, and the `gelstereo detect` command.

mod common;
use common::alloc::{allocations, Counting};
use common::synth;

use gelstereo::detect::markers::{Blob, DetectError, Detector, DetectorParams};
use gelstereo::geometry::{Side, Vec2};
use gelstereo::track::RimBias;
use image::GrayImage;
use synth::{marker_field, render, Ellipse, Light};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Target: RMS centre error against the exact projections (px).
const RMS_TARGET_PX: f64 = 0.05;
/// Target: fraction of the markers wholly in view that are found.
const RECALL_TARGET: f64 = 0.995;
/// A blob is a marker's if its centre is this close to the marker's exact projection (px).
const MATCH_PX: f64 = 2.0;
/// On the synthetic fields (exact coverage, noise 2) the error is well under the target.
const SYNTHETIC_RMS_PX: f64 = 0.02;

// --- Scoring. ----------------------------------------------------------------------------------

/// Truth and blobs matched one to one: (matched (truth index, blob index, error), truths left,
/// blobs left).
type Matching = (Vec<(usize, usize, f64)>, Vec<usize>, Vec<usize>);

/// Nearest blob to each truth within `MATCH_PX`, one to one, closest pairs first.
fn match_points(truth: &[Vec2], blobs: &[Vec2]) -> Matching {
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (t, p) in truth.iter().enumerate() {
        for (b, q) in blobs.iter().enumerate() {
            let d = (p - q).norm();
            if d < MATCH_PX {
                pairs.push((d, t, b));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut tu, mut bu) = (vec![false; truth.len()], vec![false; blobs.len()]);
    let mut out = Vec::new();
    for (d, t, b) in pairs {
        if !tu[t] && !bu[b] {
            tu[t] = true;
            bu[b] = true;
            out.push((t, b, d));
        }
    }
    let tl = (0..truth.len()).filter(|&i| !tu[i]).collect();
    let bl = (0..blobs.len()).filter(|&i| !bu[i]).collect();
    (out, tl, bl)
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for e in v {
        s += e * e;
        n += 1;
    }
    (s / n.max(1) as f64).sqrt()
}

fn centres(blobs: &[Blob]) -> Vec<Vec2> {
    blobs.iter().map(Blob::center).collect()
}

// --- Synthetic images. -------------------------------------------------------------------------

#[test]
fn synthetic_fields_are_found_with_subpixel_centres() {
    for (r_lo, r_hi, stretch) in [(3.0, 4.0, 1.0), (4.0, 6.0, 1.3), (5.0, 7.0, 2.0)] {
        let truth = marker_field(640, 480, 18.0, r_lo, r_hi, stretch, 1);
        let img = render(640, 480, &Light::default(), &truth, 2.0, 7);
        let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
        let mut blobs = Vec::new();
        det.detect(&img, &mut blobs).unwrap();
        let t: Vec<Vec2> = truth.iter().map(|e| Vec2::new(e.x, e.y)).collect();
        let (m, missed, extra) = match_points(&t, &centres(&blobs));
        let e = rms(m.iter().map(|x| x.2));
        println!("radius {r_lo}-{r_hi}, stretch {stretch}: {} markers, missed {}, extra {}, RMS {e:.4} px", t.len(), missed.len(), extra.len());
        assert!(missed.is_empty() && extra.is_empty());
        assert!(e < SYNTHETIC_RMS_PX, "RMS {e}");
    }
}

#[test]
fn strong_vignetting_a_gradient_and_dim_light_do_not_matter() {
    let truth = marker_field(640, 480, 20.0, 3.5, 5.0, 1.2, 3);
    let t: Vec<Vec2> = truth.iter().map(|e| Vec2::new(e.x, e.y)).collect();
    for light in [
        // Corners at a sixth of the centre's brightness.
        Light {
            level: 240.0,
            vignette: 0.9,
            gradient: [0.2, -0.15],
        },
        // A dim image: the gel at 70 grey levels in the middle, 40 in the corners.
        Light {
            level: 70.0,
            vignette: 0.3,
            gradient: [0.0, 0.2],
        },
    ] {
        let img = render(640, 480, &light, &truth, 2.0, 11);
        let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
        let mut blobs = Vec::new();
        det.detect(&img, &mut blobs).unwrap();
        let (m, missed, extra) = match_points(&t, &centres(&blobs));
        let e = rms(m.iter().map(|x| x.2));
        println!(
            "{light:?}: missed {}, extra {}, RMS {e:.4} px",
            missed.len(),
            extra.len()
        );
        assert!(missed.is_empty() && extra.is_empty());
        assert!(e < 2.0 * SYNTHETIC_RMS_PX, "RMS {e}");
    }
}

#[test]
fn shapes_that_are_not_markers_are_rejected() {
    let mut shapes = vec![
        Ellipse::disk(100.0, 100.0, 4.0),
        // Too small, too long, too big.
        Ellipse::disk(200.0, 100.0, 1.0),
        Ellipse {
            x: 300.0,
            y: 100.0,
            a: 14.0,
            b: 2.0,
            angle: 0.3,
            albedo: 0.16,
        },
        Ellipse::disk(450.0, 300.0, 30.0),
        // Too faint.
        Ellipse {
            albedo: 0.8,
            ..Ellipse::disk(100.0, 300.0, 4.0)
        },
        // Cut by the frame.
        Ellipse::disk(2.0, 240.0, 4.0),
    ];
    shapes.push(Ellipse::disk(600.0, 400.0, 5.0));
    let img = render(640, 480, &Light::default(), &shapes, 2.0, 5);
    let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
    let mut blobs = Vec::new();
    det.detect(&img, &mut blobs).unwrap();
    let found: Vec<(i64, i64)> = blobs
        .iter()
        .map(|b| (b.x.round() as i64, b.y.round() as i64))
        .collect();
    assert_eq!(found, vec![(100, 100), (600, 400)]);
}

#[test]
fn detect_allocates_nothing_once_warm() {
    let truth = marker_field(640, 480, 17.0, 3.5, 4.5, 1.2, 9);
    let img = render(640, 480, &Light::default(), &truth, 2.0, 4);
    let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
    let mut blobs = Vec::with_capacity(2048);
    det.detect(&img, &mut blobs).unwrap();
    let before = allocations();
    for _ in 0..5 {
        det.detect(&img, &mut blobs).unwrap();
    }
    assert_eq!(allocations() - before, 0, "allocations in 5 warm frames");
    assert!(blobs.len() > 900);
}

#[test]
fn bad_sizes_and_parameters_are_errors() {
    let mut det = Detector::new(64, 48, DetectorParams::default()).unwrap();
    let mut blobs = Vec::new();
    let err = det.detect(&GrayImage::new(65, 48), &mut blobs).unwrap_err();
    assert!(matches!(err, DetectError::Size { got_w: 65, .. }), "{err}");
    assert!(Detector::new(20, 20, DetectorParams::default()).is_err());
    for p in [
        DetectorParams {
            threshold: 1.5,
            ..Default::default()
        },
        DetectorParams {
            min_area: 0,
            ..Default::default()
        },
        DetectorParams {
            block: 2,
            ..Default::default()
        },
        DetectorParams {
            max_elongation: 0.5,
            ..Default::default()
        },
    ] {
        let e = Detector::new(640, 480, p).unwrap_err();
        assert!(e.to_string().contains("parameter"), "{e}");
    }
}

// --- Simulated rest frames: the targets. ------------------------------------------------------

/// One image of a simulated rest frame scored against the exact projections.
struct Score {
    blobs: usize,
    in_view: usize,
    recall: f64,
    false_at: Vec<Vec2>,
    raw: f64,
    corrected: f64,
    raw_outer: f64,
    corrected_outer: f64,
}

/// Recall over the markers wholly in view (centre at least `FULLY_IN_VIEW_PX` inside the frame, so
/// the dot is not cut by the border; this counts every marker of the image, not only those also
/// visible in the other one), false detections, RMS error raw and with the rim-bias correction, and the same in the outer
/// third of the field (the matched markers farthest from the image centre: where the bias is).
fn score(
    sim: &gelstereo::sim::Simulation,
    frame: &gelstereo::sim::SimFrame,
    bias: &RimBias,
    det: &mut Detector,
    side: Side,
) -> Score {
    let img = if side == Side::Left {
        &frame.left
    } else {
        &frame.right
    };
    let (w, h) = (img.width(), img.height());
    let mut blobs = Vec::new();
    det.detect(img, &mut blobs).unwrap();
    let every = synth::all_marker_pixels(sim, &frame.truth, side);
    let pts: Vec<Vec2> = every.iter().map(|x| x.1).collect();
    let (m, left_over, extra) = match_points(&pts, &centres(&blobs));
    let in_view = pts.iter().filter(|p| synth::fully_in_view(p, w, h)).count();
    let missed = left_over
        .iter()
        .filter(|&&t| synth::fully_in_view(&pts[t], w, h))
        .count();
    let fixed =
        |t: usize, b: usize| (bias.correct(every[t].0, side, blobs[b].center()) - pts[t]).norm();
    let centre = Vec2::new(w as f64 / 2.0, h as f64 / 2.0);
    let mut radii: Vec<f64> = m.iter().map(|x| (pts[x.0] - centre).norm()).collect();
    radii.sort_by(f64::total_cmp);
    let cut = radii[radii.len() * 2 / 3];
    let outer = |t: usize| (pts[t] - centre).norm() >= cut;
    Score {
        blobs: blobs.len(),
        in_view,
        recall: 1.0 - missed as f64 / in_view as f64,
        false_at: extra.iter().map(|&b| blobs[b].center()).collect(),
        raw: rms(m.iter().map(|x| x.2)),
        corrected: rms(m.iter().map(|&(t, b, _)| fixed(t, b))),
        raw_outer: rms(m.iter().filter(|x| outer(x.0)).map(|x| x.2)),
        corrected_outer: rms(m
            .iter()
            .filter(|x| outer(x.0))
            .map(|&(t, b, _)| fixed(t, b))),
    }
}

/// Per design and image: recall, false detections and RMS error at the default noise.
#[test]
fn simulated_rest_frames_of_all_four_designs_meet_the_targets() {
    for design in ["tip", "palm2", "palm1", "biotip"] {
        let cfg = synth::config(design);
        let (sim, frame) = synth::rest_frame(&cfg, None, 21);
        let bias = RimBias::new(&cfg, &sim.sensor.model, &sim.sensor.values).unwrap();
        let (w, h) = (frame.left.width(), frame.left.height());
        let mut det = Detector::new(w, h, DetectorParams::default()).unwrap();
        for side in [Side::Left, Side::Right] {
            let s = score(&sim, &frame, &bias, &mut det, side);
            println!(
                "{design} {side:?}: {} blobs, {} markers wholly in view, recall {:.4}, {} false; \
                 RMS {:.4} px raw, {:.4} corrected; outer third {:.4} raw, {:.4} corrected",
                s.blobs,
                s.in_view,
                s.recall,
                s.false_at.len(),
                s.raw,
                s.corrected,
                s.raw_outer,
                s.corrected_outer
            );
            assert!(
                s.recall >= RECALL_TARGET,
                "{design} {side:?}: recall {}",
                s.recall
            );
            assert!(
                s.false_at.is_empty(),
                "{design} {side:?}: false detections at {:?}",
                s.false_at
            );
            assert!(s.raw <= RMS_TARGET_PX && s.corrected <= RMS_TARGET_PX);
            // The correction must not make things worse (it is a few thousandths of a pixel).
            assert!(
                s.corrected <= s.raw + 0.002,
                "{design} {side:?}: {} vs {}",
                s.corrected,
                s.raw
            );
        }
    }
}

/// Without sensor noise what is left of the centre error is partly the blob shape's bias, largest
/// near the rim of the field (an obliquely seen dot's centroid is not the image of its centre);
/// the correction predicted with the refractive model (`track::bias`) must remove part of it
/// there. Measured (seed 21, outer third of the matched markers, left / right, px RMS raw ->
/// corrected): tip 0.0065 -> 0.0051 / 0.0059 -> 0.0047, palm2 0.0083 -> 0.0063 / 0.0084 -> 0.0061,
/// palm1 0.0103 -> 0.0060 / 0.0115 -> 0.0068, biotip 0.0094 -> 0.0080 / 0.0079 -> 0.0072. The
/// bias is small on these designs (at most 0.017 px, Palm1.0): at the default noise the noise
/// dominates and the gain in the outer third is 5-20% (the test above prints it).
const RIM_GAIN: f64 = 0.95;

#[test]
fn the_rim_bias_correction_reduces_the_error_near_the_rim() {
    use gelstereo::sim::{RenderOptions, Scene, SimConfig, Simulation};
    for design in ["tip", "palm2", "palm1", "biotip"] {
        let cfg = synth::config(design);
        let sim = Simulation::new(
            &cfg,
            SimConfig {
                scene: Scene::Rest,
                frames: Some(1),
                seed: 21,
                render: RenderOptions {
                    noise_sigma: 0.0,
                    ..RenderOptions::default()
                },
                ..SimConfig::default()
            },
        )
        .unwrap();
        let frame = sim.render(0).unwrap();
        let bias = RimBias::new(&cfg, &sim.sensor.model, &sim.sensor.values).unwrap();
        let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
        for side in [Side::Left, Side::Right] {
            let s = score(&sim, &frame, &bias, &mut det, side);
            println!(
                "{design} {side:?}, no noise: RMS {:.4} px raw, {:.4} corrected; outer third {:.4} raw, \
                 {:.4} corrected (largest predicted offset {:.4} px)",
                s.raw, s.corrected, s.raw_outer, s.corrected_outer, bias.max_norm()
            );
            assert!(
                s.corrected_outer <= RIM_GAIN * s.raw_outer,
                "{design} {side:?}: outer third {} corrected vs {} raw",
                s.corrected_outer,
                s.raw_outer
            );
            assert!(s.corrected <= s.raw, "{design} {side:?}");
        }
    }
}

// --- The probe dot. ----------------------------------------------------------------------------

/// Pressed, the probe dot's centroid is a little off the image of its centre (module docs of
/// `detect::probe`); unpressed it is as good as a marker's.
const PROBE_RMS_PX: f64 = 0.2;
const PROBE_UNPRESSED_PX: f64 = 0.05;

#[test]
fn the_probe_dot_is_found_in_both_images_of_every_probe_frame() {
    use gelstereo::detect::probe::ProbeDetector;
    use gelstereo::sim::Scene;
    for design in ["tip", "palm2", "palm1", "biotip"] {
        let cfg = synth::config(design);
        let sim = synth::simulation(&cfg, Scene::Probe, 8, 5, false, false);
        let mut det = ProbeDetector::with_defaults(640, 480).unwrap();
        let (mut errs, mut unpressed) = (Vec::new(), 0.0f64);
        for i in 0..sim.len() {
            let f = sim.render(i).unwrap();
            let p = f.truth.probe.clone().unwrap();
            let pair = det
                .find_pair(&f.left, &f.right)
                .unwrap()
                .expect("dot in both images");
            for (b, t) in [(pair.left, p.left), (pair.right, p.right)] {
                let e = (b.center() - t.unwrap()).norm();
                if p.depth_mm == 0.0 {
                    unpressed = unpressed.max(e);
                }
                errs.push(e);
            }
        }
        let r = rms(errs.iter().copied());
        println!(
            "{design}: {} dots, RMS {r:.4} px, worst unpressed {unpressed:.4} px",
            errs.len()
        );
        assert!(
            r < PROBE_RMS_PX && unpressed < PROBE_UNPRESSED_PX,
            "{design}"
        );
    }
}

// --- The command. ------------------------------------------------------------------------------

#[test]
fn gelstereo_detect_writes_ids_csv_and_overlays() {
    let dir = std::env::temp_dir().join(format!("gelstereo-detect-{}", std::process::id()));
    let rec = dir.join("rec");
    let bin = env!("CARGO_BIN_EXE_gelstereo");
    let st = std::process::Command::new(bin)
        .args([
            "simulate", "--config", "palm1", "--scene", "rest", "--frames", "2", "--force", "--out",
        ])
        .arg(&rec)
        .status()
        .unwrap();
    assert!(st.success());
    let csv = dir.join("markers.csv");
    let ov = dir.join("overlay");
    let out = std::process::Command::new(bin)
        .args(["detect", "--config", "palm1"])
        .arg(&rec)
        .arg("--output")
        .arg(&csv)
        .arg("--overlay")
        .arg(&ov)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("against the truth"), "{err}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("frame,id,ul,vl,ur,vr"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert!(rows.iter().all(|r| r.len() == 6));
    let both = rows
        .iter()
        .filter(|r| r[0] == "0" && r.iter().all(|f| !f.is_empty()))
        .count();
    assert!(both >= 380, "{both} markers in both images in frame 0");
    for f in ["000000.png", "000001.png"] {
        let img = image::open(ov.join(f)).unwrap();
        // Both images side by side at twice their size, under a 28-pixel legend.
        assert_eq!((img.width(), img.height()), (2560, 988));
    }
    // Bad input: a directory that is no recording, and a configuration of another image size.
    let bad = std::process::Command::new(bin)
        .args(["detect"])
        .arg(&dir)
        .output()
        .unwrap();
    assert_eq!(
        bad.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
