//! UMMR: refractive calibration from checkerboards pressed onto the gel (MODEL.md 3.2).
//!
//! F1 compares reconstructed corner distances with the board's, F2 asks rows and columns to be
//! perpendicular; each is min-max normalised over the parameter box (estimated from a Latin
//! hypercube sample of it) and weighted per design. All board poses are used together. A
//! differential evolution finds the basin; Levenberg-Marquardt on the squared terms polishes it and
//! gives the uncertainties.

use super::bundle::{self, BundleOptions};
use super::evolution::{self, DeOptions};
use super::mbsc::Outcome;
use super::solve::{self, Bounded, LmOptions};
use crate::config::SensorConfig;
use crate::geometry::{Iso3, Side, StereoModel, Vec2, Vec3};
use crate::sensor::params::Parameterisation;
use std::collections::BTreeMap;
use std::time::Instant;

/// Residual keys `boards_alone_std_<parameter>`: each design parameter's deviation from the boards
/// alone in a joint calibration (the markers' rows left out), with `boards_max_tilt_deg`.
pub const BOARDS_ALONE_PREFIX: &str = "boards_alone_std_";

/// A refractive index the boards determine to better than this (standard deviation) is
/// determined by them: an index error of 0.005 moves a point 3 mm deep in the gel by about
/// 0.01 mm, a fifth of a typical probe error.
pub const INDEX_DETERMINED: f64 = 0.005;

/// Whether the boards of a UMMR or joint calibration determine each refractive index by
/// themselves: `(name, boards-alone deviation, determined)` for every index parameter (`mu*`).
/// From boards only (no rest markers) the outcome's own deviations are the boards'.
pub fn board_determinacy(o: &Outcome) -> Vec<(String, f64, bool)> {
    o.parameterisation
        .params
        .iter()
        .enumerate()
        .filter(|(_, p)| p.name.starts_with("mu"))
        .map(|(k, p)| {
            let sd = o
                .residuals
                .get(&format!("{BOARDS_ALONE_PREFIX}{}", p.name))
                .copied()
                .unwrap_or_else(|| o.std.get(k).copied().unwrap_or(f64::INFINITY));
            (p.name.clone(), sd, sd <= INDEX_DETERMINED)
        })
        .collect()
}

/// One inner corner of a board seen in both images.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoardCorner {
    pub row: u32,
    pub col: u32,
    pub left: Vec2,
    pub right: Vec2,
}

/// All corners of one board pose.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct BoardView {
    pub corners: Vec<BoardCorner>,
    /// The corners' detection noise (px per axis), where known: the part of their error that is
    /// independent from corner to corner ([`crate::detect::checkerboard::noise_floor`]). The
    /// bundle adjustment counts the residuals' excess over it as bias correlated over
    /// neighbouring corners, as it does the rest markers'.
    pub noise_floor_px: Option<f64>,
}

/// Which terms of the objective to use.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Weights {
    pub distances: f64,
    pub perpendicularity: f64,
}

impl Weights {
    pub fn full(cfg: &SensorConfig) -> Self {
        let (a, b) = cfg.ummr_weights;
        Self {
            distances: a,
            perpendicularity: b,
        }
    }
    pub const F1_ONLY: Weights = Weights {
        distances: 1.0,
        perpendicularity: 0.0,
    };
    pub const F2_ONLY: Weights = Weights {
        distances: 0.0,
        perpendicularity: 1.0,
    };
    fn method(&self) -> &'static str {
        match (self.distances > 0.0, self.perpendicularity > 0.0) {
            (true, false) => "ummr-f1",
            (false, true) => "ummr-f2",
            _ => "ummr",
        }
    }
}

#[derive(Clone, Debug)]
pub struct UmmrOptions {
    pub de: DeOptions,
    pub lm: LmOptions,
    /// Latin hypercube samples of the box for the min-max normalisation.
    pub normalisation_samples: usize,
    /// The boards lie on the (flat) contact surface, as a board laid fully onto a flat gel does:
    /// every corner is then also held to the contact plane, whose offset from the refracting
    /// surfaces the design knows. Distances and angles cannot see a rigid shift of the whole
    /// reconstruction in depth, which behind a flat plate is what a wrong (mu1, d_xy) pair does;
    /// the plane of known offset is an absolute reference that can.
    pub board_on_contact: bool,
    /// With rest markers, finish with the bundle adjustment of boards and markers
    /// ([`super::bundle`]); off (or with `board_on_contact`), the polished squared UMMR terms
    /// are the answer.
    pub bundle: bool,
    /// The rest markers' noise floor (px), for the joint bundle adjustment's deviations
    /// ([`BundleOptions::marker_noise_floor_px`]).
    pub marker_noise_floor_px: Option<f64>,
}

impl Default for UmmrOptions {
    fn default() -> Self {
        Self {
            de: DeOptions {
                pop_per_dim: 10,
                max_generations: 200,
                tol: 1e-6,
                ..Default::default()
            },
            lm: LmOptions::default(),
            normalisation_samples: 64,
            board_on_contact: false,
            bundle: true,
            marker_noise_floor_px: None,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum UmmrError {
    #[error("no usable board view (each needs at least 2 rows and 2 columns of corners)")]
    NoViews,
    #[error("the configuration has no free calibration parameters ([calibration] bounds)")]
    NoParameters,
    #[error("boards on the contact surface need a flat contact surface ([contact] shape = plane)")]
    ContactNotPlane,
}

/// A view's corners undistorted once, indexed by (row, col).
struct View {
    left: Vec<Vec2>,
    right: Vec<Vec2>,
    grid: Vec<(u32, u32)>,
    /// Index pairs of corners and their true distance (mm).
    pairs: Vec<(usize, usize, f64)>,
    /// Per row and per column: the corner indices at its two ends.
    rows: Vec<(usize, usize)>,
    cols: Vec<(usize, usize)>,
}

fn prepare(base: &StereoModel, v: &BoardView, square: f64) -> Option<View> {
    let mut view = View {
        left: Vec::new(),
        right: Vec::new(),
        grid: Vec::new(),
        pairs: Vec::new(),
        rows: Vec::new(),
        cols: Vec::new(),
    };
    for c in &v.corners {
        if let (Some(l), Some(r)) = (
            base.undistort(Side::Left, c.left.x, c.left.y),
            base.undistort(Side::Right, c.right.x, c.right.y),
        ) {
            view.left.push(l);
            view.right.push(r);
            view.grid.push((c.row, c.col));
        }
    }
    let n = view.grid.len();
    for a in 0..n {
        for b in a + 1..n {
            let (ra, ca) = view.grid[a];
            let (rb, cb) = view.grid[b];
            let d =
                square * ((ra as f64 - rb as f64).powi(2) + (ca as f64 - cb as f64).powi(2)).sqrt();
            view.pairs.push((a, b, d));
        }
    }
    let ends = |key: &dyn Fn(usize) -> (u32, u32)| {
        let mut m: BTreeMap<u32, (usize, u32, usize, u32)> = BTreeMap::new();
        for i in 0..n {
            let (line, pos) = key(i);
            let e = m.entry(line).or_insert((i, pos, i, pos));
            if pos < e.1 {
                (e.0, e.1) = (i, pos);
            }
            if pos > e.3 {
                (e.2, e.3) = (i, pos);
            }
        }
        m.values()
            .filter(|e| e.3 > e.1)
            .map(|e| (e.0, e.2))
            .collect::<Vec<_>>()
    };
    view.rows = ends(&|i| view.grid[i]);
    view.cols = ends(&|i| (view.grid[i].1, view.grid[i].0));
    (!view.rows.is_empty() && !view.cols.is_empty()).then_some(view)
}

/// Reconstructed corners of a view, or None if any ray fails.
fn corners(m: &StereoModel, v: &View) -> Option<Vec<Vec3>> {
    (0..v.left.len())
        .map(|i| {
            m.reconstruct_undistorted(v.left[i], v.right[i])
                .map(|s| s.point)
        })
        .collect()
}

/// Signed distance errors (for F1) and row/column cosines (for F2) of all views, and with a
/// contact plane `(normal, offset)` each corner's signed distance from it.
fn terms(
    m: &StereoModel,
    views: &[View],
    plane: Option<(Vec3, f64)>,
    f1: &mut Vec<f64>,
    f2: &mut Vec<f64>,
    f3: &mut Vec<f64>,
) -> bool {
    f1.clear();
    f2.clear();
    f3.clear();
    for v in views {
        let Some(p) = corners(m, v) else {
            return false;
        };
        if let Some((n, d)) = plane {
            f3.extend(p.iter().map(|q| n.dot(q) - d));
        }
        f1.extend(v.pairs.iter().map(|&(a, b, d)| (p[a] - p[b]).norm() - d));
        for &(r0, r1) in &v.rows {
            let rv = (p[r1] - p[r0]).normalize();
            for &(c0, c1) in &v.cols {
                f2.push(rv.dot(&(p[c1] - p[c0]).normalize()));
            }
        }
    }
    true
}

/// Reprojection residuals (px) of the rest markers' predicted positions, and the mean 3D
/// distance (mm) between reconstructed and predicted markers.
fn marker_terms(
    m: &StereoModel,
    pose: &Iso3,
    rest: &[RestMarker],
    px: &mut Vec<f64>,
) -> Option<f64> {
    px.clear();
    if rest.is_empty() {
        return Some(0.0);
    }
    let mut dist = 0.0;
    for r in rest {
        let q = pose.transform_point(&r.layout.into()).coords;
        for (side, obs) in [(Side::Left, r.left), (Side::Right, r.right)] {
            match m.project_normalised(side, &q) {
                Some(n) => {
                    let p = m.camera(side).distort(n);
                    px.push(p.x - obs.x);
                    px.push(p.y - obs.y);
                }
                None => px.extend([MISS_PX, MISS_PX]),
            }
        }
        dist += m
            .reconstruct(&[r.left.x, r.left.y, r.right.x, r.right.y])
            .map_or(MISS_PX, |s| (s.point - q).norm());
    }
    Some(dist / rest.len() as f64)
}

/// The rest layout's pose in {C_L} at values `v`: {S}'s pose times the layout's placement, taken
/// from `v` or, with `fit` (the global search, which does not search the placement), fitted in
/// closed form to the markers reconstructed through `m`.
fn layout_pose_at(
    cfg: &SensorConfig,
    v: &crate::sensor::Values,
    m: &StereoModel,
    rest: &[RestMarker],
    fit: bool,
) -> Option<Iso3> {
    let s_pose = cfg.design.s_pose(v).ok()?;
    if !fit || !cfg.layout_free || rest.is_empty() {
        return Some(s_pose * super::mbsc::layout_pose(v));
    }
    let (q, p): (Vec<Vec3>, Vec<Vec3>) = rest
        .iter()
        .filter_map(|r| {
            m.reconstruct(&[r.left.x, r.left.y, r.right.x, r.right.y])
                .map(|s| (r.layout, s.point))
        })
        .unzip();
    let placement = super::mbsc::fit_placement(cfg, &s_pose, &q, &p);
    let mut pv = crate::sensor::Values::default();
    for (n, x) in super::mbsc::nuisance_parameters(cfg).iter().zip(placement) {
        pv.set(&n.name, x);
    }
    Some(s_pose * super::mbsc::layout_pose(&pv))
}

fn mean_abs(v: &[f64]) -> f64 {
    v.iter().map(|x| x.abs()).sum::<f64>() / v.len().max(1) as f64
}

/// Runs UMMR on board views.
pub fn calibrate(
    cfg: &SensorConfig,
    views: &[BoardView],
    square: f64,
    weights: Weights,
    opts: &UmmrOptions,
    progress: impl FnMut(usize, f64),
) -> Result<Outcome, UmmrError> {
    calibrate_joint(cfg, views, square, weights, &[], opts, progress)
}

/// A rest marker's pixels and its layout position in {S}, for the joint calibration.
struct RestMarker {
    left: Vec2,
    right: Vec2,
    layout: Vec3,
}

/// Floor of the pixel noise that weighs the markers' reprojection residuals.
const MIN_NOISE_PX: f64 = 0.002;
/// Residual (px) for a marker a candidate geometry cannot project.
const MISS_PX: f64 = 10.0;

/// UMMR together with rest markers (our MBSC's reprojection of the known layout through the
/// candidate stack): the boards measure shape in the gel, the markers absolute positions. With
/// no markers this is plain UMMR.
pub fn calibrate_joint(
    cfg: &SensorConfig,
    views: &[BoardView],
    square: f64,
    weights: Weights,
    markers: &[super::mbsc::Observation],
    opts: &UmmrOptions,
    mut progress: impl FnMut(usize, f64),
) -> Result<Outcome, UmmrError> {
    let start = Instant::now();
    let layout = cfg.reference_positions();
    let rest: Vec<RestMarker> = markers
        .iter()
        .filter_map(|o| {
            Some(RestMarker {
                left: o.left,
                right: o.right,
                layout: *layout.get(&o.id)?,
            })
        })
        .collect();
    // The global search runs over the design's parameters (the layout's placement, where free,
    // fitted for each candidate); the polish and the bundle adjustment free the placement too.
    let design_params = cfg.parameterisation.clone();
    if design_params.is_empty() {
        return Err(UmmrError::NoParameters);
    }
    let mut params = design_params.clone();
    if !rest.is_empty() {
        params.params.extend(super::mbsc::nuisance_parameters(cfg));
    }
    let base = cfg.model();
    let input_views = views;
    let views: Vec<View> = views
        .iter()
        .filter_map(|v| prepare(&base, v, square))
        .collect();
    if views.is_empty() {
        return Err(UmmrError::NoViews);
    }
    let (lo, hi) = (params.lower(), params.upper());
    let (de_lo, de_hi) = (design_params.lower(), design_params.upper());
    if opts.board_on_contact
        && cfg
            .contact_at(&cfg.values)
            .ok()
            .and_then(|s| s.as_plane())
            .is_none()
    {
        return Err(UmmrError::ContactNotPlane);
    }
    // The model, its values and, for boards on the contact, the contact plane at a parameter
    // vector.
    type At = (StereoModel, crate::sensor::Values, Option<(Vec3, f64)>);
    let model_with = |params: &Parameterisation, x: &[f64]| -> Option<At> {
        let v = params.apply(&cfg.values, x);
        let plane = if opts.board_on_contact {
            Some(cfg.contact_at(&v).ok()?.as_plane()?)
        } else {
            None
        };
        Some((base.with_stack(cfg.design.stack(&v).ok()?), v, plane))
    };
    let model_at = |x: &[f64]| model_with(&params, x);
    // Mean |F1|, |F2|, plane distance and marker distance at design parameters `x` (the global
    // search's objective; the placement fitted).
    let raw4_with = |p: &Parameterisation, x: &[f64], fit: bool| -> Option<[f64; 4]> {
        let (m, v, plane) = model_with(p, x)?;
        let (mut a, mut b, mut c, mut d) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        if !terms(&m, &views, plane, &mut a, &mut b, &mut c) {
            return None;
        }
        let pose = layout_pose_at(cfg, &v, &m, &rest, fit)?;
        let md = marker_terms(&m, &pose, &rest, &mut d)?;
        Some([mean_abs(&a), mean_abs(&b), mean_abs(&c), md])
    };
    let raw4 = |x: &[f64]| raw4_with(&design_params, x, true);

    // Min-max normalisation over the box, from a Latin hypercube sample of it.
    let mut rng = crate::geometry::Rng::new(opts.de.seed ^ 0x5EED);
    let k = opts.normalisation_samples.max(4);
    let dim = de_lo.len();
    let mut perms: Vec<Vec<usize>> = Vec::new();
    for _ in 0..dim {
        let mut p: Vec<usize> = (0..k).collect();
        for i in (1..k).rev() {
            p.swap(i, rng.below(i + 1));
        }
        perms.push(p);
    }
    let samples: Vec<Vec<f64>> = (0..k)
        .map(|i| {
            (0..dim)
                .map(|d| {
                    de_lo[d]
                        + (perms[d][i] as f64 + rng.uniform()) / k as f64 * (de_hi[d] - de_lo[d])
                })
                .collect()
        })
        .collect();
    use rayon::prelude::*;
    let sampled: Vec<[f64; 4]> = samples.par_iter().filter_map(|x| raw4(x)).collect();
    // The optimum lies below any sample; normalise from zero, scale by the sampled spread.
    let span: Vec<f64> = (0..4)
        .map(|t| {
            let lo = sampled.iter().map(|s| s[t]).fold(f64::INFINITY, f64::min);
            let hi = sampled
                .iter()
                .map(|s| s[t])
                .fold(f64::NEG_INFINITY, f64::max);
            (hi - 0.0f64.min(lo)).max(1e-12)
        })
        .collect();
    // The plane and marker terms, where used, weigh as much as the two shape terms together.
    let w = [
        weights.distances,
        weights.perpendicularity,
        if opts.board_on_contact { 1.0 } else { 0.0 },
        if rest.is_empty() { 0.0 } else { 1.0 },
    ];
    let objective = |x: &[f64]| -> f64 {
        match raw4(x) {
            Some(f) => (0..4).map(|t| w[t] * f[t] / span[t]).sum(),
            None => f64::INFINITY,
        }
    };
    let de = evolution::minimise(objective, &de_lo, &de_hi, &opts.de, &mut progress);
    // The polish starts from the search's answer with the placement it fitted.
    let de_start: Vec<f64> = {
        let placement = model_with(&design_params, &de.x).and_then(|(m, v, _)| {
            let s_pose = cfg.design.s_pose(&v).ok()?;
            let pose = layout_pose_at(cfg, &v, &m, &rest, true)?;
            // The placement as values: the fitted pose relative to {S}'s.
            Some(s_pose.inverse() * pose)
        });
        let nuisance = &params.params[design_params.len()..];
        let mut x = de.x.clone();
        for p in nuisance {
            let value = match (placement, p.name.as_str()) {
                (Some(t), "layout_tx") => t.translation.x,
                (Some(t), "layout_ty") => t.translation.y,
                (Some(t), n) => {
                    let (rx, ry, rz) = t.rotation.euler_angles();
                    match n {
                        "layout_rx" => rx,
                        "layout_ry" => ry,
                        _ => rz,
                    }
                }
                (None, _) => 0.0,
            };
            x.push(value.clamp(p.lower, p.upper));
        }
        x
    };

    // Smooth least-squares form: each term in units of its own noise, estimated from the spread
    // of its residuals, keeping the design's relative weights. The spread at the global search's
    // answer still holds model error, which would weigh the precise terms (marker pixels) far too
    // lightly; so the noise is estimated again at the polished point and the polish repeated.
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let sigmas_at = |x: &[f64]| match model_at(x) {
        Some((m, v, plane)) => {
            let (mut a, mut b, mut c, mut d) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            terms(&m, &views, plane, &mut a, &mut b, &mut c);
            if let Some(pose) = layout_pose_at(cfg, &v, &m, &rest, false) {
                marker_terms(&m, &pose, &rest, &mut d);
            }
            // The plane distances' spread about their mean: a rigid offset is what the polish
            // is to remove, not noise.
            let mc = c.iter().sum::<f64>() / c.len().max(1) as f64;
            let spread: Vec<f64> = c.iter().map(|v| v - mc).collect();
            [
                rms(&a).max(1e-9),
                rms(&b).max(1e-12),
                rms(&spread).max(1e-9),
                rms(&d).max(MIN_NOISE_PX),
            ]
        }
        None => [span[0], span[1], span[2], 1.0],
    };
    let residuals_of = |x: &[f64], out: &mut Vec<f64>, sigma: &[f64; 4]| -> bool {
        out.clear();
        let Some((m, v, plane)) = model_at(x) else {
            return false;
        };
        let (mut a, mut b, mut c, mut d) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        if !terms(&m, &views, plane, &mut a, &mut b, &mut c) {
            return false;
        }
        let Some(pose) = layout_pose_at(cfg, &v, &m, &rest, false) else {
            return false;
        };
        if marker_terms(&m, &pose, &rest, &mut d).is_none() {
            return false;
        }
        let wa = weights.distances.sqrt() / sigma[0];
        let wb = weights.perpendicularity.sqrt() / sigma[1];
        // Plane distances and marker pixels are direct measurements, each in units of its noise.
        out.extend(a.iter().map(|v| v * wa));
        out.extend(b.iter().map(|v| v * wb));
        out.extend(c.iter().map(|v| v / sigma[2]));
        out.extend(d.iter().map(|v| v / sigma[3]));
        true
    };
    let rounds = if rest.is_empty() && !opts.board_on_contact {
        1
    } else {
        2
    };
    let mut start_x = de_start.clone();
    let mut lm = None;
    for _ in 0..rounds {
        let sigma = sigmas_at(&start_x);
        let r = solve::minimise(
            &Bounded::new(|x, o| residuals_of(x, o, &sigma), &lo, &hi),
            &start_x,
            &opts.lm,
        );
        if r.cost.is_finite() {
            start_x = r.x.clone();
        }
        lm = Some(r);
    }
    let lm = lm.expect("at least one polish");
    // The polish minimises the squared form, the statistically right one for Gaussian corner
    // noise; the mean-absolute F only guides the global search.
    let x = if lm.cost.is_finite() {
        lm.x.clone()
    } else {
        de_start.clone()
    };
    // With rest markers, the bundle adjustment of boards and markers is the efficient estimate
    // from the same data (see `bundle`); the squared UMMR terms above only start it. It frees
    // every board's pose, so boards held to the contact plane keep the terms' answer.
    let nd = cfg.parameterisation.len();
    let (mut x, mut std, mut bundle_terms) = (x, lm.std, None);
    // What the boards determine by themselves (with rest markers: the bundle's boards-only
    // information), for `board_determinacy`.
    let mut boards_alone: Vec<(String, f64)> = Vec::new();
    // The corners' noise floor and bias factor of whichever bundle adjustment ran.
    let mut corner_bias: Option<(Option<f64>, f64)> = None;
    let mut covariance = lm.covariance.block(nd);
    if !rest.is_empty() && opts.bundle && !opts.board_on_contact {
        let bopts = BundleOptions {
            marker_noise_floor_px: opts.marker_noise_floor_px,
            ..BundleOptions::default()
        };
        match bundle::BundleAdjustment::new(cfg, input_views, square, markers)
            .and_then(|p| p.solve(&x, &bopts))
        {
            Ok(s) => {
                bundle_terms = Some((s.board_rms_px, s.marker_rms_px));
                corner_bias = Some((s.board_noise_floor_px, s.board_bias_factor));
                for (p, sd) in cfg.parameterisation.params.iter().zip(&s.boards_std) {
                    boards_alone.push((p.name.clone(), *sd));
                }
                boards_alone.push(("max_tilt_deg".into(), s.max_tilt_deg));
                covariance = s.covariance.block(nd);
                (x, std) = (s.x, s.std);
            }
            Err(e) => tracing::warn!("joint calibration: bundle adjustment skipped: {e}"),
        }
    } else if rest.is_empty() && !opts.board_on_contact {
        // Boards alone: the UMMR terms count every corner pair as independent, so their
        // deviations are no measure of what the boards determine; the boards' own bundle
        // adjustment (poses free, from this answer) is. Its answer is not taken (UMMR's is the
        // paper's method), so the deviations reported are UMMR's distance from that efficient
        // answer added to the answer's own: on the independent renderer's boards the terms'
        // deviations were 3-4 times too small (errors of up to 15 of them).
        if let Ok(s) = bundle::BundleAdjustment::new(cfg, input_views, square, &[])
            .and_then(|p| p.solve(&x, &BundleOptions::default()))
        {
            corner_bias = Some((s.board_noise_floor_px, s.board_bias_factor));
            for (p, sd) in cfg.parameterisation.params.iter().zip(&s.std) {
                boards_alone.push((p.name.clone(), *sd));
            }
            boards_alone.push(("max_tilt_deg".into(), s.max_tilt_deg));
            let n = nd.min(x.len()).min(s.x.len());
            let d = nalgebra::DVector::from_fn(n, |k, _| x[k] - s.x[k]);
            covariance = s.covariance.block(n) + &d * d.transpose();
            std = (0..n).map(|k| covariance[(k, k)].sqrt()).collect();
        }
    }
    let values = params.apply(&cfg.values, &x);
    let mut residuals = BTreeMap::new();
    residuals.insert("objective".into(), objective(&x[..design_params.len()]));
    for (k, v) in &boards_alone {
        let key = if k == "max_tilt_deg" {
            "boards_max_tilt_deg".to_string()
        } else {
            format!("{BOARDS_ALONE_PREFIX}{k}")
        };
        // An open direction is written as a huge deviation: JSON has no infinity.
        residuals.insert(key, v.min(1e9));
    }
    if let Some((floor, factor)) = corner_bias {
        if let Some(f) = floor {
            residuals.insert("board_noise_floor_px".into(), f);
        }
        residuals.insert("board_bias_factor".into(), factor);
    }
    if let Some((b, m)) = bundle_terms {
        residuals.insert("board_reprojection_rms_px".into(), b);
        residuals.insert("marker_reprojection_rms_px".into(), m);
    }
    if let Some(f) = raw4_with(&params, &x, false) {
        residuals.insert("f1_mean_distance_error_mm".into(), f[0]);
        residuals.insert("f2_mean_abs_cosine".into(), f[1]);
        if opts.board_on_contact {
            residuals.insert("contact_plane_mean_distance_mm".into(), f[2]);
        }
        if !rest.is_empty() {
            residuals.insert("marker_distance_mm".into(), f[3]);
        }
    }
    Ok(Outcome {
        method: if rest.is_empty() {
            weights.method()
        } else {
            "ummr+mbsc"
        },
        values,
        parameterisation: params,
        x,
        std,
        covariance,
        alternatives: Vec::new(),
        residuals,
        markers_used: views.iter().map(|v| v.grid.len()).sum::<usize>() + rest.len(),
        generations: de.generations,
        evaluations: de.evaluations + lm.evaluations + k,
        seconds: start.elapsed().as_secs_f64(),
    })
}
