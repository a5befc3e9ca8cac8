//! Snell's law and ray tracing through a layer stack (MODEL.md, GU-RSRT steps 1-2).
//!
//! A [`LayerStack`] is the ordered list of interfaces a ray from the camera meets, each with the index
//! of the medium behind it; the medium in front of the first is air (index 1). Tracing returns the
//! ray in the last medium (the gel), in which markers and board corners lie.

use super::math::{Mat3x2, Ray, Real, Vec3};
use super::surface::{Hit, Surface};

/// Vector Snell's law. `dir` is the unit incident direction, `normal` the unit normal oriented along
/// the travel (`dot(dir, normal) > 0`), `ratio` = mu_in / mu_out. `None` on total internal reflection.
#[inline]
pub fn refract(dir: &Vec3, normal: &Vec3, ratio: Real) -> Option<Vec3> {
    let c = dir.dot(normal);
    let k = 1.0 - ratio * ratio * (1.0 - c * c);
    if k < 0.0 {
        return None;
    }
    Some(ratio * dir + (k.sqrt() - ratio * c) * normal)
}

/// The ray after crossing one surface. Unclipped planes (every interface of the flat designs) take
/// a short path: the intersection's denominator is also the cosine Snell's law needs.
#[inline]
fn refract_at(surface: &Surface, ray: &Ray, ratio: Real) -> Option<Ray> {
    if let Some((n, offset)) = surface.as_plane() {
        let dn = n.dot(&ray.dir);
        let t = (offset - n.dot(&ray.origin)) / dn;
        // A ray parallel to the plane gives an infinite or NaN t.
        if t.is_nan() || t <= crate::geometry::math::T_MIN || t.is_infinite() {
            return None;
        }
        let (n, c) = if dn < 0.0 { (-n, -dn) } else { (n, dn) };
        let k = 1.0 - ratio * ratio * (1.0 - c * c);
        if k < 0.0 {
            return None;
        }
        return Some(Ray::new(
            ray.at(t),
            ratio * ray.dir + (k.sqrt() - ratio * c) * n,
        ));
    }
    let hit = surface.intersect(ray)?;
    Some(Ray::new(hit.point, refract(&ray.dir, &hit.normal, ratio)?))
}

/// One refracting interface: the surface and the refractive index of the medium behind it.
#[derive(Clone, Debug, PartialEq)]
pub struct Interface {
    pub surface: Surface,
    pub mu: Real,
}

/// Where a traced ray met one interface, for tests, the renderer and diagnostics.
#[derive(Clone, Copy, Debug)]
pub struct Vertex {
    pub point: Vec3,
    pub normal: Vec3,
    pub dir_in: Vec3,
    pub dir_out: Vec3,
    pub mu_in: Real,
    pub mu_out: Real,
}

/// The ordered interfaces from the camera outwards.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LayerStack {
    pub interfaces: Vec<Interface>,
}

/// A traced ray with its derivatives with respect to two parameters (the camera's normalised image
/// coordinates in forward projection).
#[derive(Clone, Copy, Debug)]
pub struct RayJet {
    pub ray: Ray,
    pub d_origin: Mat3x2,
    pub d_dir: Mat3x2,
}

impl LayerStack {
    pub fn new(interfaces: Vec<Interface>) -> Self {
        Self { interfaces }
    }

    /// An empty stack: rays go straight (the TTM baseline).
    pub fn air() -> Self {
        Self::default()
    }

    /// Index of the last medium (the one the traced ray ends in).
    pub fn last_mu(&self) -> Real {
        self.interfaces.last().map_or(1.0, |i| i.mu)
    }

    /// The ray in the last medium, or `None` when a surface is missed or light is totally reflected.
    #[inline]
    pub fn trace(&self, mut ray: Ray) -> Option<Ray> {
        let mut mu = 1.0;
        for iface in &self.interfaces {
            ray = refract_at(&iface.surface, &ray, mu / iface.mu)?;
            mu = iface.mu;
        }
        Some(ray)
    }

    /// Traces two rays in lockstep, interface by interface: the two dependency chains (square
    /// roots, divisions) interleave and the processor overlaps them, which makes a stereo pair
    /// much cheaper than two separate traces. `None` if either ray fails.
    #[inline]
    pub fn trace_pair(&self, mut a: Ray, mut b: Ray) -> Option<(Ray, Ray)> {
        let mut mu = 1.0;
        for iface in &self.interfaces {
            let ratio = mu / iface.mu;
            let ra = refract_at(&iface.surface, &a, ratio);
            let rb = refract_at(&iface.surface, &b, ratio);
            (a, b) = (ra?, rb?);
            mu = iface.mu;
        }
        Some((a, b))
    }

    /// Like [`trace`](Self::trace), recording every interface crossing.
    pub fn trace_path(&self, mut ray: Ray, path: &mut Vec<Vertex>) -> Option<Ray> {
        path.clear();
        let mut mu = 1.0;
        for iface in &self.interfaces {
            let hit = iface.surface.intersect(&ray)?;
            let dir = refract(&ray.dir, &hit.normal, mu / iface.mu)?;
            path.push(Vertex {
                point: hit.point,
                normal: hit.normal,
                dir_in: ray.dir,
                dir_out: dir,
                mu_in: mu,
                mu_out: iface.mu,
            });
            ray = Ray::new(hit.point, dir);
            mu = iface.mu;
        }
        Some(ray)
    }

    /// Traces a ray together with its first derivatives (forward-mode, analytic): intersection by
    /// implicit differentiation of f(P) = 0, the normal's derivative from the Hessian, then the
    /// derivative of Snell's law.
    pub fn trace_jet(&self, mut jet: RayJet) -> Option<RayJet> {
        let mut mu = 1.0;
        for iface in &self.interfaces {
            let hit: Hit = iface.surface.intersect(&jet.ray)?;
            let ratio = mu / iface.mu;
            let d = jet.ray.dir;
            let n = hit.normal;
            let t = hit.t;
            // dP = dO + t dd + d dt, with dt from n . dP = 0 (n is parallel to the gradient).
            let dn_dot = n.dot(&d);
            let base: Mat3x2 = jet.d_origin + jet.d_dir * t;
            let dt = -(n.transpose() * base) / dn_dot; // 1x2
            let dp: Mat3x2 = base + d * dt;
            let dn: Mat3x2 = iface.surface.normal_derivative(&hit) * dp;
            let c = dn_dot;
            let k = 1.0 - ratio * ratio * (1.0 - c * c);
            if k < 0.0 {
                return None;
            }
            let s = k.sqrt();
            let dc = n.transpose() * jet.d_dir + d.transpose() * dn; // 1x2
            let ds = dc * (ratio * ratio * c / s);
            let dir = ratio * d + (s - ratio * c) * n;
            let ddir: Mat3x2 = jet.d_dir * ratio + n * (ds - dc * ratio) + dn * (s - ratio * c);
            jet = RayJet {
                ray: Ray::new(hit.point, dir),
                d_origin: dp,
                d_dir: ddir,
            };
            mu = iface.mu;
        }
        Some(jet)
    }
}

/// Closest approach of two rays: the midpoint of the two closest points, the gap between them, and
/// the ray parameters. `None` for (near-)parallel rays or a point behind either ray's origin.
#[inline]
pub fn closest_approach(a: &Ray, b: &Ray) -> Option<(Vec3, Real)> {
    let w = a.origin - b.origin;
    let bb = a.dir.dot(&b.dir);
    let d = a.dir.dot(&w);
    let e = b.dir.dot(&w);
    let denom = a.dir.norm_squared() * b.dir.norm_squared() - bb * bb;
    if denom < super::math::PARALLEL_EPS {
        return None;
    }
    let ta = (bb * e - b.dir.norm_squared() * d) / denom;
    let tb = (a.dir.norm_squared() * e - bb * d) / denom;
    if ta <= 0.0 || tb <= 0.0 {
        return None;
    }
    let pa = a.at(ta);
    let pb = b.at(tb);
    Some(((pa + pb) * 0.5, (pa - pb).norm()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::math::{Iso3, Mat3, Rng};
    use crate::geometry::surface::{Patch, Primitive, Quadric};

    /// sin of the angle between a unit direction and a unit normal.
    fn sin_angle(d: &Vec3, n: &Vec3) -> Real {
        d.cross(n).norm()
    }

    #[test]
    fn snell_invariants_hold_for_random_rays() {
        let mut rng = Rng::new(11);
        for _ in 0..10_000 {
            let d = Vec3::new(
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
                rng.range(0.05, 1.0),
            )
            .normalize();
            let n = Vec3::new(rng.range(-0.3, 0.3), rng.range(-0.3, 0.3), 1.0).normalize();
            if d.dot(&n) <= 0.0 {
                continue;
            }
            let (m1, m2) = (rng.range(1.0, 1.7), rng.range(1.0, 1.7));
            match refract(&d, &n, m1 / m2) {
                Some(r) => {
                    assert!((r.norm() - 1.0).abs() < 1e-12, "unit length");
                    let lhs = m1 * sin_angle(&d, &n);
                    let rhs = m2 * sin_angle(&r, &n);
                    assert!((lhs - rhs).abs() < 1e-12, "Snell: {lhs} vs {rhs}");
                    // Coplanar: r lies in the plane spanned by d and n.
                    assert!(r.dot(&d.cross(&n)).abs() < 1e-12, "coplanar");
                    assert!(r.dot(&n) > 0.0, "transmitted, not reflected");
                    // Reversible: going back out restores the incident direction.
                    let back = refract(&-r, &-n, m2 / m1).unwrap();
                    assert!((back + d).norm() < 1e-11, "reversible");
                }
                None => assert!(m1 > m2 && m1 * sin_angle(&d, &n) > m2 * (1.0 - 1e-12)),
            }
        }
    }

    #[test]
    fn closest_approach_of_crossing_rays() {
        let a = Ray::new(Vec3::zeros(), Vec3::new(0.0, 0.0, 1.0));
        let b = Ray::new(
            Vec3::new(10.0, 1.0, 0.0),
            Vec3::new(-10.0, 0.0, 20.0).normalize(),
        );
        let (p, gap) = closest_approach(&a, &b).unwrap();
        assert!((p - Vec3::new(0.0, 0.5, 20.0)).norm() < 1e-12);
        assert!((gap - 1.0).abs() < 1e-12);
        let c = Ray::new(Vec3::new(1.0, 0.0, 0.0), Vec3::z());
        assert!(closest_approach(&a, &c).is_none(), "parallel rays");
    }

    #[test]
    fn jet_matches_finite_differences_through_curved_and_flat_layers() {
        let stack = LayerStack::new(vec![
            Interface {
                surface: Surface::new(
                    Iso3::translation(0.3, -0.2, 14.0),
                    vec![Patch::new(Primitive::Quadric(Quadric::ellipsoid(
                        11.0, 9.0, 10.0,
                    )))],
                ),
                mu: 1.49,
            },
            Interface {
                surface: Surface::new(
                    Iso3::translation(0.3, -0.2, 14.0),
                    vec![Patch::new(Primitive::Sphere {
                        center: Vec3::zeros(),
                        radius: 12.0,
                    })],
                ),
                mu: 1.41,
            },
        ]);
        let dir_of = |x: Real, y: Real| Vec3::new(x, y, 1.0).normalize();
        let (x, y) = (0.21, -0.17);
        let c = Vec3::new(x, y, 1.0);
        let d = c.normalize();
        let proj = (Mat3::identity() - d * d.transpose()) / c.norm();
        let jin = RayJet {
            ray: Ray::new(Vec3::zeros(), d),
            d_origin: Mat3x2::zeros(),
            d_dir: proj.fixed_columns::<2>(0).into_owned(),
        };
        let jet = stack.trace_jet(jin).unwrap();
        let h = 1e-6;
        for (k, (dx, dy)) in [(h, 0.0), (0.0, h)].into_iter().enumerate() {
            let p = stack
                .trace(Ray::new(Vec3::zeros(), dir_of(x + dx, y + dy)))
                .unwrap();
            let m = stack
                .trace(Ray::new(Vec3::zeros(), dir_of(x - dx, y - dy)))
                .unwrap();
            let fd_o = (p.origin - m.origin) / (2.0 * h);
            let fd_d = (p.dir - m.dir) / (2.0 * h);
            assert!((jet.d_origin.column(k) - fd_o).norm() < 1e-5 * fd_o.norm().max(1.0));
            assert!((jet.d_dir.column(k) - fd_d).norm() < 1e-6 * fd_d.norm().max(1.0));
        }
    }
}
