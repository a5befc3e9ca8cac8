//! Measuring rendered blobs: the background-normalised, intensity-weighted centroid that the tests
//! and benchmarks compare with exact projections (and a reference for detectors).

use crate::geometry::math::{Real, Vec2};

/// Centroid of a dark blob near `guess` within `radius` px: each pixel weighs its darkening
/// relative to the blob-free `background` image, `clamp(1 - value / background, 0, 1)`.
/// `None` if the window leaves the image or holds no dark pixel.
pub fn weighted_centroid(
    values: &[f32],
    background: &[f32],
    width: usize,
    height: usize,
    guess: Vec2,
    radius: Real,
) -> Option<Vec2> {
    let (u0, u1) = ((guess.x - radius).floor(), (guess.x + radius).ceil());
    let (v0, v1) = ((guess.y - radius).floor(), (guess.y + radius).ceil());
    if u0 < 0.0 || v0 < 0.0 || u1 >= width as Real || v1 >= height as Real {
        return None;
    }
    let (mut sw, mut su, mut sv) = (0.0, 0.0, 0.0);
    for v in v0 as usize..=v1 as usize {
        for u in u0 as usize..=u1 as usize {
            let (du, dv) = (u as Real - guess.x, v as Real - guess.y);
            if du * du + dv * dv > radius * radius {
                continue;
            }
            let k = v * width + u;
            let b = background[k] as Real;
            if b <= 0.0 {
                return None;
            }
            let w = (1.0 - values[k] as Real / b).clamp(0.0, 1.0);
            sw += w;
            su += w * u as Real;
            sv += w * v as Real;
        }
    }
    (sw > 0.0).then(|| Vec2::new(su / sw, sv / sw))
}
