//! The information limit of our MBSC: the Cramer-Rao bound of its bundle adjustment.
//!
//! Our MBSC ([`super::mbsc::Method::Absolute`]) minimises the reprojection error of the markers'
//! predicted positions. With independent Gaussian pixel noise of `sigma` per axis the Fisher
//! information is `J^T J / sigma^2`, `J` the Jacobian of the predicted pixels with respect to the
//! free parameters (the layout's placement included where the configuration leaves it free), so
//! no unbiased estimator from those pixels has a covariance below `sigma^2 (J^T J)^-1`. Behind flat layers one
//! combination of (d, mu1, mu2) is seen only through the angle dependence of refraction: the bound
//! says how well the data can possibly fix it, which is what our estimator is judged against.

use super::mbsc;
use super::solve::{self, LmOptions};
use super::Cancel;
use crate::config::SensorConfig;
use crate::geometry::{Rng, Side, StereoModel, Vec2, Vec3};
use crate::sensor::params::Parameterisation;
use crate::sensor::Values;
use nalgebra::{DMatrix, DVector};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CrbError {
    #[error("the parameter vector has {found} entries, the parameterisation {expected}")]
    Length { found: usize, expected: usize },
    #[error("the geometry at the given parameters is invalid: {0}")]
    Geometry(String),
    #[error("marker {0} is not visible in both cameras at the given parameters")]
    NotVisible(u32),
    #[error("marker id {0} is not in the configuration's layout")]
    UnknownMarker(u32),
    #[error("the Fisher information is singular: the markers do not determine every parameter")]
    Singular,
}

/// The bound at one point of the parameter space.
#[derive(Clone, Debug)]
pub struct Bound {
    /// The free parameters: the design's, then any nuisance ones.
    pub parameterisation: Parameterisation,
    /// The parameters the bound was computed at (nuisance ones at the design's placement, 0).
    pub x: Vec<f64>,
    /// `J^T J` of the predicted pixels (px^2 per unit^2), without the noise.
    pub jtj: DMatrix<f64>,
    /// Prior information added to `J^T J / sigma^2` (diagonal, per unit^2).
    pub prior: DVector<f64>,
    /// How many of the parameters are the design's (the rest place the layout).
    pub design: usize,
}

/// The predicted raw pixels of a set of markers in both images, as our MBSC's bundle adjustment
/// predicts them: the layout placed by the design (and the nuisance placement, when free) and
/// projected through the candidate stack.
pub struct Predictor<'a> {
    cfg: &'a SensorConfig,
    base: StereoModel,
    /// The free parameters: the design's, then any nuisance ones.
    pub parameterisation: Parameterisation,
    ids: Vec<u32>,
    layout: Vec<Vec3>,
}

impl<'a> Predictor<'a> {
    /// The predictor of markers `ids`, its parameters the design's, then the layout's placement
    /// where the configuration leaves it free.
    pub fn new(cfg: &'a SensorConfig, ids: &[u32]) -> Result<Self, CrbError> {
        let mut params = cfg.parameterisation.clone();
        params.params.extend(mbsc::nuisance_parameters(cfg));
        let layout = ids
            .iter()
            .map(|id| {
                cfg.reference_markers
                    .iter()
                    .find(|m| m.id == *id)
                    .map(|m| m.position)
                    .ok_or(CrbError::UnknownMarker(*id))
            })
            .collect::<Result<_, _>>()?;
        Ok(Self {
            cfg,
            base: cfg.model(),
            parameterisation: params,
            ids: ids.to_vec(),
            layout,
        })
    }

    /// Pixels (left x, left y, right x, right y per marker) at a full parameter vector.
    pub fn pixels(&self, x: &[f64]) -> Result<Vec<f64>, CrbError> {
        if x.len() != self.parameterisation.len() {
            return Err(CrbError::Length {
                found: x.len(),
                expected: self.parameterisation.len(),
            });
        }
        let cfg = self.cfg;
        let v: Values = self.parameterisation.apply(&cfg.values, x);
        let geo = |e: &dyn std::fmt::Display| CrbError::Geometry(e.to_string());
        let m = self
            .base
            .with_stack(cfg.design.stack(&v).map_err(|e| geo(&e))?);
        let pose = cfg.design.s_pose(&v).map_err(|e| geo(&e))? * mbsc::layout_pose(&v);
        let mut out = Vec::with_capacity(4 * self.layout.len());
        for (q, id) in self.layout.iter().zip(&self.ids) {
            let p = pose.transform_point(&(*q).into()).coords;
            for side in [Side::Left, Side::Right] {
                let px: Vec2 = m
                    .project_normalised(side, &p)
                    .map(|n| m.camera(side).distort(n))
                    .ok_or(CrbError::NotVisible(*id))?;
                out.extend([px.x, px.y]);
            }
        }
        Ok(out)
    }
}

/// Computes `J^T J` of our MBSC's reprojection residuals at the design parameters `x` for the
/// markers `ids` (both images), with the layout's placement as free parameters where the
/// configuration leaves it free, and the weak prior of [`super::mbsc::MbscOptions::prior`] of that width (fraction
/// of each bound interval) when `prior` is given.
pub fn mbsc_bound(
    cfg: &SensorConfig,
    x: &[f64],
    ids: &[u32],
    prior: Option<f64>,
) -> Result<Bound, CrbError> {
    if x.len() != cfg.parameterisation.len() {
        return Err(CrbError::Length {
            found: x.len(),
            expected: cfg.parameterisation.len(),
        });
    }
    let pred = Predictor::new(cfg, ids)?;
    let params = pred.parameterisation.clone();
    let mut x0 = x.to_vec();
    x0.resize(params.len(), 0.0);
    let r0 = pred.pixels(&x0)?;
    // The solver's differences, as the polish that estimates these parameters takes them: the
    // projection converges to ~1e-12 px, far below their steps' effect.
    let problem = Pixels {
        pred: &pred,
        lower: params.lower(),
        upper: params.upper(),
    };
    let j = solve::forward_differences(
        &problem,
        &x0,
        &r0,
        LmOptions::default().fd_step,
        &Cancel::default(),
    )
    .ok_or_else(|| {
        CrbError::Geometry("a difference step leaves the markers' projection undefined".into())
    })?;
    let prior = DVector::from_iterator(
        params.len(),
        params.params.iter().map(|p| {
            prior.map_or(0.0, |w| {
                let s = mbsc::prior_sigma(p, w);
                1.0 / (s * s)
            })
        }),
    );
    Ok(Bound {
        parameterisation: params,
        x: x0,
        jtj: j.transpose() * j,
        prior,
        design: cfg.parameterisation.len(),
    })
}

/// The predicted pixels as the solver's problem, for their Jacobian.
struct Pixels<'p, 'a> {
    pred: &'p Predictor<'a>,
    lower: Vec<f64>,
    upper: Vec<f64>,
}

impl solve::Problem for Pixels<'_, '_> {
    fn lower(&self) -> &[f64] {
        &self.lower
    }

    fn upper(&self) -> &[f64] {
        &self.upper
    }

    fn residuals(&self, x: &[f64], r: &mut Vec<f64>) -> bool {
        match self.pred.pixels(x) {
            Ok(p) => {
                r.extend(p);
                true
            }
            Err(_) => false,
        }
    }
}

impl Bound {
    /// The bound's covariance ([`solve::covariance`]) for pixel noise `sigma_px` per axis (of
    /// the averaged detections); [`CrbError::Singular`] where the data and the prior leave a
    /// direction open.
    fn bound(&self, sigma_px: f64) -> Result<solve::Covariance, CrbError> {
        let mut info = &self.jtj / (sigma_px * sigma_px);
        for k in 0..info.nrows() {
            info[(k, k)] += self.prior[k];
        }
        let c = solve::covariance(&info, 1.0, info.nrows());
        if !c.determined() {
            return Err(CrbError::Singular);
        }
        Ok(c)
    }

    /// The bound's covariance matrix for pixel noise `sigma_px` per axis (of the averaged
    /// detections); [`CrbError::Singular`] where the data and the prior leave a direction open.
    pub fn covariance(&self, sigma_px: f64) -> Result<DMatrix<f64>, CrbError> {
        Ok(self.bound(sigma_px)?.matrix)
    }

    /// The bound's standard deviation of each parameter at pixel noise `sigma_px`.
    pub fn std(&self, sigma_px: f64) -> Result<Vec<f64>, CrbError> {
        Ok(self.bound(sigma_px)?.std)
    }

    /// `count` parameter vectors drawn from the normal distribution of the bound's covariance
    /// about `x`: what an efficient estimator's answers look like. Only the design's parameters
    /// are returned (the nuisance ones do not change the reconstruction).
    pub fn draws(
        &self,
        sigma_px: f64,
        count: usize,
        rng: &mut Rng,
    ) -> Result<Vec<Vec<f64>>, CrbError> {
        let c = self.covariance(sigma_px)?;
        let n = c.nrows();
        let l = c.cholesky().ok_or(CrbError::Singular)?.l();
        Ok((0..count)
            .map(|_| {
                let z = DVector::from_fn(n, |_, _| rng.normal());
                let e = &l * z;
                (0..self.design).map(|k| self.x[k] + e[k]).collect()
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bound_shrinks_with_the_noise_and_an_unseen_parameter_is_singular() {
        let cfg = SensorConfig::builtin("tip").unwrap();
        let x = cfg.parameterisation.to_vector(&cfg.values);
        let ids: Vec<u32> = cfg.reference_markers.iter().map(|m| m.id).collect();
        let b = mbsc_bound(&cfg, &x, &ids, None).unwrap();
        let (s1, s2) = (b.std(0.02).unwrap(), b.std(0.01).unwrap());
        for (a, b) in s1.iter().zip(&s2) {
            assert!(a.is_finite() && (a / b - 2.0).abs() < 1e-6, "{a} {b}");
        }
        // Without markers nothing is determined; the prior alone makes the bound regular.
        let none = mbsc_bound(&cfg, &x, &[], None).unwrap();
        assert_eq!(none.covariance(0.01).unwrap_err(), CrbError::Singular);
        let none = mbsc_bound(&cfg, &x, &[], Some(0.5)).unwrap();
        let s = none.std(0.01).unwrap();
        assert!((s[0] - 0.5 * 0.4).abs() < 1e-9, "{s:?}");
    }
}
