//! The room things take on the table, seen from above (robot frame, mm): discs (balls, caps, bins) and turned
//! squares (cubes, the arm's base); whether two overlap, and how far one lies outside a rectangle. Pure geometry, for
//! checking scenarios.

use crate::solids::Shape;
use nalgebra::{Isometry3, Point2, Point3, Rotation2, Vector2};

/// Overlaps shallower than this (mm) are touching, not overlapping: scenario positions are written to 0.1 mm.
const TOUCH_MM: f64 = 1e-6;

/// A footprint on the table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Footprint {
    Disc {
        center: Point2<f64>,
        radius_mm: f64,
    },
    /// A square of half side `half_mm`, turned by `yaw_rad` about the vertical.
    Square {
        center: Point2<f64>,
        half_mm: f64,
        yaw_rad: f64,
    },
}

impl Footprint {
    /// The footprint of an object of `shape` whose centre is above `center`.
    pub fn of(shape: &Shape, center: Point2<f64>) -> Footprint {
        match *shape {
            Shape::Ball { radius_mm } => Footprint::Disc { center, radius_mm },
            Shape::Cylinder { diameter_mm, .. } => Footprint::Disc { center, radius_mm: diameter_mm / 2.0 },
            Shape::Cube { size_mm, yaw_rad } => Footprint::Square { center, half_mm: size_mm / 2.0, yaw_rad },
        }
    }

    /// The same footprint moved to `center`.
    pub fn at(self, center: Point2<f64>) -> Footprint {
        match self {
            Footprint::Disc { radius_mm, .. } => Footprint::Disc { center, radius_mm },
            Footprint::Square { half_mm, yaw_rad, .. } => Footprint::Square { center, half_mm, yaw_rad },
        }
    }

    /// Whether two footprints overlap (touching is not overlapping).
    pub fn overlaps(&self, other: &Footprint) -> bool {
        match (*self, *other) {
            (Footprint::Disc { center: a, radius_mm: ra }, Footprint::Disc { center: b, radius_mm: rb }) => {
                (a - b).norm() < ra + rb - TOUCH_MM
            }
            (Footprint::Disc { center, radius_mm }, square @ Footprint::Square { .. })
            | (square @ Footprint::Square { .. }, Footprint::Disc { center, radius_mm }) => {
                square.distance_to(center) < radius_mm - TOUCH_MM
            }
            (a @ Footprint::Square { .. }, b @ Footprint::Square { .. }) => {
                // Separating axes: the squares' edge directions.
                a.axes().into_iter().chain(b.axes()).all(|axis| {
                    let (lo_a, hi_a) = a.extent_along(&axis);
                    let (lo_b, hi_b) = b.extent_along(&axis);
                    hi_a.min(hi_b) - lo_a.max(lo_b) > TOUCH_MM
                })
            }
        }
    }

    /// How far (mm) the footprint reaches beyond the rectangle `lo`..`hi` of a frame placed by `robot_from_frame`
    /// on the table (0 if it lies inside).
    pub fn outside_mm(&self, robot_from_frame: &Isometry3<f64>, lo: Point2<f64>, hi: Point2<f64>) -> f64 {
        let local = |p: Point2<f64>| robot_from_frame.inverse_transform_point(&Point3::new(p.x, p.y, 0.0)).xy();
        let beyond = |p: Point2<f64>, r: f64| {
            [lo.x - (p.x - r), (p.x + r) - hi.x, lo.y - (p.y - r), (p.y + r) - hi.y].into_iter().fold(0.0, f64::max)
        };
        match *self {
            Footprint::Disc { center, radius_mm } => beyond(local(center), radius_mm),
            Footprint::Square { .. } => self.corners().into_iter().map(|c| beyond(local(c), 0.0)).fold(0.0, f64::max),
        }
    }

    /// The distance (mm) from a point to the footprint (0 inside).
    fn distance_to(&self, p: Point2<f64>) -> f64 {
        match *self {
            Footprint::Disc { center, radius_mm } => ((p - center).norm() - radius_mm).max(0.0),
            Footprint::Square { center, half_mm, yaw_rad } => {
                let local = Rotation2::new(-yaw_rad) * (p - center);
                Vector2::new((local.x.abs() - half_mm).max(0.0), (local.y.abs() - half_mm).max(0.0)).norm()
            }
        }
    }

    /// A square's edge directions.
    fn axes(&self) -> [Vector2<f64>; 2] {
        let yaw = match *self {
            Footprint::Square { yaw_rad, .. } => yaw_rad,
            Footprint::Disc { .. } => 0.0,
        };
        let r = Rotation2::new(yaw);
        [r * Vector2::x(), r * Vector2::y()]
    }

    /// A square's corners (a disc's centre).
    fn corners(&self) -> Vec<Point2<f64>> {
        match *self {
            Footprint::Disc { center, .. } => vec![center],
            Footprint::Square { center, half_mm, .. } => {
                let [u, v] = self.axes().map(|a| a * half_mm);
                vec![center + u + v, center + u - v, center - u - v, center - u + v]
            }
        }
    }

    /// The footprint's extent along a unit direction.
    fn extent_along(&self, axis: &Vector2<f64>) -> (f64, f64) {
        let along = self.corners().into_iter().map(|c| c.coords.dot(axis));
        along.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn disc(x: f64, y: f64, r: f64) -> Footprint {
        Footprint::Disc { center: Point2::new(x, y), radius_mm: r }
    }

    fn square(x: f64, y: f64, half: f64, yaw_deg: f64) -> Footprint {
        Footprint::Square { center: Point2::new(x, y), half_mm: half, yaw_rad: yaw_deg.to_radians() }
    }

    #[test]
    fn touching_is_not_overlapping() {
        assert!(!disc(0.0, 0.0, 10.0).overlaps(&disc(20.0, 0.0, 10.0)));
        assert!(disc(0.0, 0.0, 10.0).overlaps(&disc(19.9, 0.0, 10.0)));
        assert!(!square(0.0, 0.0, 10.0, 0.0).overlaps(&square(20.0, 5.0, 10.0, 0.0)));
        assert!(square(0.0, 0.0, 10.0, 0.0).overlaps(&square(19.9, 5.0, 10.0, 0.0)));
        assert!(!square(0.0, 0.0, 10.0, 0.0).overlaps(&disc(20.0, 0.0, 10.0)));
        assert!(disc(19.9, 0.0, 10.0).overlaps(&square(0.0, 0.0, 10.0, 0.0)));
    }

    #[test]
    fn turned_squares_reach_their_corners() {
        // Turned 45 degrees, a 20 mm square reaches 14.14 mm along x.
        assert!(square(0.0, 0.0, 10.0, 45.0).overlaps(&disc(24.0, 0.0, 10.0)));
        assert!(!square(0.0, 0.0, 10.0, 45.0).overlaps(&disc(24.2, 0.0, 10.0)));
        // Two squares whose corners almost meet, turned: separated along the second one's axis.
        assert!(!square(0.0, 0.0, 10.0, 45.0).overlaps(&square(24.2, 0.0, 10.0, 0.0)));
        assert!(square(0.0, 0.0, 10.0, 45.0).overlaps(&square(24.0, 0.0, 10.0, 0.0)));
    }

    #[test]
    fn outside_a_rectangle_is_measured_in_its_frame() {
        let frame = Isometry3::translation(100.0, 0.0, 0.0);
        let (lo, hi) = (Point2::new(0.0, 0.0), Point2::new(50.0, 50.0));
        assert!(disc(110.0, 10.0, 10.0).outside_mm(&frame, lo, hi).abs() < 1e-9);
        assert!((disc(105.0, 10.0, 10.0).outside_mm(&frame, lo, hi) - 5.0).abs() < 1e-9);
        // A square turned 45 degrees with its centre 10 mm from an edge reaches 4.14 mm past it.
        let reach = square(110.0, 25.0, 10.0, 45.0).outside_mm(&frame, lo, hi);
        assert!((reach - (200.0f64.sqrt() - 10.0)).abs() < 1e-9, "{reach}");
    }
}
