//! Differential evolution inside box bounds: seeded and deterministic (trial vectors are drawn
//! sequentially from one generator, only the objective evaluations run in parallel), stopping on
//! convergence of the population's objective values.
//!
//! DE/rand-to-best/1/bin with dithered mutation, the variant that converges fastest on the smooth,
//! low-dimensional calibration objectives here; bounds are kept by reflecting back into the box.

use crate::geometry::Rng;
use rayon::prelude::*;

/// Settings of a run.
#[derive(Clone, Debug)]
pub struct DeOptions {
    /// Population size per dimension (scipy's `popsize`).
    pub pop_per_dim: usize,
    pub max_generations: usize,
    /// Stop when std(objective) <= atol + tol * |mean(objective)|.
    pub tol: f64,
    pub atol: f64,
    pub crossover: f64,
    /// Mutation factor drawn uniformly in this range each generation (dithering).
    pub mutation: (f64, f64),
    pub seed: u64,
    /// Checked once per generation.
    pub cancel: super::Cancel,
}

impl Default for DeOptions {
    fn default() -> Self {
        Self {
            pop_per_dim: 12,
            max_generations: 300,
            tol: 1e-6,
            atol: 0.0,
            crossover: 0.9,
            mutation: (0.5, 0.9),
            seed: 1,
            cancel: super::Cancel::default(),
        }
    }
}

/// Result of a run.
#[derive(Clone, Debug)]
pub struct DeResult {
    pub x: Vec<f64>,
    pub f: f64,
    pub generations: usize,
    pub evaluations: usize,
    pub converged: bool,
    /// Smallest and largest objective value seen in the initial population (a sample of the box).
    pub initial_range: (f64, f64),
    /// Stopped by [`DeOptions::cancel`]: `x` is the best so far, not a converged answer.
    pub cancelled: bool,
}

/// Minimises `f` over the box `[lower, upper]`. `f` must be pure (it runs on several threads);
/// non-finite values count as +inf. `progress` is called once per generation with
/// (generation, best value).
pub fn minimise<F>(
    f: F,
    lower: &[f64],
    upper: &[f64],
    opts: &DeOptions,
    mut progress: impl FnMut(usize, f64),
) -> DeResult
where
    F: Fn(&[f64]) -> f64 + Sync,
{
    let dim = lower.len();
    assert_eq!(dim, upper.len());
    let np = (opts.pop_per_dim * dim).max(5);
    let mut rng = Rng::new(opts.seed);
    let eval = |x: &[f64]| {
        let v = f(x);
        if v.is_finite() {
            v
        } else {
            f64::INFINITY
        }
    };
    // Latin hypercube initial population: covers every dimension evenly.
    let mut pop: Vec<Vec<f64>> = vec![vec![0.0; dim]; np];
    for d in 0..dim {
        let mut slots: Vec<usize> = (0..np).collect();
        for i in (1..np).rev() {
            slots.swap(i, rng.below(i + 1));
        }
        for (i, member) in pop.iter_mut().enumerate() {
            let u = (slots[i] as f64 + rng.uniform()) / np as f64;
            member[d] = lower[d] + u * (upper[d] - lower[d]);
        }
    }
    let mut fit: Vec<f64> = pop.par_iter().map(|x| eval(x)).collect();
    let mut evaluations = np;
    let finite: Vec<f64> = fit.iter().copied().filter(|v| v.is_finite()).collect();
    let initial_range = (
        finite.iter().copied().fold(f64::INFINITY, f64::min),
        finite.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    );
    let mut best = argmin(&fit);
    let mut converged = false;
    let mut generations = 0;
    let mut trials: Vec<Vec<f64>> = vec![vec![0.0; dim]; np];
    let mut cancelled = false;
    for g in 0..opts.max_generations {
        if opts.cancel.is_cancelled() {
            cancelled = true;
            break;
        }
        generations = g + 1;
        let fm = rng.range(opts.mutation.0, opts.mutation.1);
        for (i, trial) in trials.iter_mut().enumerate() {
            let (r1, r2) = pick_two(&mut rng, np, i);
            let jrand = rng.below(dim);
            for d in 0..dim {
                if d == jrand || rng.uniform() < opts.crossover {
                    let v = pop[i][d]
                        + fm * (pop[best][d] - pop[i][d])
                        + fm * (pop[r1][d] - pop[r2][d]);
                    trial[d] = reflect(v, lower[d], upper[d]);
                } else {
                    trial[d] = pop[i][d];
                }
            }
        }
        let tf: Vec<f64> = trials.par_iter().map(|x| eval(x)).collect();
        evaluations += np;
        for i in 0..np {
            if tf[i] <= fit[i] {
                pop[i].copy_from_slice(&trials[i]);
                fit[i] = tf[i];
            }
        }
        best = argmin(&fit);
        progress(generations, fit[best]);
        let n = np as f64;
        let mean = fit.iter().sum::<f64>() / n;
        let var = fit.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        if var.is_finite() && var.sqrt() <= opts.atol + opts.tol * mean.abs() {
            converged = true;
            break;
        }
    }
    DeResult {
        x: pop[best].clone(),
        f: fit[best],
        generations,
        evaluations,
        converged,
        initial_range,
        cancelled,
    }
}

fn argmin(v: &[f64]) -> usize {
    let mut k = 0;
    for i in 1..v.len() {
        if v[i] < v[k] {
            k = i;
        }
    }
    k
}

fn pick_two(rng: &mut Rng, n: usize, not: usize) -> (usize, usize) {
    let mut a = rng.below(n);
    while a == not {
        a = rng.below(n);
    }
    let mut b = rng.below(n);
    while b == not || b == a {
        b = rng.below(n);
    }
    (a, b)
}

/// Reflects a coordinate back into [lo, hi].
fn reflect(v: f64, lo: f64, hi: f64) -> f64 {
    let w = hi - lo;
    if w <= 0.0 {
        return lo;
    }
    let mut t = (v - lo).rem_euclid(2.0 * w);
    if t > w {
        t = 2.0 * w - t;
    }
    lo + t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_minimum_of_a_shifted_rosenbrock_deterministically() {
        let f = |x: &[f64]| {
            (0..x.len() - 1)
                .map(|i| 100.0 * (x[i + 1] - x[i] * x[i]).powi(2) + (1.0 - x[i]).powi(2))
                .sum::<f64>()
        };
        let lo = [-2.0; 4];
        let hi = [2.0; 4];
        let opts = DeOptions {
            max_generations: 2000,
            tol: 1e-10,
            ..Default::default()
        };
        let a = minimise(f, &lo, &hi, &opts, |_, _| {});
        let b = minimise(f, &lo, &hi, &opts, |_, _| {});
        assert_eq!(a.x, b.x, "deterministic for a seed");
        for xi in &a.x {
            assert!((xi - 1.0).abs() < 1e-3, "{:?}", a.x);
        }
        assert!(a.x.iter().zip(&lo).all(|(x, l)| x >= l));
    }

    #[test]
    fn a_cancel_ends_the_search_at_the_next_generation() {
        let f = |x: &[f64]| x.iter().map(|v| v * v).sum::<f64>();
        let opts = DeOptions {
            max_generations: 10_000,
            tol: 0.0,
            atol: 0.0,
            ..Default::default()
        };
        let cancel = opts.cancel.clone();
        let r = minimise(f, &[-1.0; 3], &[1.0; 3], &opts, |g, _| {
            if g == 5 {
                cancel.cancel();
            }
        });
        assert!(r.cancelled && !r.converged, "{r:?}");
        assert!(r.generations <= 6, "{} generations", r.generations);
        let whole = minimise(f, &[-1.0; 3], &[1.0; 3], &DeOptions::default(), |_, _| {});
        assert!(!whole.cancelled, "{whole:?}");
    }

    #[test]
    fn reflection_stays_inside() {
        for v in [-5.3, -1.0, 0.0, 0.5, 1.0, 2.7, 11.0] {
            let r = reflect(v, 0.0, 1.0);
            assert!((0.0..=1.0).contains(&r), "{v} -> {r}");
        }
    }
}
