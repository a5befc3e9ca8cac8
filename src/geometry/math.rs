//! Scalar and vector aliases, named tolerances and a seeded random generator, decided once for the
//! whole crate. Geometry is f64 millimetres throughout.

pub type Real = f64;
pub type Vec3 = nalgebra::Vector3<f64>;
pub type Vec2 = nalgebra::Vector2<f64>;
pub type Mat3 = nalgebra::Matrix3<f64>;
pub type Mat3x2 = nalgebra::Matrix3x2<f64>;
pub type Iso3 = nalgebra::Isometry3<f64>;
pub type Rot3 = nalgebra::Rotation3<f64>;
pub type UnitQuat = nalgebra::UnitQuaternion<f64>;

/// Smallest ray parameter (mm) accepted for a new intersection, so a ray leaving a surface does not
/// hit the same surface again at its own origin.
pub const T_MIN: Real = 1e-7;

/// Rays closer to parallel than this (|r_l x r_r|^2) give no stereo point.
pub const PARALLEL_EPS: Real = 1e-14;

/// A ray with origin and unit direction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin: Vec3,
    pub dir: Vec3,
}

impl Ray {
    pub fn new(origin: Vec3, dir: Vec3) -> Self {
        Self { origin, dir }
    }
    pub fn at(&self, t: Real) -> Vec3 {
        self.origin + self.dir * t
    }
}

/// SplitMix64: a tiny, well-tested generator whose output never changes with a dependency upgrade,
/// so simulations and tests stay bit-for-bit deterministic for a seed.
#[derive(Clone, Debug)]
pub struct Rng {
    state: u64,
    spare_normal: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self {
            state: seed ^ 0x9E37_79B9_7F4A_7C15,
            spare_normal: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.uniform() * n as f64) as usize).min(n.saturating_sub(1))
    }

    /// Standard normal (Box-Muller, caching the second value).
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (2.0 * std::f64::consts::PI * u2).sin_cos();
        self.spare_normal = Some(r * s);
        r * c
    }
}

/// Rotation from a Rodrigues (axis times angle, radians) vector.
pub fn rodrigues(v: Vec3) -> Rot3 {
    Rot3::from_scaled_axis(v)
}

/// Tolerance on the orthonormality of a rotation matrix given in a file (`|R^T R - I|`, largest
/// entry).
pub const ROTATION_TOL: Real = 1e-6;

/// Checks a rotation matrix is orthonormal (to [`ROTATION_TOL`]) with determinant +1.
pub fn check_rotation(m: &Mat3) -> Result<(), String> {
    let err = (m.transpose() * m - Mat3::identity()).amax();
    if err.is_nan() || err >= ROTATION_TOL {
        return Err(format!(
            "rotation is not orthonormal (|R^T R - I| = {err:.2e})"
        ));
    }
    if m.determinant() < 0.0 {
        return Err("rotation has determinant -1 (a reflection)".into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rng_is_deterministic_and_roughly_normal() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
        let mut r = Rng::new(1);
        let n = 20000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }

    #[test]
    fn check_rotation_accepts_rotations_only() {
        assert!(check_rotation(&rodrigues(Vec3::new(0.1, -0.2, 0.3)).into_inner()).is_ok());
        let reflection = Mat3::from_diagonal(&Vec3::new(1.0, 1.0, -1.0));
        assert!(check_rotation(&reflection)
            .unwrap_err()
            .contains("reflection"));
        for m in [Mat3::identity() * 1.001, Mat3::identity() * Real::NAN] {
            assert!(check_rotation(&m).unwrap_err().contains("not orthonormal"));
        }
    }
}
