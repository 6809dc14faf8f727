//! The board's origin as a physical corner, told from the photo rather than from a detector's order.
//!
//! The definition: the origin is the inner corner diagonal to a black corner square; x runs along the first
//! inner-corner count (OpenCV's columns), y along the second, and z = x cross y points into the table (away from
//! a camera looking at the printed face). On a board with one count odd and the other even, exactly one corner
//! qualifies. On a symmetric board (both counts even, or both odd) two do, 180 degrees apart (four, 90 degrees
//! apart, on a square board whose corner squares are all black), and the camera's position hint chooses.
//!
//! Detectors list the corners in an order of their own (OpenCV's sector detector starts an asymmetric board from
//! another corner than its classic one), so the order is never trusted: every symmetry of the detected grid is
//! considered (reversing either direction, and transposing a square grid), the frame must be right-handed with z
//! away from the camera, and the origin's corner square must be black, by the grey levels of the four outer
//! corner squares compared with the squares beside them.

use super::board::{Corners, Pattern};
use super::{Result, VisionError};
use nalgebra::{Matrix3, Point2, SMatrix, SVector, Vector3};
use opencv::core::Mat;
use opencv::prelude::*;

/// A corner square is told black (or white) when both it and the inner square diagonal to it are this many grey
/// levels darker (or lighter) than both squares beside it.
pub const MIN_SEPARATION_GREY: f64 = 20.0;

/// Of the four corner squares, at least this many must be told, all agreeing, where the colours choose the origin.
const MIN_TOLD: usize = 2;

/// One way to read the detected grid as the board: which detected corner is board corner (i, j).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Symmetry {
    /// The detector's columns are the board's rows (only on a square grid).
    pub transpose: bool,
    /// The board's x runs against the detector's columns.
    pub reverse_cols: bool,
    /// The board's y runs against the detector's rows.
    pub reverse_rows: bool,
}

impl Symmetry {
    /// The detector's own order.
    pub const AS_DETECTED: Symmetry = Symmetry { transpose: false, reverse_cols: false, reverse_rows: false };

    /// Every symmetry a detector may have applied to a grid of `pattern`'s size.
    pub fn all(pattern: &Pattern) -> Vec<Symmetry> {
        let transposes: &[bool] = if pattern.cols == pattern.rows { &[false, true] } else { &[false] };
        let mut out = Vec::new();
        for &transpose in transposes {
            for (reverse_cols, reverse_rows) in [(false, false), (true, true), (true, false), (false, true)] {
                out.push(Symmetry { transpose, reverse_cols, reverse_rows });
            }
        }
        out
    }

    /// The index, in the detector's list, of board corner (i, j).
    fn detected_index(&self, pattern: &Pattern, i: u32, j: u32) -> usize {
        let (a, b) = if self.transpose { (j, i) } else { (i, j) };
        let a = if self.reverse_cols { pattern.cols - 1 - a } else { a };
        let b = if self.reverse_rows { pattern.rows - 1 - b } else { b };
        (b * pattern.cols + a) as usize
    }

    /// The detected corners in the board's order (corner (i, j) at index j * cols + i).
    pub fn apply(&self, pattern: &Pattern, detected: &[Point2<f64>]) -> Vec<Point2<f64>> {
        (0..pattern.rows)
            .flat_map(|j| (0..pattern.cols).map(move |i| (i, j)))
            .map(|(i, j)| detected[self.detected_index(pattern, i, j)])
            .collect()
    }

    /// Whether this reading keeps the grid's handedness (an even number of reflections).
    fn keeps_handedness(&self) -> bool {
        !(self.transpose ^ self.reverse_cols ^ self.reverse_rows)
    }

    /// Which of the detected grid's four corners is the board's origin (see [`GridCorner`]).
    fn origin_corner(&self) -> GridCorner {
        // Board corner (0, 0) is detected corner (0, 0) before the reversals, transposed or not.
        GridCorner { last_col: self.reverse_cols, last_row: self.reverse_rows }
    }
}

/// A corner of the detected grid: the first or last column, the first or last row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct GridCorner {
    last_col: bool,
    last_row: bool,
}

impl GridCorner {
    const ALL: [GridCorner; 4] = [
        GridCorner { last_col: false, last_row: false },
        GridCorner { last_col: true, last_row: false },
        GridCorner { last_col: false, last_row: true },
        GridCorner { last_col: true, last_row: true },
    ];

    /// Whether this corner's square has the colour of the square at the grid's first corner: squares alternate, so
    /// an odd count of corners along a side means the two ends of that side differ.
    fn same_colour_as_first(&self, pattern: &Pattern) -> bool {
        let flips = u32::from(self.last_col) * (pattern.cols % 2) + u32::from(self.last_row) * (pattern.rows % 2);
        flips % 2 == 0
    }
}

/// The colour of a square.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Colour {
    Black,
    White,
}

impl Colour {
    fn other(self) -> Colour {
        match self {
            Colour::Black => Colour::White,
            Colour::White => Colour::Black,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Colour::Black => "black",
            Colour::White => "white",
        }
    }
}

/// What the photo shows of one outer corner square of the board.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CornerSquare {
    /// Told apart from its neighbours by `separation` grey levels.
    Told { colour: Colour, separation: f64 },
    /// Not clearly darker or lighter than the squares beside it (glare, shadow, something on it).
    Unclear { separation: f64 },
    /// Partly outside the photo.
    CutOff,
}

impl CornerSquare {
    fn describe(&self) -> String {
        match self {
            CornerSquare::Told { colour, separation } => format!("{} ({separation:.0} grey levels)", colour.name()),
            CornerSquare::Unclear { separation } => {
                format!("unclear ({separation:.0} grey levels, need {MIN_SEPARATION_GREY:.0})")
            }
            CornerSquare::CutOff => "cut off by the image edge".into(),
        }
    }
}

/// The detected corners in the board's order, by one reading.
#[derive(Clone, Debug, PartialEq)]
pub struct Reading {
    pub symmetry: Symmetry,
    /// Board corner (i, j) at index j * cols + i (pixels).
    pub corners_px: Vec<Point2<f64>>,
}

/// How the origin was found.
#[derive(Clone, Debug, PartialEq)]
pub struct Orientation {
    /// The readings that satisfy the definition: one on an asymmetric board, more on a symmetric one (for the
    /// camera hint to choose from).
    pub readings: Vec<Reading>,
    /// The four outer corner squares as seen (at the detected grid's first, last-column, last-row and far corners).
    pub squares: [CornerSquare; 4],
    /// The smallest separation (grey levels) among the squares told, if any was.
    pub contrast_grey: Option<f64>,
}

/// Orders the corners `found` in `gray` by the board's definition of its origin. An error (an input error: the
/// photo cannot show the origin) when the frame's handedness cannot be seen, when the colours choose the origin
/// but cannot be told, or when the squares contradict the definition (white corner squares where the origin must
/// be), naming what was seen.
pub fn orient(gray: &Mat, pattern: &Pattern, found: &Corners) -> Result<Orientation> {
    let detected = &found.points;
    if detected.len() != pattern.len() {
        return Err(VisionError::NoOrigin(format!("{} corners for a {pattern} board", detected.len())));
    }
    let handed = handedness(pattern, detected).ok_or_else(|| {
        VisionError::NoOrigin(format!("the {pattern} board is seen edge-on: its corners span no area"))
    })?;
    let squares = GridCorner::ALL.map(|c| corner_square(gray, pattern, detected, c));
    // The colour of the square at the detected grid's first corner, from every square told.
    let votes: Vec<Colour> = GridCorner::ALL
        .iter()
        .zip(&squares)
        .filter_map(|(c, s)| match s {
            CornerSquare::Told { colour, .. } if c.same_colour_as_first(pattern) => Some(*colour),
            CornerSquare::Told { colour, .. } => Some(colour.other()),
            _ => None,
        })
        .collect();
    let seen = || squares.iter().map(CornerSquare::describe).collect::<Vec<_>>().join(", ");
    if votes.iter().any(|v| *v != votes[0]) {
        return Err(VisionError::NoOrigin(format!(
            "the {pattern} board's corner squares contradict each other (seen from its first detected corner: {}); \
             is something lying on the board?",
            seen()
        )));
    }
    let first = (votes.len() >= MIN_TOLD).then(|| votes[0]);
    let colour_of = |c: GridCorner| first.map(|f| if c.same_colour_as_first(pattern) { f } else { f.other() });
    let right_handed: Vec<Symmetry> =
        Symmetry::all(pattern).into_iter().filter(|s| s.keeps_handedness() == handed).collect();
    // The colours choose when the right-handed readings start at squares of different colours.
    let by_colour = right_handed.iter().any(|s| {
        s.origin_corner().same_colour_as_first(pattern) != right_handed[0].origin_corner().same_colour_as_first(pattern)
    });
    let chosen: Vec<Symmetry> = match first {
        None if by_colour => {
            return Err(VisionError::NoOrigin(format!(
                "cannot tell which corner of the {pattern} board is its origin: the colours of its corner squares \
                 cannot be told apart (need {MIN_TOLD} of 4; seen: {}). Photograph it without glare or shadow on its \
                 corners, with the whole board and its white border in view",
                seen()
            )));
        }
        None => right_handed,
        Some(_) => right_handed.into_iter().filter(|s| colour_of(s.origin_corner()) == Some(Colour::Black)).collect(),
    };
    if chosen.is_empty() {
        return Err(VisionError::NoOrigin(no_black_origin(pattern, &seen())));
    }
    let contrast_grey = squares
        .iter()
        .filter_map(|s| match s {
            CornerSquare::Told { separation, .. } => Some(*separation),
            _ => None,
        })
        .reduce(f64::min);
    let readings = chosen
        .into_iter()
        .map(|symmetry| Reading { symmetry, corners_px: symmetry.apply(pattern, detected) })
        .collect();
    Ok(Orientation { readings, squares, contrast_grey })
}

/// Why no corner of a symmetric board qualifies.
fn no_black_origin(pattern: &Pattern, seen: &str) -> String {
    if pattern.cols % 2 == 0 {
        format!(
            "the {pattern} board's corner squares are white ({seen}), but its origin is defined at a black corner \
             square: use a board whose corner squares are black"
        )
    } else {
        format!(
            "the {pattern} board's black corner squares ({seen}) are where a {}x{} board's origin is: with x along \
             its {} inner corners, no right-handed frame (z into the table) starts at a black corner. Set \
             board.inner_corners = [{}, {}] and give board.robot_from_board in that frame",
            pattern.rows, pattern.cols, pattern.cols, pattern.rows, pattern.cols
        )
    }
}

/// Whether the detected grid, in the detector's order, is right-handed with z away from the camera: the 2-D cross
/// product of its column and row directions (image coordinates, y down), summed over its cells, is positive. None
/// if the cells span no area.
fn handedness(pattern: &Pattern, p: &[Point2<f64>]) -> Option<bool> {
    let (cols, rows) = (pattern.cols as usize, pattern.rows as usize);
    let mut sum = 0.0;
    let mut scale = 0.0;
    for b in 0..rows - 1 {
        for a in 0..cols - 1 {
            let o = p[b * cols + a];
            let (u, v) = (p[b * cols + a + 1] - o, p[(b + 1) * cols + a] - o);
            sum += u.x * v.y - u.y * v.x;
            scale += u.norm() * v.norm();
        }
    }
    (sum.abs() > 1e-3 * scale).then_some(sum > 0.0)
}

/// The grey level, colour and separation of the outer square at grid corner `corner`, sampled through the
/// homography of the 3x3 block of corners there (so perspective is followed): the median of a 5 x 5 patch half a
/// square wide at the centre of the corner square, of the inner square diagonal to it, and of the two squares beside
/// it.
fn corner_square(gray: &Mat, pattern: &Pattern, p: &[Point2<f64>], corner: GridCorner) -> CornerSquare {
    let cols = pattern.cols as usize;
    let (ka, kb) = ((pattern.cols - 1).min(2) as f64, (pattern.rows - 1).min(2) as f64);
    // Local grid coordinates (u, v) run inwards from the corner.
    let at = |u: f64, v: f64| {
        let a = if corner.last_col { f64::from(pattern.cols - 1) - u } else { u };
        let b = if corner.last_row { f64::from(pattern.rows - 1) - v } else { v };
        p[b as usize * cols + a as usize]
    };
    let src = [Point2::new(0.0, 0.0), Point2::new(ka, 0.0), Point2::new(0.0, kb), Point2::new(ka, kb)];
    let dst = src.map(|s| at(s.x, s.y));
    let Some(h) = homography(&src, &dst) else { return CornerSquare::Unclear { separation: 0.0 } };
    let level = |cu: f64, cv: f64| -> Option<f64> {
        let mut values = Vec::with_capacity(25);
        for du in [-0.25, -0.125, 0.0, 0.125, 0.25] {
            for dv in [-0.25, -0.125, 0.0, 0.125, 0.25] {
                let q = h * Vector3::new(cu + du, cv + dv, 1.0);
                let (x, y) = ((q.x / q.z).round(), (q.y / q.z).round());
                if !(q.z > 0.0 && x >= 0.0 && y >= 0.0 && x < f64::from(gray.cols()) && y < f64::from(gray.rows())) {
                    return None;
                }
                values.push(f64::from(*gray.at_2d::<u8>(y as i32, x as i32).ok()?));
            }
        }
        values.sort_by(f64::total_cmp);
        Some(values[values.len() / 2])
    };
    let (Some(square), Some(diagonal), Some(beside_u), Some(beside_v)) =
        (level(-0.5, -0.5), level(0.5, 0.5), level(0.5, -0.5), level(-0.5, 0.5))
    else {
        return CornerSquare::CutOff;
    };
    let darker = beside_u.min(beside_v) - square.max(diagonal);
    let lighter = square.min(diagonal) - beside_u.max(beside_v);
    if darker >= MIN_SEPARATION_GREY {
        CornerSquare::Told { colour: Colour::Black, separation: darker }
    } else if lighter >= MIN_SEPARATION_GREY {
        CornerSquare::Told { colour: Colour::White, separation: lighter }
    } else {
        CornerSquare::Unclear { separation: darker.max(lighter).max(0.0) }
    }
}

/// The homography taking four points to four others, or None if they are degenerate.
fn homography(src: &[Point2<f64>; 4], dst: &[Point2<f64>; 4]) -> Option<Matrix3<f64>> {
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for (k, (s, d)) in src.iter().zip(dst).enumerate() {
        let r = 2 * k;
        a.row_mut(r).copy_from_slice(&[s.x, s.y, 1.0, 0.0, 0.0, 0.0, -d.x * s.x, -d.x * s.y]);
        a.row_mut(r + 1).copy_from_slice(&[0.0, 0.0, 0.0, s.x, s.y, 1.0, -d.y * s.x, -d.y * s.y]);
        b[r] = d.x;
        b[r + 1] = d.y;
    }
    let h = a.lu().solve(&b)?;
    Some(Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::board::Detector;
    use opencv::core::{Point, Scalar, Vector, CV_8UC1};
    use opencv::imgproc;

    /// A photo of a `pattern` board drawn through the homography `h` (board mm to pixels) on a 480 x 360 grey
    /// table: squares (a, b) with a + b even are black, or odd with `mirrored`; one square of white border. Returns
    /// it with the true corners in the board's order.
    fn photo(pattern: &Pattern, h: &Matrix3<f64>, mirrored: bool) -> (Mat, Vec<Point2<f64>>) {
        let px = |x: f64, y: f64| {
            let q = h * Vector3::new(x, y, 1.0);
            Point2::new(q.x / q.z, q.y / q.z)
        };
        let mut img = Mat::new_rows_cols_with_default(360, 480, CV_8UC1, Scalar::all(120.0)).unwrap();
        let s = pattern.square_mm;
        let quad = |img: &mut Mat, x0: f64, y0: f64, x1: f64, y1: f64, grey: f64| {
            let pts: Vector<Point> = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
                .iter()
                .map(|&(x, y)| px(x, y))
                .map(|p| Point::new((p.x * 16.0).round() as i32, (p.y * 16.0).round() as i32))
                .collect();
            imgproc::fill_convex_poly(img, &pts, Scalar::all(grey), imgproc::LINE_8, 4).unwrap();
        };
        let (lo, hi) = pattern.outline_mm(1.0);
        quad(&mut img, lo.x, lo.y, hi.x, hi.y, 225.0);
        for a in -1..pattern.cols as i32 {
            for b in -1..pattern.rows as i32 {
                if (a + b).rem_euclid(2) == i32::from(mirrored) {
                    let (x, y) = (f64::from(a) * s, f64::from(b) * s);
                    quad(&mut img, x, y, x + s, y + s, 25.0);
                }
            }
        }
        let truth = pattern.object_points().iter().map(|p| px(p.x, p.y)).collect();
        (img, truth)
    }

    /// A view with perspective: x to the right and down a little, y down; the board's origin near (`x0`, `y0`).
    fn view(x0: f64, y0: f64) -> Matrix3<f64> {
        Matrix3::new(1.0, 0.15, x0, 0.1, 0.95, y0, 0.0004, 0.0002, 1.0)
    }

    /// The corners as a detector that applied `symmetry` would list them.
    fn as_detected(pattern: &Pattern, truth: &[Point2<f64>], symmetry: Symmetry) -> Corners {
        let mut points = truth.to_vec();
        for j in 0..pattern.rows {
            for i in 0..pattern.cols {
                points[symmetry.detected_index(pattern, i, j)] = truth[(j * pattern.cols + i) as usize];
            }
        }
        Corners { points, detector: Detector::Sector }
    }

    fn pattern(cols: u32, rows: u32) -> Pattern {
        Pattern { cols, rows, square_mm: 24.0 }
    }

    #[test]
    fn an_asymmetric_board_has_one_origin_whatever_the_detectors_order() {
        for p in [pattern(9, 6), pattern(6, 9), pattern(7, 4), pattern(8, 5), pattern(3, 2)] {
            let (img, truth) = photo(&p, &view(60.0, 50.0), false);
            for s in Symmetry::all(&p) {
                let o = orient(&img, &p, &as_detected(&p, &truth, s)).unwrap();
                assert_eq!(o.readings.len(), 1, "{p} {s:?}");
                assert_eq!(o.readings[0].corners_px, truth, "{p} {s:?}");
                assert_eq!(o.readings[0].symmetry, s, "{p}");
                assert!(o.contrast_grey.unwrap() > 150.0, "{:?}", o.squares);
            }
        }
    }

    #[test]
    fn a_symmetric_board_leaves_the_origins_at_its_black_corners_to_the_hint() {
        // (pattern, readings left): both counts even (all corner squares black), both odd (two black, diagonal),
        // square boards (their transposes count too).
        for (p, n) in [(pattern(10, 4), 2), (pattern(7, 5), 2), (pattern(4, 4), 4), (pattern(5, 5), 2)] {
            let (img, truth) = photo(&p, &view(60.0, 50.0), false);
            for s in Symmetry::all(&p) {
                let o = orient(&img, &p, &as_detected(&p, &truth, s)).unwrap();
                assert_eq!(o.readings.len(), n, "{p} {s:?}");
                assert!(o.readings.iter().any(|r| r.corners_px == truth), "{p} {s:?}");
                // Every reading is the true one turned about the board's centre: corner (0, 0) of each is a corner
                // of the true grid, and none is a mirror image.
                assert!(o.readings.iter().all(|r| r.symmetry.keeps_handedness() == s.keeps_handedness()));
            }
        }
    }

    #[test]
    fn glare_or_the_image_edge_on_the_corner_squares_is_said_not_guessed() {
        let p = pattern(9, 6);
        // The board's left end beyond the image's left edge: two corner squares cut off, the other two still tell.
        let edge_on_left = Matrix3::new(1.0, 0.0, 10.0, 0.05, 0.95, 50.0, 0.0004, 0.0002, 1.0);
        let (img, truth) = photo(&p, &edge_on_left, false);
        let detected = as_detected(&p, &truth, Symmetry { transpose: false, reverse_cols: true, reverse_rows: true });
        let o = orient(&img, &p, &detected).unwrap();
        assert_eq!(o.readings[0].corners_px, truth);
        assert_eq!(o.squares.iter().filter(|s| **s == CornerSquare::CutOff).count(), 2, "{:?}", o.squares);
        // Glare over one of those two as well: one square is not enough to tell.
        let mut glared = img.clone();
        let far = truth[p.len() - 1];
        let centre = Point::new(far.x as i32 + 12, far.y as i32 + 14);
        imgproc::circle(&mut glared, centre, 30, Scalar::all(240.0), imgproc::FILLED, imgproc::LINE_8, 0).unwrap();
        let e = orient(&glared, &p, &detected).unwrap_err().to_string();
        assert!(e.contains("cannot tell which corner"), "{e}");
        assert!(e.contains("cut off by the image edge") && e.contains("unclear"), "{e}");
    }

    #[test]
    fn boards_that_cannot_meet_the_definition_are_refused_with_the_fix() {
        // Both counts odd, drawn the other way round: its black corners start left-handed frames only.
        let p = pattern(7, 5);
        let (img, truth) = photo(&p, &view(60.0, 50.0), true);
        let e = orient(&img, &p, &as_detected(&p, &truth, Symmetry::AS_DETECTED)).unwrap_err().to_string();
        assert!(e.contains("board.inner_corners = [5, 7]"), "{e}");
        // Both even with white corner squares.
        let p = pattern(10, 4);
        let (img, truth) = photo(&p, &view(60.0, 50.0), true);
        let e = orient(&img, &p, &as_detected(&p, &truth, Symmetry::AS_DETECTED)).unwrap_err().to_string();
        assert!(e.contains("corner squares are white"), "{e}");
    }
}
