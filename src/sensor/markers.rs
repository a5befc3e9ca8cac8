//! Marker layouts: reference positions of the dots painted on the contact surface, in {S}.

use super::design::{Design, DesignError};
use super::values::Values;
use crate::geometry::math::{Iso3, Ray, Real, Rot3, Vec3};
use crate::limits::MAX_MARKERS;
use serde::{Deserialize, Serialize};

/// How the reference markers are laid out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "layout", rename_all = "snake_case", deny_unknown_fields)]
pub enum MarkerSpec {
    /// A square grid of `pitch` (mm) in the XY plane of {S}, centred at `center` (mm in {S}; a
    /// flat design's {S} origin is in front of the left camera, so the gel's centre is usually
    /// half a baseline to the right), within `half_extent` = [hx, hy], lifted along z onto the
    /// contact surface (flat gels).
    Grid {
        pitch: Real,
        half_extent: [Real; 2],
        #[serde(default)]
        center: [Real; 2],
        dot_radius: Real,
    },
    /// An even (Fibonacci) pattern on a dome, `pitch` apart, out to `max_angle_deg` from the
    /// dome's axis, cast from `center` (in {S}) onto the contact surface.
    Dome {
        pitch: Real,
        max_angle_deg: Real,
        #[serde(default)]
        center: [Real; 3],
        /// Radius used to convert the pitch into a point count (mm).
        reference_radius: Real,
        dot_radius: Real,
    },
    /// Explicit positions in {S} (mm).
    List {
        positions: Vec<[Real; 3]>,
        dot_radius: Real,
    },
}

/// A reference marker: its id and position in {S} on the undeformed contact surface.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Marker {
    pub id: u32,
    pub position: Vec3,
}

impl MarkerSpec {
    pub fn dot_radius(&self) -> Real {
        match self {
            MarkerSpec::Grid { dot_radius, .. }
            | MarkerSpec::Dome { dot_radius, .. }
            | MarkerSpec::List { dot_radius, .. } => *dot_radius,
        }
    }

    /// How many points the layout casts onto the contact surface (an upper bound on its markers),
    /// computed without generating them; infinite or NaN for a layout whose numbers are not
    /// finite or positive. The configuration refuses more than [`MAX_MARKERS`].
    pub fn candidates(&self) -> f64 {
        match self {
            MarkerSpec::Grid {
                pitch, half_extent, ..
            } => half_extent
                .iter()
                .map(|h| 2.0 * (h / pitch).floor() + 1.0)
                .product(),
            MarkerSpec::Dome {
                pitch,
                max_angle_deg,
                reference_radius,
                ..
            } => dome_count(*pitch, *max_angle_deg, *reference_radius),
            MarkerSpec::List { positions, .. } => positions.len() as f64,
        }
    }

    /// The markers in {S}. Points whose cast misses the contact surface are left out.
    pub fn generate(&self, design: &Design, values: &Values) -> Result<Vec<Marker>, DesignError> {
        let candidates = self.candidates();
        // Nothing is allocated for a layout that is not bounded (NaN included).
        if candidates.is_nan() || candidates > MAX_MARKERS as f64 {
            return Err(DesignError::TooManyMarkers {
                count: candidates,
                max: MAX_MARKERS,
            });
        }
        let contact = design.contact_in_s(values)?;
        let mut out = Vec::new();
        let mut push = |p: Vec3| {
            out.push(Marker {
                id: out.len() as u32,
                position: p,
            })
        };
        match self {
            MarkerSpec::Grid {
                pitch,
                half_extent,
                center,
                ..
            } => {
                let nx = (half_extent[0] / pitch).floor() as i64;
                let ny = (half_extent[1] / pitch).floor() as i64;
                for iy in -ny..=ny {
                    for ix in -nx..=nx {
                        let (x, y) = (
                            center[0] + ix as Real * pitch,
                            center[1] + iy as Real * pitch,
                        );
                        let ray = Ray::new(Vec3::new(x, y, -1e4), Vec3::z());
                        if let Some(h) = contact.intersect(&ray) {
                            push(h.point);
                        }
                    }
                }
            }
            MarkerSpec::Dome {
                pitch,
                max_angle_deg,
                center,
                reference_radius,
                ..
            } => {
                let cos_max = max_angle_deg.to_radians().cos();
                let n = dome_count(*pitch, *max_angle_deg, *reference_radius) as usize;
                let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
                let c = Vec3::from(*center);
                for i in 0..n {
                    let z = 1.0 - (1.0 - cos_max) * (i as Real + 0.5) / n as Real;
                    let s = (1.0 - z * z).max(0.0).sqrt();
                    let phi = golden * i as Real;
                    let dir = Vec3::new(s * phi.cos(), s * phi.sin(), z);
                    if let Some(h) = contact.intersect(&Ray::new(c, dir)) {
                        push(h.point);
                    }
                }
            }
            MarkerSpec::List { positions, .. } => {
                for p in positions {
                    push(Vec3::from(*p));
                }
            }
        }
        Ok(out)
    }
}

/// Points of a dome layout: the cap's area out to `max_angle_deg` on a sphere of the reference
/// radius, at the hexagonal packing density of one point per (sqrt(3)/2) pitch^2.
fn dome_count(pitch: Real, max_angle_deg: Real, reference_radius: Real) -> f64 {
    let cos_max = max_angle_deg.to_radians().cos();
    let r = reference_radius;
    let area = 2.0 * std::f64::consts::PI * r * r * (1.0 - cos_max);
    let n = area / (pitch * pitch * 3f64.sqrt() / 2.0);
    // `max` would turn NaN into 1: an unbounded layout must stay unbounded.
    if n.is_finite() {
        n.round().max(1.0)
    } else {
        Real::INFINITY
    }
}

/// Geometry values that place the layout in {S} where the design leaves its placement free: a
/// shift in {S}'s plane (mm) and a turn (radians, about {S}'s x, y, z axes). Absent values are 0:
/// the layout where the design draws it.
pub const PLACEMENT_VALUES: [&str; 5] = [
    "layout_tx",
    "layout_ty",
    "layout_rx",
    "layout_ry",
    "layout_rz",
];

/// The layout's placement in {S} from the geometry values (identity where absent): the layout's
/// points map as `q -> shift + turn q`.
pub fn placement(v: &Values) -> Iso3 {
    let r = Rot3::from_euler_angles(
        v.get_or("layout_rx", 0.0),
        v.get_or("layout_ry", 0.0),
        v.get_or("layout_rz", 0.0),
    );
    Iso3::from_parts(
        nalgebra::Translation3::new(v.get_or("layout_tx", 0.0), v.get_or("layout_ty", 0.0), 0.0),
        r.into(),
    )
}
