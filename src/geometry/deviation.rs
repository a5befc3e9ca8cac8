//! Low-order shape deviations of a curved refracting surface (a manufactured shell is not exactly
//! its design sphere or ellipsoid): the deviated surface is `r = rho(w) + delta(w)` about the
//! dome's centre, `w` the unit direction from the centre, `rho` the design shape's radius along
//! `w`, and `delta(w) = sum_k c_k Y_k(w)` over the twelve real spherical harmonics of degrees 2
//! and 3, each scaled to mean square 1 over the sphere (so coefficients of RMS `s / sqrt(12)`
//! give a surface RMS `s`). Degrees 0 and 1 are left out on purpose: a uniform change of radius
//! and a shift of the centre are the design's own parameters (radius, pose of {S}).
//!
//! The harmonics are written here as explicit polynomials with analytic gradients; the simulator
//! has its own implementation of the same basis (`sim::sensor`), and tests compare the two, so
//! the reconstruction is not checked against the code it runs.

use super::math::{Mat3, Real, Vec3};
use serde::{Deserialize, Serialize};

/// Number of deviation terms (degrees 2 and 3).
pub const TERMS: usize = 12;

/// Coefficients (mm) of the deviation, in the basis order of [`basis`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ShellDeviation {
    pub coefficients: [Real; TERMS],
}

impl ShellDeviation {
    pub fn new(coefficients: [Real; TERMS]) -> Self {
        Self { coefficients }
    }

    /// True if every coefficient is zero (the design shape itself).
    pub fn is_zero(&self) -> bool {
        self.coefficients.iter().all(|&c| c == 0.0)
    }

    /// RMS of the deviation over the whole sphere (the basis is orthonormal in mean square).
    pub fn rms(&self) -> Real {
        self.coefficients.iter().map(|c| c * c).sum::<Real>().sqrt()
    }

    /// delta(w) and the gradient of its polynomial extension at a unit direction (local frame).
    #[inline]
    pub fn eval(&self, w: &Vec3) -> (Real, Vec3) {
        let (y, g) = basis(w);
        let mut v = 0.0;
        let mut grad = Vec3::zeros();
        for k in 0..TERMS {
            v += self.coefficients[k] * y[k];
            grad += g[k] * self.coefficients[k];
        }
        (v, grad)
    }
}

/// The twelve harmonics at `w` and the gradients of their polynomial extensions. Order: degree 2
/// as m = -2, -1, 0, 1, 2 (xy, yz, 3z^2 - 1, xz, x^2 - y^2), then degree 3 as m = -3..3
/// ((3x^2 - y^2) y, xyz, y (5z^2 - 1), 5z^3 - 3z, x (5z^2 - 1), (x^2 - y^2) z, (x^2 - 3y^2) x).
/// Normalisation sqrt(4 pi) N_lm makes each mean square 1 over the unit sphere.
#[inline]
pub fn basis(w: &Vec3) -> ([Real; TERMS], [Vec3; TERMS]) {
    let (x, y, z) = (w.x, w.y, w.z);
    let s15 = 15f64.sqrt();
    let s5h = 0.5 * 5f64.sqrt();
    let s15h = 0.5 * s15;
    let s70q = 0.25 * 70f64.sqrt();
    let s105 = 105f64.sqrt();
    let s42q = 0.25 * 42f64.sqrt();
    let s7h = 0.5 * 7f64.sqrt();
    let s105h = 0.5 * s105;
    let v = [
        s15 * x * y,
        s15 * y * z,
        s5h * (3.0 * z * z - 1.0),
        s15 * x * z,
        s15h * (x * x - y * y),
        s70q * (3.0 * x * x - y * y) * y,
        s105 * x * y * z,
        s42q * y * (5.0 * z * z - 1.0),
        s7h * (5.0 * z * z * z - 3.0 * z),
        s42q * x * (5.0 * z * z - 1.0),
        s105h * (x * x - y * y) * z,
        s70q * (x * x - 3.0 * y * y) * x,
    ];
    let g = [
        Vec3::new(y, x, 0.0) * s15,
        Vec3::new(0.0, z, y) * s15,
        Vec3::new(0.0, 0.0, 6.0 * z) * s5h,
        Vec3::new(z, 0.0, x) * s15,
        Vec3::new(2.0 * x, -2.0 * y, 0.0) * s15h,
        Vec3::new(6.0 * x * y, 3.0 * x * x - 3.0 * y * y, 0.0) * s70q,
        Vec3::new(y * z, x * z, x * y) * s105,
        Vec3::new(0.0, 5.0 * z * z - 1.0, 10.0 * y * z) * s42q,
        Vec3::new(0.0, 0.0, 15.0 * z * z - 3.0) * s7h,
        Vec3::new(5.0 * z * z - 1.0, 0.0, 10.0 * x * z) * s42q,
        Vec3::new(2.0 * x * z, -2.0 * y * z, x * x - y * y) * s105h,
        Vec3::new(3.0 * x * x - 3.0 * y * y, -6.0 * x * y, 0.0) * s70q,
    ];
    (v, g)
}

/// The design radius about the centre: a sphere's constant, or a central quadric's
/// `sqrt(k / w^T A w)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Radial {
    Sphere(Real),
    Quadric { a: Mat3, k: Real },
}

/// A deviated dome posed in the left camera frame: the implicit function
/// `g(p) = |p - c| - rho(w) - delta(R^T w)` with `w = (p - c) / |p - c|`, `R` the local-to-left
/// rotation in which the harmonics are written.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct WorldDeviation {
    pub center: Vec3,
    pub rot: Mat3,
    pub radial: Radial,
    pub deviation: ShellDeviation,
}

/// Newton iterations allowed for the deviated hit; from the design hit it takes 2-4.
const MAX_NEWTON: usize = 20;
/// Newton stops once a step is below this (mm).
const NEWTON_TOL: Real = 1e-12;

impl WorldDeviation {
    /// g(p) and its gradient (left frame).
    #[inline]
    pub fn implicit(&self, p: &Vec3) -> (Real, Vec3) {
        let v = p - self.center;
        let r = v.norm();
        let w = v / r;
        let (rho, grho) = match self.radial {
            Radial::Sphere(radius) => (radius, Vec3::zeros()),
            Radial::Quadric { a, k } => {
                let aw = a * w;
                let q = w.dot(&aw);
                let rho = (k / q).sqrt();
                (rho, aw * (-rho / q))
            }
        };
        let (d, gl) = self.deviation.eval(&(self.rot.transpose() * w));
        let gw = grho + self.rot * gl;
        // d/dp of f(p / |p|) is (I - w w^T) grad f / r.
        let tangential = (gw - w * w.dot(&gw)) / r;
        (r - rho - d, w - tangential)
    }

    /// The ray parameter of the deviated surface's hit, by Newton's method from `t0` (the design
    /// surface's hit); `None` if it does not converge or runs behind the origin.
    #[inline]
    pub fn refine(&self, o: &Vec3, d: &Vec3, t0: Real) -> Option<(Real, Vec3)> {
        let mut t = t0;
        for _ in 0..MAX_NEWTON {
            let (g, grad) = self.implicit(&(o + d * t));
            let dg = grad.dot(d);
            if dg.abs() < 1e-12 || !g.is_finite() {
                return None;
            }
            let step = g / dg;
            t -= step;
            if step.abs() < NEWTON_TOL {
                let (_, grad) = self.implicit(&(o + d * t));
                return (t > super::math::T_MIN).then_some((t, grad));
            }
        }
        None
    }

    /// Hessian of g at a point, by central differences of the analytic gradient (only the
    /// derivative tracer needs it; h = 1e-5 mm keeps truncation and rounding near 1e-10).
    pub fn hessian(&self, p: &Vec3) -> Mat3 {
        let h = 1e-5;
        let mut m = Mat3::zeros();
        for i in 0..3 {
            let mut e = Vec3::zeros();
            e[i] = h;
            let col = (self.implicit(&(p + e)).1 - self.implicit(&(p - e)).1) / (2.0 * h);
            m.set_column(i, &col);
        }
        // Symmetrise: the exact Hessian is symmetric, the differences nearly so.
        (m + m.transpose()) * 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Nearly uniform points on the unit sphere (a Fibonacci lattice).
    fn sphere_points(n: usize) -> Vec<Vec3> {
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let z = 1.0 - (2.0 * i as f64 + 1.0) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let a = golden * i as f64;
                Vec3::new(r * a.cos(), r * a.sin(), z)
            })
            .collect()
    }

    #[test]
    fn basis_is_orthonormal_in_mean_square() {
        let pts = sphere_points(40_000);
        let mut gram = [[0.0; TERMS]; TERMS];
        for w in &pts {
            let (y, _) = basis(w);
            for i in 0..TERMS {
                for j in 0..TERMS {
                    gram[i][j] += y[i] * y[j] / pts.len() as f64;
                }
            }
        }
        for (i, row) in gram.iter().enumerate() {
            for (j, &g) in row.iter().enumerate() {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((g - want).abs() < 2e-3, "<Y{i}, Y{j}> = {g}");
            }
        }
    }

    #[test]
    fn gradients_match_differences() {
        let w = Vec3::new(0.3, -0.5, 0.8).normalize();
        let (_, g) = basis(&w);
        let h = 1e-6;
        for i in 0..3 {
            let mut e = Vec3::zeros();
            e[i] = h;
            let (a, _) = basis(&(w + e));
            let (b, _) = basis(&(w - e));
            for k in 0..TERMS {
                let fd = (a[k] - b[k]) / (2.0 * h);
                assert!((fd - g[k][i]).abs() < 1e-7, "term {k} axis {i}");
            }
        }
    }

    #[test]
    fn harmonics_of_degree_l_are_eigenfunctions_of_the_laplacian() {
        // On the sphere, Delta Y = -l (l + 1) Y; checked with a tangential finite-difference
        // Laplacian, which knows nothing of the polynomial forms.
        let w = Vec3::new(-0.2, 0.4, 0.9).normalize();
        let e1 = w.cross(&Vec3::x()).normalize();
        let e2 = w.cross(&e1);
        let h = 1e-3;
        let at = |a: Real, b: Real| basis(&(w * (1.0 - a * a - b * b).sqrt() + e1 * a + e2 * b)).0;
        let c = basis(&w).0;
        let (p1, m1, p2, m2) = (at(h, 0.0), at(-h, 0.0), at(0.0, h), at(0.0, -h));
        for k in 0..TERMS {
            let lap = (p1[k] + m1[k] + p2[k] + m2[k] - 4.0 * c[k]) / (h * h);
            let l = if k < 5 { 2.0 } else { 3.0 };
            assert!(
                (lap + l * (l + 1.0) * c[k]).abs() < 1e-4,
                "term {k}: {lap} vs {}",
                -l * (l + 1.0) * c[k]
            );
        }
    }
}
