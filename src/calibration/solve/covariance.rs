//! The parameters' covariance once a least-squares fit has converged, from the information
//! matrix: the one inversion (unit-diagonal scaling, SVD pseudo-inverse, open directions
//! infinite), the data's part weakened where its residuals hold bias (`weaken_data`), the fusion
//! with a prior made partly from the same data (`intersect_shared`), and the widening by other
//! floors of the cost.

use nalgebra::DMatrix;

/// A singular value below this fraction of the largest (after scaling to a unit diagonal) is a
/// direction the data does not determine.
const NULL_DIRECTION: f64 = 1e-12;
/// A parameter with more than this weight on such a direction is undetermined.
const NULL_WEIGHT: f64 = 1e-6;

/// The covariance of the first `keep` parameters, the others marginalised.
#[derive(Clone, Debug, PartialEq)]
pub struct Covariance {
    /// `keep x keep`; rows and columns of undetermined parameters are left at 0 (their deviation
    /// is infinite, see `std`).
    pub matrix: DMatrix<f64>,
    /// Standard deviation of each kept parameter; infinite where the data leaves a direction
    /// open along which it moves.
    pub std: Vec<f64>,
}

impl Covariance {
    /// True if every kept parameter is determined.
    pub fn determined(&self) -> bool {
        self.std.iter().all(|s| s.is_finite())
    }

    /// The first `n` rows and columns, an undetermined parameter's variance infinite (so that
    /// whatever it moves is predicted infinitely uncertain, never silently certain).
    pub fn block(&self, n: usize) -> DMatrix<f64> {
        let n = n.min(self.matrix.nrows());
        let mut m = self.matrix.view((0, 0), (n, n)).into_owned();
        for k in 0..n {
            if !self.std[k].is_finite() {
                m[(k, k)] = f64::INFINITY;
            }
        }
        m
    }

    /// Nothing determined: `n` infinite deviations.
    pub fn undetermined(n: usize) -> Self {
        Self {
            matrix: DMatrix::zeros(n, n),
            std: vec![f64::INFINITY; n],
        }
    }
}

/// `sigma2 h^+` for the information matrix `h` (`J^T J` of the residuals, prior rows included),
/// restricted to its first `keep` parameters (the others, such as board poses, marginalised: the
/// block of the whole inverse, not the inverse of the block). The matrix is scaled to a unit
/// diagonal first, since the parameters' units differ by orders of magnitude, and inverted by its
/// singular values, so a direction without information gives infinite deviations to the
/// parameters that move along it.
pub fn covariance(h: &DMatrix<f64>, sigma2: f64, keep: usize) -> Covariance {
    let n = h.nrows();
    let keep = keep.min(n);
    if n == 0 || h.ncols() != n || !sigma2.is_finite() {
        return Covariance::undetermined(keep);
    }
    let d: Vec<f64> = (0..n)
        .map(|k| {
            let v = h[(k, k)];
            if v > 0.0 && v.is_finite() {
                1.0 / v.sqrt()
            } else {
                0.0
            }
        })
        .collect();
    let s = DMatrix::from_fn(n, n, |a, b| h[(a, b)] * d[a] * d[b]);
    if s.iter().any(|x| !x.is_finite()) {
        return Covariance::undetermined(keep);
    }
    let svd = s.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Covariance::undetermined(keep);
    };
    let smax = svd.singular_values.max();
    let null: Vec<bool> = svd
        .singular_values
        .iter()
        .map(|&sv| sv <= smax * NULL_DIRECTION)
        .collect();
    let open: Vec<bool> = (0..keep)
        .map(|i| d[i] == 0.0 || (0..n).any(|k| null[k] && v_t[(k, i)].abs() > NULL_WEIGHT))
        .collect();
    let mut matrix = DMatrix::zeros(keep, keep);
    for a in 0..keep {
        for b in 0..keep {
            if open[a] || open[b] {
                continue;
            }
            let mut c = 0.0;
            for k in 0..n {
                if !null[k] {
                    c += v_t[(k, a)] * u[(b, k)] / svd.singular_values[k];
                }
            }
            matrix[(a, b)] = c * d[a] * d[b] * sigma2;
        }
    }
    let std = (0..keep)
        .map(|i| {
            if open[i] {
                f64::INFINITY
            } else {
                matrix[(i, i)].max(0.0).sqrt()
            }
        })
        .collect();
    Covariance { matrix, std }
}

/// A covariance `c` whose data part is weakened by `factor` (> 1: the data told less than its
/// residuals' spread implies, as when their excess over the noise floor is correlated bias) while
/// the prior's part stays: `(H - P) / factor + P` inverted, with `H = c^-1` and `P` the prior's
/// information (`prior_info`, in `c`'s units: 1 / variance; a design's tolerances are its
/// diagonal, an anchor's covariance its off-diagonal terms). A direction only the
/// prior holds keeps the prior's width, never more, where scaling all of `c` would widen it
/// beyond the design's tolerance. A `c` that cannot be inverted (an open direction) is scaled
/// whole.
pub fn weaken_data(c: &DMatrix<f64>, prior_info: &DMatrix<f64>, factor: f64) -> DMatrix<f64> {
    let n = c.nrows();
    if factor == 1.0
        || prior_info.nrows() < n
        || prior_info.ncols() < n
        || prior_info.iter().any(|p| !p.is_finite())
        || (0..n).any(|k| prior_info[(k, k)] < 0.0)
    {
        return c * factor;
    }
    // A covariance and an information matrix are each other's inverse: the one routine inverts
    // both ways.
    let h = covariance(c, 1.0, n);
    if !h.determined() {
        return c * factor;
    }
    let p = prior_info.view((0, 0), (n, n)).into_owned();
    let weakened = covariance(&((&h.matrix - &p) / factor + &p), 1.0, n);
    if weakened.determined() {
        weakened.matrix
    } else {
        c * factor
    }
}

/// Like [`weaken_data`], for a prior `shared` (information, in `c`'s units) that came partly from
/// the same data: covariance intersection of the data and that prior, `(1 - w) (H - P - S) /
/// factor + w S + P` inverted, at the weight `w` in [0, 1] that gives the smallest volume
/// (determinant). It is consistent whatever the two estimates' correlation (Julier and
/// Uhlmann), where adding both informations would count their common part twice. `prior` (the
/// design's tolerances, independent of both) is added whole. A `c` that cannot be inverted is
/// scaled whole by `factor`.
pub fn intersect_shared(
    c: &DMatrix<f64>,
    prior: &DMatrix<f64>,
    shared: &DMatrix<f64>,
    factor: f64,
) -> DMatrix<f64> {
    let n = c.nrows();
    let fits =
        |m: &DMatrix<f64>| m.nrows() >= n && m.ncols() >= n && m.iter().all(|v| v.is_finite());
    if !(fits(prior) && fits(shared) && factor.is_finite() && factor >= 1.0) {
        return c * factor.max(1.0);
    }
    let h = covariance(c, 1.0, n);
    if !h.determined() {
        return c * factor;
    }
    let p = prior.view((0, 0), (n, n)).into_owned();
    let s = shared.view((0, 0), (n, n)).into_owned();
    let data = (&h.matrix - &p - &s) / factor;
    // The volume compared in unit-diagonal scaling of the whole information, so that no
    // parameter's unit weighs in the choice.
    let d: Vec<f64> = (0..n)
        .map(|k| h.matrix[(k, k)].max(1e-300).sqrt())
        .collect();
    let scaled = |m: &DMatrix<f64>| DMatrix::from_fn(n, n, |i, j| m[(i, j)] / (d[i] * d[j]));
    let mut best: Option<(f64, DMatrix<f64>)> = None;
    for k in 0..=INTERSECT_STEPS {
        let w = k as f64 / INTERSECT_STEPS as f64;
        let fused = &data * (1.0 - w) + &s * w + &p;
        let Some(l) = scaled(&fused).cholesky() else {
            continue;
        };
        let log_det: f64 = (0..n).map(|i| 2.0 * l.l()[(i, i)].ln()).sum();
        if best.as_ref().is_none_or(|(b, _)| log_det > *b) {
            best = Some((log_det, fused));
        }
    }
    match best.map(|(_, fused)| covariance(&fused, 1.0, n)) {
        Some(f) if f.determined() => f.matrix,
        _ => c * factor,
    }
}

/// Weights tried by [`intersect_shared`] between 0 and 1.
const INTERSECT_STEPS: usize = 20;

/// A covariance `c` about `x` widened by other solutions the data cannot rule out: the mixture
/// of the basins, each weighted by its likelihood relative to the best (`exp(-delta_chi2 / 2)`),
/// with the spread of their centres added (the law of total variance, the basins' own widths
/// taken as `c`'s). Only the first `c.nrows()` entries of each solution count.
pub fn widened(c: &DMatrix<f64>, x: &[f64], others: &[(&[f64], f64)]) -> DMatrix<f64> {
    let n = c.nrows();
    let weights: Vec<f64> = others
        .iter()
        .map(|(_, d)| (-0.5 * d.max(0.0)).exp())
        .collect();
    let total = 1.0 + weights.iter().sum::<f64>();
    if others.is_empty() || x.len() < n || others.iter().any(|(o, _)| o.len() < n) {
        return c.clone();
    }
    // The mixture's mean, then its second moment about that mean.
    let mut mean = nalgebra::DVector::from_column_slice(&x[..n]) / total;
    for ((o, _), w) in others.iter().zip(&weights) {
        mean += nalgebra::DVector::from_column_slice(&o[..n]) * (w / total);
    }
    let mut spread = {
        let d = nalgebra::DVector::from_column_slice(&x[..n]) - &mean;
        &d * d.transpose() / total
    };
    for ((o, _), w) in others.iter().zip(&weights) {
        let d = nalgebra::DVector::from_column_slice(&o[..n]) - &mean;
        spread += &d * d.transpose() * (w / total);
    }
    // The answer is `x`, not the mixture's mean: its error includes the mean's offset.
    let offset = nalgebra::DVector::from_column_slice(&x[..n]) - &mean;
    c + spread + &offset * offset.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn diag(d: &[f64]) -> DMatrix<f64> {
        DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(d))
    }

    #[test]
    fn weakening_the_data_leaves_what_only_the_prior_holds() {
        // Parameter 0: seen by the data (information 100) and a prior (information 1);
        // parameter 1: held by its prior alone (information 4, a deviation of 0.5).
        let h = DMatrix::from_row_slice(2, 2, &[101.0, 0.0, 0.0, 4.0]);
        let c = h.clone().try_inverse().unwrap();
        let w = weaken_data(&c, &diag(&[1.0, 4.0]), 4.0);
        assert!((w[(0, 0)] - 1.0 / 26.0).abs() < 1e-12, "{w}");
        assert!((w[(1, 1)] - 0.25).abs() < 1e-12, "{w}");
        // Correlated through the data: the data's part only is divided.
        let h = DMatrix::from_row_slice(2, 2, &[10.0, 3.0, 3.0, 2.0]);
        let p = [1.0, 0.5];
        let w = weaken_data(&h.clone().try_inverse().unwrap(), &diag(&p), 2.0);
        let want = ((&h - DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(&p))) / 2.0
            + DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(&p)))
        .try_inverse()
        .unwrap();
        assert!((&w - &want).abs().max() < 1e-12, "{w} vs {want}");
        // Without a prior it is the plain scaling.
        let w = weaken_data(&c, &diag(&[0.0, 0.0]), 3.0);
        assert!((&w - &c * 3.0).abs().max() < 1e-12);
    }

    #[test]
    fn a_prior_made_of_the_same_data_counts_once() {
        // The data (information diag(100, 1)) and a prior that is that same data again: adding
        // both would halve the variances; the intersection keeps the data's alone (plus the
        // independent prior).
        let data = diag(&[100.0, 1.0]);
        let p = diag(&[1.0, 1.0]);
        let c = (&data * 2.0 + &p).try_inverse().unwrap();
        let w = intersect_shared(&c, &p, &data, 1.0);
        let want = (&data + &p).try_inverse().unwrap();
        assert!((&w - &want).abs().max() < 1e-9, "{w} vs {want}");
        // An independent prior far weaker than the data: the data's information is kept whole.
        let weak = diag(&[0.01, 0.01]);
        let c = (&data + &weak + &p).try_inverse().unwrap();
        let w = intersect_shared(&c, &p, &weak, 1.0);
        assert!(w[(0, 0)] <= 1.0 / 100.0 && w[(1, 1)] <= 1.0 / 1.5, "{w}");
    }

    #[test]
    fn inverts_marginalises_and_flags_an_unseen_direction() {
        let h = DMatrix::from_row_slice(2, 2, &[4.0, 0.0, 0.0, 100.0]);
        let c = covariance(&h, 1.0, 2);
        assert!(
            (c.std[0] - 0.5).abs() < 1e-12 && (c.std[1] - 0.1).abs() < 1e-12,
            "{c:?}"
        );
        // Scaled by the noise variance.
        let c = covariance(&h, 4.0, 2);
        assert!((c.std[0] - 1.0).abs() < 1e-12, "{c:?}");
        // Correlated: marginalising the second widens the first.
        let h = DMatrix::from_row_slice(2, 2, &[1.0, 0.9, 0.9, 1.0]);
        let c = covariance(&h, 1.0, 1);
        assert!((c.std[0] - (1.0f64 / 0.19).sqrt()).abs() < 1e-9, "{c:?}");
        // Only the sum is seen: both undetermined.
        let h = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 1.0, 1.0]);
        let c = covariance(&h, 1.0, 2);
        assert!(c.std.iter().all(|s| s.is_infinite()) && !c.determined());
        // Units orders of magnitude apart stay exact.
        let h = DMatrix::from_row_slice(2, 2, &[1e12, 1e4, 1e4, 1e-2]);
        let c = covariance(&h, 1.0, 2);
        let inv = h.try_inverse().unwrap();
        assert!((c.matrix[(0, 1)] / inv[(0, 1)] - 1.0).abs() < 1e-9, "{c:?}");
        // An open direction's block has an infinite variance, never a silent 0.
        let h = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, 0.0]);
        let b = covariance(&h, 1.0, 2).block(2);
        assert!(
            b[(1, 1)].is_infinite() && (b[(0, 0)] - 1.0).abs() < 1e-12,
            "{b}"
        );
    }

    #[test]
    fn another_floor_widens_the_covariance_by_its_likelihood() {
        let c = DMatrix::from_row_slice(1, 1, &[0.01]);
        // As likely as the best, 1 away: a two-point mixture about x has variance 1/2 from the
        // spread of the centres, where x itself is off the mean by 1/2: 0.01 + 0.25 + 0.25.
        let w = widened(&c, &[0.0], &[(&[1.0][..], 0.0)]);
        assert!((w[(0, 0)] - 0.51).abs() < 1e-12, "{w}");
        // Far less likely: hardly wider.
        let w = widened(&c, &[0.0], &[(&[1.0][..], 40.0)]);
        assert!((w[(0, 0)] - 0.01).abs() < 1e-6, "{w}");
        assert_eq!(widened(&c, &[0.0], &[]), c);
    }
}
