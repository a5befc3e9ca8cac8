//! Pinhole cameras with Brown-Conrady (`plumb_bob`) distortion, and the stereo rig.
//!
//! Pixel convention: (0, 0) is the centre of the top-left pixel, u right, v down (OpenCV's and ROS's).
//! Normalised coordinates are (x, y) = ((u - cx) / fx, (v - cy) / fy) before distortion is removed.

use super::lanes::{Lanes, PairLanes, F2, MAX_PAIRS};
use super::math::{Mat3, Real, Vec2, Vec3};
use serde::{Deserialize, Serialize};

/// Brown-Conrady distortion, OpenCV order (k1, k2, p1, p2, k3).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Distortion {
    pub k1: Real,
    pub k2: Real,
    pub p1: Real,
    pub p2: Real,
    pub k3: Real,
}

/// Undistortion stops once a Newton step is below this. Newton converges quadratically
/// (e_next ~ K e^2 with K of order one for lens polynomials), so the error left after such a step
/// is ~1e-16, far below the 1e-12 (1e-9 px) the model promises; the tests check the round trip.
const UNDISTORT_STEP_TOL: Real = 1e-8;
const UNDISTORT_MAX_ITERS: usize = 30;

impl Distortion {
    pub fn from_slice(d: &[Real]) -> Self {
        let g = |i: usize| d.get(i).copied().unwrap_or(0.0);
        Self {
            k1: g(0),
            k2: g(1),
            p1: g(2),
            p2: g(3),
            k3: g(4),
        }
    }

    pub fn to_array(&self) -> [Real; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    pub fn is_zero(&self) -> bool {
        self.to_array().iter().all(|&c| c == 0.0)
    }

    /// The coefficients as one lane of [`Coeffs`].
    #[inline]
    fn coeffs(&self) -> Coeffs<Real> {
        Coeffs::new(self.k1, self.k2, self.p1, self.p2, self.k3)
    }

    /// Distorts undistorted normalised coordinates.
    #[inline]
    pub fn apply(&self, x: Real, y: Real) -> (Real, Real) {
        self.coeffs().apply(x, y)
    }

    /// Distorted coordinates and the 2x2 Jacobian d(xd, yd) / d(x, y), row-major.
    #[inline]
    pub fn apply_with_jacobian(&self, x: Real, y: Real) -> ((Real, Real), [Real; 4]) {
        self.coeffs().apply_with_jacobian(x, y)
    }

    /// Removes distortion by Newton's method from the distorted point; `None` where the model folds
    /// over (singular Jacobian) or does not converge, which only happens far outside a real lens's field.
    #[inline]
    pub fn remove(&self, xd: Real, yd: Real) -> Option<(Real, Real)> {
        self.remove_from(xd, yd, xd, yd, UNDISTORT_STEP_TOL)
    }

    /// Like [`remove`](Self::remove), starting Newton's method from a guess (x0, y0) and stopping
    /// after a step shorter than `tol`.
    #[inline]
    pub fn remove_from(
        &self,
        xd: Real,
        yd: Real,
        x0: Real,
        y0: Real,
        tol: Real,
    ) -> Option<(Real, Real)> {
        if self.is_zero() {
            return Some((xd, yd));
        }
        let k = self.coeffs();
        let (mut x, mut y) = (x0, y0);
        for _ in 0..UNDISTORT_MAX_ITERS {
            let ((fx, fy), j) = k.apply_with_jacobian(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            let det = j[0] * j[3] - j[1] * j[2];
            if det.abs() < 1e-12 || !det.is_finite() {
                return None;
            }
            let inv = 1.0 / det;
            let dx = (j[3] * ex - j[1] * ey) * inv;
            let dy = (-j[2] * ex + j[0] * ey) * inv;
            x -= dx;
            y -= dy;
            if dx.abs().max(dy.abs()) < tol {
                return Some((x, y));
            }
        }
        // Accept a point that converged to rounding noise without meeting the step test.
        let (fx, fy) = k.apply(x, y);
        ((fx - xd).abs().max((fy - yd).abs()) < 1e-12).then_some((x, y))
    }
}

/// Distortion coefficients of one camera (`T = f64`) or of both cameras of a pair in lanes
/// (`T = F2`): one formula for both, so a pair undistorts exactly as its two cameras do alone.
/// The multiples the formulas need are kept, not recomputed per point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Coeffs<T> {
    k1: T,
    k2: T,
    k3: T,
    p1: T,
    p2: T,
    k2x2: T,
    k3x3: T,
    p1x2: T,
    p2x2: T,
    p1x6: T,
    p2x6: T,
}

impl<T: Lanes> Coeffs<T> {
    /// The same coefficients carried by other lanes (`F2`'s, broadcast to several pairs).
    #[inline(always)]
    fn map<U>(&self, f: impl Fn(T) -> U) -> Coeffs<U> {
        Coeffs {
            k1: f(self.k1),
            k2: f(self.k2),
            k3: f(self.k3),
            p1: f(self.p1),
            p2: f(self.p2),
            k2x2: f(self.k2x2),
            k3x3: f(self.k3x3),
            p1x2: f(self.p1x2),
            p2x2: f(self.p2x2),
            p1x6: f(self.p1x6),
            p2x6: f(self.p2x6),
        }
    }

    pub(crate) fn new(k1: T, k2: T, p1: T, p2: T, k3: T) -> Self {
        let (two, three, six) = (T::from(2.0), T::from(3.0), T::from(6.0));
        Self {
            k1,
            k2,
            k3,
            p1,
            p2,
            k2x2: two * k2,
            k3x3: three * k3,
            p1x2: two * p1,
            p2x2: two * p2,
            p1x6: six * p1,
            p2x6: six * p2,
        }
    }

    /// Distorted coordinates, and x^2, y^2, xy, r^2 and the radial factor for the Jacobian.
    #[inline(always)]
    fn apply_parts(&self, x: T, y: T) -> ((T, T), [T; 5]) {
        let (xx, yy, xy) = (x * x, y * y, x * y);
        let r2 = xx + yy;
        let radial = T::from(1.0) + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + self.p1x2 * xy + self.p2 * (r2 + (xx + xx));
        let yd = y * radial + self.p1 * (r2 + (yy + yy)) + self.p2x2 * xy;
        ((xd, yd), [xx, yy, xy, r2, radial])
    }

    #[inline(always)]
    fn apply(&self, x: T, y: T) -> (T, T) {
        self.apply_parts(x, y).0
    }

    /// The distorted point and the Jacobian, row-major. Brown-Conrady's Jacobian is symmetric
    /// (d xd / dy = d yd / dx), so the off-diagonal is computed once.
    #[inline(always)]
    fn apply_with_jacobian(&self, x: T, y: T) -> ((T, T), [T; 4]) {
        let (f, [xx, yy, xy, r2, radial]) = self.apply_parts(x, y);
        // 2 d(radial)/d(r2)
        let dr = self.k1 + r2 * (self.k2x2 + r2 * self.k3x3);
        let dr2 = dr + dr;
        let dxdx = radial + dr2 * xx + self.p1x2 * y + self.p2x6 * x;
        let dxdy = dr2 * xy + self.p1x2 * x + self.p2x2 * y;
        let dydy = radial + dr2 * yy + self.p1x6 * y + self.p2x2 * x;
        (f, [dxdx, dxdy, dxdy, dydy])
    }

    /// One Newton step from (x0, y0) towards the undistorted point of (xd, yd), and the inverse
    /// Jacobian at the start for chord steps; `None` where the Jacobian is (nearly) singular.
    #[inline(always)]
    fn newton_step(&self, xd: T, yd: T, x0: T, y0: T) -> Option<(T, T, [T; 4])> {
        let ((fx, fy), j) = self.apply_with_jacobian(x0, y0);
        let det = j[0] * j[3] - j[1] * j[1];
        let ad = det.abs();
        if !ad.all_in(1e-12, Real::INFINITY) {
            return None;
        }
        let inv = T::from(1.0) / det;
        let off = -j[1] * inv;
        let ji = [j[3] * inv, off, off, j[0] * inv];
        let (ex, ey) = (fx - xd, fy - yd);
        Some((
            x0 - (ji[0] * ex + ji[1] * ey),
            y0 - (ji[2] * ex + ji[3] * ey),
            ji,
        ))
    }

    /// One chord step (Newton with a fixed inverse Jacobian): the new point and the step taken.
    #[inline(always)]
    fn chord_step(&self, xd: T, yd: T, x: T, y: T, ji: &[T; 4]) -> (T, T, T, T) {
        let (fx, fy) = self.apply(x, y);
        let (ex, ey) = (fx - xd, fy - yd);
        let (dx, dy) = (ji[0] * ex + ji[1] * ey, ji[2] * ex + ji[3] * ey);
        (x - dx, y - dy, dx, dy)
    }
}

/// A pinhole camera with lens distortion.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: Real,
    pub fy: Real,
    pub cx: Real,
    pub cy: Real,
    #[serde(default)]
    pub distortion: Distortion,
}

impl Camera {
    /// The 3x3 intrinsic matrix K.
    pub fn k(&self) -> Mat3 {
        Mat3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Raw pixel to undistorted normalised coordinates.
    #[inline]
    pub fn undistort(&self, u: Real, v: Real) -> Option<Vec2> {
        let xd = (u - self.cx) / self.fx;
        let yd = (v - self.cy) / self.fy;
        self.distortion.remove(xd, yd).map(|(x, y)| Vec2::new(x, y))
    }

    /// Undistorted normalised coordinates to the raw pixel.
    #[inline]
    pub fn distort(&self, n: Vec2) -> Vec2 {
        let (xd, yd) = self.distortion.apply(n.x, n.y);
        Vec2::new(self.fx * xd + self.cx, self.fy * yd + self.cy)
    }

    /// Unit ray direction in the camera frame for a raw pixel (MODEL.md step 1).
    #[inline]
    pub fn ray(&self, u: Real, v: Real) -> Option<Vec3> {
        self.undistort(u, v)
            .map(|n| Vec3::new(n.x, n.y, 1.0).normalize())
    }

    /// Pinhole projection of a camera-frame point, with distortion; `None` behind the camera.
    pub fn project(&self, p: Vec3) -> Option<Vec2> {
        (p.z > 0.0).then(|| self.distort(Vec2::new(p.x / p.z, p.y / p.z)))
    }

    /// True if a pixel centre lies inside the image (half a pixel of margin at each border).
    pub fn contains(&self, px: Vec2) -> bool {
        px.x >= -0.5
            && px.y >= -0.5
            && px.x <= self.width as Real - 0.5
            && px.y <= self.height as Real - 0.5
    }
}

/// Grid spacing (px) of the undistortion start-value table: bilinear interpolation on it is good
/// to ~5e-7 (normalised) for the lenses of this project, so one Newton step finishes.
const LUT_STEP: Real = 4.0;
/// A first Newton step longer than this means the table start was not close: iterate plainly.
const CHORD_START_MAX: Real = 1e-4;
/// Chord steps stop below this; the error left is ~K e0 tol, about 1e-14 (5e-12 px).
const CHORD_STEP_TOL: Real = 1e-9;
const CHORD_MAX_ITERS: usize = 6;
/// The table extends this far (px) beyond the image on each side.
const LUT_MARGIN: Real = 16.0;

/// Fast exact undistortion for one camera: a coarse table of undistorted coordinates gives Newton's
/// method a start good to ~1e-6, so one or two steps reach full precision. Pixels outside the
/// table fall back to the plain iteration.
#[derive(Clone, Debug, PartialEq)]
pub struct Undistorter {
    cam: Camera,
    coeffs: Coeffs<Real>,
    /// (cx, cy) and (1 / fx, 1 / fy): a multiplication is quicker than a division.
    center: F2,
    inv_focal: F2,
    /// No distortion at all: undistortion is the identity.
    identity: bool,
    /// Nodes per table row.
    nx: usize,
    /// Table coordinates (u, v) below these have a cell.
    end: F2,
    /// The table's nodes, row by row: undistorted (x, y) at pixel (-MARGIN + i STEP, -MARGIN +
    /// j STEP), NaN where undefined. A cell's bilinear coefficients are formed from its four
    /// corners at each lookup rather than stored: a quarter of the memory (0.35 MB a 640x480
    /// camera, so both cameras' tables stay in a core's L2 cache; stored, the random lookups of
    /// a batch missed it), the same operations, so the same values.
    nodes: Vec<F2>,
}

impl Undistorter {
    pub fn new(cam: &Camera) -> Self {
        let nx = ((cam.width as Real + 2.0 * LUT_MARGIN) / LUT_STEP).ceil() as usize + 1;
        let ny = ((cam.height as Real + 2.0 * LUT_MARGIN) / LUT_STEP).ceil() as usize + 1;
        let node = |i: usize, j: usize| {
            let u = -LUT_MARGIN + i as Real * LUT_STEP;
            let v = -LUT_MARGIN + j as Real * LUT_STEP;
            F2::from_array(cam.undistort(u, v).map_or([Real::NAN; 2], |n| [n.x, n.y]))
        };
        let nodes: Vec<F2> = (0..ny)
            .flat_map(|j| (0..nx).map(move |i| (i, j)))
            .map(|(i, j)| node(i, j))
            .collect();
        Self {
            cam: *cam,
            coeffs: cam.distortion.coeffs(),
            center: F2::new(cam.cx, cam.cy),
            inv_focal: F2::new(1.0 / cam.fx, 1.0 / cam.fy),
            identity: cam.distortion.is_zero(),
            nx,
            end: F2::new((nx - 1) as Real, (ny - 1) as Real),
            nodes,
        }
    }

    pub fn camera(&self) -> &Camera {
        &self.cam
    }

    /// Raw pixel to undistorted normalised coordinates, as [`Camera::undistort`].
    ///
    /// One Newton step from the table start (error ~K e0^2 ~ 1e-11), then chord steps that reuse
    /// that Jacobian (each multiplies the error by ~K e0 ~ 1e-5) until a step is below
    /// `CHORD_STEP_TOL`. A start that is not close (outside the table) takes the plain iteration.
    #[inline]
    pub fn undistort(&self, u: Real, v: Real) -> Option<Vec2> {
        let (xd, yd, x0, y0) = self.start(u, v);
        if self.identity {
            return Some(Vec2::new(xd, yd));
        }
        let k = &self.coeffs;
        let (mut x, mut y, ji) = k.newton_step(xd, yd, x0, y0)?;
        if (x - x0).abs().max((y - y0).abs()) < CHORD_START_MAX {
            for _ in 0..CHORD_MAX_ITERS {
                let (nx, ny, dx, dy) = k.chord_step(xd, yd, x, y, &ji);
                (x, y) = (nx, ny);
                if dx.abs().max(dy.abs()) < CHORD_STEP_TOL {
                    return Some(Vec2::new(x, y));
                }
            }
        }
        self.cam
            .distortion
            .remove_from(xd, yd, x, y, UNDISTORT_STEP_TOL)
            .map(|(x, y)| Vec2::new(x, y))
    }

    /// Distorted normalised coordinates and the table's start value for Newton's method.
    #[inline]
    pub fn start(&self, u: Real, v: Real) -> (Real, Real, Real, Real) {
        let d = (F2::new(u, v) - self.center) * self.inv_focal;
        let (xd, yd) = (d.lo(), d.hi());
        match self.table(F2::new(u, v)) {
            Some(n) if n.lo().is_finite() && n.hi().is_finite() => (xd, yd, n.lo(), n.hi()),
            _ => (xd, yd, xd, yd),
        }
    }

    /// The table's bilinear start (x, y) for a raw pixel; `None` outside the table, NaN lanes
    /// where a corner of its cell is undefined.
    #[inline(always)]
    fn table(&self, uv: F2) -> Option<F2> {
        // STEP is a power of two: the multiplication is exact.
        let g = (uv + LUT_MARGIN) * (1.0 / LUT_STEP);
        if !(F2::splat(0.0).le(g) & g.lt(self.end)).all() {
            return None;
        }
        let (ij, f) = g.split_int();
        let k = ij[1] as usize * self.nx + ij[0] as usize;
        let (a, b) = (*self.nodes.get(k)?, *self.nodes.get(k + 1)?);
        let (c, d) = (
            *self.nodes.get(k + self.nx)?,
            *self.nodes.get(k + self.nx + 1)?,
        );
        let (fx, fy) = (F2::splat(f.lo()), F2::splat(f.hi()));
        Some(a + fx * (b - a) + fy * ((c - a) + fx * ((d - c) - (b - a))))
    }
}

/// Undistortion of both cameras of a pair in lanes (left = lane 0, right = lane 1): the table
/// starts, then the Newton and chord steps of both pixels together, with the same arithmetic as
/// [`Undistorter::undistort`] so the results are the same. A pair that needs more than one chord
/// step in either camera (or has no table start) goes through the cameras one by one.
#[derive(Clone, Debug, PartialEq)]
pub struct UndistortPair {
    sides: [Undistorter; 2],
    coeffs: Coeffs<F2>,
    /// Principal points and inverse focal lengths in lanes.
    cx: F2,
    cy: F2,
    ifx: F2,
    ify: F2,
    /// Both cameras have distortion (otherwise the one-by-one path's identity shortcut applies).
    lanes: bool,
}

impl UndistortPair {
    pub fn new(left: &Camera, right: &Camera) -> Self {
        let (l, r) = (&left.distortion, &right.distortion);
        Self {
            sides: [Undistorter::new(left), Undistorter::new(right)],
            coeffs: Coeffs::new(
                F2::new(l.k1, r.k1),
                F2::new(l.k2, r.k2),
                F2::new(l.p1, r.p1),
                F2::new(l.p2, r.p2),
                F2::new(l.k3, r.k3),
            ),
            cx: F2::new(left.cx, right.cx),
            cy: F2::new(left.cy, right.cy),
            ifx: F2::new(1.0 / left.fx, 1.0 / right.fx),
            ify: F2::new(1.0 / left.fy, 1.0 / right.fy),
            lanes: !l.is_zero() && !r.is_zero(),
        }
    }

    /// One camera's undistorter: 0 left, 1 right.
    pub fn side(&self, i: usize) -> &Undistorter {
        &self.sides[i]
    }

    /// Raw pixels `[ul, vl, ur, vr]` to undistorted normalised coordinates `(x, y)`, each with the
    /// left camera in lane 0 and the right in lane 1; `None` if either pixel has none.
    #[inline]
    pub fn undistort(&self, px: &[Real; 4]) -> Option<(F2, F2)> {
        self.undistort_lanes(std::slice::from_ref(px))
    }

    /// [`Self::undistort`] of `V::PAIRS` pairs into lanes (pair k in lanes 2k and 2k + 1),
    /// each pair's values the ones it gets alone. `None` if any pair has none.
    #[inline(always)]
    pub fn undistort_lanes<V: PairLanes>(&self, px: &[[Real; 4]]) -> Option<(V, V)> {
        const { assert!(V::PAIRS <= MAX_PAIRS) };
        debug_assert_eq!(px.len(), V::PAIRS);
        if let Some(xy) = self.lanes_fast(px) {
            return Some(xy);
        }
        let mut xy = [(F2::default(), F2::default()); MAX_PAIRS];
        for (xy, px) in xy.iter_mut().zip(px) {
            *xy = if V::PAIRS == 1 {
                let l = self.sides[0].undistort(px[0], px[1])?;
                let r = self.sides[1].undistort(px[2], px[3])?;
                (F2::new(l.x, r.x), F2::new(l.y, r.y))
            } else {
                self.undistort(px)?
            };
        }
        Some((V::from_pairs(|k| xy[k].0), V::from_pairs(|k| xy[k].1)))
    }

    #[inline(always)]
    fn lanes_fast<V: PairLanes>(&self, px: &[[Real; 4]]) -> Option<(V, V)> {
        if !self.lanes {
            return None;
        }
        let [l, r] = &self.sides;
        // Per pair: the table starts (x0, y0), then (ul, ur) and (vl, vr).
        let mut at = [[F2::default(); 4]; MAX_PAIRS];
        for (at, px) in at.iter_mut().zip(px) {
            let (pl, pr) = (F2::new(px[0], px[1]), F2::new(px[2], px[3]));
            let (tl, tr) = (l.table(pl)?, r.table(pr)?);
            *at = [
                F2::lows(tl, tr),
                F2::highs(tl, tr),
                F2::lows(pl, pr),
                F2::highs(pl, pr),
            ];
        }
        let lanes = |i: usize| V::from_pairs(|k| at[k][i]);
        let (x0, y0) = (lanes(0), lanes(1));
        // NaN starts fail the comparisons below and take the one-by-one path.
        let xd = (lanes(2) - V::from_pair(self.cx)) * V::from_pair(self.ifx);
        let yd = (lanes(3) - V::from_pair(self.cy)) * V::from_pair(self.ify);
        let k = self.coeffs.map(V::from_pair);
        let (x1, y1, ji) = k.newton_step(xd, yd, x0, y0)?;
        let start_max = V::splat(CHORD_START_MAX);
        if !V::all((x1 - x0).abs().lt(start_max) & (y1 - y0).abs().lt(start_max)) {
            return None;
        }
        let (x2, y2, dx, dy) = k.chord_step(xd, yd, x1, y1, &ji);
        let tol = V::splat(CHORD_STEP_TOL);
        V::all(dx.abs().lt(tol) & dy.abs().lt(tol)).then_some((x2, y2))
    }
}

/// Two cameras; `rotation` and `translation` take right-camera coordinates to left-camera coordinates
/// (`X_left = R X_right + T`), so `translation` is the right camera centre in the left frame (mm).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StereoRig {
    pub left: Camera,
    pub right: Camera,
    pub rotation: Mat3,
    pub translation: Vec3,
}

impl StereoRig {
    pub fn baseline(&self) -> Real {
        self.translation.norm()
    }

    /// A left-frame point in right-camera coordinates.
    pub fn to_right(&self, p_left: Vec3) -> Vec3 {
        self.rotation.transpose() * (p_left - self.translation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn strong() -> Camera {
        Camera {
            width: 640,
            height: 480,
            fx: 420.0,
            fy: 418.0,
            cx: 322.0,
            cy: 238.5,
            distortion: Distortion {
                k1: -0.28,
                k2: 0.09,
                p1: 0.0012,
                p2: -0.0008,
                k3: -0.012,
            },
        }
    }

    #[test]
    fn undistort_then_distort_round_trips_to_1e9_px_over_the_image() {
        let cam = strong();
        let mut worst: f64 = 0.0;
        for iv in 0..=48 {
            for iu in 0..=64 {
                let (u, v) = (iu as f64 * 10.0 - 0.5, iv as f64 * 10.0 - 0.5);
                let n = cam.undistort(u, v).expect("undistort");
                let back = cam.distort(n);
                worst = worst.max((back.x - u).abs().max((back.y - v).abs()));
            }
        }
        assert!(worst < 1e-9, "worst round-trip error {worst} px");
    }

    #[test]
    fn table_started_undistortion_agrees_with_the_plain_iteration() {
        let cam = strong();
        let fast = Undistorter::new(&cam);
        let mut rng = crate::geometry::math::Rng::new(4);
        let mut worst: f64 = 0.0;
        for _ in 0..20_000 {
            let (u, v) = (rng.range(-40.0, 680.0), rng.range(-40.0, 520.0));
            let a = cam.undistort(u, v).unwrap();
            let b = fast.undistort(u, v).unwrap();
            worst = worst.max((a - b).amax());
            let back = cam.distort(b);
            assert!((back.x - u).abs() < 1e-9 && (back.y - v).abs() < 1e-9);
        }
        assert!(worst < 1e-12, "table start changes the result by {worst}");
    }

    #[test]
    fn pair_undistortion_is_each_cameras_own_to_the_bit() {
        let left = strong();
        let right = Camera {
            fx: 415.0,
            cx: 318.0,
            distortion: Distortion {
                k1: -0.21,
                p2: 0.0011,
                ..left.distortion
            },
            ..left
        };
        let pair = UndistortPair::new(&left, &right);
        let mut rng = crate::geometry::math::Rng::new(9);
        // Beyond the table's margin too, where the pair takes the one-by-one path.
        for _ in 0..20_000 {
            let px = [
                rng.range(-60.0, 700.0),
                rng.range(-60.0, 540.0),
                rng.range(-60.0, 700.0),
                rng.range(-60.0, 540.0),
            ];
            let l = pair.side(0).undistort(px[0], px[1]);
            let r = pair.side(1).undistort(px[2], px[3]);
            let got = pair.undistort(&px);
            match (l, r, got) {
                (Some(l), Some(r), Some((x, y))) => {
                    assert_eq!(x.to_array(), [l.x, r.x], "x at {px:?}");
                    assert_eq!(y.to_array(), [l.y, r.y], "y at {px:?}");
                }
                (l, r, got) => assert!(
                    (l.is_none() || r.is_none()) && got.is_none(),
                    "{px:?}: {l:?} {r:?} {got:?}"
                ),
            }
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let d = strong().distortion;
        let (x, y) = (0.31, -0.22);
        let (_, j) = d.apply_with_jacobian(x, y);
        let h = 1e-6;
        let (ax, ay) = d.apply(x + h, y);
        let (bx, by) = d.apply(x - h, y);
        let (cx, cy) = d.apply(x, y + h);
        let (dx, dy) = d.apply(x, y - h);
        let fd = [
            (ax - bx) / (2.0 * h),
            (cx - dx) / (2.0 * h),
            (ay - by) / (2.0 * h),
            (cy - dy) / (2.0 * h),
        ];
        for k in 0..4 {
            assert!(
                (j[k] - fd[k]).abs() < 1e-7,
                "entry {k}: {} vs {}",
                j[k],
                fd[k]
            );
        }
    }

    #[test]
    fn ray_is_unit_and_projects_back() {
        let cam = strong();
        let r = cam.ray(100.0, 400.0).unwrap();
        assert!((r.norm() - 1.0).abs() < 1e-15);
        let px = cam.project(r * 25.0).unwrap();
        assert!((px.x - 100.0).abs() < 1e-9 && (px.y - 400.0).abs() < 1e-9);
    }
}
