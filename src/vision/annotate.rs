//! Pictures of what vision saw: detections (like the report's Fig. 13: the searched board region, each object
//! outlined in its colour with its label and robot-frame position beside it, and rejected regions marked), and a
//! registration's board frame (its origin, axes and corner numbering).

use super::board::Pattern;
use super::detect::Frame;
use super::registration::{OriginFrom, Registration};
use crate::config::ColorConfig;
use crate::projection::Intrinsics;
use anyhow::{Context, Result};
use nalgebra::{Point2, Point3};
use opencv::core::{self, Mat, Point, Point2f, Scalar, Size, Vector};
use opencv::prelude::*;
use opencv::{calib3d, imgproc};

/// A BGR colour to draw a configured colour with: the middle hue of its first range, bright and saturated.
pub fn display_color(c: &ColorConfig) -> Result<Scalar> {
    let hue = c.hsv.first().map_or(0.0, |r| 0.5 * (r[0] + r[3]) as f64);
    let hsv = Mat::new_rows_cols_with_default(1, 1, core::CV_8UC3, Scalar::new(hue, 230.0, 240.0, 0.0))?;
    let mut bgr = Mat::default();
    imgproc::cvt_color(&hsv, &mut bgr, imgproc::COLOR_HSV2BGR, 0)?;
    let p = bgr.at_2d::<core::Vec3b>(0, 0)?;
    Ok(Scalar::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]), 0.0))
}

fn polyline(points: &[Point2<f64>]) -> Vector<Point> {
    points.iter().copied().map(point).collect()
}

fn label(img: &mut Mat, text: &str, at: Point, color: Scalar) -> Result<()> {
    label_sized(img, text, at, color, 0.45)
}

fn label_sized(img: &mut Mat, text: &str, at: Point, color: Scalar, scale: f64) -> Result<()> {
    // A dark outline under the text keeps it readable on the white and black squares alike.
    for (c, t) in [(Scalar::all(0.0), 3), (color, 1)] {
        imgproc::put_text(img, text, at, imgproc::FONT_HERSHEY_SIMPLEX, scale, c, t, imgproc::LINE_AA, false)?;
    }
    Ok(())
}

fn point(p: Point2<f64>) -> Point {
    Point::new(p.x.round() as i32, p.y.round() as i32)
}

/// A copy of `bgr` with `frame` drawn on it.
pub fn annotate(bgr: &Mat, frame: &Frame, colors: &[ColorConfig]) -> Result<Mat> {
    let mut img = bgr.try_clone()?;
    if !frame.region_px.is_empty() {
        let mut polys = Vector::<Vector<Point>>::new();
        polys.push(polyline(&frame.region_px));
        imgproc::polylines(&mut img, &polys, true, Scalar::new(255.0, 200.0, 0.0, 0.0), 1, imgproc::LINE_AA, 0)?;
    }
    for d in &frame.detections {
        let color = match colors.iter().find(|c| c.name == d.color) {
            Some(c) => display_color(c)?,
            None => Scalar::all(255.0),
        };
        let mut polys = Vector::<Vector<Point>>::new();
        polys.push(polyline(&d.outline_px));
        imgproc::polylines(&mut img, &polys, true, Scalar::all(0.0), 4, imgproc::LINE_AA, 0)?;
        imgproc::polylines(&mut img, &polys, true, color, 2, imgproc::LINE_AA, 0)?;
        let c = Point::new(d.pixel.x.round() as i32, d.pixel.y.round() as i32);
        imgproc::draw_marker(&mut img, c, color, imgproc::MARKER_CROSS, 8, 1, imgproc::LINE_AA)?;
        let x = (d.pixel.x + d.radius_px + 6.0).round() as i32;
        let y = d.pixel.y.round() as i32;
        label(&mut img, &format!("{} {}", d.color, d.kind), Point::new(x, y - 4), color)?;
        if let Some(p) = d.robot_mm {
            label(&mut img, &format!("({:.1}, {:.1}, {:.1})", p.x, p.y, p.z), Point::new(x, y + 12), color)?;
        }
    }
    for r in &frame.rejected {
        let c = Point::new(r.pixel.x.round() as i32, r.pixel.y.round() as i32);
        imgproc::draw_marker(&mut img, c, Scalar::all(160.0), imgproc::MARKER_TILTED_CROSS, 10, 1, imgproc::LINE_AA)?;
    }
    Ok(img)
}

/// How long the drawn axes are, in squares.
const AXIS_SQUARES: f64 = 3.0;

/// A copy of `bgr` with a registration's board frame drawn on it, for a person to check before measuring anything
/// from the origin: the corners in the board's order (OpenCV's coloured rows, from corner 0) and numbered, the black
/// corner square diagonal to the origin outlined, the origin, and the x (red) and y (green) axes three squares long,
/// labelled, all projected through the registered pose.
pub fn registration(bgr: &Mat, reg: &Registration, intrinsics: &Intrinsics, pattern: &Pattern) -> Result<Mat> {
    let mut img = bgr.try_clone()?;
    let corners: Vector<Point2f> = reg.corners_px.iter().map(|p| Point2f::new(p.x as f32, p.y as f32)).collect();
    let size = Size::new(pattern.cols as i32, pattern.rows as i32);
    calib3d::draw_chessboard_corners(&mut img, size, &corners, true)?;
    let project = |x: f64, y: f64| -> Result<Point2<f64>> {
        let p = Point3::new(x * pattern.square_mm, y * pattern.square_mm, 0.0);
        intrinsics.project(&(reg.camera_from_board * p)).context("drawing the board frame")
    };
    // Numbers sized to the squares as they appear.
    let square_px =
        (project(1.0, 0.0)? - project(0.0, 0.0)?).norm().min((project(0.0, 1.0)? - project(0.0, 0.0)?).norm());
    let scale = (square_px / 60.0).clamp(0.3, 0.6);
    for (k, c) in reg.corners_px.iter().enumerate() {
        let at = point(*c) + Point::new(3, -3);
        label_sized(&mut img, &k.to_string(), at, Scalar::new(255.0, 255.0, 0.0, 0.0), scale)?;
    }
    let square: Vec<Point2<f64>> = [(-1.0, -1.0), (0.0, -1.0), (0.0, 0.0), (-1.0, 0.0)]
        .iter()
        .map(|&(x, y)| project(x, y))
        .collect::<Result<_>>()?;
    let mut polys = Vector::<Vector<Point>>::new();
    polys.push(polyline(&square));
    let magenta = Scalar::new(255.0, 0.0, 255.0, 0.0);
    imgproc::polylines(&mut img, &polys, true, magenta, 2, imgproc::LINE_AA, 0)?;
    let origin = point(project(0.0, 0.0)?);
    let axes = [("x", 1.0, 0.0, Scalar::new(0.0, 0.0, 255.0, 0.0)), ("y", 0.0, 1.0, Scalar::new(0.0, 200.0, 0.0, 0.0))];
    for (name, dx, dy, colour) in axes {
        let tip = point(project(AXIS_SQUARES * dx, AXIS_SQUARES * dy)?);
        imgproc::arrowed_line(&mut img, origin, tip, Scalar::all(0.0), 5, imgproc::LINE_AA, 0, 0.12)?;
        imgproc::arrowed_line(&mut img, origin, tip, colour, 3, imgproc::LINE_AA, 0, 0.12)?;
        let beyond = point(project((AXIS_SQUARES + 0.6) * dx, (AXIS_SQUARES + 0.6) * dy)?);
        label_sized(&mut img, name, beyond - Point::new(6, -6), colour, 0.8)?;
    }
    imgproc::circle(&mut img, origin, 6, magenta, 2, imgproc::LINE_AA, 0)?;
    label(&mut img, "origin", point(project(-1.2, -1.6)?), magenta)?;
    let how = match reg.origin_from {
        OriginFrom::Squares => "the inner corner diagonal to the black corner square",
        OriginFrom::Hint => "a black corner, the one nearest the camera hint",
    };
    let lines = [
        format!("{pattern} board: origin at corner 0, {how}"),
        format!(
            "x red, y green, z into the table; corners by the {} detector{}",
            reg.detector.name(),
            if reg.reordered { ", put in the board's order" } else { "" }
        ),
    ];
    let scale = (f64::from(img.cols()) / 1280.0 * 0.55).clamp(0.35, 0.8);
    for (k, line) in lines.iter().enumerate() {
        let y = ((k as f64 + 1.0) * 40.0 * scale).round() as i32;
        label_sized(&mut img, line, Point::new(10, y), Scalar::all(255.0), scale)?;
    }
    Ok(img)
}
