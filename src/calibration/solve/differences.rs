//! The finite-difference Jacobians: forward differences of a [`Problem`]'s residuals, a column per
//! unknown, in parallel (the solver's), and central differences of a plain function (for
//! derivatives that are reported rather than iterated on).

use super::minimise::Problem;
use crate::calibration::Cancel;
use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

/// The Jacobian of `problem`'s residuals at `x` (`r0` the residuals there) with respect to the
/// step, by forward differences of `fd_step` times each unknown's [`Problem::scale`], the point
/// moved by [`Problem::moved`] (so a manifold's unknowns are differentiated along it). A bounded
/// unknown steps away from its bound rather than across it. A sparse problem evaluates, for each
/// unknown, only the [`Problem::blocks`] that depend on it; the other rows stay 0. `None` where
/// a column cannot be evaluated or `cancel` is set.
pub fn forward_differences<P: Problem + ?Sized>(
    problem: &P,
    x: &[f64],
    r0: &[f64],
    fd_step: f64,
    cancel: &Cancel,
) -> Option<DMatrix<f64>> {
    let (lower, upper) = (problem.lower(), problem.upper());
    let n = lower.len();
    let m = r0.len();
    let blocks = problem.blocks();
    let mut moving: Vec<Vec<usize>> = vec![Vec::new(); if blocks.is_empty() { 0 } else { n }];
    for (b, block) in blocks.iter().enumerate() {
        for &k in &block.params {
            moving[k].push(b);
        }
    }
    let cols: Vec<Option<Vec<f64>>> = (0..n)
        .into_par_iter()
        .map(|k| {
            // A Jacobian of many unknowns (shell deviations) is seconds of work: a column is
            // where a cancellation is seen soonest.
            if cancel.is_cancelled() {
                return None;
            }
            let mut h = fd_step * problem.scale(x, k);
            if (upper[k].is_finite() || lower[k].is_finite())
                && x[k] + h > upper[k]
                && x[k] - h >= lower[k]
            {
                h = -h;
            }
            let mut dx = vec![0.0; n];
            dx[k] = h;
            let xp = problem.moved(x, &dx);
            if blocks.is_empty() {
                let mut rp = Vec::with_capacity(m);
                return (problem.residuals(&xp, &mut rp) && rp.len() == m)
                    .then(|| rp.iter().zip(r0).map(|(a, b)| (a - b) / h).collect());
            }
            let mut col = vec![0.0; m];
            for &b in &moving[k] {
                let rows = blocks[b].rows.clone();
                let mut rp = vec![0.0; rows.len()];
                if !problem.block_residuals(&xp, b, &mut rp) {
                    return None;
                }
                for (i, v) in rows.zip(rp) {
                    col[i] = (v - r0[i]) / h;
                }
            }
            Some(col)
        })
        .collect();
    let mut j = DMatrix::zeros(m, n);
    for (k, c) in cols.into_iter().enumerate() {
        j.set_column(k, &DVector::from_vec(c?));
    }
    Some(j)
}

/// The Jacobian of `f` at `x` by central differences, `steps[k]` the step of unknown `k`: for a
/// function that is not a problem's residuals (the predicted error's reconstructed points), where
/// the second-order accuracy is worth the second evaluation. `f`'s value has one length
/// everywhere; `None` where it cannot be evaluated.
pub fn central_differences(
    f: impl Fn(&[f64]) -> Option<DVector<f64>>,
    x: &[f64],
    steps: &[f64],
) -> Option<DMatrix<f64>> {
    let mut columns = Vec::with_capacity(x.len());
    for (k, &h) in steps.iter().enumerate() {
        let (mut xp, mut xm) = (x.to_vec(), x.to_vec());
        xp[k] += h;
        xm[k] -= h;
        let (fp, fm) = (f(&xp)?, f(&xm)?);
        if fp.len() != fm.len() {
            return None;
        }
        columns.push((fp - fm) / (2.0 * h));
    }
    match columns.first() {
        Some(c) if columns.iter().all(|d| d.len() == c.len()) => {
            Some(DMatrix::from_columns(&columns))
        }
        Some(_) => None,
        None => f(x).map(|v| DMatrix::zeros(v.len(), 0)),
    }
}
