//! Small vector types for the detector's per-pixel loops, on baseline x86-64 (SSE2, so no CPU
//! detection) and as plain arrays elsewhere:
//! - [`F4`]: four f32 lanes, for the centre refinement's weighted sums;
//! - [`below_mask16`], [`below_mask64`]: which of 16 (64) pixels are darker than a threshold
//!   (one per 16 pixels), as a bit mask (a compare and a `pmovmskb` per 16 pixels on x86-64).
//!
//! Every operation rounds as the same scalar f32 operation does, so code written with [`F4`]
//! gives the results a scalar loop over the four lanes would.

/// Four f32 lanes.
#[derive(Clone, Copy)]
pub struct F4(imp::V);

impl F4 {
    #[inline(always)]
    pub fn splat(a: f32) -> Self {
        Self(imp::splat(a))
    }
    /// `base + [0, 1, 2, 3]`.
    #[inline(always)]
    pub fn ramp(base: f32) -> Self {
        Self(imp::add(imp::splat(base), imp::ramp()))
    }
    #[inline(always)]
    pub fn load(a: &[f32; 4]) -> Self {
        Self(imp::load(a))
    }
    /// Four pixels as f32.
    #[inline(always)]
    pub fn from_u8(px: &[u8; 4]) -> Self {
        Self(imp::from_u8(px))
    }
    /// The lanes' sum, added left to right from 0 (as `iter().sum()` over the lanes).
    #[inline(always)]
    pub fn sum(self) -> f32 {
        imp::to_array(self.0).iter().sum()
    }
    /// Lane-wise `max(lo, min(self, hi))`: `f32::clamp` for finite lanes.
    #[inline(always)]
    pub fn clamp(self, lo: f32, hi: f32) -> Self {
        Self(imp::max(imp::min(self.0, imp::splat(hi)), imp::splat(lo)))
    }
}

macro_rules! f4_op {
    ($tr:ident, $f:ident, $atr:ident, $af:ident) => {
        impl std::ops::$tr for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: F4) -> F4 {
                F4(imp::$f(self.0, o.0))
            }
        }
        impl std::ops::$tr<f32> for F4 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: f32) -> F4 {
                F4(imp::$f(self.0, imp::splat(o)))
            }
        }
        impl std::ops::$tr<F4> for f32 {
            type Output = F4;
            #[inline(always)]
            fn $f(self, o: F4) -> F4 {
                F4(imp::$f(imp::splat(self), o.0))
            }
        }
        impl std::ops::$atr for F4 {
            #[inline(always)]
            fn $af(&mut self, o: F4) {
                *self = F4(imp::$f(self.0, o.0));
            }
        }
    };
}
f4_op!(Add, add, AddAssign, add_assign);
f4_op!(Sub, sub, SubAssign, sub_assign);
f4_op!(Mul, mul, MulAssign, mul_assign);

/// Bit i set where `px[i] < t`.
#[inline(always)]
pub fn below_mask16(px: &[u8; 16], t: u8) -> u16 {
    imp::below_mask16(px, t)
}

/// Bit i set where `px[i] < t_k` for pixel i in the k-th 16 (`t_k`: lane k of `t` truncated to
/// an integer; lanes must lie in [0, 256)).
#[inline(always)]
pub fn below_mask64(px: &[u8; 64], t: F4) -> u64 {
    imp::below_mask64(px, t.0)
}

/// SSE2. SAFETY (every `unsafe` below): SSE2 is enabled on every x86_64 target, and the loads go
/// through references to arrays of the loaded size. The blocks are needed for Rust before 1.87,
/// where these intrinsics are `unsafe fn`; later they are safe, hence the allows.
#[cfg(target_arch = "x86_64")]
#[allow(unused_unsafe)]
mod imp {
    use std::arch::x86_64::*;
    pub type V = __m128;

    #[inline(always)]
    pub fn splat(a: f32) -> V {
        unsafe { _mm_set1_ps(a) }
    }
    #[inline(always)]
    pub fn ramp() -> V {
        unsafe { _mm_set_ps(3.0, 2.0, 1.0, 0.0) }
    }
    #[inline(always)]
    pub fn to_array(v: V) -> [f32; 4] {
        let mut a = [0.0; 4];
        unsafe { _mm_storeu_ps(a.as_mut_ptr(), v) };
        a
    }
    #[inline(always)]
    pub fn load(a: &[f32; 4]) -> V {
        unsafe { _mm_loadu_ps(a.as_ptr()) }
    }
    #[inline(always)]
    pub fn from_u8(px: &[u8; 4]) -> V {
        unsafe {
            let z = _mm_setzero_si128();
            let b = _mm_cvtsi32_si128(i32::from_le_bytes(*px));
            _mm_cvtepi32_ps(_mm_unpacklo_epi16(_mm_unpacklo_epi8(b, z), z))
        }
    }
    #[inline(always)]
    pub fn add(a: V, b: V) -> V {
        unsafe { _mm_add_ps(a, b) }
    }
    #[inline(always)]
    pub fn sub(a: V, b: V) -> V {
        unsafe { _mm_sub_ps(a, b) }
    }
    #[inline(always)]
    pub fn mul(a: V, b: V) -> V {
        unsafe { _mm_mul_ps(a, b) }
    }
    #[inline(always)]
    pub fn min(a: V, b: V) -> V {
        unsafe { _mm_min_ps(a, b) }
    }
    #[inline(always)]
    pub fn max(a: V, b: V) -> V {
        unsafe { _mm_max_ps(a, b) }
    }
    #[inline(always)]
    pub fn below_mask16(px: &[u8; 16], t: u8) -> u16 {
        unsafe {
            let v = _mm_loadu_si128(px.as_ptr().cast());
            let tv = _mm_set1_epi8(t as i8);
            // v >= t exactly where max(v, t) == v (unsigned); the mask is its complement.
            let ge = _mm_cmpeq_epi8(_mm_max_epu8(v, tv), v);
            !(_mm_movemask_epi8(ge) as u16)
        }
    }
    #[inline(always)]
    pub fn below_mask64(px: &[u8; 64], t: V) -> u64 {
        unsafe {
            // The four thresholds as bytes, each repeated four times, then broadcast.
            let i = _mm_cvttps_epi32(t);
            let b = _mm_packus_epi16(_mm_packs_epi32(i, i), _mm_setzero_si128());
            let b = _mm_unpacklo_epi8(b, b);
            let q = _mm_unpacklo_epi16(b, b);
            let ts = [
                _mm_shuffle_epi32::<0x00>(q),
                _mm_shuffle_epi32::<0x55>(q),
                _mm_shuffle_epi32::<0xAA>(q),
                _mm_shuffle_epi32::<0xFF>(q),
            ];
            let mut m = 0u64;
            for (k, tv) in ts.into_iter().enumerate() {
                let v = _mm_loadu_si128(px.as_ptr().add(16 * k).cast());
                let ge = _mm_cmpeq_epi8(_mm_max_epu8(v, tv), v);
                m |= u64::from(!(_mm_movemask_epi8(ge) as u16)) << (16 * k);
            }
            m
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    pub type V = [f32; 4];

    #[inline(always)]
    fn zip(a: V, b: V, f: impl Fn(f32, f32) -> f32) -> V {
        std::array::from_fn(|i| f(a[i], b[i]))
    }
    #[inline(always)]
    pub fn splat(a: f32) -> V {
        [a; 4]
    }
    #[inline(always)]
    pub fn ramp() -> V {
        [0.0, 1.0, 2.0, 3.0]
    }
    #[inline(always)]
    pub fn to_array(v: V) -> [f32; 4] {
        v
    }
    #[inline(always)]
    pub fn load(a: &[f32; 4]) -> V {
        *a
    }
    #[inline(always)]
    pub fn from_u8(px: &[u8; 4]) -> V {
        px.map(f32::from)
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
    pub fn min(a: V, b: V) -> V {
        zip(a, b, f32::min)
    }
    #[inline(always)]
    pub fn max(a: V, b: V) -> V {
        zip(a, b, f32::max)
    }
    #[inline(always)]
    pub fn below_mask16(px: &[u8; 16], t: u8) -> u16 {
        px.iter()
            .enumerate()
            .fold(0, |m, (i, &v)| m | (u16::from(v < t) << i))
    }
    #[inline(always)]
    pub fn below_mask64(px: &[u8; 64], t: V) -> u64 {
        (0..4).fold(0, |m, k| {
            let chunk = px[16 * k..16 * (k + 1)].try_into().expect("16 pixels");
            m | u64::from(below_mask16(chunk, t[k] as i32 as u8)) << (16 * k)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lanes_round_as_scalars_and_masks_mark_darker_pixels() {
        let px = [0u8, 7, 200, 255];
        let v = F4::from_u8(&px);
        let r = F4::ramp(0.25);
        let got = imp::to_array(((v * 0.1 + r) - 3.0).clamp(0.0, 10.0).0);
        for i in 0..4 {
            let want = ((px[i] as f32 * 0.1 + (0.25 + i as f32)) - 3.0).clamp(0.0, 10.0);
            assert_eq!(got[i].to_bits(), want.to_bits());
        }
        assert_eq!((v + 1.0).sum(), 466.0);
        let mut row = [100u8; 16];
        row[0] = 9;
        row[5] = 99;
        row[15] = 0;
        assert_eq!(below_mask16(&row, 100), 1 | 1 << 5 | 1 << 15);
        assert_eq!(below_mask16(&row, 0), 0);
        assert_eq!(below_mask16(&[255; 16], 255), 0);
        assert_eq!(below_mask16(&[254; 16], 255), 0xFFFF);
        let mut px = [50u8; 64];
        px[3] = 9;
        px[16] = 20;
        px[40] = 30;
        px[63] = 254;
        let m = below_mask64(&px, F4::load(&[10.9, 20.5, 51.0, 254.99]));
        assert_eq!(m, 1 << 3 | 0xFFFF << 32 | 0x7FFF << 48);
    }
}
