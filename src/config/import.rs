//! Importers for in-air stereo calibrations (placeholder until the importers land).

use crate::geometry::camera::StereoRig;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("{file}: {reason}")]
    Bad { file: String, reason: String },
}

fn todo_err(p: &Path) -> ImportError {
    ImportError::Bad {
        file: p.display().to_string(),
        reason: "importer not implemented yet".into(),
    }
}

pub fn load_opencv(
    p: &Path,
    _size: Option<(u32, u32)>,
    _scale: f64,
) -> Result<StereoRig, ImportError> {
    Err(todo_err(p))
}
pub fn load_kalibr(p: &Path) -> Result<StereoRig, ImportError> {
    Err(todo_err(p))
}
pub fn load_ros_pair(l: &Path, _r: &Path, _e: Option<&Path>) -> Result<StereoRig, ImportError> {
    Err(todo_err(l))
}
