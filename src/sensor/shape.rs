//! Surface shapes as a sensor design declares them (in the refracting-surface frame {S}), and
//! numbers that are either literal or the name of a geometry value, so that any number of a design
//! can be calibrated and two surfaces can share one value (a tie).

use super::values::{Values, ValuesError};
use crate::geometry::math::{Iso3, Real, Vec3};
use crate::geometry::surface::{Clip, Patch, Primitive, Quadric, Surface};
use serde::{Deserialize, Serialize};

/// A literal number, or the name of a value in the geometry's value table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Num {
    Lit(Real),
    Name(String),
}

impl Num {
    pub fn resolve(&self, values: &Values) -> Result<Real, ValuesError> {
        match self {
            Num::Lit(x) => Ok(*x),
            Num::Name(n) => values.get(n),
        }
    }
    pub fn name(&self) -> Option<&str> {
        match self {
            Num::Name(n) => Some(n),
            Num::Lit(_) => None,
        }
    }
}

impl From<Real> for Num {
    fn from(x: Real) -> Self {
        Num::Lit(x)
    }
}

/// A half-space clip in {S}: keep points with `normal . p <= offset`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipSpec {
    pub normal: [Real; 3],
    #[serde(default)]
    pub offset: Real,
}

/// One shape of a design, in {S}.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ShapeSpec {
    /// The plane z = offset, normal along +z of {S}; `aperture` limits it to a disk.
    Plane {
        offset: Num,
        #[serde(default)]
        aperture: Option<Real>,
    },
    /// A sphere; `hemisphere = true` keeps z >= centre z (a dome over the cameras).
    Sphere {
        radius: Num,
        #[serde(default = "zero3")]
        center: [Real; 3],
        #[serde(default)]
        hemisphere: bool,
        #[serde(default)]
        clips: Vec<ClipSpec>,
    },
    /// An axis-aligned ellipsoid with semi-axes (a, b, c) along x, y, z of {S}.
    Ellipsoid {
        semi_axes: [Num; 3],
        #[serde(default = "zero3")]
        center: [Real; 3],
        #[serde(default)]
        hemisphere: bool,
        #[serde(default)]
        clips: Vec<ClipSpec>,
    },
    /// A circular cylinder about the z axis of {S} through `center`.
    Cylinder {
        radius: Num,
        #[serde(default = "zero3")]
        center: [Real; 3],
        #[serde(default)]
        clips: Vec<ClipSpec>,
    },
    /// A general quadric: `axx x^2 + ayy y^2 + azz z^2 + 2axy xy + 2axz xz + 2ayz yz
    /// + 2bx x + 2by y + 2bz z + c = 0`, coefficients in that order.
    Quadric {
        coefficients: [Real; 10],
        #[serde(default)]
        clips: Vec<ClipSpec>,
    },
    /// Several clipped shapes forming one surface (a capsule tip: cylinder plus hemisphere).
    Patches { patches: Vec<ShapeSpec> },
}

fn zero3() -> [Real; 3] {
    [0.0; 3]
}

/// Why a shape could not be built.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ShapeError {
    #[error(transparent)]
    Value(#[from] ValuesError),
    #[error("{what} must be positive and finite, got {value}")]
    NotPositive { what: &'static str, value: Real },
    #[error("clip normal {0:?} is zero or not finite")]
    BadClip([Real; 3]),
    #[error("a `patches` shape needs at least one patch, and patches cannot nest")]
    BadPatches,
}

fn positive(what: &'static str, value: Real) -> Result<Real, ShapeError> {
    if value > 0.0 && value.is_finite() {
        Ok(value)
    } else {
        Err(ShapeError::NotPositive { what, value })
    }
}

fn clips(specs: &[ClipSpec], shift: Vec3) -> Result<Vec<Clip>, ShapeError> {
    specs
        .iter()
        .map(|c| {
            let n = Vec3::from(c.normal);
            if !(n.norm() > 0.0 && n.iter().all(|x| x.is_finite())) {
                return Err(ShapeError::BadClip(c.normal));
            }
            let n = n.normalize();
            // Clips are written in {S}; patches live in a frame shifted by `shift`.
            Ok(Clip::HalfSpace {
                normal: n,
                offset: c.offset - n.dot(&shift),
            })
        })
        .collect()
}

impl ShapeSpec {
    /// Builds the surface posed in the camera frame, given the pose of {S}.
    pub fn build(&self, s_pose: &Iso3, values: &Values) -> Result<Surface, ShapeError> {
        if let ShapeSpec::Patches { patches } = self {
            if patches.is_empty() {
                return Err(ShapeError::BadPatches);
            }
            let mut out = Vec::new();
            for p in patches {
                if matches!(p, ShapeSpec::Patches { .. }) {
                    return Err(ShapeError::BadPatches);
                }
                // Each patch is expressed in {S} itself (its centre baked into the primitive).
                out.push(p.patch_in_s(values)?);
            }
            return Ok(Surface::new(*s_pose, out));
        }
        Ok(Surface::new(*s_pose, vec![self.patch_in_s(values)?]))
    }

    /// The patch with its primitive written directly in {S}.
    fn patch_in_s(&self, values: &Values) -> Result<Patch, ShapeError> {
        match self {
            ShapeSpec::Plane { offset, aperture } => {
                let mut patch = Patch::new(Primitive::Plane {
                    offset: offset.resolve(values)?,
                });
                if let Some(r) = aperture {
                    patch = patch.clipped(Clip::MaxRadius {
                        radius: positive("aperture", *r)?,
                    });
                }
                Ok(patch)
            }
            ShapeSpec::Sphere {
                radius,
                center,
                hemisphere,
                clips: cs,
            } => {
                let r = positive("radius", radius.resolve(values)?)?;
                let c = Vec3::from(*center);
                dome_patch(
                    Primitive::Sphere {
                        center: c,
                        radius: r,
                    },
                    c,
                    *hemisphere,
                    cs,
                )
            }
            ShapeSpec::Ellipsoid {
                semi_axes,
                center,
                hemisphere,
                clips: cs,
            } => {
                let a = positive("semi_axes[0]", semi_axes[0].resolve(values)?)?;
                let b = positive("semi_axes[1]", semi_axes[1].resolve(values)?)?;
                let cc = positive("semi_axes[2]", semi_axes[2].resolve(values)?)?;
                let c = Vec3::from(*center);
                let prim = Primitive::Quadric(shifted(Quadric::ellipsoid(a, b, cc), c));
                dome_patch(prim, c, *hemisphere, cs)
            }
            ShapeSpec::Cylinder {
                radius,
                center,
                clips: cs,
            } => {
                let r = positive("radius", radius.resolve(values)?)?;
                let c = Vec3::from(*center);
                let prim = Primitive::Quadric(shifted(Quadric::cylinder_z(r), c));
                let mut patch = Patch::new(prim);
                patch.clips = clips(cs, Vec3::zeros())?;
                Ok(patch)
            }
            ShapeSpec::Quadric {
                coefficients,
                clips: cs,
            } => {
                let mut patch = Patch::new(Primitive::Quadric(Quadric::from_coefficients(
                    *coefficients,
                )));
                patch.clips = clips(cs, Vec3::zeros())?;
                Ok(patch)
            }
            ShapeSpec::Patches { .. } => Err(ShapeError::BadPatches),
        }
    }

    /// Names of geometry values this shape refers to.
    pub fn value_names(&self) -> Vec<&str> {
        match self {
            ShapeSpec::Plane { offset, .. } => offset.name().into_iter().collect(),
            ShapeSpec::Sphere { radius, .. } | ShapeSpec::Cylinder { radius, .. } => {
                radius.name().into_iter().collect()
            }
            ShapeSpec::Ellipsoid { semi_axes, .. } => {
                semi_axes.iter().filter_map(|n| n.name()).collect()
            }
            ShapeSpec::Quadric { .. } => Vec::new(),
            ShapeSpec::Patches { patches } => {
                patches.iter().flat_map(|p| p.value_names()).collect()
            }
        }
    }
}

fn dome_patch(
    prim: Primitive,
    center: Vec3,
    hemisphere: bool,
    cs: &[ClipSpec],
) -> Result<Patch, ShapeError> {
    let mut patch = Patch::new(prim);
    if hemisphere {
        patch = patch.clipped(Clip::HalfSpace {
            normal: -Vec3::z(),
            offset: -center.z,
        });
    }
    patch.clips.extend(clips(cs, Vec3::zeros())?);
    Ok(patch)
}

/// The quadric `q` moved so that its origin sits at `c`: q(p - c).
fn shifted(q: Quadric, c: Vec3) -> Quadric {
    // (p-c)^T A (p-c) + 2 b.(p-c) + k = p^T A p + 2 (b - A c).p + (c^T A c - 2 b.c + k)
    Quadric {
        a: q.a,
        b: q.b - q.a * c,
        c: c.dot(&(q.a * c)) - 2.0 * q.b.dot(&c) + q.c,
    }
}
