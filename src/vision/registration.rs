//! The camera's pose from one photo of the board lying on the table: the corners put in the board's order by its
//! physical origin ([`super::origin`]), planar PnP (IPPE), refined by Levenberg-Marquardt. Where the board's own
//! squares cannot choose its origin (a symmetric board), the reading that puts the camera nearest where the config
//! says it roughly is wins, if it wins clearly; where they can, the hint only warns.
//! A pose far from the hint that no reading of the board explains is refused: the calibration, the board's pose in
//! the config or the hint is wrong, and registering anyway would send the arm to wrong places.

use super::board::{self, Corners, Detector, Pattern};
use super::calibration::view_error;
use super::origin::{self, Orientation};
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
    /// The inner corners in the board's order: corner (i, j), at (i, j) squares along x and y from the origin, at
    /// index j * cols + i (pixels).
    pub corners_px: Vec<Point2<f64>>,
    /// Which detector found them.
    pub detector: Detector,
    /// The detector listed the corners in another order than the board's (from another corner, or along other
    /// axes); they were put in the board's order.
    pub reordered: bool,
    /// What chose the origin among the corners that could be it.
    pub origin_from: OriginFrom,
    /// The smallest grey-level difference by which a corner square was told black or white (None: none was).
    pub contrast_grey: Option<f64>,
    /// How far the camera is from `camera.position_hint_mm` (mm): large means the hint or the board's pose in the
    /// config is off.
    pub hint_distance_mm: f64,
    /// How far the camera would be from the hint were the origin at the opposite corner (the board turned 180
    /// degrees; mm).
    pub turned_hint_distance_mm: f64,
}

/// What chose the board's origin.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OriginFrom {
    /// The colours of the corner squares: the only corner that meets the definition (an asymmetric board).
    Squares,
    /// The camera hint, between corners that all meet the definition (a symmetric board).
    Hint,
}

impl OriginFrom {
    pub fn name(self) -> &'static str {
        match self {
            OriginFrom::Squares => "squares",
            OriginFrom::Hint => "hint",
        }
    }
}

/// A camera further than this from `camera.position_hint_mm` is worth a warning (mm).
pub const HINT_WARN_MM: f64 = 150.0;

/// On a symmetric board, the reading nearest the hint must be nearer than every other by this much (mm).
pub const HINT_MARGIN_MM: f64 = 100.0;

impl Registration {
    /// A warning when the camera is far from the hint, naming the distance: the config's board pose or hint is off
    /// (never a reason to turn an asymmetric board's origin).
    pub fn hint_warning(&self) -> Option<String> {
        if self.hint_distance_mm <= HINT_WARN_MM {
            return None;
        }
        let d = self.hint_distance_mm;
        Some(match self.origin_from {
            OriginFrom::Squares => {
                let mut text = format!(
                    "the camera is {d:.0} mm from camera.position_hint_mm. The board's origin is where its squares \
                     put it (the corner diagonal to its black corner square: `sorter register --annotate` shows it), \
                     so camera.position_hint_mm or board.robot_from_board is off"
                );
                if self.turned_hint_distance_mm < d {
                    text += &format!(
                        "; with the origin at the opposite corner the camera would be {:.0} mm from the hint: was \
                         board.robot_from_board measured from that corner?",
                        self.turned_hint_distance_mm
                    );
                }
                text
            }
            OriginFrom::Hint => {
                format!("the camera is {d:.0} mm from camera.position_hint_mm; check the board's pose in the config")
            }
        })
    }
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
/// `camera_hint_robot_mm` is roughly where the camera is in the robot frame, which chooses between the corners of
/// a symmetric board that could be its origin. Refuses a pose that puts the camera under the table or behind the
/// board.
pub fn register(
    gray: &Mat,
    intrinsics: &Intrinsics,
    pattern: &Pattern,
    robot_from_board: &Isometry3<f64>,
    camera_hint_robot_mm: &Point3<f64>,
) -> Result<Registration> {
    check_size(gray, intrinsics)?;
    let Some(found) = board::find_corners(gray, pattern)? else {
        return Err(VisionError::NoBoard { pattern: pattern.to_string() });
    };
    register_corners(gray, &found, intrinsics, pattern, robot_from_board, camera_hint_robot_mm)
}

fn check_size(gray: &Mat, intrinsics: &Intrinsics) -> Result<()> {
    let (w, h) = (gray.cols() as u32, gray.rows() as u32);
    if (w, h) != (intrinsics.width, intrinsics.height) {
        return Err(VisionError::SizeMismatch { photo: (w, h), calibration: (intrinsics.width, intrinsics.height) });
    }
    Ok(())
}

/// One reading's pose of the camera.
#[derive(Clone)]
struct Solution {
    /// Index of the reading.
    reading: usize,
    pose: Isometry3<f64>,
    rms_px: f64,
    camera_in_robot: Point3<f64>,
}

/// As [`register`], with the corners already found in `gray` by either detector, in its order.
pub fn register_corners(
    gray: &Mat,
    found: &Corners,
    intrinsics: &Intrinsics,
    pattern: &Pattern,
    robot_from_board: &Isometry3<f64>,
    camera_hint_robot_mm: &Point3<f64>,
) -> Result<Registration> {
    check_size(gray, intrinsics)?;
    let Orientation { readings, contrast_grey, .. } = origin::orient(gray, pattern, found)?;
    let object = pattern.object_points();
    let mut all = Vec::new();
    for (k, reading) in readings.iter().enumerate() {
        for (pose, err) in candidates(intrinsics, &object, &reading.corners_px)? {
            all.push((k, pose, err));
        }
    }
    let best_err = all.iter().map(|c| c.2).fold(f64::INFINITY, f64::min);
    let mut refusals = Vec::new();
    // Per reading, its best pose that is physically possible.
    let mut best: Vec<Option<Solution>> = vec![None; readings.len()];
    for (reading, pose, rms_px) in all {
        // IPPE's second solution of a plane is usually a mirror with a clearly larger error.
        if rms_px > 2.0 * best_err + 0.05 {
            continue;
        }
        let in_board = pose.inverse() * Point3::origin();
        let camera_in_robot = robot_from_board * in_board;
        if camera_in_robot.z <= 0.0 {
            refusals.push(format!("camera under the table (z = {:.0} mm)", camera_in_robot.z));
            continue;
        }
        // The board's visible face looks along its -z (its z points into the table).
        if in_board.z >= 0.0 {
            refusals.push("camera behind the board".to_string());
            continue;
        }
        if best[reading].as_ref().is_none_or(|b| rms_px < b.rms_px) {
            best[reading] = Some(Solution { reading, pose, rms_px, camera_in_robot });
        }
    }
    let mut solutions: Vec<Solution> = best.into_iter().flatten().collect();
    if solutions.is_empty() {
        refusals.sort();
        refusals.dedup();
        return Err(VisionError::PoseRefused { reasons: refusals });
    }
    let distance = |c: &Point3<f64>| (c - camera_hint_robot_mm).norm();
    solutions.sort_by(|a, b| distance(&a.camera_in_robot).total_cmp(&distance(&b.camera_in_robot)));
    let Solution { reading, pose, rms_px, camera_in_robot } = solutions[0].clone();
    // The same camera seen from the board's opposite corner: (x, y) -> (far - x, far - y). For a symmetric board
    // that is the other reading's camera.
    let far = |n: u32| f64::from(n - 1) * pattern.square_mm;
    let in_board = pose.inverse() * Point3::origin();
    let turned =
        robot_from_board * Point3::new(far(pattern.cols) - in_board.x, far(pattern.rows) - in_board.y, in_board.z);
    let hint_distance_mm = distance(&camera_in_robot);
    let turned_hint_distance_mm = distance(&turned);
    // A hint may be rough, or name the opposite corner (a warning, below), but a camera far from it either way
    // means the calibration, the board's pose or the hint is wrong.
    if hint_distance_mm.min(turned_hint_distance_mm) > MAX_HINT_DISTANCE_MM {
        let p = camera_in_robot;
        return Err(VisionError::FarFromHint {
            distance_mm: hint_distance_mm,
            camera_mm: [p.x, p.y, p.z],
            limit_mm: MAX_HINT_DISTANCE_MM,
        });
    }
    if let [first, second, ..] = solutions.as_slice() {
        let (first, second) = (first.camera_in_robot, second.camera_in_robot);
        if distance(&second) - distance(&first) < HINT_MARGIN_MM {
            return Err(VisionError::AmbiguousOrigin {
                pattern: pattern.to_string(),
                cameras_mm: [[first.x, first.y, first.z], [second.x, second.y, second.z]],
                distances_mm: [distance(&first), distance(&second)],
                margin_mm: HINT_MARGIN_MM,
            });
        }
    }
    let reading = &readings[reading];
    Ok(Registration {
        camera_from_board: pose,
        rms_px,
        camera_in_robot_mm: camera_in_robot,
        corners_px: reading.corners_px.clone(),
        detector: found.detector,
        reordered: reading.symmetry != origin::Symmetry::AS_DETECTED,
        origin_from: if readings.len() == 1 { OriginFrom::Squares } else { OriginFrom::Hint },
        contrast_grey,
        hint_distance_mm,
        turned_hint_distance_mm,
    })
}

/// The farthest a registered camera may be from `camera.position_hint_mm` (mm): a hint is rough, but not by more
/// than the arm's whole reach.
pub const MAX_HINT_DISTANCE_MM: f64 = 500.0;
