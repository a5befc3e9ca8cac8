//! The CPAM baseline (MODEL.md, "Baselines"): the stereo cameras calibrated by Zhang's method from
//! checkerboard views taken through the gel (the board pressed on the sensor), then plain
//! triangulation with no refracting layers. Refraction is absorbed into the camera parameters,
//! which is what the paper compares the refractive model against.

use super::zhang::{calibrate_stereo, StereoCalibration, StereoView, ZhangError, ZhangOptions};
use crate::detect::checkerboard::Board;
use crate::geometry::stereo::StereoModel;
use crate::geometry::trace::LayerStack;

/// The CPAM model of a calibration: its rig with an empty layer stack (plain triangulation).
pub fn cpam_model(calibration: &StereoCalibration) -> StereoModel {
    StereoModel::new(calibration.rig, LayerStack::air())
}

/// Calibrates from through-gel views and returns the calibration and the CPAM model.
///
/// A board pressed on a flat gel lies in the same plane in every view, so the principal points
/// cannot be separated from the plane's pose; the calibration then holds them at the image
/// centres (see [`crate::calibration::zhang`]).
pub fn calibrate_cpam(
    board: &Board,
    views: &[StereoView],
    left_size: (u32, u32),
    right_size: (u32, u32),
    opts: &ZhangOptions,
) -> Result<(StereoCalibration, StereoModel), ZhangError> {
    let c = calibrate_stereo(board, views, left_size, right_size, opts)?;
    let m = cpam_model(&c);
    Ok((c, m))
}
