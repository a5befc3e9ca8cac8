//! Marker-based self-calibration: the refractive parameters from one rest frame of the markers,
//! whose layout on the contact surface is known by design.
//!
//! Two methods:
//! - [`Method::Paper`]: the paper's MBSC (MODEL.md 3.3): voxel-downsample to S key markers and match
//!   the reconstructed pairwise distances to the layout's. Distances are blind to a rigid shift in
//!   depth, which is what a wrong gel index does behind a flat plate, so it fails on flat designs.
//! - [`Method::Absolute`]: ours. The design also says where the marker layer is relative to the
//!   refracting surfaces (plate and gel thickness), so the model predicts every marker's absolute
//!   position; we match reconstructed to predicted positions (global search), then minimise the
//!   reprojection error of the predicted markers in both images (a bundle adjustment, the
//!   statistically right cost for pixel noise), which also gives per-parameter uncertainties. The
//!   layout's placement where the configuration leaves it free (`[calibration] layout_placement`:
//!   by default the in-plane shift and turn of a flat gel's pattern, which no ray sees) is
//!   estimated alongside as nuisance parameters: in closed form for each candidate of the global
//!   search, with the rest in the polish.

use super::evolution::{self, DeOptions};
use super::polish;
use super::solve::{self, Bounded, LmOptions, LmResult};
use super::Cancel;
use crate::config::SensorConfig;
use crate::geometry::deviation::{basis, TERMS};
use crate::geometry::math::{Iso3, Rot3};
use crate::geometry::{Side, StereoModel, Vec2, Vec3};
use crate::sensor::design::{contact_value_name, FrameKind, DEVIATION_PREFIX};
use crate::sensor::params::{Parameter, Parameterisation};
use crate::sensor::shape::ShapeSpec;
use crate::sensor::Values;
use nalgebra::{DMatrix, DVector};
use std::collections::BTreeMap;
use std::time::Instant;

pub use crate::track::frontend::Observation;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Method {
    Paper,
    /// Ours, the default.
    #[default]
    Absolute,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Paper => "mbsc-paper",
            Method::Absolute => "mbsc",
        }
    }
}

#[derive(Clone, Debug)]
pub struct MbscOptions {
    /// Key markers for the paper's method and for our global stage.
    pub key_markers: usize,
    pub de: DeOptions,
    pub lm: LmOptions,
    /// Weak prior towards the nominal values (ours only; on by default: the answer is then the
    /// maximum a posteriori estimate, which a direction the markers cannot see leaves at the
    /// design's value instead of running into a bound).
    pub prior: bool,
    /// Look for other minima along the weak direction and report them (ours only).
    pub ambiguity_search: bool,
    /// The prior's standard deviation as a fraction of each parameter's bound interval.
    pub prior_width: f64,
    /// A calibration to refine rather than replace (ours only): see [`Anchor`].
    pub anchor: Option<Anchor>,
    /// The residual a perfect model would leave (px: one frame's detection noise over the square
    /// root of the frames averaged, [`crate::track::RestMarkers`]), where known. Residuals above
    /// it are detection bias and model error, which are not independent from marker to marker:
    /// the covariance then counts that excess as correlated over [`BIAS_NEIGHBOURS`] markers.
    pub noise_floor_px: Option<f64>,
    /// Ends the calibration early with [`MbscError::Cancelled`] (the daemon's shutdown); set
    /// with [`MbscOptions::with_cancel`], which hands it to the global search and the polishes.
    pub cancel: Cancel,
}

impl MbscOptions {
    /// These options, cancelled by `cancel` at every stage.
    pub fn with_cancel(mut self, cancel: &Cancel) -> Self {
        self.cancel = cancel.clone();
        self.de.cancel = cancel.clone();
        self.lm.cancel = cancel.clone();
        self
    }

    fn cancelled(&self) -> bool {
        self.cancel.is_cancelled() || self.de.cancel.is_cancelled() || self.lm.cancel.is_cancelled()
    }
}

/// Markers over which the residuals' excess over the noise floor (detection bias, model error)
/// is taken as correlated: neighbouring markers are seen at nearly the same angle through the
/// same surfaces, so their biases are alike, and a parameter that moves them together absorbs
/// the bias as if it were one marker's error repeated. Counting the excess as independent left
/// BioTip's shell offset at 6 reported deviations from the truth on the independent renderer's
/// images; correlated over six neighbours, every parameter of the four designs is within 3
/// (BENCHMARKS.md, "Independent renderer"). The correlation that matters is the part of the bias
/// the parameters absorb, which the residuals no longer show: their measured neighbour
/// correlation there is 0.01, so it cannot stand in for this.
pub const BIAS_NEIGHBOURS: f64 = 6.0;

/// The factor on a least-squares covariance (whose noise variance is the residuals' `rms^2`) that
/// counts the excess over the noise floor `floor` as correlated over [`BIAS_NEIGHBOURS`]
/// markers: `(floor^2 + k (rms^2 - floor^2)) / rms^2`, 1 where the residuals are at the floor.
pub fn bias_factor(rms_px: f64, floor_px: Option<f64>) -> f64 {
    match floor_px {
        Some(f) if f.is_finite() && f > 0.0 && rms_px.is_finite() && rms_px > f => {
            let excess = rms_px * rms_px - f * f;
            (f * f + BIAS_NEIGHBOURS * excess) / (rms_px * rms_px)
        }
        _ => 1.0,
    }
}

/// An earlier calibration of the same sensor as a Gaussian prior on the design parameters: its
/// values and standard deviations, in the configuration's parameterisation order (a parameter with
/// no finite deviation is left free). Behind a flat plate the rest markers of a few frames barely
/// see the plate's distance against its index (the Cramer-Rao bound of 16 frames is several times
/// the oracle's error); a calibration from pressed boards and many rest frames pins it. Anchored,
/// the self-calibration keeps that knowledge and still follows what the markers do see (a drift of
/// the gel's index, a plate that moved).
#[derive(Clone, Debug, PartialEq)]
pub struct Anchor {
    pub x: Vec<f64>,
    pub std: Vec<f64>,
    /// Whitens the anchored parameters' deviation (those of finite `std`, in order): `whiten`
    /// times `x` minus the anchor, over them, has unit covariance. It is built from the file's
    /// covariance where it has one (`whitening`): a reference knows two indices that
    /// trade along a valley only in their difference (correlation -0.98 on BioTip), and a prior
    /// of its marginal deviations alone would claim it knew each one.
    pub whiten: DMatrix<f64>,
    /// The reference was calibrated from rest markers too (MBSC, or boards with markers): the
    /// same sensor's markers, whose detection bias is the same in every recording of it, then
    /// count twice, and the deviations fuse the two by covariance intersection.
    pub shares_markers: bool,
}

impl Anchor {
    /// Reads a calibration file of `cfg`'s sensor as an anchor: the file and its anchor, or what
    /// is wrong with it (naming the file).
    pub fn read(
        cfg: &SensorConfig,
        path: &std::path::Path,
    ) -> Result<(super::CalibrationFile, Self), AnchorError> {
        let f = super::CalibrationFile::read_checked(path, cfg)?.0;
        let a = Self::from_file(cfg, &f).map_err(|source| AnchorError::Unusable {
            path: path.to_path_buf(),
            source,
        })?;
        Ok((f, a))
    }

    /// How many parameters the anchor holds (those with a finite deviation).
    pub fn anchored(&self) -> usize {
        self.indices().len()
    }

    /// The anchored parameters' indices, in order (the rows of `whiten`).
    pub fn indices(&self) -> Vec<usize> {
        anchored_indices(&self.std)
    }

    /// The anchor's information matrix over all of `n` parameters (zero outside the anchored
    /// ones), in units of 1 / value^2.
    pub fn information(&self, n: usize) -> DMatrix<f64> {
        let idx = self.indices();
        let h = self.whiten.transpose() * &self.whiten;
        let mut out = DMatrix::zeros(n, n);
        for (i, &a) in idx.iter().enumerate() {
            for (j, &b) in idx.iter().enumerate() {
                if a < n && b < n {
                    out[(a, b)] = h[(i, j)];
                }
            }
        }
        out
    }

    /// The anchor of a calibration file for `cfg`: each parameter by name, deviations inflated to
    /// at least `ANCHOR_MIN_FRACTION` of its bound interval (the file's deviations are for the
    /// noise of its data, not for the sensor changing since).
    pub fn from_file(
        cfg: &SensorConfig,
        f: &super::CalibrationFile,
    ) -> Result<Self, UnusableAnchor> {
        let mut x = Vec::new();
        let mut std = Vec::new();
        for p in &cfg.parameterisation.params {
            let e = f.parameters.iter().find(|e| e.name == p.name);
            let value = e
                .map(|e| e.value)
                .or_else(|| f.values.get(&p.name).ok())
                .ok_or_else(|| UnusableAnchor::NoValue(p.name.clone()))?;
            let floor = ANCHOR_MIN_FRACTION * (p.upper - p.lower);
            if !(p.lower..=p.upper).contains(&value) {
                return Err(UnusableAnchor::OutOfBounds {
                    name: p.name.clone(),
                    value,
                    lower: p.lower,
                    upper: p.upper,
                });
            }
            x.push(value);
            std.push(
                e.and_then(|e| e.std)
                    .filter(|s| s.is_finite())
                    .map_or(f64::INFINITY, |s| s.max(floor)),
            );
        }
        let whiten = whitening(cfg, f, &std, &anchored_indices(&std));
        let shares_markers = f.method.contains("mbsc");
        let a = Self {
            x,
            std,
            whiten,
            shares_markers,
        };
        if a.anchored() == 0 {
            return Err(UnusableAnchor::NoDeviation);
        }
        Ok(a)
    }
}

/// Why a calibration file cannot be read as an anchor.
#[derive(Debug, thiserror::Error)]
pub enum AnchorError {
    #[error(transparent)]
    Read(#[from] super::CalibrationFileError),
    #[error("{}: {source}", path.display())]
    Unusable {
        path: std::path::PathBuf,
        #[source]
        source: UnusableAnchor,
    },
}

/// Why a calibration file of the sensor gives no anchor.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum UnusableAnchor {
    #[error("it has no value for the parameter `{0}`")]
    NoValue(String),
    #[error("its `{name}` = {value} is outside the configuration's bounds [{lower}, {upper}]")]
    OutOfBounds {
        name: String,
        value: f64,
        lower: f64,
        upper: f64,
    },
    #[error("it reports no standard deviation for any parameter")]
    NoDeviation,
}

/// The anchored parameters of deviations `std`: those with a finite one, in order.
fn anchored_indices(std: &[f64]) -> Vec<usize> {
    (0..std.len()).filter(|&k| std[k].is_finite()).collect()
}

/// The whitening of an anchor's deviations `std` (the anchored ones, finite): where the file has
/// a covariance of every anchored parameter, that covariance plus each parameter's floor
/// ([`ANCHOR_MIN_FRACTION`] of its bound interval) squared, independently: the sensor may have
/// changed since in any direction (a temperature moves both indices the same way, across the
/// valley along which they trade), so the floor is not correlated as the reference's noise is.
/// Else, or where that is not positive definite, the diagonal of `std`. `idx`: the anchored
/// parameters ([`anchored_indices`] of `std`).
fn whitening(
    cfg: &SensorConfig,
    f: &super::CalibrationFile,
    std: &[f64],
    idx: &[usize],
) -> DMatrix<f64> {
    let q = idx.len();
    let diagonal = DMatrix::from_fn(q, q, |i, j| if i == j { 1.0 / std[idx[i]] } else { 0.0 });
    let nc = f.covariance.len();
    let pos: Option<Vec<usize>> = idx
        .iter()
        .map(|&k| {
            let name = &cfg.parameterisation.params[k].name;
            f.parameters
                .iter()
                .position(|e| &e.name == name)
                .filter(|&p| p < nc && f.covariance[p].len() == nc)
        })
        .collect();
    let Some(pos) = pos else {
        return diagonal;
    };
    let c = DMatrix::from_fn(q, q, |i, j| {
        let v = f.covariance[pos[i]][pos[j]];
        if i == j {
            let p = &cfg.parameterisation.params[idx[i]];
            v + (ANCHOR_MIN_FRACTION * (p.upper - p.lower)).powi(2)
        } else {
            v
        }
    });
    if c.iter().any(|v| !v.is_finite()) {
        return diagonal;
    }
    match c.cholesky() {
        // c = L L^T, so L^-1 (x - anchor) has unit covariance.
        Some(l) => l
            .l()
            .try_inverse()
            .filter(|w| w.iter().all(|v| v.is_finite()))
            .unwrap_or(diagonal),
        None => diagonal,
    }
}

/// Floor of an anchor's deviation, as a fraction of the parameter's bound interval: 1e-3 is 0.0004
/// of an index and 0.006 mm of a plate distance, below what moves the MEDE by a few percent.
pub const ANCHOR_MIN_FRACTION: f64 = 1e-3;

impl Default for MbscOptions {
    fn default() -> Self {
        Self {
            key_markers: 60,
            de: DeOptions {
                pop_per_dim: 10,
                max_generations: 200,
                tol: 1e-4,
                ..Default::default()
            },
            lm: LmOptions::default(),
            prior: true,
            ambiguity_search: true,
            prior_width: PRIOR_WIDTH,
            anchor: None,
            noise_floor_px: None,
            cancel: Cancel::default(),
        }
    }
}

/// A calibration result.
#[derive(Clone, Debug)]
pub struct Outcome {
    pub method: &'static str,
    /// All geometry values at the calibrated point.
    pub values: Values,
    /// The free parameters (design ones first, then any nuisance ones), values and deviations.
    pub parameterisation: Parameterisation,
    pub x: Vec<f64>,
    /// Local standard deviations (the basin of `x`); see also `alternatives`.
    pub std: Vec<f64>,
    /// The covariance of the design's parameters (the first rows of `parameterisation`): the
    /// basin's own, widened by the spread of the `alternatives` weighted by their likelihood, so
    /// that a floor the data cannot rule out counts in the uncertainty. Its diagonal may exceed
    /// `std`'s squares for that reason; rows of undetermined parameters are infinite.
    pub covariance: DMatrix<f64>,
    /// Other solutions that fit the data about as well as `x`, best first: the data cannot choose
    /// between them, whatever the local deviations say.
    pub alternatives: Vec<Alternative>,
    pub residuals: BTreeMap<String, f64>,
    pub markers_used: usize,
    pub generations: usize,
    pub evaluations: usize,
    pub seconds: f64,
}

/// A second minimum of the calibration's cost within [`AMBIGUITY_CHI2`] of the best.
#[derive(Clone, Debug)]
pub struct Alternative {
    pub x: Vec<f64>,
    pub values: Values,
    /// Its own local standard deviations.
    pub std: Vec<f64>,
    /// Its cost above the best, in units of the noise variance (chi-square).
    pub delta_chi2: f64,
}

/// A minimum within this chi-square of the best (three standard deviations for one degree of
/// freedom) fits the data as well.
pub const AMBIGUITY_CHI2: f64 = 9.0;

impl Outcome {
    /// Per parameter, the largest distance from `x` to an alternative solution (0 without any).
    pub fn ambiguity(&self) -> Vec<f64> {
        (0..self.x.len())
            .map(|k| {
                // Alternatives have no shape-deviation terms: those count as 0 away.
                self.alternatives
                    .iter()
                    .map(|a| a.x.get(k).map_or(0.0, |v| (v - self.x[k]).abs()))
                    .fold(0.0, f64::max)
            })
            .collect()
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MbscError {
    #[error("only {found} markers matched to the layout; at least {needed} are needed")]
    TooFewMarkers { found: usize, needed: usize },
    #[error("the configuration has no free calibration parameters ([calibration] bounds)")]
    NoParameters,
    #[error("marker id {0} is not in the configuration's layout")]
    UnknownMarker(u32),
    /// Stopped by [`MbscOptions::cancel`]: there is no result.
    #[error("the calibration was cancelled")]
    Cancelled,
}

/// How far a flat gel's pattern may sit from where the design draws it (mm): a plate tilted by
/// its tolerance (0.05) moves the foot of the camera's perpendicular, which {S} is placed at, by
/// about that much at these distances.
pub const PLACEMENT_SHIFT_MM: f64 = 2.0;
/// How far a pattern may be turned from the design (degrees).
pub const PLACEMENT_TURN_DEG: f64 = 2.0;

/// Nuisance parameters of the layout placement, by frame and contact shape (none unless the
/// configuration's placement is free).
pub(crate) fn nuisance_parameters(cfg: &SensorConfig) -> Vec<Parameter> {
    if !cfg.layout_free {
        return Vec::new();
    }
    let p = |n: &str, lo: f64, hi: f64| Parameter {
        name: n.to_string(),
        lower: lo,
        upper: hi,
        tolerance: None,
    };
    let turn = PLACEMENT_TURN_DEG.to_radians();
    let shift = PLACEMENT_SHIFT_MM;
    match (&cfg.design.frame, &cfg.design.contact) {
        (FrameKind::Plane, _) => vec![
            p("layout_tx", -shift, shift),
            p("layout_ty", -shift, shift),
            p("layout_rz", -turn, turn),
        ],
        (FrameKind::Origin, ShapeSpec::Sphere { .. }) => vec![
            p("layout_rx", -turn, turn),
            p("layout_ry", -turn, turn),
            p("layout_rz", -turn, turn),
        ],
        _ => Vec::new(),
    }
}

/// The centre of a dome-shaped contact surface in {S}, about which its deviation is written.
fn contact_centre(cfg: &SensorConfig) -> Option<Vec3> {
    match &cfg.design.contact {
        ShapeSpec::Sphere { center, .. } | ShapeSpec::Ellipsoid { center, .. } => {
            Some(Vec3::from(*center))
        }
        _ => None,
    }
}

/// The layout's placement in {S} from nuisance values (identity where absent).
pub(crate) fn layout_pose(v: &Values) -> Iso3 {
    crate::sensor::markers::placement(v)
}

/// The placement (values of [`nuisance_parameters`], in order) that best fits the `layout`
/// positions ({S}) to the reconstructed `points` (camera frame) with {S} at `s_pose`, in closed
/// form and clamped to the nuisance bounds: a Procrustes fit in {S}'s plane for a flat design
/// (shift and turn), a rotation about {S}'s origin for a sphere. Empty when the placement is fixed.
pub(crate) fn fit_placement(
    cfg: &SensorConfig,
    s_pose: &Iso3,
    layout: &[Vec3],
    points: &[Vec3],
) -> Vec<f64> {
    let nuisance = nuisance_parameters(cfg);
    if nuisance.is_empty() || layout.is_empty() {
        return nuisance
            .iter()
            .map(|p| 0.0f64.clamp(p.lower, p.upper))
            .collect();
    }
    let ps: Vec<Vec3> = points
        .iter()
        .map(|p| s_pose.inverse_transform_point(&(*p).into()).coords)
        .collect();
    let n = layout.len() as f64;
    let raw = match cfg.design.frame {
        FrameKind::Plane => {
            let qc = layout.iter().sum::<Vec3>() / n;
            let pc = ps.iter().sum::<Vec3>() / n;
            let (mut sxx, mut sxy, mut syx, mut syy) = (0.0, 0.0, 0.0, 0.0);
            for (q, p) in layout.iter().zip(&ps) {
                let (a, b) = (q - qc, p - pc);
                sxx += a.x * b.x;
                sxy += a.x * b.y;
                syx += a.y * b.x;
                syy += a.y * b.y;
            }
            let theta = (sxy - syx).atan2(sxx + syy);
            let (c, s) = (theta.cos(), theta.sin());
            let t = (pc.x - (c * qc.x - s * qc.y), pc.y - (s * qc.x + c * qc.y));
            vec![t.0, t.1, theta]
        }
        FrameKind::Origin => {
            let mut h = nalgebra::Matrix3::zeros();
            for (q, p) in layout.iter().zip(&ps) {
                h += p * q.transpose();
            }
            let svd = h.svd(true, true);
            let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
                return vec![0.0; nuisance.len()];
            };
            let mut d = nalgebra::Matrix3::identity();
            if (u * v_t).determinant() < 0.0 {
                d[(2, 2)] = -1.0;
            }
            let r = Rot3::from_matrix_unchecked(u * d * v_t);
            let (rx, ry, rz) = r.euler_angles();
            vec![rx, ry, rz]
        }
    };
    raw.iter()
        .zip(&nuisance)
        .map(|(x, p)| x.clamp(p.lower, p.upper))
        .collect()
}

/// Picks about `k` markers spread evenly: voxel-downsampling with the voxel size searched so that
/// about `k` voxels are occupied, keeping in each the marker nearest the voxel's mean.
pub fn key_markers(points: &[Vec3], k: usize) -> Vec<usize> {
    if points.len() <= k {
        return (0..points.len()).collect();
    }
    let (mut lo, mut hi): (f64, f64) = (1e-3, 1e3);
    let mut best = Vec::new();
    for _ in 0..40 {
        let size = (lo * hi).sqrt();
        let picked = voxel_pick(points, size);
        if picked.len() > k {
            lo = size;
        } else {
            hi = size;
        }
        if best.is_empty() || picked.len().abs_diff(k) < best.len().abs_diff(k) {
            best = picked;
        }
    }
    best
}

fn voxel_pick(points: &[Vec3], size: f64) -> Vec<usize> {
    let mut cells: BTreeMap<(i64, i64, i64), Vec<usize>> = BTreeMap::new();
    for (i, p) in points.iter().enumerate() {
        let key = (
            (p.x / size).floor() as i64,
            (p.y / size).floor() as i64,
            (p.z / size).floor() as i64,
        );
        cells.entry(key).or_default().push(i);
    }
    cells
        .values()
        .map(|idx| {
            let mean = idx.iter().map(|&i| points[i]).sum::<Vec3>() / idx.len() as f64;
            *idx.iter()
                .min_by(|&&a, &&b| {
                    (points[a] - mean)
                        .norm()
                        .total_cmp(&(points[b] - mean).norm())
                })
                .expect("non-empty cell")
        })
        .collect()
}

/// Observations undistorted once, with their layout positions in {S}.
struct Prepared {
    left: Vec<Vec2>,
    right: Vec<Vec2>,
    raw: Vec<(Vec2, Vec2)>,
    layout: Vec<Vec3>,
}

fn prepare(
    cfg: &SensorConfig,
    base: &StereoModel,
    obs: &[Observation],
) -> Result<Prepared, MbscError> {
    let by_id = cfg.reference_positions();
    let mut p = Prepared {
        left: Vec::new(),
        right: Vec::new(),
        raw: Vec::new(),
        layout: Vec::new(),
    };
    for o in obs {
        let q = *by_id.get(&o.id).ok_or(MbscError::UnknownMarker(o.id))?;
        let (Some(l), Some(r)) = (
            base.undistort(Side::Left, o.left.x, o.left.y),
            base.undistort(Side::Right, o.right.x, o.right.y),
        ) else {
            continue;
        };
        p.left.push(l);
        p.right.push(r);
        p.raw.push((o.left, o.right));
        p.layout.push(q);
    }
    Ok(p)
}

/// Default standard deviation of the weak prior, as a fraction of the bound interval.
pub const PRIOR_WIDTH: f64 = 0.5;

/// The weak prior's standard deviation for a parameter: its stated tolerance, else `width` of
/// its bound interval.
pub fn prior_sigma(p: &Parameter, width: f64) -> f64 {
    p.tolerance.unwrap_or(width * (p.upper - p.lower))
}

/// One parameter's weak prior towards the nominal design, the one construction the polish's
/// residuals and the reported covariance share.
struct Prior {
    /// The configuration's nominal value, else the middle of the bounds.
    nominal: f64,
    /// [`prior_sigma`].
    sigma: f64,
    /// A shape-deviation term, whose prior is weighed by the noise of its own stage.
    deviation: bool,
}

impl Prior {
    fn of(cfg: &SensorConfig, p: &Parameter, width: f64) -> Self {
        Self {
            nominal: cfg.values.get_or(&p.name, 0.5 * (p.lower + p.upper)),
            sigma: prior_sigma(p, width),
            deviation: p.name.starts_with(DEVIATION_PREFIX),
        }
    }

    /// The prior's residual at `x`, weighed by the pixel noise `noise` (px).
    fn residual(&self, x: f64, noise: f64) -> f64 {
        (x - self.nominal) / self.sigma * noise
    }

    /// Its information in units of that residual's: the square of its weight per unit of value.
    fn information(&self, noise: f64) -> f64 {
        (noise / self.sigma).powi(2)
    }
}

/// Floor of the pixel noise estimate that weighs the weak prior against reprojection residuals.
const MIN_NOISE_PX: f64 = 0.002;

/// Penalty (mm) for a marker that a candidate geometry cannot reconstruct, in the global search's
/// 3D distances.
const MISS_PENALTY_MM: f64 = 10.0;
/// Penalty (px, per coordinate) for a marker that a candidate geometry cannot project, in the
/// polish's reprojection residuals: enough to steer the polish away from such geometries. The
/// reported reprojection RMS leaves such markers out and counts them instead.
const MISS_PENALTY_PX: f64 = 10.0;
const MIN_MARKERS: usize = 12;

/// A deviation term whose standard deviation exceeds this fraction of its bound is undetermined:
/// its prior (as wide as the bound) holds it, not the data.
pub const UNDETERMINED_FRACTION: f64 = 0.5;

struct ShellStage {
    params: Parameterisation,
    x: Vec<f64>,
    std: Vec<f64>,
    /// Of the design's parameters (the first `params` rows).
    covariance: DMatrix<f64>,
    /// Deviation terms kept (0 when the criterion rejected them all).
    kept: usize,
}

/// The bundle adjustment with shape-deviation terms added to the design's parameters (`design`
/// their solution without them). The differential evolution does not search them: they are small
/// corrections that the polish finds from zero, and twelve per surface would make the global
/// search far slower. Each term has a prior of zero mean as wide as its bound, so a term the
/// markers cannot see stays at zero with a standard deviation near the bound; such terms (above
/// [`UNDETERMINED_FRACTION`] of it) are then held at zero and reported with an infinite
/// deviation, and the adjustment is repeated without them, so that they cannot add noise.
fn shell_stage(
    params: &Parameterisation,
    design: &LmResult,
    nd_design: usize,
    dev: &[Parameter],
    residuals: impl Fn(&Parameterisation, &[f64], &mut Vec<f64>) -> bool + Sync,
    lm: &LmOptions,
) -> ShellStage {
    let (x0, cost0, std0) = (&design.x, design.cost, &design.std);
    let cov0 = design.covariance.block(nd_design);
    let run = |free: &[bool], start: &[f64]| {
        let p = Parameterisation {
            params: params
                .params
                .iter()
                .cloned()
                .chain(
                    dev.iter()
                        .zip(free)
                        .filter(|(_, &f)| f)
                        .map(|(d, _)| d.clone()),
                )
                .collect(),
        };
        let (lo, hi) = (p.lower(), p.upper());
        let r = solve::minimise(
            &Bounded::new(|x, o| residuals(&p, x, o), &lo, &hi),
            start,
            lm,
        );
        (p, r)
    };
    let all = vec![true; dev.len()];
    let start: Vec<f64> = x0.iter().copied().chain(dev.iter().map(|_| 0.0)).collect();
    let (_, first) = run(&all, &start);
    let nd = params.len();
    let free: Vec<bool> = dev
        .iter()
        .enumerate()
        .map(|(k, d)| first.std[nd + k] <= UNDETERMINED_FRACTION * d.upper)
        .collect();
    let (fin, kept_x) = if free.iter().all(|&f| f) {
        (first.clone(), first.x.clone())
    } else {
        let restart: Vec<f64> = first.x[..nd]
            .iter()
            .copied()
            .chain(
                dev.iter()
                    .enumerate()
                    .filter(|(k, _)| free[*k])
                    .map(|(k, _)| first.x[nd + k]),
            )
            .collect();
        let (_, r) = run(&free, &restart);
        let x = r.x.clone();
        (r, x)
    };
    // Keep the terms only if they explain more than chance would (Akaike's criterion: the drop in
    // the sum of squares exceeds two noise variances per term). Without deviations the terms fit
    // only noise, and this returns the design solution unchanged: they cannot make it worse.
    let k = free.iter().filter(|&&f| f).count();
    let sigma2 = fin.cost / (fin.residuals.len().saturating_sub(nd + k).max(1)) as f64;
    if !(fin.cost.is_finite() && cost0 - fin.cost > 2.0 * k as f64 * sigma2) {
        return ShellStage {
            params: Parameterisation {
                params: params.params.iter().chain(dev).cloned().collect(),
            },
            x: x0.iter().copied().chain(dev.iter().map(|_| 0.0)).collect(),
            std: std0
                .iter()
                .copied()
                .chain(dev.iter().map(|_| f64::INFINITY))
                .collect(),
            covariance: cov0,
            kept: 0,
        };
    }
    // Report every term: the free ones as estimated, the held ones at zero, deviation infinite.
    let mut x = kept_x[..nd].to_vec();
    let mut std = fin.std[..nd].to_vec();
    let mut j = nd;
    for f in &free {
        if *f {
            x.push(kept_x[j]);
            std.push(fin.std[j]);
            j += 1;
        } else {
            x.push(0.0);
            std.push(f64::INFINITY);
        }
    }
    ShellStage {
        params: Parameterisation {
            params: params.params.iter().chain(dev).cloned().collect(),
        },
        x,
        std,
        covariance: fin.covariance.block(nd_design),
        kept: k,
    }
}

/// The key markers reconstructed at some design parameters, their layout positions, {S}'s pose
/// with the best placement, and that placement's values.
type Placed = (Vec<Option<Vec3>>, Vec<Vec3>, Iso3, Vec<f64>);

/// Runs a marker-based self-calibration on one rest frame's observations.
pub fn calibrate(
    cfg: &SensorConfig,
    obs: &[Observation],
    method: Method,
    opts: &MbscOptions,
    mut progress: impl FnMut(usize, f64),
) -> Result<Outcome, MbscError> {
    let started = Instant::now();
    if cfg.parameterisation.is_empty() {
        return Err(MbscError::NoParameters);
    }
    let base = cfg.model();
    let prep = prepare(cfg, &base, obs)?;
    let n = prep.left.len();
    if n < MIN_MARKERS {
        return Err(MbscError::TooFewMarkers {
            found: n,
            needed: MIN_MARKERS,
        });
    }
    // The global search runs over the design's parameters, the layout's placement (where free)
    // fitted in closed form for each candidate; the polish frees both.
    let design_params = cfg.parameterisation.clone();
    let mut params = design_params.clone();
    let free_placement = method == Method::Absolute && cfg.layout_free;
    if free_placement {
        params.params.extend(nuisance_parameters(cfg));
    }
    let keys = key_markers(&prep.layout, opts.key_markers);
    // With contact-deviation terms, each marker's layout position moves along its direction from
    // the contact's centre by the deviation there: the harmonics at each marker, once.
    let contact_basis: Option<Vec<(Vec3, [f64; TERMS])>> = match (&cfg.shell_deviation, method) {
        (Some(spec), Method::Absolute) if spec.contact => contact_centre(cfg).map(|c| {
            prep.layout
                .iter()
                .map(|q| {
                    let w = (q - c).normalize();
                    (w, basis(&w).0)
                })
                .collect()
        }),
        _ => None,
    };
    let contact_names: Vec<String> = (0..TERMS).map(contact_value_name).collect();
    let layout_at = |v: &Values, i: usize| -> Vec3 {
        let q = prep.layout[i];
        let Some(b) = &contact_basis else {
            return q;
        };
        let (w, y) = &b[i];
        let delta: f64 = contact_names
            .iter()
            .zip(y)
            .map(|(n, yk)| v.get_or(n, 0.0) * yk)
            .sum();
        q + w * delta
    };
    let (lo, hi) = (params.lower(), params.upper());
    let (de_lo, de_hi) = (design_params.lower(), design_params.upper());
    // The model at a parameter vector of some parameterisation, sharing the cameras'
    // undistortion tables.
    let model_with = |params: &Parameterisation, x: &[f64]| -> Option<(StereoModel, Values)> {
        let v = params.apply(&cfg.values, x);
        let stack = cfg.design.stack(&v).ok()?;
        Some((base.with_stack(stack), v))
    };
    let reconstruct = |m: &StereoModel, i: usize| {
        m.reconstruct_undistorted(prep.left[i], prep.right[i])
            .map(|s| s.point)
    };

    // The paper's terms: reconstructed minus layout distance for every pair of key markers.
    let pair_residuals = |m: &StereoModel, out: &mut Vec<f64>| {
        let pts: Vec<Option<Vec3>> = keys.iter().map(|&i| reconstruct(m, i)).collect();
        for a in 0..keys.len() {
            for b in a + 1..keys.len() {
                let dq = (prep.layout[keys[a]] - prep.layout[keys[b]]).norm();
                out.push(match (pts[a], pts[b]) {
                    (Some(pa), Some(pb)) => (pa - pb).norm() - dq,
                    _ => MISS_PENALTY_MM,
                });
            }
        }
    };

    // The key markers reconstructed at design parameters `x`, their layout positions, and {S}'s
    // pose with the best placement (fitted where free, the nominal one otherwise).
    let placed = |x: &[f64]| -> Option<Placed> {
        let v = design_params.apply(&cfg.values, x);
        let m = base.with_stack(cfg.design.stack(&v).ok()?);
        let s_pose = cfg.design.s_pose(&v).ok()?;
        let pts: Vec<Option<Vec3>> = keys.iter().map(|&i| reconstruct(&m, i)).collect();
        let layout: Vec<Vec3> = keys.iter().map(|&i| layout_at(&v, i)).collect();
        let (q, p): (Vec<Vec3>, Vec<Vec3>) = layout
            .iter()
            .zip(&pts)
            .filter_map(|(q, p)| p.map(|p| (*q, p)))
            .unzip();
        let placement = fit_placement(cfg, &s_pose, &q, &p);
        let mut pv = Values::default();
        for (n, x) in nuisance_parameters(cfg).iter().zip(&placement) {
            pv.set(&n.name, *x);
        }
        Some((pts, layout, s_pose * layout_pose(&pv), placement))
    };
    let objective = |x: &[f64]| -> f64 {
        match method {
            Method::Paper => {
                let Some((m, _)) = model_with(&design_params, x) else {
                    return f64::INFINITY;
                };
                let mut r = Vec::new();
                pair_residuals(&m, &mut r);
                r.iter().map(|x| x.abs()).sum::<f64>() / r.len().max(1) as f64
            }
            Method::Absolute => {
                let Some((pts, layout, pose, _)) = placed(x) else {
                    return f64::INFINITY;
                };
                let sum: f64 = pts
                    .iter()
                    .zip(&layout)
                    .map(|(p, q)| {
                        let predicted = pose.transform_point(&(*q).into()).coords;
                        p.map_or(MISS_PENALTY_MM, |p| (p - predicted).norm())
                    })
                    .sum();
                sum / keys.len() as f64
            }
        }
    };
    let de = evolution::minimise(objective, &de_lo, &de_hi, &opts.de, &mut progress);
    // Each stage below may be cut short; none of its result is then worth anything.
    let check = || {
        if opts.cancelled() {
            Err(MbscError::Cancelled)
        } else {
            Ok(())
        }
    };
    check()?;
    // The polish starts from the search's answer with its fitted placement.
    let start: Vec<f64> = match placed(&de.x) {
        Some((_, _, _, placement)) if free_placement => {
            de.x.iter().copied().chain(placement).collect()
        }
        _ if free_placement => {
            de.x.iter()
                .copied()
                .chain(nuisance_parameters(cfg).iter().map(|_| 0.0))
                .collect()
        }
        _ => de.x.clone(),
    };

    // Local polish on a smooth least-squares form of the objective.
    // `noise` weighs the prior; infinite means no prior (before the noise is estimated).
    // `dev_noise` weighs the prior of shape-deviation terms (always on: see `shell_stage`).
    let anchor_indices = opts.anchor.as_ref().map(Anchor::indices);
    let residuals_with = |params: &Parameterisation,
                          x: &[f64],
                          out: &mut Vec<f64>,
                          noise: f64,
                          dev_noise: f64|
     -> bool {
        out.clear();
        let Some((m, v)) = model_with(params, x) else {
            return false;
        };
        match method {
            Method::Paper => {
                pair_residuals(&m, out);
                true
            }
            Method::Absolute => {
                let Ok(s_pose) = cfg.design.s_pose(&v) else {
                    return false;
                };
                let pose = s_pose * layout_pose(&v);
                // A weak prior towards the nominal design, as wide as the search bounds: it
                // decides nothing the markers determine, but holds a direction they cannot see
                // (behind a thin flat plate, its index trades against its distance) away from
                // the bounds, where a pinned parameter would bias the ones that matter.
                for (k, p) in params.params.iter().enumerate() {
                    let prior = Prior::of(cfg, p, opts.prior_width);
                    // The shape-deviation terms' prior is always on; the design's, as `opts.prior`
                    // says (as in the covariance below).
                    let w = match (prior.deviation, opts.prior) {
                        (true, _) => dev_noise,
                        (false, true) => noise,
                        (false, false) => f64::NAN,
                    };
                    out.push(if w.is_finite() {
                        prior.residual(x[k], w)
                    } else {
                        0.0
                    });
                }
                if let (Some(a), Some(idx)) = (&opts.anchor, &anchor_indices) {
                    let d = DVector::from_iterator(
                        idx.len(),
                        idx.iter().map(|&k| x.get(k).map_or(0.0, |v| v - a.x[k])),
                    );
                    let w = &a.whiten * d;
                    let rows = a.x.len().min(x.len());
                    for i in 0..rows {
                        out.push(match w.get(i) {
                            Some(v) if noise.is_finite() => v * noise,
                            _ => 0.0,
                        });
                    }
                }
                for i in 0..n {
                    let predicted = pose.transform_point(&layout_at(&v, i).into()).coords;
                    let (l, r) = prep.raw[i];
                    let seen = [
                        (Side::Left, l, prep.left[i]),
                        (Side::Right, r, prep.right[i]),
                    ];
                    for (side, px, near) in seen {
                        match m.project_normalised_near(side, &predicted, Some(near)) {
                            Some(nrm) => {
                                let p = m.camera(side).distort(nrm);
                                out.push(p.x - px.x);
                                out.push(p.y - px.y);
                            }
                            None => {
                                out.push(MISS_PENALTY_PX);
                                out.push(MISS_PENALTY_PX);
                            }
                        }
                    }
                }
                true
            }
        }
    };
    let residuals_of = |x: &[f64], out: &mut Vec<f64>, noise: f64| {
        residuals_with(&params, x, out, noise, f64::NAN)
    };
    let mut noise = f64::INFINITY;
    let anchor = opts.anchor.as_ref().filter(|_| method == Method::Absolute);
    if method == Method::Absolute && (opts.prior || anchor.is_some()) {
        // The pixel noise, from the reprojection residuals of a first polish without the prior.
        let first = solve::minimise(
            &Bounded::new(|x, o| residuals_of(x, o, noise), &lo, &hi),
            &start,
            &opts.lm,
        );
        let m = first.residuals.len().saturating_sub(params.len()).max(1);
        noise = (first.cost / m as f64).sqrt().max(MIN_NOISE_PX);
        check()?;
    }
    let mut lm = solve::minimise(
        &Bounded::new(|x, o| residuals_of(x, o, noise), &lo, &hi),
        &start,
        &opts.lm,
    );
    check()?;
    if let Some(a) = anchor {
        // The anchor's basin, which the global search (blind to the anchor) may not have found.
        let from: Vec<f64> = (0..lo.len())
            .map(|k| a.x.get(k).map_or(start[k], |v| v.clamp(lo[k], hi[k])))
            .collect();
        let near = solve::minimise(
            &Bounded::new(|x, o| residuals_of(x, o, noise), &lo, &hi),
            &from,
            &opts.lm,
        );
        if near.cost < lm.cost {
            lm = near;
        }
        check()?;
    }
    // The global search ranks basins by 3D distances, the polish by reprojection: look along the
    // weak direction for other floors of the reprojection cost and report them. The cost holds
    // the prior, so the lowest floor is the most probable answer (the maximum a posteriori):
    // where the markers cannot choose, the design's nominal values do, and the other floors are
    // reported as alternatives.
    let mut alternatives = Vec::new();
    let mut search_evaluations = 0;
    if method == Method::Absolute && lm.cost.is_finite() && opts.ambiguity_search {
        let (mut others, spent) = polish::other_minima(
            |x, o| residuals_of(x, o, noise),
            &lm,
            &lo,
            &hi,
            &opts.lm,
            AMBIGUITY_CHI2,
        );
        search_evaluations = spent;
        check()?;
        if others.first().is_some_and(|o| o.cost < lm.cost) {
            let better = others.remove(0);
            others.push(std::mem::replace(&mut lm, better));
            others.sort_by(|a, b| a.cost.total_cmp(&b.cost));
        }
        let sigma2 = lm.cost / lm.residuals.len().saturating_sub(lm.x.len()).max(1) as f64;
        alternatives = others
            .into_iter()
            .map(|o| Alternative {
                values: params.apply(&cfg.values, &o.x),
                delta_chi2: (o.cost - lm.cost) / sigma2,
                x: o.x,
                std: o.std,
            })
            .collect();
    }
    let x = if lm.cost.is_finite() {
        lm.x.clone()
    } else {
        start.clone()
    };
    let nd = design_params.len();
    let mut std = lm.std.clone();
    let mut covariance = lm.covariance.block(nd);
    let mut shell_kept = None;
    // Shape-deviation terms: a second bundle adjustment from the design solution, with all terms
    // free, then again with the undetermined ones held at zero.
    let (params, x) = match (&cfg.shell_deviation, method) {
        (Some(spec), Method::Absolute) if lm.cost.is_finite() => {
            let m = lm.residuals.len().saturating_sub(params.len()).max(1);
            let dev_noise = (lm.cost / m as f64).sqrt().max(MIN_NOISE_PX);
            let stage = shell_stage(
                &params,
                &lm,
                nd,
                &spec.parameters(),
                |p, x, o| residuals_with(p, x, o, noise, dev_noise),
                &opts.lm,
            );
            check()?;
            std = stage.std;
            covariance = stage.covariance;
            shell_kept = Some(stage.kept);
            (stage.params, stage.x)
        }
        _ => (params.clone(), x),
    };
    let objective = |x: &[f64]| -> f64 {
        let Some((m, v)) = model_with(&params, x) else {
            return f64::INFINITY;
        };
        let Ok(s_pose) = cfg.design.s_pose(&v) else {
            return f64::INFINITY;
        };
        if method == Method::Paper {
            return objective(x);
        }
        let pose = s_pose * layout_pose(&v);
        keys.iter()
            .map(|&i| {
                let predicted = pose.transform_point(&layout_at(&v, i).into()).coords;
                reconstruct(&m, i).map_or(MISS_PENALTY_MM, |p| (p - predicted).norm())
            })
            .sum::<f64>()
            / keys.len() as f64
    };
    let model_at = |x: &[f64]| model_with(&params, x);
    let values = params.apply(&cfg.values, &x);
    // The markers' own reprojection residuals at the answer: neither the prior's terms nor the
    // penalties of markers the geometry cannot project (counted instead).
    let (mut marker_rms, mut missed) = (None, 0usize);
    let mut r = Vec::new();
    if method == Method::Absolute
        && residuals_with(&params, &x, &mut r, f64::INFINITY, f64::INFINITY)
    {
        let (mut sum, mut cnt) = (0.0, 0usize);
        for side in r[r.len().saturating_sub(4 * n)..].chunks(2) {
            if side.iter().all(|&v| v == MISS_PENALTY_PX) {
                missed += 1;
            } else {
                sum += side[0] * side[0] + side[1] * side[1];
                cnt += 2;
            }
        }
        marker_rms = (cnt > 0).then(|| (sum / cnt as f64).sqrt());
    }
    // Residuals above the noise floor are bias, correlated between neighbouring markers: that
    // weakens what the markers tell, not what the prior (the design's tolerances) or an anchor
    // does, so only the markers' information is divided by the factor.
    let bias = bias_factor(marker_rms.unwrap_or(f64::NAN), opts.noise_floor_px);
    let sigma2 = lm.cost / lm.residuals.len().saturating_sub(lm.x.len()).max(1) as f64;
    let nc = covariance.nrows();
    let mut prior_info = DMatrix::zeros(nc, nc);
    let mut anchor_info = DMatrix::zeros(nc, nc);
    if noise.is_finite() && sigma2 > 0.0 {
        if opts.prior {
            for (k, p) in params.params.iter().enumerate().take(nc) {
                prior_info[(k, k)] =
                    Prior::of(cfg, p, opts.prior_width).information(noise) / sigma2;
            }
        }
        if let Some(a) = anchor {
            anchor_info = a.information(nc) * (noise * noise / sigma2);
        }
    }
    let covariance = match anchor {
        // The reference holds these markers already: fuse it with them as two estimates of
        // unknown correlation rather than as independent ones.
        Some(a) if a.shares_markers => {
            super::solve::intersect_shared(&covariance, &prior_info, &anchor_info, bias)
        }
        _ => super::solve::weaken_data(&covariance, &(&prior_info + &anchor_info), bias),
    };
    // The design parameters' deviations from that covariance; the others' (layout placement,
    // shell terms), which the markers determine, scaled.
    let std: Vec<f64> = std
        .iter()
        .enumerate()
        .map(|(k, s)| {
            if k < covariance.nrows() && s.is_finite() {
                covariance[(k, k)].max(0.0).sqrt()
            } else {
                s * bias.sqrt()
            }
        })
        .collect();
    for a in &mut alternatives {
        a.std.iter_mut().for_each(|s| *s *= bias.sqrt());
    }
    let others: Vec<(&[f64], f64)> = alternatives
        .iter()
        .map(|a| (a.x.as_slice(), a.delta_chi2))
        .collect();
    let covariance = super::solve::widened(&covariance, &x, &others);

    let mut residuals = BTreeMap::new();
    residuals.insert("objective_de".into(), de.f);
    residuals.insert("objective".into(), objective(&x));
    if let Some(k) = shell_kept {
        residuals.insert("shell_terms_kept".into(), k as f64);
    }
    if let Some(a) = anchor {
        // In the file, so that a refined calibration says it was not from the markers alone.
        residuals.insert("anchored_parameters".into(), a.anchored() as f64);
    }
    if let Some(rms) = marker_rms {
        residuals.insert("reprojection_rms_px".into(), rms);
    }
    residuals.insert("projections_missed".into(), missed as f64);
    if let Some(f) = opts.noise_floor_px {
        residuals.insert("noise_floor_px".into(), f);
    }
    // The mean 3D distance between reconstructed and predicted markers, for every method.
    if let Some((m, v)) = model_at(&x) {
        if let Ok(s_pose) = cfg.design.s_pose(&v) {
            let pose = s_pose * layout_pose(&v);
            let (mut sum, mut cnt) = (0.0, 0);
            for i in 0..n {
                if let Some(p) = reconstruct(&m, i) {
                    sum += (p - pose.transform_point(&layout_at(&v, i).into()).coords).norm();
                    cnt += 1;
                }
            }
            residuals.insert("marker_distance_mm".into(), sum / cnt.max(1) as f64);
        }
    }
    Ok(Outcome {
        method: method.name(),
        values,
        parameterisation: params,
        x,
        std,
        covariance,
        alternatives,
        residuals,
        markers_used: match method {
            Method::Paper => keys.len(),
            Method::Absolute => n,
        },
        generations: de.generations,
        evaluations: de.evaluations + lm.evaluations + search_evaluations,
        seconds: started.elapsed().as_secs_f64(),
    })
}
