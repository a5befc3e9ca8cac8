//! Plane transforms fitted to point pairs by least squares: similarity, affine, homography.

use crate::geometry::math::{Mat3, Real, Vec2};
use nalgebra::{DMatrix, Matrix3, Vector3};

/// A projective plane transform (3 x 3 homogeneous matrix); similarities and affine maps are the
/// special cases with last row (0, 0, 1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transform2(pub Mat3);

/// The model a fit may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Similarity,
    Affine,
    Homography,
}

impl Kind {
    /// Pairs needed for a determined fit.
    pub fn min_pairs(self) -> usize {
        match self {
            Kind::Similarity => 2,
            Kind::Affine => 3,
            Kind::Homography => 4,
        }
    }
}

impl Transform2 {
    pub fn identity() -> Self {
        Self(Mat3::identity())
    }

    /// Scale `s`, rotation `angle` (radians), then translation `t`.
    pub fn similarity(s: Real, angle: Real, t: Vec2) -> Self {
        let (sn, cs) = angle.sin_cos();
        Self(Matrix3::new(
            s * cs,
            -s * sn,
            t.x,
            s * sn,
            s * cs,
            t.y,
            0.0,
            0.0,
            1.0,
        ))
    }

    #[inline]
    pub fn apply(&self, p: &Vec2) -> Vec2 {
        let m = &self.0;
        let w = m[(2, 0)] * p.x + m[(2, 1)] * p.y + m[(2, 2)];
        Vec2::new(
            (m[(0, 0)] * p.x + m[(0, 1)] * p.y + m[(0, 2)]) / w,
            (m[(1, 0)] * p.x + m[(1, 1)] * p.y + m[(1, 2)]) / w,
        )
    }

    /// The mean linear scale (square root of the Jacobian's determinant) at a point.
    pub fn scale_at(&self, p: &Vec2) -> Real {
        let e = 1e-3;
        let a = self.apply(p);
        let dx = (self.apply(&(p + Vec2::new(e, 0.0))) - a) / e;
        let dy = (self.apply(&(p + Vec2::new(0.0, e))) - a) / e;
        (dx.x * dy.y - dx.y * dy.x).abs().sqrt()
    }

    /// The least-squares transform of `kind` taking `src[i]` to `dst[i]`, or `None` if the pairs
    /// do not determine one.
    pub fn fit(kind: Kind, src: &[Vec2], dst: &[Vec2]) -> Option<Self> {
        if src.len() != dst.len() || src.len() < kind.min_pairs() {
            return None;
        }
        let t = match kind {
            Kind::Similarity => fit_similarity(src, dst),
            Kind::Affine => fit_affine(src, dst),
            Kind::Homography => fit_homography(src, dst),
        }?;
        t.0.iter().all(|v| v.is_finite()).then_some(t)
    }
}

fn mean(p: &[Vec2]) -> Vec2 {
    p.iter().sum::<Vec2>() / p.len() as Real
}

/// Closed form: with complex numbers z (source) and w (target), w = a z + b.
fn fit_similarity(src: &[Vec2], dst: &[Vec2]) -> Option<Transform2> {
    let (ms, md) = (mean(src), mean(dst));
    let (mut re, mut im, mut nz) = (0.0, 0.0, 0.0);
    for (s, d) in src.iter().zip(dst) {
        let (z, w) = (s - ms, d - md);
        // (w) * conj(z)
        re += w.x * z.x + w.y * z.y;
        im += w.y * z.x - w.x * z.y;
        nz += z.norm_squared();
    }
    if nz <= 1e-12 {
        return None;
    }
    let (a, b) = (re / nz, im / nz);
    let t = md - Vec2::new(a * ms.x - b * ms.y, b * ms.x + a * ms.y);
    Some(Transform2(Matrix3::new(
        a, -b, t.x, b, a, t.y, 0.0, 0.0, 1.0,
    )))
}

fn fit_affine(src: &[Vec2], dst: &[Vec2]) -> Option<Transform2> {
    let (ms, md) = (mean(src), mean(dst));
    let mut ata = nalgebra::Matrix2::<Real>::zeros();
    let mut atu = nalgebra::Vector2::<Real>::zeros();
    let mut atv = nalgebra::Vector2::<Real>::zeros();
    for (s, d) in src.iter().zip(dst) {
        let (z, w) = (s - ms, d - md);
        ata += z * z.transpose();
        atu += z * w.x;
        atv += z * w.y;
    }
    let inv = ata.try_inverse()?;
    let (r0, r1) = (inv * atu, inv * atv);
    let t = md - Vec2::new(r0.dot(&ms), r1.dot(&ms));
    Some(Transform2(Matrix3::new(
        r0.x, r0.y, t.x, r1.x, r1.y, t.y, 0.0, 0.0, 1.0,
    )))
}

/// Normalising similarity (Hartley): centroid to the origin, mean distance sqrt(2).
fn normaliser(p: &[Vec2]) -> Option<Mat3> {
    let m = mean(p);
    let d = p.iter().map(|q| (q - m).norm()).sum::<Real>() / p.len() as Real;
    if d <= 1e-12 {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / d;
    Some(Matrix3::new(
        s,
        0.0,
        -s * m.x,
        0.0,
        s,
        -s * m.y,
        0.0,
        0.0,
        1.0,
    ))
}

/// Normalised direct linear transform.
fn fit_homography(src: &[Vec2], dst: &[Vec2]) -> Option<Transform2> {
    let (ns, nd) = (normaliser(src)?, normaliser(dst)?);
    let n = src.len();
    let mut a = DMatrix::<Real>::zeros(2 * n, 9);
    for (i, (s, d)) in src.iter().zip(dst).enumerate() {
        let p = ns * Vector3::new(s.x, s.y, 1.0);
        let q = nd * Vector3::new(d.x, d.y, 1.0);
        let (x, y, u, v) = (p.x, p.y, q.x, q.y);
        let r1 = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u];
        let r2 = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v];
        for j in 0..9 {
            a[(2 * i, j)] = r1[j];
            a[(2 * i + 1, j)] = r2[j];
        }
    }
    // The null vector of A is the eigenvector of A^T A with the smallest eigenvalue.
    let ata = a.transpose() * &a;
    let eig = nalgebra::SymmetricEigen::new(ata);
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))?;
    let h = eig.eigenvectors.column(k);
    let hn = Matrix3::from_fn(|r, c| h[3 * r + c]);
    let m = nd.try_inverse()? * hn * ns;
    let w = m[(2, 2)];
    if w.abs() < 1e-15 {
        return None;
    }
    Some(Transform2(m / w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Rng;

    fn check(kind: Kind, truth: Transform2) {
        let mut rng = Rng::new(9);
        let src: Vec<Vec2> = (0..40)
            .map(|_| Vec2::new(rng.range(0.0, 640.0), rng.range(0.0, 480.0)))
            .collect();
        let dst: Vec<Vec2> = src.iter().map(|p| truth.apply(p)).collect();
        let t = Transform2::fit(kind, &src, &dst).unwrap();
        for (s, d) in src.iter().zip(&dst) {
            assert!((t.apply(s) - d).norm() < 1e-6, "{kind:?}");
        }
    }

    #[test]
    fn fits_recover_exact_transforms() {
        check(
            Kind::Similarity,
            Transform2::similarity(1.13, 0.2, Vec2::new(30.0, -12.0)),
        );
        let aff = Transform2(Matrix3::new(
            1.1, 0.05, 4.0, -0.03, 0.92, 7.0, 0.0, 0.0, 1.0,
        ));
        check(Kind::Affine, aff);
        let h = Transform2(Matrix3::new(
            1.05, 0.02, 3.0, -0.01, 0.97, -5.0, 2e-5, -3e-5, 1.0,
        ));
        check(Kind::Homography, h);
    }
}

/// A smooth residual warp: a bivariate polynomial of degree 3 in normalised coordinates, one per
/// output coordinate (10 terms each), added to another transform's output.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Poly3 {
    center: Vec2,
    inv_scale: Real,
    cu: [Real; 10],
    cv: [Real; 10],
}

impl Poly3 {
    pub fn zero() -> Self {
        Self {
            center: Vec2::zeros(),
            inv_scale: 1.0,
            cu: [0.0; 10],
            cv: [0.0; 10],
        }
    }

    #[inline]
    fn terms(&self, p: &Vec2) -> [Real; 10] {
        let q = (p - self.center) * self.inv_scale;
        let (x, y) = (q.x, q.y);
        [
            1.0,
            x,
            y,
            x * x,
            x * y,
            y * y,
            x * x * x,
            x * x * y,
            x * y * y,
            y * y * y,
        ]
    }

    #[inline]
    pub fn apply(&self, p: &Vec2) -> Vec2 {
        let t = self.terms(p);
        let (mut u, mut v) = (0.0, 0.0);
        for ((tk, cu), cv) in t.iter().zip(&self.cu).zip(&self.cv) {
            u += cu * tk;
            v += cv * tk;
        }
        Vec2::new(u, v)
    }

    /// The least-squares warp with `at[i] -> residual[i]`, damped slightly (ridge) so sparse
    /// corners of the layout cannot swing it; `None` with fewer than 20 pairs.
    pub fn fit(at: &[Vec2], residual: &[Vec2]) -> Option<Self> {
        if at.len() != residual.len() || at.len() < 20 {
            return None;
        }
        let center = mean(at);
        let spread = (at.iter().map(|p| (p - center).norm_squared()).sum::<Real>()
            / at.len() as Real)
            .sqrt();
        if spread <= 1e-9 {
            return None;
        }
        let mut w = Self {
            center,
            inv_scale: 1.0 / spread,
            ..Self::zero()
        };
        let mut ata = nalgebra::SMatrix::<Real, 10, 10>::zeros();
        let mut bu = nalgebra::SVector::<Real, 10>::zeros();
        let mut bv = nalgebra::SVector::<Real, 10>::zeros();
        for (p, r) in at.iter().zip(residual) {
            let t = nalgebra::SVector::<Real, 10>::from(w.terms(p));
            ata += t * t.transpose();
            bu += t * r.x;
            bv += t * r.y;
        }
        let ridge = 1e-6 * ata.trace() / 10.0;
        for k in 0..10 {
            ata[(k, k)] += ridge;
        }
        let chol = ata.cholesky()?;
        let (su, sv) = (chol.solve(&bu), chol.solve(&bv));
        for k in 0..10 {
            w.cu[k] = su[k];
            w.cv[k] = sv[k];
        }
        Some(w)
    }
}
