//! Evaluation against ground truth (MODEL.md, evaluation protocol): per-point reconstruction
//! errors of a method on probe measurements, the paper's summary (X, Y, Z mean absolute error and
//! MEDE), errors by depth and by radial region, and hand-written SVG plots of them ([`svg`]).

pub mod svg;

use crate::geometry::{StereoModel, Vec3};

/// One probe measurement: the detected pixel pair and the truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProbeSample {
    pub pixels: [f64; 4],
    /// True 3D position of the dot (mm, left camera frame).
    pub truth: Vec3,
    /// Indentation depth (mm).
    pub depth: f64,
    /// Where the probe touches the undeformed surface (for the radial regions).
    pub surface_point: Vec3,
}

/// Errors of one method on every sample; `None` where the model gives no point.
#[derive(Clone, Debug)]
pub struct MethodErrors {
    pub name: String,
    pub errors: Vec<Option<Vec3>>,
    /// The reconstructed points, for the picture.
    pub points: Vec<Option<Vec3>>,
}

/// The paper's row: mean absolute error per axis and the mean Euclidean distance error (mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub mede: f64,
    pub reconstructed: usize,
    pub failed: usize,
}

impl MethodErrors {
    /// Reconstructs every sample with `model`.
    pub fn compute(name: &str, model: &StereoModel, samples: &[ProbeSample]) -> Self {
        let points: Vec<Option<Vec3>> = samples
            .iter()
            .map(|s| model.reconstruct(&s.pixels).map(|r| r.point))
            .collect();
        let errors = points
            .iter()
            .zip(samples)
            .map(|(p, s)| p.map(|p| p - s.truth))
            .collect();
        Self {
            name: name.to_string(),
            errors,
            points,
        }
    }

    /// Euclidean errors of the samples selected by `keep` (reconstructed ones only).
    pub fn distances(&self, keep: impl Fn(usize) -> bool) -> Vec<f64> {
        self.errors
            .iter()
            .enumerate()
            .filter(|(i, _)| keep(*i))
            .filter_map(|(_, e)| e.map(|e| e.norm()))
            .collect()
    }

    pub fn summary(&self) -> Summary {
        let ok: Vec<Vec3> = self.errors.iter().flatten().copied().collect();
        let n = ok.len().max(1) as f64;
        let mean = |f: &dyn Fn(&Vec3) -> f64| ok.iter().map(f).sum::<f64>() / n;
        Summary {
            x: mean(&|e| e.x.abs()),
            y: mean(&|e| e.y.abs()),
            z: mean(&|e| e.z.abs()),
            mede: mean(&|e| e.norm()),
            reconstructed: ok.len(),
            failed: self.errors.len() - ok.len(),
        }
    }
}

/// The distinct depths of the samples (rounded to 0.01 mm), ascending.
pub fn depth_levels(samples: &[ProbeSample]) -> Vec<f64> {
    let mut d: Vec<f64> = samples
        .iter()
        .map(|s| (s.depth * 100.0).round() / 100.0)
        .collect();
    d.sort_by(f64::total_cmp);
    d.dedup();
    d
}

/// True if sample `i` is at depth level `level`.
pub fn at_depth(samples: &[ProbeSample], i: usize, level: f64) -> bool {
    ((samples[i].depth * 100.0).round() / 100.0 - level).abs() < 1e-9
}

/// Radial regions of the probe grid: the inner, middle and outer thirds of the samples by the
/// distance of their surface point from the grid's centre (equal counts, so a dome's grid, which
/// has no point near its centre, still fills every region).
pub const REGIONS: [&str; 3] = ["inner", "middle", "outer"];

/// The region index (0..3) of every sample.
pub fn regions(samples: &[ProbeSample]) -> Vec<usize> {
    if samples.is_empty() {
        return Vec::new();
    }
    let c = samples.iter().map(|s| s.surface_point).sum::<Vec3>() / samples.len() as f64;
    let r: Vec<f64> = samples
        .iter()
        .map(|s| (s.surface_point - c).norm())
        .collect();
    let mut sorted = r.clone();
    sorted.sort_by(f64::total_cmp);
    let cut = |q: f64| sorted[((sorted.len() as f64 * q) as usize).min(sorted.len() - 1)];
    let (a, b) = (cut(1.0 / 3.0), cut(2.0 / 3.0));
    // Samples of one surface point share a radius, so they share a region.
    r.iter()
        .map(|&x| {
            if x < a {
                0
            } else if x < b {
                1
            } else {
                2
            }
        })
        .collect()
}

/// Mean of a slice (NaN when empty).
pub fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// The paper's table as text: one row per method, with the ratio to the oracle when present.
pub fn table(methods: &[MethodErrors], oracle: Option<&str>) -> String {
    let oracle_mede = oracle
        .and_then(|o| methods.iter().find(|m| m.name == o))
        .map(|m| m.summary().mede);
    let mut s = format!(
        "{:<14} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7}\n",
        "method", "X (mm)", "Y (mm)", "Z (mm)", "MEDE (mm)", "x oracle", "failed"
    );
    for m in methods {
        let r = m.summary();
        let ratio = oracle_mede.map_or(String::from("-"), |o| format!("{:.2}", r.mede / o));
        s += &format!(
            "{:<14} {:>9.4} {:>9.4} {:>9.4} {:>9.4} {:>9} {:>7}\n",
            m.name, r.x, r.y, r.z, r.mede, ratio, r.failed
        );
    }
    s
}

/// MEDE by group (depth level or region) as a text table: one row per group, a column per method.
pub fn group_table(
    methods: &[MethodErrors],
    title: &str,
    groups: &[String],
    member: impl Fn(usize, usize) -> bool,
) -> String {
    let mut s = format!("{title:<10}");
    for m in methods {
        s += &format!(" {:>12}", m.name);
    }
    s += &format!(" {:>8}\n", "points");
    for (g, label) in groups.iter().enumerate() {
        s += &format!("{label:<10}");
        let mut n = 0;
        for m in methods {
            let d = m.distances(|i| member(g, i));
            n = n.max(d.len());
            // A group no probe point falls in (a region the probe grid misses) has no mean.
            if d.is_empty() {
                s += &format!(" {:>12}", "-");
            } else {
                s += &format!(" {:>12.4}", mean(&d));
            }
        }
        s += &format!(" {n:>8}\n");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_group_without_points_has_no_mean_and_every_row_its_count() {
        let m = MethodErrors {
            name: "m".into(),
            errors: vec![
                Some(Vec3::new(0.0, 0.0, 0.1)),
                Some(Vec3::new(0.0, 0.3, 0.0)),
            ],
            points: vec![None, None],
        };
        let t = group_table(&[m], "region", &["inner".into(), "outer".into()], |g, i| {
            g == 0 && i < 2
        });
        assert!(!t.contains("NaN"), "{t}");
        let rows: Vec<&str> = t.lines().collect();
        assert!(rows[0].ends_with("points"), "{t}");
        assert!(rows[1].contains("0.2000") && rows[1].ends_with(" 2"), "{t}");
        assert!(rows[2].contains(" -") && rows[2].ends_with(" 0"), "{t}");
    }
}
