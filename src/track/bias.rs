//! The rim bias of marker centres, predicted with the refractive model and removed.
//!
//! A marker is a disk of radius `dot_radius` on the contact surface (the surface points within that
//! 3D distance of its centre). The detector measures the centroid of the disk's image; the model's
//! point is the image of the disk's centre. Perspective, refraction and lens distortion stretch the
//! far side of an obliquely seen disk more than the near side, so the two differ, most near the
//! rim of the field. The offset is predicted by projecting the disk's rim (points on the surface at
//! the dot radius from the centre) and taking the area centroid of that polygon, minus the
//! projection of the centre; [`RimBias::correct`] subtracts it from a measured centre.
//!
//! The prediction is made once for the markers at rest with the calibrated geometry. A pressed
//! marker moves and tilts, which changes its offset by a fraction of an already small number.

use crate::config::SensorConfig;
use crate::geometry::math::{Ray, Real, Vec2, Vec3};
use crate::geometry::surface::Surface;
use crate::geometry::{Side, StereoModel};
use crate::sensor::design::DesignError;
use crate::sensor::values::Values;

/// Rim points per marker: the polygon's centroid is then within ~1e-4 px of the curve's.
pub const RIM_POINTS: usize = 48;

/// The predicted offset (detected centroid minus projected centre) of each marker in each image.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RimBias {
    /// Indexed by marker id: `[left, right]`, `None` where the rim does not project entirely.
    offsets: Vec<[Option<Vec2>; 2]>,
}

impl RimBias {
    /// Offsets of the configuration's markers at rest, for the sensor at `values` (calibrated or
    /// nominal), projected with `model` (the model at the same values).
    pub fn new(
        cfg: &SensorConfig,
        model: &StereoModel,
        values: &Values,
    ) -> Result<Self, DesignError> {
        let contact = cfg.contact_at(values)?;
        let markers = cfg.markers_at(values)?;
        let radius = cfg.markers.dot_radius();
        let n = markers.iter().map(|m| m.id as usize + 1).max().unwrap_or(0);
        let mut offsets = vec![[None, None]; n];
        let mut rim = Vec::with_capacity(RIM_POINTS);
        let mut px = Vec::with_capacity(RIM_POINTS);
        for m in &markers {
            if !rim_points(&contact, &m.position, radius, RIM_POINTS, &mut rim) {
                continue;
            }
            for side in [Side::Left, Side::Right] {
                offsets[m.id as usize][side as usize] =
                    offset(model, side, &m.position, &rim, &mut px);
            }
        }
        Ok(Self { offsets })
    }

    /// No correction (every offset zero).
    pub fn none() -> Self {
        Self::default()
    }

    /// The predicted offset of marker `id` in one image.
    pub fn offset(&self, id: u32, side: Side) -> Option<Vec2> {
        self.offsets.get(id as usize)?[side as usize]
    }

    /// A measured centre with the predicted offset removed (unchanged where there is none).
    pub fn correct(&self, id: u32, side: Side, centre: Vec2) -> Vec2 {
        centre - self.offset(id, side).unwrap_or_else(Vec2::zeros)
    }

    /// The largest predicted offset (px) over all markers and both images.
    pub fn max_norm(&self) -> Real {
        self.offsets
            .iter()
            .flatten()
            .flatten()
            .map(|o| o.norm())
            .fold(0.0, Real::max)
    }
}

/// The rim of a marker: `n` points on `surface` at 3D distance `radius` from `centre` (which lies
/// on it), evenly spaced in angle around the surface normal. False if the surface cannot be found
/// around the centre.
pub fn rim_points(
    surface: &Surface,
    centre: &Vec3,
    radius: Real,
    n: usize,
    out: &mut Vec<Vec3>,
) -> bool {
    out.clear();
    // The normal: a ray from the camera centre through the marker meets the surface there.
    let Some(hit) = surface.intersect(&Ray::new(Vec3::zeros(), centre.normalize())) else {
        return false;
    };
    if (hit.point - centre).norm() > 1e-6 * (1.0 + centre.norm()) {
        return false;
    }
    let normal = hit.normal;
    let e1 = if normal.x.abs() < 0.9 {
        Vec3::x()
    } else {
        Vec3::y()
    };
    let e1 = (e1 - normal * normal.dot(&e1)).normalize();
    let e2 = normal.cross(&e1);
    let lift = 4.0 * radius;
    for k in 0..n {
        let a = std::f64::consts::TAU * k as Real / n as Real;
        let mut dir = e1 * a.cos() + e2 * a.sin();
        let mut point = centre + dir * radius;
        // Drop onto the surface along the normal, then back to the chord length `radius`; the
        // second round leaves an error of the order of (radius / curvature radius)^4.
        for _ in 0..2 {
            let from = point + normal * lift;
            let Some(h) = surface.intersect(&Ray::new(from, -normal)) else {
                return false;
            };
            dir = (h.point - centre).normalize();
            point = centre + dir * radius;
        }
        out.push(point);
    }
    true
}

/// Projected rim centroid minus projected centre, or `None` if any of them does not project.
fn offset(
    model: &StereoModel,
    side: Side,
    centre: &Vec3,
    rim: &[Vec3],
    px: &mut Vec<Vec2>,
) -> Option<Vec2> {
    let c = model.project(side, centre)?;
    px.clear();
    for p in rim {
        px.push(model.project(side, p)?);
    }
    Some(polygon_centroid(px)? - c)
}

/// The area centroid of a simple polygon (either orientation), `None` if it has no area.
pub fn polygon_centroid(p: &[Vec2]) -> Option<Vec2> {
    let n = p.len();
    if n < 3 {
        return None;
    }
    // Relative to the first vertex, for precision.
    let o = p[0];
    let (mut a2, mut cx, mut cy) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let (u, v) = (p[i] - o, p[(i + 1) % n] - o);
        let cross = u.x * v.y - v.x * u.y;
        a2 += cross;
        cx += (u.x + v.x) * cross;
        cy += (u.y + v.y) * cross;
    }
    if a2.abs() < 1e-12 {
        return None;
    }
    Some(o + Vec2::new(cx, cy) / (3.0 * a2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polygon_centroid_of_a_square_and_a_triangle() {
        let sq = [
            Vec2::new(1.0, 1.0),
            Vec2::new(3.0, 1.0),
            Vec2::new(3.0, 3.0),
            Vec2::new(1.0, 3.0),
        ];
        let c = polygon_centroid(&sq).unwrap();
        assert!((c - Vec2::new(2.0, 2.0)).norm() < 1e-12);
        let mut rev = sq;
        rev.reverse();
        assert!((polygon_centroid(&rev).unwrap() - c).norm() < 1e-12);
        let tri = [
            Vec2::new(0.0, 0.0),
            Vec2::new(3.0, 0.0),
            Vec2::new(0.0, 3.0),
        ];
        assert!((polygon_centroid(&tri).unwrap() - Vec2::new(1.0, 1.0)).norm() < 1e-12);
    }
}
