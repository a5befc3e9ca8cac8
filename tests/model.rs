//! The refractive model against physics it must obey, independently of how it is coded:
//! Snell's law and coplanarity at every interface, reversibility of the light path, closed-form
//! cases, forward then back-projection, and the size of the error that ignoring refraction makes.

use gelstereo::config::SensorConfig;
use gelstereo::geometry::math::{Ray, Rng};
use gelstereo::geometry::surface::{Patch, Primitive, Surface};
use gelstereo::geometry::trace::{refract, Interface, LayerStack, Vertex};
use gelstereo::geometry::{Iso3, Side, StereoModel, Vec2, Vec3};
use gelstereo::sensor::PaperDesign;

/// Forward then back-projection must return the point to this (mm).
const ROUND_TRIP_MM: f64 = 1e-6;
/// Back then forward projection must return the pixel to this (px).
const ROUND_TRIP_PX: f64 = 1e-6;

fn designs() -> Vec<(PaperDesign, SensorConfig)> {
    PaperDesign::ALL
        .into_iter()
        .map(|d| (d, SensorConfig::builtin(d.name()).unwrap()))
        .collect()
}

/// Random raw pixels spread over the image, kept where the ray gets through the stack.
fn random_pixels(model: &StereoModel, side: Side, rng: &mut Rng, n: usize) -> Vec<Vec2> {
    let cam = model.camera(side);
    let mut out = Vec::new();
    while out.len() < n {
        let px = Vec2::new(
            rng.range(0.0, cam.width as f64 - 1.0),
            rng.range(0.0, cam.height as f64 - 1.0),
        );
        if model.back_project(side, px.x, px.y).is_some() {
            out.push(px);
        }
    }
    out
}

fn sin_between(a: &Vec3, b: &Vec3) -> f64 {
    a.cross(b).norm()
}

#[test]
fn snell_and_coplanarity_hold_at_every_interface_of_every_design() {
    let mut rng = Rng::new(2);
    let mut path: Vec<Vertex> = Vec::new();
    for (d, cfg) in designs() {
        let model = cfg.model();
        for side in [Side::Left, Side::Right] {
            for px in random_pixels(&model, side, &mut rng, 500) {
                let n = model.camera(side).undistort(px.x, px.y).unwrap();
                let dir_cam = Vec3::new(n.x, n.y, 1.0).normalize();
                let ray = match side {
                    Side::Left => Ray::new(Vec3::zeros(), dir_cam),
                    Side::Right => {
                        Ray::new(model.rig().translation, model.rig().rotation * dir_cam)
                    }
                };
                model.stack.trace_path(ray, &mut path).unwrap();
                assert_eq!(path.len(), model.stack.interfaces.len());
                for (k, v) in path.iter().enumerate() {
                    let lhs = v.mu_in * sin_between(&v.dir_in, &v.normal);
                    let rhs = v.mu_out * sin_between(&v.dir_out, &v.normal);
                    assert!(
                        (lhs - rhs).abs() < 1e-12,
                        "{d:?} interface {k}: Snell {lhs} vs {rhs}"
                    );
                    let plane_normal = v.dir_in.cross(&v.normal);
                    if plane_normal.norm() > 1e-9 {
                        assert!(
                            v.dir_out.dot(&plane_normal.normalize()).abs() < 1e-12,
                            "{d:?} interface {k}: not coplanar"
                        );
                    }
                    let f = model.stack.interfaces[k].surface.value(&v.point);
                    assert!(
                        f.abs() < 1e-8,
                        "{d:?} interface {k}: hit off the surface by {f}"
                    );
                    assert!((v.dir_out.norm() - 1.0).abs() < 1e-12);
                }
            }
        }
    }
}

#[test]
fn light_paths_are_reversible() {
    // Send light back from a point in the gel along the reversed final ray, refracting at each
    // interface in reverse order: it must arrive at the camera centre.
    let mut rng = Rng::new(5);
    for (d, cfg) in designs() {
        let model = cfg.model();
        for px in random_pixels(&model, Side::Right, &mut rng, 300) {
            let n = model.camera(Side::Right).undistort(px.x, px.y).unwrap();
            let ray = Ray::new(
                model.rig().translation,
                model.rig().rotation * Vec3::new(n.x, n.y, 1.0).normalize(),
            );
            let mut path = Vec::new();
            let last = model.stack.trace_path(ray, &mut path).unwrap();
            let mut p = last.at(2.0);
            let mut dir = -last.dir;
            for v in path.iter().rev() {
                let s = (v.point - p).dot(&dir);
                let hit = p + dir * s;
                assert!(
                    (hit - v.point).norm() < 1e-9,
                    "{d:?}: reverse ray misses vertex"
                );
                dir = refract(&dir, &-v.normal, v.mu_out / v.mu_in).unwrap();
                p = hit;
            }
            let to_centre = model.rig().translation - p;
            let miss = to_centre - dir * to_centre.dot(&dir);
            assert!(
                miss.norm() < 1e-9,
                "{d:?}: reversed light misses the camera by {}",
                miss.norm()
            );
        }
    }
}

#[test]
fn forward_then_back_projection_returns_the_point_across_each_workspace() {
    let mut rng = Rng::new(9);
    for (d, cfg) in designs() {
        let model = cfg.model();
        let markers = cfg.markers_at(&cfg.values).unwrap();
        let max_depth = match d {
            PaperDesign::Tip | PaperDesign::Palm2 => 3.0,
            PaperDesign::Palm1 => 2.8,
            PaperDesign::Biotip => 1.2,
        };
        let contact = cfg.contact_at(&cfg.values).unwrap();
        let (mut tested, mut worst_mm, mut worst_px) = (0, 0.0f64, 0.0f64);
        for m in &markers {
            // The marker at rest, and pressed into the gel along the line of sight, plus a jitter.
            let toward_cam = (-m.position).normalize();
            let depth = rng.range(0.0, max_depth);
            let jitter = Vec3::new(rng.normal(), rng.normal(), rng.normal()) * 0.3;
            for x in [m.position, m.position + toward_cam * depth + jitter] {
                let (Some(l), Some(r)) = model.project_pair(&x) else {
                    continue;
                };
                // Points pushed outside the gel are not in the last medium: skip them.
                let ray_l = model.back_project(Side::Left, l.x, l.y).unwrap();
                let Some(hit) = contact.intersect(&ray_l) else {
                    continue;
                };
                if (hit.point - ray_l.origin).norm() + 1e-9 < (x - ray_l.origin).norm() {
                    continue;
                }
                let p = model
                    .reconstruct(&[l.x, l.y, r.x, r.y])
                    .expect("visible point reconstructs");
                worst_mm = worst_mm.max((p.point - x).norm());
                for (side, px) in [(Side::Left, l), (Side::Right, r)] {
                    let back = model.back_project(side, px.x, px.y).unwrap();
                    let q = back.at((x - back.origin).dot(&back.dir));
                    let again = model.project(side, &q).unwrap();
                    worst_px = worst_px.max((again - px).norm());
                }
                tested += 1;
            }
        }
        assert!(tested > 150, "{d:?}: only {tested} points tested");
        assert!(
            worst_mm < ROUND_TRIP_MM,
            "{d:?}: worst 3D round trip {worst_mm} mm"
        );
        assert!(
            worst_px < ROUND_TRIP_PX,
            "{d:?}: worst pixel round trip {worst_px} px"
        );
    }
}

/// Lateral shift of a ray through a flat slab of thickness t, index n, at incidence theta:
/// t sin(theta) (1 - cos(theta) / sqrt(n^2 - sin^2(theta))).
#[test]
fn flat_slab_shifts_a_ray_by_the_closed_form_and_keeps_its_direction() {
    let t = 3.0;
    let n = 1.49;
    let slab = LayerStack::new(vec![
        Interface {
            surface: Surface::new(
                Iso3::identity(),
                vec![Patch::new(Primitive::Plane { offset: 10.0 })],
            ),
            mu: n,
        },
        Interface {
            surface: Surface::new(
                Iso3::identity(),
                vec![Patch::new(Primitive::Plane { offset: 10.0 + t })],
            ),
            mu: 1.0,
        },
    ]);
    for deg in [0.0f64, 5.0, 17.0, 33.0, 51.0, 70.0] {
        let th = deg.to_radians();
        let dir = Vec3::new(th.sin(), 0.0, th.cos());
        let out = slab.trace(Ray::new(Vec3::zeros(), dir)).unwrap();
        assert!(
            (out.dir - dir).norm() < 1e-14,
            "{deg} deg: direction changed"
        );
        // Perpendicular distance between the incident line and the exit line.
        let shift = (out.origin - dir * out.origin.dot(&dir)).norm();
        let expect = t * th.sin() * (1.0 - th.cos() / (n * n - th.sin().powi(2)).sqrt());
        assert!(
            (shift - expect).abs() < 1e-12,
            "{deg} deg: shift {shift} vs {expect}"
        );
    }
}

#[test]
fn rays_through_a_sphere_centre_go_straight() {
    // Concentric shells around a centre; rays from the camera aimed at the centre cross every
    // interface along the normal and do not bend.
    let c = Vec3::new(2.0, -1.0, 30.0);
    let shells = LayerStack::new(
        [(10.0, 1.38), (12.0, 1.52), (14.0, 1.38)]
            .iter()
            .map(|&(r, mu)| Interface {
                surface: Surface::new(
                    Iso3::translation(c.x, c.y, c.z),
                    vec![Patch::new(Primitive::Sphere {
                        center: Vec3::zeros(),
                        radius: r,
                    })],
                ),
                mu,
            })
            .collect(),
    );
    let mut rng = Rng::new(1);
    for _ in 0..100 {
        // Cameras inside the innermost shell, anywhere.
        let o = c + Vec3::new(rng.normal(), rng.normal(), rng.normal()) * 2.0;
        let dir = (c - o).normalize();
        let out = shells.trace(Ray::new(o, dir)).unwrap();
        assert!((out.dir - dir).norm() < 1e-12);
        let off = (out.origin - o) - dir * (out.origin - o).dot(&dir);
        assert!(off.norm() < 1e-10);
    }
}

#[test]
fn flat_plate_depth_follows_the_closed_form() {
    // Camera looking through a plate (z in [d, d + t1], index n1) into gel (index n2): the ray at
    // incidence theta reaches depth z at lateral x = d tan(theta) + t1 tan(theta1) + (z-d-t1) tan(theta2).
    let (d, t1, n1, n2) = (21.0, 2.0, 1.468, 1.405);
    let stack = LayerStack::new(vec![
        Interface {
            surface: Surface::new(
                Iso3::identity(),
                vec![Patch::new(Primitive::Plane { offset: d })],
            ),
            mu: n1,
        },
        Interface {
            surface: Surface::new(
                Iso3::identity(),
                vec![Patch::new(Primitive::Plane { offset: d + t1 })],
            ),
            mu: n2,
        },
    ]);
    for deg in [3.0f64, 15.0, 28.0, 40.0] {
        let th = deg.to_radians();
        let out = stack
            .trace(Ray::new(Vec3::zeros(), Vec3::new(th.sin(), 0.0, th.cos())))
            .unwrap();
        let z = d + t1 + 4.0;
        let x = out.origin.x + out.dir.x / out.dir.z * (z - out.origin.z);
        let th1 = (th.sin() / n1).asin();
        let th2 = (th.sin() / n2).asin();
        let expect = d * th.tan() + t1 * th1.tan() + 4.0 * th2.tan();
        assert!((x - expect).abs() < 1e-12, "{deg} deg: x {x} vs {expect}");
    }
}

#[test]
fn ignoring_refraction_costs_millimetres_on_every_design() {
    for (d, cfg) in designs() {
        let model = cfg.model();
        let ttm = model.without_refraction();
        let markers = cfg.markers_at(&cfg.values).unwrap();
        let (mut n, mut err_ttm, mut err_rsrt) = (0, 0.0, 0.0);
        for m in &markers {
            if let (Some(l), Some(r)) = model.project_pair(&m.position) {
                let px = [l.x, l.y, r.x, r.y];
                err_ttm += (ttm.reconstruct(&px).unwrap().point - m.position).norm();
                err_rsrt += (model.reconstruct(&px).unwrap().point - m.position).norm();
                n += 1;
            }
        }
        let (ttm_mede, rsrt_mede) = (err_ttm / n as f64, err_rsrt / n as f64);
        assert!(
            (100..=420).contains(&n),
            "{d:?}: {n} markers visible in both cameras"
        );
        assert!(ttm_mede > 1.0, "{d:?}: TTM error only {ttm_mede} mm");
        assert!(
            rsrt_mede < 1e-9,
            "{d:?}: refractive model error {rsrt_mede} mm"
        );
    }
}

#[test]
fn total_internal_reflection_and_misses_give_no_point_not_nan() {
    // Into glass through a flat face, then out through a face tilted by 45 degrees: inside, the
    // ray meets the tilted face at about 72 degrees, beyond the critical angle asin(1/1.9) = 31.8.
    let tilted = Iso3::new(
        Vec3::new(0.0, 0.0, 3.0),
        Vec3::new(0.0, -45f64.to_radians(), 0.0),
    );
    let prism = LayerStack::new(vec![
        Interface {
            surface: Surface::new(
                Iso3::identity(),
                vec![Patch::new(Primitive::Plane { offset: 0.5 })],
            ),
            mu: 1.9,
        },
        Interface {
            surface: Surface::new(tilted, vec![Patch::new(Primitive::Plane { offset: 0.0 })]),
            mu: 1.0,
        },
    ]);
    let th = 60f64.to_radians();
    let ray = Ray::new(Vec3::zeros(), Vec3::new(th.sin(), 0.0, th.cos()));
    assert!(prism.interfaces[1]
        .surface
        .intersect(
            &prism.interfaces[0]
                .surface
                .intersect(&ray)
                .map(|h| Ray::new(h.point, refract(&ray.dir, &h.normal, 1.0 / 1.9).unwrap()))
                .unwrap()
        )
        .is_some());
    assert!(
        prism.trace(ray).is_none(),
        "total internal reflection gives no ray"
    );
    // A ray parallel to a plane misses it.
    let plane = LayerStack::new(vec![prism.interfaces[0].clone()]);
    assert!(plane.trace(Ray::new(Vec3::zeros(), Vec3::x())).is_none());
    // Pixels far outside the image that miss the dome give None, never NaN.
    let cfg = SensorConfig::builtin("biotip").unwrap();
    let model = cfg.model();
    for (u, v) in [(-3000.0, 240.0), (320.0, 1e6), (f64::NAN, 0.0)] {
        if let Some(p) = model.reconstruct(&[u, v, u, v]) {
            assert!(p.point.iter().all(|c| c.is_finite()));
        }
    }
}

/// A dome of radius 10 mm and index 1.5, its centre 20 mm ahead, under a contact sphere of
/// radius 13: the issue-14 case of a visible point near the rim that forward projection missed.
const RIM_DOME: &str = r#"
[sensor]
name = "rim dome"
design = "custom"
[cameras.left]
width = 640
height = 480
fx = 300.0
fy = 300.0
cx = 319.5
cy = 239.5
[cameras.right]
width = 640
height = 480
fx = 300.0
fy = 300.0
cx = 319.5
cy = 239.5
[cameras.extrinsics]
rotation_rpy_deg = [0.0, 0.0, 0.0]
translation = [6.0, 0.0, 0.0]
[refraction]
frame = "origin"
[refraction.values]
d_x = 0.0
d_y = 0.0
d_z = 20.0
mu1 = 1.5
[[refraction.surfaces]]
shape = { type = "sphere", radius = 10.0, hemisphere = true }
medium = "mu1"
[contact]
shape = { type = "sphere", radius = 13.0, hemisphere = true }
[markers]
layout = "list"
positions = [[0.0, 0.0, 13.0]]
dot_radius = 0.3
"#;

/// Back then forward projection over a dense grid of each image: every pixel whose ray gets
/// through the stack into the gel comes back to itself, for points on the contact surface and
/// inside the gel. Near a dome's rim the straight line from the camera to such a point leaves the
/// dome where the refracted ray does not, so a projection started there must find its way in.
#[test]
fn back_then_forward_projection_returns_every_pixel_up_to_a_domes_rim() {
    let dome = SensorConfig::from_toml(RIM_DOME, std::path::Path::new("rim-dome.toml")).unwrap();
    let mut cases: Vec<(String, SensorConfig)> = designs()
        .into_iter()
        .map(|(d, c)| (format!("{d:?}"), c))
        .collect();
    cases.push(("rim dome".into(), dome));
    for (name, cfg) in &cases {
        let model = cfg.model();
        let contact = cfg.contact_at(&cfg.values).unwrap();
        let (mut tested, mut missed, mut worst) = (0, Vec::new(), 0.0f64);
        for side in [Side::Left, Side::Right] {
            let cam = model.camera(side);
            for v in (0..cam.height).step_by(8) {
                for u in (0..cam.width).step_by(8) {
                    let px = Vec2::new(u as f64 + 0.25, v as f64 + 0.75);
                    let Some(ray) = model.back_project(side, px.x, px.y) else {
                        continue;
                    };
                    let Some(hit) = contact.intersect(&ray) else {
                        continue;
                    };
                    for f in [1.0, 0.5] {
                        let x = ray.at(f * hit.t);
                        match model.project(side, &x) {
                            Some(again) => worst = worst.max((again - px).norm()),
                            None => missed.push((side, px, x)),
                        }
                        tested += 1;
                    }
                }
            }
        }
        assert!(tested > 1000, "{name}: only {tested} pixels tested");
        assert!(
            missed.is_empty(),
            "{name}: {} of {tested} points have no projection, first {:?}",
            missed.len(),
            missed[0]
        );
        assert!(worst < ROUND_TRIP_PX, "{name}: worst round trip {worst} px");
    }
    // The issue's point itself: seen by the left camera at a pixel that reconstructs it.
    let dome = &cases.last().unwrap().1;
    let x = Vec3::new(12.310097, 0.0, 22.170602);
    let model = dome.model();
    let l = model.project(Side::Left, &x);
    assert!(l.is_some(), "the rim point has no left pixel");
}

/// The batch reconstructs several pairs side by side; every pair's result must be the one it
/// gives alone, bit for bit, including pairs that fail (outside the image, rays that miss) in
/// the middle of a group and a batch that is not a whole number of groups.
#[test]
fn a_batch_reconstructs_every_pair_as_it_does_alone() {
    for (design, cfg) in designs() {
        let model = cfg.model();
        // The markers' pixels: pairs that reconstruct.
        let mut pixels: Vec<[f64; 4]> = cfg
            .markers_at(&cfg.values)
            .unwrap()
            .iter()
            .filter_map(|m| match model.project_pair(&m.position) {
                (Some(l), Some(r)) => Some([l.x, l.y, r.x, r.y]),
                _ => None,
            })
            .take(200)
            .collect();
        assert!(
            pixels.len() > 150,
            "{design:?}: {} markers seen",
            pixels.len()
        );
        // Failures at scattered places: off the image, NaN, a pair whose rays diverge.
        for (k, bad) in [
            (3, [-5000.0, 10.0, 10.0, 10.0]),
            (17, [f64::NAN, 100.0, 100.0, 100.0]),
            (40, [0.0, 0.0, 639.0, 479.0]),
            (41, [639.0, 0.0, 0.0, 479.0]),
        ] {
            pixels[k] = bad;
        }
        pixels.truncate(pixels.len() - 3 - pixels.len() % 8);
        let mut out = vec![None; pixels.len()];
        model.reconstruct_batch(&pixels, &mut out);
        let mut failed = 0;
        for (k, (p, o)) in pixels.iter().zip(&out).enumerate() {
            let alone = model.reconstruct(p);
            assert_eq!(
                o.map(|s| (s.point.map(f64::to_bits), s.gap.to_bits())),
                alone.map(|s| (s.point.map(f64::to_bits), s.gap.to_bits())),
                "{design:?}: pair {k} {p:?}"
            );
            failed += usize::from(alone.is_none());
        }
        // Failures in some groups, and most groups whole (the side-by-side path).
        assert!(failed >= 2, "{design:?}: only {failed} pairs failed");
        assert!(
            failed < 40,
            "{design:?}: {failed} of {} pairs failed",
            pixels.len()
        );
    }
}
