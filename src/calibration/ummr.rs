//! UMMR: refractive calibration from checkerboards pressed onto the gel (MODEL.md 3.2).
//!
//! F1 compares reconstructed corner distances with the board's, F2 asks rows and columns to be
//! perpendicular; each is min-max normalised over the parameter box (estimated from a Latin
//! hypercube sample of it) and weighted per design. All board poses are used together. A
//! differential evolution finds the basin; Levenberg-Marquardt on the squared terms polishes it and
//! gives the uncertainties.

use super::evolution::{self, DeOptions};
use super::mbsc::Outcome;
use super::polish::{self, LmOptions};
use crate::config::SensorConfig;
use crate::geometry::{Side, StereoModel, Vec2, Vec3};
use std::collections::BTreeMap;
use std::time::Instant;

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
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum UmmrError {
    #[error("no usable board view (each needs at least 2 rows and 2 columns of corners)")]
    NoViews,
    #[error("the configuration has no free calibration parameters ([calibration] bounds)")]
    NoParameters,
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

/// Signed distance errors (for F1) and row/column cosines (for F2) of all views.
fn terms(m: &StereoModel, views: &[View], f1: &mut Vec<f64>, f2: &mut Vec<f64>) -> bool {
    f1.clear();
    f2.clear();
    for v in views {
        let Some(p) = corners(m, v) else {
            return false;
        };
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
    mut progress: impl FnMut(usize, f64),
) -> Result<Outcome, UmmrError> {
    let start = Instant::now();
    let params = cfg.parameterisation.clone();
    if params.is_empty() {
        return Err(UmmrError::NoParameters);
    }
    let base = cfg.model();
    let views: Vec<View> = views
        .iter()
        .filter_map(|v| prepare(&base, v, square))
        .collect();
    if views.is_empty() {
        return Err(UmmrError::NoViews);
    }
    let (lo, hi) = (params.lower(), params.upper());
    let model_at = |x: &[f64]| -> Option<StereoModel> {
        let v = params.apply(&cfg.values, x);
        Some(base.with_stack(cfg.design.stack(&v).ok()?))
    };
    let raw = |x: &[f64]| -> Option<(f64, f64)> {
        let m = model_at(x)?;
        let (mut a, mut b) = (Vec::new(), Vec::new());
        terms(&m, &views, &mut a, &mut b).then(|| (mean_abs(&a), mean_abs(&b)))
    };

    // Min-max normalisation over the box, from a Latin hypercube sample of it.
    let mut rng = crate::geometry::Rng::new(opts.de.seed ^ 0x5EED);
    let k = opts.normalisation_samples.max(4);
    let dim = lo.len();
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
                .map(|d| lo[d] + (perms[d][i] as f64 + rng.uniform()) / k as f64 * (hi[d] - lo[d]))
                .collect()
        })
        .collect();
    use rayon::prelude::*;
    let sampled: Vec<(f64, f64)> = samples.par_iter().filter_map(|x| raw(x)).collect();
    let range = |f: &dyn Fn(&(f64, f64)) -> f64| {
        let lo = sampled.iter().map(f).fold(f64::INFINITY, f64::min);
        let hi = sampled.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
        // The optimum lies below any sample; normalise from zero, scale by the sampled spread.
        (0.0f64.min(lo), (hi - 0.0f64.min(lo)).max(1e-12))
    };
    let (f1_min, f1_span) = range(&|s| s.0);
    let (f2_min, f2_span) = range(&|s| s.1);
    let objective = |x: &[f64]| -> f64 {
        match raw(x) {
            Some((f1, f2)) => {
                weights.distances * (f1 - f1_min) / f1_span
                    + weights.perpendicularity * (f2 - f2_min) / f2_span
            }
            None => f64::INFINITY,
        }
    };
    let de = evolution::minimise(objective, &lo, &hi, &opts.de, &mut progress);

    // Smooth least-squares form: each term in units of its own noise (estimated from the spread
    // of its residuals at the global search's answer), keeping the design's relative weights.
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let (sigma1, sigma2) = match model_at(&de.x) {
        Some(m) => {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            terms(&m, &views, &mut a, &mut b);
            (rms(&a).max(1e-9), rms(&b).max(1e-12))
        }
        None => (f1_span, f2_span),
    };
    let residuals_of = |x: &[f64], out: &mut Vec<f64>| -> bool {
        out.clear();
        let Some(m) = model_at(x) else { return false };
        let (mut a, mut b) = (Vec::new(), Vec::new());
        if !terms(&m, &views, &mut a, &mut b) {
            return false;
        }
        let wa = weights.distances.sqrt() / sigma1;
        let wb = weights.perpendicularity.sqrt() / sigma2;
        out.extend(a.iter().map(|v| v * wa));
        out.extend(b.iter().map(|v| v * wb));
        true
    };
    let lm = polish::minimise(residuals_of, &de.x, &lo, &hi, &opts.lm);
    // The polish minimises the squared form, the statistically right one for Gaussian corner
    // noise; the mean-absolute F only guides the global search.
    let x = if lm.cost.is_finite() {
        lm.x.clone()
    } else {
        de.x.clone()
    };
    let values = params.apply(&cfg.values, &x);
    let mut residuals = BTreeMap::new();
    residuals.insert("objective".into(), objective(&x));
    if let Some((f1, f2)) = raw(&x) {
        residuals.insert("f1_mean_distance_error_mm".into(), f1);
        residuals.insert("f2_mean_abs_cosine".into(), f2);
    }
    Ok(Outcome {
        method: weights.method(),
        values,
        parameterisation: params,
        x,
        std: lm.std,
        residuals,
        markers_used: views.iter().map(|v| v.grid.len()).sum(),
        generations: de.generations,
        evaluations: de.evaluations + lm.evaluations + k,
        seconds: start.elapsed().as_secs_f64(),
    })
}
