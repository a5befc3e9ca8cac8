//! The refractive stereo model: back-projection of a pixel pair to a 3D point (MODEL.md steps 3-4)
//! and forward projection of a 3D point to its pixel in each camera.
//!
//! With an empty layer stack the same code is plain triangulation, which is the TTM baseline.

use super::camera::{Camera, StereoRig, UndistortPair};
#[cfg(target_arch = "x86_64")]
use super::lanes::F2x2;
use super::lanes::{PairLanes, F2};
use super::math::{Mat3, Mat3x2, Ray, Real, Vec2, Vec3};
use super::trace::{closest_approach_lanes, LayerStack, RayJet, RayPair};
use rayon::prelude::*;
use std::sync::Arc;

/// Pixel pairs [`StereoModel::reconstruct_batch`] reconstructs side by side.
const BATCH_LANES: usize = 8;

/// Which camera of the pair.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Side {
    Left,
    Right,
}

/// A reconstructed point and the closest-approach gap of its two rays (mm): a per-point quality
/// figure that grows with detection error or a wrong calibration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoPoint {
    pub point: Vec3,
    pub gap: Real,
}

/// Raw (distorted) pixel coordinates of one point in both images: `[ul, vl, ur, vr]`.
pub type PixelPair = [Real; 4];

/// Forward projection stops when the normalised step is below this (~1e-10 px).
const PROJECT_STEP_TOL: Real = 1e-13;
/// A full Gauss-Newton step below this is the last one: the error it leaves is of the order of
/// its square, 1e-14 (normalised) times the ray's curvature, below [`PROJECT_STEP_TOL`].
const PROJECT_QUADRATIC_TOL: Real = 1e-7;
/// A converged forward projection's ray passes this close to the point (mm) or is rejected.
const PROJECT_RESIDUAL_TOL: Real = 1e-8;
const PROJECT_MAX_ITERS: usize = 40;
/// Directions tried between the pinhole guess and the optical axis for a start that traces.
const PROJECT_START_STEPS: usize = 16;
/// A Gauss-Newton step is halved at most down to this fraction before projection gives up.
const PROJECT_MIN_SCALE: Real = 1e-6;
/// Batches smaller than this run on the calling thread: rayon's fork-join costs more than it saves.
const PAR_MIN_BATCH: usize = 2048;

/// Cameras plus refracting layers.
#[derive(Clone, Debug, PartialEq)]
pub struct StereoModel {
    rig: StereoRig,
    pub stack: LayerStack,
    /// Undistortion tables of the left and right cameras, shared by every model with this rig
    /// (calibration builds thousands of models that differ only in the stack).
    undistort: Arc<UndistortPair>,
    /// Both cameras' poses in lanes (left: identity at the origin), for pairs of air rays.
    air: AirLanes,
}

/// Rotation and centre of each camera in the left frame, lane 0 left and lane 1 right.
#[derive(Clone, Copy, Debug, PartialEq)]
struct AirLanes {
    rot: [[F2; 3]; 3],
    origin: [F2; 3],
}

impl AirLanes {
    fn new(rig: &StereoRig) -> Self {
        let (r, t) = (&rig.rotation, &rig.translation);
        let id = Mat3::identity();
        Self {
            rot: std::array::from_fn(|i| std::array::from_fn(|j| F2::new(id[(i, j)], r[(i, j)]))),
            origin: std::array::from_fn(|i| F2::new(0.0, t[i])),
        }
    }
}

impl StereoModel {
    pub fn new(rig: StereoRig, stack: LayerStack) -> Self {
        let undistort = Arc::new(UndistortPair::new(&rig.left, &rig.right));
        Self {
            rig,
            stack,
            undistort,
            air: AirLanes::new(&rig),
        }
    }

    /// The same cameras with another layer stack, sharing the undistortion tables.
    pub fn with_stack(&self, stack: LayerStack) -> Self {
        Self {
            rig: self.rig,
            stack,
            undistort: self.undistort.clone(),
            air: self.air,
        }
    }

    /// The same cameras without refraction (TTM).
    pub fn without_refraction(&self) -> Self {
        self.with_stack(LayerStack::air())
    }

    pub fn rig(&self) -> &StereoRig {
        &self.rig
    }

    /// Raw pixel to undistorted normalised coordinates of one camera.
    #[inline]
    pub fn undistort(&self, side: Side, u: Real, v: Real) -> Option<Vec2> {
        self.undistort.side(side as usize).undistort(u, v)
    }

    pub fn camera(&self, side: Side) -> &Camera {
        match side {
            Side::Left => &self.rig.left,
            Side::Right => &self.rig.right,
        }
    }

    /// The camera's ray in air, in the left frame, from undistorted normalised coordinates.
    #[inline]
    fn air_ray(&self, side: Side, n: Vec2) -> Ray {
        let d = Vec3::new(n.x, n.y, 1.0).normalize();
        match side {
            Side::Left => Ray::new(Vec3::zeros(), d),
            Side::Right => Ray::new(self.rig.translation, self.rig.rotation * d),
        }
    }

    /// The ray in the last medium for a raw pixel of one camera.
    #[inline]
    pub fn back_project(&self, side: Side, u: Real, v: Real) -> Option<Ray> {
        let n = self.undistort(side, u, v)?;
        self.back_project_undistorted(side, n)
    }

    /// The ray in the last medium from undistorted normalised coordinates (for callers that
    /// undistort fixed detections once, like calibration).
    #[inline]
    pub fn back_project_undistorted(&self, side: Side, n: Vec2) -> Option<Ray> {
        self.stack.trace(self.air_ray(side, n))
    }

    /// Both cameras' rays in air, in the left frame and in lanes, from undistorted normalised
    /// coordinates (lane 0 left, lane 1 right; 2k and 2k + 1 for pair k):
    /// [`air_ray`](Self::air_ray) for all at once.
    #[inline(always)]
    fn air_rays<V: PairLanes>(&self, x: V, y: V) -> RayPair<V> {
        let inv = V::splat(1.0) / (x * x + y * y + 1.0).sqrt();
        let c = [x * inv, y * inv, inv];
        // No `array::map` here or below: it calls its closure from a function of its own that
        // is not inlined, compiled without the caller's AVX, into which the lanes' intrinsics
        // do not inline (a call per operation, 3-6 times slower than SSE2).
        let (m, o) = (&self.air.rot, &self.air.origin);
        let row = |i: usize| {
            let m = |j: usize| V::from_pair(m[i][j]);
            m(0) * c[0] + m(1) * c[1] + m(2) * c[2]
        };
        RayPair {
            origin: [V::from_pair(o[0]), V::from_pair(o[1]), V::from_pair(o[2])],
            dir: [row(0), row(1), row(2)],
        }
    }

    /// The 3D point (left camera frame, mm) seen at a pixel pair.
    pub fn reconstruct(&self, px: &PixelPair) -> Option<StereoPoint> {
        let mut out = [None];
        self.reconstruct_many::<F2, 1>(std::slice::from_ref(px), &mut out)?;
        out[0]
    }

    /// The 3D point from undistorted normalised coordinates of both cameras.
    pub fn reconstruct_undistorted(&self, left: Vec2, right: Vec2) -> Option<StereoPoint> {
        let mut out = [None];
        let xy = (F2::new(left.x, right.x), F2::new(left.y, right.y));
        self.points_of_lanes([xy], &mut out)?;
        out[0]
    }

    /// Reconstructs a batch into caller-owned output, on this thread, allocating nothing:
    /// eight pairs at a time, side by side, where all of them reconstruct; one at a time
    /// otherwise. Every pair's result is the one [`Self::reconstruct`] gives it. Two pairs share
    /// each AVX instruction where the CPU has AVX, one each SSE2 instruction elsewhere.
    pub fn reconstruct_batch(&self, pixels: &[PixelPair], out: &mut [Option<StereoPoint>]) {
        assert_eq!(pixels.len(), out.len(), "one output slot per pixel pair");
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU has AVX.
            return unsafe { self.reconstruct_batch_avx(pixels, out) };
        }
        self.reconstruct_groups::<F2, BATCH_LANES>(pixels, out)
    }

    /// [`Self::reconstruct_batch`] with AVX: the same groups of eight in four [`F2x2`]s.
    ///
    /// # Safety
    /// The CPU must have AVX (`is_x86_feature_detected!("avx")`).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    unsafe fn reconstruct_batch_avx(&self, pixels: &[PixelPair], out: &mut [Option<StereoPoint>]) {
        self.reconstruct_groups::<F2x2, { BATCH_LANES / 2 }>(pixels, out)
    }

    /// Groups of `N` lanes of `V` (`N * V::PAIRS` pairs) through [`Self::reconstruct_many`];
    /// a group with a failing pair, and the last pairs, one pair at a time.
    #[inline(always)]
    fn reconstruct_groups<V: PairLanes, const N: usize>(
        &self,
        pixels: &[PixelPair],
        out: &mut [Option<StereoPoint>],
    ) {
        let mut many = pixels.chunks_exact(N * V::PAIRS);
        let mut slots = out.chunks_exact_mut(N * V::PAIRS);
        for (p, o) in (&mut many).zip(&mut slots) {
            if self.reconstruct_many::<V, N>(p, o).is_none() {
                for (o, q) in o.iter_mut().zip(p) {
                    *o = self.reconstruct(q);
                }
            }
        }
        for (p, o) in many.remainder().iter().zip(slots.into_remainder()) {
            *o = self.reconstruct(p);
        }
    }

    /// `N * V::PAIRS` pairs reconstructed stage by stage side by side into `out`, the one path
    /// every reconstruction takes (one pair is `F2` and `N` = 1, so a batch's results are bit for
    /// bit a pair's alone): one pair's chain of divisions and square roots is latency-bound, and
    /// independent ones in the same stretch of code let the core overlap them. `None` where any
    /// fails, with `out` partly written.
    #[inline(always)]
    fn reconstruct_many<V: PairLanes, const N: usize>(
        &self,
        p: &[PixelPair],
        out: &mut [Option<StereoPoint>],
    ) -> Option<()> {
        let mut xy = [(V::default(), V::default()); N];
        for (xy, p) in xy.iter_mut().zip(p.chunks_exact(V::PAIRS)) {
            *xy = self.undistort.undistort_lanes(p)?;
        }
        self.points_of_lanes(xy, out)
    }

    /// Undistorted coordinates in lanes (lane 0 left, lane 1 right, for each pair) of `N` lanes
    /// of pairs to their 3D points in `out`: each pair's two rays traced in lockstep, then their
    /// closest approach.
    #[inline(always)]
    fn points_of_lanes<V: PairLanes, const N: usize>(
        &self,
        xy: [(V, V); N],
        out: &mut [Option<StereoPoint>],
    ) -> Option<()> {
        let mut rays = [RayPair {
            origin: [V::default(); 3],
            dir: [V::default(); 3],
        }; N];
        for (r, (x, y)) in rays.iter_mut().zip(xy) {
            *r = self.air_rays(x, y);
        }
        self.stack.trace_lanes_many(&mut rays)?;
        for (o, r) in out.chunks_exact_mut(V::PAIRS).zip(&rays) {
            let (mid, gap) = closest_approach_lanes(r)?;
            for (k, o) in o.iter_mut().enumerate() {
                let point = Vec3::new(
                    mid[0].pair(k).lo(),
                    mid[1].pair(k).lo(),
                    mid[2].pair(k).lo(),
                );
                if !point.iter().all(|c| c.is_finite()) {
                    return None;
                }
                *o = Some(StereoPoint {
                    point,
                    gap: gap.pair(k).lo(),
                });
            }
        }
        Some(())
    }

    /// Like [`reconstruct_batch`](Self::reconstruct_batch), on all cores for large batches.
    pub fn par_reconstruct_batch(&self, pixels: &[PixelPair], out: &mut [Option<StereoPoint>]) {
        assert_eq!(pixels.len(), out.len(), "one output slot per pixel pair");
        if pixels.len() < PAR_MIN_BATCH {
            return self.reconstruct_batch(pixels, out);
        }
        pixels
            .par_chunks(512)
            .zip(out.par_chunks_mut(512))
            .for_each(|(p, o)| self.reconstruct_batch(p, o));
    }

    /// The raw pixel at which one camera sees a left-frame point in the last medium, or `None` when
    /// it is not visible (outside the image, behind a missed surface, or total internal reflection).
    ///
    /// Gauss-Newton on the camera's normalised image coordinates, minimising the distance from the
    /// point to the traced ray, with the ray's analytic derivatives; started from the pinhole
    /// projection.
    pub fn project(&self, side: Side, x: &Vec3) -> Option<Vec2> {
        self.pixel_in_image(side, self.project_normalised(side, x)?)
    }

    /// The raw pixel of undistorted normalised coordinates, `None` outside the image.
    pub fn pixel_in_image(&self, side: Side, n: Vec2) -> Option<Vec2> {
        let px = self.camera(side).distort(n);
        self.camera(side).contains(px).then_some(px)
    }

    /// A camera's centre and rotation in the left camera's frame.
    pub fn camera_pose(&self, side: Side) -> (Vec3, Mat3) {
        match side {
            Side::Left => (Vec3::zeros(), Mat3::identity()),
            Side::Right => (self.rig.translation, self.rig.rotation),
        }
    }

    /// Both cameras' pixels for a point.
    pub fn project_pair(&self, x: &Vec3) -> (Option<Vec2>, Option<Vec2>) {
        (self.project(Side::Left, x), self.project(Side::Right, x))
    }

    /// Forward projection to undistorted normalised coordinates, without the image-bounds check.
    ///
    /// Damped Gauss-Newton: every accepted step leaves a ray that traces through the whole stack
    /// and passes closer to the point; a step that misses a surface or lands farther is halved.
    /// The start is the pinhole direction, or, where that straight line leaves the stack (near a
    /// dome's rim the refracted ray stays inside where the straight line does not), the first
    /// direction towards the optical axis whose ray traces.
    pub fn project_normalised(&self, side: Side, x: &Vec3) -> Option<Vec2> {
        self.project_normalised_near(side, x, None)
    }

    /// [`Self::project_normalised`] started from `guess` (normalised coordinates near the answer,
    /// such as where the point was observed) when its ray traces, else from the usual start. A
    /// calibration's residuals project every marker near where it was seen, and Gauss-Newton from
    /// there converges in two or three steps instead of the five to eight from the pinhole.
    pub fn project_normalised_near(
        &self,
        side: Side,
        x: &Vec3,
        guess: Option<Vec2>,
    ) -> Option<Vec2> {
        let (origin, rot) = self.camera_pose(side);
        let local = rot.transpose() * (x - origin);
        if local.z <= 0.0 {
            return None;
        }
        let pinhole = Vec2::new(local.x / local.z, local.y / local.z);
        if self.stack.interfaces.is_empty() {
            return Some(pinhole);
        }
        // The ray through normalised coordinates `n` with its derivatives, and how far it passes
        // from the point (the residual vector e, perpendicular to the ray).
        let state = |n: Vec2| -> Option<(RayJet, Vec3)> {
            let c = Vec3::new(n.x, n.y, 1.0);
            let cn = c.norm();
            let d = c / cn;
            // d(d)/d(n) = (I - d d^T) / |c| times the first two unit columns.
            let dd = (Mat3::identity() - d * d.transpose()) / cn;
            let jet = self.stack.trace_jet(RayJet {
                ray: Ray::new(origin, rot * d),
                d_origin: Mat3x2::zeros(),
                d_dir: rot * dd.fixed_columns::<2>(0).into_owned(),
            })?;
            let w = x - jet.ray.origin;
            let e = w - jet.ray.dir * jet.ray.dir.dot(&w);
            Some((jet, e))
        };
        let (mut n, (mut jet, mut e)) = guess
            .into_iter()
            .chain(
                (0..=PROJECT_START_STEPS)
                    .map(|k| pinhole * (1.0 - k as Real / PROJECT_START_STEPS as Real)),
            )
            .find_map(|n| state(n).map(|s| (n, s)))?;
        for _ in 0..PROJECT_MAX_ITERS {
            let r = jet.ray.dir;
            let w = x - jet.ray.origin;
            let rw = r.dot(&w);
            // de = -(dr (r.w) + r (dr.w)) - (I - r r^T) dP
            let proj = Mat3::identity() - r * r.transpose();
            let j: Mat3x2 =
                -(jet.d_dir * rw + r * (w.transpose() * jet.d_dir)) - proj * jet.d_origin;
            let step = (j.transpose() * j).try_inverse()? * (j.transpose() * e);
            if step.amax() < PROJECT_STEP_TOL {
                return (e.norm() < PROJECT_RESIDUAL_TOL && rw > 0.0).then_some(n);
            }
            // Gauss-Newton on this zero-residual problem converges quadratically: after a step
            // this small the remaining error is of the order of its square, below the step
            // tolerance, so the step is taken without tracing the ray once more to confirm it
            // (a third of a forward projection's traces from a near guess). The linearised
            // residual after the step stands in for the traced one in the acceptance test.
            if step.amax() < PROJECT_QUADRATIC_TOL && rw > 0.0 {
                let after = e - j * step;
                if after.norm() < PROJECT_RESIDUAL_TOL {
                    return Some(n - step);
                }
            }
            let mut scale = 1.0;
            loop {
                let candidate = n - step * scale;
                match state(candidate) {
                    // Accept a step that does not move away; at the noise floor of the residual
                    // (converged) every step is accepted and the step test above ends it.
                    Some((j2, e2)) if e2.norm() <= e.norm() * (1.0 + 1e-9) + 1e-15 => {
                        (n, jet, e) = (candidate, j2, e2);
                        break;
                    }
                    _ => {
                        scale *= 0.5;
                        if scale < PROJECT_MIN_SCALE {
                            // No step improves: converged if the ray already meets the point.
                            return (e.norm() < PROJECT_RESIDUAL_TOL && rw > 0.0).then_some(n);
                        }
                    }
                }
            }
        }
        // Out of iterations: accept only if the last state is already exact.
        let w = x - jet.ray.origin;
        (e.norm() < PROJECT_RESIDUAL_TOL && jet.ray.dir.dot(&w) > 0.0).then_some(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SensorConfig;

    /// The lanes a CPU without AVX takes (`tests/model.rs` checks the batch this CPU takes):
    /// every pair's bits as alone, failures included.
    #[test]
    fn sse2_groups_reconstruct_every_pair_as_it_does_alone() {
        for name in ["tip", "biotip"] {
            let cfg = SensorConfig::builtin(name).unwrap();
            let model = cfg.model();
            let mut pixels: Vec<PixelPair> = cfg
                .markers_at(&cfg.values)
                .unwrap()
                .iter()
                .filter_map(|m| match model.project_pair(&m.position) {
                    (Some(l), Some(r)) => Some([l.x, l.y, r.x, r.y]),
                    _ => None,
                })
                .take(99)
                .collect();
            pixels[5] = [Real::NAN, 100.0, 100.0, 100.0];
            pixels[30] = [0.0, 0.0, 639.0, 479.0];
            let mut out = vec![None; pixels.len()];
            model.reconstruct_groups::<F2, BATCH_LANES>(&pixels, &mut out);
            let bits =
                |s: Option<StereoPoint>| s.map(|s| (s.point.map(f64::to_bits), s.gap.to_bits()));
            for (p, o) in pixels.iter().zip(&out) {
                assert_eq!(bits(*o), bits(model.reconstruct(p)), "{name}: {p:?}");
            }
            assert_eq!(out.iter().filter(|o| o.is_none()).count(), 2, "{name}");
        }
    }
}
