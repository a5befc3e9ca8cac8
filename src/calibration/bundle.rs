//! Bundle adjustment of pressed boards and rest markers: the statistically efficient form of the
//! joint UMMR + MBSC calibration.
//!
//! UMMR's terms (every corner pair's distance, every row against every column) are functions of
//! the same few corners, so weighing them as independent overstates what they know and lets a
//! precise-looking board term pull the plate's distance off (measured: d_xy 0.03 mm off with a
//! reported deviation of 0.005 mm). Here each board pose is an unknown of its own (six per view),
//! each corner a reprojection residual in both images through the candidate stack, and the rest
//! markers add our MBSC's reprojection residuals of the known layout. The two groups' pixel noise
//! is estimated from their own residuals, and the deviations come from the whole information
//! matrix, the board poses marginalised, so a direction the data leaves open shows. Where a
//! group's noise floor is known (the markers' frame-to-frame noise, the corners' response to their
//! images' noise) its residuals' excess over it counts as bias correlated over neighbours, which
//! weakens that group's information ([`super::mbsc::bias_factor`]).
//!
//! Why boards and markers together: a pose-free board cannot see where the reconstruction sits in
//! depth (behind a flat plate a wrong plate distance is nearly a rigid shift), the markers can; a
//! board pressed in at a tilt sees the gel's index (a wrong one stretches it in depth), markers on
//! one plane barely do.

use super::crb::Predictor;
use super::mbsc::Observation;
use super::solve::{self, Damping, LmOptions};
use super::ummr::BoardView;
use crate::config::SensorConfig;
use crate::geometry::math::UnitQuat;
use crate::geometry::{Side, StereoModel, Vec2, Vec3};
use crate::sensor::params::Parameterisation;
use nalgebra::Quaternion;

/// Floor of an estimated pixel noise (px): exact synthetic data would otherwise weigh a group
/// without bound.
const MIN_NOISE_PX: f64 = 0.002;
/// Each board pose's six unknowns: a small rotation (left-multiplied) and a translation.
const POSE_DIM: usize = 6;
/// A pose's numbers in the solver's point: its quaternion (i, j, k, w), then its translation.
const POSE_NUMBERS: usize = 7;

#[derive(Clone, Debug)]
pub struct BundleOptions {
    /// Each round's Levenberg-Marquardt: its iterations, stopping rule and damping, and the
    /// difference step (a fraction of a design parameter's bound interval; of 1 rad or 1 mm for
    /// a pose).
    pub lm: LmOptions,
    /// Rounds of noise estimation: each re-weighs the two groups by their residuals and solves
    /// again (the first starts from equal weights).
    pub rounds: usize,
    /// The rest markers' noise floor (px, per axis: the averaged frames' detection noise), where
    /// known: their residuals' excess over it counts in the deviations as bias correlated over
    /// neighbouring markers, as in MBSC ([`super::mbsc::bias_factor`]).
    pub marker_noise_floor_px: Option<f64>,
}

impl Default for BundleOptions {
    fn default() -> Self {
        Self {
            lm: LmOptions {
                max_iterations: 30,
                ftol: 1e-10,
                damping: Damping {
                    initial: 1e-3,
                    up: 8.0,
                    down: 0.25,
                    floor: 1e-9,
                    ceiling: 1e10,
                    tries: usize::MAX,
                },
                ..LmOptions::default()
            },
            rounds: 2,
            marker_noise_floor_px: None,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BundleError {
    #[error("no board view with at least 4 corners in both images")]
    NoViews,
    #[error(
        "the geometry at the start point cannot reconstruct or project every corner and marker"
    )]
    BadStart,
}

/// One board pose: its corners on the board plane (mm) and their raw pixels.
struct Board {
    layout: Vec<Vec3>,
    /// Per corner: left x, left y, right x, right y.
    obs: Vec<f64>,
    /// [`BoardView::noise_floor_px`].
    noise_floor_px: Option<f64>,
}

/// A board's pose in {C_L}: x_camera = q * x_board + t.
#[derive(Clone, Copy, Debug)]
pub struct Pose {
    pub q: UnitQuat,
    pub t: Vec3,
}

impl Pose {
    /// This pose moved by `d`: a rotation vector (left-multiplied) and a translation.
    fn moved(&self, d: &[f64]) -> Pose {
        Pose {
            q: UnitQuat::from_scaled_axis(Vec3::new(d[0], d[1], d[2])) * self.q,
            t: self.t + Vec3::new(d[3], d[4], d[5]),
        }
    }
}

/// The result of [`BundleAdjustment::solve`].
#[derive(Clone, Debug)]
pub struct Solution {
    /// The design parameters.
    pub x: Vec<f64>,
    /// Their standard deviations, board poses marginalised (infinite where undetermined).
    pub std: Vec<f64>,
    /// The covariance those deviations come from.
    pub covariance: super::solve::Covariance,
    /// The design parameters' deviations from the boards alone (the markers' rows left out), at
    /// the same solution and noise: what the boards determine by themselves (infinite where they
    /// leave a direction open, as behind a flat plate always for its distance).
    pub boards_std: Vec<f64>,
    /// The largest angle (degrees) between a board's normal and the boards' mean normal: how far
    /// the boards were tilted against the gel's surface, which is what lets them see its index.
    pub max_tilt_deg: f64,
    pub poses: Vec<Pose>,
    /// Estimated pixel noise (per axis) of the board corners and of the rest markers.
    pub board_noise_px: f64,
    /// The corners' detection noise, pooled over the views that know their own (`None` where
    /// fewer than half the corners have one).
    pub board_noise_floor_px: Option<f64>,
    /// The factor the boards' information is divided by: their residuals' excess over
    /// `board_noise_floor_px` as bias ([`super::mbsc::bias_factor`]; 1 without a floor).
    pub board_bias_factor: f64,
    pub marker_noise_px: f64,
    /// RMS reprojection error (px) of each group at the solution.
    pub board_rms_px: f64,
    pub marker_rms_px: f64,
    pub iterations: usize,
    pub evaluations: usize,
}

/// The joint problem: board views (poses unknown) and rest markers (layout known by design).
pub struct BundleAdjustment<'a> {
    cfg: &'a SensorConfig,
    base: StereoModel,
    params: Parameterisation,
    boards: Vec<Board>,
    markers: Option<Predictor<'a>>,
    marker_obs: Vec<f64>,
}

impl<'a> BundleAdjustment<'a> {
    /// Boards with `square` (mm) and the rest markers whose ids the layout knows; views with fewer
    /// than 4 corners are dropped (their pose would take as many unknowns as they give).
    pub fn new(
        cfg: &'a SensorConfig,
        views: &[BoardView],
        square: f64,
        markers: &[Observation],
    ) -> Result<Self, BundleError> {
        let boards: Vec<Board> = views
            .iter()
            .filter(|v| v.corners.len() >= 4)
            .map(|v| Board {
                layout: v
                    .corners
                    .iter()
                    .map(|c| Vec3::new(c.col as f64 * square, c.row as f64 * square, 0.0))
                    .collect(),
                obs: v
                    .corners
                    .iter()
                    .flat_map(|c| [c.left.x, c.left.y, c.right.x, c.right.y])
                    .collect(),
                noise_floor_px: v.noise_floor_px,
            })
            .collect();
        if boards.is_empty() {
            return Err(BundleError::NoViews);
        }
        let known: Vec<&Observation> = markers
            .iter()
            .filter(|o| cfg.reference_markers.iter().any(|m| m.id == o.id))
            .collect();
        let ids: Vec<u32> = known.iter().map(|o| o.id).collect();
        let marker_obs = known
            .iter()
            .flat_map(|o| [o.left.x, o.left.y, o.right.x, o.right.y])
            .collect();
        let markers = if ids.is_empty() {
            None
        } else {
            // Every id is in the layout (filtered above), so this cannot fail.
            Predictor::new(cfg, &ids).ok()
        };
        // The design's parameters, then the layout's placement where it is free (the markers'
        // predictor's own parameterisation, so that one vector serves boards and markers).
        let params = markers
            .as_ref()
            .map_or(cfg.parameterisation.clone(), |p| p.parameterisation.clone());
        Ok(Self {
            cfg,
            base: cfg.model(),
            params,
            boards,
            markers,
            marker_obs,
        })
    }

    fn model(&self, x: &[f64]) -> Option<StereoModel> {
        let v = self.params.apply(&self.cfg.values, x);
        Some(self.base.with_stack(self.cfg.design.stack(&v).ok()?))
    }

    fn board_rows(&self) -> usize {
        self.boards.iter().map(|b| b.obs.len()).sum()
    }

    /// Predicted minus observed raw pixels of one board at `pose`, into `out`.
    fn board_residuals(&self, m: &StereoModel, b: &Board, pose: &Pose, out: &mut [f64]) -> bool {
        for (i, p) in b.layout.iter().enumerate() {
            let x = pose.q * p + pose.t;
            for (k, side) in [Side::Left, Side::Right].into_iter().enumerate() {
                let Some(n) = m.project_normalised(side, &x) else {
                    return false;
                };
                let px: Vec2 = m.camera(side).distort(n);
                out[4 * i + 2 * k] = px.x - b.obs[4 * i + 2 * k];
                out[4 * i + 2 * k + 1] = px.y - b.obs[4 * i + 2 * k + 1];
            }
        }
        true
    }

    fn marker_residuals(&self, x: &[f64], out: &mut [f64]) -> bool {
        let Some(pred) = &self.markers else {
            return true;
        };
        match pred.pixels(x) {
            Ok(p) => {
                for (o, (p, q)) in out.iter_mut().zip(p.iter().zip(&self.marker_obs)) {
                    *o = p - q;
                }
                true
            }
            Err(_) => false,
        }
    }

    /// Unweighted residuals (px): boards in order, then markers.
    fn residuals(&self, x: &[f64], poses: &[Pose]) -> Option<Vec<f64>> {
        let m = self.model(x)?;
        let mut out = vec![0.0; self.board_rows() + self.marker_obs.len()];
        let (mut bo, mo) = out.split_at_mut(self.board_rows());
        for (b, p) in self.boards.iter().zip(poses) {
            let (this, rest) = bo.split_at_mut(b.obs.len());
            if !self.board_residuals(&m, b, p, this) {
                return None;
            }
            bo = rest;
        }
        self.marker_residuals(x, mo).then_some(out)
    }

    /// Each board's pose at the design parameters `x`: its corners reconstructed through the
    /// model, the board's layout fitted to them rigidly (Kabsch).
    pub fn initial_poses(&self, x: &[f64]) -> Option<Vec<Pose>> {
        let m = self.model(x)?;
        self.boards
            .iter()
            .map(|b| {
                let pts: Vec<Vec3> = (0..b.layout.len())
                    .map(|i| {
                        let o = &b.obs[4 * i..4 * i + 4];
                        m.reconstruct(&[o[0], o[1], o[2], o[3]]).map(|s| s.point)
                    })
                    .collect::<Option<_>>()?;
                Some(rigid_fit(&b.layout, &pts))
            })
            .collect()
    }

    /// The corners' detection noise (px per axis) over the boards whose views know their own
    /// ([`BoardView::noise_floor_px`]; a view can lose its board in the floor's noisy trials):
    /// the mean of their squares, by corners. `None` where fewer than half the corners have one.
    fn corner_noise_floor(&self) -> Option<f64> {
        let (mut sq, mut n, mut all) = (0.0, 0usize, 0usize);
        for b in &self.boards {
            all += b.layout.len();
            if let Some(f) = b.noise_floor_px.filter(|f| f.is_finite() && *f >= 0.0) {
                sq += f * f * b.layout.len() as f64;
                n += b.layout.len();
            }
        }
        // A floor of zero (noise-free images) leaves all of the residual to bias.
        (n > 0 && 2 * n >= all).then(|| (sq / n as f64).sqrt().max(MIN_NOISE_PX))
    }

    /// Per group, the pixel noise estimated from the unweighted residuals `r`: each board takes
    /// six degrees of freedom, the design's few are shared and ignored.
    fn noise(&self, r: &[f64]) -> (f64, f64) {
        let nb = self.board_rows();
        let sb = (r[..nb].iter().map(|v| v * v).sum::<f64>()
            / (nb as f64 - (POSE_DIM * self.boards.len()) as f64).max(1.0))
        .sqrt();
        let nm = r.len() - nb;
        let sm = (r[nb..].iter().map(|v| v * v).sum::<f64>() / (nm as f64).max(1.0)).sqrt();
        (sb.max(MIN_NOISE_PX), sm.max(MIN_NOISE_PX))
    }

    /// Solves from the design parameters `x0` (the joint UMMR's answer, say), the board poses
    /// started by [`Self::initial_poses`].
    pub fn solve(&self, x0: &[f64], opts: &BundleOptions) -> Result<Solution, BundleError> {
        let poses = self.initial_poses(x0).ok_or(BundleError::BadStart)?;
        let nd = x0.len();
        let mut point = pack(x0, &poses);
        let (mut sb, mut sm) = (1.0, 1.0);
        let (mut iterations, mut evaluations, mut r) = (0, 0, Vec::new());
        for _ in 0..opts.rounds.max(1) {
            let w = Weighted::new(self, 1.0 / sb, 1.0 / sm);
            let end = solve::minimise(&w, &point, &opts.lm);
            if !end.cost.is_finite() {
                return Err(BundleError::BadStart);
            }
            iterations += end.iterations;
            evaluations += end.evaluations;
            r = w.unweighted(&end.residuals);
            point = end.x;
            (sb, sm) = self.noise(&r);
        }
        let nb = self.board_rows();
        let rms = |v: &[f64]| (v.iter().map(|a| a * a).sum::<f64>() / v.len().max(1) as f64).sqrt();
        // Each group's excess over its noise floor is bias correlated over neighbours, which
        // weakens that group's information (MBSC's rule): the markers' floor is their measured
        // frame-to-frame noise, the corners' the detector's response to their images' noise
        // (one frame per pose). The corners' estimate `sb` already counts each board's six
        // pose unknowns. On the independent renderer's BioTip boards the joint's mu1 was 3.2
        // deviations off without it.
        let board_floor = self.corner_noise_floor();
        let board_bias = super::mbsc::bias_factor(sb, board_floor);
        let bias = super::mbsc::bias_factor(rms(&r[nb..]), opts.marker_noise_floor_px);
        let w = Weighted::new(
            self,
            1.0 / (sb * board_bias.sqrt()),
            1.0 / (sm * bias.sqrt()),
        );
        let mut rw = Vec::new();
        if !solve::Problem::residuals(&w, &point, &mut rw) {
            return Err(BundleError::BadStart);
        }
        let j = solve::forward_differences(&w, &point, &rw, opts.lm.fd_step, &opts.lm.cancel)
            .ok_or(BundleError::BadStart)?;
        let covariance = solve::covariance(&(j.transpose() * &j), 1.0, nd);
        // The boards alone: the markers' rows left out of the same Jacobian.
        let mut jb = j;
        let rows = jb.nrows();
        jb.rows_mut(nb, rows - nb).fill(0.0);
        let boards_std = solve::covariance(&(jb.transpose() * &jb), 1.0, nd).std;
        let x = point[..nd].to_vec();
        let poses: Vec<Pose> = (0..self.boards.len())
            .map(|i| pose_at(&point, nd, i))
            .collect();
        // Against the boards' mean normal (the contact's, for boards pressed into a flat gel).
        let normals: Vec<Vec3> = poses.iter().map(|p| p.q * Vec3::z()).collect();
        let mean = normals
            .iter()
            .fold(Vec3::zeros(), |a, n| a + n * n.z.signum());
        let mean = mean.try_normalize(1e-12).unwrap_or_else(Vec3::z);
        let max_tilt_deg = normals
            .iter()
            .map(|n| n.dot(&mean).abs().clamp(0.0, 1.0).acos().to_degrees())
            .fold(0.0, f64::max);
        Ok(Solution {
            std: covariance.std.clone(),
            covariance,
            boards_std,
            max_tilt_deg,
            board_rms_px: rms(&r[..nb]),
            marker_rms_px: rms(&r[nb..]),
            x,
            poses,
            board_noise_px: sb,
            board_noise_floor_px: board_floor,
            board_bias_factor: board_bias,
            marker_noise_px: sm,
            iterations,
            evaluations,
        })
    }
}

/// The solver's point: the design parameters, then each pose's [`POSE_NUMBERS`].
fn pack(x: &[f64], poses: &[Pose]) -> Vec<f64> {
    let mut p = x.to_vec();
    for pose in poses {
        p.extend(pose.q.quaternion().coords.iter());
        p.extend(pose.t.iter());
    }
    p
}

/// Board `i`'s pose in the point `p` of `nd` design parameters.
fn pose_at(p: &[f64], nd: usize, i: usize) -> Pose {
    let v = &p[nd + POSE_NUMBERS * i..nd + POSE_NUMBERS * (i + 1)];
    Pose {
        q: UnitQuat::new_unchecked(Quaternion::new(v[3], v[0], v[1], v[2])),
        t: Vec3::new(v[4], v[5], v[6]),
    }
}

/// The joint problem at fixed group weights, as the solver's: the design parameters inside their
/// bounds, the poses moved on their manifold ([`Pose::moved`]); sparse, since a board's rows
/// depend on the design and its own pose only, the markers' on the design only.
struct Weighted<'p, 'a> {
    problem: &'p BundleAdjustment<'a>,
    wb: f64,
    wm: f64,
    nd: usize,
    lower: Vec<f64>,
    upper: Vec<f64>,
    blocks: Vec<solve::Block>,
}

impl<'p, 'a> Weighted<'p, 'a> {
    fn new(problem: &'p BundleAdjustment<'a>, wb: f64, wm: f64) -> Self {
        let nd = problem.params.len();
        let np = POSE_DIM * problem.boards.len();
        let (mut lower, mut upper) = (problem.params.lower(), problem.params.upper());
        lower.resize(nd + np, f64::NEG_INFINITY);
        upper.resize(nd + np, f64::INFINITY);
        let mut blocks = Vec::new();
        let mut row = 0;
        for (i, b) in problem.boards.iter().enumerate() {
            blocks.push(solve::Block {
                rows: row..row + b.obs.len(),
                params: (0..nd)
                    .chain(nd + POSE_DIM * i..nd + POSE_DIM * (i + 1))
                    .collect(),
            });
            row += b.obs.len();
        }
        if !problem.marker_obs.is_empty() {
            blocks.push(solve::Block {
                rows: row..row + problem.marker_obs.len(),
                params: (0..nd).collect(),
            });
        }
        Self {
            problem,
            wb,
            wm,
            nd,
            lower,
            upper,
            blocks,
        }
    }

    /// The residuals without the groups' weights.
    fn unweighted(&self, r: &[f64]) -> Vec<f64> {
        let nb = self.problem.board_rows();
        r.iter()
            .enumerate()
            .map(|(i, v)| v / if i < nb { self.wb } else { self.wm })
            .collect()
    }
}

impl solve::Problem for Weighted<'_, '_> {
    fn lower(&self) -> &[f64] {
        &self.lower
    }

    fn upper(&self) -> &[f64] {
        &self.upper
    }

    fn residuals(&self, x: &[f64], r: &mut Vec<f64>) -> bool {
        let poses: Vec<Pose> = (0..self.problem.boards.len())
            .map(|i| pose_at(x, self.nd, i))
            .collect();
        let Some(u) = self.problem.residuals(&x[..self.nd], &poses) else {
            return false;
        };
        let nb = self.problem.board_rows();
        r.extend(
            u.iter()
                .enumerate()
                .map(|(i, v)| v * if i < nb { self.wb } else { self.wm }),
        );
        true
    }

    fn moved(&self, x: &[f64], dx: &[f64]) -> Vec<f64> {
        let nd = self.nd;
        let design: Vec<f64> = (0..nd)
            .map(|k| (x[k] + dx[k]).clamp(self.lower[k], self.upper[k]))
            .collect();
        let poses: Vec<Pose> = (0..self.problem.boards.len())
            .map(|i| {
                let o = nd + POSE_DIM * i;
                pose_at(x, nd, i).moved(&dx[o..o + POSE_DIM])
            })
            .collect();
        pack(&design, &poses)
    }

    /// A design parameter's bound interval; 1 rad or 1 mm for a pose.
    fn scale(&self, _x: &[f64], k: usize) -> f64 {
        if k < self.nd {
            (self.upper[k] - self.lower[k]).abs().max(1e-12)
        } else {
            1.0
        }
    }

    fn blocks(&self) -> &[solve::Block] {
        &self.blocks
    }

    fn block_residuals(&self, x: &[f64], b: usize, out: &mut [f64]) -> bool {
        let design = &x[..self.nd];
        let ok = match self.problem.boards.get(b) {
            Some(board) => self.problem.model(design).is_some_and(|m| {
                self.problem
                    .board_residuals(&m, board, &pose_at(x, self.nd, b), out)
            }),
            None => self.problem.marker_residuals(design, out),
        };
        let w = if b < self.problem.boards.len() {
            self.wb
        } else {
            self.wm
        };
        out.iter_mut().for_each(|v| *v *= w);
        ok
    }
}

/// The rigid motion taking `from` onto `to` in the least-squares sense (Kabsch).
fn rigid_fit(from: &[Vec3], to: &[Vec3]) -> Pose {
    let n = from.len().max(1) as f64;
    let ca = from.iter().sum::<Vec3>() / n;
    let cb = to.iter().sum::<Vec3>() / n;
    let mut cov = nalgebra::Matrix3::zeros();
    for (a, b) in from.iter().zip(to) {
        cov += (b - cb) * (a - ca).transpose();
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut fix = nalgebra::Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        fix[(2, 2)] = -1.0;
    }
    let r = nalgebra::Rotation3::from_matrix_unchecked(u * fix * v_t);
    let q = UnitQuat::from_rotation_matrix(&r);
    Pose { q, t: cb - q * ca }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_fit_recovers_a_motion() {
        let q = UnitQuat::from_euler_angles(0.3, -0.2, 1.1);
        let t = Vec3::new(1.0, -2.0, 20.0);
        let a: Vec<Vec3> = (0..12)
            .map(|i| Vec3::new((i % 4) as f64 * 1.5, (i / 4) as f64 * 1.5, 0.0))
            .collect();
        let b: Vec<Vec3> = a.iter().map(|p| q * p + t).collect();
        let p = rigid_fit(&a, &b);
        assert!(p.q.angle_to(&q) < 1e-12 && (p.t - t).norm() < 1e-12);
    }
}
