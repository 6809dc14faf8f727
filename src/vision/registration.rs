//! The camera's pose from one photo of the board lying on the table: planar PnP (IPPE), refined by
//! Levenberg-Marquardt, with the 180-degree ambiguity of a symmetric board resolved from where the config says
//! the camera roughly is, never by a silent flip. A pose far from there is refused: the calibration, the board's
//! pose in the config or the hint is wrong, and registering anyway would send the arm to wrong places.

use super::board::{self, Pattern};
use super::calibration::view_error;
use super::{Result, VisionError};
use crate::projection::Intrinsics;
use nalgebra::{Isometry3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use opencv::calib3d;
use opencv::core::{Mat, Point2f, Point3f, TermCriteria, TermCriteria_Type, Vector};
use opencv::prelude::*;

/// A registered camera.
#[derive(Clone, Debug, PartialEq)]
pub struct Registration {
    pub camera_from_board: Isometry3<f64>,
    /// RMS reprojection error of the board's corners (px).
    pub rms_px: f64,
    /// The camera's centre in the robot frame (mm).
    pub camera_in_robot_mm: Point3<f64>,
    /// The detector reported the corners from the board's far end; they were reordered to match the config.
    pub reordered: bool,
    /// How far the camera is from the configured hint (mm): large means the config or the board is off.
    pub hint_distance_mm: f64,
}

/// Planar PnP candidates for corners in `order`: IPPE's solutions, each refined, with its error.
fn candidates(
    intrinsics: &Intrinsics,
    object: &[Point3<f64>],
    corners: &[Point2<f64>],
) -> Result<Vec<(Isometry3<f64>, f64)>> {
    // Undistort to normalised coordinates with the model itself (pinhole or fisheye alike), then solve with an
    // identity camera matrix.
    let normalised: Vector<Point2f> = corners
        .iter()
        .map(|c| {
            intrinsics
                .undistort(intrinsics.normalized_of_pixel(*c))
                .map(|n| Point2f::new(n.x as f32, n.y as f32))
                .map_err(|e| VisionError::Lens { pixel: (c.x, c.y), reason: e.to_string() })
        })
        .collect::<Result<_>>()?;
    let obj: Vector<Point3f> = object.iter().map(|p| Point3f::new(p.x as f32, p.y as f32, 0.0)).collect();
    let eye = Mat::from_slice_2d(&[[1.0f64, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])?;
    let none = Mat::default();
    let mut rvecs = Vector::<Mat>::new();
    let mut tvecs = Vector::<Mat>::new();
    let mut errs = Mat::default();
    calib3d::solve_pnp_generic(
        &obj,
        &normalised,
        &eye,
        &none,
        &mut rvecs,
        &mut tvecs,
        false,
        calib3d::SolvePnPMethod::SOLVEPNP_IPPE,
        &none,
        &none,
        &mut errs,
    )?;
    let criteria = TermCriteria::new(TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32, 100, 1e-12)?;
    let mut out = Vec::new();
    for (mut r, mut t) in rvecs.iter().zip(tvecs.iter()) {
        calib3d::solve_pnp_refine_lm(&obj, &normalised, &eye, &none, &mut r, &mut t, criteria)?;
        let rv = r.data_typed::<f64>()?;
        let tv = t.data_typed::<f64>()?;
        let rot = Rotation3::from_scaled_axis(Vector3::new(rv[0], rv[1], rv[2]));
        let pose =
            Isometry3::from_parts(Translation3::new(tv[0], tv[1], tv[2]), UnitQuaternion::from_rotation_matrix(&rot));
        out.push((pose, view_error(intrinsics, &pose, object, corners)));
    }
    Ok(out)
}

/// The pose of the camera from one grayscale photo of the board. `robot_from_board` is the configured board pose;
/// `camera_hint_robot_mm` is roughly where the camera is in the robot frame, which decides which end of a
/// symmetric board is its origin. Refuses a pose that puts the camera under the table or behind the board.
pub fn register(
    gray: &Mat,
    intrinsics: &Intrinsics,
    pattern: &Pattern,
    robot_from_board: &Isometry3<f64>,
    camera_hint_robot_mm: &Point3<f64>,
) -> Result<Registration> {
    let (w, h) = (gray.cols() as u32, gray.rows() as u32);
    if (w, h) != (intrinsics.width, intrinsics.height) {
        return Err(VisionError::SizeMismatch { photo: (w, h), calibration: (intrinsics.width, intrinsics.height) });
    }
    let Some(found) = board::find_corners(gray, pattern)? else {
        return Err(VisionError::NoBoard { pattern: pattern.to_string() });
    };
    let object = pattern.object_points();
    let mut options = vec![(false, found.points.clone())];
    if pattern.is_symmetric() {
        options.push((true, found.points.iter().rev().copied().collect()));
    }
    let mut all = Vec::new();
    for (reordered, corners) in &options {
        for (pose, err) in candidates(intrinsics, &object, corners)? {
            all.push((pose, err, *reordered));
        }
    }
    let best_err = all.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
    let mut refusals = Vec::new();
    let mut chosen: Option<(Registration, f64)> = None;
    for (pose, err, reordered) in all {
        // IPPE's second solution of a plane is usually a mirror with a clearly larger error.
        if err > 2.0 * best_err + 0.05 {
            continue;
        }
        let board_from_camera = pose.inverse();
        let in_board = board_from_camera * Point3::origin();
        let in_robot = robot_from_board * in_board;
        if in_robot.z <= 0.0 {
            refusals.push(format!("camera under the table (z = {:.0} mm)", in_robot.z));
            continue;
        }
        // The board's visible face looks along its -z (its z points into the table).
        if in_board.z >= 0.0 {
            refusals.push("camera behind the board".to_string());
            continue;
        }
        let distance = (in_robot - camera_hint_robot_mm).norm();
        let reg = Registration {
            camera_from_board: pose,
            rms_px: err,
            camera_in_robot_mm: in_robot,
            reordered,
            hint_distance_mm: distance,
        };
        if chosen.as_ref().is_none_or(|(_, d)| distance < *d) {
            chosen = Some((reg, distance));
        }
    }
    refusals.sort();
    refusals.dedup();
    let reg = chosen.map(|(r, _)| r).ok_or(VisionError::PoseRefused { reasons: refusals })?;
    if reg.hint_distance_mm > MAX_HINT_DISTANCE_MM {
        let p = reg.camera_in_robot_mm;
        return Err(VisionError::FarFromHint {
            distance_mm: reg.hint_distance_mm,
            camera_mm: [p.x, p.y, p.z],
            limit_mm: MAX_HINT_DISTANCE_MM,
        });
    }
    Ok(reg)
}

/// The farthest a registered camera may be from `camera.position_hint_mm` (mm): a hint is rough, but not by more
/// than the arm's whole reach.
pub const MAX_HINT_DISTANCE_MM: f64 = 500.0;
