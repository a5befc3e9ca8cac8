//! Pinhole cameras with Brown-Conrady (`plumb_bob`) distortion, and the stereo rig.
//!
//! Pixel convention: (0, 0) is the centre of the top-left pixel, u right, v down (OpenCV's and ROS's).
//! Normalised coordinates are (x, y) = ((u - cx) / fx, (v - cy) / fy) before distortion is removed.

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

    /// Distorts undistorted normalised coordinates.
    #[inline]
    pub fn apply(&self, x: Real, y: Real) -> (Real, Real) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        (xd, yd)
    }

    /// Distorted coordinates and the 2x2 Jacobian d(xd, yd) / d(x, y), row-major.
    #[inline]
    pub fn apply_with_jacobian(&self, x: Real, y: Real) -> ((Real, Real), [Real; 4]) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        // d(radial)/d(r2)
        let dr = self.k1 + r2 * (2.0 * self.k2 + 3.0 * r2 * self.k3);
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        let dxdx = radial + x * dr * 2.0 * x + 2.0 * self.p1 * y + self.p2 * 6.0 * x;
        let dxdy = x * dr * 2.0 * y + 2.0 * self.p1 * x + self.p2 * 2.0 * y;
        let dydx = y * dr * 2.0 * x + self.p1 * 2.0 * x + 2.0 * self.p2 * y;
        let dydy = radial + y * dr * 2.0 * y + self.p1 * 6.0 * y + 2.0 * self.p2 * x;
        ((xd, yd), [dxdx, dxdy, dydx, dydy])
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
        let (mut x, mut y) = (x0, y0);
        for _ in 0..UNDISTORT_MAX_ITERS {
            let ((fx, fy), j) = self.apply_with_jacobian(x, y);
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
        let (fx, fy) = self.apply(x, y);
        ((fx - xd).abs().max((fy - yd).abs()) < 1e-12).then_some((x, y))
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
    /// No distortion at all: undistortion is the identity.
    identity: bool,
    nx: usize,
    ny: usize,
    /// Undistorted (x, y) at pixel (-MARGIN + i STEP, -MARGIN + j STEP); NaN where undefined.
    grid: Vec<[Real; 2]>,
}

impl Undistorter {
    pub fn new(cam: &Camera) -> Self {
        let nx = ((cam.width as Real + 2.0 * LUT_MARGIN) / LUT_STEP).ceil() as usize + 1;
        let ny = ((cam.height as Real + 2.0 * LUT_MARGIN) / LUT_STEP).ceil() as usize + 1;
        let mut grid = Vec::with_capacity(nx * ny);
        for j in 0..ny {
            for i in 0..nx {
                let u = -LUT_MARGIN + i as Real * LUT_STEP;
                let v = -LUT_MARGIN + j as Real * LUT_STEP;
                grid.push(cam.undistort(u, v).map_or([Real::NAN; 2], |n| [n.x, n.y]));
            }
        }
        Self {
            cam: *cam,
            identity: cam.distortion.is_zero(),
            nx,
            ny,
            grid,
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
        let dist = &self.cam.distortion;
        if self.identity {
            return Some(Vec2::new(xd, yd));
        }
        let ((fx, fy), j) = dist.apply_with_jacobian(x0, y0);
        let det = j[0] * j[3] - j[1] * j[2];
        if !(det.abs() >= 1e-12 && det.is_finite()) {
            return None;
        }
        let inv = 1.0 / det;
        let ji = [j[3] * inv, -j[1] * inv, -j[2] * inv, j[0] * inv];
        let (ex, ey) = (fx - xd, fy - yd);
        let (mut x, mut y) = (
            x0 - (ji[0] * ex + ji[1] * ey),
            y0 - (ji[2] * ex + ji[3] * ey),
        );
        if (x - x0).abs().max((y - y0).abs()) < CHORD_START_MAX {
            for _ in 0..CHORD_MAX_ITERS {
                let (fx, fy) = dist.apply(x, y);
                let (ex, ey) = (fx - xd, fy - yd);
                let (dx, dy) = (ji[0] * ex + ji[1] * ey, ji[2] * ex + ji[3] * ey);
                x -= dx;
                y -= dy;
                if dx.abs().max(dy.abs()) < CHORD_STEP_TOL {
                    return Some(Vec2::new(x, y));
                }
            }
        }
        dist.remove_from(xd, yd, x, y, UNDISTORT_STEP_TOL)
            .map(|(x, y)| Vec2::new(x, y))
    }

    /// Distorted normalised coordinates and the table's start value for Newton's method.
    #[inline]
    pub fn start(&self, u: Real, v: Real) -> (Real, Real, Real, Real) {
        let c = &self.cam;
        let xd = (u - c.cx) / c.fx;
        let yd = (v - c.cy) / c.fy;
        let gx = (u + LUT_MARGIN) / LUT_STEP;
        let gy = (v + LUT_MARGIN) / LUT_STEP;
        let (x0, y0) =
            if gx >= 0.0 && gy >= 0.0 && gx < (self.nx - 1) as Real && gy < (self.ny - 1) as Real {
                let (i, j) = (gx as usize, gy as usize);
                let (fx, fy) = (gx - i as Real, gy - j as Real);
                let k = j * self.nx + i;
                let (a, b, cc, d) = (
                    self.grid[k],
                    self.grid[k + 1],
                    self.grid[k + self.nx],
                    self.grid[k + self.nx + 1],
                );
                let w = [
                    (1.0 - fx) * (1.0 - fy),
                    fx * (1.0 - fy),
                    (1.0 - fx) * fy,
                    fx * fy,
                ];
                (
                    w[0] * a[0] + w[1] * b[0] + w[2] * cc[0] + w[3] * d[0],
                    w[0] * a[1] + w[1] * b[1] + w[2] * cc[1] + w[3] * d[1],
                )
            } else {
                (xd, yd)
            };
        if x0.is_finite() && y0.is_finite() {
            (xd, yd, x0, y0)
        } else {
            (xd, yd, xd, yd)
        }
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
