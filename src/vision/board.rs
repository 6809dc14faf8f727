//! The checkerboard in photos: its object points and finding its inner corners (OpenCV's sector-based detector, the
//! classic one with sub-pixel refinement as fallback).

use super::Result;
use nalgebra::{Point2, Point3};
use opencv::core::{Mat, Point2f, Size, TermCriteria, TermCriteria_Type, Vector};
use opencv::prelude::*;
use opencv::{calib3d, imgproc};

/// The white border of the printed board, in squares.
pub const PRINTED_BORDER_SQUARES: f64 = 1.0;

/// A checkerboard pattern: inner corners counted as OpenCV does (columns x rows) and the square size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pattern {
    pub cols: u32,
    pub rows: u32,
    pub square_mm: f64,
}

impl Pattern {
    /// The inner corners in the board frame, in OpenCV's order: corner (i, j) at (i * s, j * s, 0), row by row.
    pub fn object_points(&self) -> Vec<Point3<f64>> {
        let s = self.square_mm;
        (0..self.rows)
            .flat_map(|j| (0..self.cols).map(move |i| Point3::new(f64::from(i) * s, f64::from(j) * s, 0.0)))
            .collect()
    }

    /// The board's outline in its own frame (min and max corners in x and y, mm): the squares, which reach one
    /// square beyond the inner corners, and a white border `border_squares` squares wide.
    pub fn outline_mm(&self, border_squares: f64) -> (Point2<f64>, Point2<f64>) {
        let s = self.square_mm;
        let margin = (1.0 + border_squares) * s;
        let hi = |n: u32| (f64::from(n) - 1.0) * s + margin;
        (Point2::new(-margin, -margin), Point2::new(hi(self.cols), hi(self.rows)))
    }

    /// Number of inner corners.
    pub fn len(&self) -> usize {
        (self.cols * self.rows) as usize
    }

    /// Whether the pattern has no corners (never for a valid pattern).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A pattern whose counts are both even or both odd looks the same turned 180 degrees: a detector may report
    /// its corners starting from either end.
    pub fn is_symmetric(&self) -> bool {
        self.cols % 2 == self.rows % 2
    }

    fn size(&self) -> Size {
        Size::new(self.cols as i32, self.rows as i32)
    }
}

impl std::fmt::Display for Pattern {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.cols, self.rows)
    }
}

/// Which detector found the corners.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Detector {
    /// `findChessboardCornersSB`, refined by `cornerSubPix`.
    Sector,
    /// `findChessboardCorners` + `cornerSubPix`.
    Classic,
}

impl Detector {
    /// "sector" or "classic".
    pub fn name(self) -> &'static str {
        match self {
            Detector::Sector => "sector",
            Detector::Classic => "classic",
        }
    }
}

/// The inner corners found in one photo, in OpenCV's order (pixels).
#[derive(Clone, Debug, PartialEq)]
pub struct Corners {
    pub points: Vec<Point2<f64>>,
    pub detector: Detector,
}

/// Finds the pattern's inner corners in a grayscale photo, or None: the sector-based detector where it works,
/// the classic one as fallback.
pub fn find_corners(gray: &Mat, pattern: &Pattern) -> Result<Option<Corners>> {
    match find_corners_sector(gray, pattern)? {
        Some(c) => Ok(Some(c)),
        None => find_corners_classic(gray, pattern),
    }
}

/// `findChessboardCornersSB`, refined by `cornerSubPix` (on steep views that halves its error).
pub fn find_corners_sector(gray: &Mat, pattern: &Pattern) -> Result<Option<Corners>> {
    let mut found = Vector::<Point2f>::new();
    let flags = calib3d::CALIB_CB_NORMALIZE_IMAGE | calib3d::CALIB_CB_EXHAUSTIVE | calib3d::CALIB_CB_ACCURACY;
    if calib3d::find_chessboard_corners_sb(gray, pattern.size(), &mut found, flags)? && found.len() == pattern.len() {
        refine(gray, pattern, &mut found)?;
        return Ok(Some(Corners { points: to_points(&found), detector: Detector::Sector }));
    }
    Ok(None)
}

/// `cornerSubPix` with a search window reaching at most 40% of the way to the nearest neighbouring corner, so
/// that small, distant squares are refined without their neighbours pulling.
fn refine(gray: &Mat, pattern: &Pattern, found: &mut Vector<Point2f>) -> Result<()> {
    let pts: Vec<Point2f> = found.to_vec();
    let cols = pattern.cols as usize;
    let dist = |a: Point2f, b: Point2f| f64::from((a.x - b.x).hypot(a.y - b.y));
    let mut spacing = f64::INFINITY;
    for k in 0..pts.len() {
        if (k + 1) % cols != 0 {
            spacing = spacing.min(dist(pts[k], pts[k + 1]));
        }
        if k + cols < pts.len() {
            spacing = spacing.min(dist(pts[k], pts[k + cols]));
        }
    }
    let window = (0.4 * spacing).clamp(2.0, 11.0) as i32;
    let criteria = TermCriteria::new(TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32, 50, 1e-3)?;
    imgproc::corner_sub_pix(gray, found, Size::new(window, window), Size::new(-1, -1), criteria)?;
    Ok(())
}

/// `findChessboardCorners` + `cornerSubPix`.
pub fn find_corners_classic(gray: &Mat, pattern: &Pattern) -> Result<Option<Corners>> {
    // The classic detector's quad search grows with the pixel count and takes seconds on a large photo of a
    // board of another size: search a copy at most CLASSIC_WIDTH wide, then refine at full size. FAST_CHECK
    // skips photos with no board at all.
    let scale = (f64::from(CLASSIC_WIDTH) / f64::from(gray.cols())).min(1.0);
    let small = if scale < 1.0 {
        let mut small = Mat::default();
        imgproc::resize(gray, &mut small, Size::default(), scale, scale, imgproc::INTER_AREA)?;
        small
    } else {
        gray.clone()
    };
    let flags = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_NORMALIZE_IMAGE | calib3d::CALIB_CB_FAST_CHECK;
    let mut found = Vector::<Point2f>::new();
    if !calib3d::find_chessboard_corners(&small, pattern.size(), &mut found, flags)? || found.len() != pattern.len() {
        return Ok(None);
    }
    // Back to full-size pixels: OpenCV's pixel centres are at integers, so (x + 0.5) / scale - 0.5.
    let mut found: Vector<Point2f> = found
        .iter()
        .map(|p| {
            let up = |v: f32| ((f64::from(v) + 0.5) / scale - 0.5) as f32;
            Point2f::new(up(p.x), up(p.y))
        })
        .collect();
    refine(gray, pattern, &mut found)?;
    Ok(Some(Corners { points: to_points(&found), detector: Detector::Classic }))
}

/// Whether the pattern is in the photo at all, for suggesting sizes: the sector detector without refinement
/// (the classic one spends seconds on every size that is almost right).
pub fn has_pattern(gray: &Mat, pattern: &Pattern) -> Result<bool> {
    let mut found = Vector::<Point2f>::new();
    Ok(calib3d::find_chessboard_corners_sb(gray, pattern.size(), &mut found, calib3d::CALIB_CB_NORMALIZE_IMAGE)?)
}

/// Width (px) of the copy the classic detector searches.
const CLASSIC_WIDTH: i32 = 640;

/// Common checkerboard sizes (inner corners) to try when the configured one is found nowhere.
pub const COMMON_PATTERNS: [(u32, u32); 10] =
    [(9, 6), (10, 4), (8, 6), (7, 6), (10, 7), (7, 5), (6, 4), (11, 8), (8, 5), (5, 4)];

fn to_points(v: &Vector<Point2f>) -> Vec<Point2<f64>> {
    v.iter().map(|p| Point2::new(f64::from(p.x), f64::from(p.y))).collect()
}

/// Points as OpenCV wants them.
pub fn to_cv_points(points: &[Point2<f64>]) -> Vector<Point2f> {
    points.iter().map(|p| Point2f::new(p.x as f32, p.y as f32)).collect()
}
