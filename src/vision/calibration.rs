//! Camera intrinsics from photos of a checkerboard: find the corners in every photo, calibrate (OpenCV's pinhole
//! model, or its fisheye model dropping the views OpenCV finds ill-conditioned), drop outlier views and calibrate
//! again, and report what a person needs to judge the result.

use super::board::{self, Corners, Detector, Pattern};
use super::origin;
use super::{photo, Result, VisionError};
use crate::projection::{Distortion, Intrinsics};
use nalgebra::{Isometry3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, Point3f, Scalar, Size, TermCriteria, TermCriteria_Type, Vector, CV_8UC3};
use opencv::prelude::*;
use opencv::{calib3d, imgproc};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// The lens model to fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Model {
    /// OpenCV's default: k1, k2, p1, p2, k3.
    Pinhole,
    /// OpenCV's fisheye model: k1..k4 on the angle from the axis.
    Fisheye,
}

/// A photo in which the board was found.
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    pub file: String,
    pub corners: Corners,
}

/// A photo left out, and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rejected {
    pub file: String,
    pub reason: String,
}

/// The corners found in a folder of photos.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection {
    pub views: Vec<View>,
    pub rejected: Vec<Rejected>,
    pub width: u32,
    pub height: u32,
}

/// A finished calibration.
#[derive(Clone, Debug, PartialEq)]
pub struct Calibration {
    pub intrinsics: Intrinsics,
    /// RMS reprojection error over all corners of the views used (px).
    pub rms_px: f64,
    /// Per-view RMS error (px) of each view used.
    pub per_view: Vec<(String, f64)>,
    /// Every photo not used, with the reason.
    pub rejected: Vec<Rejected>,
    /// The views used (for the coverage picture).
    pub views: Vec<View>,
}

/// Fewest views a calibration is made from.
pub const MIN_VIEWS: usize = 5;

/// A view is an outlier when its error is above this many times the median (and above 1 px).
pub const OUTLIER_FACTOR: f64 = 3.0;

fn file_name(p: &Path) -> String {
    p.file_name().map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into_owned())
}

/// The error when `stop` is set (by Ctrl-C): the work so far is dropped.
fn check(stop: &AtomicBool) -> Result<()> {
    match stop.load(Ordering::Relaxed) {
        true => Err(VisionError::Interrupted),
        false => Ok(()),
    }
}

/// Finds the board in every photo, on every core. `progress(done, file)` is called as each photo is searched. The
/// photos must share one size: the most common one wins, and a photo of another size is rejected, as is one without
/// the board, with the reason. If the board is found in none, the error says which common pattern size was found
/// instead, if any. Setting `stop` ends it between photos with [`VisionError::Interrupted`].
pub fn detect(
    files: &[PathBuf],
    pattern: &Pattern,
    progress: impl Fn(usize, &Path) + Sync,
    stop: &AtomicBool,
) -> Result<Detection> {
    let grays: Vec<Mat> =
        files.iter().map(|f| check(stop).and_then(|()| Ok(photo::load_gray(f)?))).collect::<Result<_>>()?;
    let size_of = |g: &Mat| (g.cols() as u32, g.rows() as u32);
    let mut sizes: Vec<((u32, u32), usize)> = Vec::new();
    for g in &grays {
        match sizes.iter_mut().find(|(s, _)| *s == size_of(g)) {
            Some((_, n)) => *n += 1,
            None => sizes.push((size_of(g), 1)),
        }
    }
    let (width, height) = sizes.iter().max_by_key(|(_, n)| *n).map(|(s, _)| *s).expect("at least one file");
    let search = |file: &Path, gray: &Mat| -> Result<std::result::Result<View, Rejected>> {
        let name = file_name(file);
        let (w, h) = size_of(gray);
        if (w, h) != (width, height) {
            return Ok(Err(Rejected {
                file: name,
                reason: format!("is {w}x{h} px, the other photos {width}x{height}"),
            }));
        }
        Ok(match board::find_corners(gray, pattern)? {
            Some(corners) => Ok(View { file: name, corners: board_order(gray, pattern, corners) }),
            None => Err(Rejected { file: name, reason: format!("no {pattern} board found") }),
        })
    };
    // The photos are independent: each worker takes the next one not yet taken.
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get()).min(files.len());
    let found: Vec<Vec<(usize, std::result::Result<View, Rejected>)>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                s.spawn(|| -> Result<Vec<_>> {
                    let mut mine = Vec::new();
                    loop {
                        check(stop)?;
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let (Some(file), Some(gray)) = (files.get(k), grays.get(k)) else { return Ok(mine) };
                        mine.push((k, search(file, gray)?));
                        progress(done.fetch_add(1, Ordering::Relaxed) + 1, file);
                    }
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect::<Result<_>>()
    })?;
    let mut found: Vec<_> = found.into_iter().flatten().collect();
    found.sort_by_key(|(k, _)| *k);
    let (mut views, mut rejected) = (Vec::new(), Vec::new());
    for (_, f) in found {
        match f {
            Ok(view) => views.push(view),
            Err(r) => rejected.push(r),
        }
    }
    if views.is_empty() {
        let same_size: Vec<&Mat> = grays.iter().filter(|g| size_of(g) == (width, height)).collect();
        return Err(no_board(&same_size, pattern, stop)?);
    }
    Ok(Detection { views, rejected, width, height })
}

/// The corners in the board's order where the photo shows its origin ([`origin::orient`]; the first reading of a
/// symmetric board), so every view's pose is of the board's own frame; where it does not (glare on a hand-held
/// board), the detector's order, since the lens does not depend on which corner is the origin.
fn board_order(gray: &Mat, pattern: &Pattern, corners: Corners) -> Corners {
    match origin::orient(gray, pattern, &corners) {
        Ok(o) => Corners { points: o.readings[0].corners_px.clone(), ..corners },
        Err(_) => corners,
    }
}

/// "no 9x6 board found in any of the 14 photos; 10x4 found in 12 of 14 photos".
fn no_board(grays: &[&Mat], pattern: &Pattern, stop: &AtomicBool) -> Result<VisionError> {
    let mut best: Option<(Pattern, usize)> = None;
    for (cols, rows) in board::COMMON_PATTERNS {
        let other = Pattern { cols, rows, ..*pattern };
        if (cols, rows) == (pattern.cols, pattern.rows) {
            continue;
        }
        let mut n = 0;
        for g in grays {
            check(stop)?;
            n += usize::from(board::has_pattern(g, &other)?);
        }
        if n > 0 && best.is_none_or(|(_, m)| n > m) {
            best = Some((other, n));
        }
        // Found in every photo: no later size can be found in more (and the first such is kept).
        if n == grays.len() {
            break;
        }
    }
    Ok(VisionError::NoBoardInAny {
        pattern: pattern.to_string(),
        photos: grays.len(),
        other: best.map(|(other, n)| (other.to_string(), n)),
    })
}

/// Pose of the board in one view, from OpenCV's rvec/tvec.
fn pose(rvec: &Mat, tvec: &Mat) -> Result<Isometry3<f64>> {
    let r = rvec.data_typed::<f64>()?;
    let t = tvec.data_typed::<f64>()?;
    let rot = Rotation3::from_scaled_axis(Vector3::new(r[0], r[1], r[2]));
    Ok(Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_rotation_matrix(&rot)))
}

/// RMS distance (px) between the corners and the board's points projected through `intrinsics` at `pose`.
pub fn view_error(
    intrinsics: &Intrinsics,
    pose: &Isometry3<f64>,
    object: &[Point3<f64>],
    corners: &[Point2<f64>],
) -> f64 {
    let sum: f64 = object
        .iter()
        .zip(corners)
        .map(|(o, c)| intrinsics.project(&(pose * o)).map_or(1e6, |p| (p - c).norm_squared()))
        .sum();
    (sum / object.len() as f64).sqrt()
}

/// What one OpenCV calibration gave.
enum Solved {
    /// Intrinsics and each view's board pose.
    Solution(Intrinsics, Vec<Isometry3<f64>>),
    /// The fisheye model found this view ill-conditioned.
    IllConditioned(usize),
}

/// One OpenCV calibration of `views`.
fn solve(views: &[View], pattern: &Pattern, model: Model, size: (u32, u32)) -> Result<Solved> {
    let object: Vector<Point3f> =
        pattern.object_points().iter().map(|p| Point3f::new(p.x as f32, p.y as f32, p.z as f32)).collect();
    let objects: Vector<Vector<Point3f>> = views.iter().map(|_| object.clone()).collect();
    let images: Vector<Vector<opencv::core::Point2f>> =
        views.iter().map(|v| board::to_cv_points(&v.corners.points)).collect();
    let image_size = Size::new(size.0 as i32, size.1 as i32);
    let criteria = TermCriteria::new(TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32, 200, 1e-12)?;
    let mut k = Mat::default();
    let mut d = Mat::default();
    let mut rvecs = Vector::<Mat>::new();
    let mut tvecs = Vector::<Mat>::new();
    let distortion = match model {
        Model::Pinhole => {
            calib3d::calibrate_camera(
                &objects, &images, image_size, &mut k, &mut d, &mut rvecs, &mut tvecs, 0, criteria,
            )?;
            let c = mat_f64(&d)?;
            Distortion::Pinhole { k1: c[0], k2: c[1], p1: c[2], p2: c[3], k3: c[4] }
        }
        Model::Fisheye => {
            let flags = calib3d::Fisheye_CALIB_RECOMPUTE_EXTRINSIC
                | calib3d::Fisheye_CALIB_CHECK_COND
                | calib3d::Fisheye_CALIB_FIX_SKEW;
            if let Err(e) = calib3d::calibrate(
                &objects, &images, image_size, &mut k, &mut d, &mut rvecs, &mut tvecs, flags, criteria,
            ) {
                return match ill_conditioned_view(&e.message) {
                    Some(i) if i < views.len() => Ok(Solved::IllConditioned(i)),
                    _ => Err(e.into()),
                };
            }
            let c = mat_f64(&d)?;
            Distortion::Fisheye { k1: c[0], k2: c[1], k3: c[2], k4: c[3] }
        }
    };
    let km = mat_f64(&k)?;
    let intrinsics =
        Intrinsics { fx: km[0], fy: km[4], cx: km[2], cy: km[5], width: size.0, height: size.1, distortion };
    let poses = rvecs.iter().zip(tvecs.iter()).map(|(r, t)| pose(&r, &t)).collect::<Result<_>>()?;
    Ok(Solved::Solution(intrinsics, poses))
}

/// The view OpenCV's fisheye calibration names in its error "CALIB_CHECK_COND - Ill-conditioned matrix for input
/// array N" (the text in OpenCV 4.6's fisheye.cpp), if that is the error.
fn ill_conditioned_view(message: &str) -> Option<usize> {
    let (_, rest) = message.split_once("Ill-conditioned matrix for input array ")?;
    let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
    digits.parse().ok()
}

fn mat_f64(m: &Mat) -> Result<Vec<f64>> {
    let mut out = Mat::default();
    m.convert_to(&mut out, opencv::core::CV_64F, 1.0, 0.0)?;
    Ok(out.reshape(1, 1)?.data_typed::<f64>()?.to_vec())
}

/// Calibrates from the detected views: ill-conditioned views (fisheye) are dropped and it retries; then views
/// whose error is far above the median are dropped and it calibrates again. Too few views left is an error that
/// lists why photos were rejected. Setting `stop` ends it between solves with [`VisionError::Interrupted`].
pub fn calibrate(detection: Detection, pattern: &Pattern, model: Model, stop: &AtomicBool) -> Result<Calibration> {
    let Detection { mut views, mut rejected, width, height } = detection;
    let object = pattern.object_points();
    let mut dropped_outliers = false;
    loop {
        check(stop)?;
        if views.len() < MIN_VIEWS {
            return Err(VisionError::TooFewViews {
                used: views.len(),
                needed: MIN_VIEWS,
                rejected: rejected.iter().map(|r| format!("{}: {}", r.file, r.reason)).collect(),
            });
        }
        let (intrinsics, poses) = match solve(&views, pattern, model, (width, height))? {
            Solved::Solution(intrinsics, poses) => (intrinsics, poses),
            Solved::IllConditioned(bad) => {
                let v = views.remove(bad);
                rejected.push(Rejected {
                    file: v.file,
                    reason: "ill-conditioned for the fisheye model (OpenCV CALIB_CHECK_COND)".into(),
                });
                continue;
            }
        };
        let errors: Vec<f64> =
            views.iter().zip(&poses).map(|(v, p)| view_error(&intrinsics, p, &object, &v.corners.points)).collect();
        let mut sorted = errors.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        let limit = (OUTLIER_FACTOR * median).max(1.0);
        let outliers = errors.iter().filter(|&&e| e > limit).count();
        // Dropping them is worth a recalibration only if enough views remain; otherwise keep the calibration.
        if !dropped_outliers && outliers > 0 && views.len() - outliers >= MIN_VIEWS {
            dropped_outliers = true;
            let mut kept = Vec::new();
            for (v, e) in views.into_iter().zip(&errors) {
                if *e > limit {
                    let reason = format!("outlier: error {e:.2} px > {OUTLIER_FACTOR} x median {median:.2} px");
                    rejected.push(Rejected { file: v.file, reason });
                } else {
                    kept.push(v);
                }
            }
            views = kept;
            continue;
        }
        let total: f64 = errors.iter().map(|e| e * e * object.len() as f64).sum();
        let rms_px = (total / (object.len() * views.len()) as f64).sqrt();
        let per_view = views.iter().map(|v| v.file.clone()).zip(errors).collect();
        return Ok(Calibration { intrinsics, rms_px, per_view, rejected, views });
    }
}

/// Counts of the two detectors among the views used.
pub fn detector_counts(views: &[View]) -> (usize, usize) {
    let sector = views.iter().filter(|v| v.corners.detector == Detector::Sector).count();
    (sector, views.len() - sector)
}

/// Where in the image corners were seen: every corner as a dot on a dark frame the size of the photos, with a
/// 8x6 grid whose empty cells are tinted red, so a person sees at a glance which parts of the lens went unmeasured.
pub fn coverage_picture(views: &[View], width: u32, height: u32) -> Result<Mat> {
    let (w, h) = (width as i32, height as i32);
    let mut img = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::new(30.0, 30.0, 30.0, 0.0))?;
    let (gx, gy) = (8, 6);
    let mut counts = vec![0usize; gx * gy];
    for v in views {
        for p in &v.corners.points {
            let cx = ((p.x / f64::from(w)) * gx as f64).clamp(0.0, gx as f64 - 1.0) as usize;
            let cy = ((p.y / f64::from(h)) * gy as f64).clamp(0.0, gy as f64 - 1.0) as usize;
            counts[cy * gx + cx] += 1;
        }
    }
    for cy in 0..gy {
        for cx in 0..gx {
            let r = opencv::core::Rect::new(
                cx as i32 * w / gx as i32,
                cy as i32 * h / gy as i32,
                w / gx as i32,
                h / gy as i32,
            );
            if counts[cy * gx + cx] == 0 {
                imgproc::rectangle(
                    &mut img,
                    r,
                    Scalar::new(30.0, 30.0, 110.0, 0.0),
                    imgproc::FILLED,
                    imgproc::LINE_8,
                    0,
                )?;
            }
            imgproc::rectangle(&mut img, r, Scalar::new(80.0, 80.0, 80.0, 0.0), 1, imgproc::LINE_8, 0)?;
        }
    }
    let radius = (w.max(h) / 400).max(2);
    for (k, v) in views.iter().enumerate() {
        // A different hue per view.
        let hue = (k * 47 % 180) as f64;
        let color = hsv_to_bgr(hue);
        for p in &v.corners.points {
            let c = opencv::core::Point::new(p.x.round() as i32, p.y.round() as i32);
            imgproc::circle(&mut img, c, radius, color, imgproc::FILLED, imgproc::LINE_AA, 0)?;
        }
    }
    let label =
        format!("{} views, {} corners", views.len(), views.iter().map(|v| v.corners.points.len()).sum::<usize>());
    imgproc::put_text(
        &mut img,
        &label,
        opencv::core::Point::new(10, 30),
        imgproc::FONT_HERSHEY_SIMPLEX,
        0.8,
        Scalar::all(230.0),
        2,
        imgproc::LINE_AA,
        false,
    )?;
    Ok(img)
}

/// A bright colour of OpenCV hue `h` (0..180), as BGR.
fn hsv_to_bgr(h: f64) -> Scalar {
    let x = (h / 30.0) % 6.0;
    let f = x - x.floor();
    let (r, g, b) = match x as u32 {
        0 => (1.0, f, 0.0),
        1 => (1.0 - f, 1.0, 0.0),
        2 => (0.0, 1.0, f),
        3 => (0.0, 1.0 - f, 1.0),
        4 => (f, 0.0, 1.0),
        _ => (1.0, 0.0, 1.0 - f),
    };
    Scalar::new(b * 255.0, g * 255.0, r * 255.0, 0.0)
}

#[cfg(test)]
mod tests {
    use super::ill_conditioned_view;

    #[test]
    fn the_ill_conditioned_view_is_read_from_opencvs_message() {
        let m = "OpenCV(4.6.0) ./modules/calib3d/src/fisheye.cpp:1411: error: (-3:Internal error) CALIB_CHECK_COND - \
                 Ill-conditioned matrix for input array 12 in function 'CalibrateExtrinsics'";
        assert_eq!(ill_conditioned_view(m), Some(12));
        assert_eq!(ill_conditioned_view("OpenCV(4.6.0) some other error"), None);
    }
}
