//! Snell's law and ray tracing through a layer stack (MODEL.md, GU-RSRT steps 1-2).
//!
//! A [`LayerStack`] is the ordered list of interfaces a ray from the camera meets, each with the index
//! of the medium behind it; the medium in front of the first is air (index 1). Tracing returns the
//! ray in the last medium (the gel), in which markers and board corners lie.

use super::lanes::{Lanes, PairLanes, F2, MAX_PAIRS};
use super::math::{Mat3x2, Ray, Real, Vec3, T_MIN};
use super::surface::{Hit, LaneHit, Surface};

/// Snell's law in vector form, the one place it is written; every tracing route calls it, for
/// one ray (f64) or stereo pairs in lanes ([`F2`], or several pairs: [`PairLanes`]). `d` is the
/// unit incident direction, `n` the unit normal oriented along the travel, `c = d . n > 0` their
/// cosine (the callers have it already), `ratio` = mu_in / mu_out. The refracted direction `ratio d + (s - ratio c) n` and
/// the transmitted cosine `s` (which the ray derivatives need); `None` on total internal
/// reflection (in any lane).
#[inline(always)]
pub fn snell<T: Lanes>(d: [T; 3], n: [T; 3], c: T, ratio: Real) -> Option<([T; 3], T)> {
    let r = T::from(ratio);
    let k = T::from(1.0) - r * r * (T::from(1.0) - c * c);
    if !k.all_ge(0.0) {
        return None;
    }
    let s = k.sqrt();
    let g = s - r * c;
    Some((
        [
            r * d[0] + g * n[0],
            r * d[1] + g * n[1],
            r * d[2] + g * n[2],
        ],
        s,
    ))
}

/// Vector Snell's law for one ray ([`snell`]). `dir` is the unit incident direction, `normal` the
/// unit normal oriented along the travel (`dot(dir, normal) > 0`), `ratio` = mu_in / mu_out.
/// `None` on total internal reflection.
#[inline]
pub fn refract(dir: &Vec3, normal: &Vec3, ratio: Real) -> Option<Vec3> {
    let (t, _) = snell((*dir).into(), (*normal).into(), dir.dot(normal), ratio)?;
    Some(Vec3::from(t))
}

/// The ray after crossing one surface. Unclipped planes (every interface of the flat designs) take
/// a short path: the intersection's denominator is also the cosine Snell's law needs.
#[inline]
fn refract_at(surface: &Surface, ray: &Ray, ratio: Real) -> Option<Ray> {
    if let Some((n, offset)) = surface.as_plane() {
        let dn = n.dot(&ray.dir);
        let t = (offset - n.dot(&ray.origin)) / dn;
        // A ray parallel to the plane gives an infinite or NaN t.
        if t.is_nan() || t <= T_MIN || t.is_infinite() {
            return None;
        }
        let (n, c) = if dn < 0.0 { (-n, -dn) } else { (n, dn) };
        let (dir, _) = snell(ray.dir.into(), n.into(), c, ratio)?;
        return Some(Ray::new(ray.at(t), Vec3::from(dir)));
    }
    let hit = surface.intersect(ray)?;
    Some(Ray::new(hit.point, refract(&ray.dir, &hit.normal, ratio)?))
}

/// The two rays of a stereo pair, component by component, the left camera's in lane 0 and the
/// right camera's in lane 1, so that tracing them in lockstep uses packed arithmetic; or of
/// several pairs side by side, lanes 2k and 2k + 1 holding pair k's (see [`PairLanes`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayPair<V = F2> {
    pub origin: [V; 3],
    pub dir: [V; 3],
}

impl RayPair {
    pub fn from_rays(a: &Ray, b: &Ray) -> Self {
        Self::from_lane_rays(&[*a, *b])
    }
}

impl<V: PairLanes> RayPair<V> {
    /// One lane's ray: 0 left and 1 right, 2k and 2k + 1 for pair k.
    #[inline(always)]
    pub fn ray(&self, lane: usize) -> Ray {
        let (o, d) = (&self.origin, &self.dir);
        Ray::new(
            Vec3::new(o[0].lane(lane), o[1].lane(lane), o[2].lane(lane)),
            Vec3::new(d[0].lane(lane), d[1].lane(lane), d[2].lane(lane)),
        )
    }

    /// From one ray per lane.
    #[inline(always)]
    fn from_lane_rays(r: &[Ray]) -> Self {
        let o = |i: usize| V::from_lanes(|l| r[l].origin[i]);
        let d = |i: usize| V::from_lanes(|l| r[l].dir[i]);
        Self {
            origin: [o(0), o(1), o(2)],
            dir: [d(0), d(1), d(2)],
        }
    }
}

/// Dot product of a fixed vector with each lane's vector.
#[inline(always)]
fn dot_lanes<V: PairLanes>(n: &Vec3, v: &[V; 3]) -> V {
    v[0] * n.x + v[1] * n.y + v[2] * n.z
}

/// [`refract_at`] for every ray in the lanes at once: unclipped planes (the flat designs) here,
/// one-patch spheres and quadrics through [`Surface::intersect_lanes`], anything else one ray at
/// a time through [`refract_at`]. `None` if any ray fails.
#[inline(always)]
fn refract_pair_at<V: PairLanes>(
    surface: &Surface,
    rays: &RayPair<V>,
    ratio: Real,
) -> Option<RayPair<V>> {
    const { assert!(V::PAIRS <= MAX_PAIRS) };
    if let Some((n, offset)) = surface.as_plane() {
        let d = &rays.dir;
        let dn = dot_lanes(&n, d);
        let t = (V::splat(offset) - dot_lanes(&n, &rays.origin)) / dn;
        // Parallel rays give an infinite or NaN t, which fails here.
        if !V::all(V::splat(T_MIN).lt(t) & t.abs().lt(V::splat(Real::INFINITY))) {
            return None;
        }
        // Orient the normal along the travel: n * sign(dn) (exact), and c = |dn|.
        let sign = V::splat(1.0).copysign(dn);
        let (dir, _) = snell(*d, [sign * n.x, sign * n.y, sign * n.z], dn.abs(), ratio)?;
        let o = &rays.origin;
        return Some(RayPair {
            origin: [o[0] + d[0] * t, o[1] + d[1] * t, o[2] + d[2] * t],
            dir,
        });
    }
    match surface.intersect_lanes(&rays.origin, &rays.dir) {
        LaneHit::Both { point, normal: n } => {
            let d = &rays.dir;
            let c = d[0] * n[0] + d[1] * n[1] + d[2] * n[2];
            let (dir, _) = snell(*d, n, c, ratio)?;
            Some(RayPair { origin: point, dir })
        }
        LaneHit::Miss => None,
        // Several pairs: the batch redoes them one by one, each as it goes alone.
        LaneHit::Degenerate if V::PAIRS > 1 => None,
        LaneHit::Unsupported | LaneHit::Degenerate => {
            let mut out = [rays.ray(0); 2 * MAX_PAIRS];
            for (i, r) in out.iter_mut().enumerate().take(2 * V::PAIRS) {
                *r = refract_at(surface, &rays.ray(i), ratio)?;
            }
            Some(RayPair::from_lane_rays(&out))
        }
    }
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

    /// Traces both rays of a pair in lockstep, in lanes (see [`RayPair`]). `None` if either
    /// ray fails.
    #[inline]
    pub fn trace_lanes(&self, rays: RayPair) -> Option<RayPair> {
        let mut r = [rays];
        self.trace_lanes_many(&mut r)?;
        Some(r[0])
    }

    /// [`Self::trace_lanes`] of several pairs in place, interface by interface side by side
    /// (reconstruction's batches). `None` if any ray fails.
    #[inline(always)]
    pub fn trace_lanes_many<V: PairLanes, const N: usize>(
        &self,
        rays: &mut [RayPair<V>; N],
    ) -> Option<()> {
        let mut mu = 1.0;
        for iface in &self.interfaces {
            let ratio = mu / iface.mu;
            for r in rays.iter_mut() {
                *r = refract_pair_at(&iface.surface, r, ratio)?;
            }
            mu = iface.mu;
        }
        Some(())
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
            let (dir, s) = snell(d.into(), n.into(), c, ratio)?;
            let dir = Vec3::from(dir);
            let dc = n.transpose() * jet.d_dir + d.transpose() * dn; // 1x2
            let ds = dc * (ratio * ratio * c / s);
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

/// [`closest_approach`] of each pair's two rays, in lanes: the midpoint and the gap of pair k
/// in lane 2k (and, unused, 2k + 1). The two rays' formulas mirror each other, and lane swaps
/// give the cross terms. `None` if any pair has none.
#[inline(always)]
pub fn closest_approach_lanes<V: PairLanes>(r: &RayPair<V>) -> Option<([V; 3], V)> {
    let (o, d) = (&r.origin, &r.dir);
    // (w, -w) with w = a.origin - b.origin, per component.
    let w = [o[0] - o[0].swap(), o[1] - o[1].swap(), o[2] - o[2].swap()];
    // (a.b, a.b), (a.w, -b.w), (|a|^2, |b|^2).
    let bb = d[0] * d[0].swap() + d[1] * d[1].swap() + d[2] * d[2].swap();
    let de = d[0] * w[0] + d[1] * w[1] + d[2] * w[2];
    let nn = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
    let denom = nn * nn.swap() - bb * bb;
    if !denom.all_ge(super::math::PARALLEL_EPS) {
        return None;
    }
    // ta = (bb e - |b|^2 d) / denom, tb = (|a|^2 e - bb d) / denom.
    let (dd, e) = (V::lows(de, de), -V::highs(de, de));
    let t = (V::lows(bb, nn) * e - V::highs(nn, bb) * dd) / denom;
    if !t.all_gt(0.0) {
        return None;
    }
    let p = [o[0] + d[0] * t, o[1] + d[1] * t, o[2] + d[2] * t];
    let mid = [
        (p[0] + p[0].swap()) * 0.5,
        (p[1] + p[1].swap()) * 0.5,
        (p[2] + p[2].swap()) * 0.5,
    ];
    let g = [p[0] - p[0].swap(), p[1] - p[1].swap(), p[2] - p[2].swap()];
    let gap = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
    Some((mid, gap))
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

    /// A tilted two-plane stack (the flat designs), a clipped sphere over a plane, and two
    /// clipped ellipsoid shells: every path of `refract_pair_at`.
    fn pair_stacks() -> [LayerStack; 3] {
        let tilt = Iso3::new(Vec3::new(0.2, -0.1, 21.0), Vec3::new(0.012, -0.016, 0.0));
        let plane = |offset: Real, mu: Real| Interface {
            surface: Surface::new(tilt, vec![Patch::new(Primitive::Plane { offset })]),
            mu,
        };
        let dome = Interface {
            surface: Surface::new(
                Iso3::translation(4.0, 0.0, 12.0),
                vec![Patch::new(Primitive::Sphere {
                    center: Vec3::zeros(),
                    radius: 14.0,
                })
                .clipped(crate::geometry::surface::Clip::HalfSpace {
                    normal: -Vec3::z(),
                    offset: 0.0,
                })],
            ),
            mu: 1.49,
        };
        // A tilted, clipped ellipsoid shell (BioTip's kind of surface) with a round aperture.
        let shell = |axes: [Real; 3], mu: Real| Interface {
            surface: Surface::new(
                Iso3::new(Vec3::new(3.4, -0.1, 14.2), Vec3::new(0.03, -0.02, 0.01)),
                vec![Patch::new(Primitive::Quadric(Quadric::ellipsoid(
                    axes[0], axes[1], axes[2],
                )))
                .clipped(crate::geometry::surface::Clip::HalfSpace {
                    normal: -Vec3::z(),
                    offset: 0.0,
                })
                .clipped(crate::geometry::surface::Clip::MaxRadius { radius: 11.0 })],
            ),
            mu,
        };
        [
            LayerStack::new(vec![plane(0.0, 1.468), plane(2.0, 1.405)]),
            LayerStack::new(vec![dome, plane(18.0, 1.41)]),
            LayerStack::new(vec![
                shell([12.0, 9.0, 10.0], 1.509),
                shell([13.5, 10.5, 11.5], 1.373),
            ]),
        ]
    }

    #[test]
    fn lockstep_tracing_matches_tracing_each_ray() {
        let mut rng = Rng::new(21);
        let b_origin = Vec3::new(8.0, 0.04, -0.06);
        let mut misses = 0;
        for stack in pair_stacks() {
            let mut both = 0;
            for _ in 0..5_000 {
                let mut dir =
                    || Vec3::new(rng.range(-0.7, 0.7), rng.range(-0.6, 0.6), 1.0).normalize();
                let a = Ray::new(Vec3::zeros(), dir());
                let b = Ray::new(b_origin, dir());
                let pair = stack.trace_lanes(RayPair::from_rays(&a, &b));
                match (stack.trace(a), stack.trace(b), pair) {
                    (Some(ta), Some(tb), Some(p)) => {
                        both += 1;
                        for (lane, t) in [(0, ta), (1, tb)] {
                            let r = p.ray(lane);
                            assert!((r.origin - t.origin).amax() < 1e-12);
                            assert!((r.dir - t.dir).amax() < 1e-15);
                        }
                        let lanes = closest_approach_lanes(&p)
                            .map(|(m, g)| (Vec3::new(m[0].lo(), m[1].lo(), m[2].lo()), g.lo()));
                        match (closest_approach(&ta, &tb), lanes) {
                            (Some((m, gap)), Some((ml, gl))) => {
                                let tol = 1e-12 * (1.0 + m.norm());
                                assert!((ml - m).amax() < tol && (gl - gap).abs() < tol);
                            }
                            (None, None) => {}
                            (s, l) => panic!("closest approach {s:?} vs in lanes {l:?}"),
                        }
                    }
                    (ta, tb, p) => {
                        assert!(
                            (ta.is_none() || tb.is_none()) && p.is_none(),
                            "{ta:?} {tb:?}"
                        )
                    }
                }
            }
            assert!(both >= 500, "only {both} pairs traced");
            misses += 5_000 - both;
        }
        // The curved stacks miss or reflect some rays, so the failure paths are compared too.
        assert!(misses > 500, "{misses} pairs failed");
    }

    /// Two pairs in AVX's lanes trace as each pair does alone, to the bit, or fail together (and
    /// reconstruction's batch redoes them one by one). A paraboloid along the view axis makes a
    /// pair whose rays run along z degenerate in the quadratic (`LaneHit::Degenerate`): alone it
    /// takes the one-ray branch; with a partner the group fails, so that the partner is not
    /// taken along a branch it would not take alone.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn two_pairs_in_lanes_trace_as_each_pair_alone_or_not_at_all() {
        use crate::geometry::lanes::F2x2;
        if !std::arch::is_x86_feature_detected!("avx") {
            return;
        }
        // z = 10 + (x^2 + y^2) / 40, then a plane.
        let bowl =
            Quadric::from_coefficients([1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -20.0, 200.0]);
        let mut stacks = pair_stacks().to_vec();
        stacks.push(LayerStack::new(vec![
            Interface {
                surface: Surface::new(Iso3::identity(), vec![Patch::new(Primitive::Quadric(bowl))]),
                mu: 1.45,
            },
            Interface {
                surface: Surface::new(
                    Iso3::translation(0.0, 0.0, 16.0),
                    vec![Patch::new(Primitive::Plane { offset: 0.0 })],
                ),
                mu: 1.4,
            },
        ]));
        let mut rng = Rng::new(5);
        let b_origin = Vec3::new(8.0, 0.04, -0.06);
        let bits = |r: &RayPair| r.origin.map(|v| v.to_array().map(f64::to_bits));
        let dir_bits = |r: &RayPair| r.dir.map(|v| v.to_array().map(f64::to_bits));
        let (mut together, mut degenerate_alone) = (0, 0);
        for (s, stack) in stacks.iter().enumerate() {
            let bowl = s == stacks.len() - 1;
            for i in 0..2_000 {
                let mut dir =
                    || Vec3::new(rng.range(-0.5, 0.5), rng.range(-0.4, 0.4), 1.0).normalize();
                let p =
                    RayPair::from_rays(&Ray::new(Vec3::zeros(), dir()), &Ray::new(b_origin, dir()));
                let q = if i % 10 == 0 {
                    RayPair::from_rays(
                        &Ray::new(Vec3::zeros(), Vec3::z()),
                        &Ray::new(b_origin, Vec3::z()),
                    )
                } else {
                    RayPair::from_rays(&Ray::new(Vec3::zeros(), dir()), &Ray::new(b_origin, dir()))
                };
                let mut lanes = [RayPair::<F2x2>::from_lane_rays(&[
                    p.ray(0),
                    p.ray(1),
                    q.ray(0),
                    q.ray(1),
                ])];
                let alone = [stack.trace_lanes(p), stack.trace_lanes(q)];
                if i % 10 == 0 && alone[1].is_some() {
                    degenerate_alone += 1;
                }
                if stack.trace_lanes_many(&mut lanes).is_none() {
                    continue;
                }
                assert!(
                    !(bowl && i % 10 == 0),
                    "a degenerate pair's group traced together"
                );
                together += 1;
                for (k, alone) in alone.iter().enumerate() {
                    let alone = alone.expect("a pair traced with another traces alone");
                    let mine = RayPair::from_rays(&lanes[0].ray(2 * k), &lanes[0].ray(2 * k + 1));
                    assert_eq!(
                        (bits(&mine), dir_bits(&mine)),
                        (bits(&alone), dir_bits(&alone))
                    );
                }
            }
        }
        assert!(
            together > 5_000,
            "only {together} of 8000 groups traced together"
        );
        assert!(
            degenerate_alone > 150,
            "{degenerate_alone} degenerate pairs traced alone"
        );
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
