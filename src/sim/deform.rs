//! Gel deformation under an indenter, and rays against the deformed surface.
//!
//! An indenter (a sphere, or a flat-ended cylinder with a rounded edge) presses the contact surface
//! at a material point C, along the inward normal -n, to a depth `depth`. In C's tangent frame the
//! surface point at tangential distance r from the indenter axis is displaced inward by w(r):
//!
//! - inside the contact (r <= a) the surface conforms to the indenter:
//!   `w = depth - h(r) - (rho - sqrt(rho^2 - r^2))`, with h the indenter's height profile above its
//!   lowest point and rho the rest surface's radius of curvature at C (infinite for flat gels);
//! - outside, Hertz's surface profile of a sphere on a half-space,
//!   `w = w(a) H(r / a) W(r)`, `H(s) = (2/pi) ((2 - s^2) asin(1/s) + sqrt(s^2 - 1))`, times a smooth
//!   window W that is 1 with zero slope at r = a and 0 with zero slope at a support radius, so the
//!   field is C1 and vanishes exactly beyond the support;
//! - the contact radius a is where the two join with equal slope: `a h_eff'(a) = 2 (depth - h_eff(a))`
//!   (for a sphere on a flat gel this is Hertz's a = sqrt(R depth)).
//!
//! Material also moves tangentially: radially inward by `kappa w(r) r / sqrt(r^2 + a^2)` (a Poisson
//! effect), and with the indenter when it slides while pressed (shear): the contact region sticks
//! and moves by the slide, the motion decaying outside with the same profile. The normal profile is
//! evaluated at a point's moved tangential position, around the moved indenter axis, so the contact
//! region conforms to the indenter exactly.

use super::sensor::{tangent_basis, RestShape};
use super::SimError;
use crate::geometry::math::{Mat3, Ray, Real, Vec3};
use serde::{Deserialize, Serialize};

/// Inward radial (Poisson) motion as a fraction of the normal displacement.
const KAPPA: Real = 0.15;

/// The shape of an indenter.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Indenter {
    Sphere {
        radius: Real,
    },
    /// A flat-ended cylinder: face radius and edge fillet radius.
    Flat {
        radius: Real,
        fillet: Real,
    },
}

impl Indenter {
    pub fn name(&self) -> &'static str {
        match self {
            Indenter::Sphere { .. } => "sphere",
            Indenter::Flat { .. } => "flat",
        }
    }

    pub fn size(&self) -> Real {
        match self {
            Indenter::Sphere { radius } | Indenter::Flat { radius, .. } => *radius,
        }
    }

    /// Height of the indenter surface above its lowest point at distance r from its axis, and
    /// its slope; `None` beyond its profile.
    fn profile(&self, r: Real) -> Option<(Real, Real)> {
        match *self {
            Indenter::Sphere { radius } => (r < radius).then(|| {
                let c = (radius * radius - r * r).sqrt();
                (radius - c, r / c)
            }),
            Indenter::Flat { radius, fillet } => {
                if r <= radius {
                    Some((0.0, 0.0))
                } else if r < radius + fillet {
                    let x = r - radius;
                    let c = (fillet * fillet - x * x).sqrt();
                    Some((fillet - c, x / c))
                } else {
                    None
                }
            }
        }
    }

    /// Where the profile ends.
    fn reach(&self) -> Real {
        match *self {
            Indenter::Sphere { radius } => radius,
            Indenter::Flat { radius, fillet } => radius + fillet,
        }
    }
}

/// Hertz's outer surface profile, normalised to 1 at s = 1 (slope -2 there).
fn hertz(s: Real) -> Real {
    let k = 2.0 / std::f64::consts::PI;
    if s > 50.0 {
        return k * (4.0 / (3.0 * s) + 2.0 / (15.0 * s * s * s));
    }
    k * ((2.0 - s * s) * (1.0 / s).asin() + (s * s - 1.0).max(0.0).sqrt())
}

/// One indenter pressing the gel.
#[derive(Clone, Debug, PartialEq)]
pub struct Indentation {
    pub indenter: Indenter,
    /// Contact point on the rest surface (material).
    pub contact: Vec3,
    /// Outward unit normal at the contact point.
    pub normal: Vec3,
    pub depth: Real,
    /// Tangential slide of the indenter (perpendicular to `normal`).
    pub shear: Vec3,
    /// Where the slid indenter's axis meets the rest surface.
    axis_point: Vec3,
    curvature_radius: Real,
    contact_radius: Real,
    w_contact: Real,
    support: Real,
}

impl Indentation {
    /// An indentation at the rest-surface point nearest `at`, `depth` mm deep, slid by `shear`
    /// (its tangential part is used; it is limited to 0.4 of the contact radius so the surface
    /// does not fold).
    pub fn new(
        shape: &RestShape,
        indenter: Indenter,
        at: Vec3,
        depth: Real,
        shear: Vec3,
    ) -> Result<Self, SimError> {
        if !shape.can_deform() {
            return Err(SimError::Unsupported(
                "this contact surface shape cannot be pressed (only planes, spheres and ellipsoids)"
                    .into(),
            ));
        }
        if !(depth >= 0.0 && depth.is_finite()) {
            return Err(SimError::Unsupported(format!(
                "indentation depth {depth} must be non-negative"
            )));
        }
        let contact = shape.retract(&at);
        let normal = shape.normal(&contact);
        let rho = shape.curvature_radius(&contact);
        let sag = |r: Real| {
            if rho.is_finite() {
                let c = (rho * rho - r * r).max(0.0).sqrt();
                (rho - c, r / c.max(1e-9))
            } else {
                (0.0, 0.0)
            }
        };
        let h_eff = |r: Real| -> (Real, Real) {
            let (h, dh) = indenter
                .profile(r)
                .unwrap_or((Real::INFINITY, Real::INFINITY));
            let (s, ds) = sag(r);
            (h + s, dh + ds)
        };
        // Contact radius: a h_eff'(a) = 2 (depth - h_eff(a)), by bisection (the left side minus
        // the right side increases with a).
        let (mut lo, mut hi) = (0.0, indenter.reach().min(0.999 * rho));
        if depth > 0.0 {
            for _ in 0..100 {
                let mid = 0.5 * (lo + hi);
                let (h, dh) = h_eff(mid);
                if mid * dh - 2.0 * (depth - h) > 0.0 {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
        }
        let a = if depth > 0.0 { 0.5 * (lo + hi) } else { 0.0 };
        let w_contact = if depth > 0.0 {
            (depth - h_eff(a).0).max(0.0)
        } else {
            0.0
        };
        let t = shear - normal * normal.dot(&shear);
        let max_shear = 0.4 * a;
        let shear = if t.norm() > max_shear {
            t * (max_shear / t.norm())
        } else {
            t
        };
        let axis_point = shape.retract(&(contact + shear));
        let support = a + 1.0 + 1.5 * a + depth;
        Ok(Self {
            indenter,
            contact,
            normal,
            depth,
            shear,
            axis_point,
            curvature_radius: rho,
            contact_radius: a,
            w_contact,
            support,
        })
    }

    pub fn contact_radius(&self) -> Real {
        self.contact_radius
    }

    /// Inward displacement at distance r from the (moved) indenter axis.
    fn w(&self, r: Real) -> Real {
        let a = self.contact_radius;
        if self.depth <= 0.0 || r >= self.support {
            return 0.0;
        }
        if r <= a {
            let h = self.indenter.profile(r).map_or(0.0, |p| p.0);
            let s = if self.curvature_radius.is_finite() {
                let rho = self.curvature_radius;
                rho - (rho * rho - r * r).max(0.0).sqrt()
            } else {
                0.0
            };
            return self.depth - h - s;
        }
        self.w_contact * hertz(r / a) * window((r - a) / (self.support - a))
    }

    /// Tangential decay of the shear (1 in the contact region).
    fn stick(&self, r: Real) -> Real {
        let a = self.contact_radius;
        if r <= a {
            1.0
        } else if r >= self.support {
            0.0
        } else {
            hertz(r / a) * window((r - a) / (self.support - a))
        }
    }

    /// A ball that holds every displaced point and every point that moves: rays that stay out of
    /// it see the rest surface.
    pub fn influence(&self) -> (Vec3, Real) {
        (
            self.contact,
            self.support + self.shear.norm() + self.depth + 0.05,
        )
    }

    /// The deformed position of a material point on the rest surface.
    pub fn displace(&self, shape: &RestShape, x: &Vec3) -> Vec3 {
        let n = self.normal;
        let q = x - self.contact;
        let rv = q - n * n.dot(&q);
        let r = rv.norm();
        if r >= self.support || self.depth <= 0.0 {
            return *x;
        }
        let a = self.contact_radius;
        let w0 = self.w(r);
        let radial = if r > 1e-12 {
            rv * (-KAPPA * w0 / (r * r + a * a).sqrt())
        } else {
            Vec3::zeros()
        };
        let moved = x + radial + self.shear * self.stick(r);
        let y = if radial.norm_squared() + self.shear.norm_squared() > 0.0 {
            shape.retract(&moved)
        } else {
            *x
        };
        let qa = y - self.axis_point;
        let r2 = (qa - n * n.dot(&qa)).norm();
        y - n * self.w(r2)
    }
}

/// 1 with zero slope at 0, 0 with zero slope at 1.
fn window(s: Real) -> Real {
    if s >= 1.0 {
        0.0
    } else if s <= 0.0 {
        1.0
    } else {
        let u = 1.0 - s * s;
        u * u
    }
}

/// A ray's hit on the deformed surface.
#[derive(Clone, Copy, Debug)]
pub struct DeformedHit {
    /// The material (rest) point seen.
    pub material: Vec3,
    /// Where it is now.
    pub point: Vec3,
    /// Unit normal of the deformed surface, outward.
    pub normal: Vec3,
}

/// Distance of a point from a segment.
pub fn segment_distance(a: &Vec3, b: &Vec3, p: &Vec3) -> Real {
    let ab = b - a;
    let l2 = ab.norm_squared();
    let t = if l2 > 0.0 {
        ((p - a).dot(&ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (a + ab * t - p).norm()
}

/// True if a ray's gel segment (origin to its rest hit at `t_rest`) can meet the deformed part.
#[inline]
pub fn affected(ind: &Indentation, ray: &Ray, t_rest: Real) -> bool {
    let (c, r) = ind.influence();
    segment_distance(&ray.origin, &ray.at(t_rest), &c) < r
}

/// The first hit of a ray on the deformed surface, by Newton's method on (two surface coordinates
/// around the current material point, ray parameter), started at the rest hit.
pub fn intersect_deformed(
    shape: &RestShape,
    ind: &Indentation,
    ray: &Ray,
    rest_material: Vec3,
    rest_t: Real,
) -> Option<DeformedHit> {
    let mut x = rest_material;
    let mut t = rest_t;
    let h = 1e-6;
    for _ in 0..30 {
        let n = shape.normal(&x);
        let (e1, e2) = tangent_basis(&n);
        let p = ind.displace(shape, &x);
        let pa = ind.displace(shape, &shape.retract(&(x + e1 * h)));
        let pb = ind.displace(shape, &shape.retract(&(x + e2 * h)));
        let ja = (pa - p) / h;
        let jb = (pb - p) / h;
        let f = p - ray.at(t);
        let j = Mat3::from_columns(&[ja, jb, -ray.dir]);
        let step = j.try_inverse()? * f;
        x = shape.retract(&(x - e1 * step.x - e2 * step.y));
        t -= step.z;
        if step.amax() < 1e-10 {
            let mut normal = ja.cross(&jb);
            let nn = normal.norm();
            if nn == 0.0 || !nn.is_finite() {
                return None;
            }
            normal /= nn;
            if normal.dot(&n) < 0.0 {
                normal = -normal;
            }
            return (t > 0.0).then(|| DeformedHit {
                material: x,
                point: ind.displace(shape, &x),
                normal,
            });
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat() -> RestShape {
        RestShape::Plane {
            origin: Vec3::new(0.0, 0.0, 20.0),
            normal: Vec3::z(),
        }
    }

    #[test]
    fn sphere_on_flat_gel_follows_hertz_contact_radius_and_conforms() {
        let ind = Indentation::new(
            &flat(),
            Indenter::Sphere { radius: 5.0 },
            Vec3::new(0.0, 0.0, 20.0),
            0.5,
            Vec3::zeros(),
        )
        .unwrap();
        // a^2 ~ R d for a shallow press (the exact sphere makes it slightly smaller).
        let a = ind.contact_radius();
        assert!((a - (5.0f64 * 0.5).sqrt()).abs() < 0.05, "a = {a}");
        // Inside the contact the deformed surface lies on the indenter sphere.
        let centre = Vec3::new(0.0, 0.0, 20.0 - 0.5 + 5.0);
        for r in [0.0, 0.3 * a, 0.6 * a, 0.95 * a] {
            let p = ind.displace(&flat(), &Vec3::new(r, 0.0, 20.0));
            assert!(((p - centre).norm() - 5.0).abs() < 1e-9, "r = {r}");
        }
        // Continuous, decaying, zero beyond the support.
        let w = |r: Real| 20.0 - ind.displace(&flat(), &Vec3::new(r, 0.0, 20.0)).z;
        let mut prev = w(0.0);
        for k in 1..400 {
            let cur = w(k as Real * 0.03);
            assert!(cur <= prev + 1e-9 && (cur - prev).abs() < 0.05);
            prev = cur;
        }
        assert_eq!(w(ind.influence().1), 0.0);
    }

    #[test]
    fn deformed_hit_lies_on_the_ray_and_the_surface() {
        let shape = flat();
        let ind = Indentation::new(
            &shape,
            Indenter::Flat {
                radius: 1.5,
                fillet: 0.5,
            },
            Vec3::new(0.5, 0.0, 20.0),
            1.0,
            Vec3::new(0.3, 0.1, 0.0),
        )
        .unwrap();
        for k in 0..50 {
            let x = -3.0 + 0.12 * k as Real;
            let ray = Ray::new(
                Vec3::new(x, 0.2, 10.0),
                Vec3::new(0.05, 0.02, 1.0).normalize(),
            );
            let rest = shape.intersect(&ray).unwrap();
            let hit = intersect_deformed(&shape, &ind, &ray, rest.point, rest.t).unwrap();
            let on_ray = segment_distance(&ray.origin, &ray.at(100.0), &hit.point);
            assert!(on_ray < 1e-8, "off the ray by {on_ray}");
            assert!((ind.displace(&shape, &hit.material) - hit.point).norm() < 1e-12);
        }
    }
}
