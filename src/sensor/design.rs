//! A sensor design: how the refracting-surface frame {S} is posed from the geometry values, the
//! refracting surfaces in {S} with the medium behind each, and the contact (outer gel) surface.

use super::shape::{Num, ShapeError, ShapeSpec};
use super::values::{Values, ValuesError};
use crate::geometry::deviation::{ShellDeviation, TERMS};
use crate::geometry::math::{Iso3, Mat3, Real, Vec3};
use crate::geometry::surface::{DeviationError, Surface};
use crate::geometry::trace::{Interface, LayerStack};
use nalgebra::{Rotation3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

/// How the pose of {S} in the left camera frame follows from the geometry values (MODEL.md, Table 2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameKind {
    /// Flat designs: `d_xy` (distance from the left camera centre to the XOY plane of {S}) and the
    /// plane normal `(z_x, z_y, sqrt(1 - z_x^2 - z_y^2))`. {S}'s origin is the foot of the
    /// perpendicular from the camera centre.
    Plane,
    /// Curved designs: the origin `(d_x, d_y, d_z)` of {S} and its x axis
    /// `(sqrt(1 - x_y^2 - x_z^2), x_y, x_z)`; `x_y`, `x_z` default to 0 (rotationally symmetric).
    Origin,
}

impl FrameKind {
    /// The geometry values this frame kind reads (required ones first).
    pub fn value_names(self) -> &'static [&'static str] {
        match self {
            FrameKind::Plane => &["d_xy", "z_x", "z_y"],
            FrameKind::Origin => &["d_x", "d_y", "d_z", "x_y", "x_z"],
        }
    }
}

/// One refracting surface of a design.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurfaceSpec {
    #[serde(default)]
    pub name: String,
    pub shape: ShapeSpec,
    /// Refractive index of the medium behind this surface (a value name, or a number).
    pub medium: Num,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DesignError {
    #[error(transparent)]
    Value(#[from] ValuesError),
    #[error("surface {index} ({name}): {source}")]
    Shape {
        index: usize,
        name: String,
        source: ShapeError,
    },
    #[error("contact surface: {0}")]
    Contact(ShapeError),
    #[error("surface {index} ({name}) has shape-deviation values (`dev{index}_*`): {source}")]
    Deviation {
        index: usize,
        name: String,
        source: DeviationError,
    },
    #[error("the marker layout gives {count} markers, more than the {max} allowed")]
    TooManyMarkers { count: Real, max: usize },
    #[error("refractive index {name} = {value} must be at least 1")]
    Index { name: String, value: Real },
    #[error("the {what} ({x}, {y}) has length {len} >= 1; it must lie inside the unit disk")]
    Tilt {
        what: &'static str,
        x: Real,
        y: Real,
        len: Real,
    },
}

/// The refracting layers and the contact surface of a sensor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Design {
    pub frame: FrameKind,
    pub surfaces: Vec<SurfaceSpec>,
    pub contact: ShapeSpec,
}

impl Design {
    /// Pose of {S} (maps {S} coordinates to left camera coordinates).
    pub fn s_pose(&self, v: &Values) -> Result<Iso3, DesignError> {
        match self.frame {
            FrameKind::Plane => {
                let (zx, zy) = (v.get("z_x")?, v.get("z_y")?);
                let len2 = zx * zx + zy * zy;
                if len2 >= 1.0 || !len2.is_finite() {
                    return Err(DesignError::Tilt {
                        what: "plane normal tilt (z_x, z_y)",
                        x: zx,
                        y: zy,
                        len: len2.sqrt(),
                    });
                }
                let n = Vec3::new(zx, zy, (1.0 - len2).sqrt());
                let x = (Vec3::x() - n * n.x).normalize();
                let y = n.cross(&x);
                let origin = n * v.get("d_xy")?;
                Ok(pose_from_axes(x, y, n, origin))
            }
            FrameKind::Origin => {
                let (xy, xz) = (v.get_or("x_y", 0.0), v.get_or("x_z", 0.0));
                let len2 = xy * xy + xz * xz;
                if len2 >= 1.0 || !len2.is_finite() {
                    return Err(DesignError::Tilt {
                        what: "x-axis tilt (x_y, x_z)",
                        x: xy,
                        y: xz,
                        len: len2.sqrt(),
                    });
                }
                let x = Vec3::new((1.0 - len2).sqrt(), xy, xz);
                let z = (Vec3::z() - x * x.z).normalize();
                let y = z.cross(&x);
                let origin = Vec3::new(v.get("d_x")?, v.get("d_y")?, v.get("d_z")?);
                Ok(pose_from_axes(x, y, z, origin))
            }
        }
    }

    /// The layer stack for these values.
    pub fn stack(&self, v: &Values) -> Result<LayerStack, DesignError> {
        let pose = self.s_pose(v)?;
        let mut interfaces = Vec::with_capacity(self.surfaces.len());
        // One range lookup decides whether any surface is deviated, so that stacks without
        // deviation values (the usual case) do not format and look up term names.
        let any_deviation =
            v.0.range::<str, _>((
                std::ops::Bound::Included(DEVIATION_PREFIX),
                std::ops::Bound::Unbounded,
            ))
            .next()
            .is_some_and(|(k, _)| k.starts_with(DEVIATION_PREFIX));
        for (index, s) in self.surfaces.iter().enumerate() {
            let mu = s.medium.resolve(v)?;
            if !(mu >= 1.0 && mu.is_finite()) {
                return Err(DesignError::Index {
                    name: s.medium.name().unwrap_or("(literal)").to_string(),
                    value: mu,
                });
            }
            let mut surface = s
                .shape
                .build(&pose, v)
                .map_err(|source| DesignError::Shape {
                    index,
                    name: s.name.clone(),
                    source,
                })?;
            if any_deviation {
                if let Some(d) = deviation_of(v, index) {
                    surface =
                        surface
                            .with_deviation(d)
                            .map_err(|source| DesignError::Deviation {
                                index,
                                name: s.name.clone(),
                                source,
                            })?;
                }
            }
            interfaces.push(Interface { surface, mu });
        }
        Ok(LayerStack::new(interfaces))
    }

    /// The contact (outer gel) surface at rest, posed in the camera frame.
    pub fn contact_surface(&self, v: &Values) -> Result<Surface, DesignError> {
        let pose = self.s_pose(v)?;
        self.contact.build(&pose, v).map_err(DesignError::Contact)
    }

    /// The contact surface in {S} itself.
    pub fn contact_in_s(&self, v: &Values) -> Result<Surface, DesignError> {
        self.contact
            .build(&Iso3::identity(), v)
            .map_err(DesignError::Contact)
    }

    /// The value names this design reads: frame values, media, shape numbers.
    pub fn value_names(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .frame
            .value_names()
            .iter()
            .map(|s| s.to_string())
            .collect();
        for s in &self.surfaces {
            names.extend(s.medium.name().map(str::to_string));
            names.extend(s.shape.value_names().into_iter().map(str::to_string));
        }
        names.extend(self.contact.value_names().into_iter().map(str::to_string));
        let mut seen = std::collections::BTreeSet::new();
        names.retain(|n| seen.insert(n.clone()));
        names
    }

    /// Names of the values used as refractive indices.
    pub fn index_names(&self) -> Vec<String> {
        let mut seen = std::collections::BTreeSet::new();
        self.surfaces
            .iter()
            .filter_map(|s| s.medium.name().map(str::to_string))
            .filter(|n| seen.insert(n.clone()))
            .collect()
    }
}

/// Prefix of the geometry values that hold shape-deviation coefficients.
pub const DEVIATION_PREFIX: &str = "dev";

/// Name of the geometry value holding term `term` (0..12, the order of
/// [`crate::geometry::deviation::basis`]) of refracting surface `surface`'s shape deviation (mm).
pub fn deviation_value_name(surface: usize, term: usize) -> String {
    format!("{DEVIATION_PREFIX}{surface}_{term}")
}

/// Name of the geometry value holding term `term` of the contact (marker) surface's deviation:
/// it moves the markers, not any ray, so only MBSC's layout reads it.
pub fn contact_value_name(term: usize) -> String {
    format!("{DEVIATION_PREFIX}c_{term}")
}

/// The deviation of surface `index` if any of its terms is among the values (absent terms are 0).
pub fn deviation_of(v: &Values, index: usize) -> Option<ShellDeviation> {
    let mut c = [0.0; TERMS];
    let mut any = false;
    for (k, ck) in c.iter_mut().enumerate() {
        if let Some(x) = v.0.get(&deviation_value_name(index, k)) {
            *ck = *x;
            any = true;
        }
    }
    any.then_some(ShellDeviation::new(c))
}

fn pose_from_axes(x: Vec3, y: Vec3, z: Vec3, origin: Vec3) -> Iso3 {
    let m = Mat3::from_columns(&[x, y, z]);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
    Iso3::from_parts(Translation3::from(origin), rot)
}
