//! Coloured objects in one photo: regions of the colour masks, circles fitted to their edges for balls (several per
//! region when balls touch), the contour for anything else, each with the colour most of its pixels have, its size
//! checked against what a ball of the configured radius looks like there, and its place in the robot frame.

use super::board::{Pattern, PRINTED_BORDER_SQUARES};
use super::color::{self, Classifier, Masks};
use super::localize::Localizer;
use super::white_balance::{BoardLight, BoardSampler, WhiteBalance};
use super::{Result, VisionError};
use crate::config::{ColorConfig, Config};
use crate::projection::Camera;
use nalgebra::{Point2, Point3, Vector2};
use opencv::core::{self, Mat, Point, Rect, Scalar, Vector};
use opencv::imgproc;
use opencv::prelude::*;
use serde::Serialize;

/// What a detection looks like.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// A circle: a ball.
    Ball,
    /// Any other shape of a configured colour.
    Object,
}

impl std::fmt::Display for Kind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Kind::Ball => "ball",
            Kind::Object => "object",
        })
    }
}

/// One object found in a photo.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection {
    pub color: String,
    pub kind: Kind,
    /// The silhouette's centre (balls) or the region's centroid (objects), px.
    pub pixel: Point2<f64>,
    /// The fitted circle's radius, or for an object the radius of a disc of its area, px.
    pub radius_px: f64,
    /// The share of its pixels inside its colour's ranges.
    pub color_share: f64,
    /// Its outline in the photo (px), for drawing.
    pub outline_px: Vec<Point2<f64>>,
    /// Where to grasp it in the robot frame (mm): a ball's centre, or an object's footprint centroid at its grasp
    /// height. Known only with a calibrated, registered camera.
    pub robot_mm: Option<Point3<f64>>,
}

impl Detection {
    /// The `detect` JSON (README): colour, kind, pixel, radius, and the robot-frame position when known.
    pub fn json(&self) -> serde_json::Value {
        let mut v = serde_json::json!({
            "color": self.color,
            "kind": self.kind,
            "pixel": [self.pixel.x, self.pixel.y],
            "radius_px": self.radius_px,
            "color_share": self.color_share,
        });
        if let Some(p) = self.robot_mm {
            v["robot_mm"] = serde_json::json!([p.x, p.y, p.z]);
        }
        v
    }
}

/// A region of colour that was not taken for an object, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct Rejected {
    pub pixel: Point2<f64>,
    pub reason: String,
    /// Its outline in the photo (px).
    pub outline_px: Vec<Point2<f64>>,
    /// Smaller than a quarter of the smallest ball's disc there: a speck of colour, not a thing on the board.
    pub speck: bool,
}

impl Rejected {
    /// A region of the masks (an outer contour in ROI pixels, the ROI at `offset` in the photo) rejected for `reason`.
    fn region(contour: &Vector<Point>, offset: Vector2<f64>, pixel: Point2<f64>, reason: String) -> Rejected {
        let outline_px = contour.iter().map(|p| Point2::new(f64::from(p.x), f64::from(p.y)) + offset).collect();
        Rejected { pixel, reason, outline_px, speck: false }
    }
}

/// What one photo shows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frame {
    pub detections: Vec<Detection>,
    pub rejected: Vec<Rejected>,
    /// The part of the photo searched (the board with a margin), px; empty when the whole photo was searched.
    pub region_px: Vec<Point2<f64>>,
    /// How the photo's colours were brought to the registration's light (None: the board was not measured, for
    /// want of a registered camera or of the board in view).
    pub white_balance: Option<WhiteBalance>,
}

/// What a photo is searched in: the board's region, the colour masks, and the white balance they were made with.
pub struct Search {
    pub region_px: Vec<Point2<f64>>,
    pub masks: Masks,
    pub white_balance: Option<WhiteBalance>,
}

/// The board's rectangle in the robot frame by the config's pose (its printed border included, and `margin_mm`
/// beyond it): the min and max corners in x and y.
pub fn board_rectangle_mm(config: &Config, margin_mm: f64) -> (Point2<f64>, Point2<f64>) {
    let [cols, rows] = config.board.inner_corners;
    let pattern = Pattern { cols, rows, square_mm: config.board.square_mm };
    let (lo, hi) = pattern.outline_mm(PRINTED_BORDER_SQUARES);
    let m = margin_mm;
    let rb = config.robot_from_board();
    let corners = [(lo.x - m, lo.y - m), (hi.x + m, lo.y - m), (hi.x + m, hi.y + m), (lo.x - m, hi.y + m)]
        .map(|(x, y)| rb * Point3::new(x, y, 0.0));
    let (xs, ys) = (corners.map(|p| p.x), corners.map(|p| p.y));
    let min = |v: [f64; 4]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let max = |v: [f64; 4]| v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (Point2::new(min(xs), min(ys)), Point2::new(max(xs), max(ys)))
}

/// A ball found without assuming it rests on the table (one held in the air): its circle and the points of its
/// silhouette's edge, from which [`super::localize::sphere_sight`] gives the ray to its centre.
#[derive(Clone, Debug, PartialEq)]
pub struct Sphere {
    /// The fitted circle (px).
    pub circle_px: Point2<f64>,
    pub radius_px: f64,
    /// Edge points on the circle (px), on the boundary between the ball's pixels and the rest.
    pub edge_px: Vec<Point2<f64>>,
    /// The share of the disc's pixels of the ball's colour.
    pub color_share: f64,
}

/// The detector of a cell: its colours, its ball size, and the camera if calibrated and registered.
#[derive(Clone, Debug)]
pub struct Detector {
    colors: Vec<ColorConfig>,
    classifier: Classifier,
    localizer: Option<Localizer>,
    /// Circle radii to accept without calibration (px).
    fallback_radius_px: (f64, f64),
    /// The board's rectangle in the robot frame (with its border and a margin), if the search is limited to it.
    board_mm: Option<(Point2<f64>, Point2<f64>)>,
    /// Per colour (config order) the height of its objects that are not balls (mm).
    object_heights_mm: Vec<f64>,
    /// Where the board's squares are in the photo, to measure its light (with a localizer).
    board_sampler: Option<BoardSampler>,
    /// The board's light in the registration photo; None: photos are used as they are.
    reference: Option<BoardLight>,
}

/// Circles this much smaller or larger than a ball of the configured radius looks at the region's centroid are
/// tried (the centroid of touching balls is between them).
const SIZE_TOLERANCE: (f64, f64) = (0.8, 1.25);
/// A ball's silhouette may put it this much nearer or farther than the table does (balls differ by a millimetre or
/// so) and still count as one of the cell's balls.
const BALL_SIZE_RATIO: (f64, f64) = (0.9, 1.1);
/// Share of a region's edge that its circles must explain for the region to be balls.
const MIN_EXPLAINED: f64 = 0.75;
/// Share of the directions around a circle where its edge must be seen.
const MIN_COVERAGE: f64 = 0.55;
/// An object most of whose pixels are not of one colour is two things touching, not an object.
const MIN_OBJECT_SHARE: f64 = 0.6;
/// Regions smaller than this share of the smallest ball's disc are specks.
const SPECK: f64 = 0.25;
/// What balls leave of their region, in pieces near each other (within a ball's diameter) that together are at
/// least this share of the smallest ball's disc, is the visible part of a ball they hide (touching balls leave
/// nothing beside their discs' rims; a ball hidden in their midst, a few slivers of 70 to 140 px² among 25 px balls).
const HIDDEN: f64 = 0.03;
/// The board's search margin beyond its border (mm).
const BOARD_MARGIN_MM: f64 = 15.0;

impl Detector {
    /// A detector for a config; `localizer` gives robot-frame positions and expected sizes; `board` limits the search
    /// to the board (only possible with a localizer).
    pub fn new(config: &Config, localizer: Option<Localizer>, board: bool) -> Detector {
        let board_mm = (board && localizer.is_some()).then(|| board_rectangle_mm(config, BOARD_MARGIN_MM));
        Detector {
            colors: config.colors.clone(),
            classifier: Classifier::new(&config.colors),
            localizer,
            fallback_radius_px: (f64::from(config.objects.min_radius_px), f64::from(config.objects.max_radius_px)),
            board_mm,
            object_heights_mm: config.colors.iter().map(|c| config.object_height_mm(&c.name)).collect(),
            board_sampler: localizer.map(|l| {
                let [cols, rows] = config.board.inner_corners;
                let pattern = Pattern { cols, rows, square_mm: config.board.square_mm };
                let camera_from_board = l.camera.camera_from_world * config.robot_from_board();
                BoardSampler::new(&l.camera.intrinsics, &camera_from_board, &pattern)
            }),
            reference: None,
        }
    }

    /// The same detector, bringing every photo to the board's light in the registration photo (`reference`, as
    /// stored with the registration; None: photos are used as they are).
    pub fn with_reference(self, reference: Option<BoardLight>) -> Detector {
        Detector { reference, ..self }
    }

    /// How a photo's colours are brought to the registration's light: the board measured in it against the
    /// reference; None without a registered camera or with too little of the board in view.
    pub fn white_balance(&self, bgr: &Mat) -> Result<Option<WhiteBalance>> {
        let Some(sampler) = &self.board_sampler else { return Ok(None) };
        Ok(sampler.measure(bgr)?.map(|m| WhiteBalance::new(&m, self.reference.as_ref())))
    }

    /// The board's light in a photo (a reference, when the photo is the registration's); None as for
    /// [`Detector::white_balance`].
    pub fn board_light(&self, bgr: &Mat) -> Result<Option<BoardLight>> {
        let Some(sampler) = &self.board_sampler else { return Ok(None) };
        Ok(sampler.measure(bgr)?.map(|m| m.light))
    }

    /// An object's width (mm) across the horizontal unit `direction` (the gripper's closing direction), from its
    /// outline and the configured object height; None without a localizer or for a ball (its diameter is known).
    pub fn width_across_mm(&self, d: &Detection, direction: &Vector2<f64>) -> Option<f64> {
        let l = self.localizer?;
        (d.kind == Kind::Object)
            .then(|| l.prism_width_mm(&d.outline_px, self.object_height_mm(&d.color), direction).ok())?
    }

    /// Where a rejected region lies on the table: its centroid at a ball's centre height (robot frame, mm) and how
    /// far its outline reaches from there (mm, at that height); None without a calibrated, registered camera.
    pub fn region_on_table(&self, r: &Rejected) -> Option<(Point3<f64>, f64)> {
        let l = self.localizer?;
        let center = l.on_plane(r.pixel, l.ball_radius_mm).ok()?;
        let reach = r.outline_px.iter().filter_map(|p| l.on_plane(*p, l.ball_radius_mm).ok());
        Some((center, reach.map(|p| (p - center).xy().norm()).fold(0.0, f64::max)))
    }

    /// The height of a colour's objects that are not balls (mm).
    fn object_height_mm(&self, color: &str) -> f64 {
        let k = self.colors.iter().position(|c| c.name == color);
        k.map_or_else(|| self.object_heights_mm.iter().copied().fold(0.0, f64::max), |k| self.object_heights_mm[k])
    }

    /// The board's region in the image that photos are searched in (convex, px): the board with its border and a
    /// margin, from the table up to the tallest object; None without a localizer or a search limited to the board.
    pub fn search_region_px(&self) -> Option<Vec<Point2<f64>>> {
        let (loc, (lo, hi)) = (self.localizer?, self.board_mm?);
        let tallest = self.object_heights_mm.iter().copied().fold(2.0 * loc.ball_radius_mm, f64::max);
        Some(loc.region_px(lo, hi, &[0.0, tallest]))
    }

    /// The camera model objects are located with (None without a calibrated, registered camera).
    pub fn camera(&self) -> Option<Camera> {
        self.localizer.map(|l| l.camera)
    }

    /// The configured colours, in order.
    pub fn colors(&self) -> &[ColorConfig] {
        &self.colors
    }

    /// The search region, the white balance and the masks of a photo.
    pub fn masks(&self, bgr: &Mat) -> Result<Search> {
        let size = bgr.size()?;
        if bgr.typ() != core::CV_8UC3 {
            return Err(VisionError::NotColour);
        }
        let full = Rect::new(0, 0, size.width, size.height);
        if let Some(loc) = self.localizer {
            let i = &loc.camera.intrinsics;
            if (i.width, i.height) != (size.width as u32, size.height as u32) {
                return Err(VisionError::SizeMismatch {
                    photo: (size.width as u32, size.height as u32),
                    calibration: (i.width, i.height),
                });
            }
        }
        let white_balance = self.white_balance(bgr)?;
        let map = white_balance.as_ref().and_then(WhiteBalance::map);
        let Some(region) = self.search_region_px() else {
            let masks = color::masks(bgr, &self.classifier, full, None, map.as_ref())?;
            return Ok(Search { region_px: Vec::new(), masks, white_balance });
        };
        let xs = region.iter().map(|p| p.x);
        let ys = region.iter().map(|p| p.y);
        let x0 = xs.clone().fold(f64::INFINITY, f64::min).floor().max(0.0) as i32;
        let y0 = ys.clone().fold(f64::INFINITY, f64::min).floor().max(0.0) as i32;
        let x1 = (xs.fold(f64::NEG_INFINITY, f64::max).ceil() as i32).min(size.width);
        let y1 = (ys.fold(f64::NEG_INFINITY, f64::max).ceil() as i32).min(size.height);
        if region.len() < 3 || x1 - x0 < 2 || y1 - y0 < 2 {
            return Err(VisionError::BoardOutOfView);
        }
        let roi = Rect::new(x0, y0, x1 - x0, y1 - y0);
        let mut mask = Mat::zeros(roi.height, roi.width, core::CV_8U)?.to_mat()?;
        let poly: Vector<Point> =
            region.iter().map(|p| Point::new((p.x - f64::from(x0)) as i32, (p.y - f64::from(y0)) as i32)).collect();
        imgproc::fill_convex_poly(&mut mask, &poly, Scalar::all(255.0), imgproc::LINE_8, 0)?;
        let masks = color::masks(bgr, &self.classifier, roi, Some(&mask), map.as_ref())?;
        Ok(Search { region_px: region, masks, white_balance })
    }

    /// Every object of a configured colour in a BGR photo.
    pub fn detect(&self, bgr: &Mat) -> Result<Frame> {
        let Search { region_px, masks, white_balance } = self.masks(bgr)?;
        let mut contours = Vector::<Vector<Point>>::new();
        imgproc::find_contours(
            &masks.any,
            &mut contours,
            imgproc::RETR_EXTERNAL,
            imgproc::CHAIN_APPROX_NONE,
            Point::new(0, 0),
        )?;
        let offset = Vector2::new(f64::from(masks.roi.x), f64::from(masks.roi.y));
        let mut frame = Frame { region_px, white_balance, ..Frame::default() };
        for contour in &contours {
            self.region(&masks, &contour, offset, &mut frame)?;
        }
        frame.detections = merge_duplicates(std::mem::take(&mut frame.detections));
        Ok(frame)
    }

    /// The balls of `color` whose circles have radii within `radius_px`, in the part of the photo within `window`
    /// (centre and radius, px; the whole photo if None), nearest the window's centre first. Nothing is assumed about
    /// where they are in space: for a ball held in the air, partly hidden by the fingers.
    pub fn spheres(
        &self,
        bgr: &Mat,
        color: &str,
        window: Option<(Point2<f64>, f64)>,
        radius_px: (f64, f64),
    ) -> Result<Vec<Sphere>> {
        let size = bgr.size()?;
        if bgr.typ() != core::CV_8UC3 {
            return Err(VisionError::NotColour);
        }
        let roi = match window {
            None => Rect::new(0, 0, size.width, size.height),
            Some((c, r)) => {
                let x0 = ((c.x - r).floor() as i32).clamp(0, size.width);
                let y0 = ((c.y - r).floor() as i32).clamp(0, size.height);
                let x1 = ((c.x + r).ceil() as i32).clamp(x0, size.width);
                let y1 = ((c.y + r).ceil() as i32).clamp(y0, size.height);
                Rect::new(x0, y0, x1 - x0, y1 - y0)
            }
        };
        if roi.width < 8 || roi.height < 8 {
            return Ok(Vec::new());
        }
        // Brought to the registration's light as the board's photos are (the board is behind the held ball).
        let map = self.white_balance(bgr)?.as_ref().and_then(WhiteBalance::map);
        let masks = color::masks(bgr, &self.classifier, roi, None, map.as_ref())?;
        let mut contours = Vector::<Vector<Point>>::new();
        imgproc::find_contours(
            &masks.any,
            &mut contours,
            imgproc::RETR_EXTERNAL,
            imgproc::CHAIN_APPROX_NONE,
            Point::new(0, 0),
        )?;
        let offset = Vector2::new(f64::from(roi.x), f64::from(roi.y));
        let mut found = Vec::new();
        for contour in &contours {
            if contour.len() < 8 {
                continue;
            }
            let points: Vec<Point2<f64>> =
                contour.iter().map(|p| Point2::new(f64::from(p.x), f64::from(p.y)) + offset).collect();
            for c in fit_circles(&points, radius_px) {
                let edge = edge_of(&points, &c);
                let radius = c.radius + 0.5;
                if let Some((name, share)) = self.vote(&masks, Shape::Disc(c.center - offset, radius))? {
                    if name == color {
                        found.push(Sphere {
                            circle_px: c.center,
                            radius_px: radius,
                            edge_px: edge,
                            color_share: share,
                        });
                    }
                }
            }
        }
        if let Some((c, _)) = window {
            found.sort_by(|a, b| (a.circle_px - c).norm().total_cmp(&(b.circle_px - c).norm()));
        }
        Ok(found)
    }

    /// The radius range (px) of a ball near `pixel`.
    fn radius_range(&self, pixel: Point2<f64>) -> (f64, f64) {
        match self.localizer.and_then(|l| l.expected_radius_px(pixel).ok()) {
            Some(r) => (SIZE_TOLERANCE.0 * r, SIZE_TOLERANCE.1 * r),
            None => self.fallback_radius_px,
        }
    }

    /// The objects of one region of the masks (an outer contour, in ROI pixels).
    fn region(&self, masks: &Masks, contour: &Vector<Point>, offset: Vector2<f64>, frame: &mut Frame) -> Result<()> {
        if contour.len() < 8 {
            return Ok(());
        }
        let m = imgproc::moments(contour, false)?;
        if m.m00 <= 0.0 {
            return Ok(());
        }
        let centroid = Point2::new(m.m10 / m.m00, m.m01 / m.m00) + offset;
        let (r_lo, r_hi) = self.radius_range(centroid);
        let area = m.m00;
        let points: Vec<Point2<f64>> =
            contour.iter().map(|p| Point2::new(f64::from(p.x), f64::from(p.y)) + offset).collect();
        if area < SPECK * std::f64::consts::PI * r_lo * r_lo {
            let reason = format!(
                "a speck: {area:.0} px² where a ball would be at least {:.0}",
                std::f64::consts::PI * r_lo * r_lo
            );
            frame.rejected.push(Rejected { speck: true, ..Rejected::region(contour, offset, centroid, reason) });
            return Ok(());
        }
        let (mut balls, discs, explained) = self.balls(masks, &points, (r_lo, r_hi))?;
        if balls.is_empty() {
            return self.object(masks, contour, (r_lo, r_hi), frame);
        }
        // What the discs leave of the region is looked at even when they explain its whole outline: a ball among
        // touching neighbours may reach the outline only in the notches between them. What is left is more balls (a
        // cluster), an object (a ball against a cube), a rejected region (a piece, or slivers near each other, of a
        // ball mostly hidden: the cell keeps its fingers off it), or nothing if smaller still; unless a lone circle
        // explained little of the region, which then is one object whose end looked round (a cap). What the balls
        // found in a piece leave of it is looked at in turn: a long cluster's rest holds more than one more ball,
        // and what is not a ball in it must still be accounted for.
        let mut others = Vector::<Vector<Point>>::new();
        let disc_px2 = std::f64::consts::PI * r_lo * r_lo;
        let speck_px2 = SPECK * disc_px2;
        let mut slivers = Vec::new();
        let mut pieces: Vec<Vector<Point>> = remainder(contour, &discs, offset)?.into_iter().collect();
        while let Some(rest) = pieces.pop() {
            let area = imgproc::contour_area(&rest, false)?;
            if area <= speck_px2 {
                slivers.push(rest);
                continue;
            }
            let edge: Vec<Point2<f64>> =
                rest.iter().map(|p| Point2::new(f64::from(p.x), f64::from(p.y)) + offset).collect();
            let (more, more_discs, _) = self.balls(masks, &edge, (r_lo, r_hi))?;
            if !more.is_empty() {
                balls.extend(more);
                // Searched again only if the new discs took at least a speck from it (so this ends); else it
                // is what it is, an object or a region.
                for piece in remainder(&rest, &more_discs, offset)? {
                    if imgproc::contour_area(&piece, false)? < area - speck_px2 {
                        pieces.push(piece);
                    } else {
                        others.push(piece);
                    }
                }
            } else if area >= std::f64::consts::PI * r_lo * r_lo {
                others.push(rest);
            } else if balls.len() == 1 && explained < 0.5 * points.len() as f64 {
                return self.object(masks, contour, (r_lo, r_hi), frame);
            } else {
                let m = imgproc::moments(&rest, false)?;
                let pixel = Point2::new(m.m10 / m.m00, m.m01 / m.m00) + offset;
                let reason = format!("a piece of {area:.0} px² beside a ball: neither a ball nor object-sized");
                frame.rejected.push(Rejected::region(&rest, offset, pixel, reason));
            }
        }
        for group in near_each_other(&slivers, 2.0 * r_hi)? {
            let area: f64 = group.iter().map(|p| imgproc::contour_area(p, false)).sum::<opencv::Result<f64>>()?;
            if area < HIDDEN * disc_px2 {
                continue;
            }
            let hull = hull_of(&group)?;
            let m = imgproc::moments(&hull, false)?;
            let pixel = Point2::new(m.m10 / m.m00, m.m01 / m.m00) + offset;
            let reason = format!("{area:.0} px² of colour between balls: a ball mostly hidden by them");
            frame.rejected.push(Rejected::region(&hull, offset, pixel, reason));
        }
        frame.detections.extend(balls);
        for rest in &others {
            self.object(masks, &rest, (r_lo, r_hi), frame)?;
        }
        Ok(())
    }

    /// The balls along an edge (photo pixels): circles fitted to it that are balls of the cell's (a rim of a cube or
    /// the end of a cap is dropped), with their discs and how many edge points they explain.
    fn balls(
        &self,
        masks: &Masks,
        points: &[Point2<f64>],
        range: (f64, f64),
    ) -> Result<(Vec<Detection>, Vec<Disc>, f64)> {
        let (mut balls, mut discs, mut explained) = (Vec::new(), Vec::new(), 0.0);
        for c in fit_circles(points, range) {
            let (n, disc) = (c.inliers.len(), (c.center, c.radius));
            if let Ok(ball) = self.ball(masks, points, c)? {
                balls.push(ball);
                explained += n as f64;
                discs.push(disc);
            }
        }
        Ok((balls, discs, explained))
    }

    /// A region that is not a ball (an outer contour in ROI pixels), if it is object-sized.
    fn object(
        &self,
        masks: &Masks,
        contour: &Vector<Point>,
        (r_lo, r_hi): (f64, f64),
        frame: &mut Frame,
    ) -> Result<()> {
        let offset = Vector2::new(f64::from(masks.roi.x), f64::from(masks.roi.y));
        let m = imgproc::moments(contour, false)?;
        if m.m00 <= 0.0 {
            return Ok(());
        }
        let centroid = Point2::new(m.m10 / m.m00, m.m01 / m.m00) + offset;
        let disc = (m.m00 / std::f64::consts::PI).sqrt();
        let points: Vec<Point2<f64>> = contour.iter().map(|p| Point2::new(f64::from(p.x), f64::from(p.y))).collect();
        if let Some((c, r)) = fit_circle(&points) {
            let on = points.iter().filter(|p| ((*p - c).norm() - r).abs() <= tolerance(r)).count();
            if on as f64 >= MIN_EXPLAINED * points.len() as f64 {
                // r_lo and r_hi are the expected radius times SIZE_TOLERANCE.
                let size = r * (SIZE_TOLERANCE.0 + SIZE_TOLERANCE.1) / (r_lo + r_hi);
                let reason = format!("round but {size:.2} times the size of a ball there ({r:.1} px)");
                frame.rejected.push(Rejected::region(contour, offset, centroid, reason));
                return Ok(());
            }
        }
        if disc < r_lo || disc > 2.5 * r_hi {
            let reason = format!(
                "not a ball and not object-sized: as large as a disc of {disc:.1} px, objects are {r_lo:.1}..{:.1}",
                2.5 * r_hi
            );
            frame.rejected.push(Rejected::region(contour, offset, centroid, reason));
            return Ok(());
        }
        let Some((color, share)) = self.vote(masks, Shape::Contour(contour))? else { return Ok(()) };
        if share < MIN_OBJECT_SHARE {
            let reason = format!("mixed colours: at most {:.0}% of it is {color}", share * 100.0);
            frame.rejected.push(Rejected::region(contour, offset, centroid, reason));
            return Ok(());
        }
        let grasp_height_mm = self.object_height_mm(&color) / 2.0;
        let robot_mm = match self.localizer.map(|l| l.on_plane(centroid, grasp_height_mm)) {
            Some(Ok(p)) => Some(p),
            Some(Err(e)) => {
                let reason = format!("cannot be placed on the table: {e}");
                frame.rejected.push(Rejected::region(contour, offset, centroid, reason));
                return Ok(());
            }
            None => None,
        };
        let outline_px = contour.iter().map(|p| Point2::new(f64::from(p.x), f64::from(p.y)) + offset).collect();
        frame.detections.push(Detection {
            color,
            kind: Kind::Object,
            pixel: centroid,
            radius_px: disc,
            color_share: share,
            outline_px,
            robot_mm,
        });
        Ok(())
    }

    /// A fitted circle as a ball: its colour, its size check and its centre in the robot frame; or why it is none.
    fn ball(&self, masks: &Masks, points: &[Point2<f64>], c: FittedCircle) -> Result<Result<Detection, String>> {
        let offset = Vector2::new(f64::from(masks.roi.x), f64::from(masks.roi.y));
        let edge = edge_of(points, &c);
        let radius = c.radius + 0.5;
        let Some((color, share)) = self.vote(masks, Shape::Disc(c.center - offset, radius))? else {
            return Ok(Err("no configured colour".into()));
        };
        let mut robot_mm = None;
        if let Some(l) = self.localizer {
            let fix = match l.ball_center(&edge) {
                Ok(fix) => fix,
                Err(e) => {
                    let reason = format!("a {color} circle that cannot be placed on the table: {e}");
                    return Ok(Err(reason));
                }
            };
            if !(BALL_SIZE_RATIO.0..=BALL_SIZE_RATIO.1).contains(&fix.size_ratio) {
                return Ok(Err(format!(
                    "a {color} circle of {radius:.1} px is {:.2} times the size of a {} mm ball there",
                    1.0 / fix.size_ratio,
                    l.ball_radius_mm
                )));
            }
            robot_mm = Some(fix.center_mm);
        }
        let outline_px = (0..48)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 48.0;
                c.center + Vector2::new(a.cos(), a.sin()) * radius
            })
            .collect();
        Ok(Ok(Detection {
            color,
            kind: Kind::Ball,
            pixel: c.center,
            radius_px: radius,
            color_share: share,
            outline_px,
            robot_mm,
        }))
    }

    /// The colour most of a shape's pixels have, with its share; None if no pixel has a configured colour.
    fn vote(&self, masks: &Masks, shape: Shape<'_>) -> Result<Option<(String, f64)>> {
        let (w, h) = (masks.roi.width, masks.roi.height);
        let (rect, inside): (Rect, Mat) = match shape {
            Shape::Disc(c, r) => {
                let x0 = ((c.x - r).floor() as i32).clamp(0, w - 1);
                let y0 = ((c.y - r).floor() as i32).clamp(0, h - 1);
                let x1 = ((c.x + r).ceil() as i32).clamp(x0 + 1, w);
                let y1 = ((c.y + r).ceil() as i32).clamp(y0 + 1, h);
                let rect = Rect::new(x0, y0, x1 - x0, y1 - y0);
                let mut m = Mat::zeros(rect.height, rect.width, core::CV_8U)?.to_mat()?;
                let center = Point::new(
                    ((c.x - f64::from(x0)) * 16.0).round() as i32,
                    ((c.y - f64::from(y0)) * 16.0).round() as i32,
                );
                imgproc::circle(&mut m, center, (r * 16.0).round() as i32, Scalar::all(255.0), -1, imgproc::LINE_8, 4)?;
                (rect, m)
            }
            Shape::Contour(contour) => filled(contour)?,
        };
        let inside_bytes = inside.data_bytes()?;
        let mut counts = vec![0usize; self.colors.len() + 1];
        for row in 0..rect.height {
            let labels = &masks.labels.at_row::<u8>(rect.y + row)?[rect.x as usize..(rect.x + rect.width) as usize];
            let ins = &inside_bytes[(row * rect.width) as usize..((row + 1) * rect.width) as usize];
            for (&l, &i) in labels.iter().zip(ins) {
                if i != 0 {
                    counts[usize::from(l)] += 1;
                }
            }
        }
        let total: usize = counts.iter().sum();
        let best = (1..counts.len()).max_by_key(|&k| counts[k]).filter(|&k| counts[k] > 0);
        Ok(best.map(|k| (self.colors[k - 1].name.clone(), counts[k] as f64 / total.max(1) as f64)))
    }
}

/// A circle in the photo: centre and radius (px).
type Disc = (Point2<f64>, f64);

/// The pixels whose colours are counted: a disc (centre and radius in ROI pixels) or a filled contour.
enum Shape<'a> {
    Disc(Point2<f64>, f64),
    Contour(&'a Vector<Point>),
}

/// A contour's bounding rectangle and, the size of it, a mask (255) of the contour filled.
fn filled(contour: &Vector<Point>) -> Result<(Rect, Mat)> {
    let rect = imgproc::bounding_rect(contour)?;
    let mut m = Mat::zeros(rect.height, rect.width, core::CV_8U)?.to_mat()?;
    let mut one = Vector::<Vector<Point>>::new();
    one.push(contour.clone());
    let shift = Point::new(-rect.x, -rect.y);
    imgproc::draw_contours(&mut m, &one, 0, Scalar::all(255.0), -1, imgproc::LINE_8, &core::no_array(), 0, shift)?;
    Ok((rect, m))
}

/// The outer contours (ROI pixels) of what is left of a region (`contour`, ROI pixels) once `discs` (photo pixels)
/// and a 3 px rim around each are taken out.
fn remainder(
    contour: &Vector<Point>,
    discs: &[(Point2<f64>, f64)],
    offset: Vector2<f64>,
) -> Result<Vector<Vector<Point>>> {
    let (rect, mut m) = filled(contour)?;
    for (c, r) in discs {
        let local = c - offset - Vector2::new(f64::from(rect.x), f64::from(rect.y));
        let center = Point::new(local.x.round() as i32, local.y.round() as i32);
        imgproc::circle(&mut m, center, (r + 3.0).ceil() as i32, Scalar::all(0.0), -1, imgproc::LINE_8, 0)?;
    }
    let mut rest = Vector::<Vector<Point>>::new();
    imgproc::find_contours(&m, &mut rest, imgproc::RETR_EXTERNAL, imgproc::CHAIN_APPROX_NONE, rect.tl())?;
    Ok(rest)
}

/// `pieces` (contours) in groups of those whose centroids are within `distance_px` of another of the group's.
fn near_each_other(pieces: &[Vector<Point>], distance_px: f64) -> Result<Vec<Vec<&Vector<Point>>>> {
    let mut groups: Vec<Vec<(&Vector<Point>, Point2<f64>)>> = Vec::new();
    for piece in pieces {
        let m = imgproc::moments(piece, false)?;
        let at = if m.m00 > 0.0 {
            Point2::new(m.m10 / m.m00, m.m01 / m.m00)
        } else {
            piece.get(0).map_or(Point2::origin(), |p| Point2::new(f64::from(p.x), f64::from(p.y)))
        };
        let near = |g: &Vec<(&Vector<Point>, Point2<f64>)>| g.iter().any(|(_, c)| (c - at).norm() <= distance_px);
        let mut joined = vec![(piece, at)];
        groups.retain_mut(|g| {
            if near(g) {
                joined.append(g);
                false
            } else {
                true
            }
        });
        groups.push(joined);
    }
    Ok(groups.into_iter().map(|g| g.into_iter().map(|(p, _)| p).collect()).collect())
}

/// The convex hull of contours' points, as a contour.
fn hull_of(contours: &[&Vector<Point>]) -> Result<Vector<Point>> {
    let points: Vector<Point> = contours.iter().flat_map(|c| c.iter()).collect();
    let mut hull = Vector::<Point>::new();
    imgproc::convex_hull(&points, &mut hull, false, true)?;
    Ok(hull)
}

/// The edge of a fitted circle's inliers: half a pixel out from the boundary pixels' centres, where it lies.
fn edge_of(points: &[Point2<f64>], c: &FittedCircle) -> Vec<Point2<f64>> {
    c.inliers
        .iter()
        .map(|&i| {
            let p = points[i];
            let out = (p - c.center).try_normalize(1e-9).unwrap_or_default();
            p + out * 0.5
        })
        .collect()
}

/// Two detections closer than half a radius are one.
fn merge_duplicates(mut found: Vec<Detection>) -> Vec<Detection> {
    found.sort_by(|a, b| b.radius_px.total_cmp(&a.radius_px));
    let mut kept: Vec<Detection> = Vec::with_capacity(found.len());
    for d in found {
        if !kept.iter().any(|k| (k.pixel - d.pixel).norm() < 0.5 * k.radius_px.max(d.radius_px)) {
            kept.push(d);
        }
    }
    kept
}

/// A circle and the indices of the edge points it explains.
#[derive(Clone, Debug, PartialEq)]
struct FittedCircle {
    center: Point2<f64>,
    radius: f64,
    inliers: Vec<usize>,
}

/// How far (px) an edge point may be from a circle and still be on it.
fn tolerance(radius: f64) -> f64 {
    (0.05 * radius).max(1.2)
}

/// The circle through three points.
fn circle_through(a: Point2<f64>, b: Point2<f64>, c: Point2<f64>) -> Option<(Point2<f64>, f64)> {
    let (ab, ac) = (b - a, c - a);
    let d = 2.0 * ab.perp(&ac);
    if d.abs() < 1e-9 {
        return None;
    }
    let (ab2, ac2) = (ab.norm_squared(), ac.norm_squared());
    let u = Vector2::new(ac.y * ab2 - ab.y * ac2, ab.x * ac2 - ac.x * ab2) / d;
    Some((a + u, u.norm()))
}

/// The least-squares (Kasa) circle through points.
fn fit_circle(points: &[Point2<f64>]) -> Option<(Point2<f64>, f64)> {
    let n = points.len() as f64;
    let mean = points.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / n;
    let (mut suu, mut suv, mut svv, mut suuu, mut svvv, mut suvv, mut svuu) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for p in points {
        let (u, v) = (p.x - mean.x, p.y - mean.y);
        suu += u * u;
        suv += u * v;
        svv += v * v;
        suuu += u * u * u;
        svvv += v * v * v;
        suvv += u * v * v;
        svuu += v * u * u;
    }
    let m = nalgebra::Matrix2::new(suu, suv, suv, svv);
    let rhs = Vector2::new(suuu + suvv, svvv + svuu) * 0.5;
    let c = m.try_inverse()? * rhs;
    let r = (c.norm_squared() + (suu + svv) / n).sqrt();
    Some((Point2::from(mean + c), r))
}

/// The share of 32 directions around `center` in which some of `points` lie.
fn coverage(center: Point2<f64>, points: impl Iterator<Item = Point2<f64>>) -> f64 {
    let mut bins = [false; 32];
    for p in points {
        let a = (p.y - center.y).atan2(p.x - center.x);
        let k = (((a + std::f64::consts::PI) / std::f64::consts::TAU * 32.0) as usize).min(31);
        bins[k] = true;
    }
    bins.iter().filter(|&&b| b).count() as f64 / 32.0
}

/// Circles with radii in `range` along a closed edge: the best-supported circle through three points of the
/// remaining edge (points a third, a fifth, ... of the way along each other, so that arcs of any length are tried),
/// refined by least squares on its inliers, accepted if its edge is seen all round enough; then again on the rest.
fn fit_circles(points: &[Point2<f64>], (r_lo, r_hi): (f64, f64)) -> Vec<FittedCircle> {
    let mut remaining: Vec<usize> = (0..points.len()).collect();
    let mut found = Vec::new();
    while remaining.len() >= 12 {
        let n = remaining.len();
        let inliers_of = |c: Point2<f64>, r: f64, among: &[usize]| -> Vec<usize> {
            let tol = tolerance(r);
            among.iter().copied().filter(|&i| ((points[i] - c).norm() - r).abs() <= tol).collect()
        };
        let mut best: Option<(Point2<f64>, f64, usize)> = None;
        for div in [3, 5, 8, 12] {
            let step = (n / div).max(1);
            for i in (0..n).step_by((n / 48).max(1)) {
                let [a, b, c] = [i, i + step, i + 2 * step].map(|k| points[remaining[k % n]]);
                let Some((center, r)) = circle_through(a, b, c) else { continue };
                if r < r_lo || r > r_hi {
                    continue;
                }
                let tol = tolerance(r);
                let (lo, hi) = ((r - tol).powi(2), (r + tol).powi(2));
                let count =
                    remaining.iter().filter(|&&k| (lo..=hi).contains(&(points[k] - center).norm_squared())).count();
                if best.is_none_or(|(_, _, b)| count > b) {
                    best = Some((center, r, count));
                }
            }
            // A circle that explains nearly all that is left will not be beaten by shorter arcs.
            if best.is_some_and(|(_, _, b)| b * 10 >= n * 9) {
                break;
            }
        }
        let Some((mut center, mut radius, _)) = best else { break };
        let mut inliers = inliers_of(center, radius, &remaining);
        for _ in 0..3 {
            let pts: Vec<Point2<f64>> = inliers.iter().map(|&i| points[i]).collect();
            let Some((c, r)) = fit_circle(&pts) else { break };
            let next = inliers_of(c, r, &remaining);
            if next.len() < inliers.len() || r < r_lo || r > r_hi {
                break;
            }
            (center, radius, inliers) = (c, r, next);
        }
        if inliers.len() < 8 || coverage(center, inliers.iter().map(|&i| points[i])) < MIN_COVERAGE {
            break;
        }
        remaining.retain(|i| !inliers.contains(i));
        found.push(FittedCircle { center, radius, inliers });
    }
    found
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ring(c: (f64, f64), r: f64, from: f64, to: f64, n: usize) -> Vec<Point2<f64>> {
        (0..n)
            .map(|k| {
                let a = from + (to - from) * k as f64 / n as f64;
                Point2::new(c.0 + r * a.cos(), c.1 + r * a.sin())
            })
            .collect()
    }

    #[test]
    fn one_circle_is_fitted_exactly() {
        let pts = ring((40.0, 30.0), 20.0, 0.0, std::f64::consts::TAU, 120);
        let c = fit_circles(&pts, (15.0, 25.0));
        assert_eq!(c.len(), 1);
        assert!((c[0].center - Point2::new(40.0, 30.0)).norm() < 1e-6 && (c[0].radius - 20.0).abs() < 1e-6);
    }

    #[test]
    fn two_touching_circles_are_separated() {
        // The outer edge of two overlapping discs of radius 20 whose centres are 34 apart: each arc is 2 acos(17/20)
        // short of a full circle.
        let gap = (17.0f64 / 20.0).acos();
        let mut pts = ring((0.0, 0.0), 20.0, gap, std::f64::consts::TAU - gap, 100);
        pts.extend(ring((34.0, 0.0), 20.0, std::f64::consts::PI + gap, 3.0 * std::f64::consts::PI - gap, 100));
        let mut c = fit_circles(&pts, (15.0, 25.0));
        c.sort_by(|a, b| a.center.x.total_cmp(&b.center.x));
        assert_eq!(c.len(), 2, "{c:?}");
        // The few points of the other arc within the inlier tolerance near the junction pull the fit by hundredths.
        assert!((c[0].center - Point2::new(0.0, 0.0)).norm() < 0.1, "{c:?}");
        assert!((c[1].center - Point2::new(34.0, 0.0)).norm() < 0.1, "{c:?}");
    }

    #[test]
    fn a_square_is_not_a_circle() {
        let mut pts = Vec::new();
        for k in 0..40 {
            let t = f64::from(k);
            pts.extend([(t, 0.0), (40.0, t), (40.0 - t, 40.0), (0.0, 40.0 - t)].map(|(x, y)| Point2::new(x, y)));
        }
        let c = fit_circles(&pts, (15.0, 30.0));
        let explained = c.iter().map(|c| c.inliers.len()).sum::<usize>() as f64 / pts.len() as f64;
        assert!(explained < MIN_EXPLAINED, "{explained}");
    }
}
