//! The simulator against its own ground truth: rendered blobs where the exact projections say,
//! fast mode agreeing with the full renderer, determinism, every scene on every design, the
//! deviated-shell tracer. Run in release mode (`cargo test --release --test sim -- --nocapture`
//! prints the centroid bias figures).

use gelstereo::config::SensorConfig;
use gelstereo::geometry::{Side, Vec2, Vec3};
use gelstereo::recording::{encode_png, FrameTruth};
use gelstereo::sensor::PaperDesign;
use gelstereo::sim::measure::weighted_centroid;
use gelstereo::sim::{
    FrameSpec, Indentation, Indenter, Paint, RenderOptions, Scene, SimConfig, Simulation, View,
};

fn sim(design: &str, scene: Scene, frames: usize, render: RenderOptions) -> Simulation {
    let cfg = SensorConfig::builtin(design).expect("builtin");
    Simulation::new(
        &cfg,
        SimConfig {
            scene,
            frames: Some(frames),
            seed: 7,
            render,
            ..SimConfig::default()
        },
    )
    .unwrap_or_else(|e| panic!("{design} {scene:?}: {e}"))
}

fn clean(fast: bool) -> RenderOptions {
    RenderOptions {
        noise_sigma: 0.0,
        fast,
        ..RenderOptions::default()
    }
}

/// The same frame with nothing painted: the background that normalises blob weights.
fn unpainted(spec: &FrameSpec) -> FrameSpec {
    FrameSpec {
        paint: Paint::Nothing,
        ..spec.clone()
    }
}

/// Blob radius in pixels of a dot of `radius` mm at `p` (surface normal `n`): the largest
/// projected offset of four points on its rim.
fn blob_radius_px(s: &Simulation, side: Side, p: &Vec3, n: &Vec3, radius: f64) -> Option<f64> {
    let c = s.sensor.project(side, p)?;
    let a = if n.x.abs() < 0.9 {
        Vec3::x()
    } else {
        Vec3::y()
    };
    let e1 = (a - n * n.dot(&a)).normalize();
    let e2 = n.cross(&e1);
    let mut r: f64 = 0.0;
    for e in [e1, -e1, e2, -e2] {
        r = r.max((s.sensor.project(side, &(p + e * radius))? - c).norm());
    }
    Some(r)
}

/// One marker's measured-minus-true centroid, and the obliquity (degrees) at which the camera's
/// ray meets the surface there.
struct Blob {
    err: Vec2,
    obliquity: f64,
    /// Distance of the marker from the middle of the layout over the layout's largest.
    region: f64,
}

/// Centroid errors of every isolated, visible marker of a frame in one camera.
fn marker_errors(s: &Simulation, spec: &FrameSpec, truth: &FrameTruth, side: Side) -> Vec<Blob> {
    let cam = *s.sensor.model.camera(side);
    let (w, h) = (cam.width as usize, cam.height as usize);
    let img = s.renderer.render_clean(spec, side);
    let bg = s.renderer.render_clean(&unpainted(spec), side);
    let radius = s.sensor.config.markers.dot_radius();
    let pts: Vec<Vec2> = truth
        .markers
        .iter()
        .filter_map(|m| if side == Side::Left { m.left } else { m.right })
        .collect();
    let mid =
        s.sensor.markers.iter().map(|m| m.position).sum::<Vec3>() / s.sensor.markers.len() as f64;
    let far = s
        .sensor
        .markers
        .iter()
        .map(|m| (m.position - mid).norm())
        .fold(0.0, f64::max);
    let mut out = Vec::new();
    for m in &truth.markers {
        let Some(px) = (if side == Side::Left { m.left } else { m.right }) else {
            continue;
        };
        let rest = s
            .sensor
            .markers
            .iter()
            .find(|r| r.id == m.id)
            .expect("marker id");
        let n = s.sensor.contact.normal(&rest.position);
        let Some(rpx) = blob_radius_px(s, side, &m.position, &n, radius) else {
            continue;
        };
        let win = rpx + 2.5;
        if pts
            .iter()
            .any(|q| (q - px).norm() > 1e-9 && (q - px).norm() < 2.0 * win + 1.0)
        {
            continue;
        }
        let Some(c) = weighted_centroid(&img, &bg, w, h, px, win) else {
            continue;
        };
        let ray = match s.sensor.gel_ray(side, px.x, px.y) {
            Some(r) => r,
            None => continue,
        };
        let obliquity = ray.dir.dot(&n).clamp(-1.0, 1.0).acos().to_degrees();
        out.push(Blob {
            err: c - px,
            obliquity,
            region: (rest.position - mid).norm() / far,
        });
    }
    out
}

fn stats(errs: &[f64]) -> (f64, f64, f64) {
    let mut v = errs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    (
        mean,
        v.get(v.len() / 2).copied().unwrap_or(0.0),
        v.last().copied().unwrap_or(0.0),
    )
}

#[test]
fn rendered_marker_centroids_match_exact_projections_centre_and_rim() {
    println!("marker centroid error (px) by obliquity of the view ray to the surface normal");
    println!(
        "{:<8} {:>10} {:>6} {:>10} {:>10} {:>10}",
        "design", "obliquity", "n", "mean", "median", "max"
    );
    for d in PaperDesign::ALL {
        let s = sim(d.name(), Scene::Rest, 1, clean(false));
        let spec = s.frame_spec(0).unwrap().clone();
        let truth = s.truth(&spec, 0);
        let mut blobs = marker_errors(&s, &spec, &truth, Side::Left);
        blobs.extend(marker_errors(&s, &spec, &truth, Side::Right));
        assert!(
            blobs.len() > 50,
            "{d:?}: only {} blobs measured",
            blobs.len()
        );
        for (lo, hi) in [(0.0, 20.0), (20.0, 35.0), (35.0, 50.0), (50.0, 90.0)] {
            let e: Vec<f64> = blobs
                .iter()
                .filter(|b| b.obliquity >= lo && b.obliquity < hi)
                .map(|b| b.err.norm())
                .collect();
            if e.is_empty() {
                continue;
            }
            let (mean, med, max) = stats(&e);
            println!(
                "{:<8} {:>4.0}-{:<5.0} {:>6} {:>10.4} {:>10.4} {:>10.4}",
                d.name(),
                lo,
                hi,
                e.len(),
                mean,
                med,
                max
            );
            if hi <= 20.0 {
                // Seen head-on a dot images as a near-ellipse centred on its projection.
                assert!(med < 0.03, "{d:?}: centre median error {med} px");
            }
            assert!(max < 0.6, "{d:?}: error {max} px at obliquity {lo}-{hi}");
        }
        for (name, lo, hi) in [
            ("centre", 0.0, 0.5),
            ("middle", 0.5, 0.8),
            ("rim", 0.8, 1.01),
        ] {
            let e: Vec<f64> = blobs
                .iter()
                .filter(|b| b.region >= lo && b.region < hi)
                .map(|b| b.err.norm())
                .collect();
            let (mean, med, max) = stats(&e);
            let worst_obl = blobs
                .iter()
                .filter(|b| b.region >= lo && b.region < hi)
                .map(|b| b.obliquity)
                .fold(0.0, f64::max);
            println!(
                "{:<8} {:>10} {:>6} {:>10.4} {:>10.4} {:>10.4}   (obliquity up to {worst_obl:.0} deg)",
                d.name(),
                name,
                e.len(),
                mean,
                med,
                max
            );
        }
    }
}

/// A pressed frame of a design: a sphere indenter at a visible marker near the middle.
fn pressed(s: &Simulation, depth: f64) -> FrameSpec {
    let markers = &s.sensor.markers;
    let mean = markers.iter().map(|m| m.position).sum::<Vec3>() / markers.len() as f64;
    let at = markers
        .iter()
        .map(|m| m.position)
        .min_by(|a, b| (a - mean).norm().total_cmp(&(b - mean).norm()))
        .unwrap();
    let ind = Indentation::new(
        &s.sensor.contact,
        Indenter::Sphere { radius: 4.0 },
        at,
        depth,
        Vec3::new(0.3, 0.2, 0.0),
    )
    .unwrap();
    FrameSpec {
        view: View::Contact {
            indentation: Some(ind),
        },
        paint: Paint::Markers,
        exposure: 1.0,
    }
}

#[test]
fn pressed_markers_render_where_their_displaced_truth_projects() {
    for (d, depth) in [("tip", 2.5), ("palm1", 2.0), ("biotip", 1.0)] {
        let s = sim(d, Scene::Rest, 1, clean(false));
        let spec = pressed(&s, depth);
        let truth = s.truth(&spec, 0);
        let moved = truth
            .markers
            .iter()
            .zip(&s.sensor.markers)
            .filter(|(t, r)| (t.position - r.position).norm() > 0.05)
            .count();
        assert!(moved > 10, "{d}: only {moved} markers moved");
        let blobs = marker_errors(&s, &spec, &truth, Side::Left);
        let (mean, med, max) = stats(&blobs.iter().map(|b| b.err.norm()).collect::<Vec<_>>());
        println!("{d} pressed {depth} mm: {} blobs, error mean {mean:.4} median {med:.4} max {max:.4} px", blobs.len());
        assert!(med < 0.05 && max < 0.6, "{d}: median {med}, max {max}");
    }
}

/// The fast mode interpolates what pixels see between exact solves on every other pixel of
/// every other row (module docs of `sim::render`): its centres agree with the full renderer's to
/// about 0.01 px RMS, and are as close to the exact projections as the full renderer's.
const FAST_VS_FULL_RMS_PX: f64 = 0.02;
const FAST_VS_FULL_MAX_PX: f64 = 0.06;

#[test]
fn fast_mode_marker_centres_agree_with_the_full_renderer() {
    for (d, depth) in [
        ("tip", 2.5),
        ("palm2", 3.0),
        ("palm1", 2.8),
        ("biotip", 1.2),
    ] {
        let full = sim(d, Scene::Rest, 1, clean(false));
        let fast = sim(d, Scene::Rest, 1, clean(true));
        let spec = pressed(&full, depth);
        let truth = full.truth(&spec, 0);
        let a = marker_errors(&full, &spec, &truth, Side::Left);
        let b = marker_errors(&fast, &spec, &truth, Side::Left);
        assert_eq!(a.len(), b.len());
        let rms = |v: &mut dyn Iterator<Item = f64>| {
            let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
            (s / n.max(1) as f64).sqrt()
        };
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x.err - y.err).norm())
            .fold(0.0, f64::max);
        let diff = rms(&mut a.iter().zip(&b).map(|(x, y)| (x.err - y.err).norm()));
        let (e_full, e_fast) = (
            rms(&mut a.iter().map(|x| x.err.norm())),
            rms(&mut b.iter().map(|x| x.err.norm())),
        );
        println!(
            "{d} pressed {depth} mm: fast vs full marker centres differ by {diff:.4} px RMS, at most \
             {worst:.4} px over {} markers; against the truth full {e_full:.4}, fast {e_fast:.4} px RMS",
            a.len()
        );
        assert!(
            diff <= FAST_VS_FULL_RMS_PX && worst <= FAST_VS_FULL_MAX_PX,
            "{d}: fast and full differ by {diff} px RMS, {worst} px at most"
        );
        assert!(e_fast <= 1.25 * e_full + 0.005, "{d}: {e_fast} vs {e_full}");
    }
}

#[test]
fn same_seed_same_bytes_other_seed_other_noise() {
    let cfg = SensorConfig::builtin("palm2").unwrap();
    let run = |seed: u64| {
        let s = Simulation::new(
            &cfg,
            SimConfig {
                scene: Scene::Press,
                frames: Some(6),
                seed,
                ..SimConfig::default()
            },
        )
        .unwrap();
        let f = s.render(5).unwrap();
        (
            encode_png(&f.left).unwrap(),
            encode_png(&f.right).unwrap(),
            serde_json::to_string(&f.truth).unwrap(),
        )
    };
    let a = run(3);
    assert_eq!(a, run(3), "same seed, same bytes");
    let b = run(4);
    assert_ne!(a.0, b.0, "another seed gives other images");
}

#[test]
fn every_scene_renders_for_every_design() {
    for d in PaperDesign::ALL {
        for scene in Scene::ALL {
            let s = sim(d.name(), scene, 1, RenderOptions::default());
            let f = s.render(0).unwrap();
            let px = f.left.as_raw();
            let mean = px.iter().map(|&x| x as f64).sum::<f64>() / px.len() as f64;
            let var = px.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / px.len() as f64;
            assert!(
                mean > 20.0 && var.sqrt() > 5.0,
                "{d:?} {scene:?}: flat image"
            );
            let t = &f.truth;
            let both = |l: Option<Vec2>, r: Option<Vec2>| l.is_some() && r.is_some();
            match scene {
                Scene::Rest | Scene::Press => {
                    let seen = t.markers.iter().filter(|m| both(m.left, m.right)).count();
                    assert!(seen > 50, "{d:?} {scene:?}: {seen} markers seen");
                }
                Scene::Checkerboard | Scene::Air => {
                    assert!(!t.corners.is_empty());
                    assert!(t.corners.iter().all(|c| both(c.left, c.right)));
                }
                Scene::Probe => {
                    let p = t.probe.as_ref().expect("probe truth");
                    assert!(both(p.left, p.right));
                }
            }
        }
    }
}

#[test]
fn probe_scene_covers_the_paper_depths_and_the_dot_renders_at_its_projection() {
    let s = sim("tip", Scene::Probe, 1000, clean(false));
    let depths: Vec<f64> = (0..s.len())
        .map(|i| s.truth(s.frame_spec(i).unwrap(), i).probe.unwrap().depth_mm)
        .collect();
    assert_eq!(s.len() % 7, 0, "7 depths per grid point");
    assert!(s.len() >= 7 * 12, "grid of {} points", s.len() / 7);
    assert_eq!(&depths[..7], &[0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]);
    let cam = *s.sensor.model.camera(Side::Left);
    for i in [0, 3, 6] {
        let spec = s.frame_spec(i).unwrap();
        let t = s.truth(spec, i).probe.unwrap();
        // The dot is at the bottom of the indentation, on the inward normal.
        let n = s.sensor.contact.normal(&t.surface_point);
        assert!((t.position - (t.surface_point - n * t.depth_mm)).norm() < 1e-9);
        let img = s.renderer.render_clean(spec, Side::Left);
        let bg = s.renderer.render_clean(&unpainted(spec), Side::Left);
        let px = t.left.unwrap();
        let c =
            weighted_centroid(&img, &bg, cam.width as usize, cam.height as usize, px, 9.0).unwrap();
        // A dot on the curved probe tip is a spherical cap whose centroid lies slightly behind its
        // centre, so an oblique view puts the blob's centroid ~0.1 px off the centre's projection.
        let e = (c - px).norm();
        println!(
            "probe frame {i} (depth {} mm): dot centroid {e:.3} px from its projection",
            t.depth_mm
        );
        assert!(e < 0.25, "frame {i}: dot at {c} vs {px}");
    }
}

#[test]
fn board_corners_sit_between_squares_of_the_right_colours() {
    for (d, scene) in [
        ("tip", Scene::Checkerboard),
        ("palm1", Scene::Checkerboard),
        ("biotip", Scene::Checkerboard),
        ("palm2", Scene::Air),
    ] {
        let s = sim(d, scene, 2, clean(false));
        for i in 0..s.len() {
            let spec = s.frame_spec(i).unwrap();
            let View::Board {
                board,
                pose,
                in_air,
            } = &spec.view
            else {
                panic!("board scene");
            };
            let img = s.renderer.render_clean(spec, Side::Left);
            let cam = *s.sensor.model.camera(Side::Left);
            let air = s.sensor.model.without_refraction();
            let sample = |p: Vec3| -> Option<f32> {
                let x = pose.transform_point(&p.into()).coords;
                let px = if *in_air {
                    air.project(Side::Left, &x)
                } else {
                    s.sensor.project(Side::Left, &x)
                }?;
                Some(img[px.y.round() as usize * cam.width as usize + px.x.round() as usize])
            };
            let mut checked = 0;
            for (r, c, p) in board.corners() {
                let q = 0.3 * board.square();
                // Square (col + 1, row + 1) lies down-right of corner (row, col): black when its
                // index sum is even.
                let (Some(dr), Some(ul), Some(ur)) = (
                    sample(p + Vec3::new(q, q, 0.0)),
                    sample(p + Vec3::new(-q, -q, 0.0)),
                    sample(p + Vec3::new(q, -q, 0.0)),
                ) else {
                    continue;
                };
                checked += 1;
                let black_dr = (r + c) % 2 == 0;
                let (dark, light) = if black_dr {
                    (dr.max(ul), ur)
                } else {
                    (ur, dr.min(ul))
                };
                assert!(
                    light > 2.5 * dark,
                    "{d} {scene:?} frame {i} corner ({r}, {c}): {dark} vs {light}"
                );
            }
            assert!(
                checked * 2 > board.corners().len(),
                "{d} {scene:?}: {checked} corners checked"
            );
        }
    }
}

#[test]
fn deviated_shells_are_traced_and_projected_exactly() {
    let cfg = SensorConfig::builtin("biotip").unwrap();
    let s = Simulation::new(
        &cfg,
        SimConfig {
            scene: Scene::Rest,
            frames: Some(1),
            shell_error: 0.05,
            render: clean(false),
            ..SimConfig::default()
        },
    )
    .unwrap();
    assert!(s.sensor.is_deviated());
    let mut shift: f64 = 0.0;
    let mut n = 0;
    for m in &s.sensor.markers {
        // Markers lie on the deviated contact surface.
        assert!(s
            .sensor
            .contact
            .intersect(&gelstereo::geometry::Ray::new(
                m.position - s.sensor.contact.normal(&m.position),
                s.sensor.contact.normal(&m.position)
            ))
            .is_some_and(|h| (h.point - m.position).norm() < 1e-6));
        for side in [Side::Left, Side::Right] {
            let Some(px) = s.sensor.project(side, &m.position) else {
                continue;
            };
            // Back-projecting the projection passes through the point.
            let ray = s.sensor.gel_ray(side, px.x, px.y).unwrap();
            let w = m.position - ray.origin;
            let miss = (w - ray.dir * ray.dir.dot(&w)).norm();
            assert!(miss < 1e-6, "ray misses the marker by {miss} mm");
            if let Some(design) = s.sensor.model.project(side, &m.position) {
                shift = shift.max((design - px).norm());
            }
            n += 1;
        }
    }
    assert!(n > 100);
    println!("0.05 mm RMS shell deviation moves marker images by up to {shift:.2} px");
    assert!(shift > 0.05, "the deviation must matter ({shift} px)");
    // And the renderer draws the markers where the deviated projection says.
    let spec = s.frame_spec(0).unwrap().clone();
    let truth = s.truth(&spec, 0);
    let blobs = marker_errors(&s, &spec, &truth, Side::Left);
    let (_, med, _) = stats(&blobs.iter().map(|b| b.err.norm()).collect::<Vec<_>>());
    assert!(med < 0.05, "median centroid error {med} px");
}

/// A checkerboard scene's board poses on a flat design, without rendering.
fn board_run(design: &str, tilt: Option<f64>, seed: u64) -> Simulation {
    let cfg = SensorConfig::builtin(design).expect("builtin");
    Simulation::new(
        &cfg,
        SimConfig {
            scene: Scene::Checkerboard,
            seed,
            perturb: true,
            board_tilt_deg: tilt,
            ..SimConfig::default()
        },
    )
    .unwrap_or_else(|e| panic!("{design}: {e}"))
}

#[test]
fn boards_on_flat_gels_are_pressed_in_tilted_every_square_touching_or_laid_flat_at_tilt_0() {
    use gelstereo::sim::scene::{board_max_depth, default_board_tilt};
    use gelstereo::sim::RestShape;
    for design in ["tip", "palm2"] {
        for seed in [1, 2] {
            let s = board_run(design, None, seed);
            let RestShape::Plane { origin, normal } = s.sensor.contact else {
                panic!("{design}: flat contact");
            };
            let max_tilt = default_board_tilt(&s.sensor.config);
            assert_eq!(s.board_tilt(), Some(max_tilt));
            let limit = board_max_depth(&s.sensor.config);
            // Depth below the rest surface of a board-frame point.
            let below = |pose: &gelstereo::geometry::Iso3, p: Vec3| {
                (origin - pose.transform_point(&p.into()).coords).dot(&normal)
            };
            let (mut tilts, mut presses) = (Vec::new(), Vec::new());
            for i in 0..s.len() {
                let View::Board { board, pose, .. } = &s.frame_spec(i).unwrap().view else {
                    panic!("board scene");
                };
                let (w, h) = (board.width(), board.height());
                let squares = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
                    .map(|(x, y)| below(pose, Vec3::new(x, y, 0.0)));
                let shallowest = squares.iter().copied().fold(f64::INFINITY, f64::min);
                let deepest = board
                    .outline()
                    .iter()
                    .map(|p| below(pose, *p))
                    .fold(f64::NEG_INFINITY, f64::max);
                assert!(
                    shallowest >= -1e-9,
                    "{design} frame {i}: a square off the gel"
                );
                assert!(
                    deepest <= limit + 1e-9,
                    "{design} frame {i}: {deepest} mm deep"
                );
                let tilt = (pose.rotation * Vec3::z())
                    .dot(&normal)
                    .clamp(-1.0, 1.0)
                    .acos()
                    .to_degrees();
                assert!(tilt <= max_tilt + 1e-9, "{design} frame {i}: tilt {tilt}");
                tilts.push(tilt);
                presses.push(shallowest);
            }
            let range = |v: &[f64]| {
                v.iter().copied().fold(f64::NEG_INFINITY, f64::max)
                    - v.iter().copied().fold(f64::INFINITY, f64::min)
            };
            eprintln!(
                "{design} seed {seed}: tilts {:.1}..{:.1} deg, shallowest square corner \
                 {:.2}..{:.2} mm in",
                tilts.iter().copied().fold(f64::INFINITY, f64::min),
                tilts.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                presses.iter().copied().fold(f64::INFINITY, f64::min),
                presses.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            );
            // 15 uniform draws: tilts over most of the range, the press over several depths.
            assert!(range(&tilts) > 0.4 * max_tilt, "{design}: tilts {tilts:?}");
            assert!(
                tilts.iter().filter(|t| **t > 1.0).count() >= 10,
                "{design}: {tilts:?}"
            );
            assert!(range(&presses) > 0.4, "{design}: presses {presses:?}");
            let header = s.header(String::new(), gelstereo::recording::Layout::Pair);
            let sim = header.simulation.unwrap();
            assert_eq!(sim["boards_on_contact"], false);
            assert_eq!(sim["board_tilt_max_deg"], max_tilt);

            // Tilt 0: today's boards, every corner on the contact plane.
            let flat = board_run(design, Some(0.0), seed);
            for i in 0..flat.len() {
                let t = flat.truth(flat.frame_spec(i).unwrap(), i);
                for c in &t.corners {
                    let d = (origin - c.position).dot(&normal);
                    assert!(
                        d.abs() < 1e-9,
                        "{design} frame {i}: corner {d} mm off the plane"
                    );
                }
            }
            let header = flat.header(String::new(), gelstereo::recording::Layout::Pair);
            assert_eq!(header.simulation.unwrap()["boards_on_contact"], true);
        }
    }
    // Curved contacts take their boards tangent: a tilt there is refused, 0 is today's scene.
    let cfg = SensorConfig::builtin("biotip").unwrap();
    let with = |t: f64| {
        Simulation::new(
            &cfg,
            SimConfig {
                scene: Scene::Checkerboard,
                frames: Some(2),
                board_tilt_deg: Some(t),
                ..SimConfig::default()
            },
        )
    };
    let e = with(5.0).unwrap_err().to_string();
    assert!(e.contains("flat contact"), "{e}");
    assert!(with(0.0).is_ok());
}
