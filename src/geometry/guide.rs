//! Forward projection of many points of one sensor from a table: each camera's projections at the
//! nodes of a box around the points, so that Gauss-Newton
//! ([`StereoModel::project_normalised_near`]) starts within about 1e-4 (normalised) of the answer
//! and ends after two traces, instead of the three it takes from the pinhole.
//! `gelstereo project` builds one over the gel the markers move in.
//!
//! A node is projected when a point first needs it, so a few points cost a few nodes, and the
//! parts of the box outside the gel (most of it behind a dome), whose nodes fail slowly, cost
//! nothing unless a point lies there. The table only chooses where Gauss-Newton starts: every
//! pixel is converged to the same tolerance as without it (so it may differ in the last
//! digits), and a point the table does not cover, or whose guided start fails, is projected
//! from the pinhole as before.

use super::math::{Mat3, Real, Vec2, Vec3};
use super::stereo::{Side, StereoModel};
use std::sync::OnceLock;

/// Nodes along the camera's pinhole coordinates x/z and y/z, and along its depth z. Trilinear
/// interpolation between them is within about 1e-4 (normalised) of the converged projection on
/// the four designs, from where Gauss-Newton's second step is its last.
const NODES: [usize; 3] = [33, 33, 9];
/// The box is the points' own in those coordinates, widened on every side by this fraction of
/// its extent (and by [`PAD`]): points pressed a little deeper or further out are still inside.
const MARGIN: Real = 0.25;
/// Absolute widening, so that a box of one point has cells.
const PAD: Real = 1e-6;

/// See the module documentation.
#[derive(Clone, Debug)]
pub struct ProjectionGuide<'a> {
    model: &'a StereoModel,
    tables: [Option<Table>; 2],
}

/// One camera's table.
#[derive(Clone, Debug)]
struct Table {
    origin: Vec3,
    rot: Mat3,
    /// The box's low corner and the node spacing, in (x/z, y/z, z) of the camera's frame.
    lo: [Real; 3],
    step: [Real; 3],
    side: Side,
    /// Undistorted normalised coordinates at node (i, j, k), index `(i * NODES[1] + j) * NODES[2]
    /// + k`, once a point needed it; NaN where the node has no projection.
    nodes: Vec<OnceLock<[Real; 2]>>,
}

impl<'a> ProjectionGuide<'a> {
    /// Tables of both cameras over the box of `points` (left camera frame, mm), their nodes not
    /// yet projected.
    pub fn new(model: &'a StereoModel, points: &[Vec3]) -> Self {
        Self {
            model,
            tables: [Side::Left, Side::Right].map(|side| Table::build(model, side, points)),
        }
    }

    /// [`StereoModel::project`], started from the table.
    pub fn project(&self, side: Side, x: &Vec3) -> Option<Vec2> {
        let guess = self.tables[side as usize]
            .as_ref()
            .and_then(|t| t.guess(self.model, x));
        // A start that does not trace falls back to the pinhole inside; one that traces but
        // does not converge (rare: the nodes around it converged) is retried from the pinhole.
        let n = self
            .model
            .project_normalised_near(side, x, guess)
            .or_else(|| guess.and_then(|_| self.model.project_normalised(side, x)))?;
        self.model.pixel_in_image(side, n)
    }

    /// Both cameras' pixels for a point, as [`StereoModel::project_pair`].
    pub fn project_pair(&self, x: &Vec3) -> (Option<Vec2>, Option<Vec2>) {
        (self.project(Side::Left, x), self.project(Side::Right, x))
    }
}

impl Table {
    fn build(model: &StereoModel, side: Side, points: &[Vec3]) -> Option<Self> {
        let (origin, rot) = model.camera_pose(side);
        let mut lo = [Real::INFINITY; 3];
        let mut hi = [Real::NEG_INFINITY; 3];
        for p in points {
            if let Some(c) = coords(origin, &rot, p) {
                for d in 0..3 {
                    lo[d] = lo[d].min(c[d]);
                    hi[d] = hi[d].max(c[d]);
                }
            }
        }
        if !(lo.iter().chain(&hi).all(|v| v.is_finite())) {
            return None;
        }
        let mut step = [0.0; 3];
        for d in 0..3 {
            let pad = MARGIN * (hi[d] - lo[d]) + PAD;
            lo[d] -= pad;
            if d == 2 {
                // Depth must stay in front of the camera.
                lo[d] = lo[d].max(PAD);
            }
            step[d] = (hi[d] + pad - lo[d]) / (NODES[d] - 1) as Real;
        }
        Some(Self {
            origin,
            rot,
            lo,
            step,
            side,
            nodes: (0..NODES.iter().product())
                .map(|_| OnceLock::new())
                .collect(),
        })
    }

    /// The projection at node `idx`, computed the first time it is asked for.
    fn node(&self, model: &StereoModel, idx: usize) -> [Real; 2] {
        *self.nodes[idx].get_or_init(|| {
            let (i, j, k) = (
                idx / (NODES[1] * NODES[2]),
                (idx / NODES[2]) % NODES[1],
                idx % NODES[2],
            );
            let z = self.lo[2] + self.step[2] * k as Real;
            let a = self.lo[0] + self.step[0] * i as Real;
            let b = self.lo[1] + self.step[1] * j as Real;
            let x = self.origin + self.rot * Vec3::new(a * z, b * z, z);
            model
                .project_normalised(self.side, &x)
                .map_or([Real::NAN; 2], |n| [n.x, n.y])
        })
    }

    /// Trilinear interpolation of the cell holding `x`; `None` outside the box or where a corner
    /// has no projection.
    fn guess(&self, model: &StereoModel, x: &Vec3) -> Option<Vec2> {
        let c = coords(self.origin, &self.rot, x)?;
        let mut base = [0usize; 3];
        let mut frac = [0.0; 3];
        for d in 0..3 {
            let u = (c[d] - self.lo[d]) / self.step[d];
            if !(0.0..=(NODES[d] - 1) as Real).contains(&u) {
                return None;
            }
            base[d] = (u as usize).min(NODES[d] - 2);
            frac[d] = u - base[d] as Real;
        }
        let mut n = [0.0; 2];
        for corner in 0..8 {
            let mut w = 1.0;
            let mut at = [0usize; 3];
            for d in 0..3 {
                let up = (corner >> d) & 1 == 1;
                at[d] = base[d] + up as usize;
                w *= if up { frac[d] } else { 1.0 - frac[d] };
            }
            let v = self.node(model, (at[0] * NODES[1] + at[1]) * NODES[2] + at[2]);
            // A corner without a projection is NaN, and NaN times a zero weight is NaN too.
            n[0] += w * v[0];
            n[1] += w * v[1];
        }
        (n[0].is_finite() && n[1].is_finite()).then(|| Vec2::new(n[0], n[1]))
    }
}

/// A point's (x/z, y/z, z) in a camera's frame; `None` behind it.
#[inline]
fn coords(origin: Vec3, rot: &Mat3, p: &Vec3) -> Option<[Real; 3]> {
    let q = rot.transpose() * (p - origin);
    (q.z > 0.0).then(|| [q.x / q.z, q.y / q.z, q.z])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SensorConfig;
    use crate::geometry::math::Rng;

    /// On every design, over the gel `gelstereo project` builds its table for: the table's start
    /// is near the answer at the markers (so it is used), and guided pixels are the unguided ones
    /// to 1e-9 px, visible or not, for points around every marker (a dome's rim markers
    /// included) and far from them, in the box and outside it.
    #[test]
    fn guided_projection_is_the_projection() {
        for name in ["tip", "palm2", "palm1", "biotip"] {
            let cfg = SensorConfig::builtin(name).unwrap();
            let model = cfg.model();
            let markers: Vec<Vec3> = cfg
                .markers_at(&cfg.values)
                .unwrap()
                .iter()
                .map(|m| m.position)
                .collect();
            let gel = crate::calibration::predict::gel_samples(&cfg, &model, &cfg.values);
            let guide = ProjectionGuide::new(&model, &gel);
            let mut near = 0;
            for m in &markers {
                for side in [Side::Left, Side::Right] {
                    let (Some(n), Some(t)) = (
                        model.project_normalised(side, m),
                        guide.tables[side as usize].as_ref(),
                    ) else {
                        continue;
                    };
                    if t.guess(&model, m).is_some_and(|g| (g - n).amax() < 1e-3) {
                        near += 1;
                    }
                }
            }
            assert!(
                near > markers.len(),
                "{name}: the table guides {near} projections"
            );
            let mut rng = Rng::new(7);
            let mut seen = 0;
            for k in 0..4000 {
                let m = markers[k % markers.len()];
                // Within the gel's depth, laterally a few pitches off, and some far outside.
                let spread = if k % 10 == 0 { 20.0 } else { 1.5 };
                let x = m + Vec3::new(rng.normal(), rng.normal(), rng.normal()) * spread;
                for side in [Side::Left, Side::Right] {
                    let (a, b) = (guide.project(side, &x), model.project(side, &x));
                    match (a, b) {
                        (Some(a), Some(b)) => {
                            seen += 1;
                            assert!((a - b).amax() < 1e-9, "{name} {side:?} {x:?}: {a} vs {b}");
                        }
                        (None, None) => {}
                        _ => panic!("{name} {side:?} {x:?}: guided {a:?}, unguided {b:?}"),
                    }
                }
            }
            assert!(seen > 2000, "{name}: {seen} visible");
        }
    }
}
