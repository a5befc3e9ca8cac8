//! The checkerboard scenes' script: a board pressed into the gel (tilted on a flat one, tangent
//! to a curved one) or held before the bare cameras in air, at random poses that both images
//! and the checkerboard detector take.

use super::probe_depths;
use super::Simulation;
use crate::config::SensorConfig;
use crate::geometry::math::{Iso3, Mat3, Real, Rng, Rot3, UnitQuat, Vec3};
use crate::geometry::Side;
use crate::sensor::PaperDesign;
use crate::sim::render::{Board, FrameSpec, Paint, View};
use crate::sim::sensor::{tangent_basis, RestShape};
use crate::sim::SimError;
use nalgebra::Translation3;

/// Largest tilt (degrees) of a board pressed into a flat gel when not told otherwise: a hand
/// pressing a rigid board holds it within a few degrees of the plate (the unit tests'
/// `tests/common/calibration.rs`'s `board_views` use the same: Tip 10, Palm2.0 8).
pub fn default_board_tilt(cfg: &SensorConfig) -> Real {
    match cfg.design_kind {
        Some(PaperDesign::Tip) => 10.0,
        _ => 8.0,
    }
}

/// Deepest point (mm) of a board pressed into a flat gel: the design's deepest probe press (Tip
/// 3.0, Palm2.0 3.5), within the scene's guard of 0.85 gel thicknesses. Every square touching
/// the gel needs the depth: a board tilted by 8 degrees spans 2.2-3.6 mm across Palm2.0's 20 x 16
/// mm of squares.
pub fn board_max_depth(cfg: &SensorConfig) -> Real {
    probe_depths(cfg).last().copied().unwrap_or(1.0)
}

/// How far (mm) the shallowest square corner of a tilted board is pressed in at most: boards
/// are seen at several depths, not all just touching.
const BOARD_PRESS_MM: Real = 1.0;

impl Simulation {
    /// The board pressed into the gel, or (`in_air`) the one held before the bare cameras.
    fn board(&self, in_air: bool) -> Result<Board, SimError> {
        let cfg = &self.sensor.config;
        let b = if in_air { cfg.air_board } else { cfg.board }.ok_or_else(|| {
            SimError::Unsupported(
                "this configuration has no [calibration] board = { cols, rows, square }".into(),
            )
        })?;
        Ok(Board {
            spec: b,
            border: b.square,
        })
    }

    fn corners_visible(&self, board: &Board, pose: &Iso3, in_air: bool) -> bool {
        board.corners().iter().all(|(_, _, p)| {
            let x = pose.transform_point(&(*p).into()).coords;
            let (l, r) = self.project(&x, in_air);
            l.is_some() && r.is_some()
        })
    }

    /// Whether a board pose (in air, or pressed into the gel) gives a view the checkerboard
    /// detector takes in both images:
    /// image around the outermost corners for `AIR_MARGIN_SQUARES` squares every way (a board
    /// cut by the image edge is rejected as partial), and, for a half-turn symmetric board, one
    /// candidate for corner (0,0) clearly nearer the image's top-left than the other (the
    /// detector's ordering rule; else it rejects the view as ambiguous).
    fn pose_usable(&self, board: &Board, pose: &Iso3, in_air: bool) -> bool {
        // From the pattern's edge, which is one square beyond the outermost corners.
        let e = (AIR_MARGIN_SQUARES - 1.0) * board.square();
        let (w, h) = (board.width(), board.height());
        let k = 8;
        let outline = (0..=k).flat_map(|i| {
            let t = i as Real / k as Real;
            let (x, y) = (-e + t * (w + 2.0 * e), -e + t * (h + 2.0 * e));
            [
                Vec3::new(x, -e, 0.0),
                Vec3::new(x, h + e, 0.0),
                Vec3::new(-e, y, 0.0),
                Vec3::new(w + e, y, 0.0),
            ]
        });
        let project = |p: Vec3| self.project(&pose.transform_point(&p.into()).coords, in_air);
        if !outline.into_iter().all(|p| {
            let (l, r) = project(p);
            l.is_some() && r.is_some()
        }) {
            return false;
        }
        // Symmetric under a half turn when the inner corners' sum is even.
        let (nc, nr) = board.spec.inner_corners();
        if (nc + nr) % 2 == 1 {
            return true;
        }
        // The candidates for corner (0,0): the grid's two ends (all four corners for a square
        // grid, which is symmetric under a quarter turn too).
        let sq = board.square();
        let at = |c: u32, r: u32| Vec3::new(c as Real * sq, r as Real * sq, 0.0);
        let mut candidates = vec![at(1, 1), at(nc, nr)];
        if nc == nr {
            candidates.extend([at(nc, 1), at(1, nr)]);
        }
        for side in 0..2 {
            let px = |p: Vec3| {
                let (l, r) = project(p);
                if side == 0 {
                    l
                } else {
                    r
                }
            };
            let (Some(a), Some(b)) = (px(at(1, 1)), px(at(2, 1))) else {
                return false;
            };
            let spacing = (b - a).norm();
            let mut d: Vec<Real> = candidates
                .iter()
                .filter_map(|c| px(*c).map(|q| q.norm()))
                .collect();
            d.sort_by(Real::total_cmp);
            if d.len() < candidates.len() || d[1] - d[0] < AIR_ORDER_CLEARANCE * spacing {
                return false;
            }
        }
        true
    }

    pub(super) fn script_board(
        &self,
        rng: &mut Rng,
        in_air: bool,
    ) -> Result<Vec<FrameSpec>, SimError> {
        let board = self.board(in_air)?;
        let n = self.frame_count(if in_air { 20 } else { 15 });
        let centre_b = Vec3::new(0.5 * board.width(), 0.5 * board.height(), 0.0);
        let mut out = Vec::with_capacity(n);
        let shape = &self.sensor.contact;
        let visible = if in_air {
            Vec::new()
        } else {
            self.visible_markers()
        };
        if !in_air && visible.is_empty() {
            return Err(SimError::Unsupported(
                "the contact surface is not visible in both cameras".into(),
            ));
        }
        if !in_air && !shape.can_deform() {
            return Err(SimError::Unsupported(
                "a board can only be pressed onto plane, sphere or ellipsoid contact surfaces"
                    .into(),
            ));
        }
        let cam = *self.sensor.model.camera(Side::Left);
        let flat = matches!(shape, RestShape::Plane { .. });
        let tilt_max = self.board_tilt().unwrap_or(0.0).to_radians();
        let (mut tries, max_tries) = (0usize, 400 * n.max(1));
        while out.len() < n {
            tries += 1;
            if tries > max_tries {
                return Err(SimError::Unsupported(format!(
                    "found only {} of {n} board poses with every corner visible in both cameras",
                    out.len()
                )));
            }
            let spin = rng.range(0.0, std::f64::consts::TAU);
            let pose = if in_air {
                // A person waving the board in front of the cameras: filling much of the image,
                // its centre up to 30% of the image off-centre (views towards the edges, where the
                // distortion shows, decouple it from the stereo rotation: with centres within
                // 12.5%, the Tip's 7 x 5 board gave the rotation to only 0.013 degrees), tilted by
                // 10 to 40 degrees about a random in-plane axis. Poses the detector would reject
                // are drawn again (`pose_usable`), so every view counts in both cameras.
                // Wider ranges did not pay on the Tip (measured with a margin of four squares):
                // tilts of 25 to 55 degrees cost corner accuracy (up to 0.07 px) for no better
                // rotation, and offsets up to 45% with boards of 35 to 60% gave the same
                // rotation std (0.013 to 0.017 degrees), the margin in both images keeping the
                // accepted centres within about 40%.
                let frac = rng.range(0.55, 0.85);
                let diag =
                    (board.width() + 2.0 * board.border).hypot(board.height() + 2.0 * board.border);
                let z = cam.fx * diag / (frac * cam.width.min(cam.height) as Real * 1.3);
                let off = Vec3::new(
                    rng.range(-0.3, 0.3) * z * cam.width as Real / cam.fx,
                    rng.range(-0.3, 0.3) * z * cam.height as Real / cam.fy,
                    0.0,
                );
                let tilt_axis = rng.range(0.0, std::f64::consts::TAU);
                let tilt = rng.range(10.0f64, 40.0).to_radians();
                let rot = Rot3::from_axis_angle(
                    &nalgebra::Unit::new_normalize(Vec3::new(
                        tilt_axis.cos(),
                        tilt_axis.sin(),
                        0.0,
                    )),
                    tilt,
                ) * Rot3::from_axis_angle(&Vec3::z_axis(), spin);
                let base = self.sensor.model.rig().translation * 0.5;
                let centre = Vec3::new(base.x, base.y, 0.0) + off + Vec3::new(0.0, 0.0, z);
                let q = UnitQuat::from_rotation_matrix(&rot);
                Iso3::from_parts(Translation3::from(centre - q * centre_b), q)
            } else {
                let at = visible[rng.below(visible.len())];
                let c = shape.retract(&at);
                let nrm = shape.normal(&c);
                let (e1, e2) = tangent_basis(&nrm);
                let ex = e1 * spin.cos() + e2 * spin.sin();
                let ey = nrm.cross(&ex);
                let rot = Mat3::from_columns(&[ex, ey, nrm]);
                let mut q = UnitQuat::from_rotation_matrix(&Rot3::from_matrix_unchecked(rot));
                let (w, h) = (board.width(), board.height());
                let squares = [
                    Vec3::zeros(),
                    Vec3::new(w, 0.0, 0.0),
                    Vec3::new(w, h, 0.0),
                    Vec3::new(0.0, h, 0.0),
                ];
                let guard = 0.85 * self.gel_thickness(&c, &nrm);
                let mut depth: Real = 0.0;
                if flat && tilt_max > 0.0 {
                    // Pressed in at a tilt, as a hand does: a board parallel to the plate cannot
                    // show the gel's index, a tilted one spans depths a wrong index stretches.
                    let phi = rng.range(0.0, std::f64::consts::TAU);
                    let axis = nalgebra::Unit::new_normalize(e1 * phi.cos() + e2 * phi.sin());
                    let mut tilt = rng.range(0.0, tilt_max);
                    let limit = board_max_depth(&self.sensor.config).min(guard);
                    // Depths below the rest plane at no press: every square corner in contact
                    // needs the shallowest at 0 or deeper, the border's deepest within `limit`.
                    let below = |q: &UnitQuat, p: &Vec3| -(q * (p - centre_b)).dot(&nrm);
                    let span = |q: &UnitQuat| {
                        let deepest = board
                            .outline()
                            .iter()
                            .map(|p| below(q, p))
                            .fold(Real::NEG_INFINITY, Real::max);
                        let shallowest = squares
                            .iter()
                            .map(|p| below(q, p))
                            .fold(Real::INFINITY, Real::min);
                        (deepest - shallowest, shallowest)
                    };
                    let mut tilted = UnitQuat::from_axis_angle(&axis, tilt) * q;
                    let (mut sp, _) = span(&tilted);
                    if sp > limit {
                        // Depths about an in-plane axis grow as sin(tilt): the largest that fits.
                        tilt = (limit / sp * tilt.sin()).min(1.0).asin();
                        tilted = UnitQuat::from_axis_angle(&axis, tilt) * q;
                        sp = span(&tilted).0;
                    }
                    let press = rng.range(0.0, (limit - sp).clamp(0.0, BOARD_PRESS_MM));
                    q = tilted;
                    depth = press - span(&q).1;
                } else {
                    // Press deep enough that the squares (all corners) touch the gel.
                    for p in squares {
                        let x = c + q * (p - centre_b);
                        let below = shape.retract(&x);
                        depth = depth.max((x - below).dot(&nrm));
                    }
                    if !flat {
                        depth += 0.02;
                    }
                }
                if depth > guard {
                    continue;
                }
                let origin = c - nrm * depth - q * centre_b;
                Iso3::from_parts(Translation3::from(origin), q)
            };
            // Tilted boards are posed for the detector as in-air ones are (boards laid flat keep
            // today's poses, of which the detector rejects about one in fifteen).
            let checked = in_air || (flat && tilt_max > 0.0);
            if !self.corners_visible(&board, &pose, in_air)
                || (checked && !self.pose_usable(&board, &pose, in_air))
            {
                continue;
            }
            out.push(FrameSpec {
                view: View::Board {
                    board,
                    pose,
                    in_air,
                },
                paint: Paint::Nothing,
                exposure: 1.0,
            });
        }
        // How often the drawn poses pass: a board too large for the margin shows here first.
        tracing::debug!(
            "{} board poses: {n} of {tries} drawn usable",
            if in_air { "in-air" } else { "pressed" }
        );
        Ok(out)
    }

    /// Thickness of the gel at a contact point: distance along the inward normal to the last
    /// refracting interface (infinite if it cannot be found).
    fn gel_thickness(&self, c: &Vec3, n: &Vec3) -> Real {
        self.sensor
            .model
            .stack
            .interfaces
            .last()
            .and_then(|i| {
                i.surface
                    .intersect(&crate::geometry::Ray::new(*c, -n))
                    .map(|h| h.t)
            })
            .unwrap_or(Real::INFINITY)
    }
}

/// Image around an in-air board's outermost corners, in squares: two, the outer squares and the
/// board's one-square white border, so the whole board is in both images. More costs the views
/// the image's edges, where `reconstruct` needs the distortion: on Palm2.0 (seed 1, 20 views) the
/// calibrated rig then reconstructs points in the gel to 0.044 mm with 3 squares and 0.119 mm
/// with 4, against 0.017 mm with 2, and the rotation's std rises from 0.0075 to 0.0095 degrees.
const AIR_MARGIN_SQUARES: Real = 2.0;

/// How much nearer the image's top-left (in grid spacings) one candidate for a symmetric board's
/// corner (0,0) must be than the others; the detector rejects views under one spacing.
const AIR_ORDER_CLEARANCE: Real = 2.0;
