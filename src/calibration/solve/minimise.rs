//! The one Levenberg-Marquardt loop (Marquardt's diagonal scaling), inside box bounds, on a point
//! that a problem may move along a manifold of its own.

use super::covariance::{covariance, Covariance};
use super::differences::forward_differences;
use crate::calibration::Cancel;
use nalgebra::{DMatrix, DVector};
use std::ops::Range;

/// Rows of the residual vector that depend on only some of the unknowns (one view in one camera
/// of Zhang's calibration, one board of the bundle adjustment): the finite differences of an
/// unknown then evaluate only the blocks it moves.
#[derive(Clone, Debug, PartialEq)]
pub struct Block {
    pub rows: Range<usize>,
    /// The unknowns (step coordinates) these rows depend on.
    pub params: Vec<usize>,
}

/// A least-squares problem: `compute(x, r, J)` split in its parts, as OpenCV calib3d's
/// `LMSolver::Callback`. Only the residuals are required.
///
/// The unknowns are the step's coordinates, `lower().len()` of them. The point `x` is the
/// problem's own vector: by default the unknowns themselves, moved by plain addition and held to
/// the bounds; a problem with a manifold (board poses as quaternions) keeps more numbers in the
/// point and moves it by [`Problem::moved`]. A bounded coordinate is always the point's entry of
/// the same index (a manifold's coordinates are unbounded and come after them).
pub trait Problem: Sync {
    /// Each unknown's lower bound (`-inf` where it has none); its length is the number of
    /// unknowns.
    fn lower(&self) -> &[f64];

    /// Each unknown's upper bound (`inf` where it has none).
    fn upper(&self) -> &[f64];

    /// The residuals at `x` into `r` (handed over empty; always the same length); false where
    /// `x` cannot be evaluated.
    fn residuals(&self, x: &[f64], r: &mut Vec<f64>) -> bool;

    /// The Jacobian of the residuals with respect to the step at `x` (`r` the residuals there);
    /// `None` where it cannot be evaluated or `opts.cancel` is set. A problem with an analytic
    /// Jacobian gives it here; by default, forward differences.
    fn jacobian(&self, x: &[f64], r: &[f64], opts: &LmOptions) -> Option<DMatrix<f64>> {
        forward_differences(self, x, r, opts.fd_step, &opts.cancel)
    }

    /// `x` moved by the step `dx`: by default plain addition, held to the bounds.
    fn moved(&self, x: &[f64], dx: &[f64]) -> Vec<f64> {
        let (lo, hi) = (self.lower(), self.upper());
        x.iter()
            .zip(dx)
            .enumerate()
            .map(|(i, (v, d))| (v + d).clamp(lo[i], hi[i]))
            .collect()
    }

    /// The size of unknown `k` that its difference step is a fraction ([`LmOptions::fd_step`])
    /// of: its bound interval, or where it is unbounded its magnitude (at least 1).
    fn scale(&self, x: &[f64], k: usize) -> f64 {
        let w = self.upper()[k] - self.lower()[k];
        if w.is_finite() {
            w.abs().max(1e-12)
        } else {
            x.get(k).map_or(1.0, |v| v.abs().max(1.0))
        }
    }

    /// The residual blocks, if the problem is sparse; empty (the default) for a dense one, whose
    /// every unknown moves every row.
    fn blocks(&self) -> &[Block] {
        &[]
    }

    /// The residuals of block `b` at `x` into `out` (its rows' length); false where they cannot be
    /// evaluated. Only called for a problem with [`Problem::blocks`].
    fn block_residuals(&self, _x: &[f64], _b: usize, _out: &mut [f64]) -> bool {
        false
    }
}

/// A dense problem from a residual function and its bounds: the refractive polishes' form.
pub struct Bounded<'a, R> {
    residuals: R,
    lower: &'a [f64],
    upper: &'a [f64],
}

impl<'a, R> Bounded<'a, R>
where
    R: Fn(&[f64], &mut Vec<f64>) -> bool + Sync,
{
    /// `residuals` writes its residuals into the given vector (clearing it first) and returns
    /// false where it cannot be evaluated.
    pub fn new(residuals: R, lower: &'a [f64], upper: &'a [f64]) -> Self {
        Self {
            residuals,
            lower,
            upper,
        }
    }
}

impl<R> Problem for Bounded<'_, R>
where
    R: Fn(&[f64], &mut Vec<f64>) -> bool + Sync,
{
    fn lower(&self) -> &[f64] {
        self.lower
    }

    fn upper(&self) -> &[f64] {
        self.upper
    }

    fn residuals(&self, x: &[f64], r: &mut Vec<f64>) -> bool {
        (self.residuals)(x, r)
    }
}

/// How the damping `lambda` moves: up by `up` after a step that did not lower the cost, down by
/// `down` (to no less than `floor`) after one that did; at most `tries` steps per iteration, and
/// none once `lambda` reaches `ceiling`. A J^T J that the damping leaves indefinite raises it by
/// 10.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Damping {
    pub initial: f64,
    pub up: f64,
    pub down: f64,
    pub floor: f64,
    pub ceiling: f64,
    pub tries: usize,
}

impl Default for Damping {
    fn default() -> Self {
        Self {
            initial: 1e-3,
            up: 10.0,
            down: 0.3,
            floor: 1e-12,
            ceiling: f64::INFINITY,
            tries: 12,
        }
    }
}

/// Stopping rules, damping, the difference step and the cancellation of [`minimise`].
#[derive(Clone, Debug)]
pub struct LmOptions {
    pub max_iterations: usize,
    /// Step of the forward differences, as a fraction of each unknown's [`Problem::scale`].
    pub fd_step: f64,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub ftol: f64,
    /// Stop when an accepted step's norm is below this relative to the point's (0: never).
    pub xtol: f64,
    pub damping: Damping,
    /// Checked once per iteration and per Jacobian column.
    pub cancel: Cancel,
}

impl Default for LmOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            fd_step: 1e-7,
            ftol: 1e-12,
            xtol: 0.0,
            damping: Damping::default(),
            cancel: Cancel::default(),
        }
    }
}

/// Where [`minimise`] ended.
#[derive(Clone, Debug)]
pub struct LmResult {
    /// The point (the problem's own vector).
    pub x: Vec<f64>,
    /// The residuals there (empty where the start could not be evaluated).
    pub residuals: Vec<f64>,
    /// Sum of squared residuals (infinite where the start could not be evaluated).
    pub cost: f64,
    pub iterations: usize,
    /// Residual evaluations, a Jacobian counting one per unknown.
    pub evaluations: usize,
    /// Standard deviations from sigma^2 (J^T J)^-1 with sigma^2 = cost / (m - n); infinite for
    /// a direction the data does not determine.
    pub std: Vec<f64>,
    /// The whole covariance those deviations come from ([`covariance`]), from the last Jacobian
    /// (at the point, or one converged step before it).
    pub covariance: Covariance,
    /// Stopped by [`LmOptions::cancel`]: `x` is where it was, not a minimum.
    pub cancelled: bool,
}

/// Minimises the sum of squared residuals of `problem` from `x0`.
pub fn minimise<P: Problem + ?Sized>(problem: &P, x0: &[f64], opts: &LmOptions) -> LmResult {
    let n = problem.lower().len();
    let mut x = x0.to_vec();
    let mut res = Vec::new();
    let mut evaluations = 1;
    if !problem.residuals(&x, &mut res) {
        return LmResult {
            x,
            residuals: Vec::new(),
            cost: f64::INFINITY,
            iterations: 0,
            evaluations,
            std: vec![f64::INFINITY; n],
            covariance: Covariance::undetermined(n),
            cancelled: false,
        };
    }
    let m = res.len();
    let mut cost: f64 = res.iter().map(|v| v * v).sum();
    let d = &opts.damping;
    let mut lambda = d.initial;
    let mut iterations = 0;
    let mut jac = problem.jacobian(&x, &res, opts);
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
        let mut accepted = None;
        let mut tries = 0;
        while tries < d.tries && lambda < d.ceiling {
            tries += 1;
            let mut a = jtj.clone();
            for i in 0..n {
                a[(i, i)] += lambda * jtj[(i, i)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|c| c.solve(&(-&g))) else {
                lambda *= 10.0;
                continue;
            };
            let xn = problem.moved(&x, step.as_slice());
            let mut rn = Vec::with_capacity(m);
            evaluations += 1;
            if problem.residuals(&xn, &mut rn) && rn.len() == m {
                let cn: f64 = rn.iter().map(|v| v * v).sum();
                if cn < cost {
                    lambda = (lambda * d.down).max(d.floor);
                    accepted = Some((xn, rn, cn, step.norm()));
                    break;
                }
            }
            lambda *= d.up;
        }
        let Some((xn, rn, cn, step)) = accepted else {
            break;
        };
        let rel = (cost - cn) / cost.max(1e-300);
        let small = step <= opts.xtol * (DVector::from_column_slice(&x).norm() + opts.xtol);
        (x, res, cost) = (xn, rn, cn);
        // Converged: the last Jacobian, one such step away, serves the covariance (a new one
        // would cost as many evaluations as the unknowns and change it by far less than its own
        // precision).
        if rel <= opts.ftol || small {
            break;
        }
        jac = problem.jacobian(&x, &res, opts);
        evaluations += n;
    }
    let covariance = match &jac {
        Some(j) => {
            let sigma2 = cost / (m as f64 - n as f64).max(1.0);
            covariance(&(j.transpose() * j), sigma2, n)
        }
        None => Covariance::undetermined(n),
    };
    LmResult {
        x,
        residuals: res,
        cost,
        iterations,
        evaluations,
        std: covariance.std.clone(),
        covariance,
        // Also a cancellation seen inside the last Jacobian.
        cancelled: cancelled || opts.cancel.is_cancelled(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn exponential() -> (Vec<f64>, Vec<f64>) {
        let ts: Vec<f64> = (0..40).map(|i| i as f64 * 0.1).collect();
        let ys = ts
            .iter()
            .enumerate()
            .map(|(i, t)| 2.0 * (-0.7 * t).exp() + 1e-3 * ((i * 37 % 11) as f64 - 5.0))
            .collect();
        (ts, ys)
    }

    #[test]
    fn fits_an_exponential_and_reports_sensible_uncertainty() {
        let (ts, ys) = exponential();
        let r = |x: &[f64], out: &mut Vec<f64>| {
            out.clear();
            out.extend(ts.iter().zip(&ys).map(|(t, y)| x[0] * (x[1] * t).exp() - y));
            true
        };
        let (lo, hi) = ([0.0, -5.0], [10.0, 5.0]);
        let res = minimise(
            &Bounded::new(r, &lo, &hi),
            &[1.0, 0.0],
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

    /// The same fit with the problem's own (analytic) Jacobian, unbounded, in blocks.
    struct Analytic {
        ts: Vec<f64>,
        ys: Vec<f64>,
        lower: [f64; 2],
        upper: [f64; 2],
        blocks: Vec<Block>,
    }

    impl Problem for Analytic {
        fn lower(&self) -> &[f64] {
            &self.lower
        }
        fn upper(&self) -> &[f64] {
            &self.upper
        }
        fn residuals(&self, x: &[f64], out: &mut Vec<f64>) -> bool {
            out.extend(
                self.ts
                    .iter()
                    .zip(&self.ys)
                    .map(|(t, y)| x[0] * (x[1] * t).exp() - y),
            );
            true
        }
        fn blocks(&self) -> &[Block] {
            &self.blocks
        }
        fn block_residuals(&self, x: &[f64], b: usize, out: &mut [f64]) -> bool {
            let rows = self.blocks[b].rows.clone();
            for (o, i) in out.iter_mut().zip(rows) {
                *o = x[0] * (x[1] * self.ts[i]).exp() - self.ys[i];
            }
            true
        }
    }

    #[test]
    fn an_analytic_jacobian_and_blocked_differences_agree_with_the_dense_ones() {
        let (ts, ys) = exponential();
        let m = ts.len();
        let p = Analytic {
            ts,
            ys,
            lower: [f64::NEG_INFINITY; 2],
            upper: [f64::INFINITY; 2],
            blocks: vec![
                Block {
                    rows: 0..m / 2,
                    params: vec![0, 1],
                },
                Block {
                    rows: m / 2..m,
                    params: vec![0, 1],
                },
            ],
        };
        let x = [1.5, -0.5];
        let mut r = Vec::new();
        p.residuals(&x, &mut r);
        let blocked = forward_differences(&p, &x, &r, 1e-7, &Cancel::default()).unwrap();
        let exact = DMatrix::from_fn(m, 2, |i, k| {
            let e = (x[1] * p.ts[i]).exp();
            if k == 0 {
                e
            } else {
                x[0] * p.ts[i] * e
            }
        });
        assert!((&blocked - &exact).abs().max() < 1e-5, "{blocked} {exact}");
        struct WithJacobian(Analytic);
        impl Problem for WithJacobian {
            fn lower(&self) -> &[f64] {
                self.0.lower()
            }
            fn upper(&self) -> &[f64] {
                self.0.upper()
            }
            fn residuals(&self, x: &[f64], out: &mut Vec<f64>) -> bool {
                self.0.residuals(x, out)
            }
            fn jacobian(&self, x: &[f64], _: &[f64], _: &LmOptions) -> Option<DMatrix<f64>> {
                let p = &self.0;
                Some(DMatrix::from_fn(p.ts.len(), 2, |i, k| {
                    let e = (x[1] * p.ts[i]).exp();
                    if k == 0 {
                        e
                    } else {
                        x[0] * p.ts[i] * e
                    }
                }))
            }
        }
        let a = minimise(&WithJacobian(p), &[1.0, 0.1], &LmOptions::default());
        assert!((a.x[0] - 2.0).abs() < 5e-3 && (a.x[1] + 0.7).abs() < 5e-3);
        assert!(a.std.iter().all(|s| s.is_finite() && *s > 0.0 && *s < 0.01));
    }

    #[test]
    fn an_undetermined_direction_shows_as_infinite_uncertainty() {
        // Only x0 + x1 is observed.
        let r = |x: &[f64], out: &mut Vec<f64>| {
            out.clear();
            out.extend((0..10).map(|i| x[0] + x[1] - 1.0 + 1e-4 * i as f64));
            true
        };
        let (lo, hi) = ([-5.0; 2], [5.0; 2]);
        let res = minimise(
            &Bounded::new(r, &lo, &hi),
            &[0.2, 0.1],
            &LmOptions::default(),
        );
        assert!(res.std.iter().all(|s| *s > 1e3), "{:?}", res.std);
    }

    /// A point on the unit circle kept as (cos, sin), stepped by an angle.
    struct Circle {
        target: [f64; 2],
    }

    impl Problem for Circle {
        fn lower(&self) -> &[f64] {
            &[f64::NEG_INFINITY]
        }
        fn upper(&self) -> &[f64] {
            &[f64::INFINITY]
        }
        fn residuals(&self, x: &[f64], out: &mut Vec<f64>) -> bool {
            out.extend([x[0] - self.target[0], x[1] - self.target[1]]);
            true
        }
        fn moved(&self, x: &[f64], dx: &[f64]) -> Vec<f64> {
            let (s, c) = dx[0].sin_cos();
            vec![c * x[0] - s * x[1], s * x[0] + c * x[1]]
        }
    }

    #[test]
    fn a_manifold_step_keeps_the_point_on_its_manifold() {
        // The nearest point of the circle to (0, 1.1) is (0, 1).
        let res = minimise(
            &Circle { target: [0.0, 1.1] },
            &[1.0, 0.0],
            &LmOptions::default(),
        );
        assert!(
            (res.x[0]).abs() < 1e-6 && (res.x[1] - 1.0).abs() < 1e-6,
            "{:?}",
            res.x
        );
        assert!((res.x[0].hypot(res.x[1]) - 1.0).abs() < 1e-12);
        assert!((res.cost - 0.01).abs() < 1e-12);
    }

    #[test]
    fn a_cancelled_run_stops_at_once() {
        let (ts, ys) = exponential();
        let r = |x: &[f64], out: &mut Vec<f64>| {
            out.clear();
            out.extend(ts.iter().zip(&ys).map(|(t, y)| x[0] * (x[1] * t).exp() - y));
            true
        };
        let opts = LmOptions::default();
        opts.cancel.cancel();
        let (lo, hi) = ([0.0, -5.0], [10.0, 5.0]);
        let res = minimise(&Bounded::new(r, &lo, &hi), &[1.0, 0.0], &opts);
        assert!(res.cancelled && res.x == [1.0, 0.0]);
    }
}
