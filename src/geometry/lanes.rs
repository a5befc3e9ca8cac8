//! Packed f64 lanes for tracing stereo pairs side by side: [`F2`] holds one pair's two cameras
//! (SSE2, part of every x86_64), `F2x2` two pairs (AVX, chosen at run time where the CPU has it),
//! and the traits that let one formula serve a scalar, one pair or several.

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

/// Per-lane truth values of a comparison of [`F2`]s, combined with `&` and `|` before one branch.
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

impl std::ops::BitOr for M2 {
    type Output = M2;
    #[inline(always)]
    fn bitor(self, o: M2) -> M2 {
        M2(imp::or(self.0, o.0))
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
    pub fn or(a: V, b: V) -> V {
        unsafe { _mm_or_pd(a, b) }
    }
    /// `a` where the mask `m` is set, `b` elsewhere.
    #[inline(always)]
    pub fn select(m: V, a: V, b: V) -> V {
        unsafe { _mm_or_pd(_mm_and_pd(m, a), _mm_andnot_pd(m, b)) }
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
    pub fn or(a: V, b: V) -> V {
        [a[0].max(b[0]), a[1].max(b[1])]
    }
    #[inline(always)]
    pub fn select(m: V, a: V, b: V) -> V {
        let pick = |i: usize| if m[i] != 0.0 { a[i] } else { b[i] };
        [pick(0), pick(1)]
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
/// single ray or camera (f64) and stereo pairs in lanes ([`F2`], or more: [`PairLanes`]) with the
/// same rounding.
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

/// The most pairs a [`PairLanes`] type carries, for fixed-size scratch arrays.
pub const MAX_PAIRS: usize = 2;

/// Lanes that carry whole stereo pairs, pair k's left camera in lane 2k and its right camera in
/// lane 2k + 1: what tracing, undistortion and the closest approach need beyond [`Lanes`]. Every
/// operation does to each pair what [`F2`]'s does to its one, with the same rounding, so a pair
/// gives the same bits whichever type carries it.
pub trait PairLanes:
    Lanes
    + Default
    + PartialEq
    + std::fmt::Debug
    + std::ops::Add<f64, Output = Self>
    + std::ops::Sub<f64, Output = Self>
    + std::ops::Mul<f64, Output = Self>
    + std::ops::Div<f64, Output = Self>
{
    /// Pairs carried, at most [`MAX_PAIRS`].
    const PAIRS: usize;
    /// Per-lane truth values of a comparison, combined with `&` and `|` before one branch.
    type Mask: Copy + std::ops::BitAnd<Output = Self::Mask> + std::ops::BitOr<Output = Self::Mask>;
    fn splat(a: f64) -> Self;
    /// `p` in every pair (a camera's constants).
    fn from_pair(p: F2) -> Self;
    /// Pair k from `f(k)`.
    fn from_pairs(f: impl FnMut(usize) -> F2) -> Self;
    /// Pair k.
    fn pair(self, k: usize) -> F2;
    /// Lane i: pair i / 2's left camera where i is even, its right where odd.
    #[inline(always)]
    fn lane(self, i: usize) -> f64 {
        self.pair(i / 2).lane(i % 2)
    }
    /// Lane i from `f(i)`.
    #[inline(always)]
    fn from_lanes(mut f: impl FnMut(usize) -> f64) -> Self {
        Self::from_pairs(|k| F2::new(f(2 * k), f(2 * k + 1)))
    }
    /// In each pair, lane 0 of `a` and of `b`, as [`F2::lows`].
    fn lows(a: Self, b: Self) -> Self;
    /// In each pair, lane 1 of `a` and of `b`, as [`F2::highs`].
    fn highs(a: Self, b: Self) -> Self;
    /// Each pair's lanes swapped.
    fn swap(self) -> Self;
    fn max(self, o: Self) -> Self;
    fn min(self, o: Self) -> Self;
    fn copysign(self, sign: Self) -> Self;
    fn lt(self, o: Self) -> Self::Mask;
    fn le(self, o: Self) -> Self::Mask;
    /// True in every lane.
    fn all(m: Self::Mask) -> bool;
    /// `a` in the lanes where `m` is true, `b` in the others.
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
    /// Any lane `<` the same lane of `b`.
    fn any_lt_each(self, b: Self) -> bool;
    /// Every lane `> b` (false for NaN).
    fn all_gt(self, b: f64) -> bool;
}

impl PairLanes for F2 {
    const PAIRS: usize = 1;
    type Mask = M2;
    #[inline(always)]
    fn splat(a: f64) -> Self {
        F2::splat(a)
    }
    #[inline(always)]
    fn from_pair(p: F2) -> Self {
        p
    }
    #[inline(always)]
    fn from_pairs(mut f: impl FnMut(usize) -> F2) -> Self {
        f(0)
    }
    #[inline(always)]
    fn pair(self, _k: usize) -> F2 {
        self
    }
    #[inline(always)]
    fn lows(a: Self, b: Self) -> Self {
        F2::lows(a, b)
    }
    #[inline(always)]
    fn highs(a: Self, b: Self) -> Self {
        F2::highs(a, b)
    }
    #[inline(always)]
    fn swap(self) -> Self {
        F2::swap(self)
    }
    #[inline(always)]
    fn max(self, o: Self) -> Self {
        F2::max(self, o)
    }
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        F2::min(self, o)
    }
    #[inline(always)]
    fn copysign(self, sign: Self) -> Self {
        F2::copysign(self, sign)
    }
    #[inline(always)]
    fn lt(self, o: Self) -> M2 {
        F2::lt(self, o)
    }
    #[inline(always)]
    fn le(self, o: Self) -> M2 {
        F2::le(self, o)
    }
    #[inline(always)]
    fn all(m: M2) -> bool {
        m.all()
    }
    #[inline(always)]
    fn select(m: M2, a: Self, b: Self) -> Self {
        F2(imp::select(m.0, a.0, b.0))
    }
    #[inline(always)]
    fn any_lt_each(self, b: Self) -> bool {
        F2::any_lt_each(self, b)
    }
    #[inline(always)]
    fn all_gt(self, b: f64) -> bool {
        F2::all_gt(self, b)
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) use avx::F2x2;

/// Two pairs in AVX's four lanes. AVX is not part of the x86_64 baseline: SAFETY (every `unsafe`
/// below) rests on a convention, that [`F2x2`] is crate-private and used only under
/// `StereoModel::reconstruct_batch_avx`, which runs after `is_x86_feature_detected!("avx")`; the
/// loads and stores go through references to `[f64; 4]`. That function is also compiled with AVX
/// (`#[target_feature(enable = "avx")]`) so that these wrappers' intrinsics inline into it (into
/// a function compiled without AVX, each would stay a call). The `unsafe` blocks are for Rust
/// before 1.87, as in `imp`. AVX's 256-bit unpacks and permutes work within each 128-bit half,
/// which is each pair's [`F2`], so every operation is F2's on both pairs.
#[cfg(target_arch = "x86_64")]
#[allow(unused_unsafe)]
mod avx {
    use super::{Lanes, PairLanes, F2};
    use std::arch::x86_64::*;

    #[derive(Clone, Copy)]
    pub(crate) struct F2x2(__m256d);

    #[derive(Clone, Copy)]
    pub(crate) struct M2x2(__m256d);

    impl std::ops::BitAnd for M2x2 {
        type Output = M2x2;
        #[inline(always)]
        fn bitand(self, o: M2x2) -> M2x2 {
            M2x2(unsafe { _mm256_and_pd(self.0, o.0) })
        }
    }

    impl std::ops::BitOr for M2x2 {
        type Output = M2x2;
        #[inline(always)]
        fn bitor(self, o: M2x2) -> M2x2 {
            M2x2(unsafe { _mm256_or_pd(self.0, o.0) })
        }
    }

    impl F2x2 {
        #[inline(always)]
        fn to_array(self) -> [f64; 4] {
            let mut a = [0.0; 4];
            unsafe { _mm256_storeu_pd(a.as_mut_ptr(), self.0) };
            a
        }
        #[inline(always)]
        fn sign_mask() -> __m256d {
            unsafe { _mm256_set1_pd(-0.0) }
        }
    }

    impl Default for F2x2 {
        #[inline(always)]
        fn default() -> Self {
            <F2x2 as PairLanes>::splat(0.0)
        }
    }

    impl PartialEq for F2x2 {
        fn eq(&self, o: &Self) -> bool {
            self.to_array() == o.to_array()
        }
    }

    impl std::fmt::Debug for F2x2 {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            self.to_array().fmt(f)
        }
    }

    impl From<f64> for F2x2 {
        #[inline(always)]
        fn from(a: f64) -> Self {
            <F2x2 as PairLanes>::splat(a)
        }
    }

    macro_rules! f4_op {
        ($tr:ident, $f:ident, $intr:ident) => {
            impl std::ops::$tr for F2x2 {
                type Output = F2x2;
                #[inline(always)]
                fn $f(self, o: F2x2) -> F2x2 {
                    F2x2(unsafe { $intr(self.0, o.0) })
                }
            }
            impl std::ops::$tr<f64> for F2x2 {
                type Output = F2x2;
                #[inline(always)]
                fn $f(self, o: f64) -> F2x2 {
                    F2x2(unsafe { $intr(self.0, _mm256_set1_pd(o)) })
                }
            }
        };
    }
    f4_op!(Add, add, _mm256_add_pd);
    f4_op!(Sub, sub, _mm256_sub_pd);
    f4_op!(Mul, mul, _mm256_mul_pd);
    f4_op!(Div, div, _mm256_div_pd);

    impl std::ops::Neg for F2x2 {
        type Output = F2x2;
        #[inline(always)]
        fn neg(self) -> F2x2 {
            F2x2(unsafe { _mm256_xor_pd(self.0, F2x2::sign_mask()) })
        }
    }

    impl Lanes for F2x2 {
        #[inline(always)]
        fn abs(self) -> Self {
            F2x2(unsafe { _mm256_andnot_pd(F2x2::sign_mask(), self.0) })
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            F2x2(unsafe { _mm256_sqrt_pd(self.0) })
        }
        #[inline(always)]
        fn all_lt(self, b: f64) -> bool {
            F2x2::all(self.lt(F2x2::splat(b)))
        }
        #[inline(always)]
        fn all_ge(self, b: f64) -> bool {
            F2x2::all(F2x2::splat(b).le(self))
        }
        #[inline(always)]
        fn all_in(self, lo: f64, hi: f64) -> bool {
            F2x2::all(F2x2::splat(lo).le(self) & self.lt(F2x2::splat(hi)))
        }
    }

    impl PairLanes for F2x2 {
        const PAIRS: usize = 2;
        type Mask = M2x2;
        #[inline(always)]
        fn splat(a: f64) -> Self {
            F2x2(unsafe { _mm256_set1_pd(a) })
        }
        #[inline(always)]
        fn from_pair(p: F2) -> Self {
            F2x2(unsafe { _mm256_set_m128d(p.0, p.0) })
        }
        #[inline(always)]
        fn from_pairs(mut f: impl FnMut(usize) -> F2) -> Self {
            let (a, b) = (f(0), f(1));
            F2x2(unsafe { _mm256_set_m128d(b.0, a.0) })
        }
        #[inline(always)]
        fn pair(self, k: usize) -> F2 {
            debug_assert!(k < 2, "pair {k} of two");
            F2(unsafe {
                if k == 0 {
                    _mm256_castpd256_pd128(self.0)
                } else {
                    _mm256_extractf128_pd::<1>(self.0)
                }
            })
        }
        #[inline(always)]
        fn lows(a: Self, b: Self) -> Self {
            F2x2(unsafe { _mm256_unpacklo_pd(a.0, b.0) })
        }
        #[inline(always)]
        fn highs(a: Self, b: Self) -> Self {
            F2x2(unsafe { _mm256_unpackhi_pd(a.0, b.0) })
        }
        #[inline(always)]
        fn swap(self) -> Self {
            F2x2(unsafe { _mm256_permute_pd::<0b0101>(self.0) })
        }
        #[inline(always)]
        fn max(self, o: Self) -> Self {
            F2x2(unsafe { _mm256_max_pd(self.0, o.0) })
        }
        #[inline(always)]
        fn min(self, o: Self) -> Self {
            F2x2(unsafe { _mm256_min_pd(self.0, o.0) })
        }
        #[inline(always)]
        fn copysign(self, sign: Self) -> Self {
            let m = F2x2::sign_mask();
            F2x2(unsafe { _mm256_or_pd(self.abs().0, _mm256_and_pd(sign.0, m)) })
        }
        #[inline(always)]
        fn lt(self, o: Self) -> M2x2 {
            M2x2(unsafe { _mm256_cmp_pd::<_CMP_LT_OS>(self.0, o.0) })
        }
        #[inline(always)]
        fn le(self, o: Self) -> M2x2 {
            M2x2(unsafe { _mm256_cmp_pd::<_CMP_LE_OS>(self.0, o.0) })
        }
        #[inline(always)]
        fn all(m: M2x2) -> bool {
            unsafe { _mm256_movemask_pd(m.0) == 0b1111 }
        }
        #[inline(always)]
        fn select(m: M2x2, a: Self, b: Self) -> Self {
            // blendv takes its second operand where the mask's sign bit is set.
            F2x2(unsafe { _mm256_blendv_pd(b.0, a.0, m.0) })
        }
        #[inline(always)]
        fn any_lt_each(self, b: Self) -> bool {
            unsafe { _mm256_movemask_pd(self.lt(b).0) != 0 }
        }
        #[inline(always)]
        fn all_gt(self, b: f64) -> bool {
            F2x2::all(F2x2::splat(b).lt(self))
        }
    }
}
