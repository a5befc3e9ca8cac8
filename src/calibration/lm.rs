//! A small dense Levenberg-Marquardt solver (Marquardt's diagonal scaling) for the camera
//! calibrations: a few hundred parameters and a few thousand residuals, where a dense J^T J is
//! cheap and a dependency would buy nothing.

use nalgebra::{DMatrix, DVector};

/// Stopping rules.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LmOptions {
    pub max_iters: usize,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub cost_tol: f64,
    /// Stop when the step is below this relative to the parameters.
    pub step_tol: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        Self {
            max_iters: 200,
            cost_tol: 1e-14,
            step_tol: 1e-13,
        }
    }
}

/// The outcome: parameters, the final residuals and Jacobian, and the iteration count.
#[derive(Clone, Debug)]
pub struct LmResult {
    pub params: DVector<f64>,
    pub residuals: DVector<f64>,
    pub jacobian: DMatrix<f64>,
    pub iterations: usize,
    /// Half the sum of squared residuals.
    pub cost: f64,
}

/// Minimises `|r(p)|^2` from `p0`, with the caller's Jacobian `jac(p)` (rows: residuals).
pub fn minimize(
    p0: DVector<f64>,
    mut res: impl FnMut(&DVector<f64>) -> DVector<f64>,
    mut jac: impl FnMut(&DVector<f64>) -> DMatrix<f64>,
    opts: &LmOptions,
) -> LmResult {
    let mut p = p0;
    let mut r = res(&p);
    let mut cost = 0.5 * r.norm_squared();
    let mut j = jac(&p);
    let mut lambda = 1e-3;
    let mut iters = 0;
    let n = p.len();
    while iters < opts.max_iters {
        iters += 1;
        let jtj = j.transpose() * &j;
        let g = j.transpose() * &r;
        let mut improved = false;
        let mut small_step = false;
        for _ in 0..30 {
            let mut a = jtj.clone();
            for i in 0..n {
                let d = jtj[(i, i)].max(1e-12);
                a[(i, i)] += lambda * d;
            }
            let Some(ch) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = -ch.solve(&g);
            let pn = &p + &step;
            let rn = res(&pn);
            let cn = 0.5 * rn.norm_squared();
            if cn.is_finite() && cn < cost {
                let rel = (cost - cn) / cost.max(1e-300);
                small_step = step.norm() <= opts.step_tol * (p.norm() + opts.step_tol);
                p = pn;
                r = rn;
                cost = cn;
                lambda = (lambda / 3.0).max(1e-12);
                improved = true;
                if rel < opts.cost_tol {
                    small_step = true;
                }
                break;
            }
            lambda *= 4.0;
            if lambda > 1e16 {
                break;
            }
        }
        if !improved {
            break;
        }
        j = jac(&p);
        if small_step {
            break;
        }
    }
    LmResult {
        params: p,
        residuals: r,
        jacobian: j,
        iterations: iters,
        cost,
    }
}

/// Standard deviations of the parameters: `sigma^2 (J^T J)^-1` with `sigma^2` the residual
/// variance `|r|^2 / (m - n)` ([`super::solve::covariance`]); infinite where undetermined.
pub fn standard_deviations(j: &DMatrix<f64>, r: &DVector<f64>) -> DVector<f64> {
    let (m, n) = j.shape();
    let dof = m.saturating_sub(n).max(1) as f64;
    let c = super::solve::covariance(&(j.transpose() * j), r.norm_squared() / dof, n);
    DVector::from_vec(c.std)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fits_an_exponential_and_reports_its_uncertainty() {
        // y = a exp(b x) with small deterministic "noise".
        let xs: Vec<f64> = (0..40).map(|i| i as f64 * 0.05).collect();
        let ys: Vec<f64> = xs
            .iter()
            .enumerate()
            .map(|(i, x)| 2.0 * (0.7 * x).exp() + 1e-3 * ((i * 7919 % 13) as f64 - 6.0))
            .collect();
        let res = |p: &DVector<f64>| {
            DVector::from_iterator(
                xs.len(),
                xs.iter().zip(&ys).map(|(x, y)| p[0] * (p[1] * x).exp() - y),
            )
        };
        let jac = |p: &DVector<f64>| {
            DMatrix::from_fn(xs.len(), 2, |i, k| {
                let x = xs[i];
                if k == 0 {
                    (p[1] * x).exp()
                } else {
                    p[0] * x * (p[1] * x).exp()
                }
            })
        };
        let out = minimize(
            DVector::from_vec(vec![1.0, 0.1]),
            res,
            jac,
            &LmOptions::default(),
        );
        assert!((out.params[0] - 2.0).abs() < 2e-3, "{}", out.params);
        assert!((out.params[1] - 0.7).abs() < 2e-3, "{}", out.params);
        let sd = standard_deviations(&out.jacobian, &out.residuals);
        assert!(
            sd[0] > 0.0 && sd[0] < 1e-2 && sd[1] > 0.0 && sd[1] < 1e-2,
            "{sd}"
        );
    }
}
