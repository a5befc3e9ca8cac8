//! The ambiguity scan of the refractive polishes: other floors of the same cost along its
//! least-determined direction, each polished by the one solver ([`super::solve::minimise`]).
//!
//! The global search (differential evolution) finds the basin and the solver its bottom, with
//! how well each parameter is determined; this says whether another basin fits about as well.

use super::solve::{self, Bounded, LmOptions, LmResult};
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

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
    let m = best.residuals.len();
    let whole = Bounded::new(&r, lower, upper);
    let mut r0 = Vec::new();
    if n == 0 || m <= n || !best.cost.is_finite() || !r(&best.x, &mut r0) {
        return (Vec::new(), 1);
    }
    let scale: Vec<f64> = (0..n)
        .map(|i| (upper[i] - lower[i]).abs().max(1e-12))
        .collect();
    let Some(j) = solve::forward_differences(&whole, &best.x, &r0, opts.fd_step, &opts.cancel)
    else {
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
            let (lo, hi) = (without(lower), without(upper));
            let on = solve::minimise(&Bounded::new(rest, &lo, &hi), &without(&x0), &scout);
            let free = solve::minimise(&whole, &with(&on.x, held), &scout);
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
        .map(|s| solve::minimise(&whole, &s.x, opts))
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

#[cfg(test)]
mod tests {
    use super::*;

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
        let best = solve::minimise(
            &Bounded::new(r, &lo, &hi),
            &[0.8, 0.9],
            &LmOptions::default(),
        );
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
        let best = solve::minimise(
            &Bounded::new(one, &lo, &hi),
            &[0.8, 0.9],
            &LmOptions::default(),
        );
        assert!(
            other_minima(one, &best, &lo, &hi, &LmOptions::default(), 9.0)
                .0
                .is_empty()
        );
    }
}
