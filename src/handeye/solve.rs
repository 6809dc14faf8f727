//! The hand-eye solver: the camera's pose in the robot frame from photos of a marker the arm holds, jointly with
//! the marker's offset from the grasp point; and the board's pose from corners touched with the fingertips.
//!
//! Pure math, no I/O. Each sighting pairs the tool frame (forward kinematics of the joints read at rest) with the
//! pixel of the marker's centre. The marker sits at an unknown but fixed point `offset` of the tool frame, so its
//! robot-frame position at pose i is `robot_from_tool_i * offset`. A first camera pose comes from PnP (SQPnP on
//! undistorted coordinates, the offset taken as zero); Levenberg-Marquardt then refines the camera pose and the
//! offset together over all sightings, first with a Huber loss so that a bad sighting cannot drag the fit, then
//! plainly over the sightings that agree. A result is refused, with the reason, when too few sightings remain, when
//! the residuals are too large, when the marker is not where a held ball can be, or when the poses leave the board's
//! pose too uncertain (predicted from the fit's Jacobian at a nominal detection noise).

use crate::projection::Intrinsics;
use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use opencv::calib3d;
use opencv::core::{Mat, Point2d, Point3d, Vector};
use opencv::prelude::*;
use std::fmt;

/// One photo of the held marker.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sighting {
    /// The tool frame in the robot frame (x along the hand, origin at the grasp point), from the joints at rest.
    pub robot_from_tool: Isometry3<f64>,
    /// The marker centre's pixel (the image of the sphere's centre, not of its silhouette's).
    pub pixel: Point2<f64>,
}

/// What a result must meet to be trusted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Sightings needed (after outliers are set aside).
    pub min_sightings: usize,
    /// Mean and largest reprojection residual (px).
    pub mean_px: f64,
    pub max_px: f64,
    /// Mean and largest distance (mm) between a marker's position and its sighting's ray.
    pub mean_mm: f64,
    pub max_mm: f64,
    /// A sighting this far (px) from the fit, and several times the median residual, is an outlier.
    pub outlier_px: f64,
    /// The marker's centre may be this far from the grasp point (mm).
    pub max_offset_mm: f64,
    /// Detection noise (px) assumed, at least, when predicting how uncertain the result is.
    pub noise_px: f64,
    /// The board's predicted uncertainty (one standard deviation) may be at most this (mm, deg).
    pub board_sigma_mm: f64,
    pub board_sigma_deg: f64,
    /// ...and the offset's (mm).
    pub offset_sigma_mm: f64,
}

/// The solved camera.
#[derive(Clone, Debug, PartialEq)]
pub struct Solution {
    pub camera_from_robot: Isometry3<f64>,
    /// The board's pose in the robot frame: the camera's pose composed with the registration's `camera_from_board`.
    pub robot_from_board: Isometry3<f64>,
    /// The marker's centre in the tool frame (mm).
    pub offset_mm: Vector3<f64>,
    /// Per sighting, in the order given.
    pub residuals: Vec<Residual>,
    /// Predicted one-sigma uncertainties at the fit's noise (or `noise_px`, if larger).
    pub uncertainty: Uncertainty,
}

/// How far one sighting is from the fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Residual {
    /// Between the measured pixel and the marker's projection.
    pub px: f64,
    /// Between the marker's robot-frame position and the ray through the measured pixel.
    pub mm: f64,
    /// Set aside as an outlier (not in the fit).
    pub outlier: bool,
}

/// Predicted one-sigma uncertainties of a solution.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Uncertainty {
    /// The board origin's position (mm, root sum of squares over the axes) and its rotation (deg).
    pub board_mm: f64,
    pub board_deg: f64,
    /// The camera centre (mm).
    pub camera_mm: f64,
    /// The marker's offset in the hand (mm).
    pub offset_mm: f64,
}

/// Why a result is not trusted.
#[derive(Clone, Debug, PartialEq)]
pub enum Refusal {
    /// Too few sightings, of how many were given, with how many set aside.
    TooFew { usable: usize, given: usize, outliers: usize, needed: usize },
    /// The marker positions span too little across their main direction (mm).
    Collinear { across_mm: f64 },
    /// The fit has no unique solution (the poses do not pin it down).
    Degenerate,
    /// PnP found no starting pose.
    NoStart(String),
    /// A residual statistic over its limit: which, value, limit, unit.
    Residuals { what: &'static str, value: f64, limit: f64, unit: &'static str },
    /// The marker is farther from the grasp point than a held ball can be (mm).
    Offset { mm: f64, limit: f64 },
    /// Predicted uncertainty over its limit: of what, value, limit, unit, and the advice.
    Spread { what: &'static str, value: f64, limit: f64, unit: &'static str, advice: &'static str },
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Refusal::TooFew { usable, given, outliers, needed } => write!(
                f,
                "the marker was usable in {usable} of {given} poses ({outliers} set aside as outliers); at least \
                 {needed} are needed"
            ),
            Refusal::Collinear { across_mm } => write!(
                f,
                "the marker positions lie nearly on a line (they spread {across_mm:.1} mm across it): the camera's \
                 pose cannot be told from them"
            ),
            Refusal::Degenerate => write!(f, "the poses do not determine the camera's pose (the fit is singular)"),
            Refusal::NoStart(why) => write!(f, "no starting pose for the camera: {why}"),
            Refusal::Residuals { what, value, limit, unit } => write!(
                f,
                "the {what} residual is {value:.2} {unit}, over the {limit} {unit} allowed: the marker was misread in \
                 some photos, or the arm or the calibration is off"
            ),
            Refusal::Offset { mm, limit } => write!(
                f,
                "the marker's centre comes out {mm:.1} mm from the grasp point (at most {limit} mm for a ball held \
                 between the fingers): is it held there, and is it the configured marker?"
            ),
            Refusal::Spread { what, value, limit, unit, advice } => {
                write!(f, "the poses leave {what} uncertain by {value:.3} {unit} (at most {limit} {unit}): {advice}")
            }
        }
    }
}

impl std::error::Error for Refusal {}

/// Parameters of the fit: a small rotation and translation applied to the camera (in its own frame), and the
/// marker's offset.
const PARAMS: usize = 9;
/// A residual of a point that does not project (behind the camera), px.
const NO_PROJECTION_PX: f64 = 1e3;
/// Huber's threshold for the first, robust pass (px).
const HUBER_PX: f64 = 2.0;
/// Outliers: over `outlier_px` and this many times the median residual.
const OUTLIER_MEDIANS: f64 = 4.0;
/// Marker positions must spread at least this much (RMS, mm) across their main direction.
const MIN_ACROSS_MM: f64 = 10.0;

/// The camera's pose from `sightings` of the held marker, and with `camera_from_board` (the registration) the
/// board's; or why the result cannot be trusted.
pub fn solve(
    intrinsics: &Intrinsics,
    sightings: &[Sighting],
    camera_from_board: &Isometry3<f64>,
    limits: &Limits,
) -> Result<Solution, Refusal> {
    let given = sightings.len();
    let too_few = |usable, outliers| Refusal::TooFew { usable, given, outliers, needed: limits.min_sightings };
    if given < limits.min_sightings.max(4) {
        return Err(too_few(given, 0));
    }
    let positions: Vec<Point3<f64>> = sightings.iter().map(|s| s.robot_from_tool * Point3::origin()).collect();
    let across_mm = spread_across_mm(&positions);
    if across_mm < MIN_ACROSS_MM {
        return Err(Refusal::Collinear { across_mm });
    }
    let start = pnp(intrinsics, sightings)?;
    let mut fit = Fit { camera_from_robot: start, offset: Vector3::zeros() };
    let all: Vec<usize> = (0..given).collect();
    fit = levenberg_marquardt(intrinsics, sightings, &all, fit, Some(HUBER_PX));
    // Outliers: far from the robust fit, and far beyond the typical residual.
    let first: Vec<f64> = sightings.iter().map(|s| fit.pixel_residual(intrinsics, s)).collect();
    let limit = limits.outlier_px.max(OUTLIER_MEDIANS * median(&first));
    let inliers: Vec<usize> = all.iter().copied().filter(|&i| first[i] <= limit).collect();
    let outliers = given - inliers.len();
    if inliers.len() < limits.min_sightings {
        return Err(too_few(inliers.len(), outliers));
    }
    fit = levenberg_marquardt(intrinsics, sightings, &inliers, fit, None);
    let residuals: Vec<Residual> = sightings
        .iter()
        .enumerate()
        .map(|(i, s)| Residual {
            px: fit.pixel_residual(intrinsics, s),
            mm: fit.ray_residual_mm(intrinsics, s),
            outlier: !inliers.contains(&i),
        })
        .collect();
    let used: Vec<&Residual> = residuals.iter().filter(|r| !r.outlier).collect();
    let mean = |f: fn(&Residual) -> f64| used.iter().map(|r| f(r)).sum::<f64>() / used.len() as f64;
    let max = |f: fn(&Residual) -> f64| used.iter().map(|r| f(r)).fold(0.0, f64::max);
    let checks = [
        ("mean", mean(|r| r.px), limits.mean_px, "px"),
        ("largest", max(|r| r.px), limits.max_px, "px"),
        ("mean", mean(|r| r.mm), limits.mean_mm, "mm"),
        ("largest", max(|r| r.mm), limits.max_mm, "mm"),
    ];
    for (what, value, limit, unit) in checks {
        // A NaN is over every limit.
        if value.is_nan() || value > limit {
            return Err(Refusal::Residuals { what, value, limit, unit });
        }
    }
    if fit.offset.norm() > limits.max_offset_mm {
        return Err(Refusal::Offset { mm: fit.offset.norm(), limit: limits.max_offset_mm });
    }
    let rms = (used.iter().map(|r| r.px * r.px).sum::<f64>() / used.len() as f64).sqrt();
    let uncertainty = uncertainty(intrinsics, sightings, &inliers, &fit, camera_from_board, rms.max(limits.noise_px))?;
    let spread = [
        (
            "the marker's offset in the hand",
            uncertainty.offset_mm,
            limits.offset_sigma_mm,
            "mm",
            "vary the hand's pitch and the base angle more between poses",
        ),
        (
            "the board's position",
            uncertainty.board_mm,
            limits.board_sigma_mm,
            "mm",
            "spread the poses wider over the camera's view and over more heights",
        ),
        (
            "the board's rotation",
            uncertainty.board_deg,
            limits.board_sigma_deg,
            "deg",
            "spread the poses wider over the camera's view and over more heights",
        ),
    ];
    for (what, value, limit, unit, advice) in spread {
        if value.is_nan() || value > limit {
            return Err(Refusal::Spread { what, value, limit, unit, advice });
        }
    }
    Ok(Solution {
        camera_from_robot: fit.camera_from_robot,
        robot_from_board: fit.camera_from_robot.inverse() * camera_from_board,
        offset_mm: fit.offset,
        residuals,
        uncertainty,
    })
}

/// The RMS spread (mm) of points across their main direction: the second singular value of the centred points
/// over the square root of their count (0 for points on a line).
fn spread_across_mm(points: &[Point3<f64>]) -> f64 {
    let n = points.len() as f64;
    let mean = points.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n;
    let mut scatter = Matrix3::zeros();
    for p in points {
        let d = p.coords - mean;
        scatter += d * d.transpose();
    }
    let mut eigen: Vec<f64> = scatter.symmetric_eigenvalues().iter().copied().collect();
    eigen.sort_by(|a, b| b.total_cmp(a));
    (eigen[1].max(0.0) / n).sqrt()
}

fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// A camera pose and marker offset being fitted.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Fit {
    camera_from_robot: Isometry3<f64>,
    offset: Vector3<f64>,
}

impl Fit {
    /// This fit moved by parameters `x`: rotation vector and translation in the camera frame, then the offset.
    fn moved(&self, x: &[f64]) -> Fit {
        let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(x[0], x[1], x[2]));
        let step = Isometry3::from_parts(Translation3::new(x[3], x[4], x[5]), rotation);
        Fit { camera_from_robot: step * self.camera_from_robot, offset: self.offset + Vector3::new(x[6], x[7], x[8]) }
    }

    /// The marker's robot-frame position at a sighting.
    fn marker(&self, s: &Sighting) -> Point3<f64> {
        s.robot_from_tool * Point3::from(self.offset)
    }

    /// The predicted pixel minus the measured one.
    fn pixel_error(&self, intrinsics: &Intrinsics, s: &Sighting) -> Option<nalgebra::Vector2<f64>> {
        intrinsics.project(&(self.camera_from_robot * self.marker(s))).ok().map(|p| p - s.pixel)
    }

    fn pixel_residual(&self, intrinsics: &Intrinsics, s: &Sighting) -> f64 {
        self.pixel_error(intrinsics, s).map_or(NO_PROJECTION_PX, |e| e.norm())
    }

    /// The distance (mm) from the marker to the ray through the measured pixel.
    fn ray_residual_mm(&self, intrinsics: &Intrinsics, s: &Sighting) -> f64 {
        let Ok(ray) = intrinsics.unproject(s.pixel) else { return f64::INFINITY };
        let p = (self.camera_from_robot * self.marker(s)).coords;
        (p - ray.into_inner() * p.dot(&ray)).norm()
    }

    /// The stacked pixel errors of `used` (2 per sighting), each weighted (Huber) if `huber_px` is given.
    fn errors(
        &self,
        intrinsics: &Intrinsics,
        sightings: &[Sighting],
        used: &[usize],
        huber_px: Option<f64>,
    ) -> DVector<f64> {
        let mut e = DVector::zeros(2 * used.len());
        for (k, &i) in used.iter().enumerate() {
            let v = self.pixel_error(intrinsics, &sightings[i]).unwrap_or(nalgebra::Vector2::repeat(NO_PROJECTION_PX));
            let w = match huber_px {
                Some(h) if v.norm() > h => (h / v.norm()).sqrt(),
                _ => 1.0,
            };
            e[2 * k] = v.x * w;
            e[2 * k + 1] = v.y * w;
        }
        e
    }

    /// The Jacobian of `errors` in the parameters, by central differences.
    fn jacobian(
        &self,
        intrinsics: &Intrinsics,
        sightings: &[Sighting],
        used: &[usize],
        huber_px: Option<f64>,
    ) -> DMatrix<f64> {
        let mut j = DMatrix::zeros(2 * used.len(), PARAMS);
        for p in 0..PARAMS {
            // Radians for the rotation, mm for the rest.
            let h = if p < 3 { 1e-7 } else { 1e-5 };
            let mut x = [0.0; PARAMS];
            x[p] = h;
            let plus = self.moved(&x).errors(intrinsics, sightings, used, huber_px);
            x[p] = -h;
            let minus = self.moved(&x).errors(intrinsics, sightings, used, huber_px);
            j.set_column(p, &((plus - minus) / (2.0 * h)));
        }
        j
    }
}

/// The starting camera pose: SQPnP on the grasp points (offset zero) against the undistorted pixels.
fn pnp(intrinsics: &Intrinsics, sightings: &[Sighting]) -> Result<Isometry3<f64>, Refusal> {
    let fail = |e: String| Refusal::NoStart(e);
    let mut object = Vector::<Point3d>::new();
    let mut image = Vector::<Point2d>::new();
    for s in sightings {
        let p = s.robot_from_tool * Point3::origin();
        let n = intrinsics.undistort(intrinsics.normalized_of_pixel(s.pixel)).map_err(|e| fail(e.to_string()))?;
        object.push(Point3d::new(p.x, p.y, p.z));
        image.push(Point2d::new(n.x, n.y));
    }
    let run = || -> opencv::Result<Option<Isometry3<f64>>> {
        let eye = Mat::from_slice_2d(&[[1.0f64, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])?;
        let (mut r, mut t) = (Mat::default(), Mat::default());
        let solved = calib3d::solve_pnp(
            &object,
            &image,
            &eye,
            &Mat::default(),
            &mut r,
            &mut t,
            false,
            calib3d::SolvePnPMethod::SOLVEPNP_SQPNP as i32,
        )?;
        if !solved {
            return Ok(None);
        }
        let (rv, tv) = (r.data_typed::<f64>()?, t.data_typed::<f64>()?);
        let rotation = Rotation3::from_scaled_axis(Vector3::new(rv[0], rv[1], rv[2]));
        Ok(Some(Isometry3::from_parts(
            Translation3::new(tv[0], tv[1], tv[2]),
            UnitQuaternion::from_rotation_matrix(&rotation),
        )))
    };
    run().map_err(|e| fail(e.to_string()))?.ok_or_else(|| fail("PnP found no solution".into()))
}

/// Levenberg-Marquardt on the sightings `used`, from `fit`.
fn levenberg_marquardt(
    intrinsics: &Intrinsics,
    sightings: &[Sighting],
    used: &[usize],
    mut fit: Fit,
    huber_px: Option<f64>,
) -> Fit {
    let cost = |f: &Fit| f.errors(intrinsics, sightings, used, huber_px).norm_squared();
    let mut lambda = 1e-3;
    let mut current = cost(&fit);
    for _ in 0..100 {
        let e = fit.errors(intrinsics, sightings, used, huber_px);
        let j = fit.jacobian(intrinsics, sightings, used, huber_px);
        let jtj = j.transpose() * &j;
        let g = j.transpose() * e;
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj.clone();
            for k in 0..PARAMS {
                a[(k, k)] += lambda * jtj[(k, k)].max(1e-9);
            }
            let Some(step) = a.lu().solve(&(-&g)) else { break };
            let next = fit.moved(step.as_slice());
            let c = cost(&next);
            if c < current {
                let small = step.norm() < 1e-12 || current - c < 1e-14 * current.max(1e-30);
                (fit, current, improved) = (next, c, true);
                lambda = (lambda * 0.3).max(1e-12);
                if small {
                    return fit;
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    fit
}

/// One-sigma uncertainties of a fit at `noise_px`: the parameters' covariance noise^2 (J^T J)^-1, carried to the
/// board's pose (through `camera_from_board`), the camera's centre and the offset.
fn uncertainty(
    intrinsics: &Intrinsics,
    sightings: &[Sighting],
    used: &[usize],
    fit: &Fit,
    camera_from_board: &Isometry3<f64>,
    noise_px: f64,
) -> Result<Uncertainty, Refusal> {
    let j = fit.jacobian(intrinsics, sightings, used, None);
    let jtj = j.transpose() * &j;
    // Scaled so that a singular fit shows as such whatever the units.
    let scale = DVector::from_iterator(PARAMS, (0..PARAMS).map(|k| jtj[(k, k)].max(1e-300).sqrt()));
    let scaled = DMatrix::from_fn(PARAMS, PARAMS, |r, c| jtj[(r, c)] / (scale[r] * scale[c]));
    let svd = scaled.clone().svd(false, false);
    let (hi, lo) = (svd.singular_values.max(), svd.singular_values.min());
    if lo.is_nan() || lo <= 1e-10 * hi {
        return Err(Refusal::Degenerate);
    }
    let inverse = scaled.try_inverse().ok_or(Refusal::Degenerate)?;
    let covariance =
        DMatrix::from_fn(PARAMS, PARAMS, |r, c| inverse[(r, c)] / (scale[r] * scale[c]) * noise_px * noise_px);
    // Quantities of interest as functions of the parameters, differentiated numerically.
    let quantities = |x: &[f64]| -> [f64; 9] {
        let f = fit.moved(x);
        let board = f.camera_from_robot.inverse() * camera_from_board;
        let base = fit.camera_from_robot.inverse() * camera_from_board;
        let turn = (base.rotation.inverse() * board.rotation).scaled_axis();
        let centre = f.camera_from_robot.inverse() * Point3::origin();
        let t = board.translation.vector;
        [t.x, t.y, t.z, turn.x, turn.y, turn.z, centre.x, centre.y, centre.z]
    };
    let mut d = DMatrix::zeros(9, PARAMS);
    for p in 0..PARAMS {
        let h = if p < 3 { 1e-7 } else { 1e-5 };
        let mut x = [0.0; PARAMS];
        x[p] = h;
        let plus = quantities(&x);
        x[p] = -h;
        let minus = quantities(&x);
        for q in 0..9 {
            d[(q, p)] = (plus[q] - minus[q]) / (2.0 * h);
        }
    }
    let carried = &d * &covariance * d.transpose();
    let rss = |from: usize| (from..from + 3).map(|k| carried[(k, k)]).sum::<f64>().sqrt();
    let offset = (6..9).map(|k| covariance[(k, k)]).sum::<f64>().sqrt();
    Ok(Uncertainty { board_mm: rss(0), board_deg: rss(3).to_degrees(), camera_mm: rss(6), offset_mm: offset })
}

/// A rigid fit of points touched in the robot frame to the same points in the board frame.
#[derive(Clone, Debug, PartialEq)]
pub struct RigidFit {
    pub robot_from_board: Isometry3<f64>,
    /// Per point: the distance (mm) between where it was touched and where the fit puts it.
    pub residuals_mm: Vec<f64>,
}

/// Why touched points give no board pose.
#[derive(Clone, Debug, PartialEq)]
pub enum TouchRefusal {
    /// Fewer than three points.
    TooFew(usize),
    /// The board points lie on a line (their spread across it, mm).
    Collinear(f64),
}

impl fmt::Display for TouchRefusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TouchRefusal::TooFew(n) => write!(f, "{n} point(s) touched: at least 3 are needed"),
            TouchRefusal::Collinear(mm) => {
                write!(f, "the touched corners lie on a line ({mm:.1} mm across it): touch corners of both sides")
            }
        }
    }
}

impl std::error::Error for TouchRefusal {}

/// The least-squares rigid transform taking `board` points onto `robot` points (Kabsch: the SVD of their
/// cross-covariance, with the reflection removed), with each point's residual.
pub fn fit_rigid(board: &[Point3<f64>], robot: &[Point3<f64>]) -> Result<RigidFit, TouchRefusal> {
    let n = board.len().min(robot.len());
    if n < 3 {
        return Err(TouchRefusal::TooFew(n));
    }
    let across = spread_across_mm(&board[..n]);
    if across < 1.0 {
        return Err(TouchRefusal::Collinear(across));
    }
    let centroid = |pts: &[Point3<f64>]| pts[..n].iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n as f64;
    let (cb, cr) = (centroid(board), centroid(robot));
    let mut h = Matrix3::zeros();
    for (b, r) in board.iter().zip(robot).take(n) {
        h += (b.coords - cb) * (r.coords - cr).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u.expect("computed"), svd.v_t.expect("computed"));
    let d = (v_t.transpose() * u.transpose()).determinant().signum();
    let fix = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let r = v_t.transpose() * fix * u.transpose();
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let translation = Translation3::from(cr - rotation * cb);
    let robot_from_board = Isometry3::from_parts(translation, rotation);
    let residuals_mm = board.iter().zip(robot).take(n).map(|(b, r)| (robot_from_board * b - r).norm()).collect();
    Ok(RigidFit { robot_from_board, residuals_mm })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::projection::{Camera, Distortion};
    use rand::rngs::SmallRng;
    use rand::{Rng, SeedableRng};

    fn intrinsics() -> Intrinsics {
        Intrinsics {
            fx: 900.0,
            fy: 900.0,
            cx: 646.0,
            cy: 355.5,
            width: 1280,
            height: 720,
            distortion: Distortion::Pinhole { k1: -0.05, k2: 0.012, p1: 0.0004, p2: -0.0003, k3: 0.0 },
        }
    }

    /// A camera at the report's place, looking at the board's middle.
    fn camera() -> Camera {
        Camera::look_at(intrinsics(), &Point3::new(113.0, 282.0, 180.0), &Point3::new(150.0, 30.0, 0.0), &Vector3::z())
    }

    fn board_in_camera(camera: &Camera) -> Isometry3<f64> {
        let robot_from_board = Isometry3::from_parts(
            Translation3::new(113.0, -83.0, 0.0),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::new(
                0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0,
            ))),
        );
        camera.camera_from_world * robot_from_board
    }

    const OFFSET: Vector3<f64> = Vector3::new(3.0, -2.0, 0.5);

    /// Tool frames spread over a box in front of the camera, the hand at assorted pitches and headings.
    fn sightings(n: usize, noise_px: f64, spread_mm: f64, seed: u64) -> Vec<Sighting> {
        let cam = camera();
        let mut rng = SmallRng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let p = Point3::new(
                    100.0 + rng.gen_range(-1.0..1.0) * spread_mm,
                    120.0 + rng.gen_range(-1.0..1.0) * spread_mm,
                    100.0 + rng.gen_range(-1.0..1.0) * spread_mm * 0.6,
                );
                let heading = p.y.atan2(p.x);
                let pitch: f64 = rng.gen_range(0.0..90.0f64).to_radians();
                let rotation = UnitQuaternion::from_euler_angles(0.0, 0.0, heading)
                    * UnitQuaternion::from_euler_angles(0.0, pitch, 0.0)
                    * UnitQuaternion::from_euler_angles(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
                let robot_from_tool = Isometry3::from_parts(p.coords.into(), rotation);
                let marker = robot_from_tool * Point3::from(OFFSET);
                let pixel = cam.project_world(&marker).unwrap();
                let noise = nalgebra::Vector2::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)) * noise_px;
                Sighting { robot_from_tool, pixel: pixel + noise }
            })
            .collect()
    }

    const LIMITS: Limits = Limits {
        min_sightings: 8,
        mean_px: 1.0,
        max_px: 2.0,
        mean_mm: 0.5,
        max_mm: 1.0,
        outlier_px: 3.0,
        max_offset_mm: 15.0,
        noise_px: 0.2,
        board_sigma_mm: 0.3,
        board_sigma_deg: 0.08,
        offset_sigma_mm: 0.5,
    };

    fn board_error(s: &Solution, cam: &Camera) -> (f64, f64) {
        let truth = cam.camera_from_world.inverse() * board_in_camera(cam);
        let d = truth.inverse() * s.robot_from_board;
        (d.translation.vector.norm(), d.rotation.angle().to_degrees())
    }

    #[test]
    fn exact_sightings_give_the_camera_and_the_offset_exactly() {
        let cam = camera();
        let s = solve(&intrinsics(), &sightings(16, 0.0, 60.0, 1), &board_in_camera(&cam), &LIMITS).unwrap();
        let (mm, deg) = board_error(&s, &cam);
        assert!(mm < 1e-6 && deg < 1e-7, "{mm} mm {deg} deg");
        assert!((s.offset_mm - OFFSET).norm() < 1e-6, "{}", s.offset_mm);
        assert!(s.residuals.iter().all(|r| r.px < 1e-6 && !r.outlier));
    }

    #[test]
    fn noisy_sightings_stay_within_what_the_uncertainty_predicts() {
        let cam = camera();
        for seed in 0..5 {
            let s = solve(&intrinsics(), &sightings(16, 0.3, 60.0, seed), &board_in_camera(&cam), &LIMITS).unwrap();
            let (mm, deg) = board_error(&s, &cam);
            // Four sigma of the predicted uncertainty (at the 0.3 px uniform noise, about 0.17 px rms, floored at 0.2).
            assert!(
                mm < 4.0 * s.uncertainty.board_mm && deg < 4.0 * s.uncertainty.board_deg,
                "{mm} {deg} {:?}",
                s.uncertainty
            );
            assert!(mm < 0.5 && deg < 0.1, "seed {seed}: {mm} mm {deg} deg");
            assert!((s.offset_mm - OFFSET).norm() < 1.0, "{}", s.offset_mm);
        }
    }

    #[test]
    fn an_outlier_is_set_aside_and_the_rest_fit() {
        let cam = camera();
        let mut seen = sightings(16, 0.2, 60.0, 7);
        seen[5].pixel += nalgebra::Vector2::new(25.0, -14.0);
        seen[11].pixel += nalgebra::Vector2::new(-9.0, 6.0);
        let s = solve(&intrinsics(), &seen, &board_in_camera(&cam), &LIMITS).unwrap();
        let outliers: Vec<usize> = (0..16).filter(|&i| s.residuals[i].outlier).collect();
        assert_eq!(outliers, [5, 11]);
        let (mm, deg) = board_error(&s, &cam);
        assert!(mm < 0.5 && deg < 0.1, "{mm} mm {deg} deg");
    }

    #[test]
    fn too_many_outliers_are_refused() {
        let cam = camera();
        let mut seen = sightings(10, 0.2, 60.0, 3);
        for k in [1, 4, 7] {
            seen[k].pixel += nalgebra::Vector2::new(30.0, 20.0 * k as f64);
        }
        let e = solve(&intrinsics(), &seen, &board_in_camera(&cam), &LIMITS).unwrap_err();
        assert!(matches!(e, Refusal::TooFew { usable: 7, given: 10, outliers: 3, needed: 8 }), "{e}");
    }

    #[test]
    fn a_cramped_spread_is_refused_and_a_line_is_refused() {
        let cam = camera();
        let e = solve(&intrinsics(), &sightings(16, 0.2, 8.0, 2), &board_in_camera(&cam), &LIMITS).unwrap_err();
        assert!(matches!(e, Refusal::Spread { .. } | Refusal::Collinear { .. }), "{e}");
        let mut line = sightings(16, 0.0, 60.0, 2);
        for (k, s) in line.iter_mut().enumerate() {
            let p = Point3::new(80.0 + 5.0 * k as f64, 100.0 + 3.0 * k as f64, 90.0 + 2.0 * k as f64);
            s.robot_from_tool.translation = p.coords.into();
            s.pixel = cam.project_world(&(s.robot_from_tool * Point3::from(OFFSET))).unwrap();
        }
        let e = solve(&intrinsics(), &line, &board_in_camera(&cam), &LIMITS).unwrap_err();
        assert!(matches!(e, Refusal::Collinear { .. }), "{e}");
    }

    #[test]
    fn one_hand_orientation_cannot_separate_the_offset() {
        // Every pose with the hand straight down at one heading: the offset along the hand is the camera's height.
        let cam = camera();
        let mut same = sightings(16, 0.2, 60.0, 4);
        let down = UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2, 0.0);
        for s in &mut same {
            s.robot_from_tool.rotation = down;
            s.pixel = cam.project_world(&(s.robot_from_tool * Point3::from(OFFSET))).unwrap();
        }
        let e = solve(&intrinsics(), &same, &board_in_camera(&cam), &LIMITS).unwrap_err();
        assert!(
            matches!(e, Refusal::Spread { what: "the marker's offset in the hand", .. } | Refusal::Degenerate),
            "{e}"
        );
    }

    #[test]
    fn large_residuals_are_refused() {
        let cam = camera();
        let seen = sightings(16, 2.5, 60.0, 5);
        let e = solve(&intrinsics(), &seen, &board_in_camera(&cam), &LIMITS).unwrap_err();
        assert!(matches!(e, Refusal::Residuals { .. } | Refusal::TooFew { .. }), "{e}");
    }

    #[test]
    fn kabsch_recovers_a_board_from_touched_corners() {
        let truth = Isometry3::from_parts(
            Translation3::new(120.0, -70.0, 1.5),
            UnitQuaternion::from_euler_angles(0.01, -0.02, 1.6),
        );
        let board = [(0.0, 0.0), (225.0, 0.0), (225.0, 75.0), (0.0, 75.0)].map(|(x, y)| Point3::new(x, y, 0.0));
        let mut rng = SmallRng::seed_from_u64(9);
        let robot: Vec<Point3<f64>> = board
            .iter()
            .map(|b| {
                truth * b + Vector3::new(rng.gen_range(-0.3..0.3), rng.gen_range(-0.3..0.3), rng.gen_range(-0.3..0.3))
            })
            .collect();
        let fit = fit_rigid(&board, &robot).unwrap();
        let d = truth.inverse() * fit.robot_from_board;
        assert!(d.translation.vector.norm() < 0.5 && d.rotation.angle().to_degrees() < 0.3, "{d}");
        assert!(fit.residuals_mm.iter().all(|r| *r < 0.6), "{:?}", fit.residuals_mm);
        assert_eq!(fit_rigid(&board[..2], &robot[..2]).unwrap_err(), TouchRefusal::TooFew(2));
        let line = [0.0, 100.0, 200.0].map(|x| Point3::new(x, 0.0, 0.0));
        assert!(matches!(fit_rigid(&line, &line).unwrap_err(), TouchRefusal::Collinear(_)));
    }
}
