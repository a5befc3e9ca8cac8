//! Levenberg-Marquardt on a residual vector inside box bounds, with a forward-difference Jacobian
//! evaluated in parallel, and the parameter covariance at the optimum.
//!
//! The global search (differential evolution) finds the basin; this polish finds the bottom to
//! full precision and says how well each parameter is determined.

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

#[derive(Clone, Debug)]
pub struct LmOptions {
    pub max_iterations: usize,
    /// Relative step of the finite differences, times max(|x|, scale).
    pub fd_step: f64,
    /// Stop when the relative decrease of the cost is below this.
    pub ftol: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            fd_step: 1e-7,
            ftol: 1e-12,
        }
    }
}

#[derive(Clone, Debug)]
pub struct LmResult {
    pub x: Vec<f64>,
    /// Sum of squared residuals.
    pub cost: f64,
    pub residuals: usize,
    pub iterations: usize,
    pub evaluations: usize,
    /// Standard deviations from sigma^2 (J^T J)^-1 with sigma^2 = cost / (m - n); infinite for
    /// a direction the data does not determine.
    pub std: Vec<f64>,
}

/// Minimises `|r(x)|^2` from `x0` inside `[lower, upper]`. `r` writes its residuals into the
/// given vector (always the same length) and returns false where it cannot be evaluated.
pub fn minimise<R>(r: R, x0: &[f64], lower: &[f64], upper: &[f64], opts: &LmOptions) -> LmResult
where
    R: Fn(&[f64], &mut Vec<f64>) -> bool + Sync,
{
    let n = x0.len();
    let mut x = x0.to_vec();
    let mut res = Vec::new();
    let mut evaluations = 1;
    if !r(&x, &mut res) {
        return LmResult {
            cost: f64::INFINITY,
            residuals: 0,
            x,
            iterations: 0,
            evaluations,
            std: vec![f64::INFINITY; n],
        };
    }
    let m = res.len();
    let mut cost: f64 = res.iter().map(|v| v * v).sum();
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let scale: Vec<f64> = (0..n)
        .map(|i| (upper[i] - lower[i]).abs().max(1e-12))
        .collect();
    let mut jac = jacobian(&r, &x, &res, &scale, opts.fd_step, lower, upper);
    evaluations += n;
    for it in 0..opts.max_iterations {
        iterations = it + 1;
        let Some(j) = &jac else { break };
        let jt = j.transpose();
        let jtj = &jt * j;
        let g = &jt * DVector::from_column_slice(&res);
        let mut improved = false;
        for _ in 0..12 {
            let mut a = jtj.clone();
            for i in 0..n {
                a[(i, i)] += lambda * jtj[(i, i)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-&g))) else {
                lambda *= 10.0;
                continue;
            };
            let xn: Vec<f64> = (0..n)
                .map(|i| (x[i] + step[i]).clamp(lower[i], upper[i]))
                .collect();
            let mut rn = Vec::with_capacity(m);
            evaluations += 1;
            if r(&xn, &mut rn) && rn.len() == m {
                let cn: f64 = rn.iter().map(|v| v * v).sum();
                if cn < cost {
                    let rel = (cost - cn) / cost.max(1e-300);
                    x = xn;
                    res = rn;
                    cost = cn;
                    lambda = (lambda * 0.3).max(1e-12);
                    improved = rel > opts.ftol;
                    break;
                }
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
        jac = jacobian(&r, &x, &res, &scale, opts.fd_step, lower, upper);
        evaluations += n;
    }
    let std = match &jac {
        Some(j) => covariance_std(j, cost, m, n),
        None => vec![f64::INFINITY; n],
    };
    LmResult {
        x,
        cost,
        residuals: m,
        iterations,
        evaluations,
        std,
    }
}

fn jacobian<R>(
    r: &R,
    x: &[f64],
    r0: &[f64],
    scale: &[f64],
    step: f64,
    lower: &[f64],
    upper: &[f64],
) -> Option<DMatrix<f64>>
where
    R: Fn(&[f64], &mut Vec<f64>) -> bool + Sync,
{
    let n = x.len();
    let m = r0.len();
    let cols: Vec<Option<Vec<f64>>> = (0..n)
        .into_par_iter()
        .map(|i| {
            let mut h = step * scale[i];
            // Step away from a bound rather than across it.
            if x[i] + h > upper[i] && x[i] - h >= lower[i] {
                h = -h;
            }
            let mut xp = x.to_vec();
            xp[i] += h;
            let mut rp = Vec::with_capacity(m);
            (r(&xp, &mut rp) && rp.len() == m)
                .then(|| rp.iter().zip(r0).map(|(a, b)| (a - b) / h).collect())
        })
        .collect();
    let mut j = DMatrix::zeros(m, n);
    for (i, c) in cols.into_iter().enumerate() {
        let c = c?;
        j.set_column(i, &DVector::from_vec(c));
    }
    Some(j)
}

/// Standard deviations from the Gauss-Newton covariance sigma^2 (J^T J)^+. A parameter that moves
/// along a direction the data does not see (a singular value below 1e-12 of the largest) gets an
/// infinite deviation rather than a silently small one.
pub fn covariance_std(j: &DMatrix<f64>, cost: f64, m: usize, n: usize) -> Vec<f64> {
    let sigma2 = cost / (m as f64 - n as f64).max(1.0);
    let svd = (j.transpose() * j).svd(true, true);
    let Some(v_t) = svd.v_t else {
        return vec![f64::INFINITY; n];
    };
    let smax = svd.singular_values.max();
    (0..n)
        .map(|i| {
            let mut var = 0.0;
            for k in 0..n {
                let s = svd.singular_values[k];
                let w = v_t[(k, i)];
                if s <= smax * 1e-12 {
                    if w.abs() > 1e-6 {
                        return f64::INFINITY;
                    }
                } else {
                    var += w * w / s;
                }
            }
            (var * sigma2).sqrt()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fits_an_exponential_and_reports_sensible_uncertainty() {
        // y = a exp(b t) + noise-free; then with tiny deterministic noise.
        let ts: Vec<f64> = (0..40).map(|i| i as f64 * 0.1).collect();
        let ys: Vec<f64> = ts
            .iter()
            .enumerate()
            .map(|(i, t)| 2.0 * (-0.7 * t).exp() + 1e-3 * ((i * 37 % 11) as f64 - 5.0))
            .collect();
        let r = |x: &[f64], out: &mut Vec<f64>| {
            out.clear();
            out.extend(ts.iter().zip(&ys).map(|(t, y)| x[0] * (x[1] * t).exp() - y));
            true
        };
        let res = minimise(
            r,
            &[1.0, 0.0],
            &[0.0, -5.0],
            &[10.0, 5.0],
            &LmOptions::default(),
        );
        assert!(
            (res.x[0] - 2.0).abs() < 5e-3 && (res.x[1] + 0.7).abs() < 5e-3,
            "{:?}",
            res.x
        );
        assert!(
            res.std
                .iter()
                .all(|s| s.is_finite() && *s > 0.0 && *s < 0.01),
            "{:?}",
            res.std
        );
    }

    #[test]
    fn an_undetermined_direction_shows_as_infinite_uncertainty() {
        // Only x0 + x1 is observed.
        let r = |x: &[f64], out: &mut Vec<f64>| {
            out.clear();
            out.extend((0..10).map(|i| x[0] + x[1] - 1.0 + 1e-4 * i as f64));
            true
        };
        let res = minimise(r, &[0.2, 0.1], &[-5.0; 2], &[5.0; 2], &LmOptions::default());
        assert!(res.std.iter().all(|s| *s > 1e3), "{:?}", res.std);
    }
}
