//! In-air camera and stereo calibration from checkerboard views (Zhang's method).
//!
//! 1. Per camera, a homography per view (normalised DLT), then the closed-form intrinsics from the
//!    homographies (zero skew) and each view's board pose.
//! 2. Per camera, Levenberg-Marquardt over intrinsics (fx, fy, cx, cy), distortion (k1, k2, p1, p2,
//!    k3) and the board poses, minimising the reprojection error in pixels.
//! 3. Both cameras jointly: the stereo extrinsics start from the median relative pose of the views
//!    seen by both, then one Levenberg-Marquardt refines both cameras' intrinsics and distortion,
//!    the board poses (in the left frame) and the stereo rotation and translation together.
//!
//! The reported standard deviations are the square roots of the diagonal of `s^2 (J^T J)^-1` at
//! the solution, with `s^2` the residual variance (sum of squares over residuals minus parameters).
//!
//! When every view shows the board in one plane (a board pressed on a flat gel, as for
//! [CPAM](crate::calibration::cpam)), the closed form has no solution: the intrinsics and the
//! plane are not separable. The calibration then fixes the principal point at the image centre,
//! which removes exactly the two missing constraints, and says so in
//! [`StereoCalibration::principal_point_fixed`].
//!
//! Conventions as everywhere in the crate: mm, pixel (0,0) = centre of the top-left pixel, and the
//! rig's `X_left = R X_right + T`.

use super::solve::{self, Damping, LmOptions};
use crate::detect::checkerboard::{refine_with_camera, Board, Corners, DetectOptions};
use crate::geometry::camera::{Camera, Distortion, StereoRig};
use crate::geometry::math::{Real, Vec2, Vec3};
use image::GrayImage;
use nalgebra::{DMatrix, DVector, Matrix3, Rotation3, UnitQuaternion};
use serde::Serialize;

/// Which parameters the refinement holds fixed.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct ZhangOptions {
    /// Keep k3 at zero (helps with few views or a narrow field of view).
    pub fix_k3: bool,
    /// Keep p1 and p2 at zero.
    pub fix_tangential: bool,
    /// Keep the principal point at the image centre (or at the initial cameras', when given).
    pub fix_principal_point: bool,
    /// Keep the focal lengths at the initial cameras' (only with initial cameras).
    pub fix_focal: bool,
}

/// One stereo view: the corners (board order, [`Corners::points`]) found in each image, if any.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StereoView {
    pub left: Option<Vec<Vec2>>,
    pub right: Option<Vec<Vec2>>,
}

impl StereoView {
    pub fn from_detections(left: Option<&Corners>, right: Option<&Corners>) -> Self {
        Self {
            left: left.map(|c| c.points.clone()),
            right: right.map(|c| c.points.clone()),
        }
    }

    /// The view's corners refined again in its images with the lenses of a calibration `rig`
    /// ([`refine_with_camera`]: the saddle fit in undistorted coordinates, where a strongly
    /// distorted lens no longer bends the edges across the window). Calibrating again on the
    /// refined views, once or twice, is what [`REFINE_ROUNDS`] counts.
    pub fn refined(
        &self,
        board: &Board,
        left: &GrayImage,
        right: &GrayImage,
        rig: &StereoRig,
        opts: &DetectOptions,
    ) -> Self {
        let side = |pts: &Option<Vec<Vec2>>, img: &GrayImage, cam: &Camera| {
            pts.as_ref()
                .map(|p| refine_with_camera(img, p, board, cam, opts))
        };
        Self {
            left: side(&self.left, left, &rig.left),
            right: side(&self.right, right, &rig.right),
        }
    }
}

/// Rounds of corner refinement with the calibrated lenses and recalibration after the first
/// calibration ([`StereoView::refined`]); the second round moves the corners by far less than
/// their noise, so more do not pay.
pub const REFINE_ROUNDS: usize = 2;

/// Why a calibration cannot be made.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ZhangError {
    #[error("{camera} camera: {found} usable views, at least {needed} needed")]
    TooFewViews {
        camera: &'static str,
        found: usize,
        needed: usize,
    },
    #[error("no view shows the board in both cameras, so the stereo extrinsics are unknown")]
    NoStereoViews,
    #[error("view {view}: {found} corners, the board has {expected}")]
    WrongCornerCount {
        view: usize,
        found: usize,
        expected: usize,
    },
    #[error("{camera} camera: {reason}")]
    Degenerate {
        camera: &'static str,
        reason: String,
    },
}

/// Standard deviations of one camera's parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CameraStd {
    pub fx: Real,
    pub fy: Real,
    pub cx: Real,
    pub cy: Real,
    /// k1, k2, p1, p2, k3.
    pub distortion: [Real; 5],
}

impl CameraStd {
    fn from_slice(s: &[Real]) -> Self {
        Self {
            fx: s[0],
            fy: s[1],
            cx: s[2],
            cy: s[3],
            distortion: [s[4], s[5], s[6], s[7], s[8]],
        }
    }
}

/// Per-view result: the board pose in the left frame and the RMS reprojection errors.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ViewFit {
    /// Rotation vector (rad) and translation (mm) of the board in the left camera frame.
    pub rotation: [Real; 3],
    pub translation: [Real; 3],
    pub rms_left_px: Option<Real>,
    pub rms_right_px: Option<Real>,
}

/// A single camera's calibration.
#[derive(Clone, Debug, PartialEq)]
pub struct MonoCalibration {
    pub camera: Camera,
    pub rms_px: Real,
    pub std: CameraStd,
    /// Board poses `X_cam = R X_board + t` per view, as rotation vector and translation.
    pub poses: Vec<([Real; 3], [Real; 3])>,
    pub principal_point_fixed: bool,
    /// The focal lengths were held at the initial camera's (views that cannot determine them).
    pub focal_fixed: bool,
}

/// A stereo calibration with its quality figures.
#[derive(Clone, Debug, PartialEq)]
pub struct StereoCalibration {
    pub rig: StereoRig,
    /// RMS reprojection error over both cameras (px).
    pub rms_px: Real,
    pub rms_left_px: Real,
    pub rms_right_px: Real,
    pub left_std: CameraStd,
    pub right_std: CameraStd,
    /// Standard deviation of the rotation vector of R (degrees).
    pub rotation_std_deg: [Real; 3],
    /// Standard deviation of T (mm).
    pub translation_std_mm: [Real; 3],
    pub views: Vec<ViewFit>,
    pub iterations: usize,
    /// The principal points were held at the image centres (single-plane views, see the module
    /// documentation).
    pub principal_point_fixed: bool,
    /// The focal lengths were held at the initial cameras' (fronto-parallel single-plane views).
    pub focal_fixed: bool,
}

// ------------------------------------------------------------------------------------------------
// Closed form.

/// Homography board (x, y) -> pixel by the normalised DLT.
fn homography(board: &[Vec3], px: &[Vec2]) -> Option<Matrix3<Real>> {
    let n = board.len();
    let norm = |pts: &[Vec2]| {
        let c = pts.iter().fold(Vec2::zeros(), |a, p| a + p) / pts.len() as Real;
        let d = pts.iter().map(|p| (p - c).norm()).sum::<Real>() / pts.len() as Real;
        let s = if d > 0.0 {
            std::f64::consts::SQRT_2 / d
        } else {
            1.0
        };
        Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
    };
    let bp: Vec<Vec2> = board.iter().map(|p| Vec2::new(p.x, p.y)).collect();
    let (tb, tp) = (norm(&bp), norm(px));
    let mut a = DMatrix::<Real>::zeros(2 * n, 9);
    for i in 0..n {
        let x = tb * Vec3::new(bp[i].x, bp[i].y, 1.0);
        let u = tp * Vec3::new(px[i].x, px[i].y, 1.0);
        let (x, y) = (x.x, x.y);
        let (u, v) = (u.x, u.y);
        let r0 = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u];
        let r1 = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v];
        for k in 0..9 {
            a[(2 * i, k)] = r0[k];
            a[(2 * i + 1, k)] = r1[k];
        }
    }
    let h = smallest_singular_vector(&a)?;
    let hn = Matrix3::from_row_slice(h.as_slice());
    let hm = tp.try_inverse()? * hn * tb;
    let s = hm[(2, 2)];
    (s.abs() > 1e-300).then(|| hm / s)
}

/// Right singular vector of the smallest singular value (via the eigenvectors of A^T A).
fn smallest_singular_vector(a: &DMatrix<Real>) -> Option<DVector<Real>> {
    let ata = a.transpose() * a;
    let eig = ata.symmetric_eigen();
    let (k, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|x, y| x.1.total_cmp(y.1))?;
    Some(eig.eigenvectors.column(k).into_owned())
}

/// Zhang's closed-form intrinsics (zero skew) from homographies, in pixels. With
/// `fixed_centre`, the principal point is the given centre and fx = fy (one unknown).
fn closed_form_intrinsics(
    hs: &[Matrix3<Real>],
    size: (u32, u32),
    fixed_centre: bool,
) -> Result<Matrix3<Real>, String> {
    // Work in pixel coordinates centred and scaled to about one, for conditioning.
    let (w, h) = (size.0 as Real, size.1 as Real);
    let (c0x, c0y) = ((w - 1.0) / 2.0, (h - 1.0) / 2.0);
    let s = 1.0 / w.max(h);
    let nrm = Matrix3::new(s, 0.0, -s * c0x, 0.0, s, -s * c0y, 0.0, 0.0, 1.0);
    let hn: Vec<Matrix3<Real>> = hs.iter().map(|m| nrm * m).collect();
    let k = if fixed_centre {
        // B = diag(w, w, 1) with w = 1/f^2: h1^T B h2 = 0, h1^T B h1 = h2^T B h2.
        let (mut num, mut den) = (0.0, 0.0);
        for m in &hn {
            let (h1, h2) = (m.column(0), m.column(1));
            let rows = [
                (h1[0] * h2[0] + h1[1] * h2[1], h1[2] * h2[2]),
                (
                    h1[0] * h1[0] + h1[1] * h1[1] - h2[0] * h2[0] - h2[1] * h2[1],
                    h1[2] * h1[2] - h2[2] * h2[2],
                ),
            ];
            for (a, c) in rows {
                num -= a * c;
                den += a * a;
            }
        }
        let wgt = num / den;
        if !(wgt > 0.0 && wgt.is_finite()) {
            return Err("the views do not determine the focal length (is the board fronto-parallel in every view?)".into());
        }
        let f = 1.0 / wgt.sqrt();
        Matrix3::new(f, 0.0, 0.0, 0.0, f, 0.0, 0.0, 0.0, 1.0)
    } else {
        let v = |m: &Matrix3<Real>, i: usize, j: usize| {
            let (a, b) = (m.column(i), m.column(j));
            [
                a[0] * b[0],
                a[0] * b[1] + a[1] * b[0],
                a[1] * b[1],
                a[2] * b[0] + a[0] * b[2],
                a[2] * b[1] + a[1] * b[2],
                a[2] * b[2],
            ]
        };
        let mut rows = Vec::new();
        for m in &hn {
            rows.push(v(m, 0, 1));
            let (a, b) = (v(m, 0, 0), v(m, 1, 1));
            rows.push([
                a[0] - b[0],
                a[1] - b[1],
                a[2] - b[2],
                a[3] - b[3],
                a[4] - b[4],
                a[5] - b[5],
            ]);
        }
        // Zero skew.
        let scale = rows
            .iter()
            .map(|r| r.iter().map(|x| x * x).sum::<Real>())
            .sum::<Real>()
            .sqrt();
        rows.push([0.0, scale, 0.0, 0.0, 0.0, 0.0]);
        let a = DMatrix::from_fn(rows.len(), 6, |i, j| rows[i][j]);
        let sv = a.clone().svd(false, false).singular_values;
        let mut svs: Vec<Real> = sv.iter().cloned().collect();
        svs.sort_by(|x, y| y.total_cmp(x));
        if svs.len() < 6 || svs[4] < 1e-9 * svs[0] {
            return Err(
                "the views do not determine the intrinsics (all boards in one plane?)".into(),
            );
        }
        let b = smallest_singular_vector(&a).ok_or("no solution")?;
        let (b11, b12, b22, b13, b23, b33) = (b[0], b[1], b[2], b[3], b[4], b[5]);
        let den = b11 * b22 - b12 * b12;
        let v0 = (b12 * b13 - b11 * b23) / den;
        let lam = b33 - (b13 * b13 + v0 * (b12 * b13 - b11 * b23)) / b11;
        let alpha2 = lam / b11;
        let beta2 = lam * b11 / den;
        if !(alpha2 > 0.0 && beta2 > 0.0 && alpha2.is_finite() && beta2.is_finite()) {
            return Err(
                "the closed-form intrinsics are not real (too few or too similar views)".into(),
            );
        }
        let (alpha, beta) = (alpha2.sqrt(), beta2.sqrt());
        let u0 = -b13 * alpha2 / lam;
        Matrix3::new(alpha, 0.0, u0, 0.0, beta, v0, 0.0, 0.0, 1.0)
    };
    let km = nrm.try_inverse().ok_or("normalisation")? * k;
    Ok(km / km[(2, 2)])
}

/// Board pose from a homography and intrinsics (`X_cam = R X_board + t`).
fn pose_from_homography(k: &Matrix3<Real>, h: &Matrix3<Real>) -> Option<(Rotation3<Real>, Vec3)> {
    let ki = k.try_inverse()?;
    let a = ki * h;
    let (a1, a2, a3) = (a.column(0), a.column(1), a.column(2));
    let mut lam = 1.0 / a1.norm();
    if (a3 * lam).z < 0.0 {
        lam = -lam;
    }
    let r1 = a1 * lam;
    let r2 = a2 * lam;
    let r3 = r1.cross(&r2);
    let m = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        r = -r;
    }
    Some((Rotation3::from_matrix_unchecked(r), a3 * lam))
}

// ------------------------------------------------------------------------------------------------
// The least-squares problem shared by mono and stereo refinement.

const CAM: usize = 9;
const STEREO: usize = 2 * CAM;
const VIEW0: usize = STEREO + 6;

struct Reprojection<'a> {
    pts: Vec<Vec3>,
    /// Per view, the corners seen by camera 0 and camera 1.
    obs: Vec<[Option<&'a [Vec2]>; 2]>,
    sizes: [(u32, u32); 2],
    /// (view, camera, first residual row).
    blocks: Vec<(usize, usize, usize)>,
    rows: usize,
}

fn camera_from(p: &[Real], size: (u32, u32)) -> Camera {
    Camera {
        width: size.0,
        height: size.1,
        fx: p[0],
        fy: p[1],
        cx: p[2],
        cy: p[3],
        distortion: Distortion::from_slice(&p[4..9]),
    }
}

fn camera_params(c: &Camera) -> [Real; 9] {
    let d = c.distortion.to_array();
    [c.fx, c.fy, c.cx, c.cy, d[0], d[1], d[2], d[3], d[4]]
}

fn rot(v: &[Real]) -> Rotation3<Real> {
    Rotation3::from_scaled_axis(Vec3::new(v[0], v[1], v[2]))
}

impl<'a> Reprojection<'a> {
    fn new(board: &Board, obs: Vec<[Option<&'a [Vec2]>; 2]>, sizes: [(u32, u32); 2]) -> Self {
        let pts = board.points();
        let mut blocks = Vec::new();
        let mut rows = 0;
        for (v, o) in obs.iter().enumerate() {
            for (c, seen) in o.iter().enumerate() {
                if seen.is_some() {
                    blocks.push((v, c, rows));
                    rows += 2 * pts.len();
                }
            }
        }
        Self {
            pts,
            obs,
            sizes,
            blocks,
            rows,
        }
    }

    fn n_params(&self) -> usize {
        VIEW0 + 6 * self.obs.len()
    }

    /// Reprojection residuals (px) of one block into `out`.
    fn block(&self, p: &[Real], v: usize, c: usize, out: &mut [Real]) {
        let cam = camera_from(&p[c * CAM..c * CAM + CAM], self.sizes[c]);
        let o = VIEW0 + 6 * v;
        let rv = rot(&p[o..o + 3]);
        let tv = Vec3::new(p[o + 3], p[o + 4], p[o + 5]);
        let (rs, ts) = (
            rot(&p[STEREO..STEREO + 3]),
            Vec3::new(p[STEREO + 3], p[STEREO + 4], p[STEREO + 5]),
        );
        let seen = self.obs[v][c].unwrap_or(&[]);
        for (i, (x, m)) in self.pts.iter().zip(seen).enumerate() {
            let mut q = rv * x + tv;
            if c == 1 {
                q = rs.inverse() * (q - ts);
            }
            let (ex, ey) = if q.z > 1e-9 {
                let px = cam.distort(nalgebra::Vector2::new(q.x / q.z, q.y / q.z));
                (px.x - m.x, px.y - m.y)
            } else {
                (1e4, 1e4)
            };
            out[2 * i] = ex;
            out[2 * i + 1] = ey;
        }
    }

    fn residuals(&self, p: &[Real]) -> DVector<Real> {
        let mut r = DVector::zeros(self.rows);
        let n = 2 * self.pts.len();
        for &(v, c, row) in &self.blocks {
            self.block(p, v, c, &mut r.as_mut_slice()[row..row + n]);
        }
        r
    }

    /// Refines the parameters not fixed by `fixed`; returns (params, std per parameter, rms,
    /// iterations, residuals).
    fn solve(&self, p0: &[Real], fixed: &[bool]) -> Solved {
        let free = Free::new(self, p0, fixed);
        let x0: Vec<Real> = free.free.iter().map(|&k| p0[k]).collect();
        let out = solve::minimise(&free, &x0, &refinement());
        let mut std = vec![0.0; p0.len()];
        for (c, &k) in free.free.iter().enumerate() {
            std[k] = out.std[c];
        }
        Solved {
            params: free.full(&out.x),
            std,
            residuals: DVector::from_vec(out.residuals),
            iterations: out.iterations,
        }
    }

    /// RMS of the residuals of camera `c` (all views) and per view.
    fn rms(&self, r: &DVector<Real>, c: usize) -> Real {
        let n = 2 * self.pts.len();
        let (mut s, mut k) = (0.0, 0);
        for &(_, cc, row) in &self.blocks {
            if cc == c {
                s += r.rows(row, n).norm_squared();
                k += n / 2;
            }
        }
        if k == 0 {
            0.0
        } else {
            (s / k as Real).sqrt()
        }
    }

    fn view_rms(&self, r: &DVector<Real>, v: usize, c: usize) -> Option<Real> {
        let n = 2 * self.pts.len();
        self.blocks
            .iter()
            .find(|b| b.0 == v && b.1 == c)
            .map(|&(_, _, row)| (r.rows(row, n).norm_squared() / (n / 2) as Real).sqrt())
    }
}

/// The refinement's stopping rules and damping: many iterations from the closed form's start,
/// tight tolerances, and a gentler damping schedule than the refractive polishes'.
fn refinement() -> LmOptions {
    LmOptions {
        max_iterations: 200,
        ftol: 1e-14,
        xtol: 1e-13,
        damping: Damping {
            initial: 1e-3,
            up: 4.0,
            down: 1.0 / 3.0,
            floor: 1e-12,
            ceiling: 1e16,
            tries: 30,
        },
        ..LmOptions::default()
    }
}

/// The free parameters of a [`Reprojection`] as the solver's problem, the fixed ones held at `p0`;
/// unbounded, and sparse: a view in one camera moves with that camera's intrinsics, the stereo
/// pose (the right camera only) and the view's pose.
struct Free<'p, 'a> {
    problem: &'p Reprojection<'a>,
    p0: &'p [Real],
    /// The free parameters' indices in the full vector.
    free: Vec<usize>,
    lower: Vec<Real>,
    upper: Vec<Real>,
    blocks: Vec<solve::Block>,
}

impl<'p, 'a> Free<'p, 'a> {
    fn new(problem: &'p Reprojection<'a>, p0: &'p [Real], fixed: &[bool]) -> Self {
        let free: Vec<usize> = (0..p0.len()).filter(|&k| !fixed[k]).collect();
        let mut col = vec![None; p0.len()];
        for (c, &k) in free.iter().enumerate() {
            col[k] = Some(c);
        }
        let n = 2 * problem.pts.len();
        let blocks = problem
            .blocks
            .iter()
            .map(|&(v, c, row)| solve::Block {
                rows: row..row + n,
                params: (c * CAM..c * CAM + CAM)
                    .chain(if c == 1 { STEREO..VIEW0 } else { 0..0 })
                    .chain(VIEW0 + 6 * v..VIEW0 + 6 * v + 6)
                    .filter_map(|k| col[k])
                    .collect(),
            })
            .collect();
        Self {
            problem,
            p0,
            lower: vec![Real::NEG_INFINITY; free.len()],
            upper: vec![Real::INFINITY; free.len()],
            free,
            blocks,
        }
    }

    fn full(&self, x: &[Real]) -> Vec<Real> {
        let mut p = self.p0.to_vec();
        for (c, &k) in self.free.iter().enumerate() {
            p[k] = x[c];
        }
        p
    }
}

impl solve::Problem for Free<'_, '_> {
    fn lower(&self) -> &[Real] {
        &self.lower
    }

    fn upper(&self) -> &[Real] {
        &self.upper
    }

    fn residuals(&self, x: &[Real], r: &mut Vec<Real>) -> bool {
        r.extend(self.problem.residuals(&self.full(x)).iter());
        true
    }

    fn blocks(&self) -> &[solve::Block] {
        &self.blocks
    }

    fn block_residuals(&self, x: &[Real], b: usize, out: &mut [Real]) -> bool {
        let (v, c, _) = self.problem.blocks[b];
        self.problem.block(&self.full(x), v, c, out);
        true
    }
}

struct Solved {
    params: Vec<Real>,
    std: Vec<Real>,
    residuals: DVector<Real>,
    iterations: usize,
}

fn fixed_mask(
    n: usize,
    cams: &[usize],
    opts: &ZhangOptions,
    fix_pp: bool,
    fix_f: bool,
) -> Vec<bool> {
    let mut fixed = vec![false; n];
    for c in 0..2 {
        if !cams.contains(&c) {
            fixed[c * CAM..c * CAM + CAM]
                .iter_mut()
                .for_each(|f| *f = true);
            continue;
        }
        let o = c * CAM;
        if fix_f || opts.fix_focal {
            fixed[o] = true;
            fixed[o + 1] = true;
        }
        if fix_pp || opts.fix_principal_point {
            fixed[o + 2] = true;
            fixed[o + 3] = true;
        }
        if opts.fix_tangential {
            fixed[o + 6] = true;
            fixed[o + 7] = true;
        }
        if opts.fix_k3 {
            fixed[o + 8] = true;
        }
    }
    fixed
}

fn check_counts(board: &Board, views: &[StereoView]) -> Result<(), ZhangError> {
    for (i, v) in views.iter().enumerate() {
        for c in [&v.left, &v.right].into_iter().flatten() {
            if c.len() != board.len() {
                return Err(ZhangError::WrongCornerCount {
                    view: i,
                    found: c.len(),
                    expected: board.len(),
                });
            }
        }
    }
    Ok(())
}

/// Calibrates one camera from the views it sees (`None` entries are skipped but keep their index
/// in [`MonoCalibration::poses`] as zeros).
pub fn calibrate_camera(
    board: &Board,
    views: &[Option<Vec<Vec2>>],
    size: (u32, u32),
    opts: &ZhangOptions,
) -> Result<MonoCalibration, ZhangError> {
    calibrate_camera_named(board, views, size, opts, "the", None)
}

/// Like [`calibrate_camera`], starting from `initial` instead of the closed form.
pub fn calibrate_camera_from(
    board: &Board,
    views: &[Option<Vec<Vec2>>],
    initial: &Camera,
    opts: &ZhangOptions,
) -> Result<MonoCalibration, ZhangError> {
    calibrate_camera_named(
        board,
        views,
        (initial.width, initial.height),
        opts,
        "the",
        Some(initial),
    )
}

fn calibrate_camera_named(
    board: &Board,
    views: &[Option<Vec<Vec2>>],
    size: (u32, u32),
    opts: &ZhangOptions,
    camera: &'static str,
    initial: Option<&Camera>,
) -> Result<MonoCalibration, ZhangError> {
    let sv: Vec<StereoView> = views
        .iter()
        .map(|v| StereoView {
            left: v.clone(),
            right: None,
        })
        .collect();
    check_counts(board, &sv)?;
    let pts = board.points();
    let used: Vec<usize> = (0..views.len()).filter(|&i| views[i].is_some()).collect();
    if used.len() < 3 {
        return Err(ZhangError::TooFewViews {
            camera,
            found: used.len(),
            needed: 3,
        });
    }
    let mut hs = Vec::new();
    for &i in &used {
        let h = views[i]
            .as_deref()
            .and_then(|c| homography(&pts, c))
            .ok_or_else(|| ZhangError::Degenerate {
                camera,
                reason: format!("view {i}: no homography"),
            })?;
        hs.push(h);
    }
    // Start: the initial camera if given, else the closed form; views that do not determine the
    // principal point (one plane) hold it at the centre, views that do not determine the focal
    // length either (one fronto-parallel plane) hold both at the initial camera's.
    let positive = |k: &Matrix3<Real>| k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0;
    let (k, fix_pp, fix_f) = if let Some(c) = initial {
        (c.k(), opts.fix_principal_point, opts.fix_focal)
    } else {
        match closed_form_intrinsics(&hs, size, opts.fix_principal_point) {
            Ok(k) if positive(&k) => (k, opts.fix_principal_point, false),
            _ => match closed_form_intrinsics(&hs, size, true) {
                Ok(k) if positive(&k) => (k, true, false),
                Ok(_) => {
                    return Err(ZhangError::Degenerate {
                        camera,
                        reason: "the closed-form focal length is not positive".into(),
                    })
                }
                Err(reason) => return Err(ZhangError::Degenerate { camera, reason }),
            },
        }
    };
    let cam0 = Camera {
        width: size.0,
        height: size.1,
        fx: k[(0, 0)],
        fy: k[(1, 1)],
        cx: k[(0, 2)],
        cy: k[(1, 2)],
        distortion: initial.map(|c| c.distortion).unwrap_or_default(),
    };
    let obs: Vec<[Option<&[Vec2]>; 2]> = views.iter().map(|v| [v.as_deref(), None]).collect();
    let prob = Reprojection::new(board, obs, [size, size]);
    let mut p = vec![0.0; prob.n_params()];
    p[..CAM].copy_from_slice(&camera_params(&cam0));
    for (n, &i) in used.iter().enumerate() {
        let (r, t) = pose_from_homography(&k, &hs[n]).ok_or_else(|| ZhangError::Degenerate {
            camera,
            reason: format!("view {i}: no pose"),
        })?;
        let o = VIEW0 + 6 * i;
        p[o..o + 3].copy_from_slice(r.scaled_axis().as_slice());
        p[o + 3..o + 6].copy_from_slice(t.as_slice());
    }
    let mut fixed = fixed_mask(p.len(), &[0], opts, fix_pp, fix_f);
    fixed[STEREO..VIEW0].iter_mut().for_each(|f| *f = true);
    for i in 0..views.len() {
        if views[i].is_none() {
            fixed[VIEW0 + 6 * i..VIEW0 + 6 * i + 6]
                .iter_mut()
                .for_each(|f| *f = true);
        }
    }
    // Distortion first held at zero, so a poor closed-form start cannot fold the lens model.
    let mut stage = fixed.clone();
    stage[4..9].iter_mut().for_each(|f| *f = true);
    let s0 = prob.solve(&p, &stage);
    let s = prob.solve(&s0.params, &fixed);
    let poses = (0..views.len())
        .map(|i| {
            let o = VIEW0 + 6 * i;
            let a = [s.params[o], s.params[o + 1], s.params[o + 2]];
            let b = [s.params[o + 3], s.params[o + 4], s.params[o + 5]];
            (a, b)
        })
        .collect();
    Ok(MonoCalibration {
        camera: camera_from(&s.params[..CAM], size),
        rms_px: prob.rms(&s.residuals, 0),
        std: CameraStd::from_slice(&s.std[..CAM]),
        poses,
        principal_point_fixed: fix_pp,
        focal_fixed: fix_f,
    })
}

/// Calibrates a stereo pair: each camera alone, then both jointly with the extrinsics.
pub fn calibrate_stereo(
    board: &Board,
    views: &[StereoView],
    left_size: (u32, u32),
    right_size: (u32, u32),
    opts: &ZhangOptions,
) -> Result<StereoCalibration, ZhangError> {
    stereo_impl(board, views, [left_size, right_size], opts, None)
}

/// Like [`calibrate_stereo`], starting both cameras from `initial` (e.g. a nominal or in-air
/// calibration) instead of the closed form; with [`ZhangOptions::fix_focal`] and
/// [`ZhangOptions::fix_principal_point`] those stay at the initial values.
pub fn calibrate_stereo_from(
    board: &Board,
    views: &[StereoView],
    initial: &StereoRig,
    opts: &ZhangOptions,
) -> Result<StereoCalibration, ZhangError> {
    let sizes = [
        (initial.left.width, initial.left.height),
        (initial.right.width, initial.right.height),
    ];
    stereo_impl(board, views, sizes, opts, Some(initial))
}

fn stereo_impl(
    board: &Board,
    views: &[StereoView],
    sizes: [(u32, u32); 2],
    opts: &ZhangOptions,
    initial: Option<&StereoRig>,
) -> Result<StereoCalibration, ZhangError> {
    let [left_size, right_size] = sizes;
    check_counts(board, views)?;
    let lv: Vec<Option<Vec<Vec2>>> = views.iter().map(|v| v.left.clone()).collect();
    let rv: Vec<Option<Vec<Vec2>>> = views.iter().map(|v| v.right.clone()).collect();
    let (ml, mr) = rayon::join(
        || {
            calibrate_camera_named(
                board,
                &lv,
                left_size,
                opts,
                "left",
                initial.map(|r| &r.left),
            )
        },
        || {
            calibrate_camera_named(
                board,
                &rv,
                right_size,
                opts,
                "right",
                initial.map(|r| &r.right),
            )
        },
    );
    let (ml, mr) = (ml?, mr?);
    let both: Vec<usize> = (0..views.len())
        .filter(|&i| views[i].left.is_some() && views[i].right.is_some())
        .collect();
    if both.is_empty() {
        return Err(ZhangError::NoStereoViews);
    }
    // Relative pose per view: R = R_l R_r^T, T = t_l - R t_r; the rotation nearest the
    // quaternion mean, and the median translation per axis.
    let mut quats: Vec<UnitQuaternion<Real>> = Vec::new();
    for &i in &both {
        let (rl, rr) = (rot(&ml.poses[i].0), rot(&mr.poses[i].0));
        quats.push(UnitQuaternion::from_rotation_matrix(&(rl * rr.inverse())));
    }
    let q0 = quats[0];
    let mut acc = nalgebra::Vector4::zeros();
    for q in &quats {
        let c = if q.coords.dot(&q0.coords) < 0.0 {
            -q.coords
        } else {
            q.coords
        };
        acc += c;
    }
    let rs = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(acc)).to_rotation_matrix();
    let mut ts: [Vec<Real>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    for &i in &both {
        let tl = Vec3::from(ml.poses[i].1);
        let tr = Vec3::from(mr.poses[i].1);
        let t = tl - rs * tr;
        for a in 0..3 {
            ts[a].push(t[a]);
        }
    }
    let med = |v: &mut Vec<Real>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let tsv = Vec3::new(med(&mut ts[0]), med(&mut ts[1]), med(&mut ts[2]));

    let obs: Vec<[Option<&[Vec2]>; 2]> = views
        .iter()
        .map(|v| [v.left.as_deref(), v.right.as_deref()])
        .collect();
    let prob = Reprojection::new(board, obs, [left_size, right_size]);
    let mut p = vec![0.0; prob.n_params()];
    p[..CAM].copy_from_slice(&camera_params(&ml.camera));
    p[CAM..STEREO].copy_from_slice(&camera_params(&mr.camera));
    p[STEREO..STEREO + 3].copy_from_slice(rs.scaled_axis().as_slice());
    p[STEREO + 3..VIEW0].copy_from_slice(tsv.as_slice());
    let mut fixed = fixed_mask(
        p.len(),
        &[0, 1],
        opts,
        ml.principal_point_fixed || mr.principal_point_fixed,
        ml.focal_fixed || mr.focal_fixed,
    );
    for (i, v) in views.iter().enumerate() {
        let o = VIEW0 + 6 * i;
        let pose = match (&v.left, &v.right) {
            (Some(_), _) => Some((rot(&ml.poses[i].0), Vec3::from(ml.poses[i].1))),
            (None, Some(_)) => {
                let (r, t) = (rot(&mr.poses[i].0), Vec3::from(mr.poses[i].1));
                Some((rs * r, rs * t + tsv))
            }
            (None, None) => None,
        };
        match pose {
            Some((r, t)) => {
                p[o..o + 3].copy_from_slice(r.scaled_axis().as_slice());
                p[o + 3..o + 6].copy_from_slice(t.as_slice());
            }
            None => fixed[o..o + 6].iter_mut().for_each(|f| *f = true),
        }
    }
    let s = prob.solve(&p, &fixed);
    let left = camera_from(&s.params[..CAM], left_size);
    let right = camera_from(&s.params[CAM..STEREO], right_size);
    let rig = StereoRig {
        left,
        right,
        rotation: *rot(&s.params[STEREO..STEREO + 3]).matrix(),
        translation: Vec3::new(
            s.params[STEREO + 3],
            s.params[STEREO + 4],
            s.params[STEREO + 5],
        ),
    };
    let all = (s.residuals.norm_squared() / (s.residuals.len() / 2).max(1) as Real).sqrt();
    let deg = 180.0 / std::f64::consts::PI;
    let views_out = (0..views.len())
        .map(|i| {
            let o = VIEW0 + 6 * i;
            ViewFit {
                rotation: [s.params[o], s.params[o + 1], s.params[o + 2]],
                translation: [s.params[o + 3], s.params[o + 4], s.params[o + 5]],
                rms_left_px: prob.view_rms(&s.residuals, i, 0),
                rms_right_px: prob.view_rms(&s.residuals, i, 1),
            }
        })
        .collect();
    Ok(StereoCalibration {
        rig,
        rms_px: all,
        rms_left_px: prob.rms(&s.residuals, 0),
        rms_right_px: prob.rms(&s.residuals, 1),
        left_std: CameraStd::from_slice(&s.std[..CAM]),
        right_std: CameraStd::from_slice(&s.std[CAM..STEREO]),
        rotation_std_deg: [
            s.std[STEREO] * deg,
            s.std[STEREO + 1] * deg,
            s.std[STEREO + 2] * deg,
        ],
        translation_std_mm: [s.std[STEREO + 3], s.std[STEREO + 4], s.std[STEREO + 5]],
        views: views_out,
        iterations: s.iterations,
        principal_point_fixed: ml.principal_point_fixed || mr.principal_point_fixed,
        focal_fixed: ml.focal_fixed || mr.focal_fixed,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn homography_maps_the_points_it_was_fitted_to() {
        let h = Matrix3::new(2.0, 0.1, 30.0, -0.05, 1.9, 40.0, 1e-4, 2e-4, 1.0);
        let board: Vec<Vec3> = (0..20)
            .map(|i| Vec3::new((i % 5) as Real * 10.0, (i / 5) as Real * 10.0, 0.0))
            .collect();
        let px: Vec<Vec2> = board
            .iter()
            .map(|b| {
                let q = h * Vec3::new(b.x, b.y, 1.0);
                Vec2::new(q.x / q.z, q.y / q.z)
            })
            .collect();
        let e = homography(&board, &px).unwrap();
        assert!((e - h).amax() < 1e-9 * h.amax(), "{e}");
    }
}
