//! From pixels to the robot frame: a ball's centre from its silhouette, a point on a plane of the table, how big a
//! ball looks at a place, and the board's region in the image. Pure geometry on a calibrated, registered camera.

use crate::projection::{Camera, Intrinsics, Plane, ProjectionError};
use nalgebra::{Isometry3, Matrix3, Point2, Point3, Unit, Vector3};

/// A calibrated camera registered to the robot frame, and the size of the balls it looks for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Localizer {
    /// The camera, `camera_from_world` being camera-from-robot.
    pub camera: Camera,
    pub ball_radius_mm: f64,
}

/// A ball found from its silhouette.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BallFix {
    /// The ball's centre in the robot frame (z = the ball's radius: it rests on the table).
    pub center_mm: Point3<f64>,
    /// How far the silhouette's size puts the ball, over how far the table puts it: about 1 for a ball of the
    /// configured radius on the table, far from 1 for something else of that colour.
    pub size_ratio: f64,
}

impl Localizer {
    /// A localizer for a camera registered to the board, and the board's place in the robot frame.
    pub fn new(
        intrinsics: Intrinsics,
        camera_from_board: &Isometry3<f64>,
        robot_from_board: &Isometry3<f64>,
        ball_radius_mm: f64,
    ) -> Localizer {
        let camera_from_robot = camera_from_board * robot_from_board.inverse();
        Localizer { camera: Camera { intrinsics, camera_from_world: camera_from_robot }, ball_radius_mm }
    }

    /// The robot-frame point where a pixel's ray meets the table plane z = `height_mm`.
    pub fn on_plane(&self, pixel: Point2<f64>, height_mm: f64) -> Result<Point3<f64>, ProjectionError> {
        self.camera.intersect_plane(pixel, &Plane::z_equals(&Isometry3::identity(), height_mm))
    }

    /// The radius (px) a ball resting on the table shows when its centre is near `pixel`.
    pub fn expected_radius_px(&self, pixel: Point2<f64>) -> Result<f64, ProjectionError> {
        let center = self.on_plane(pixel, self.ball_radius_mm)?;
        let distance = (center - self.camera.center()).norm();
        let half_angle = (self.ball_radius_mm / distance).min(1.0).asin();
        let i = &self.camera.intrinsics;
        Ok(0.5 * (i.fx + i.fy) * half_angle.tan())
    }

    /// The centre of a ball from points on its silhouette's edge (px).
    ///
    /// The image of a sphere's centre is not the centre of its silhouette: off the optical axis the silhouette is
    /// an ellipse, larger on the side away from the axis. The edge rays instead form a cone around the ray to the
    /// centre, each at the same angle a to it: for the cone's unit axis d, u . d = cos a for every edge ray u.
    /// Solving u . w = 1 by least squares gives w = d / cos a; the centre lies on d, where it meets z = r.
    pub fn ball_center(&self, edge_px: &[Point2<f64>]) -> Result<BallFix, ProjectionError> {
        let (axis_cam, sin_a) = sphere_sight(&self.camera.intrinsics, edge_px)?;
        let axis = self.camera.camera_from_world.inverse_transform_vector(&axis_cam);
        let origin = self.camera.center();
        let t = (self.ball_radius_mm - origin.z) / axis.z;
        if !(t.is_finite() && t > 0.0) {
            return Err(ProjectionError::MissesPlane);
        }
        let size_ratio = if sin_a > 0.0 { self.ball_radius_mm / sin_a / t } else { f64::INFINITY };
        Ok(BallFix { center_mm: origin + axis * t, size_ratio })
    }

    /// The width (mm) across the horizontal unit `direction` of an upright object `height_mm` tall whose silhouette
    /// is `outline_px`. On the plane at half its height the silhouette is the footprint stretched along the view
    /// (its sides seen from above at elevation e add h cot e along the camera's horizontal direction u), so the
    /// footprint's width along d is the silhouette's extent along d less h cot e |u . d|.
    pub fn prism_width_mm(
        &self,
        outline_px: &[Point2<f64>],
        height_mm: f64,
        direction: &nalgebra::Vector2<f64>,
    ) -> Result<f64, ProjectionError> {
        let points: Vec<Point3<f64>> =
            outline_px.iter().map(|&p| self.on_plane(p, height_mm / 2.0)).collect::<Result<_, _>>()?;
        let along: Vec<f64> = points.iter().map(|p| p.xy().coords.dot(direction)).collect();
        let extent = along.iter().copied().fold(f64::NEG_INFINITY, f64::max)
            - along.iter().copied().fold(f64::INFINITY, f64::min);
        let n = points.len().max(1) as f64;
        let centre = points.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n;
        let view = Point3::from(centre) - self.camera.center();
        let horizontal = view.xy().norm();
        let (u, cot_e) = (view.xy() / horizontal.max(1e-9), horizontal / (-view.z).max(1e-9));
        Ok((extent - height_mm * cot_e * u.dot(direction).abs()).max(0.0))
    }

    /// The image polygon of a robot-frame rectangle on the table (corners `min`, `max` in x and y), taken at the
    /// heights given so that objects standing on its edge stay inside: the convex hull of all those corners' pixels.
    pub fn region_px(&self, min: Point2<f64>, max: Point2<f64>, heights_mm: &[f64]) -> Vec<Point2<f64>> {
        let mut points = Vec::new();
        for &z in heights_mm {
            for (x, y) in [(min.x, min.y), (max.x, min.y), (max.x, max.y), (min.x, max.y)] {
                if let Ok(p) = self.camera.project_world(&Point3::new(x, y, z)) {
                    points.push(p);
                }
            }
        }
        convex_hull(points)
    }
}

/// The ray (camera frame) to a sphere's centre from points on its silhouette's edge (px), and the sine of the
/// sphere's angular radius (its radius over its distance): the edge rays u form a cone around the axis d, u . d =
/// cos a for all of them, so the least-squares w of u . w = 1 is d / cos a. Needs only the intrinsics: it places a
/// ball wherever it is, in the air as on the table.
pub fn sphere_sight(
    intrinsics: &Intrinsics,
    edge_px: &[Point2<f64>],
) -> Result<(Unit<Vector3<f64>>, f64), ProjectionError> {
    let (mut a, mut b) = (Matrix3::zeros(), Vector3::zeros());
    for &p in edge_px {
        let u = intrinsics.unproject(p)?.into_inner();
        a += u * u.transpose();
        b += u;
    }
    let w = a.try_inverse().map(|inv| inv * b).filter(|w| w.norm() > 1.0).ok_or(ProjectionError::MissesPlane)?;
    Ok((Unit::new_normalize(w), (1.0 - 1.0 / w.norm_squared()).max(0.0).sqrt()))
}

/// The convex hull of points, counter-clockwise in image coordinates (Andrew's monotone chain).
pub(crate) fn convex_hull(mut points: Vec<Point2<f64>>) -> Vec<Point2<f64>> {
    points.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    points.dedup();
    if points.len() < 3 {
        return points;
    }
    let cross = |o: &Point2<f64>, a: &Point2<f64>, b: &Point2<f64>| (a - o).perp(&(b - o));
    let mut hull: Vec<Point2<f64>> = Vec::with_capacity(2 * points.len());
    for pass in [&points[..], &points.iter().rev().copied().collect::<Vec<_>>()[..]] {
        let start = hull.len();
        for p in pass {
            while hull.len() >= start + 2 && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0 {
                hull.pop();
            }
            hull.push(*p);
        }
        hull.pop();
    }
    hull
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_of_a_square_with_inner_points() {
        let pts = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (1.0, 1.0), (0.5, 1.5)];
        let hull = convex_hull(pts.iter().map(|&(x, y)| Point2::new(x, y)).collect());
        assert_eq!(hull.len(), 4);
        assert!(!hull.contains(&Point2::new(1.0, 1.0)));
    }
}
