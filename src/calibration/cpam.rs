//! The CPAM baseline (MODEL.md, "Baselines"): the stereo cameras calibrated by Zhang's method from
//! checkerboard views taken through the gel (the board pressed on the sensor), then plain
//! triangulation with no refracting layers. Refraction is absorbed into the camera parameters,
//! which is what the paper compares the refractive model against.

use super::zhang::{
    calibrate_stereo, calibrate_stereo_from, StereoCalibration, StereoView, ZhangError,
    ZhangOptions,
};
use crate::detect::checkerboard::Board;
use crate::geometry::camera::StereoRig;
use crate::geometry::stereo::StereoModel;
use crate::geometry::trace::LayerStack;

/// The CPAM model of a calibration: its rig with an empty layer stack (plain triangulation).
pub fn cpam_model(calibration: &StereoCalibration) -> StereoModel {
    StereoModel::new(calibration.rig, LayerStack::air())
}

/// Calibrates from through-gel views and returns the calibration and the CPAM model.
///
/// A board pressed on a flat gel lies in the same plane in every view, so the principal points
/// cannot be separated from the plane's pose: the calibration then holds them at the image
/// centres (see [`crate::calibration::zhang`]). If the plane is also nearly fronto-parallel (a flat
/// plate square to the cameras), the focal lengths are undetermined too; with `initial` cameras
/// (the in-air calibration, or the configuration's nominal ones) the calibration then starts from
/// them and holds their focal lengths and principal points, refining distortion, board poses and
/// extrinsics. Without `initial` such views are an error.
pub fn calibrate_cpam(
    board: &Board,
    views: &[StereoView],
    left_size: (u32, u32),
    right_size: (u32, u32),
    opts: &ZhangOptions,
    initial: Option<&StereoRig>,
) -> Result<(StereoCalibration, StereoModel), ZhangError> {
    let c = match (
        calibrate_stereo(board, views, left_size, right_size, opts),
        initial,
    ) {
        (Ok(c), _) => c,
        (Err(ZhangError::Degenerate { .. }), Some(rig)) => {
            let held = ZhangOptions {
                fix_focal: true,
                fix_principal_point: true,
                ..*opts
            };
            calibrate_stereo_from(board, views, rig, &held)?
        }
        (Err(e), _) => return Err(e),
    };
    let m = cpam_model(&c);
    Ok((c, m))
}
