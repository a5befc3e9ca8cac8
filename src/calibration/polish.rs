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
    /// Checked once per iteration (and between the ambiguity scan's polishes).
    pub cancel: super::Cancel,
}

impl Default for LmOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            fd_step: 1e-7,
            ftol: 1e-12,
            cancel: super::Cancel::default(),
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
    /// Stopped by [`LmOptions::cancel`]: `x` is where it was, not a minimum.
    pub cancelled: bool,
    /// The whole covariance those deviations come from ([`super::solve::covariance`]).
    pub covariance: super::solve::Covariance,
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
            cancelled: false,
            covariance: super::solve::Covariance::undetermined(n),
        };
    }
    let m = res.len();
    let mut cost: f64 = res.iter().map(|v| v * v).sum();
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let scale: Vec<f64> = (0..n)
        .map(|i| (upper[i] - lower[i]).abs().max(1e-12))
        .collect();
    let mut jac = jacobian(&r, &x, &res, &scale, lower, upper, opts);
    evaluations += n;
    let mut cancelled = false;
    for it in 0..opts.max_iterations {
        if opts.cancel.is_cancelled() {
            cancelled = true;
            break;
        }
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
        jac = jacobian(&r, &x, &res, &scale, lower, upper, opts);
        evaluations += n;
    }
    let covariance = match &jac {
        Some(j) => {
            let sigma2 = cost / (m as f64 - n as f64).max(1.0);
            super::solve::covariance(&(j.transpose() * j), sigma2, n)
        }
        None => super::solve::Covariance::undetermined(n),
    };
    LmResult {
        x,
        cost,
        residuals: m,
        iterations,
        evaluations,
        std: covariance.std.clone(),
        covariance,
        // Also a cancellation seen inside the last Jacobian.
        cancelled: cancelled || opts.cancel.is_cancelled(),
    }
}

/// Points of the profile scan across the pivot parameter's bound interval.
const PROFILE_POINTS: usize = 6;

/// Iterations of each profile polish: enough to settle the well-determined parameters, which is
/// all the scan needs to rank the floors.
const SCOUT_ITERATIONS: usize = 6;

/// Floors of the profile polished to the bottom, lowest first: each is a full polish, the costly
/// part of the search.
const MAX_FLOORS: usize = 3;

/// Other minima of the same residuals that fit about as well as `best`, best first.
///
/// The covariance at a minimum describes its own basin only. A valley with two floors (Palm1.0's
/// two indices seen from the rest markers is one; behind a flat plate, the plate's and the gel's
/// index trade along a valley with two floors far apart) has a second solution many local
/// deviations away that fits the data as well, and a result that reported only the local
/// deviations would be silently wrong. So the valley is scanned: the parameter that moves most
/// along the least-determined direction (the smallest eigenvector of J^T J in bound-scaled units)
/// is held at points across its whole bound interval, the others polished briefly from the
/// valley's tangent (the profile of the cost), and the profile's local minima other than `best`'s
/// are polished to the bottom with everything free. Each distinct minimum within
/// `max_delta_chi2` (in units of the noise variance, cost / (m - n)) of `best` is returned. One
/// with a lower cost than `best` is a better answer: the caller should take it. Also returns the
/// number of residual evaluations spent.
pub fn other_minima<R>(
    r: R,
    best: &LmResult,
    lower: &[f64],
    upper: &[f64],
    opts: &LmOptions,
    max_delta_chi2: f64,
) -> (Vec<LmResult>, usize)
where
    R: Fn(&[f64], &mut Vec<f64>) -> bool + Sync,
{
    let n = best.x.len();
    let m = best.residuals;
    let mut r0 = Vec::new();
    if n == 0 || m <= n || !best.cost.is_finite() || !r(&best.x, &mut r0) {
        return (Vec::new(), 1);
    }
    let scale: Vec<f64> = (0..n)
        .map(|i| (upper[i] - lower[i]).abs().max(1e-12))
        .collect();
    let Some(j) = jacobian(&r, &best.x, &r0, &scale, lower, upper, opts) else {
        return (Vec::new(), 1 + n);
    };
    let js = j * DMatrix::from_diagonal(&DVector::from_column_slice(&scale));
    let eig = nalgebra::SymmetricEigen::new(js.transpose() * &js);
    let weakest = eig.eigenvalues.imin();
    let pivot = (0..n)
        .max_by(|&a, &b| {
            eig.eigenvectors[(a, weakest)]
                .abs()
                .total_cmp(&eig.eigenvectors[(b, weakest)].abs())
        })
        .expect("n > 0");
    let dir: Vec<f64> = (0..n)
        .map(|i| eig.eigenvectors[(i, weakest)] * scale[i])
        .collect();
    let sigma2 = best.cost / (m - n) as f64;
    let limit = best.cost + max_delta_chi2 * sigma2;
    // Distinct: some parameter differs by more than three of its local deviations (or, where
    // those are not finite, by a thousandth of its bound interval).
    let distinct = |a: &[f64], b: &[f64]| {
        (0..n).any(|i| {
            let tol = if best.std[i].is_finite() {
                (3.0 * best.std[i]).max(1e-9 * scale[i])
            } else {
                1e-3 * scale[i]
            };
            (a[i] - b[i]).abs() > tol
        })
    };
    let scout = LmOptions {
        max_iterations: SCOUT_ITERATIONS,
        ..opts.clone()
    };
    let without = |v: &[f64]| -> Vec<f64> {
        v.iter()
            .enumerate()
            .filter(|(i, _)| *i != pivot)
            .map(|(_, x)| *x)
            .collect()
    };
    let with = |y: &[f64], held: f64| -> Vec<f64> {
        let mut x = y.to_vec();
        x.insert(pivot, held);
        x
    };
    if opts.cancel.is_cancelled() {
        return (Vec::new(), 1 + n);
    }
    let (lo_p, hi_p) = (lower[pivot], upper[pivot]);
    let grid: Vec<f64> = (0..PROFILE_POINTS)
        .map(|g| lo_p + (g as f64 + 0.5) / PROFILE_POINTS as f64 * (hi_p - lo_p))
        .collect();
    // The profile: at each held value, the rest polished from the valley's tangent line; then
    // everything freed, so that each start slides to the floor nearest it.
    let promising = best.cost + 4.0 * max_delta_chi2 * sigma2;
    let starts: Vec<LmResult> = grid
        .par_iter()
        .map(|&held| {
            let t = if dir[pivot].abs() > 0.0 {
                (held - best.x[pivot]) / dir[pivot]
            } else {
                0.0
            };
            let x0: Vec<f64> = (0..n)
                .map(|i| (best.x[i] + t * dir[i]).clamp(lower[i], upper[i]))
                .collect();
            let rest = |y: &[f64], out: &mut Vec<f64>| r(&with(y, held), out);
            let on = minimise(
                rest,
                &without(&x0),
                &without(lower),
                &without(upper),
                &scout,
            );
            let free = minimise(&r, &with(&on.x, held), lower, upper, &scout);
            LmResult {
                evaluations: on.evaluations + free.evaluations,
                ..free
            }
        })
        .collect();
    let mut evaluations = 1 + n + starts.iter().map(|p| p.evaluations).sum::<usize>();
    if opts.cancel.is_cancelled() {
        return (Vec::new(), evaluations);
    }
    // Floors that could fit, lowest first, one per basin.
    let mut floors: Vec<&LmResult> = starts
        .iter()
        .filter(|s| s.cost.is_finite() && s.cost <= promising && distinct(&s.x, &best.x))
        .collect();
    floors.sort_by(|a, b| a.cost.total_cmp(&b.cost));
    let mut picked: Vec<&LmResult> = Vec::new();
    for f in floors {
        if picked.len() < MAX_FLOORS && picked.iter().all(|p| distinct(&p.x, &f.x)) {
            picked.push(f);
        }
    }
    let runs: Vec<LmResult> = picked
        .par_iter()
        .map(|s| minimise(&r, &s.x, lower, upper, opts))
        .collect();
    evaluations += runs.iter().map(|r| r.evaluations).sum::<usize>();
    let mut found: Vec<LmResult> = runs
        .into_iter()
        .filter(|res| res.cost.is_finite() && res.cost <= limit && distinct(&res.x, &best.x))
        .collect();
    found.sort_by(|a, b| a.cost.total_cmp(&b.cost));
    let mut out: Vec<LmResult> = Vec::new();
    for f in found {
        if out.iter().all(|o| distinct(&o.x, &f.x)) {
            out.push(f);
        }
    }
    (out, evaluations)
}

/// Forward differences of `opts.fd_step` times each parameter's scale; `None` where a column
/// cannot be evaluated or `opts.cancel` is set.
fn jacobian<R>(
    r: &R,
    x: &[f64],
    r0: &[f64],
    scale: &[f64],
    lower: &[f64],
    upper: &[f64],
    opts: &LmOptions,
) -> Option<DMatrix<f64>>
where
    R: Fn(&[f64], &mut Vec<f64>) -> bool + Sync,
{
    let n = x.len();
    let m = r0.len();
    let cols: Vec<Option<Vec<f64>>> = (0..n)
        .into_par_iter()
        .map(|i| {
            // A Jacobian of many parameters (shell deviations) is seconds of work: a column is
            // where a cancellation is seen soonest.
            if opts.cancel.is_cancelled() {
                return None;
            }
            let mut h = opts.fd_step * scale[i];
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
    fn a_second_floor_of_the_valley_is_found() {
        // r = (x0^2 - 1, 10 (x1 - x0)): minima at (1, 1) and (-1, -1), equally deep, with the
        // weak direction along the diagonal.
        let noise = [1e-3, -2e-3, 1.5e-3, -0.5e-3];
        let r = |x: &[f64], out: &mut Vec<f64>| {
            out.clear();
            for e in noise {
                out.push(x[0] * x[0] - 1.0 + e);
                out.push(10.0 * (x[1] - x[0]) + e);
            }
            true
        };
        let (lo, hi) = ([-3.0; 2], [3.0; 2]);
        let best = minimise(r, &[0.8, 0.9], &lo, &hi, &LmOptions::default());
        assert!((best.x[0] - 1.0).abs() < 1e-2, "{:?}", best.x);
        let (others, _) = other_minima(r, &best, &lo, &hi, &LmOptions::default(), 9.0);
        assert_eq!(others.len(), 1, "{others:?}");
        assert!((others[0].x[0] + 1.0).abs() < 1e-2, "{:?}", others[0].x);
        // A valley with one floor has no other minimum.
        let one = |x: &[f64], out: &mut Vec<f64>| {
            out.clear();
            for e in noise {
                out.push(x[0] - 1.0 + e);
                out.push(10.0 * (x[1] - x[0]) + e);
            }
            true
        };
        let best = minimise(one, &[0.8, 0.9], &lo, &hi, &LmOptions::default());
        assert!(
            other_minima(one, &best, &lo, &hi, &LmOptions::default(), 9.0)
                .0
                .is_empty()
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
