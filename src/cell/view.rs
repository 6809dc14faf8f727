//! Whether the arm is in the way of a photo. The controller's own model of the arm: a box around the turret, each
//! link with its joint servos, the hand, and the open fingers, each larger than the part by
//! [`MARGIN_MM`]; projected with the camera model, the hull of each box's corners is tested against the board's
//! region in the image (the region the detector searches). The arm covers the board if any box's hull comes within
//! [`MARGIN_PX`] of it, or any corner is not in front of the camera. The base is left out: it does not move, so it
//! is in every photo as it was in the registration's, like the bins. Pure: no I/O.

use crate::kinematics::{Joints, Kinematics};
use crate::projection::Camera;
use crate::vision::localize::convex_hull;
use nalgebra::{Matrix4, Point2, Point3, Vector3};

/// Added to every half width of the arm's parts (mm): the model is larger than the arm whatever its small
/// differences from the real one (servo horns, cables) and the camera model's error.
pub const MARGIN_MM: f64 = 10.0;

/// A box's hull this close to the board's region (px) covers it: the edges of a projected box bow a little under
/// the lens's distortion, where the hull of its corners is straight.
pub const MARGIN_PX: f64 = 4.0;

/// Half widths of the arm's parts (mm), across the arm's plane and in it, before the margin: the turret, the links
/// with the joint servos (28 x 34 mm cylinders), the hand, and the fingers.
const TURRET_HALF_MM: [f64; 2] = [17.0, 14.0];
const LINK_HALF_MM: [f64; 2] = [17.0, 14.0];
const HAND_HALF_MM: [f64; 2] = [14.0, 16.0];
/// The fingers: how far they reach back from the grasp point and past it, their thickness and depth (mm).
const FINGER_BACK_MM: f64 = 38.0;
const FINGER_PAST_MM: f64 = 6.0;
const FINGER_MM: f64 = 6.0;
const FINGER_DEPTH_HALF_MM: f64 = 8.0;

/// A box: centre, unit axes and half extents along them (mm).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Block {
    center: Point3<f64>,
    axes: [Vector3<f64>; 3],
    half: [f64; 3],
}

impl Block {
    /// The box around the segment `a`-`b` (extended by `pad` at each end), `half` wide along `lateral` (made
    /// square to the segment) and along the third axis; every half width grown by the margin.
    fn segment(a: Point3<f64>, b: Point3<f64>, lateral: Vector3<f64>, half: [f64; 2], pad: f64) -> Block {
        let u = (b - a).try_normalize(1e-9).unwrap_or(Vector3::z());
        let v = (lateral - u * lateral.dot(&u)).try_normalize(1e-9).unwrap_or(u.cross(&Vector3::x()));
        let w = u.cross(&v);
        Block {
            center: nalgebra::center(&a, &b),
            axes: [u, v, w],
            half: [(b - a).norm() / 2.0 + pad + MARGIN_MM, half[0] + MARGIN_MM, half[1] + MARGIN_MM],
        }
    }

    fn corners(&self) -> [Point3<f64>; 8] {
        std::array::from_fn(|k| {
            let s = |bit: usize| if k & (1 << bit) == 0 { -1.0 } else { 1.0 };
            self.center + (0..3).map(|i| self.axes[i] * s(i) * self.half[i]).sum::<Vector3<f64>>()
        })
    }
}

/// The camera's view of the board, to tell whether the arm is in it.
#[derive(Clone, Debug)]
pub struct ArmView {
    camera: Camera,
    kin: Kinematics,
    /// The board's region in the image (convex, px).
    region_px: Vec<Point2<f64>>,
    /// The finger gap when open (mm): the widest the fingers are while the arm waits for a photo.
    open_width_mm: f64,
}

impl ArmView {
    /// The view of `camera` on the board's image region `region_px` (convex), for an arm of kinematics `kin` whose
    /// fingers open `open_width_mm` apart.
    pub fn new(camera: Camera, kin: Kinematics, region_px: Vec<Point2<f64>>, open_width_mm: f64) -> ArmView {
        ArmView { camera, kin, region_px: convex_hull(region_px), open_width_mm }
    }

    /// Whether the arm at `q` may cover any of the board's region in a photo (conservatively: when in doubt, yes).
    pub fn covers(&self, q: &Joints) -> bool {
        self.blocks(q).iter().any(|b| {
            let pixels: Option<Vec<Point2<f64>>> =
                b.corners().iter().map(|c| self.camera.project_world(c).ok()).collect();
            pixels.is_none_or(|p| !separated(&convex_hull(p), &self.region_px, MARGIN_PX))
        })
    }

    /// The boxes of the arm at `q`, along the kinematic chain's frames as the arm is built.
    fn blocks(&self, q: &Joints) -> Vec<Block> {
        let f = self.kin.frames(q);
        let origin = |m: &Matrix4<f64>| Point3::from(m.fixed_view::<3, 1>(0, 3).into_owned());
        let axis = |m: &Matrix4<f64>, c: usize| m.fixed_view::<3, 1>(0, c).into_owned();
        let o: Vec<Point3<f64>> = f.iter().map(origin).collect();
        let pitch_axis = axis(&f[2], 2);
        let hand = axis(&f[5], 0);
        let palm = o[5] - hand * FINGER_BACK_MM;
        let finger_half = self.open_width_mm / 2.0 + FINGER_MM;
        vec![
            Block::segment(o[1], o[2], axis(&f[2], 0), TURRET_HALF_MM, LINK_HALF_MM[0]),
            Block::segment(o[2], o[3], pitch_axis, LINK_HALF_MM, LINK_HALF_MM[0]),
            Block::segment(o[3], o[4], pitch_axis, LINK_HALF_MM, LINK_HALF_MM[0]),
            Block::segment(o[4], palm, pitch_axis, HAND_HALF_MM, 0.0),
            Block::segment(palm, o[5] + hand * FINGER_PAST_MM, pitch_axis, [finger_half, FINGER_DEPTH_HALF_MM], 0.0),
        ]
    }
}

/// Whether two convex polygons are more than `gap` apart along one of their edges' normals (the separating axis
/// theorem). A polygon of fewer than three points is taken as its points.
fn separated(a: &[Point2<f64>], b: &[Point2<f64>], gap: f64) -> bool {
    let normals = |p: &[Point2<f64>]| -> Vec<nalgebra::Vector2<f64>> {
        (0..p.len())
            .filter_map(|i| {
                let e = p[(i + 1) % p.len()] - p[i];
                nalgebra::Vector2::new(-e.y, e.x).try_normalize(1e-12)
            })
            .collect()
    };
    let span = |p: &[Point2<f64>], n: &nalgebra::Vector2<f64>| {
        p.iter().map(|q| q.coords.dot(n)).fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)))
    };
    normals(a).iter().chain(normals(b).iter()).any(|n| {
        let ((alo, ahi), (blo, bhi)) = (span(a, n), span(b, n));
        alo > bhi + gap || blo > ahi + gap
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(x: f64, y: f64, side: f64) -> Vec<Point2<f64>> {
        convex_hull(vec![
            Point2::new(x, y),
            Point2::new(x + side, y),
            Point2::new(x + side, y + side),
            Point2::new(x, y + side),
        ])
    }

    #[test]
    fn convex_polygons_apart_overlapping_and_within_the_gap() {
        let a = square(0.0, 0.0, 10.0);
        assert!(separated(&a, &square(20.0, 0.0, 10.0), 4.0));
        assert!(!separated(&a, &square(5.0, 5.0, 10.0), 4.0));
        assert!(!separated(&a, &square(12.0, 0.0, 10.0), 4.0), "2 px apart is within the gap");
        // Apart only along a diagonal: an edge normal of neither square axis-aligned.
        let diamond = convex_hull(vec![
            Point2::new(25.0, 18.0),
            Point2::new(31.0, 24.0),
            Point2::new(25.0, 30.0),
            Point2::new(19.0, 24.0),
        ]);
        assert!(separated(&a, &diamond, 1.0));
    }
}
