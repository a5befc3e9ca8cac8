//! Refracting surfaces: implicit shapes `f(p) = 0` in their own frame, clipped to the patch that
//! physically exists, and posed in the left camera frame.
//!
//! A shape answers one local question, "where does this ray first meet you, and what is your
//! gradient there"; the posed [`Surface`] transforms the ray in and the hit out. A hit is the
//! smallest root `t > T_MIN` whose point lies inside the patch's clips, which is how the physically
//! right branch is chosen: the lower half of a dome's sphere does not exist, so a camera below the
//! dome's base meets the upper half only. Shapes that are not one quadric (a fingertip shell of a
//! cylinder capped by a sphere) are several clipped patches of one surface.

use super::deviation::{Radial, ShellDeviation, WorldDeviation};
use super::lanes::{PairLanes, F2};
use super::math::{Iso3, Mat3, Ray, Real, Vec3, T_MIN};
use serde::{Deserialize, Serialize};

/// A quadric `p^T A p + 2 b.p + c = 0` (A symmetric).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quadric {
    pub a: Mat3,
    pub b: Vec3,
    pub c: Real,
}

impl Quadric {
    /// Axis-aligned ellipsoid centred at the origin with semi-axes (ax, ay, az).
    pub fn ellipsoid(ax: Real, ay: Real, az: Real) -> Self {
        Self {
            a: Mat3::from_diagonal(&Vec3::new(
                1.0 / (ax * ax),
                1.0 / (ay * ay),
                1.0 / (az * az),
            )),
            b: Vec3::zeros(),
            c: -1.0,
        }
    }

    /// Circular cylinder of the given radius about the local z axis.
    pub fn cylinder_z(radius: Real) -> Self {
        Self {
            a: Mat3::from_diagonal(&Vec3::new(1.0, 1.0, 0.0)),
            b: Vec3::zeros(),
            c: -radius * radius,
        }
    }

    /// From the ten coefficients of
    /// `axx x^2 + ayy y^2 + azz z^2 + 2 axy xy + 2 axz xz + 2 ayz yz + 2 bx x + 2 by y + 2 bz z + c`.
    pub fn from_coefficients(k: [Real; 10]) -> Self {
        let [axx, ayy, azz, axy, axz, ayz, bx, by, bz, c] = k;
        Self {
            a: Mat3::new(axx, axy, axz, axy, ayy, ayz, axz, ayz, azz),
            b: Vec3::new(bx, by, bz),
            c,
        }
    }

    #[inline]
    pub fn value(&self, p: &Vec3) -> Real {
        p.dot(&(self.a * p)) + 2.0 * self.b.dot(p) + self.c
    }
}

/// The implicit shape of one patch, in its local frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Primitive {
    /// The plane z = offset, normal +z.
    Plane { offset: Real },
    /// A sphere.
    Sphere { center: Vec3, radius: Real },
    /// Any quadric: ellipsoids, cylinders, cones, paraboloids.
    Quadric(Quadric),
}

impl Primitive {
    /// Gradient of f at a local point.
    #[inline]
    pub fn gradient(&self, p: &Vec3) -> Vec3 {
        match *self {
            Primitive::Plane { .. } => Vec3::z(),
            Primitive::Sphere { center, .. } => 2.0 * (p - center),
            Primitive::Quadric(q) => 2.0 * (q.a * p + q.b),
        }
    }

    /// Hessian of f (constant for all of these shapes).
    #[inline]
    pub fn hessian(&self) -> Mat3 {
        match *self {
            Primitive::Plane { .. } => Mat3::zeros(),
            Primitive::Sphere { .. } => 2.0 * Mat3::identity(),
            Primitive::Quadric(q) => 2.0 * q.a,
        }
    }

    /// Value of f at a local point.
    pub fn value(&self, p: &Vec3) -> Real {
        match *self {
            Primitive::Plane { offset } => p.z - offset,
            Primitive::Sphere { center, radius } => (p - center).norm_squared() - radius * radius,
            Primitive::Quadric(q) => q.value(p),
        }
    }
}

/// Roots of `a t^2 + 2 b t + c = 0`, ascending, computed without cancellation; NaN for none.
#[inline]
fn solve_quadratic(a: Real, b: Real, c: Real) -> [Real; 2] {
    let scale = a.abs().max(b.abs()).max(c.abs());
    if scale == 0.0 {
        return [Real::NAN; 2];
    }
    if a.abs() <= 1e-13 * scale {
        // Degenerate (ray along a ruling direction): one linear root.
        return if b.abs() > 0.0 {
            [-c / (2.0 * b), Real::NAN]
        } else {
            [Real::NAN; 2]
        };
    }
    let disc = b * b - a * c;
    if disc < 0.0 {
        return [Real::NAN; 2];
    }
    let q = -(b + b.signum() * disc.sqrt());
    let (t1, t2) = if q == 0.0 { (0.0, 0.0) } else { (q / a, c / q) };
    if t1 <= t2 {
        [t1, t2]
    } else {
        [t2, t1]
    }
}

/// Keeps the part of a primitive that exists.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Clip {
    /// Keep points with `normal . p <= offset` (local frame).
    HalfSpace { normal: Vec3, offset: Real },
    /// Keep points with `x^2 + y^2 <= radius^2` (a round aperture about the local z axis).
    MaxRadius { radius: Real },
}

/// One clipped primitive of a surface.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Patch {
    pub primitive: Primitive,
    #[serde(default)]
    pub clips: Vec<Clip>,
}

impl Patch {
    pub fn new(primitive: Primitive) -> Self {
        Self {
            primitive,
            clips: Vec::new(),
        }
    }
    pub fn clipped(mut self, clip: Clip) -> Self {
        self.clips.push(clip);
        self
    }
}

/// Where a ray meets a surface, in the left camera frame.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: Real,
    pub point: Vec3,
    /// Unit normal oriented along the ray's travel (`dot(dir, normal) > 0`).
    pub normal: Vec3,
    /// Length of the (unnormalised) gradient, for derivatives of the normal.
    pub grad_norm: Real,
    /// Which patch was hit.
    pub patch: usize,
    /// +1 if `normal` points along the gradient, -1 if against it.
    pub sign: Real,
}

/// A patch re-expressed in the left camera frame once, at construction, so that intersecting a ray
/// needs no change of frame (a quadric stays a quadric under a rigid motion).
#[derive(Clone, Debug, PartialEq)]
struct WorldPatch {
    prim: WorldPrim,
    clips: Vec<WorldClip>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum WorldPrim {
    /// `normal . p = offset`, unit normal along the local gradient.
    Plane {
        normal: Vec3,
        offset: Real,
    },
    Sphere {
        center: Vec3,
        radius: Real,
    },
    Quadric(Quadric),
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum WorldClip {
    /// Keep `normal . p <= offset`.
    HalfSpace { normal: Vec3, offset: Real },
    /// Keep points within `radius` of the line through `point` along `axis`.
    Cylinder { point: Vec3, axis: Vec3, r2: Real },
}

impl WorldPatch {
    fn from_local(p: &Patch, rot: &Mat3, t: &Vec3) -> Self {
        let prim = match p.primitive {
            Primitive::Plane { offset } => {
                let normal = rot.column(2).into_owned();
                WorldPrim::Plane {
                    normal,
                    offset: offset + normal.dot(t),
                }
            }
            Primitive::Sphere { center, radius } => WorldPrim::Sphere {
                center: rot * center + t,
                radius,
            },
            Primitive::Quadric(q) => {
                let a = rot * q.a * rot.transpose();
                let rb = rot * q.b;
                WorldPrim::Quadric(Quadric {
                    a,
                    b: rb - a * t,
                    c: t.dot(&(a * t)) - 2.0 * rb.dot(t) + q.c,
                })
            }
        };
        let clips = p
            .clips
            .iter()
            .map(|c| match *c {
                Clip::HalfSpace { normal, offset } => {
                    let n = rot * normal;
                    WorldClip::HalfSpace {
                        normal: n,
                        offset: offset + n.dot(t),
                    }
                }
                Clip::MaxRadius { radius } => WorldClip::Cylinder {
                    point: *t,
                    axis: rot.column(2).into_owned(),
                    r2: radius * radius,
                },
            })
            .collect();
        Self { prim, clips }
    }

    #[inline]
    fn keeps(&self, p: &Vec3) -> bool {
        self.clips.is_empty()
            || self.clips.iter().all(|c| match *c {
                WorldClip::HalfSpace { normal, offset } => normal.dot(p) <= offset,
                WorldClip::Cylinder { point, axis, r2 } => {
                    let q = p - point;
                    let a = q.dot(&axis);
                    q.norm_squared() - a * a <= r2
                }
            })
    }

    /// Up to two roots of f(o + t d) = 0 for a unit `d`, ascending; NaN marks an absent root.
    #[inline]
    fn roots(&self, o: &Vec3, d: &Vec3) -> [Real; 2] {
        match self.prim {
            WorldPrim::Plane { normal, offset } => {
                let dn = normal.dot(d);
                if dn.abs() < 1e-15 {
                    [Real::NAN; 2]
                } else {
                    [(offset - normal.dot(o)) / dn, Real::NAN]
                }
            }
            WorldPrim::Sphere { center, radius } => {
                let oc = o - center;
                solve_quadratic(
                    d.norm_squared(),
                    oc.dot(d),
                    oc.norm_squared() - radius * radius,
                )
            }
            WorldPrim::Quadric(q) => {
                let ad = q.a * d;
                solve_quadratic(d.dot(&ad), o.dot(&ad) + q.b.dot(d), q.value(o))
            }
        }
    }

    /// The nearest root ahead of the origin that lies inside the clips.
    #[inline]
    fn first_hit(&self, o: &Vec3, d: &Vec3) -> Option<Real> {
        let [t1, t2] = self.roots(o, d);
        // NaN fails these comparisons, so absent roots drop out.
        if t1 > T_MIN && self.keeps(&(o + d * t1)) {
            return Some(t1);
        }
        if t2 > T_MIN && self.keeps(&(o + d * t2)) {
            return Some(t2);
        }
        None
    }
}

/// Where the rays of one or more stereo pairs (lanes, see `trace::RayPair`) meet a surface.
#[derive(Clone, Copy, Debug)]
pub enum LaneHit<V = F2> {
    /// Every ray hits: the points, and the unit normals oriented along each ray's travel.
    Both { point: [V; 3], normal: [V; 3] },
    /// At least one ray misses.
    Miss,
    /// Not worked out in lanes for this surface (several patches, a deviation, a plane):
    /// intersect each ray with [`Surface::intersect`].
    Unsupported,
    /// A degenerate quadratic in some lane, which [`Surface::intersect`]'s rarer branches
    /// handle: each ray there alone, or, where the lanes carry several pairs, each pair as it
    /// would go alone (its own lanes may not be degenerate).
    Degenerate,
}

#[inline(always)]
fn dot3<V: PairLanes>(a: &[V; 3], b: &[V; 3]) -> V {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
fn dot3v<V: PairLanes>(v: &Vec3, a: &[V; 3]) -> V {
    a[0] * v.x + a[1] * v.y + a[2] * v.z
}

#[inline(always)]
fn mat3v<V: PairLanes>(m: &Mat3, a: &[V; 3]) -> [V; 3] {
    // Not `array::from_fn` (see `StereoModel::air_rays`).
    let row = |i: usize| a[0] * m[(i, 0)] + a[1] * m[(i, 1)] + a[2] * m[(i, 2)];
    [row(0), row(1), row(2)]
}

#[inline(always)]
fn at3<V: PairLanes>(o: &[V; 3], d: &[V; 3], t: V) -> [V; 3] {
    [o[0] + d[0] * t, o[1] + d[1] * t, o[2] + d[2] * t]
}

impl WorldPatch {
    /// [`keeps`](Self::keeps) for each lane's point: true where kept.
    #[inline(always)]
    fn keeps_lanes<V: PairLanes>(&self, p: &[V; 3]) -> V::Mask {
        let zero = V::splat(0.0);
        // True in every lane.
        let mut keep = zero.le(zero);
        for c in &self.clips {
            // Excess over the clip's limit: kept where <= 0.
            let excess = match *c {
                WorldClip::HalfSpace { normal, offset } => dot3v(&normal, p) - offset,
                WorldClip::Cylinder { point, axis, r2 } => {
                    let q = [p[0] - point.x, p[1] - point.y, p[2] - point.z];
                    let a = dot3v(&axis, &q);
                    dot3(&q, &q) - a * a - r2
                }
            };
            keep = keep & excess.le(zero);
        }
        keep
    }
}

/// A refracting surface posed in the left camera frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Surface {
    /// Local frame to left camera frame.
    pose: Iso3,
    patches: Vec<Patch>,
    world: Vec<WorldPatch>,
    /// A shape deviation of a one-patch dome ([`Surface::with_deviation`]); `None` costs one
    /// branch per intersection.
    deviation: Option<Box<WorldDeviation>>,
}

/// Why a deviation cannot be attached to a surface.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DeviationError {
    #[error("shape deviations need a surface of one sphere or ellipsoid patch")]
    NotADome,
}

impl Surface {
    pub fn new(pose: Iso3, patches: Vec<Patch>) -> Self {
        let rot = *pose.rotation.to_rotation_matrix().matrix();
        let t = pose.translation.vector;
        let world = patches
            .iter()
            .map(|p| WorldPatch::from_local(p, &rot, &t))
            .collect();
        Self {
            pose,
            patches,
            world,
            deviation: None,
        }
    }

    /// The surface with a low-order shape deviation about its centre ([`super::deviation`]),
    /// the harmonics written in the surface's local frame. Only a one-patch sphere or central
    /// quadric (an ellipsoid) can carry one; the design patch's clips still decide where the
    /// surface exists (tested on the design hit, from which Newton's method starts).
    pub fn with_deviation(mut self, deviation: ShellDeviation) -> Result<Self, DeviationError> {
        let [patch] = self.world.as_slice() else {
            return Err(DeviationError::NotADome);
        };
        let (center, radial) = match patch.prim {
            WorldPrim::Sphere { center, radius } => (center, Radial::Sphere(radius)),
            WorldPrim::Quadric(q) => {
                // The centre of a central quadric solves A c = -b; inside it q(c) < 0.
                let a_inv = q.a.try_inverse().ok_or(DeviationError::NotADome)?;
                let center = -(a_inv * q.b);
                let k = -q.value(&center);
                let positive = q.a.symmetric_eigenvalues().iter().all(|&e| e > 0.0);
                if !(positive && k > 0.0) {
                    return Err(DeviationError::NotADome);
                }
                (center, Radial::Quadric { a: q.a, k })
            }
            WorldPrim::Plane { .. } => return Err(DeviationError::NotADome),
        };
        self.deviation = Some(Box::new(WorldDeviation {
            center,
            rot: *self.pose.rotation.to_rotation_matrix().matrix(),
            radial,
            deviation,
        }));
        Ok(self)
    }

    /// The shape deviation, if any.
    pub fn deviation(&self) -> Option<&ShellDeviation> {
        self.deviation.as_deref().map(|d| &d.deviation)
    }

    pub fn pose(&self) -> &Iso3 {
        &self.pose
    }

    pub fn patches(&self) -> &[Patch] {
        &self.patches
    }

    /// `(normal, offset)` with `normal . p = offset` if this surface is one unclipped plane, for
    /// the tracer's fast path.
    #[inline]
    pub fn as_plane(&self) -> Option<(Vec3, Real)> {
        match self.world.as_slice() {
            [WorldPatch {
                prim: WorldPrim::Plane { normal, offset },
                clips,
            }] if clips.is_empty() => Some((*normal, *offset)),
            _ => None,
        }
    }

    /// First intersection ahead of the ray's origin, inside a patch.
    #[inline]
    pub fn intersect(&self, ray: &Ray) -> Option<Hit> {
        let (o, d) = (&ray.origin, &ray.dir);
        let (t, k) = match self.world.as_slice() {
            [only] => (only.first_hit(o, d)?, 0),
            patches => {
                let mut best: Option<(Real, usize)> = None;
                for (k, patch) in patches.iter().enumerate() {
                    if let Some(t) = patch.first_hit(o, d) {
                        if best.is_none_or(|(bt, _)| t < bt) {
                            best = Some((t, k));
                        }
                    }
                }
                best?
            }
        };
        if let Some(dev) = &self.deviation {
            return Self::deviated_hit(dev, ray, t);
        }
        let point = ray.at(t);
        // Unit normal along the gradient. Planes and spheres know theirs without a square root.
        let (mut n, grad_norm) = match self.world[k].prim {
            WorldPrim::Plane { normal, .. } => (normal, 1.0),
            WorldPrim::Sphere { center, radius } => {
                ((point - center) * (1.0 / radius), 2.0 * radius)
            }
            WorldPrim::Quadric(q) => {
                let g = 2.0 * (q.a * point + q.b);
                let gn = g.norm();
                if gn == 0.0 || !gn.is_finite() {
                    return None;
                }
                (g * (1.0 / gn), gn)
            }
        };
        let mut sign = 1.0;
        if n.dot(d) < 0.0 {
            n = -n;
            sign = -1.0;
        }
        Some(Hit {
            t,
            point,
            normal: n,
            grad_norm,
            patch: k,
            sign,
        })
    }

    /// The deviated surface's hit, refined from the design surface's at `t0`, with the exact
    /// normal of the deviated shape.
    #[cold]
    fn deviated_hit(dev: &WorldDeviation, ray: &Ray, t0: Real) -> Option<Hit> {
        let (t, grad) = dev.refine(&ray.origin, &ray.dir, t0)?;
        let gn = grad.norm();
        if gn == 0.0 || !gn.is_finite() {
            return None;
        }
        let mut n = grad / gn;
        let mut sign = 1.0;
        if n.dot(&ray.dir) < 0.0 {
            n = -n;
            sign = -1.0;
        }
        Some(Hit {
            t,
            point: ray.at(t),
            normal: n,
            grad_norm: gn,
            patch: 0,
            sign,
        })
    }

    /// [`intersect`](Self::intersect) for the rays of one or more pairs at once, in lanes, for a
    /// surface of one sphere or quadric patch (the curved designs); the same roots, branch choice
    /// and normal as [`intersect`](Self::intersect) up to rounding.
    #[inline(always)]
    pub fn intersect_lanes<V: PairLanes>(&self, o: &[V; 3], d: &[V; 3]) -> LaneHit<V> {
        let [patch] = self.world.as_slice() else {
            return LaneHit::Unsupported;
        };
        if self.deviation.is_some() {
            return LaneHit::Unsupported;
        }
        // a t^2 + 2 b t + c = 0, as `WorldPatch::roots`.
        let (a, b, c) = match patch.prim {
            WorldPrim::Plane { .. } => return LaneHit::Unsupported,
            WorldPrim::Sphere { center, radius } => {
                let oc = [o[0] - center.x, o[1] - center.y, o[2] - center.z];
                (dot3(d, d), dot3(&oc, d), dot3(&oc, &oc) - radius * radius)
            }
            WorldPrim::Quadric(q) => {
                let ad = mat3v(&q.a, d);
                let ao = mat3v(&q.a, o);
                (
                    dot3(d, &ad),
                    dot3(o, &ad) + dot3v(&q.b, d),
                    dot3(o, &ao) + dot3v(&q.b, o) * 2.0 + q.c,
                )
            }
        };
        // As `solve_quadratic`; its rare branches go one ray at a time.
        let scale = a.abs().max(b.abs()).max(c.abs());
        if a.abs()
            .any_lt_each(scale * 1e-13 + V::splat(Real::MIN_POSITIVE))
        {
            return LaneHit::Degenerate;
        }
        let disc = b * b - a * c;
        if disc.any_lt_each(V::splat(0.0)) {
            return LaneHit::Miss;
        }
        let q = -(b + disc.sqrt().copysign(b));
        if !q.abs().all_gt(0.0) {
            return LaneHit::Degenerate;
        }
        let (r1, r2) = (q / a, c / q);
        let (t1, t2) = (r1.min(r2), r1.max(r2));
        // The nearest root ahead inside the clips, lane by lane.
        let (k1, k2) = (
            patch.keeps_lanes(&at3(o, d, t1)),
            patch.keeps_lanes(&at3(o, d, t2)),
        );
        let t_min = V::splat(T_MIN);
        let (m1, m2) = (t_min.lt(t1) & k1, t_min.lt(t2) & k2);
        if !V::all(m1 | m2) {
            return LaneHit::Miss;
        }
        let point = at3(o, d, V::select(m1, t1, t2));
        let n = match patch.prim {
            WorldPrim::Sphere { center, radius } => {
                let s = 1.0 / radius;
                [
                    (point[0] - center.x) * s,
                    (point[1] - center.y) * s,
                    (point[2] - center.z) * s,
                ]
            }
            WorldPrim::Quadric(q) => {
                let ap = mat3v(&q.a, &point);
                let g = [
                    (ap[0] + q.b.x) * 2.0,
                    (ap[1] + q.b.y) * 2.0,
                    (ap[2] + q.b.z) * 2.0,
                ];
                let gn = dot3(&g, &g).sqrt();
                if !V::all(V::splat(0.0).lt(gn) & gn.lt(V::splat(Real::INFINITY))) {
                    return LaneHit::Miss;
                }
                let s = V::splat(1.0) / gn;
                [g[0] * s, g[1] * s, g[2] * s]
            }
            WorldPrim::Plane { .. } => unreachable!("planes returned above"),
        };
        // Orient along the travel.
        let sign = V::splat(1.0).copysign(dot3(&n, d));
        LaneHit::Both {
            point,
            normal: [n[0] * sign, n[1] * sign, n[2] * sign],
        }
    }

    /// Derivative of the oriented unit normal with respect to the hit point (left frame),
    /// `(I - n n^T) * sign * H / |grad f|`: zero for planes.
    pub fn normal_derivative(&self, hit: &Hit) -> Mat3 {
        let hw = if let Some(dev) = &self.deviation {
            dev.hessian(&hit.point)
        } else {
            match self.world[hit.patch].prim {
                WorldPrim::Plane { .. } => return Mat3::zeros(),
                WorldPrim::Sphere { .. } => 2.0 * Mat3::identity(),
                WorldPrim::Quadric(q) => 2.0 * q.a,
            }
        };
        let n = hit.normal;
        (Mat3::identity() - n * n.transpose()) * hw * (hit.sign / hit.grad_norm)
    }

    /// The implicit function's value at a left-frame point (the nearest patch's; for a deviated
    /// dome, the radial distance from the deviated shape), for tests.
    pub fn value(&self, p: &Vec3) -> Real {
        if let Some(dev) = &self.deviation {
            return dev.implicit(p).0;
        }
        let pl = self.pose.inverse_transform_point(&(*p).into()).coords;
        self.patches
            .iter()
            .map(|pa| pa.primitive.value(&pl))
            .min_by(|a, b| a.abs().total_cmp(&b.abs()))
            .unwrap_or(Real::NAN)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::math::Rng;

    #[test]
    fn quadratic_roots_are_accurate_without_cancellation() {
        // t^2 - 1e8 t + 1 = 0: roots ~1e-8 and ~1e8.
        let r = solve_quadratic(1.0, -0.5e8, 1.0);
        assert!((r[0] - 1e-8).abs() < 1e-20);
        assert!((r[1] - 1e8).abs() < 1e-6);
    }

    #[test]
    fn hemisphere_from_below_hits_the_upper_half_only() {
        let s = Surface::new(
            Iso3::translation(0.0, 0.0, 20.0),
            vec![Patch::new(Primitive::Sphere {
                center: Vec3::zeros(),
                radius: 10.0,
            })
            .clipped(Clip::HalfSpace {
                normal: -Vec3::z(),
                offset: 0.0,
            })],
        );
        let hit = s.intersect(&Ray::new(Vec3::zeros(), Vec3::z())).unwrap();
        assert!((hit.point.z - 30.0).abs() < 1e-12);
        assert!(hit.normal.dot(&Vec3::z()) > 0.999_999);
    }

    #[test]
    fn hits_lie_on_the_surface_for_random_rays() {
        let mut rng = Rng::new(3);
        let shapes = [
            Primitive::Sphere {
                center: Vec3::zeros(),
                radius: 12.0,
            },
            Primitive::Quadric(Quadric::ellipsoid(14.0, 10.0, 12.0)),
            Primitive::Quadric(Quadric::cylinder_z(9.0)),
        ];
        for prim in shapes {
            let s = Surface::new(Iso3::translation(1.0, -0.5, 3.0), vec![Patch::new(prim)]);
            for _ in 0..1000 {
                let d = Vec3::new(rng.range(-0.6, 0.6), rng.range(-0.6, 0.6), 1.0).normalize();
                let hit = s
                    .intersect(&Ray::new(Vec3::zeros(), d))
                    .expect("inside: must hit");
                let pl = hit.point - Vec3::new(1.0, -0.5, 3.0);
                assert!(prim.value(&pl).abs() < 1e-9, "f = {}", prim.value(&pl));
                assert!(hit.normal.dot(&d) > 0.0);
            }
        }
    }

    #[test]
    fn capsule_tip_is_two_patches() {
        // A fingertip: a cylinder (z <= 0) capped by a hemisphere (z >= 0), radius 8.
        let s = Surface::new(
            Iso3::translation(0.0, 0.0, 15.0),
            vec![
                Patch::new(Primitive::Quadric(Quadric::cylinder_z(8.0))).clipped(Clip::HalfSpace {
                    normal: Vec3::z(),
                    offset: 0.0,
                }),
                Patch::new(Primitive::Sphere {
                    center: Vec3::zeros(),
                    radius: 8.0,
                })
                .clipped(Clip::HalfSpace {
                    normal: -Vec3::z(),
                    offset: 0.0,
                }),
            ],
        );
        let on_axis = s.intersect(&Ray::new(Vec3::zeros(), Vec3::z())).unwrap();
        assert_eq!(on_axis.patch, 1);
        assert!((on_axis.point.z - 23.0).abs() < 1e-12);
        let side = s
            .intersect(&Ray::new(Vec3::new(0.0, 0.0, 10.0), Vec3::x()))
            .unwrap();
        assert_eq!(side.patch, 0);
        assert!((side.point.x - 8.0).abs() < 1e-12);
    }

    /// A dome posed like a shell over the cameras, for the deviation tests.
    fn domes() -> Vec<Surface> {
        let pose = Iso3::from_parts(
            nalgebra::Translation3::new(0.4, -0.3, 20.0),
            nalgebra::UnitQuaternion::from_euler_angles(0.02, -0.03, 0.1),
        );
        let hemi = Clip::HalfSpace {
            normal: -Vec3::z(),
            offset: 0.0,
        };
        vec![
            Surface::new(
                pose,
                vec![Patch::new(Primitive::Sphere {
                    center: Vec3::zeros(),
                    radius: 12.0,
                })
                .clipped(hemi)],
            ),
            Surface::new(
                pose,
                vec![
                    Patch::new(Primitive::Quadric(Quadric::ellipsoid(13.5, 10.5, 11.5)))
                        .clipped(hemi),
                ],
            ),
        ]
    }

    fn some_deviation(rng: &mut Rng, rms: Real) -> ShellDeviation {
        ShellDeviation::new(std::array::from_fn(|_| rng.normal() * rms / 12f64.sqrt()))
    }

    fn ray_dirs(rng: &mut Rng, n: usize) -> Vec<Vec3> {
        (0..n)
            .map(|_| Vec3::new(rng.range(-0.2, 0.2), rng.range(-0.2, 0.2), 1.0).normalize())
            .collect()
    }

    #[test]
    fn zero_deviation_reproduces_the_design_surface() {
        let mut rng = Rng::new(11);
        for design in domes() {
            let zero = design
                .clone()
                .with_deviation(ShellDeviation::default())
                .unwrap();
            for d in ray_dirs(&mut rng, 500) {
                let ray = Ray::new(Vec3::new(rng.range(-1.0, 1.0), 0.0, 0.0), d);
                let a = design.intersect(&ray).unwrap();
                let b = zero.intersect(&ray).unwrap();
                assert!(
                    (a.point - b.point).norm() < 1e-12,
                    "{}",
                    (a.point - b.point).norm()
                );
                assert!((a.normal - b.normal).norm() < 1e-12);
                // The normal's derivative along the surface agrees too (the derivative tracer
                // moves the hit only tangentially; off the surface the two implicit functions'
                // level sets differ).
                let tangential = Mat3::identity() - a.normal * a.normal.transpose();
                let (da, db) = (
                    design.normal_derivative(&a) * tangential,
                    zero.normal_derivative(&b) * tangential,
                );
                assert!((da - db).amax() < 1e-8, "{}", (da - db).amax());
            }
        }
    }

    #[test]
    fn a_ray_through_the_centre_along_the_axis_meets_a_zonal_deviation_square_on() {
        // Zonal terms (m = 0) change the radius symmetrically about the axis: the pole's normal
        // stays radial, so a ray along the axis through the centre is not deflected.
        let s = Surface::new(
            Iso3::translation(0.0, 0.0, 20.0),
            vec![Patch::new(Primitive::Sphere {
                center: Vec3::zeros(),
                radius: 10.0,
            })
            .clipped(Clip::HalfSpace {
                normal: -Vec3::z(),
                offset: 0.0,
            })],
        );
        let mut c = [0.0; 12];
        c[2] = 0.03;
        c[8] = -0.02;
        let dev = s.with_deviation(ShellDeviation::new(c)).unwrap();
        let ray = Ray::new(Vec3::new(0.0, 0.0, 1.0), Vec3::z());
        let hit = dev.intersect(&ray).unwrap();
        // Y20(pole) = sqrt(5), Y30(pole) = sqrt(7) in the mean-square-1 normalisation.
        let want = 30.0 + 0.03 * 5f64.sqrt() - 0.02 * 7f64.sqrt();
        assert!(
            (hit.point.z - want).abs() < 1e-12,
            "{} vs {want}",
            hit.point.z
        );
        assert!(hit.point.xy().norm() < 1e-12);
        let out = crate::geometry::trace::refract(&ray.dir, &hit.normal, 1.0 / 1.5).unwrap();
        assert!((out - Vec3::z()).norm() < 1e-12, "{out:?}");
    }

    #[test]
    fn hits_along_radii_are_at_the_deviated_radius() {
        // Closed form: along a radius from the centre the surface is at rho(w) + delta(w).
        let mut rng = Rng::new(5);
        let s = &domes()[1];
        let dev = some_deviation(&mut rng, 0.05);
        let d = s.clone().with_deviation(dev).unwrap();
        let centre = s.pose().translation.vector;
        let rot = s.pose().rotation;
        for dir in ray_dirs(&mut rng, 200) {
            let hit = d.intersect(&Ray::new(centre, dir)).unwrap();
            let wl = rot.inverse() * dir;
            let rho = 1.0
                / ((wl.x / 13.5).powi(2) + (wl.y / 10.5).powi(2) + (wl.z / 11.5).powi(2)).sqrt();
            let want = rho + dev.eval(&wl).0;
            assert!((hit.t - want).abs() < 1e-10, "{} vs {want}", hit.t);
        }
    }

    #[test]
    fn snell_holds_with_the_deviated_normal() {
        let mut rng = Rng::new(8);
        for design in domes() {
            let dev = some_deviation(&mut rng, 0.05);
            let s = design.clone().with_deviation(dev).unwrap();
            let centre = design.pose().translation.vector;
            let rot = design.pose().rotation;
            // The surface point along a local direction, from the deviation's values only (no
            // gradients): tangents by differences of this map check the analytic normal.
            let surf = |wl: Vec3| -> Vec3 {
                let wl = wl.normalize();
                let hit = design.intersect(&Ray::new(centre, rot * wl)).unwrap();
                centre + (rot * wl) * (hit.t + dev.eval(&wl).0)
            };
            for d in ray_dirs(&mut rng, 300) {
                let ray = Ray::new(Vec3::new(rng.range(-1.0, 1.0), 0.0, 0.0), d);
                let hit = s.intersect(&ray).unwrap();
                assert!(s.value(&hit.point).abs() < 1e-10);
                let wl = rot.inverse() * (hit.point - centre).normalize();
                let (e1, e2) = crate::sim::sensor::tangent_basis(&wl);
                let h = 1e-6;
                for e in [e1, e2] {
                    let t = surf(wl + e * h) - surf(wl - e * h);
                    let cos = t.normalize().dot(&hit.normal);
                    assert!(cos.abs() < 1e-6, "normal not perpendicular: {cos}");
                }
                let (n1, n2) = (1.0, 1.49);
                let out = crate::geometry::trace::refract(&d, &hit.normal, n1 / n2).unwrap();
                let (s1, s2) = (d.cross(&hit.normal).norm(), out.cross(&hit.normal).norm());
                assert!((n1 * s1 - n2 * s2).abs() < 1e-12);
                assert!(d.cross(&hit.normal).dot(&out).abs() < 1e-12, "not coplanar");
            }
        }
    }

    #[test]
    fn deviations_need_one_dome_patch() {
        let plane = Surface::new(
            Iso3::identity(),
            vec![Patch::new(Primitive::Plane { offset: 5.0 })],
        );
        assert_eq!(
            plane.with_deviation(ShellDeviation::default()),
            Err(DeviationError::NotADome)
        );
        let cyl = Surface::new(
            Iso3::identity(),
            vec![Patch::new(Primitive::Quadric(Quadric::cylinder_z(5.0)))],
        );
        assert!(cyl.with_deviation(ShellDeviation::default()).is_err());
    }
}
