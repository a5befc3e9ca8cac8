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

/// Two f64 lanes, the left and the right camera of a pixel pair: the two rays of a pair, traced
/// in lockstep, cost about what one costs, and their square roots and divisions share an
/// instruction. On x86_64 each operation is one SSE2 instruction (SSE2 is part of the baseline, so
/// this needs no CPU detection); elsewhere, a pair of scalars.
#[derive(Clone, Copy)]
pub struct F2(imp::V);

impl Default for F2 {
    fn default() -> Self {
        Self::splat(0.0)
    }
}

impl PartialEq for F2 {
    fn eq(&self, o: &Self) -> bool {
        self.to_array() == o.to_array()
    }
}

impl std::fmt::Debug for F2 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.to_array().fmt(f)
    }
}

impl F2 {
    #[inline(always)]
    pub fn new(a: f64, b: f64) -> Self {
        Self(imp::new(a, b))
    }
    #[inline(always)]
    pub fn splat(a: f64) -> Self {
        Self::new(a, a)
    }
    #[inline(always)]
    pub fn from_array(a: [f64; 2]) -> Self {
        Self(imp::load(a))
    }
    #[inline(always)]
    pub fn to_array(self) -> [f64; 2] {
        imp::store(self.0)
    }
    /// Lane 0.
    #[inline(always)]
    pub fn lo(self) -> f64 {
        imp::lo(self.0)
    }
    /// Lane 1.
    #[inline(always)]
    pub fn hi(self) -> f64 {
        self.swap().lo()
    }
    #[inline(always)]
    pub fn lane(self, i: usize) -> f64 {
        self.to_array()[i]
    }
    /// Lane 0 of each as (a, b).
    #[inline(always)]
    pub fn lows(a: Self, b: Self) -> Self {
        Self(imp::unpacklo(a.0, b.0))
    }
    /// Lane 1 of each as (a, b).
    #[inline(always)]
    pub fn highs(a: Self, b: Self) -> Self {
        Self(imp::unpackhi(a.0, b.0))
    }
    /// The lanes swapped.
    #[inline(always)]
    pub fn swap(self) -> Self {
        Self(imp::swap(self.0))
    }
    #[inline(always)]
    pub fn sqrt(self) -> Self {
        Self(imp::sqrt(self.0))
    }
    #[inline(always)]
    pub fn abs(self) -> Self {
        Self(imp::abs(self.0))
    }
    /// Lane-wise maximum (for finite lanes; which NaN wins is unspecified).
    #[inline(always)]
    pub fn max(self, o: Self) -> Self {
        Self(imp::max(self.0, o.0))
    }
    /// Lane-wise minimum (for finite lanes; which NaN wins is unspecified).
    #[inline(always)]
    pub fn min(self, o: Self) -> Self {
        Self(imp::min(self.0, o.0))
    }
    /// Any lane `<` the same lane of `b`.
    #[inline(always)]
    pub fn any_lt_each(self, b: Self) -> bool {
        imp::any_lt(self.0, b.0)
    }
    /// `self` with the sign of `sign`, lane by lane.
    #[inline(always)]
    pub fn copysign(self, sign: Self) -> Self {
        Self(imp::copysign(self.0, sign.0))
    }
    /// Every lane `< b` (false for NaN).
    #[inline(always)]
    pub fn all_lt(self, b: f64) -> bool {
        imp::all_lt(self.0, Self::splat(b).0)
    }
    /// Every lane `> b` (false for NaN).
    #[inline(always)]
    pub fn all_gt(self, b: f64) -> bool {
        imp::all_lt(Self::splat(b).0, self.0)
    }
    /// Every lane `>= b` (false for NaN).
    #[inline(always)]
    pub fn all_ge(self, b: f64) -> bool {
        imp::all_le(Self::splat(b).0, self.0)
    }
    /// For lanes in [0, 2^31): the integer parts and the fractional parts.
    #[inline(always)]
    pub fn split_int(self) -> ([i32; 2], Self) {
        let (i, f) = imp::trunc(self.0);
        (i, self - Self(f))
    }
}

/// Per-lane truth values of a comparison of [`F2`]s, combined with `&` before one branch.
#[derive(Clone, Copy)]
pub struct M2(imp::V);

impl M2 {
    /// True in both lanes.
    #[inline(always)]
    pub fn all(self) -> bool {
        imp::all_set(self.0)
    }
}

impl std::ops::BitAnd for M2 {
    type Output = M2;
    #[inline(always)]
    fn bitand(self, o: M2) -> M2 {
        M2(imp::and(self.0, o.0))
    }
}

impl F2 {
    /// Lane-wise `self < o` (false for NaN).
    #[inline(always)]
    pub fn lt(self, o: impl Into<F2>) -> M2 {
        M2(imp::cmplt(self.0, o.into().0))
    }
    /// Lane-wise `self <= o` (false for NaN).
    #[inline(always)]
    pub fn le(self, o: impl Into<F2>) -> M2 {
        M2(imp::cmple(self.0, o.into().0))
    }
}

impl From<f64> for F2 {
    #[inline(always)]
    fn from(a: f64) -> Self {
        Self::splat(a)
    }
}

macro_rules! f2_op {
    ($tr:ident, $f:ident) => {
        impl std::ops::$tr for F2 {
            type Output = F2;
            #[inline(always)]
            fn $f(self, o: F2) -> F2 {
                F2(imp::$f(self.0, o.0))
            }
        }
        impl std::ops::$tr<f64> for F2 {
            type Output = F2;
            #[inline(always)]
            fn $f(self, o: f64) -> F2 {
                F2(imp::$f(self.0, F2::splat(o).0))
            }
        }
        impl std::ops::$tr<F2> for f64 {
            type Output = F2;
            #[inline(always)]
            fn $f(self, o: F2) -> F2 {
                F2(imp::$f(F2::splat(self).0, o.0))
            }
        }
    };
}
f2_op!(Add, add);
f2_op!(Sub, sub);
f2_op!(Mul, mul);
f2_op!(Div, div);

impl std::ops::Neg for F2 {
    type Output = F2;
    #[inline(always)]
    fn neg(self) -> F2 {
        F2(imp::neg(self.0))
    }
}

/// SSE2 packed doubles. SAFETY (every `unsafe` below): SSE2 is enabled on every x86_64 target, and
/// the loads and stores go through references to `[f64; 2]`. The blocks are needed for Rust
/// before 1.87, where these intrinsics are `unsafe fn`; later they are safe, hence the allows.
#[cfg(target_arch = "x86_64")]
#[allow(unused_unsafe)]
mod imp {
    use std::arch::x86_64::*;
    pub type V = __m128d;

    #[inline(always)]
    pub fn new(a: f64, b: f64) -> V {
        unsafe { _mm_set_pd(b, a) }
    }
    #[inline(always)]
    pub fn load(a: [f64; 2]) -> V {
        unsafe { _mm_loadu_pd(a.as_ptr()) }
    }
    #[inline(always)]
    pub fn store(v: V) -> [f64; 2] {
        let mut a = [0.0; 2];
        unsafe { _mm_storeu_pd(a.as_mut_ptr(), v) };
        a
    }
    #[inline(always)]
    pub fn lo(v: V) -> f64 {
        unsafe { _mm_cvtsd_f64(v) }
    }
    #[inline(always)]
    pub fn unpacklo(a: V, b: V) -> V {
        unsafe { _mm_unpacklo_pd(a, b) }
    }
    #[inline(always)]
    pub fn unpackhi(a: V, b: V) -> V {
        unsafe { _mm_unpackhi_pd(a, b) }
    }
    #[inline(always)]
    pub fn swap(a: V) -> V {
        unsafe { _mm_shuffle_pd::<1>(a, a) }
    }
    #[inline(always)]
    pub fn add(a: V, b: V) -> V {
        unsafe { _mm_add_pd(a, b) }
    }
    #[inline(always)]
    pub fn sub(a: V, b: V) -> V {
        unsafe { _mm_sub_pd(a, b) }
    }
    #[inline(always)]
    pub fn mul(a: V, b: V) -> V {
        unsafe { _mm_mul_pd(a, b) }
    }
    #[inline(always)]
    pub fn div(a: V, b: V) -> V {
        unsafe { _mm_div_pd(a, b) }
    }
    #[inline(always)]
    pub fn sqrt(a: V) -> V {
        unsafe { _mm_sqrt_pd(a) }
    }
    #[inline(always)]
    fn sign_mask() -> V {
        unsafe { _mm_set1_pd(-0.0) }
    }
    #[inline(always)]
    pub fn neg(a: V) -> V {
        unsafe { _mm_xor_pd(a, sign_mask()) }
    }
    #[inline(always)]
    pub fn abs(a: V) -> V {
        unsafe { _mm_andnot_pd(sign_mask(), a) }
    }
    #[inline(always)]
    pub fn copysign(a: V, s: V) -> V {
        unsafe { _mm_or_pd(abs(a), _mm_and_pd(s, sign_mask())) }
    }
    #[inline(always)]
    pub fn all_lt(a: V, b: V) -> bool {
        unsafe { _mm_movemask_pd(_mm_cmplt_pd(a, b)) == 3 }
    }
    #[inline(always)]
    pub fn all_le(a: V, b: V) -> bool {
        unsafe { _mm_movemask_pd(_mm_cmple_pd(a, b)) == 3 }
    }
    #[inline(always)]
    pub fn any_lt(a: V, b: V) -> bool {
        unsafe { _mm_movemask_pd(_mm_cmplt_pd(a, b)) != 0 }
    }
    #[inline(always)]
    pub fn cmplt(a: V, b: V) -> V {
        unsafe { _mm_cmplt_pd(a, b) }
    }
    #[inline(always)]
    pub fn cmple(a: V, b: V) -> V {
        unsafe { _mm_cmple_pd(a, b) }
    }
    #[inline(always)]
    pub fn and(a: V, b: V) -> V {
        unsafe { _mm_and_pd(a, b) }
    }
    #[inline(always)]
    pub fn all_set(m: V) -> bool {
        unsafe { _mm_movemask_pd(m) == 3 }
    }
    #[inline(always)]
    pub fn max(a: V, b: V) -> V {
        unsafe { _mm_max_pd(a, b) }
    }
    #[inline(always)]
    pub fn min(a: V, b: V) -> V {
        unsafe { _mm_min_pd(a, b) }
    }
    /// Truncated to integers, and those integers as doubles.
    #[inline(always)]
    pub fn trunc(a: V) -> ([i32; 2], V) {
        unsafe {
            let i = _mm_cvttpd_epi32(a);
            let lo = _mm_cvtsi128_si32(i);
            let hi = _mm_cvtsi128_si32(_mm_srli_si128::<4>(i));
            ([lo, hi], _mm_cvtepi32_pd(i))
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    pub type V = [f64; 2];

    #[inline(always)]
    pub fn new(a: f64, b: f64) -> V {
        [a, b]
    }
    #[inline(always)]
    pub fn load(a: [f64; 2]) -> V {
        a
    }
    #[inline(always)]
    pub fn store(v: V) -> [f64; 2] {
        v
    }
    #[inline(always)]
    pub fn lo(v: V) -> f64 {
        v[0]
    }
    #[inline(always)]
    pub fn unpacklo(a: V, b: V) -> V {
        [a[0], b[0]]
    }
    #[inline(always)]
    pub fn unpackhi(a: V, b: V) -> V {
        [a[1], b[1]]
    }
    #[inline(always)]
    pub fn swap(a: V) -> V {
        [a[1], a[0]]
    }
    #[inline(always)]
    fn zip(a: V, b: V, f: impl Fn(f64, f64) -> f64) -> V {
        [f(a[0], b[0]), f(a[1], b[1])]
    }
    #[inline(always)]
    pub fn add(a: V, b: V) -> V {
        zip(a, b, |a, b| a + b)
    }
    #[inline(always)]
    pub fn sub(a: V, b: V) -> V {
        zip(a, b, |a, b| a - b)
    }
    #[inline(always)]
    pub fn mul(a: V, b: V) -> V {
        zip(a, b, |a, b| a * b)
    }
    #[inline(always)]
    pub fn div(a: V, b: V) -> V {
        zip(a, b, |a, b| a / b)
    }
    #[inline(always)]
    pub fn sqrt(a: V) -> V {
        [a[0].sqrt(), a[1].sqrt()]
    }
    #[inline(always)]
    pub fn neg(a: V) -> V {
        [-a[0], -a[1]]
    }
    #[inline(always)]
    pub fn abs(a: V) -> V {
        [a[0].abs(), a[1].abs()]
    }
    #[inline(always)]
    pub fn copysign(a: V, s: V) -> V {
        zip(a, s, f64::copysign)
    }
    #[inline(always)]
    pub fn all_lt(a: V, b: V) -> bool {
        (a[0] < b[0]) & (a[1] < b[1])
    }
    #[inline(always)]
    pub fn all_le(a: V, b: V) -> bool {
        (a[0] <= b[0]) & (a[1] <= b[1])
    }
    #[inline(always)]
    pub fn any_lt(a: V, b: V) -> bool {
        (a[0] < b[0]) | (a[1] < b[1])
    }
    /// Masks are 1.0 (true) or 0.0 (false) per lane here.
    #[inline(always)]
    fn mask(a: bool, b: bool) -> V {
        [a as u8 as f64, b as u8 as f64]
    }
    #[inline(always)]
    pub fn cmplt(a: V, b: V) -> V {
        mask(a[0] < b[0], a[1] < b[1])
    }
    #[inline(always)]
    pub fn cmple(a: V, b: V) -> V {
        mask(a[0] <= b[0], a[1] <= b[1])
    }
    #[inline(always)]
    pub fn and(a: V, b: V) -> V {
        [a[0] * b[0], a[1] * b[1]]
    }
    #[inline(always)]
    pub fn all_set(m: V) -> bool {
        (m[0] != 0.0) & (m[1] != 0.0)
    }
    #[inline(always)]
    pub fn max(a: V, b: V) -> V {
        zip(a, b, f64::max)
    }
    #[inline(always)]
    pub fn min(a: V, b: V) -> V {
        zip(a, b, f64::min)
    }
    #[inline(always)]
    pub fn trunc(a: V) -> ([i32; 2], V) {
        let i = [a[0] as i32, a[1] as i32];
        (i, [i[0] as f64, i[1] as f64])
    }
}

/// What the distortion polynomial and Snell's law need of a number, so one formula serves a
/// single ray or camera (f64) and a stereo pair in lanes ([`F2`]) with the same rounding.
pub trait Lanes:
    Copy
    + From<f64>
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::Neg<Output = Self>
{
    fn abs(self) -> Self;
    fn sqrt(self) -> Self;
    /// Every lane `< b` (false for NaN).
    fn all_lt(self, b: f64) -> bool;
    /// Every lane `>= b` (false for NaN).
    fn all_ge(self, b: f64) -> bool;
    /// Every lane in `[lo, hi)` (false for NaN).
    fn all_in(self, lo: f64, hi: f64) -> bool;
}

impl Lanes for f64 {
    #[inline(always)]
    fn abs(self) -> Self {
        f64::abs(self)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn all_lt(self, b: f64) -> bool {
        self < b
    }
    #[inline(always)]
    fn all_ge(self, b: f64) -> bool {
        self >= b
    }
    #[inline(always)]
    fn all_in(self, lo: f64, hi: f64) -> bool {
        (lo <= self) & (self < hi)
    }
}

impl Lanes for F2 {
    #[inline(always)]
    fn abs(self) -> Self {
        F2::abs(self)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        F2::sqrt(self)
    }
    #[inline(always)]
    fn all_lt(self, b: f64) -> bool {
        F2::all_lt(self, b)
    }
    #[inline(always)]
    fn all_ge(self, b: f64) -> bool {
        F2::all_ge(self, b)
    }
    #[inline(always)]
    fn all_in(self, lo: f64, hi: f64) -> bool {
        (F2::splat(lo).le(self) & self.lt(hi)).all()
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
