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
//! matrix, the board poses marginalised, so a direction the data leaves open shows.
//!
//! Why boards and markers together: a pose-free board cannot see where the reconstruction sits in
//! depth (behind a flat plate a wrong plate distance is nearly a rigid shift), the markers can; a
//! board pressed in at a tilt sees the gel's index (a wrong one stretches it in depth), markers on
//! one plane barely do.

use super::crb::Predictor;
use super::mbsc::Observation;
use super::ummr::BoardView;
use crate::config::SensorConfig;
use crate::geometry::math::UnitQuat;
use crate::geometry::{Side, StereoModel, Vec2, Vec3};
use crate::sensor::params::Parameterisation;
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

/// Floor of an estimated pixel noise (px): exact synthetic data would otherwise weigh a group
/// without bound.
const MIN_NOISE_PX: f64 = 0.002;
/// Finite-difference steps: design parameters as a fraction of their bound interval (the
/// projection converges to about 1e-12 px, far below these steps' effect), board rotations (rad)
/// and translations (mm).
const DESIGN_STEP: f64 = 1e-5;
const POSE_STEP: f64 = 1e-5;
/// Each board pose's six unknowns: a small rotation (left-multiplied) and a translation.
const POSE_DIM: usize = 6;

#[derive(Clone, Debug)]
pub struct BundleOptions {
    /// Levenberg-Marquardt iterations per round.
    pub max_iterations: usize,
    /// Stop when the relative decrease of the cost is below this.
    pub ftol: f64,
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
            max_iterations: 30,
            ftol: 1e-10,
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

/// Where one Levenberg-Marquardt run ended: the point, its unweighted residuals, and what it
/// took.
struct End {
    x: Vec<f64>,
    poses: Vec<Pose>,
    r: Vec<f64>,
    iterations: usize,
    evaluations: usize,
}

/// The result of [`Problem::solve`].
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
    pub marker_noise_px: f64,
    /// RMS reprojection error (px) of each group at the solution.
    pub board_rms_px: f64,
    pub marker_rms_px: f64,
    pub iterations: usize,
    pub evaluations: usize,
}

/// The joint problem: board views (poses unknown) and rest markers (layout known by design).
pub struct Problem<'a> {
    cfg: &'a SensorConfig,
    base: StereoModel,
    params: Parameterisation,
    boards: Vec<Board>,
    markers: Option<Predictor<'a>>,
    marker_obs: Vec<f64>,
}

impl<'a> Problem<'a> {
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

    /// The weighted Jacobian (rows as [`Self::residuals`], columns: design parameters, then six
    /// per board) at (`x`, `poses`), one row weight per group.
    fn jacobian(&self, x: &[f64], poses: &[Pose], wb: f64, wm: f64) -> Option<DMatrix<f64>> {
        let nd = x.len();
        let n = nd + POSE_DIM * self.boards.len();
        let rows = self.board_rows() + self.marker_obs.len();
        let (lo, hi) = (self.params.lower(), self.params.upper());
        // Design columns touch every row: central differences over the whole residual vector.
        let design: Vec<Option<Vec<f64>>> = (0..nd)
            .into_par_iter()
            .map(|k| {
                let h = DESIGN_STEP * (hi[k] - lo[k]);
                let (mut xp, mut xm) = (x.to_vec(), x.to_vec());
                xp[k] += h;
                xm[k] -= h;
                let (a, b) = (self.residuals(&xp, poses)?, self.residuals(&xm, poses)?);
                Some(a.iter().zip(&b).map(|(a, b)| (a - b) / (2.0 * h)).collect())
            })
            .collect();
        // A board's pose touches only that board's rows.
        let m = self.model(x)?;
        let pose_cols: Vec<Option<Vec<Vec<f64>>>> = self
            .boards
            .par_iter()
            .zip(poses.par_iter())
            .map(|(b, pose)| {
                (0..POSE_DIM)
                    .map(|k| {
                        let mut d = [0.0; POSE_DIM];
                        d[k] = POSE_STEP;
                        let (mut a, mut c) = (vec![0.0; b.obs.len()], vec![0.0; b.obs.len()]);
                        let ok = self.board_residuals(&m, b, &pose.moved(&d), &mut a);
                        d[k] = -POSE_STEP;
                        let ok = ok && self.board_residuals(&m, b, &pose.moved(&d), &mut c);
                        ok.then(|| {
                            a.iter()
                                .zip(&c)
                                .map(|(a, c)| (a - c) / (2.0 * POSE_STEP))
                                .collect()
                        })
                    })
                    .collect()
            })
            .collect();
        let mut j = DMatrix::zeros(rows, n);
        let nb = self.board_rows();
        for (k, col) in design.into_iter().enumerate() {
            for (r, v) in col?.into_iter().enumerate() {
                j[(r, k)] = v * if r < nb { wb } else { wm };
            }
        }
        let mut row0 = 0;
        for (i, cols) in pose_cols.into_iter().enumerate() {
            let cols = cols?;
            for (k, col) in cols.iter().enumerate() {
                for (r, v) in col.iter().enumerate() {
                    j[(row0 + r, nd + POSE_DIM * i + k)] = v * wb;
                }
            }
            row0 += self.boards[i].obs.len();
        }
        Some(j)
    }

    fn weighted_cost(&self, r: &[f64], wb: f64, wm: f64) -> f64 {
        let nb = self.board_rows();
        r[..nb].iter().map(|v| (v * wb).powi(2)).sum::<f64>()
            + r[nb..].iter().map(|v| (v * wm).powi(2)).sum::<f64>()
    }

    /// Levenberg-Marquardt from (`x`, `poses`) with fixed weights; design parameters held inside
    /// their bounds. Returns the end point, its unweighted residuals, and the iterations and
    /// residual evaluations used.
    fn minimise(
        &self,
        mut x: Vec<f64>,
        mut poses: Vec<Pose>,
        wb: f64,
        wm: f64,
        opts: &BundleOptions,
    ) -> Option<End> {
        let nd = x.len();
        let (lo, hi) = (self.params.lower(), self.params.upper());
        let mut r = self.residuals(&x, &poses)?;
        let mut cost = self.weighted_cost(&r, wb, wm);
        let nb = self.board_rows();
        let (mut lambda, mut iterations, mut evaluations) = (1e-3, 0, 1);
        for _ in 0..opts.max_iterations {
            iterations += 1;
            let j = self.jacobian(&x, &poses, wb, wm)?;
            evaluations += 2 * nd + 1;
            let rw = DVector::from_iterator(
                r.len(),
                r.iter()
                    .enumerate()
                    .map(|(i, v)| v * if i < nb { wb } else { wm }),
            );
            let h = j.transpose() * &j;
            let g = j.transpose() * rw;
            let mut improved = None;
            while lambda < 1e10 {
                let mut a = h.clone();
                for k in 0..a.nrows() {
                    a[(k, k)] += lambda * h[(k, k)].max(1e-12);
                }
                let Some(ch) = a.cholesky() else {
                    lambda *= 10.0;
                    continue;
                };
                let step = ch.solve(&(-&g));
                let xn: Vec<f64> = (0..nd)
                    .map(|k| (x[k] + step[k]).clamp(lo[k], hi[k]))
                    .collect();
                let pn: Vec<Pose> = poses
                    .iter()
                    .enumerate()
                    .map(|(i, p)| {
                        let o = nd + POSE_DIM * i;
                        p.moved(&step.as_slice()[o..o + POSE_DIM])
                    })
                    .collect();
                evaluations += 1;
                if let Some(rn) = self.residuals(&xn, &pn) {
                    let cn = self.weighted_cost(&rn, wb, wm);
                    if cn < cost {
                        improved = Some((xn, pn, rn, cn));
                        lambda = (lambda / 4.0).max(1e-9);
                        break;
                    }
                }
                lambda *= 8.0;
            }
            let Some((xn, pn, rn, cn)) = improved else {
                break;
            };
            let drop = (cost - cn) / cost.max(1e-300);
            (x, poses, r, cost) = (xn, pn, rn, cn);
            if drop < opts.ftol {
                break;
            }
        }
        Some(End {
            x,
            poses,
            r,
            iterations,
            evaluations,
        })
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
        let (mut x, mut poses, mut r) = (x0.to_vec(), poses, Vec::new());
        let (mut sb, mut sm) = (1.0, 1.0);
        let (mut iterations, mut evaluations) = (0, 0);
        for _ in 0..opts.rounds.max(1) {
            let end = self
                .minimise(x, poses, 1.0 / sb, 1.0 / sm, opts)
                .ok_or(BundleError::BadStart)?;
            (x, poses, r) = (end.x, end.poses, end.r);
            iterations += end.iterations;
            evaluations += end.evaluations;
            (sb, sm) = self.noise(&r);
        }
        let nb = self.board_rows();
        let rms = |v: &[f64]| (v.iter().map(|a| a * a).sum::<f64>() / v.len().max(1) as f64).sqrt();
        // Only the markers' rows are weakened by their bias: the boards' information and the
        // poses stay as the residuals weigh them.
        let bias = super::mbsc::bias_factor(rms(&r[nb..]), opts.marker_noise_floor_px);
        let j = self
            .jacobian(&x, &poses, 1.0 / sb, 1.0 / (sm * bias.sqrt()))
            .ok_or(BundleError::BadStart)?;
        let covariance = super::solve::covariance(&(j.transpose() * &j), 1.0, x.len());
        let boards_std = match self.jacobian(&x, &poses, 1.0 / sb, 0.0) {
            Some(jb) => super::solve::covariance(&(jb.transpose() * &jb), 1.0, x.len()).std,
            None => vec![f64::INFINITY; x.len()],
        };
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
            marker_noise_px: sm,
            iterations,
            evaluations,
        })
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
