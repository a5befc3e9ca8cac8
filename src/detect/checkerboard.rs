//! Checkerboard inner-corner detection with sub-pixel refinement, for 8-bit grey images.
//!
//! # Method
//! 1. The image is smoothed with a Gaussian (`DetectOptions::smoothing_px`) and every pixel scored
//!    by its saddle strength `sqrt(max(0, Ixy^2 - Ixx Iyy))` (minus the Hessian determinant: zero on
//!    straight edges and flat areas, large at X-junctions). Local maxima above a fraction of the
//!    strongest are candidates.
//! 2. A candidate is kept if a circle around it crosses the mid grey exactly four times, with
//!    opposite crossings opposite each other (two straight edges crossing); the crossings give
//!    the corner's two edge directions.
//! 3. The grid is grown locally from a seed candidate: its four neighbours lie along its edge
//!    directions; every further corner is predicted from already accepted ones (linear extrapolation
//!    along a grid line, or completing a parallelogram) and the nearest candidate within a fraction
//!    of the local spacing, with an edge along the grid line, is accepted. No global homography is
//!    used, so the detector works on boards seen through refracting media (a board pressed on the
//!    gel), where the grid is not a projective image of a plane.
//! 4. Each corner is refined to sub-pixel accuracy as the saddle point of a quadratic fitted to the
//!    smoothed image with Gaussian weights centred on the current estimate, iterated to a fixed
//!    point. An X-junction is point-symmetric about its centre, so the fit's linear terms vanish
//!    exactly there whatever the angle between the edges and however blurred: the fixed point is
//!    unbiased. The window adapts to the local grid spacing.
//! 5. The squares between corners must alternate dark and bright, else the grid is rejected.
//! 6. Optionally, once a first calibration knows the lens, [`refine_with_camera`] repeats step 4
//!    with the window's samples at their undistorted positions (straight edges).
//!
//! # Ordering rule
//! Corners are returned row-major: index `r * corners_x + c`, with columns along the board's x axis
//! and rows along its y axis ([`Board::point`]). Of the index assignments that fit the
//! `corners_x x corners_y`
//! grid, only those that show the board from the front are allowed: going from the column
//! direction to the row direction turns clockwise in the image (x right, y down), as when the
//! board's x axis points right and its y axis down. This leaves a 180-degree ambiguity (and 90
//! degrees for square grids), resolved by:
//! - **Colour** (boards whose `corners_x + corners_y` is odd, i.e. an even by odd count of squares): the
//!   square between corners (0,0), (0,1), (1,0), (1,1) is dark. This names the same physical corner
//!   in every view and in both cameras.
//! - **Image** (symmetric boards): corner (0,0) is the candidate nearest the image's top-left
//!   corner; a view where the choices are within one square of each other is rejected as ambiguous.
//! - **Stereo** ([`detect_stereo`], symmetric boards): the right image's ordering is the one whose
//!   grid axes point the same way in the image as the left's (the cameras of a stereo pair are
//!   nearly parallel), so both images name the same physical corner alike.

use crate::config::sensor::BoardSpec;
use crate::geometry::math::{Real, Vec2, Vec3};
use crate::geometry::Camera;
use image::GrayImage;
use nalgebra::{Matrix6, Vector6};
use std::collections::HashMap;
use std::fmt;
use std::str::FromStr;

/// A checkerboard: `corners_x x corners_y` inner corners `square` mm apart (the detector's unit;
/// a configuration counts squares, [`Board::of_spec`] converts).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Board {
    /// Inner corners along a row (the board's x axis): one fewer than its squares.
    pub corners_x: usize,
    /// Inner corners along a column (y).
    pub corners_y: usize,
    /// Square size (mm).
    pub square: Real,
}

/// A board specification that cannot be used.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BoardError {
    #[error(
        "board `{0}`: expected COLSxROWSxSQUARE (inner corners, square size in mm), e.g. 9x6x5.0"
    )]
    Syntax(String),
    #[error("board {corners_x}x{corners_y}x{square}: needs at least 3 x 3 inner corners and a positive square size")]
    Invalid {
        corners_x: usize,
        corners_y: usize,
        square: Real,
    },
}

impl Board {
    pub fn new(corners_x: usize, corners_y: usize, square: Real) -> Result<Self, BoardError> {
        if corners_x < 3 || corners_y < 3 || !(square > 0.0 && square.is_finite()) {
            return Err(BoardError::Invalid {
                corners_x,
                corners_y,
                square,
            });
        }
        Ok(Self {
            corners_x,
            corners_y,
            square,
        })
    }

    /// The board of a configuration's board, which counts squares: the one conversion from
    /// squares to inner corners.
    pub fn of_spec(spec: &BoardSpec) -> Result<Self, BoardError> {
        let (x, y) = spec.inner_corners();
        Self::new(x as usize, y as usize, spec.square)
    }

    /// Number of inner corners.
    pub fn len(&self) -> usize {
        self.corners_x * self.corners_y
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Corner (row, col) on the board plane (mm): x along columns, y along rows, z = 0.
    pub fn point(&self, row: usize, col: usize) -> Vec3 {
        Vec3::new(col as Real * self.square, row as Real * self.square, 0.0)
    }

    /// All corners, row-major (the order of [`Corners::points`]).
    pub fn points(&self) -> Vec<Vec3> {
        (0..self.corners_y)
            .flat_map(|r| (0..self.corners_x).map(move |c| self.point(r, c)))
            .collect()
    }

    /// Whether the colour rule fixes the ordering (an even by odd count of squares).
    pub fn is_asymmetric(&self) -> bool {
        (self.corners_x + self.corners_y) % 2 == 1
    }
}

impl FromStr for Board {
    type Err = BoardError;
    /// `COLSxROWSxSQUARE`, e.g. `9x6x5.0` (`X` and `*` also separate).
    fn from_str(s: &str) -> Result<Self, BoardError> {
        let bad = || BoardError::Syntax(s.to_string());
        let parts: Vec<&str> = s.trim().split(['x', 'X', '*']).collect();
        if parts.len() != 3 {
            return Err(bad());
        }
        let corners_x = parts[0].trim().parse::<usize>().map_err(|_| bad())?;
        let corners_y = parts[1].trim().parse::<usize>().map_err(|_| bad())?;
        let square = parts[2].trim().parse::<Real>().map_err(|_| bad())?;
        Board::new(corners_x, corners_y, square)
    }
}

impl fmt::Display for Board {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}x{}", self.corners_x, self.corners_y, self.square)
    }
}

/// Why a view gives no corners.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DetectError {
    #[error("no checkerboard found")]
    NotFound,
    #[error("partial checkerboard: {found} of {expected} corners")]
    Partial { found: usize, expected: usize },
    #[error("too blurred: edge blur {blur_px:.2} px (sigma) exceeds {max_px:.2} px")]
    TooBlurred { blur_px: Real, max_px: Real },
    #[error("ambiguous: {0}")]
    Ambiguous(String),
}

/// Which rule fixed the ordering (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OrderingRule {
    Colour,
    Image,
    Stereo,
}

/// The corners of one view.
#[derive(Clone, Debug, PartialEq)]
pub struct Corners {
    /// Inner corners along a row and along a column, as [`Board`]'s.
    pub corners_x: usize,
    pub corners_y: usize,
    /// Raw pixel coordinates, row-major (`r * corners_x + c`).
    pub points: Vec<Vec2>,
    /// Estimated Gaussian blur of the board's edges in the image (px, sigma), from edge gradients.
    pub blur_px: Real,
    /// Median distance between neighbouring corners (px).
    pub spacing_px: Real,
    pub rule: OrderingRule,
}

impl Corners {
    pub fn at(&self, row: usize, col: usize) -> Vec2 {
        self.points[row * self.corners_x + col]
    }
}

/// Detector settings; the defaults suit boards with squares of 10 px or more.
#[derive(Clone, Debug, PartialEq)]
pub struct DetectOptions {
    /// Gaussian smoothing before scoring and refinement (px, sigma).
    pub smoothing_px: Real,
    /// Candidates score at least this fraction of the strongest saddle in the image.
    pub min_response: Real,
    /// Least grey-level difference between a corner's dark and bright squares.
    pub min_contrast: Real,
    /// Views whose edges are blurred more than this (px, sigma) are rejected.
    pub max_blur_px: Real,
    /// How many seeds grid growing tries before giving up.
    pub max_seeds: usize,
}

impl Default for DetectOptions {
    fn default() -> Self {
        Self {
            smoothing_px: 1.2,
            min_response: 0.04,
            min_contrast: 12.0,
            max_blur_px: 3.0,
            max_seeds: 40,
        }
    }
}

/// Detects the board's inner corners in one image.
pub fn detect(
    img: &GrayImage,
    board: &Board,
    opts: &DetectOptions,
) -> Result<Corners, DetectError> {
    let grid = find_grid(img, board, opts)?;
    let (order, rule) = grid.choose_alone()?;
    Ok(grid.corners(order, rule))
}

/// Detects the board in both images of a stereo pair, with orderings that agree (see the module
/// documentation). Each side's result is independent where the colour rule applies.
pub fn detect_stereo(
    left: &GrayImage,
    right: &GrayImage,
    board: &Board,
    opts: &DetectOptions,
) -> (Result<Corners, DetectError>, Result<Corners, DetectError>) {
    let (gl, gr) = rayon::join(
        || find_grid(left, board, opts),
        || find_grid(right, board, opts),
    );
    match (gl, gr) {
        (Ok(l), Ok(r)) => {
            if l.colour_decides() && r.colour_decides() {
                let a = l.choose_alone().map(|(o, rule)| l.corners(o, rule));
                let b = r.choose_alone().map(|(o, rule)| r.corners(o, rule));
                return (a, b);
            }
            // Symmetric board: one side by the image rule, the other following it.
            match (l.choose_alone(), r.choose_alone()) {
                (Ok((ol, rule)), _) => {
                    let cl = l.corners(ol, rule);
                    let or = r.follow(&cl.points, cl.corners_x, cl.corners_y);
                    let cr = r.corners(or, OrderingRule::Stereo);
                    (Ok(cl), Ok(cr))
                }
                (Err(_), Ok((or, rule))) => {
                    let cr = r.corners(or, rule);
                    let ol = l.follow(&cr.points, cr.corners_x, cr.corners_y);
                    let cl = l.corners(ol, OrderingRule::Stereo);
                    (Ok(cl), Ok(cr))
                }
                (Err(e), Err(f)) => (Err(e), Err(f)),
            }
        }
        (a, b) => (
            a.and_then(|g| g.choose_alone().map(|(o, rule)| g.corners(o, rule))),
            b.and_then(|g| g.choose_alone().map(|(o, rule)| g.corners(o, rule))),
        ),
    }
}

// ------------------------------------------------------------------------------------------------
// Image planes.

/// A float image with clamped access and bilinear sampling.
#[derive(Clone, Debug)]
struct Plane {
    w: usize,
    h: usize,
    d: Vec<f32>,
}

impl Plane {
    fn from_gray(img: &GrayImage) -> Self {
        Self {
            w: img.width() as usize,
            h: img.height() as usize,
            d: img.as_raw().iter().map(|&v| v as f32).collect(),
        }
    }

    #[inline]
    fn at(&self, x: usize, y: usize) -> f32 {
        self.d[y * self.w + x]
    }

    /// Bilinear interpolation, clamped at the borders.
    #[inline]
    fn sample(&self, x: Real, y: Real) -> Real {
        let xm = (self.w - 1) as Real;
        let ym = (self.h - 1) as Real;
        let x = x.clamp(0.0, xm);
        let y = y.clamp(0.0, ym);
        let x0 = (x.floor() as usize).min(self.w.saturating_sub(2));
        let y0 = (y.floor() as usize).min(self.h.saturating_sub(2));
        let fx = x - x0 as Real;
        let fy = y - y0 as Real;
        let a = self.at(x0, y0) as Real;
        let b = self.at(x0 + 1, y0) as Real;
        let c = self.at(x0, y0 + 1) as Real;
        let d = self.at(x0 + 1, y0 + 1) as Real;
        (a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + d * fx) * fy
    }

    /// Separable Gaussian smoothing with clamped borders.
    fn blur(&self, sigma: Real) -> Self {
        if sigma <= 0.0 {
            return self.clone();
        }
        let rad = (3.0 * sigma).ceil() as isize;
        let mut k: Vec<f32> = (-rad..=rad)
            .map(|i| (-(i * i) as Real / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let sum: f32 = k.iter().sum();
        k.iter_mut().for_each(|v| *v /= sum);
        let (w, h, r) = (self.w, self.h, rad as usize);
        // Rows: a padded copy of each row so the inner loop needs no clamping.
        let mut tmp = vec![0f32; self.d.len()];
        let mut pad = vec![0f32; w + 2 * r];
        for y in 0..h {
            let row = &self.d[y * w..(y + 1) * w];
            pad[r..r + w].copy_from_slice(row);
            pad[..r].fill(row[0]);
            pad[r + w..].fill(row[w - 1]);
            let dst = &mut tmp[y * w..(y + 1) * w];
            for (j, &kv) in k.iter().enumerate() {
                for (d, &p) in dst.iter_mut().zip(&pad[j..j + w]) {
                    *d += kv * p;
                }
            }
        }
        // Columns: whole rows scaled and added, which vectorises.
        let mut out = vec![0f32; self.d.len()];
        for y in 0..h {
            let dst = &mut out[y * w..(y + 1) * w];
            for (j, &kv) in k.iter().enumerate() {
                let yy = (y + j).saturating_sub(r).min(h - 1);
                for (d, &p) in dst.iter_mut().zip(&tmp[yy * w..(yy + 1) * w]) {
                    *d += kv * p;
                }
            }
        }
        Self {
            w: self.w,
            h: self.h,
            d: out,
        }
    }
}

// ------------------------------------------------------------------------------------------------
// Candidates.

#[derive(Clone, Copy, Debug)]
struct Candidate {
    p: Vec2,
    /// Edge directions (radians, in [0, pi)).
    dirs: [Real; 2],
}

/// Saddle strength at every pixel of the smoothed image.
fn saddle_response(s: &Plane) -> Vec<f32> {
    let (w, h) = (s.w, s.h);
    let mut r = vec![0f32; w * h];
    for y in 1..h.saturating_sub(1) {
        for x in 1..w - 1 {
            let c = s.at(x, y);
            let ixx = s.at(x + 1, y) - 2.0 * c + s.at(x - 1, y);
            let iyy = s.at(x, y + 1) - 2.0 * c + s.at(x, y - 1);
            let ixy = 0.25
                * (s.at(x + 1, y + 1) - s.at(x + 1, y - 1) - s.at(x - 1, y + 1)
                    + s.at(x - 1, y - 1));
            let d = ixy * ixy - ixx * iyy;
            r[y * w + x] = if d > 0.0 { d.sqrt() } else { 0.0 };
        }
    }
    r
}

/// Local maxima of the response above the threshold, strongest first.
fn local_maxima(r: &[f32], w: usize, h: usize, rel: Real, nms: usize) -> Vec<(usize, usize, f32)> {
    let max = r.iter().cloned().fold(0f32, f32::max);
    if max <= 0.0 {
        return Vec::new();
    }
    let thr = (rel as f32) * max;
    let mut out = Vec::new();
    let border = nms.max(2);
    for y in border..h.saturating_sub(border) {
        for x in border..w.saturating_sub(border) {
            let v = r[y * w + x];
            if v < thr {
                continue;
            }
            let mut is_max = true;
            'win: for yy in y - nms..=y + nms {
                for xx in x - nms..=x + nms {
                    let u = r[yy * w + xx];
                    // Ties broken by position so a plateau yields one maximum.
                    if u > v || (u == v && (yy, xx) < (y, x)) {
                        is_max = false;
                        break 'win;
                    }
                }
            }
            if is_max {
                out.push((x, y, v));
            }
        }
    }
    out.sort_by(|a, b| b.2.total_cmp(&a.2));
    out
}

/// The two edge directions of an X-junction at `p`, from the mid-grey crossings of a circle of
/// radius `r`, or `None` if the circle does not show two straight edges crossing.
fn x_junction(s: &Plane, p: Vec2, r: Real, min_contrast: Real) -> Option<[Real; 2]> {
    const N: usize = 48;
    let step = std::f64::consts::TAU / N as Real;
    let mut v = [0.0; N];
    for (k, vk) in v.iter_mut().enumerate() {
        let a = k as Real * step;
        *vk = s.sample(p.x + r * a.cos(), p.y + r * a.sin());
    }
    let (lo, hi) = v.iter().fold((Real::MAX, Real::MIN), |(lo, hi), &x| {
        (lo.min(x), hi.max(x))
    });
    if hi - lo < min_contrast {
        return None;
    }
    let mid = 0.5 * (lo + hi);
    let mut cross = Vec::with_capacity(4);
    for k in 0..N {
        let (a, b) = (v[k], v[(k + 1) % N]);
        if (a > mid) != (b > mid) {
            if cross.len() == 4 {
                return None;
            }
            cross.push((k as Real + (mid - a) / (b - a)) * step);
        }
    }
    if cross.len() != 4 {
        return None;
    }
    let pi = std::f64::consts::PI;
    let tol = 0.45;
    let opp = |a: Real, b: Real| wrap_pi(b - a - pi).abs() < tol;
    if !opp(cross[0], cross[2]) || !opp(cross[1], cross[3]) {
        return None;
    }
    let d0 = mean_axis(cross[0], cross[2]);
    let d1 = mean_axis(cross[1], cross[3]);
    (axis_diff(d0, d1) > 0.3).then_some([d0, d1])
}

/// Wraps an angle to (-pi, pi].
fn wrap_pi(a: Real) -> Real {
    let t = std::f64::consts::TAU;
    let mut a = a % t;
    if a > std::f64::consts::PI {
        a -= t;
    } else if a <= -std::f64::consts::PI {
        a += t;
    }
    a
}

/// The mean of two directions taken as axes (mod pi), in [0, pi).
fn mean_axis(a: Real, b: Real) -> Real {
    let (s, c) = (
        (2.0 * a).sin() + (2.0 * b).sin(),
        (2.0 * a).cos() + (2.0 * b).cos(),
    );
    (0.5 * s.atan2(c)).rem_euclid(std::f64::consts::PI)
}

/// Angle between two axes (mod pi), in [0, pi/2].
fn axis_diff(a: Real, b: Real) -> Real {
    let d = (a - b).rem_euclid(std::f64::consts::PI);
    d.min(std::f64::consts::PI - d)
}

/// Sub-pixel saddle point: the stationary point of a quadratic fitted to the smoothed image with
/// Gaussian weights (sigma `sw`, within radius `rad`) centred on the estimate, iterated to a fixed
/// point. `None` if the fit is not a saddle or the estimate wanders off.
fn refine_saddle(s: &Plane, p0: Vec2, sw: Real, rad: Real) -> Option<Vec2> {
    refine_saddle_lit(s, p0, sw, rad, Vec2::zeros())
}

/// [`refine_saddle`] on the image divided by a linear illumination `1 + g . (x - p0)`: a brightness
/// gradient across the window (vignetting, uneven lighting) breaks the X-junction's point symmetry
/// and would shift the saddle by about `g pi sw^2 / 2` px.
fn refine_saddle_lit(s: &Plane, p0: Vec2, sw: Real, rad: Real, g: Vec2) -> Option<Vec2> {
    let mut c = p0;
    let ri = rad.ceil() as isize;
    let inv2s2 = 1.0 / (2.0 * sw * sw);
    for _ in 0..12 {
        let (cx, cy) = (c.x.round() as isize, c.y.round() as isize);
        if cx < 0 || cy < 0 || cx >= s.w as isize || cy >= s.h as isize {
            return None;
        }
        // Windows are clipped at the image border (corners near it stay usable).
        let (x0, x1) = ((cx - ri).max(0), (cx + ri).min(s.w as isize - 1));
        let (y0, y1) = ((cy - ri).max(0), (cy + ri).min(s.h as isize - 1));
        if (x1 - x0).min(y1 - y0) < ri {
            return None;
        }
        let mut ata = Matrix6::<Real>::zeros();
        let mut atb = Vector6::<Real>::zeros();
        for y in y0..=y1 {
            for x in x0..=x1 {
                let dx = x as Real - c.x;
                let dy = y as Real - c.y;
                let r2 = dx * dx + dy * dy;
                if r2 > rad * rad {
                    continue;
                }
                let wgt = (-r2 * inv2s2).exp();
                let f = Vector6::new(dx * dx, dx * dy, dy * dy, dx, dy, 1.0);
                let lit = 1.0 + g.x * (x as Real - p0.x) + g.y * (y as Real - p0.y);
                ata += f * f.transpose() * wgt;
                atb += f * (wgt * s.at(x as usize, y as usize) as Real / lit);
            }
        }
        let q = ata.cholesky()?.solve(&atb);
        let (a, b, cc, d, e) = (q[0], q[1], q[2], q[3], q[4]);
        let det = 4.0 * a * cc - b * b;
        if det >= 0.0 || !det.is_finite() {
            return None;
        }
        // Gradient zero: [2a b; b 2c] o = -[d; e].
        let ox = -(2.0 * cc * d - b * e) / det;
        let oy = -(2.0 * a * e - b * d) / det;
        c += Vec2::new(ox, oy);
        if (c - p0).norm() > rad.max(2.0) {
            return None;
        }
        if ox.abs().max(oy.abs()) < 1e-4 {
            return Some(c);
        }
    }
    Some(c)
}

fn find_candidates(s: &Plane, opts: &DetectOptions) -> Vec<Candidate> {
    let resp = saddle_response(s);
    let nms = (2.0 * opts.smoothing_px).ceil().max(2.0) as usize;
    let maxima = local_maxima(&resp, s.w, s.h, opts.min_response, nms);
    let r0 = (2.5 * opts.smoothing_px).max(3.5);
    let mut out: Vec<Candidate> = Vec::new();
    for (x, y, _) in maxima {
        let p = Vec2::new(x as Real, y as Real);
        let Some(q) = refine_saddle(s, p, 1.5, 3.5) else {
            continue;
        };
        let dirs = [r0, 1.6 * r0, 2.5 * r0]
            .iter()
            .find_map(|&r| x_junction(s, q, r, opts.min_contrast));
        let Some(dirs) = dirs else { continue };
        // Maxima that refine to the same corner count once.
        if out.iter().any(|c| (c.p - q).norm() < 1.5) {
            continue;
        }
        out.push(Candidate { p: q, dirs });
    }
    out
}

// ------------------------------------------------------------------------------------------------
// Grid growing.

type Cell = (i32, i32);
const STEPS: [Cell; 4] = [(0, 1), (0, -1), (1, 0), (-1, 0)];

struct Grower<'a> {
    cands: &'a [Candidate],
    cells: HashMap<Cell, usize>,
    used: Vec<bool>,
}

impl<'a> Grower<'a> {
    fn pos(&self, c: Cell) -> Option<Vec2> {
        self.cells.get(&c).map(|&k| self.cands[k].p)
    }

    /// Nearest unused candidate within `tol` of `p` with an edge along `axis` (radians).
    fn nearest(&self, p: Vec2, tol: Real, axis: Real) -> Option<usize> {
        let mut best: Option<(usize, Real)> = None;
        for (k, c) in self.cands.iter().enumerate() {
            if self.used[k] {
                continue;
            }
            let d = (c.p - p).norm();
            if d < tol && best.is_none_or(|(_, bd)| d < bd) {
                let along = axis_diff(c.dirs[0], axis).min(axis_diff(c.dirs[1], axis));
                if along < 0.35 {
                    best = Some((k, d));
                }
            }
        }
        best.map(|(k, _)| k)
    }

    /// The nearest unused candidate in the cone of half-angle 0.3 rad around direction `dir`
    /// (radians) from `p`, with an edge along that direction.
    fn along(&self, p: Vec2, dir: Real) -> Option<usize> {
        let u = Vec2::new(dir.cos(), dir.sin());
        let mut best: Option<(usize, Real)> = None;
        for (k, c) in self.cands.iter().enumerate() {
            if self.used[k] {
                continue;
            }
            let d = c.p - p;
            let n = d.norm();
            if n < 3.0 || d.dot(&u) < n * 0.3f64.cos() {
                continue;
            }
            let ax = d.y.atan2(d.x);
            let along = axis_diff(c.dirs[0], ax).min(axis_diff(c.dirs[1], ax));
            if along < 0.35 && best.is_none_or(|(_, bd)| n < bd) {
                best = Some((k, n));
            }
        }
        best.map(|(k, _)| k)
    }

    fn assign(&mut self, cell: Cell, k: usize) {
        self.cells.insert(cell, k);
        self.used[k] = true;
    }

    /// Predicted position of an empty cell and the local spacing, from its accepted neighbours.
    fn predict(&self, t: Cell) -> Option<(Vec2, Real, Real)> {
        let mut sum = Vec2::zeros();
        let mut n = 0.0;
        let mut spacing = Real::MAX;
        let mut axis = None;
        for (di, dj) in STEPS {
            let a = (t.0 - di, t.1 - dj);
            let b = (t.0 - 2 * di, t.1 - 2 * dj);
            let c = (t.0 - 3 * di, t.1 - 3 * dj);
            if let (Some(pa), Some(pb)) = (self.pos(a), self.pos(b)) {
                // Perspective shrinks or stretches the steps along a line about geometrically.
                let ratio = self.pos(c).map_or(1.0, |pc| {
                    let r = (pa - pb).norm() / (pb - pc).norm().max(1e-9);
                    r.clamp(0.5, 2.0)
                });
                let p = pa + (pa - pb) * ratio;
                sum += p;
                n += 1.0;
                spacing = spacing.min((pa - pb).norm());
                let d = p - pa;
                axis.get_or_insert(d.y.atan2(d.x));
            }
        }
        for (di, dj) in [(0, 1), (0, -1)] {
            for (ei, ej) in [(1, 0), (-1, 0)] {
                let a = (t.0 - di, t.1 - dj);
                let b = (t.0 - ei, t.1 - ej);
                let c = (t.0 - di - ei, t.1 - dj - ej);
                if let (Some(pa), Some(pb), Some(pc)) = (self.pos(a), self.pos(b), self.pos(c)) {
                    let p = pa + pb - pc;
                    sum += p;
                    n += 1.0;
                    spacing = spacing.min((pa - pc).norm()).min((pb - pc).norm());
                    let d = p - pa;
                    axis.get_or_insert(d.y.atan2(d.x));
                }
            }
        }
        (n > 0.0).then(|| (sum / n, spacing, axis.unwrap_or(0.0)))
    }

    fn grow(&mut self) {
        loop {
            let mut frontier: Vec<Cell> = Vec::new();
            for &(i, j) in self.cells.keys() {
                for (di, dj) in STEPS {
                    let t = (i + di, j + dj);
                    if !self.cells.contains_key(&t) && !frontier.contains(&t) {
                        frontier.push(t);
                    }
                }
            }
            frontier.sort_unstable();
            let mut added = false;
            for t in frontier {
                if let Some((p, spacing, axis)) = self.predict(t) {
                    if let Some(k) = self.nearest(p, 0.3 * spacing, axis) {
                        self.assign(t, k);
                        added = true;
                    }
                }
            }
            if !added {
                return;
            }
        }
    }
}

/// Grows a grid from one seed; `None` if the seed has no four neighbours along its edges.
fn grow_from(cands: &[Candidate], seed: usize) -> Option<HashMap<Cell, usize>> {
    let mut g = Grower {
        cands,
        cells: HashMap::new(),
        used: vec![false; cands.len()],
    };
    g.assign((0, 0), seed);
    let s = cands[seed];
    let pi = std::f64::consts::PI;
    let dirs = [
        ((0, 1), s.dirs[0]),
        ((0, -1), s.dirs[0] + pi),
        ((1, 0), s.dirs[1]),
        ((-1, 0), s.dirs[1] + pi),
    ];
    let mut found = Vec::new();
    for (cell, d) in dirs {
        let k = g.along(s.p, d)?;
        found.push((cell, k));
        g.used[k] = true;
    }
    // Opposite neighbours at similar distances (perspective changes them only gradually).
    let dist = |k: usize| (cands[k].p - s.p).norm();
    for pair in [(0, 1), (2, 3)] {
        let (a, b) = (dist(found[pair.0].1), dist(found[pair.1].1));
        if a.max(b) > 1.6 * a.min(b) {
            return None;
        }
    }
    for (cell, k) in found {
        g.assign(cell, k);
    }
    g.grow();
    Some(g.cells)
}

/// A grown grid, dense over its bounding box.
#[derive(Clone, Debug)]
struct Grid {
    /// Rows (first index) and columns (second index) of the bounding box.
    na: usize,
    nb: usize,
    /// `Some` candidate index per cell, row-major.
    cells: Vec<Option<usize>>,
}

impl Grid {
    fn from_map(m: &HashMap<Cell, usize>) -> Self {
        let imin = m.keys().map(|c| c.0).min().unwrap_or(0);
        let imax = m.keys().map(|c| c.0).max().unwrap_or(0);
        let jmin = m.keys().map(|c| c.1).min().unwrap_or(0);
        let jmax = m.keys().map(|c| c.1).max().unwrap_or(0);
        let na = (imax - imin + 1) as usize;
        let nb = (jmax - jmin + 1) as usize;
        let mut cells = vec![None; na * nb];
        for (&(i, j), &k) in m {
            cells[(i - imin) as usize * nb + (j - jmin) as usize] = Some(k);
        }
        Self { na, nb, cells }
    }

    fn count(&self) -> usize {
        self.cells.iter().filter(|c| c.is_some()).count()
    }

    fn fits_within(&self, board: &Board) -> bool {
        (self.na <= board.corners_y && self.nb <= board.corners_x)
            || (self.na <= board.corners_x && self.nb <= board.corners_y)
    }

    /// Drops sparse boundary rows and columns while the grid is larger than the board: a stray
    /// corner-like feature just outside the board (a junction at its edge) adds a line of one or
    /// two cells, a real board line is (nearly) full.
    fn trimmed(mut self, board: &Board) -> Self {
        while !self.fits_within(board) && self.na > 1 && self.nb > 1 {
            let (na, nb) = (self.na, self.nb);
            let row = |a: usize| {
                (0..nb)
                    .filter(|&b| self.cells[a * nb + b].is_some())
                    .count()
            };
            let col = |b: usize| {
                (0..na)
                    .filter(|&a| self.cells[a * nb + b].is_some())
                    .count()
            };
            // (count, length, which): 0 first row, 1 last row, 2 first column, 3 last column.
            let lines = [
                (row(0), nb, 0),
                (row(na - 1), nb, 1),
                (col(0), na, 2),
                (col(nb - 1), na, 3),
            ];
            let Some(&(count, len, which)) =
                lines.iter().min_by(|x, y| (x.0 * y.1).cmp(&(y.0 * x.1)))
            else {
                break;
            };
            if 2 * count >= len {
                break;
            }
            let keep = |a: usize, b: usize| match which {
                0 => a > 0,
                1 => a + 1 < na,
                2 => b > 0,
                _ => b + 1 < nb,
            };
            self.cells = (0..na * nb)
                .filter(|&k| keep(k / nb, k % nb))
                .map(|k| self.cells[k])
                .collect();
            if which < 2 {
                self.na -= 1;
            } else {
                self.nb -= 1;
            }
        }
        self
    }
}

// ------------------------------------------------------------------------------------------------
// Ordering, refinement and checks.

/// A complete grid found in one image, with the orderings still allowed.
struct Found {
    smooth: Plane,
    /// Refined corners in grid order (na x nb, row-major).
    pts: Vec<Vec2>,
    corners_x: usize,
    corners_y: usize,
    /// Front-facing orderings: for each, the grid index of board corner `r * corners_x + c`.
    orders: Vec<Vec<usize>>,
    blur_px: Real,
    spacing_px: Real,
    min_contrast: Real,
}

fn find_grid(img: &GrayImage, board: &Board, opts: &DetectOptions) -> Result<Found, DetectError> {
    if img.width() < 16 || img.height() < 16 {
        return Err(DetectError::NotFound);
    }
    let raw = Plane::from_gray(img);
    let smooth = raw.blur(opts.smoothing_px);
    let cands = find_candidates(&smooth, opts);
    if cands.len() < 9 {
        return Err(DetectError::NotFound);
    }
    let expected = board.len();
    let mut best: Option<Grid> = None;
    let mut tried = vec![false; cands.len()];
    let mut seeds = 0;
    for seed in 0..cands.len() {
        if tried[seed] {
            continue;
        }
        if seeds >= opts.max_seeds {
            break;
        }
        seeds += 1;
        let Some(m) = grow_from(&cands, seed) else {
            continue;
        };
        for &k in m.values() {
            tried[k] = true;
        }
        let g = Grid::from_map(&m).trimmed(board);
        let full = g.count() == g.na * g.nb;
        let fits = (g.na == board.corners_y && g.nb == board.corners_x)
            || (g.na == board.corners_x && g.nb == board.corners_y);
        if best.as_ref().is_none_or(|b| g.count() > b.count()) {
            best = Some(g);
        }
        if full && fits {
            break;
        }
    }
    let Some(g) = best else {
        return Err(DetectError::NotFound);
    };
    let count = g.count();
    if count < 9 {
        return Err(DetectError::NotFound);
    }
    let full = count == g.na * g.nb;
    let fits = (g.na == board.corners_y && g.nb == board.corners_x)
        || (g.na == board.corners_x && g.nb == board.corners_y);
    let too_big = g.na.max(g.nb) > board.corners_y.max(board.corners_x)
        || g.na.min(g.nb) > board.corners_y.min(board.corners_x);
    if too_big {
        return Err(DetectError::Ambiguous(format!(
            "a grid of {} x {} corners, larger than the {} x {} board",
            g.nb, g.na, board.corners_x, board.corners_y
        )));
    }
    // Final refinement with a window sized to the local spacing.
    let raw_pts: Vec<Option<Vec2>> = g.cells.iter().map(|c| c.map(|k| cands[k].p)).collect();
    let mut pts = vec![Vec2::zeros(); raw_pts.len()];
    let mut dists = Vec::new();
    for a in 0..g.na {
        for b in 0..g.nb {
            let Some(p) = raw_pts[a * g.nb + b] else {
                continue;
            };
            // The spacing counts each grid edge once: to the next column and the next row.
            let next = [(a, b + 1), (a + 1, b)];
            for (aa, bb) in next.into_iter().filter(|&(aa, bb)| aa < g.na && bb < g.nb) {
                if let Some(q) = raw_pts[aa * g.nb + bb] {
                    dists.push((q - p).norm());
                }
            }
            let (sw, rad) = refine_window(nearest_neighbour(&raw_pts, g.na, g.nb, a, b));
            let lit = illumination_gradient(&smooth, &raw_pts, g.na, g.nb, a, b);
            pts[a * g.nb + b] = refine_saddle_lit(&smooth, p, sw, rad, lit).unwrap_or(p);
        }
    }
    dists.sort_by(f64::total_cmp);
    let spacing_px = dists.get(dists.len() / 2).copied().unwrap_or(0.0);
    let blur_px = edge_blur(&smooth, &pts, &g, opts.smoothing_px);
    if blur_px > opts.max_blur_px {
        return Err(DetectError::TooBlurred {
            blur_px,
            max_px: opts.max_blur_px,
        });
    }
    if !(full && fits) {
        return Err(DetectError::Partial {
            found: count.min(expected),
            expected,
        });
    }
    if !alternates(&smooth, &pts, g.na, g.nb, opts.min_contrast * 0.5) {
        return Err(DetectError::Ambiguous(
            "the squares between the corners do not alternate dark and bright".into(),
        ));
    }
    let orders = front_orders(&pts, g.na, g.nb, board.corners_x, board.corners_y);
    if orders.is_empty() {
        return Err(DetectError::Ambiguous(
            "the grid cannot be ordered as a front-facing board".into(),
        ));
    }
    Ok(Found {
        smooth,
        pts,
        corners_x: board.corners_x,
        corners_y: board.corners_y,
        orders,
        blur_px,
        spacing_px,
        min_contrast: opts.min_contrast,
    })
}

/// The refinement's Gaussian weight (sigma) and window radius (px) for a corner whose nearest
/// neighbour is `near` px away: wide enough to average noise, short of the neighbouring corners.
fn refine_window(near: Real) -> (Real, Real) {
    let sw = (0.2 * near).clamp(1.0, 4.0);
    (sw, (2.5 * sw).min(0.6 * near))
}

/// Refines detected corners again once the camera's lens is known (a first calibration from the
/// detected corners): the saddle fit of step 4 on the window's samples placed at their
/// undistorted positions, where the board's edges are straight lines. In raw pixels a strongly
/// distorted lens bends the edges across the window, which breaks the X-junction's point
/// symmetry and shifts the fixed point; undistorted, only perspective remains, which keeps it.
/// `points` are one image's corners of a `board` in board order ([`Corners::points`]), found in
/// `img`; corners whose refit fails keep their position, and a list of the wrong length is
/// returned as it is.
pub fn refine_with_camera(
    img: &GrayImage,
    points: &[Vec2],
    board: &Board,
    camera: &Camera,
    opts: &DetectOptions,
) -> Vec<Vec2> {
    let (rows, cols) = (board.corners_y, board.corners_x);
    let mut out = points.to_vec();
    if points.len() != rows * cols {
        return out;
    }
    let smooth = Plane::from_gray(img).blur(opts.smoothing_px);
    let known: Vec<Option<Vec2>> = points.iter().map(|&p| Some(p)).collect();
    for a in 0..rows {
        for b in 0..cols {
            let p = points[a * cols + b];
            let (sw, rad) = refine_window(nearest_neighbour(&known, rows, cols, a, b));
            let lit = illumination_gradient(&smooth, &known, rows, cols, a, b);
            if let Some(q) = refine_saddle_undistorted(&smooth, camera, p, sw, rad, lit) {
                out[a * cols + b] = q;
            }
        }
    }
    out
}

/// Distance (px) from grid corner (a, b) of a `rows x cols` grid (row-major, `None` where a
/// corner is missing) to its nearest neighbour along a grid line; `Real::MAX` without one.
fn nearest_neighbour(
    points: &[Option<Vec2>],
    rows: usize,
    cols: usize,
    a: usize,
    b: usize,
) -> Real {
    let Some(p) = points[a * cols + b] else {
        return Real::MAX;
    };
    let mut near = Real::MAX;
    for (da, db) in STEPS {
        let (aa, bb) = (a as i32 + da, b as i32 + db);
        if aa >= 0 && bb >= 0 && (aa as usize) < rows && (bb as usize) < cols {
            if let Some(q) = points[aa as usize * cols + bb as usize] {
                near = near.min((q - p).norm());
            }
        }
    }
    near
}

/// Fresh noise images [`noise_floor`] detects the board in: 2 of them over a board's 20-100
/// corners estimate a view's floor to 4-8 per cent, and a recording's pooled floor to a few.
/// Each costs a detection.
const NOISE_TRIALS: usize = 2;

/// The detection noise of a view's corners (px per axis): how far the detector (steps 1-4, the
/// refinement's window and illumination included) moves them when noise of the image's own
/// level (estimated from the image itself) is added to it, a fresh draw in each of two trials.
/// To first order that response is the one the image's own noise gave the corners, so this is
/// the part of their error that is independent from corner to corner: a calibration's corner
/// residuals above it are bias (of the detector, the lens or the refraction model), which does
/// not average out over neighbouring corners. A corner the detector loses or mismatches in a
/// trial does not count (shifts beyond five times their median's scale, the median squared
/// shift of Gaussian noise in two axes being `2 ln 2 sigma^2`). The noise is taken as
/// independent per pixel, a camera's raw noise; noise correlated between pixels (demosaicing,
/// compression) gives a lower estimate, which counts more of the residual as bias: wider
/// deviations, not narrower. `seed` fixes the draws. `None` for a list that is not the
/// `corners`' whole grid, an image too small to estimate its noise, or a board lost in every
/// trial.
pub fn noise_floor(
    img: &GrayImage,
    corners: &Corners,
    opts: &DetectOptions,
    seed: u64,
) -> Option<Real> {
    let (rows, cols) = (corners.corners_y, corners.corners_x);
    let points = &corners.points;
    if points.is_empty() || points.len() != rows * cols {
        return None;
    }
    let board = Board::new(cols, rows, 1.0).ok()?;
    let sigma = image_noise(img)?;
    // Rounding the noisy image to grey levels adds a variance of 1/12 of its own.
    let fresh = (sigma * sigma - 1.0 / 12.0).max(0.0).sqrt();
    let mut rng = crate::geometry::math::Rng::new(seed);
    let mut shifts = Vec::with_capacity(NOISE_TRIALS * points.len());
    for _ in 0..NOISE_TRIALS {
        let mut noisy = img.clone();
        for v in noisy.iter_mut() {
            *v = (*v as Real + fresh * rng.normal())
                .round()
                .clamp(0.0, 255.0) as u8;
        }
        let Ok(found) = find_grid(&noisy, &board, opts) else {
            continue;
        };
        // The same corner in the trial: the nearest, within a fraction of the spacing (the
        // grids' orderings need not agree).
        let reach = 0.25 * found.spacing_px;
        for p in points {
            let near = found
                .pts
                .iter()
                .map(|q| (q - p).norm_squared())
                .fold(Real::INFINITY, Real::min);
            if near < reach * reach {
                shifts.push(near);
            }
        }
    }
    if shifts.is_empty() {
        return None;
    }
    // The median's scale only bounds the shifts that count: the corners differ in how much the
    // noise moves them, and the mean square over them is the floor.
    let mid = shifts.len() / 2;
    let (_, m, _) = shifts.select_nth_unstable_by(mid, Real::total_cmp);
    let cut = OUTLIER_SCALES * OUTLIER_SCALES * *m / (2.0 * std::f64::consts::LN_2);
    let kept: Vec<Real> = shifts.into_iter().filter(|&d| d <= cut).collect();
    Some((kept.iter().sum::<Real>() / (2 * kept.len()) as Real).sqrt())
}

/// A trial's corner shift counts in [`noise_floor`] up to this many times the shifts' robust
/// scale: beyond it a corner was lost or matched to another, which noise of a Gaussian's
/// spread does not do (5 of its deviations in two axes: once in 270,000).
const OUTLIER_SCALES: Real = 5.0;

/// The image's noise (grey levels, sigma per pixel, its rounding to grey levels included), by
/// Immerkaer's mask `[1 -2 1; -2 4 -2; 1 -2 1]`, which cancels any plane and gives independent
/// pixel noise of sigma a deviation of `6 sigma`. The median absolute response is taken over the
/// image (0.6745 of that deviation for Gaussian noise), so the edges and corners, a minority of a
/// view's pixels, move it little. The responses are integers: the median is interpolated within
/// its integer, as the median of values rounded from a continuous spread (a plain median would
/// step by a quarter of a grey level in sigma). `None` below 3 x 3.
fn image_noise(img: &GrayImage) -> Option<Real> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w < 3 || h < 3 {
        return None;
    }
    let p = img.as_raw();
    // |response| is at most 16 x 255.
    let mut hist = vec![0u32; 16 * 255 + 1];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let at = |dx: usize, dy: usize| i32::from(p[(y + dy - 1) * w + x + dx - 1]);
            let v = at(0, 0) + at(2, 0) + at(0, 2) + at(2, 2)
                - 2 * (at(1, 0) + at(0, 1) + at(2, 1) + at(1, 2))
                + 4 * at(1, 1);
            hist[v.unsigned_abs() as usize] += 1;
        }
    }
    // |r| = k stands for |r| in [k - 1/2, k + 1/2), and 0 for [0, 1/2).
    let half = ((w - 2) * (h - 2)) as Real / 2.0;
    let mut below = 0.0;
    let mut median = 0.0;
    for (k, &n) in hist.iter().enumerate() {
        let n = n as Real;
        if below + n >= half && n > 0.0 {
            let (lo, width) = if k == 0 {
                (0.0, 0.5)
            } else {
                (k as Real - 0.5, 1.0)
            };
            median = lo + width * (half - below) / n;
            break;
        }
        below += n;
    }
    Some(median / (6.0 * 0.6745))
}

/// [`refine_saddle_lit`] with the samples at their undistorted pixel positions
/// (`fx x + cx`, `fy y + cy` of the undistorted normalised coordinates); the weights and window
/// are in those units. Returns the raw pixel of the fixed point.
fn refine_saddle_undistorted(
    s: &Plane,
    cam: &Camera,
    p0: Vec2,
    sw: Real,
    rad: Real,
    g: Vec2,
) -> Option<Vec2> {
    let to_ideal = |u: Real, v: Real| {
        cam.undistort(u, v)
            .map(|n| Vec2::new(cam.fx * n.x + cam.cx, cam.fy * n.y + cam.cy))
    };
    let c0 = to_ideal(p0.x, p0.y)?;
    // A raw box that holds the undistorted window: the lenses here scale it by well under 1.3.
    let ri = (1.3 * rad).ceil() as isize + 2;
    let (px, py) = (p0.x.round() as isize, p0.y.round() as isize);
    let (x0, x1) = ((px - ri).max(0), (px + ri).min(s.w as isize - 1));
    let (y0, y1) = ((py - ri).max(0), (py + ri).min(s.h as isize - 1));
    if x1 - x0 < ri || y1 - y0 < ri {
        return None;
    }
    let mut samples = Vec::with_capacity(((x1 - x0 + 1) * (y1 - y0 + 1)) as usize);
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (xr, yr) = (x as Real, y as Real);
            if let Some(q) = to_ideal(xr, yr) {
                let lit = 1.0 + g.x * (xr - p0.x) + g.y * (yr - p0.y);
                samples.push((q, s.at(x as usize, y as usize) as Real / lit));
            }
        }
    }
    let inv2s2 = 1.0 / (2.0 * sw * sw);
    let mut c = c0;
    for _ in 0..12 {
        let mut ata = Matrix6::<Real>::zeros();
        let mut atb = Vector6::<Real>::zeros();
        for &(q, v) in &samples {
            let (dx, dy) = (q.x - c.x, q.y - c.y);
            let r2 = dx * dx + dy * dy;
            if r2 > rad * rad {
                continue;
            }
            let wgt = (-r2 * inv2s2).exp();
            let f = Vector6::new(dx * dx, dx * dy, dy * dy, dx, dy, 1.0);
            ata += f * f.transpose() * wgt;
            atb += f * (wgt * v);
        }
        let q = ata.cholesky()?.solve(&atb);
        let (a, b, cc, d, e) = (q[0], q[1], q[2], q[3], q[4]);
        let det = 4.0 * a * cc - b * b;
        if det >= 0.0 || !det.is_finite() {
            return None;
        }
        let ox = -(2.0 * cc * d - b * e) / det;
        let oy = -(2.0 * a * e - b * d) / det;
        c += Vec2::new(ox, oy);
        if (c - c0).norm() > rad.max(2.0) {
            return None;
        }
        if ox.abs().max(oy.abs()) < 1e-4 {
            break;
        }
    }
    Some(cam.distort(Vec2::new((c.x - cam.cx) / cam.fx, (c.y - cam.cy) / cam.fy)))
}

/// The relative illumination gradient (1/px) at grid corner (a, b), from the grey levels of its
/// four squares: with brightness = illumination x albedo and the illumination linear across the
/// corner, the two bright squares give its slope along one diagonal and the two dark ones along
/// the other.
fn illumination_gradient(
    s: &Plane,
    pts: &[Option<Vec2>],
    na: usize,
    nb: usize,
    a: usize,
    b: usize,
) -> Vec2 {
    let at = |i: usize, j: usize| pts[i * nb + j];
    let Some(p) = at(a, b) else {
        return Vec2::zeros();
    };
    // Local grid steps, central where possible.
    let step = |prev: Option<Vec2>, next: Option<Vec2>| match (prev, next) {
        (Some(u), Some(v)) => Some((v - u) * 0.5),
        (None, Some(v)) => Some(v - p),
        (Some(u), None) => Some(p - u),
        (None, None) => None,
    };
    let vr = step(
        a.checked_sub(1).and_then(|i| at(i, b)),
        (a + 1 < na).then(|| at(a + 1, b)).flatten(),
    );
    let vc = step(
        b.checked_sub(1).and_then(|j| at(a, j)),
        (b + 1 < nb).then(|| at(a, b + 1)).flatten(),
    );
    let (Some(vr), Some(vc)) = (vr, vc) else {
        return Vec2::zeros();
    };
    let rad = (0.12 * vr.norm().min(vc.norm())).clamp(1.0, 4.0);
    let mean = |q: Vec2| {
        let (mut acc, mut n) = (0.0, 0.0);
        let ri = rad.ceil() as i32;
        for dy in -ri..=ri {
            for dx in -ri..=ri {
                if ((dx * dx + dy * dy) as Real) <= rad * rad {
                    acc += s.sample(q.x + dx as Real, q.y + dy as Real);
                    n += 1.0;
                }
            }
        }
        acc / n
    };
    // Squares on the diagonals: (+row +col, -row -col) and (+row -col, -row +col).
    let q = [
        p + (vr + vc) * 0.5,
        p - (vr + vc) * 0.5,
        p + (vr - vc) * 0.5,
        p - (vr - vc) * 0.5,
    ];
    let v: Vec<Real> = q.iter().map(|&x| mean(x)).collect();
    if v.iter().any(|&x| x.is_nan() || x <= 1.0) {
        return Vec2::zeros();
    }
    // ln(I1 / I2) = g . (q1 - q2) on each diagonal.
    let (d1, d2) = (q[0] - q[1], q[2] - q[3]);
    let (l1, l2) = ((v[0] / v[1]).ln(), (v[2] / v[3]).ln());
    let det = d1.x * d2.y - d1.y * d2.x;
    if det.abs() < 1e-9 {
        return Vec2::zeros();
    }
    let g = Vec2::new((l1 * d2.y - l2 * d1.y) / det, (d1.x * l2 - d2.x * l1) / det);
    if g.norm() < 0.02 {
        g
    } else {
        Vec2::zeros()
    }
}

/// Median edge blur (px, sigma) of the image: at the midpoint of each grid edge the smoothed image's
/// gradient peaks at `C / (sqrt(2 pi) sigma_total)`, with C the contrast of the two squares beside
/// the edge; the smoothing is then taken off in quadrature.
fn edge_blur(s: &Plane, pts: &[Vec2], g: &Grid, smoothing: Real) -> Real {
    let idx = |a: usize, b: usize| a * g.nb + b;
    let ok = |a: usize, b: usize| g.cells[idx(a, b)].is_some();
    let mut sig = Vec::new();
    for a in 0..g.na {
        for b in 0..g.nb {
            for (da, db) in [(0usize, 1usize), (1, 0)] {
                let (a2, b2) = (a + da, b + db);
                if a2 >= g.na || b2 >= g.nb || !ok(a, b) || !ok(a2, b2) {
                    continue;
                }
                let p = pts[idx(a, b)];
                let q = pts[idx(a2, b2)];
                let m = (p + q) * 0.5;
                let e = q - p;
                let len = e.norm();
                if len < 4.0 {
                    continue;
                }
                let n = Vec2::new(-e.y, e.x) / len;
                // Square centres on either side, a third of the spacing away.
                let c1 = s.sample(m.x + n.x * len * 0.35, m.y + n.y * len * 0.35);
                let c2 = s.sample(m.x - n.x * len * 0.35, m.y - n.y * len * 0.35);
                let h = 0.5;
                let gx = (s.sample(m.x + h * n.x, m.y + h * n.y)
                    - s.sample(m.x - h * n.x, m.y - h * n.y))
                    / (2.0 * h);
                let contrast = (c1 - c2).abs();
                if gx.abs() < 1e-6 || contrast < 1.0 {
                    continue;
                }
                let total = contrast / ((std::f64::consts::TAU).sqrt() * gx.abs());
                sig.push((total * total - smoothing * smoothing).max(0.0).sqrt());
            }
        }
    }
    if sig.is_empty() {
        return 0.0;
    }
    sig.sort_by(f64::total_cmp);
    sig[sig.len() / 2]
}

/// Mean grey level of the square whose top-left corner is grid corner (a, b).
fn cell_value(s: &Plane, pts: &[Vec2], nb: usize, a: usize, b: usize) -> Real {
    let c =
        (pts[a * nb + b] + pts[a * nb + b + 1] + pts[(a + 1) * nb + b] + pts[(a + 1) * nb + b + 1])
            * 0.25;
    s.sample(c.x, c.y)
}

/// Whether neighbouring squares differ in grey by at least `min` with alternating sign.
fn alternates(s: &Plane, pts: &[Vec2], na: usize, nb: usize, min: Real) -> bool {
    let v: Vec<Real> = (0..na - 1)
        .flat_map(|a| (0..nb - 1).map(move |b| (a, b)))
        .map(|(a, b)| cell_value(s, pts, nb, a, b))
        .collect();
    let w = nb - 1;
    let sign0 = if v[0] > v[1.min(v.len() - 1)] {
        1.0
    } else {
        -1.0
    };
    for a in 0..na - 1 {
        for b in 0..w {
            let par = if (a + b) % 2 == 0 { sign0 } else { -sign0 };
            if b + 1 < w && par * (v[a * w + b] - v[a * w + b + 1]) < min {
                return false;
            }
            if a + 2 < na && par * (v[a * w + b] - v[(a + 1) * w + b]) < min {
                return false;
            }
        }
    }
    true
}

/// The orderings of the grid as the board seen from the front: for each, the grid index of board
/// corner `r * cols + c`.
fn front_orders(pts: &[Vec2], na: usize, nb: usize, cols: usize, rows: usize) -> Vec<Vec<usize>> {
    let mut out = Vec::new();
    for transpose in [false, true] {
        if (!transpose && (na, nb) != (rows, cols)) || (transpose && (na, nb) != (cols, rows)) {
            continue;
        }
        for flip_r in [false, true] {
            for flip_c in [false, true] {
                let order: Vec<usize> = (0..rows)
                    .flat_map(|r| (0..cols).map(move |c| (r, c)))
                    .map(|(r, c)| {
                        let r = if flip_r { rows - 1 - r } else { r };
                        let c = if flip_c { cols - 1 - c } else { c };
                        if transpose {
                            c * nb + r
                        } else {
                            r * nb + c
                        }
                    })
                    .collect();
                let q = |r: usize, c: usize| pts[order[r * cols + c]];
                let poly = [
                    q(0, 0),
                    q(0, cols - 1),
                    q(rows - 1, cols - 1),
                    q(rows - 1, 0),
                ];
                let area: Real = (0..4)
                    .map(|i| {
                        let (p, n) = (poly[i], poly[(i + 1) % 4]);
                        p.x * n.y - n.x * p.y
                    })
                    .sum();
                if area > 0.0 {
                    out.push(order);
                }
            }
        }
    }
    out
}

impl Found {
    fn ordered(&self, order: &[usize]) -> Vec<Vec2> {
        order.iter().map(|&k| self.pts[k]).collect()
    }

    /// Grey level difference (cell (0,1) minus cell (0,0)) for an ordering: positive when the
    /// square at corner (0,0) is dark.
    fn first_cell_darkness(&self, order: &[usize]) -> Real {
        let p = self.ordered(order);
        let v00 = cell_value(&self.smooth, &p, self.corners_x, 0, 0);
        let v01 = cell_value(&self.smooth, &p, self.corners_x, 0, 1);
        v01 - v00
    }

    /// The orderings the colour rule allows.
    fn colour_orders(&self) -> Vec<usize> {
        (0..self.orders.len())
            .filter(|&i| self.first_cell_darkness(&self.orders[i]) > 0.5 * self.min_contrast)
            .collect()
    }

    fn colour_decides(&self) -> bool {
        self.colour_orders().len() == 1
    }

    /// The ordering chosen from this image alone.
    fn choose_alone(&self) -> Result<(usize, OrderingRule), DetectError> {
        let by_colour = self.colour_orders();
        if by_colour.len() == 1 {
            return Ok((by_colour[0], OrderingRule::Colour));
        }
        let pool: Vec<usize> = if by_colour.is_empty() {
            (0..self.orders.len()).collect()
        } else {
            by_colour
        };
        let mut ranked: Vec<(usize, Real)> = pool
            .iter()
            .map(|&i| (i, self.pts[self.orders[i][0]].norm()))
            .collect();
        ranked.sort_by(|a, b| a.1.total_cmp(&b.1));
        if ranked.len() > 1 && ranked[1].1 - ranked[0].1 < self.spacing_px {
            return Err(DetectError::Ambiguous(
                "symmetric board with no corner clearly nearest the image's top-left".into(),
            ));
        }
        Ok((ranked[0].0, OrderingRule::Image))
    }

    /// The ordering whose grid axes point most nearly the same way as the other image's corners.
    fn follow(&self, other: &[Vec2], cols: usize, rows: usize) -> usize {
        let axes = |p: &[Vec2]| {
            let c = (p[cols - 1] - p[0]).normalize();
            let r = (p[(rows - 1) * cols] - p[0]).normalize();
            (c, r)
        };
        let (oc, or) = axes(other);
        let mut best = (0, Real::MIN);
        for (i, o) in self.orders.iter().enumerate() {
            let (c, r) = axes(&self.ordered(o));
            let s = c.dot(&oc) + r.dot(&or);
            if s > best.1 {
                best = (i, s);
            }
        }
        best.0
    }

    fn corners(&self, order: usize, rule: OrderingRule) -> Corners {
        Corners {
            corners_x: self.corners_x,
            corners_y: self.corners_y,
            points: self.ordered(&self.orders[order]),
            blur_px: self.blur_px,
            spacing_px: self.spacing_px,
            rule,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn board_parses_and_rejects_nonsense() {
        let b: Board = "9x6x5.5".parse().unwrap();
        assert_eq!((b.corners_x, b.corners_y, b.square), (9, 6, 5.5));
        assert!(b.is_asymmetric());
        assert!("9x6".parse::<Board>().is_err());
        assert!("2x6x1".parse::<Board>().is_err());
        assert!("9x6x-1".parse::<Board>().is_err());
        assert_eq!(b.points()[10], Vec3::new(5.5, 5.5, 0.0));
    }

    #[test]
    fn image_noise_measures_pixel_noise_under_planes_and_edges() {
        let mut rng = crate::geometry::math::Rng::new(3);
        for sigma in [0.7, 2.0, 5.0] {
            // A ramp and a diagonal step edge under the noise, rounded to grey levels: the mask
            // cancels the ramp, the median all but ignores the edge.
            let (w, h) = (320u32, 240u32);
            let img = GrayImage::from_fn(w, h, |x, y| {
                let (x, y) = (x as f64, y as f64);
                let edge = if x + 0.7 * y > 200.0 { 80.0 } else { 0.0 };
                let v = 40.0 + 0.2 * x + 0.1 * y + edge + sigma * rng.normal();
                image::Luma([v.round().clamp(0.0, 255.0) as u8])
            });
            let est = image_noise(&img).unwrap();
            // What it measures: the noise and its rounding.
            let total = (sigma * sigma + 1.0 / 12.0).sqrt();
            assert!(
                (est / total - 1.0).abs() < 0.05,
                "sigma {sigma}: estimated {est}"
            );
        }
        assert_eq!(image_noise(&GrayImage::new(2, 9)), None);
    }

    #[test]
    fn axis_helpers() {
        let pi = std::f64::consts::PI;
        assert!((mean_axis(0.1, pi + 0.1 - 2.0 * pi) - 0.1).abs() < 1e-12);
        assert!((axis_diff(0.05, pi - 0.05) - 0.1).abs() < 1e-12);
        assert!((wrap_pi(3.0 * pi) - pi).abs() < 1e-12);
    }
}
