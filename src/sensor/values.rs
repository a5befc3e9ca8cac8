//! The named geometry values of a sensor (refractive indices, the pose of {S}, any shape number a
//! design names): the one table that calibration changes.

use crate::geometry::math::Real;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Named geometry values, e.g. `mu1 = 1.47`, `d_xy = 21.0`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Values(pub BTreeMap<String, Real>);

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ValuesError {
    #[error("the geometry value `{0}` is not defined in [refraction.values]")]
    Missing(String),
}

impl Values {
    pub fn get(&self, name: &str) -> Result<Real, ValuesError> {
        self.0
            .get(name)
            .copied()
            .ok_or_else(|| ValuesError::Missing(name.to_string()))
    }
    /// A value that a design may leave out, such as the x-axis tilt of a rotationally symmetric one.
    pub fn get_or(&self, name: &str, default: Real) -> Real {
        self.0.get(name).copied().unwrap_or(default)
    }
    pub fn set(&mut self, name: &str, value: Real) {
        self.0.insert(name.to_string(), value);
    }
    pub fn contains(&self, name: &str) -> bool {
        self.0.contains_key(name)
    }
    pub fn iter(&self) -> impl Iterator<Item = (&String, &Real)> {
        self.0.iter()
    }
}

impl<const N: usize> From<[(&str, Real); N]> for Values {
    fn from(a: [(&str, Real); N]) -> Self {
        Values(a.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
    }
}
