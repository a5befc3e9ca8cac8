//! The reconstruction error a calibration predicts for its user: the covariance of its parameters
//! carried through the model to 3D points of the gel, where the markers sit at rest and through
//! the depth they move in when pressed.
//!
//! Per-parameter deviations do not say how good the cloud is: behind a flat plate the plate's
//! distance and its index are each poorly known, but they trade along a direction that moves
//! every point by the same amount in depth, while a direction the markers cannot see and that
//! moves no point is harmless. The predicted error judges exactly that: to first order a point
//! reconstructed from fixed pixels moves by `G dx` for a parameter error `dx` (`G` its Jacobian),
//! so its error has the covariance `G C G^T`. Its mean length over the sample points is the mean
//! Euclidean distance error (MEDE) the calibration's own uncertainty predicts.

use super::solve::central_differences;
use crate::config::SensorConfig;
use crate::geometry::math::{Ray, Rng, Vec3};
use crate::geometry::{PixelPair, StereoModel};
use crate::sensor::params::Parameterisation;
use crate::sensor::Values;
use nalgebra::{DMatrix, DVector, Matrix3, SMatrix};

/// Depths (fractions of the gel's thickness under each marker) the sample points are taken at:
/// the marker at rest, and two points on the way to the refracting surface behind the gel.
const DEPTHS: [f64; 3] = [0.0, 1.0 / 3.0, 2.0 / 3.0];
/// Central-difference step of a parameter, as a fraction of its bound interval.
const PARAM_STEP: f64 = 1e-6;
/// Central-difference step of a pixel coordinate (px).
const PIXEL_STEP: f64 = 1e-4;
/// Standard normal draws per point for the mean length of a 3D Gaussian error.
const DRAWS: usize = 256;

/// A point of the gel and its pixels in both images at the calibrated values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GelPoint {
    pub point: Vec3,
    pub pixels: PixelPair,
}

/// The sample points of a sensor at `values`: every marker of the layout visible in both images,
/// and each moved along the inward surface normal to a third and two thirds of the gel's
/// thickness there (the gel a marker can be pressed through).
pub fn gel_points(cfg: &SensorConfig, values: &Values) -> Vec<GelPoint> {
    let Ok(model) = cfg.model_at(values) else {
        return Vec::new();
    };
    gel_samples(cfg, &model, values)
        .into_iter()
        .filter_map(|x| match model.project_pair(&x) {
            (Some(l), Some(r)) => Some(GelPoint {
                point: x,
                pixels: [l.x, l.y, r.x, r.y],
            }),
            _ => None,
        })
        .collect()
}

/// [`gel_points`]' points, seen or not: every marker of the layout and its two points inside
/// the gel (left camera frame, mm); `model` is the sensor's at `values`.
pub fn gel_samples(cfg: &SensorConfig, model: &StereoModel, values: &Values) -> Vec<Vec3> {
    let (Ok(contact), Ok(markers)) = (cfg.contact_at(values), cfg.markers_at(values)) else {
        return Vec::new();
    };
    let behind = model.stack.interfaces.last().map(|i| &i.surface);
    let mut out = Vec::new();
    for m in &markers {
        let p = m.position;
        // The inward normal: from the marker towards the cameras' side of the contact surface.
        let Some(hit) = contact.intersect(&Ray::new(Vec3::zeros(), p.normalize())) else {
            continue;
        };
        let inward = if hit.normal.dot(&p) > 0.0 {
            -hit.normal
        } else {
            hit.normal
        };
        let thickness = behind
            .and_then(|s| s.intersect(&Ray::new(p, inward)))
            .map_or(0.0, |h| h.t);
        for f in DEPTHS {
            if f > 0.0 && thickness <= 0.0 {
                continue;
            }
            out.push(p + inward * (f * thickness));
        }
    }
    out
}

/// The predicted reconstruction error of a calibration.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PredictedError {
    /// Mean 3D error (mm) the calibration's uncertainty puts on points of the gel: the same in
    /// every frame (a systematic error of the cloud).
    pub calibration_mm: f64,
    /// Mean 3D error (mm) of one frame's point from the detection noise alone.
    pub detection_mm: f64,
    /// The two together: the mean error of a point of one frame's cloud.
    pub total_mm: f64,
    /// The detection noise (px per coordinate, one frame) `detection_mm` assumes.
    pub noise_px: f64,
}

/// Jacobians of each point's reconstruction from its fixed pixels: with respect to the design
/// parameters (3 x n, by central differences) and to its four pixel coordinates (3 x 4).
fn jacobians(
    cfg: &SensorConfig,
    base: &Values,
    params: &Parameterisation,
    x: &[f64],
    points: &[PixelPair],
) -> Option<Vec<(DMatrix<f64>, SMatrix<f64, 3, 4>)>> {
    // One set of undistortion tables for all the perturbed models (a model of its own each
    // would build 2n + 1 sets: tens of megabytes at the daemon's start).
    let cameras = cfg.model();
    let model_at = |x: &[f64]| -> Option<StereoModel> {
        Some(cameras.with_stack(cfg.design.stack(&params.apply(base, x)).ok()?))
    };
    // All points' reconstructions as one function of the parameters: one model per step.
    let model = model_at(x)?;
    let point = |m: &StereoModel, px: &PixelPair| m.reconstruct(px).map(|s| s.point);
    let all_points = |x: &[f64]| -> Option<DVector<f64>> {
        let m = model_at(x)?;
        let mut out = DVector::zeros(3 * points.len());
        for (i, px) in points.iter().enumerate() {
            out.fixed_rows_mut::<3>(3 * i).copy_from(&point(&m, px)?);
        }
        Some(out)
    };
    let steps: Vec<f64> = params
        .params
        .iter()
        .map(|p| PARAM_STEP * (p.upper - p.lower))
        .collect();
    let g_all = central_differences(all_points, x, &steps)?;
    points
        .iter()
        .enumerate()
        .map(|(i, px)| {
            let g = g_all.rows(3 * i, 3).into_owned();
            let of_pixels = |q: &[f64]| {
                point(&model, &[q[0], q[1], q[2], q[3]])
                    .map(|p| DVector::from_column_slice(p.as_slice()))
            };
            let h = central_differences(of_pixels, px, &[PIXEL_STEP; 4])?;
            Some((g, SMatrix::<f64, 3, 4>::from_fn(|r, c| h[(r, c)])))
        })
        .collect()
}

/// The mean length of a zero-mean 3D Gaussian of covariance `c`, over fixed standard normal
/// draws (the same for every call, so predictions are repeatable).
fn mean_length(c: &Matrix3<f64>, draws: &[Vec3]) -> f64 {
    let root = sqrt_psd(c);
    draws.iter().map(|z| (root * z).norm()).sum::<f64>() / draws.len() as f64
}

/// The symmetric square root of a covariance, which exists for a semi-definite matrix (Cholesky
/// may not): what turns standard normal draws into draws of that covariance.
fn sqrt_psd(c: &Matrix3<f64>) -> Matrix3<f64> {
    let e = nalgebra::SymmetricEigen::new(*c);
    e.eigenvectors
        * Matrix3::from_diagonal(&e.eigenvalues.map(|l| l.max(0.0).sqrt()))
        * e.eigenvectors.transpose()
}

fn standard_draws() -> Vec<Vec3> {
    let mut rng = Rng::new(0x9E37_79B9);
    (0..DRAWS)
        .map(|_| Vec3::new(rng.normal(), rng.normal(), rng.normal()))
        .collect()
}

/// The predicted error at the design parameters `x` of `params` (their covariance `cov`, the
/// design's parameters only: the layout's placement moves no reconstructed point; the other
/// values from `base`) over `points`, with `noise_px` the detection noise of one frame per pixel
/// coordinate. `None` if the model at `x` cannot reconstruct the points; an infinite calibration
/// error where a parameter that moves them is undetermined.
pub fn predicted_error(
    cfg: &SensorConfig,
    base: &Values,
    params: &Parameterisation,
    x: &[f64],
    cov: &DMatrix<f64>,
    noise_px: f64,
    points: &[GelPoint],
) -> Option<PredictedError> {
    let px: Vec<PixelPair> = points.iter().map(|p| p.pixels).collect();
    let jac = jacobians(cfg, base, params, x, &px)?;
    if jac.is_empty() || cov.nrows() != params.len() {
        return None;
    }
    let (cov, open) = finite_part(cov);
    let draws = standard_draws();
    let (mut cal, mut det, mut total) = (0.0, 0.0, 0.0);
    for (g, h) in &jac {
        if moved_by(g, &open) {
            cal = f64::INFINITY;
        }
        let c_cal: Matrix3<f64> = (g * &cov * g.transpose()).fixed_view::<3, 3>(0, 0).into();
        let c_det: Matrix3<f64> = h * h.transpose() * (noise_px * noise_px);
        cal += mean_length(&c_cal, &draws);
        det += mean_length(&c_det, &draws);
        total += mean_length(&(c_cal + c_det), &draws);
    }
    let n = jac.len() as f64;
    Some(PredictedError {
        calibration_mm: cal / n,
        detection_mm: det / n,
        total_mm: if cal.is_finite() {
            total / n
        } else {
            f64::INFINITY
        },
        noise_px,
    })
}

/// `cov` without the rows and columns of undetermined parameters (a product with an infinite
/// entry is NaN), and which those are: a point any of them moves is infinitely uncertain.
fn finite_part(cov: &DMatrix<f64>) -> (DMatrix<f64>, Vec<bool>) {
    let open: Vec<bool> = (0..cov.nrows()).map(|k| !cov[(k, k)].is_finite()).collect();
    let finite = DMatrix::from_fn(cov.nrows(), cov.ncols(), |a, b| {
        if open[a] || open[b] {
            0.0
        } else {
            cov[(a, b)]
        }
    });
    (finite, open)
}

/// Whether the point of Jacobian `g` moves along any `open` parameter.
fn moved_by(g: &DMatrix<f64>, open: &[bool]) -> bool {
    (0..open.len()).any(|k| open[k] && g.column(k).norm() > 1e-9)
}

/// The predicted MEDE of a calibration on points whose detection errors are known (evaluation:
/// each point's error with the true parameters, `oracle[k]`, plus the calibration's predicted
/// error there): the mean over the points of `|oracle[k] + G_k dx|`, `dx` drawn from `cov`.
pub fn predicted_mede(
    cfg: &SensorConfig,
    params: &Parameterisation,
    x: &[f64],
    cov: &DMatrix<f64>,
    pixels: &[PixelPair],
    oracle: &[Vec3],
) -> Option<f64> {
    let jac = jacobians(cfg, &cfg.values, params, x, pixels)?;
    if jac.is_empty() || cov.nrows() != params.len() || oracle.len() != jac.len() {
        return None;
    }
    let (cov, open) = finite_part(cov);
    if jac.iter().any(|(g, _)| moved_by(g, &open)) {
        return Some(f64::INFINITY);
    }
    let draws = standard_draws();
    let mut sum = 0.0;
    for ((g, _), e) in jac.iter().zip(oracle) {
        let c: Matrix3<f64> = (g * &cov * g.transpose()).fixed_view::<3, 3>(0, 0).into();
        let root = sqrt_psd(&c);
        sum += draws.iter().map(|z| (e + root * z).norm()).sum::<f64>() / draws.len() as f64;
    }
    Some(sum / jac.len() as f64)
}

/// The predicted error of a calibration's outcome, at its values, on its sensor's gel points.
pub fn of_outcome(
    cfg: &SensorConfig,
    o: &super::mbsc::Outcome,
    noise_px: f64,
) -> Option<PredictedError> {
    let design = &cfg.parameterisation;
    let x: Vec<f64> = o.x.get(..design.len())?.to_vec();
    let points = gel_points(cfg, &o.values);
    predicted_error(cfg, &o.values, design, &x, &o.covariance, noise_px, &points)
}

/// The predicted error of the configuration's nominal values, their uncertainty the design's
/// prior (each parameter's standard deviation [`super::mbsc::PRIOR_WIDTH`] of its bound
/// interval): what a start-up without any calibration gives, to compare a fit against.
pub fn of_nominal(cfg: &SensorConfig, noise_px: f64) -> Option<PredictedError> {
    let design = &cfg.parameterisation;
    let x = design.to_vector(&cfg.values);
    let cov = DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(
        design.len(),
        design
            .params
            .iter()
            .map(|p| super::mbsc::prior_sigma(p, super::mbsc::PRIOR_WIDTH).powi(2)),
    ));
    let points = gel_points(cfg, &cfg.values);
    predicted_error(cfg, &cfg.values, design, &x, &cov, noise_px, &points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_length_of_a_gaussian_matches_its_closed_forms() {
        let draws: Vec<Vec3> = {
            let mut rng = Rng::new(3);
            (0..200_000)
                .map(|_| Vec3::new(rng.normal(), rng.normal(), rng.normal()))
                .collect()
        };
        // One axis: sigma sqrt(2 / pi). Isotropic: sigma 2 sqrt(2 / pi).
        let one = Matrix3::from_diagonal(&Vec3::new(0.0, 0.0, 4.0));
        let iso = Matrix3::identity() * 9.0;
        let k = (2.0 / std::f64::consts::PI).sqrt();
        assert!((mean_length(&one, &draws) - 2.0 * k).abs() < 0.01);
        assert!((mean_length(&iso, &draws) - 3.0 * 2.0 * k).abs() < 0.02);
    }

    #[test]
    fn no_uncertainty_predicts_no_calibration_error_and_pixel_noise_a_detection_error() {
        let cfg = SensorConfig::builtin("tip").unwrap();
        let params = cfg.parameterisation.clone();
        let x = params.to_vector(&cfg.values);
        let pts = gel_points(&cfg, &cfg.values);
        assert!(pts.len() > 300, "{} points", pts.len());
        let zero = DMatrix::zeros(params.len(), params.len());
        let p = predicted_error(&cfg, &cfg.values, &params, &x, &zero, 0.01, &pts).unwrap();
        assert!(p.calibration_mm < 1e-12, "{p:?}");
        assert!(p.detection_mm > 1e-4 && p.detection_mm < 0.05, "{p:?}");
        assert!((p.total_mm - p.detection_mm).abs() < 1e-9, "{p:?}");
        // A plate-distance error dd, with the pixels fixed, moves a point in the gel by
        // (1 - mu2) dd in depth to first order near the axis (the depth is d + t + (z_apparent -
        // d - t / mu1) mu2): a deviation of 0.1 mm gives a mean error of |1 - mu2| 0.1 sqrt(2/pi).
        let k = params.names().position(|n| n == "d_xy").unwrap();
        let mut cov = zero.clone();
        cov[(k, k)] = 0.01;
        let p = predicted_error(&cfg, &cfg.values, &params, &x, &cov, 0.0, &pts).unwrap();
        let mu2 = cfg.values.get("mu2").unwrap();
        let paraxial = (mu2 - 1.0) * 0.1 * (2.0 / std::f64::consts::PI).sqrt();
        assert!(
            p.calibration_mm > 0.9 * paraxial && p.calibration_mm < 1.3 * paraxial,
            "{p:?} vs {paraxial}"
        );
    }
}
