//! The "true" sensor the simulator renders: the configuration's cameras and design at some true
//! geometry values, optionally with small low-order deviations of the curved shells from their
//! design shape (which the calibrated model cannot represent), traced exactly.
//!
//! Without deviations every ray goes through [`StereoModel::back_project`] and every ground-truth
//! projection through [`StereoModel::project`], the same code the reconstruction uses. With
//! deviations the simulator traces its own layer stack: the design quadric's hit refined by Newton's
//! method onto the deviated shape `r = rho_design(w) + delta(w)` (`w` the unit direction from the
//! dome's centre, `delta` a sum of real spherical harmonics of degree 2 and 3), and projects by
//! Gauss-Newton on that tracer.

use super::SimError;
use crate::config::SensorConfig;
use crate::geometry::math::{Iso3, Mat3, Ray, Real, Rng, Vec2, Vec3, T_MIN};
use crate::geometry::surface::Surface;
use crate::geometry::trace::refract;
use crate::geometry::{Side, StereoModel};
use crate::sensor::shape::ShapeSpec;
use crate::sensor::{Marker, Values};
use nalgebra::Translation3;
use serde::{Deserialize, Serialize};

/// Number of spherical-harmonic terms of a deviation (degrees 2 and 3).
pub const DEVIATION_TERMS: usize = 12;

/// Real spherical harmonics of degrees 2 and 3 at a unit vector, scaled to mean square 1 over the
/// sphere (so coefficients of standard deviation `sigma / sqrt(12)` give an RMS deviation sigma).
fn harmonics(w: &Vec3) -> [Real; DEVIATION_TERMS] {
    let (x, y, z) = (w.x, w.y, w.z);
    let pi = std::f64::consts::PI;
    let s = (4.0 * pi).sqrt();
    let c2a = 0.5 * (15.0 / pi).sqrt();
    let c20 = 0.25 * (5.0 / pi).sqrt();
    let c22 = 0.25 * (15.0 / pi).sqrt();
    let c33 = 0.25 * (35.0 / (2.0 * pi)).sqrt();
    let c32 = 0.5 * (105.0 / pi).sqrt();
    let c31 = 0.25 * (21.0 / (2.0 * pi)).sqrt();
    let c30 = 0.25 * (7.0 / pi).sqrt();
    let c32b = 0.25 * (105.0 / pi).sqrt();
    [
        s * c2a * x * y,
        s * c2a * y * z,
        s * c20 * (3.0 * z * z - 1.0),
        s * c2a * x * z,
        s * c22 * (x * x - y * y),
        s * c33 * (3.0 * x * x - y * y) * y,
        s * c32 * x * y * z,
        s * c31 * y * (5.0 * z * z - 1.0),
        s * c30 * (5.0 * z * z * z - 3.0 * z),
        s * c31 * x * (5.0 * z * z - 1.0),
        s * c32b * (x * x - y * y) * z,
        s * c33 * (x * x - 3.0 * y * y) * x,
    ]
}

/// A low-order radial deviation of a dome from its design shape (mm).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Deviation {
    pub coefficients: [Real; DEVIATION_TERMS],
}

impl Deviation {
    /// Random coefficients with an RMS deviation of `rms` mm over the sphere.
    pub fn random(rng: &mut Rng, rms: Real) -> Self {
        let k = rms / (DEVIATION_TERMS as Real).sqrt();
        Self {
            coefficients: std::array::from_fn(|_| k * rng.normal()),
        }
    }

    /// delta(w) for a unit direction in the dome's frame.
    pub fn at(&self, w: &Vec3) -> Real {
        harmonics(w)
            .iter()
            .zip(&self.coefficients)
            .map(|(h, c)| h * c)
            .sum()
    }

    /// Gradient of the polynomial extension of delta (central differences: only the tangential
    /// part is used, and the polynomials are cubic, so h = 1e-5 is exact to ~1e-10).
    fn grad(&self, w: &Vec3) -> Vec3 {
        let h = 1e-5;
        Vec3::from_fn(|i, _| {
            let mut a = *w;
            let mut b = *w;
            a[i] += h;
            b[i] -= h;
            (self.at(&a) - self.at(&b)) / (2.0 * h)
        })
    }
}

/// The design shape of a dome about its centre.
#[derive(Clone, Copy, Debug, PartialEq)]
enum DomeKind {
    Sphere(Real),
    /// Semi-axes along the dome frame's x, y, z.
    Ellipsoid([Real; 3]),
}

/// A sphere or ellipsoid (a shell face or the gel's outer surface) with an optional deviation.
#[derive(Clone, Debug, PartialEq)]
pub struct Dome {
    /// Dome frame (axes of {S}, origin at the shape's centre) to the left camera frame.
    pose: Iso3,
    kind: DomeKind,
    deviation: Option<Deviation>,
    /// The design surface (clipped as the configuration says), for the starting hit.
    surface: Surface,
}

impl Dome {
    fn from_spec(
        spec: &ShapeSpec,
        s_pose: &Iso3,
        values: &Values,
        surface: Surface,
    ) -> Result<Option<Self>, SimError> {
        let (kind, center) = match spec {
            ShapeSpec::Sphere { radius, center, .. } => {
                (DomeKind::Sphere(radius.resolve(values)?), center)
            }
            ShapeSpec::Ellipsoid {
                semi_axes, center, ..
            } => (
                DomeKind::Ellipsoid([
                    semi_axes[0].resolve(values)?,
                    semi_axes[1].resolve(values)?,
                    semi_axes[2].resolve(values)?,
                ]),
                center,
            ),
            _ => return Ok(None),
        };
        let pose = s_pose * Translation3::from(Vec3::from(*center));
        Ok(Some(Self {
            pose,
            kind,
            deviation: None,
            surface,
        }))
    }

    /// Centre of the dome in the camera frame.
    pub fn center(&self) -> Vec3 {
        self.pose.translation.vector
    }

    fn rot(&self) -> Mat3 {
        *self.pose.rotation.to_rotation_matrix().matrix()
    }

    /// Radius of the design shape and its gradient in direction space.
    fn rho0(&self, w: &Vec3) -> (Real, Vec3) {
        match self.kind {
            DomeKind::Sphere(r) => (r, Vec3::zeros()),
            DomeKind::Ellipsoid([a, b, c]) => {
                let aw = Vec3::new(w.x / (a * a), w.y / (b * b), w.z / (c * c));
                let q = w.dot(&aw);
                let rho = 1.0 / q.sqrt();
                (rho, -aw * (rho / q))
            }
        }
    }

    /// Radius of the (deviated) surface along a unit local direction.
    fn rho(&self, w: &Vec3) -> Real {
        self.rho0(w).0 + self.deviation.as_ref().map_or(0.0, |d| d.at(w))
    }

    /// g(p) = |p| - rho(p / |p|) in the dome frame, and its gradient.
    fn implicit(&self, pl: &Vec3) -> (Real, Vec3) {
        let r = pl.norm();
        let w = pl / r;
        let (rho0, g0) = self.rho0(&w);
        let (dv, gd) = match &self.deviation {
            Some(d) => (d.at(&w), d.grad(&w)),
            None => (0.0, Vec3::zeros()),
        };
        let gw = g0 + gd;
        let tang = (gw - w * w.dot(&gw)) / r;
        (r - rho0 - dv, w - tang)
    }

    /// The point of the surface radially above or below a camera-frame point.
    pub fn retract(&self, p: &Vec3) -> Vec3 {
        let pl = self.pose.inverse_transform_point(&(*p).into()).coords;
        let n = pl.norm();
        let w = if n > 0.0 { pl / n } else { Vec3::z() };
        self.pose.transform_point(&(w * self.rho(&w)).into()).coords
    }

    /// Outward unit normal at a camera-frame point on (or near) the surface.
    pub fn normal(&self, p: &Vec3) -> Vec3 {
        let pl = self.pose.inverse_transform_point(&(*p).into()).coords;
        (self.rot() * self.implicit(&pl).1).normalize()
    }

    /// First hit of a ray: the design surface's, refined onto the deviated shape.
    pub fn intersect(&self, ray: &Ray) -> Option<(Real, Vec3)> {
        let hit = self.surface.intersect(ray)?;
        if self.deviation.is_none() {
            return Some((hit.t, hit.point));
        }
        let ol = self.pose.inverse_transform_point(&ray.origin.into()).coords;
        let dl = self.pose.inverse_transform_vector(&ray.dir);
        let mut t = hit.t;
        for _ in 0..30 {
            let (g, grad) = self.implicit(&(ol + dl * t));
            let dg = grad.dot(&dl);
            if dg.abs() < 1e-12 {
                return None;
            }
            let step = g / dg;
            t -= step;
            if step.abs() < 1e-12 {
                return (t > T_MIN).then(|| (t, ray.at(t)));
            }
        }
        None
    }
}

/// The undeformed outer gel surface.
#[derive(Clone, Debug, PartialEq)]
pub enum RestShape {
    /// A plane through `origin` with outward unit `normal` (away from the cameras).
    Plane {
        origin: Vec3,
        normal: Vec3,
    },
    Dome(Dome),
    /// Any other shape: renders at rest, cannot be pressed.
    Other(Surface),
}

/// Where a ray meets the rest surface.
#[derive(Clone, Copy, Debug)]
pub struct RestHit {
    pub t: Real,
    pub point: Vec3,
}

impl RestShape {
    pub fn intersect(&self, ray: &Ray) -> Option<RestHit> {
        match self {
            RestShape::Plane { origin, normal } => {
                let dn = normal.dot(&ray.dir);
                if dn.abs() < 1e-12 {
                    return None;
                }
                let t = normal.dot(&(origin - ray.origin)) / dn;
                (t > T_MIN).then(|| RestHit {
                    t,
                    point: ray.at(t),
                })
            }
            RestShape::Dome(d) => d.intersect(ray).map(|(t, point)| RestHit { t, point }),
            RestShape::Other(s) => s.intersect(ray).map(|h| RestHit {
                t: h.t,
                point: h.point,
            }),
        }
    }

    /// True if points can be moved onto the surface and normals taken (planes and domes).
    pub fn can_deform(&self) -> bool {
        !matches!(self, RestShape::Other(_))
    }

    /// The surface point below or above `p` (along the normal for planes, radially for domes).
    pub fn retract(&self, p: &Vec3) -> Vec3 {
        match self {
            RestShape::Plane { origin, normal } => p - normal * normal.dot(&(p - origin)),
            RestShape::Dome(d) => d.retract(p),
            RestShape::Other(_) => *p,
        }
    }

    /// Outward unit normal at a surface point.
    pub fn normal(&self, p: &Vec3) -> Vec3 {
        match self {
            RestShape::Plane { normal, .. } => *normal,
            RestShape::Dome(d) => d.normal(p),
            RestShape::Other(_) => -Vec3::z(),
        }
    }

    /// Radius of curvature at a surface point (mean of two orthogonal sections; infinite for
    /// planes), from the sag of the surface 1 mm away.
    pub fn curvature_radius(&self, p: &Vec3) -> Real {
        match self {
            RestShape::Plane { .. } | RestShape::Other(_) => Real::INFINITY,
            RestShape::Dome(_) => {
                let n = self.normal(p);
                let (e1, e2) = tangent_basis(&n);
                let eps = 1.0;
                let sag = |e: Vec3| -(self.retract(&(p + e * eps)) - p).dot(&n);
                let s = 0.5 * (sag(e1) + sag(e2));
                if s > 1e-12 {
                    eps * eps / (2.0 * s)
                } else {
                    Real::INFINITY
                }
            }
        }
    }
}

/// An orthonormal pair spanning the plane perpendicular to a unit vector.
pub fn tangent_basis(n: &Vec3) -> (Vec3, Vec3) {
    let a = if n.x.abs() < 0.9 {
        Vec3::x()
    } else {
        Vec3::y()
    };
    let e1 = (a - n * n.dot(&a)).normalize();
    (e1, n.cross(&e1))
}

/// A refracting interface of the true sensor.
#[derive(Clone, Debug)]
struct SimInterface {
    surface: Surface,
    dome: Option<Dome>,
    mu: Real,
}

/// The true sensor of a simulation run.
#[derive(Clone, Debug)]
pub struct SimSensor {
    pub config: SensorConfig,
    /// The true geometry values.
    pub values: Values,
    /// The design model at the true values (exact when there are no deviations).
    pub model: StereoModel,
    /// RMS shell deviation used (0 for none).
    pub deviation_rms: Real,
    interfaces: Vec<SimInterface>,
    deviated: bool,
    /// The rest contact surface.
    pub contact: RestShape,
    /// Markers at rest on the true contact surface (left camera frame).
    pub markers: Vec<Marker>,
    /// Pose of {S} at the true values.
    pub s_pose: Iso3,
    /// Squared undistorted and distorted normalised radii where each camera's radial distortion
    /// folds over.
    fold2: [[Real; 2]; 2],
}

/// The undistorted radius at which r (1 + k1 r^2 + k2 r^4 + k3 r^6) stops increasing (a little
/// inside it) and the distorted radius there, squared; infinite if it never does within r = 3.
fn fold_radius2(cam: &crate::geometry::Camera) -> [Real; 2] {
    let d = cam.distortion;
    let slope = |r: Real| {
        let r2 = r * r;
        1.0 + 3.0 * d.k1 * r2 + 5.0 * d.k2 * r2 * r2 + 7.0 * d.k3 * r2 * r2 * r2
    };
    let mut r = 0.0;
    while r < 3.0 {
        if slope(r + 1e-3) <= 0.0 {
            let f = 0.98 * r;
            let f2 = f * f;
            let rd = f * (1.0 + f2 * (d.k1 + f2 * (d.k2 + f2 * d.k3)));
            return [f2, rd * rd];
        }
        r += 1e-3;
    }
    [Real::INFINITY; 2]
}

impl SimSensor {
    /// The sensor at `values`. With `deviation_rms > 0`, every spherical or ellipsoidal surface
    /// (shell faces and the contact surface) gets its own random deviation of that RMS (mm).
    pub fn new(
        config: &SensorConfig,
        values: &Values,
        deviation_rms: Real,
        rng: &mut Rng,
    ) -> Result<Self, SimError> {
        let model = config.model_at(values)?;
        let s_pose = config.s_pose_at(values)?;
        let deviated = deviation_rms > 0.0;
        let mut interfaces = Vec::new();
        for (spec, iface) in config.design.surfaces.iter().zip(&model.stack.interfaces) {
            let mut dome = Dome::from_spec(&spec.shape, &s_pose, values, iface.surface.clone())?;
            if deviated {
                if let Some(d) = dome.as_mut() {
                    d.deviation = Some(Deviation::random(rng, deviation_rms));
                }
            }
            interfaces.push(SimInterface {
                surface: iface.surface.clone(),
                dome,
                mu: iface.mu,
            });
        }
        let contact_surface = config.contact_at(values)?;
        let contact = match &config.design.contact {
            ShapeSpec::Plane { offset, aperture } if aperture.is_none() => {
                let normal = s_pose.rotation * Vec3::z();
                let origin = s_pose
                    .transform_point(&Vec3::new(0.0, 0.0, offset.resolve(values)?).into())
                    .coords;
                RestShape::Plane { origin, normal }
            }
            spec => match Dome::from_spec(spec, &s_pose, values, contact_surface.clone())? {
                Some(mut d) => {
                    if deviated {
                        d.deviation = Some(Deviation::random(rng, deviation_rms));
                    }
                    RestShape::Dome(d)
                }
                None => RestShape::Other(contact_surface),
            },
        };
        let markers = config
            .markers_at(values)?
            .into_iter()
            .map(|m| Marker {
                id: m.id,
                position: contact.retract(&m.position),
            })
            .collect();
        Ok(Self {
            config: config.clone(),
            values: values.clone(),
            deviation_rms: if deviated { deviation_rms } else { 0.0 },
            interfaces,
            deviated,
            contact,
            markers,
            s_pose,
            fold2: [
                fold_radius2(model.camera(Side::Left)),
                fold_radius2(model.camera(Side::Right)),
            ],
            model,
        })
    }

    /// True if the shells deviate from the design (the model cannot represent this sensor).
    pub fn is_deviated(&self) -> bool {
        self.deviated
    }

    /// The deviation coefficients per refracting surface and of the contact surface (for the
    /// manifest).
    pub fn deviations(&self) -> (Vec<Option<Deviation>>, Option<Deviation>) {
        let faces = self
            .interfaces
            .iter()
            .map(|i| i.dome.as_ref().and_then(|d| d.deviation.clone()))
            .collect();
        let contact = match &self.contact {
            RestShape::Dome(d) => d.deviation.clone(),
            _ => None,
        };
        (faces, contact)
    }

    /// The camera's ray in air, in the left frame, for undistorted normalised coordinates.
    pub fn air_ray(&self, side: Side, n: Vec2) -> Ray {
        let d = Vec3::new(n.x, n.y, 1.0).normalize();
        let rig = self.model.rig();
        match side {
            Side::Left => Ray::new(Vec3::zeros(), d),
            Side::Right => Ray::new(rig.translation, rig.rotation * d),
        }
    }

    /// Undistorted normalised coordinates of a raw pixel, `None` beyond the radius at which the
    /// lens polynomial folds over (where a real lens's field ends; without this limit, pixels
    /// out there scatter onto spurious far roots).
    #[inline]
    pub fn undistort(&self, side: Side, u: Real, v: Real) -> Option<Vec2> {
        let cam = self.model.camera(side);
        let (xd, yd) = ((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy);
        let [ru2, rd2] = self.fold2[side as usize];
        if xd * xd + yd * yd > rd2 {
            return None;
        }
        let n = self.model.undistort(side, u, v)?;
        (n.norm_squared() < ru2).then_some(n)
    }

    /// The ray in the gel for a raw pixel, or `None` if it does not get through.
    #[inline]
    pub fn gel_ray(&self, side: Side, u: Real, v: Real) -> Option<Ray> {
        let n = self.undistort(side, u, v)?;
        if !self.deviated {
            return self.model.back_project_undistorted(side, n);
        }
        self.trace(self.air_ray(side, n))
    }

    /// Traces an air ray through the true layers.
    pub fn trace(&self, mut ray: Ray) -> Option<Ray> {
        if !self.deviated {
            return self.model.stack.trace(ray);
        }
        let mut mu = 1.0;
        for iface in &self.interfaces {
            let (point, mut normal) = match &iface.dome {
                Some(d) if d.deviation.is_some() => {
                    let (_, p) = d.intersect(&ray)?;
                    (p, d.normal(&p))
                }
                _ => {
                    let h = iface.surface.intersect(&ray)?;
                    (h.point, h.normal)
                }
            };
            if normal.dot(&ray.dir) < 0.0 {
                normal = -normal;
            }
            let dir = refract(&ray.dir, &normal, mu / iface.mu)?;
            ray = Ray::new(point, dir);
            mu = iface.mu;
        }
        Some(ray)
    }

    /// The exact raw pixel at which a camera sees a point in the gel; `None` if not visible.
    pub fn project(&self, side: Side, x: &Vec3) -> Option<Vec2> {
        if !self.deviated {
            return self.model.project(side, x);
        }
        let mut n = self.model.project_normalised(side, x)?;
        // Gauss-Newton on the normalised coordinates, minimising the point's distance from the
        // traced ray, with a central-difference Jacobian.
        let resid = |n: Vec2| -> Option<Vec3> {
            let r = self.trace(self.air_ray(side, n))?;
            let w = x - r.origin;
            (r.dir.dot(&w) > 0.0).then(|| w - r.dir * r.dir.dot(&w))
        };
        let h = 1e-7;
        for _ in 0..30 {
            let e = resid(n)?;
            let cols: Vec<Vec3> = [Vec2::new(h, 0.0), Vec2::new(0.0, h)]
                .iter()
                .map(|dn| Some((resid(n + dn)? - resid(n - dn)?) / (2.0 * h)))
                .collect::<Option<_>>()?;
            let j = nalgebra::Matrix3x2::from_columns(&[cols[0], cols[1]]);
            let step = (j.transpose() * j).try_inverse()? * (j.transpose() * e);
            n -= step;
            if step.amax() < 1e-12 {
                let e = resid(n)?;
                if e.norm() > 1e-7 {
                    return None;
                }
                let px = self.model.camera(side).distort(n);
                return self.model.camera(side).contains(px).then_some(px);
            }
        }
        None
    }
}
