//! Start-up checks of a real cell before anything moves: the stored registration must agree with what the camera
//! sees now (a bumped camera or board would send the arm to the wrong places), or be made again, or be trusted
//! unchecked, on request.

use super::tuning::{AGREE_DEG, AGREE_MM};
use crate::config::Config;
use crate::vision::board::Pattern;
use crate::vision::registration;
use crate::vision::storage::{self, CameraFile, ExtrinsicsFile};
use crate::vision::white_balance::{board_light_of, reference_warnings};
use anyhow::Result;
use opencv::core::Mat;
use opencv::imgproc;
use std::path::PathBuf;

/// Why the start-up check refuses to move the arm on the stored registration.
#[derive(Debug, Clone, PartialEq)]
pub enum RegistrationRefused {
    /// It disagrees with what the camera sees now: the camera or the board has moved (`turned`: the board end for
    /// end, so the stored registration has the origin at its opposite corner).
    Moved { path: PathBuf, mm: f64, deg: f64, turned: bool },
    /// The first photo cannot check it (the board hidden or not found: `why`).
    Unchecked { path: PathBuf, why: String },
}

impl std::fmt::Display for RegistrationRefused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RegistrationRefused::Moved { path, mm, deg, turned } => write!(
                f,
                "{}: the camera or the board has moved since it was registered ({mm:.1} mm, {deg:.2} deg from what \
                 the camera sees now{}); run with --register on an empty board",
                path.display(),
                if *turned { ": the stored registration has the board's origin at its opposite corner" } else { "" }
            ),
            RegistrationRefused::Unchecked { path, why } => write!(
                f,
                "{} cannot be checked against the first photo ({why}; objects on the board?), and nothing moves on \
                 an unchecked registration: clear the board, or run with --register on the empty board, or pass \
                 --skip-registration-check to trust it as it is",
                path.display()
            ),
        }
    }
}

impl std::error::Error for RegistrationRefused {}

/// What the start-up does with the stored registration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Registration {
    /// Check it against the first photo, which must show the whole board (`sorter run --port`).
    Check,
    /// Register again from the first photo (of the whole, empty board) and save it (`--register`).
    Register,
    /// Trust it unchecked (`--skip-registration-check`).
    Trust,
}

/// Registers the camera from `photo` (the board's origin found as `sorter register` finds it) and compares with
/// `camera.extrinsics`; with [`Registration::Register`], saves the fresh one instead; with [`Registration::Trust`],
/// only loads the stored one. A photo in which the board or its corner squares are hidden (by objects on it) cannot
/// check anything, and nothing may move on an unchecked registration unless the user said so: that is an
/// [`RegistrationRefused`] saying why and what to do.
pub fn check_registration(
    config: &Config,
    calib: &CameraFile,
    photo: &Mat,
    mode: Registration,
    log: &mut dyn FnMut(&str),
) -> Result<()> {
    let path = &config.camera.extrinsics;
    if mode == Registration::Trust {
        storage::load_extrinsics(path)?;
        log(&format!("note: {} not checked against the camera (--skip-registration-check)", path.display()));
        return Ok(());
    }
    let register = mode == Registration::Register;
    let mut gray = Mat::default();
    imgproc::cvt_color(photo, &mut gray, imgproc::COLOR_BGR2GRAY, 0)?;
    let [cols, rows] = config.board.inner_corners;
    let pattern = Pattern { cols, rows, square_mm: config.board.square_mm };
    let hint = nalgebra::Point3::from(config.camera.position_hint_mm);
    let fresh = registration::register(&gray, &calib.intrinsics, &pattern, &config.robot_from_board(), &hint);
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
        (Err(e), true) => {
            Err(anyhow::Error::from(e).context("--register: the first photo must show the whole, empty board"))
        }
        (Ok(reg), false) => {
            let stored = storage::load_extrinsics(path)?;
            let delta = stored.camera_from_board.inverse() * reg.camera_from_board;
            let (mm, deg) = (delta.translation.vector.norm(), delta.rotation.angle().to_degrees());
            if mm > AGREE_MM || deg > AGREE_DEG {
                // A board turned end for end about its normal: the stored registration has its origin elsewhere.
                let turned = (deg - 180.0).abs() < 2.0 && delta.rotation.axis().is_some_and(|a| a.z.abs() > 0.99);
                return Err(RegistrationRefused::Moved { path: path.clone(), mm, deg, turned }.into());
            }
            log(&format!("registration checked: within {mm:.1} mm and {deg:.2} deg of {}", path.display()));
            Ok(())
        }
        (Err(e), false) => {
            storage::load_extrinsics(path)?;
            Err(RegistrationRefused::Unchecked { path: path.clone(), why: format!("{e:#}") }.into())
        }
    }
}
