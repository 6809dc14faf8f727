//! Start-up checks of a real cell before anything moves: the stored registration must agree with what the camera
//! sees now (a bumped camera or board would send the arm to the wrong places), or be made again on request.

use super::tuning::{AGREE_DEG, AGREE_MM};
use crate::config::Config;
use crate::vision::board::Pattern;
use crate::vision::registration;
use crate::vision::storage::{self, CameraFile, ExtrinsicsFile};
use crate::vision::white_balance::{board_light_of, reference_warnings};
use crate::InputError;
use anyhow::Result;
use opencv::core::Mat;
use opencv::imgproc;

/// Registers the camera from `photo` (the board's origin found as `sorter register` finds it) and compares with
/// `camera.extrinsics`; with `register`, saves the fresh one instead. A photo in which the board or its corner
/// squares are hidden (by objects on it) cannot check anything: it is said so, with the reason, and the stored
/// registration is used (but `register` then fails).
pub fn check_registration(
    config: &Config,
    calib: &CameraFile,
    photo: &Mat,
    register: bool,
    log: &mut dyn FnMut(&str),
) -> Result<()> {
    let mut gray = Mat::default();
    imgproc::cvt_color(photo, &mut gray, imgproc::COLOR_BGR2GRAY, 0)?;
    let [cols, rows] = config.board.inner_corners;
    let pattern = Pattern { cols, rows, square_mm: config.board.square_mm };
    let hint = nalgebra::Point3::from(config.camera.position_hint_mm);
    let fresh = registration::register(&gray, &calib.intrinsics, &pattern, &config.robot_from_board(), &hint);
    let path = &config.camera.extrinsics;
    match (fresh, register) {
        (Ok(reg), true) => {
            let board_light = board_light_of(photo, &calib.intrinsics, &reg.camera_from_board, &pattern)?;
            for w in board_light.iter().flat_map(reference_warnings) {
                log(&format!("warning: {w}"));
            }
            let file = ExtrinsicsFile {
                camera_from_board: reg.camera_from_board,
                reprojection_error: reg.rms_px,
                board_light,
                robot_from_camera: None,
            };
            storage::save_extrinsics(path, &file)?;
            log(&format!(
                "registered the camera again ({:.2} px) with the board's light as the white reference; wrote {}",
                reg.rms_px,
                path.display()
            ));
            if let Some(w) = reg.hint_warning() {
                log(&format!("warning: {w}"));
            }
            Ok(())
        }
        (Err(e), true) => Err(e.context("--register: the first photo must show the whole, empty board")),
        (Ok(reg), false) => {
            let stored = storage::load_extrinsics(path)?;
            let delta = stored.camera_from_board.inverse() * reg.camera_from_board;
            let (mm, deg) = (delta.translation.vector.norm(), delta.rotation.angle().to_degrees());
            if mm > AGREE_MM || deg > AGREE_DEG {
                // A board turned end for end about its normal: the stored registration has its origin elsewhere.
                let turned = (deg - 180.0).abs() < 2.0 && delta.rotation.axis().is_some_and(|a| a.z.abs() > 0.99);
                return Err(InputError(format!(
                    "{}: the camera or the board has moved since it was registered ({mm:.1} mm, {deg:.2} deg from \
                     what the camera sees now{}); run with --register on an empty board",
                    path.display(),
                    if turned { ": the stored registration has the board's origin at its opposite corner" } else { "" }
                ))
                .into());
            }
            log(&format!("registration checked: within {mm:.1} mm and {deg:.2} deg of {}", path.display()));
            Ok(())
        }
        (Err(e), false) => {
            storage::load_extrinsics(path)?;
            log(&format!(
                "note: {} could not be checked against this photo ({e:#}; objects on the board?)",
                path.display()
            ));
            Ok(())
        }
    }
}
