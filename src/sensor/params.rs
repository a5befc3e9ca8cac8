//! Calibration parameterisations: which geometry values are free, within which bounds, and the
//! mapping between a parameter vector and the geometry values (MODEL.md, Tables 2 and 3).
//!
//! A tie (Palm1.0's mu3 = mu1) needs no machinery here: both surfaces name the same value.

use super::values::Values;
use crate::geometry::math::Real;
use serde::{Deserialize, Serialize};

/// One free value and its search bounds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Parameter {
    pub name: String,
    pub lower: Real,
    pub upper: Real,
    /// The manufacturing tolerance of the value (a standard deviation about its nominal value,
    /// in its unit): the weak prior's width where the configuration states one
    /// (`[calibration] tolerance`), else a fraction of the bound interval.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tolerance: Option<Real>,
}

/// The free values of a calibration, in a fixed order.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Parameterisation {
    pub params: Vec<Parameter>,
}

/// The paper's four sensor designs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PaperDesign {
    Tip,
    Palm2,
    Palm1,
    Biotip,
}

impl PaperDesign {
    pub const ALL: [PaperDesign; 4] = [Self::Tip, Self::Palm2, Self::Palm1, Self::Biotip];

    pub fn name(self) -> &'static str {
        match self {
            Self::Tip => "tip",
            Self::Palm2 => "palm2",
            Self::Palm1 => "palm1",
            Self::Biotip => "biotip",
        }
    }

    pub fn title(self) -> &'static str {
        match self {
            Self::Tip => "GelStereo Tip",
            Self::Palm2 => "GelStereo Palm2.0",
            Self::Palm1 => "GelStereo Palm1.0",
            Self::Biotip => "GelStereo BioTip",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|d| d.name() == s)
    }

    /// True for the designs whose refracting surfaces are flat.
    pub fn is_flat(self) -> bool {
        matches!(self, Self::Tip | Self::Palm2)
    }

    /// UMMR weights (w1 for distances, w2 for perpendicularity) the paper used.
    pub fn ummr_weights(self) -> (Real, Real) {
        match self {
            Self::Tip => (0.6, 0.4),
            Self::Palm2 => (0.8, 0.2),
            Self::Palm1 => (0.5, 0.5),
            Self::Biotip => (0.2, 0.8),
        }
    }

    /// Table 2's parameters with Table 3's bounds.
    pub fn parameterisation(self) -> Parameterisation {
        let t: &[(&str, Real, Real)] = match self {
            Self::Tip => &[
                ("mu1", 1.21, 1.61),
                ("mu2", 1.21, 1.61),
                ("d_xy", 19.0, 25.0),
                ("z_x", -0.2, 0.2),
                ("z_y", -0.2, 0.2),
            ],
            Self::Palm2 => &[
                ("mu1", 1.21, 1.61),
                ("mu2", 1.21, 1.61),
                ("d_xy", 30.0, 36.0),
                ("z_x", -0.2, 0.2),
                ("z_y", -0.2, 0.2),
            ],
            Self::Palm1 => &[
                ("mu1", 1.21, 1.61),
                ("mu2", 1.29, 1.69),
                ("d_x", 6.3, 10.3),
                ("d_y", -1.0, 1.0),
                ("d_z", 20.0, 26.0),
            ],
            Self::Biotip => &[
                ("mu1", 1.29, 1.69),
                ("mu2", 1.21, 1.61),
                ("d_x", 2.2, 4.2),
                ("d_y", -1.0, 1.0),
                ("d_z", 12.5, 16.5),
                ("x_y", -0.1, 0.1),
                ("x_z", -0.1, 0.1),
            ],
        };
        Parameterisation {
            params: t
                .iter()
                .map(|&(n, lo, hi)| Parameter {
                    name: n.to_string(),
                    lower: lo,
                    upper: hi,
                    tolerance: None,
                })
                .collect(),
        }
    }
}

impl Parameterisation {
    pub fn len(&self) -> usize {
        self.params.len()
    }
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.params.iter().map(|p| p.name.as_str())
    }
    pub fn lower(&self) -> Vec<Real> {
        self.params.iter().map(|p| p.lower).collect()
    }
    pub fn upper(&self) -> Vec<Real> {
        self.params.iter().map(|p| p.upper).collect()
    }

    /// The parameter vector of some geometry values (missing values read as NaN).
    pub fn to_vector(&self, values: &Values) -> Vec<Real> {
        self.params
            .iter()
            .map(|p| values.get_or(&p.name, Real::NAN))
            .collect()
    }

    /// The values with the free ones replaced by `x`.
    pub fn apply(&self, base: &Values, x: &[Real]) -> Values {
        assert_eq!(x.len(), self.params.len(), "parameter vector length");
        let mut v = base.clone();
        for (p, &xi) in self.params.iter().zip(x) {
            v.set(&p.name, xi);
        }
        v
    }

    /// True if every entry lies inside its bounds.
    pub fn contains(&self, x: &[Real]) -> bool {
        x.len() == self.params.len()
            && self
                .params
                .iter()
                .zip(x)
                .all(|(p, &xi)| xi >= p.lower && xi <= p.upper)
    }

    /// A point drawn uniformly inside the bounds, shrunk towards the centre by `margin` (0..1) of
    /// each half-width, so a perturbed "true" sensor is not on the edge of the search box.
    pub fn sample(&self, rng: &mut crate::geometry::Rng, margin: Real) -> Vec<Real> {
        self.params
            .iter()
            .map(|p| {
                let mid = 0.5 * (p.lower + p.upper);
                let half = 0.5 * (p.upper - p.lower) * (1.0 - margin);
                rng.range(mid - half, mid + half)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_round_trips_through_values() {
        let p = PaperDesign::Biotip.parameterisation();
        let base = Values::from([("mu1", 1.5), ("mu2", 1.4), ("d_x", 3.0), ("d_y", 0.0)]);
        let x = vec![1.51, 1.37, 3.45, -0.1, 14.2, -0.003, 0.03];
        let v = p.apply(&base, &x);
        assert_eq!(p.to_vector(&v), x);
        assert!(p.contains(&x));
        assert!(!p.contains(&[1.0; 7]));
    }
}
