//! Pictures of what detection saw (like the report's Fig. 13): the searched board region, each object outlined in
//! its colour with its label and robot-frame position beside it, and rejected regions marked.

use super::detect::Frame;
use super::Result;
use crate::config::ColorConfig;
use nalgebra::Point2;
use opencv::core::{self, Mat, Point, Scalar, Vector};
use opencv::imgproc;
use opencv::prelude::*;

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
    points.iter().map(|p| Point::new(p.x.round() as i32, p.y.round() as i32)).collect()
}

fn label(img: &mut Mat, text: &str, at: Point, color: Scalar) -> Result<()> {
    // A dark outline under the text keeps it readable on the white and black squares alike.
    for (c, t) in [(Scalar::all(0.0), 3), (color, 1)] {
        imgproc::put_text(img, text, at, imgproc::FONT_HERSHEY_SIMPLEX, 0.45, c, t, imgproc::LINE_AA, false)?;
    }
    Ok(())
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
