//! Where the arm shows the marker to the camera: a set of poses spread over the camera's view above the board, at
//! several heights, hand pitches and base angles, in each of which the camera can see the whole ball between the
//! fingers. Pure: no I/O.
//!
//! The fingers close along the pitch axis, which is horizontal and square to the arm's vertical plane, so a camera
//! looking along that axis sees a finger in front of the ball; a pose is kept only if the line of sight is within
//! `MAX_SIGHT_TO_PLANE_DEG` of the arm's plane, the ball projects well inside the image, and no link of the arm
//! passes between the camera and the ball. The camera used is only a first guess (the registration with the config's
//! board pose); centimetres and degrees off are fine.

use crate::kinematics::{Joints, Kinematics, Pose};
use crate::projection::Camera;
use nalgebra::{Matrix4, Point2, Point3};

/// A pose to photograph the marker in.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MarkerPose {
    pub joints: Joints,
    /// The grasp point (mm) and the hand's pitch (deg).
    pub grasp_mm: Point3<f64>,
    pub pitch_deg: f64,
    /// Where the guessed camera expects the marker (px) and how large (radius, px).
    pub expected_px: Point2<f64>,
    pub expected_radius_px: f64,
}

/// What the planner needs to know of the cell.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scene {
    pub kinematics: Kinematics,
    /// The camera as first guessed (`camera_from_world` is camera-from-robot).
    pub camera: Camera,
    /// The board's rectangle in the robot frame (min and max corners, border included).
    pub board_min_mm: Point2<f64>,
    pub board_max_mm: Point2<f64>,
    pub marker_radius_mm: f64,
}

/// The line of sight may be at most this far from the arm's vertical plane (deg): farther, a finger hides the ball.
pub const MAX_SIGHT_TO_PLANE_DEG: f64 = 28.0;
/// Marker heights above the table (mm).
const HEIGHTS_MM: [f64; 5] = [60.0, 90.0, 120.0, 150.0, 180.0];
/// Hand pitches (deg below the horizontal).
const PITCHES_DEG: [f64; 4] = [0.0, 30.0, 60.0, 90.0];
/// Grid step over the board and beyond its edges (mm).
const GRID_MM: f64 = 20.0;
const BEYOND_BOARD_MM: f64 = 40.0;
/// Nearer the base axis than this (mm) the base angle is ill-defined and the arm folds on itself.
const MIN_RADIUS_MM: f64 = 90.0;
/// The ball stays this many of its radii, plus a margin for a poor first guess (px), inside the image.
const EDGE_RADII: f64 = 3.0;
const GUESS_MARGIN_PX: f64 = 40.0;
/// A link passing the line of sight closer than its half width plus the ball's radius plus this hides it (mm).
const LINK_HALF_WIDTH_MM: f64 = 17.0;
const SIGHT_MARGIN_MM: f64 = 4.0;
/// The line of sight is checked up to this far in front of the ball's near side (mm): nearer than that the palm and
/// fingers are beside the ball, not in front of it.
const NEAR_BALL_MM: f64 = 25.0;

/// Every pose over and around the board in which the guessed camera sees the whole marker, each reachable (joint
/// limits, the table) from near `start`.
pub fn candidates(scene: &Scene, start: &Joints) -> Vec<MarkerPose> {
    let (lo, hi) = (scene.board_min_mm, scene.board_max_mm);
    let steps = |a: f64, b: f64| {
        let n = ((b - a + 2.0 * BEYOND_BOARD_MM) / GRID_MM).floor() as usize;
        (0..=n).map(move |k| a - BEYOND_BOARD_MM + k as f64 * GRID_MM)
    };
    let mut out = Vec::new();
    for x in steps(lo.x, hi.x) {
        for y in steps(lo.y, hi.y) {
            if x.hypot(y) < MIN_RADIUS_MM {
                continue;
            }
            for &z in &HEIGHTS_MM {
                for &pitch_deg in &PITCHES_DEG {
                    let Ok(joints) = scene.kinematics.ik(&Pose::new(x, y, z, pitch_deg), start) else { continue };
                    // The base facing the marker: reaching over the back would swing the hand round through the
                    // cell between poses.
                    let turn = (joints.0[0] - y.atan2(x) + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU);
                    if (turn - std::f64::consts::PI).abs() > std::f64::consts::FRAC_PI_2 {
                        continue;
                    }
                    if let Some(pose) = visible(scene, joints, Point3::new(x, y, z), pitch_deg) {
                        out.push(pose);
                    }
                }
            }
        }
    }
    out
}

/// The pose if the guessed camera sees the whole marker in it.
fn visible(scene: &Scene, joints: Joints, grasp_mm: Point3<f64>, pitch_deg: f64) -> Option<MarkerPose> {
    let cam = &scene.camera;
    let i = &cam.intrinsics;
    let eye = cam.center();
    let expected_px = cam.project_world(&grasp_mm).ok()?;
    let distance = (grasp_mm - eye).norm();
    let expected_radius_px = 0.5 * (i.fx + i.fy) * (scene.marker_radius_mm / distance).asin().tan();
    let margin = EDGE_RADII * expected_radius_px + GUESS_MARGIN_PX;
    let inside = expected_px.x > margin
        && expected_px.y > margin
        && expected_px.x < f64::from(i.width) - margin
        && expected_px.y < f64::from(i.height) - margin;
    if !inside {
        return None;
    }
    let frames = scene.kinematics.frames(&joints);
    let column = |m: &Matrix4<f64>, c: usize| m.fixed_view::<3, 1>(0, c).into_owned();
    let sight = (grasp_mm - eye) / distance;
    // The tool frame's z is the pitch axis, along which the fingers close.
    if sight.dot(&column(&frames[5], 2)).abs() > MAX_SIGHT_TO_PLANE_DEG.to_radians().sin() {
        return None;
    }
    let point = |m: &Matrix4<f64>| Point3::from(column(m, 3));
    let hand = column(&frames[5], 0);
    let links = [
        (point(&frames[2]), point(&frames[3])),
        (point(&frames[3]), point(&frames[4])),
        (point(&frames[4]), grasp_mm - hand * 30.0),
    ];
    let near_end = grasp_mm - sight * (scene.marker_radius_mm + NEAR_BALL_MM);
    let clear = LINK_HALF_WIDTH_MM + scene.marker_radius_mm + SIGHT_MARGIN_MM;
    if links.iter().any(|(a, b)| segment_distance(&eye, &near_end, a, b) < clear) {
        return None;
    }
    Some(MarkerPose { joints, grasp_mm, pitch_deg, expected_px, expected_radius_px })
}

/// The shortest distance between segments ab and cd.
fn segment_distance(a: &Point3<f64>, b: &Point3<f64>, c: &Point3<f64>, d: &Point3<f64>) -> f64 {
    let (u, v, w) = (b - a, d - c, a - c);
    let (uu, uv, vv, uw, vw) = (u.dot(&u), u.dot(&v), v.dot(&v), u.dot(&w), v.dot(&w));
    let den = uu * vv - uv * uv;
    let mut s = if den > 1e-12 { ((uv * vw - vv * uw) / den).clamp(0.0, 1.0) } else { 0.0 };
    let t = ((uv * s + vw) / vv.max(1e-12)).clamp(0.0, 1.0);
    s = ((uv * t - uw) / uu.max(1e-12)).clamp(0.0, 1.0);
    ((a + u * s) - (c + v * t)).norm()
}

/// `n` of `candidates` spread as far apart as they go (over the image, the height and the hand's pitch), in an order
/// that keeps the arm's moves short and the hand turning only upwards from `start`.
pub fn spread(candidates: &[MarkerPose], n: usize, start: &Joints) -> Vec<MarkerPose> {
    if candidates.is_empty() {
        return Vec::new();
    }
    let feature = |p: &MarkerPose| {
        nalgebra::Vector4::new(
            p.expected_px.x / 100.0,
            p.expected_px.y / 100.0,
            p.grasp_mm.z / 40.0,
            p.pitch_deg / 30.0,
        )
    };
    let features: Vec<_> = candidates.iter().map(feature).collect();
    let mean = features.iter().fold(nalgebra::Vector4::zeros(), |s, f| s + f) / features.len() as f64;
    // The first is the one nearest the middle; then each next is the farthest from all chosen.
    let first =
        (0..features.len()).min_by(|&a, &b| (features[a] - mean).norm().total_cmp(&(features[b] - mean).norm()));
    let mut chosen: Vec<usize> = first.into_iter().collect();
    let mut nearest: Vec<f64> = features.iter().map(|f| (f - features[chosen[0]]).norm()).collect();
    while chosen.len() < n.min(candidates.len()) {
        let Some(next) = (0..features.len()).max_by(|&a, &b| nearest[a].total_cmp(&nearest[b])) else { break };
        if nearest[next] <= 0.0 {
            break;
        }
        chosen.push(next);
        for (k, f) in features.iter().enumerate() {
            nearest[k] = nearest[k].min((f - features[next]).norm());
        }
    }
    // By pitch, steepest first, so that the hand only ever turns up between poses (turning down while moving can
    // swing the marker into the table); within a pitch, nearest neighbour in joint space from the start.
    chosen.sort_by(|&a, &b| candidates[b].pitch_deg.total_cmp(&candidates[a].pitch_deg));
    let mut order = Vec::with_capacity(chosen.len());
    let mut here = *start;
    while let Some(&first) = chosen.first() {
        let pitch = candidates[first].pitch_deg;
        let k = (0..chosen.len())
            .filter(|&k| candidates[chosen[k]].pitch_deg == pitch)
            .min_by(|&a, &b| {
                let (qa, qb) = (candidates[chosen[a]].joints, candidates[chosen[b]].joints);
                qa.max_abs_diff(&here).total_cmp(&qb.max_abs_diff(&here))
            })
            .expect("the first is of its own pitch");
        let pose = candidates[chosen.remove(k)];
        here = pose.joints;
        order.push(pose);
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::projection::{Distortion, Intrinsics};
    use nalgebra::Vector3;

    fn scene() -> Scene {
        let intrinsics = Intrinsics {
            fx: 900.0,
            fy: 900.0,
            cx: 646.0,
            cy: 355.5,
            width: 1280,
            height: 720,
            distortion: Distortion::NONE,
        };
        let camera = Camera::look_at(
            intrinsics,
            &Point3::new(113.0, 282.0, 180.0),
            &Point3::new(150.5, 29.5, 0.0),
            &Vector3::z(),
        );
        Scene {
            kinematics: Kinematics::default(),
            camera,
            board_min_mm: Point2::new(63.0, -133.0),
            board_max_mm: Point2::new(238.0, 192.0),
            marker_radius_mm: 10.0,
        }
    }

    #[test]
    fn the_chosen_poses_are_spread_and_seen_across_the_fingers() {
        let s = scene();
        let start = Joints::from_deg([0.0, -60.0, 60.0, 0.0]);
        let all = candidates(&s, &start);
        assert!(all.len() > 40, "{} candidates", all.len());
        let chosen = spread(&all, 16, &start);
        assert_eq!(chosen.len(), 16);
        let heights: std::collections::BTreeSet<i64> = chosen.iter().map(|p| p.grasp_mm.z as i64).collect();
        let pitches: std::collections::BTreeSet<i64> = chosen.iter().map(|p| p.pitch_deg as i64).collect();
        let bases: Vec<f64> = chosen.iter().map(|p| p.joints.0[0].to_degrees()).collect();
        let base_span = bases.iter().copied().fold(f64::NEG_INFINITY, f64::max)
            - bases.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(heights.len() >= 3 && pitches.len() >= 3 && base_span > 15.0, "{heights:?} {pitches:?} {base_span}");
        for p in &chosen {
            let frames = s.kinematics.frames(&p.joints);
            let pitch_axis = frames[5].fixed_view::<3, 1>(0, 2).into_owned();
            let sight = (p.grasp_mm - s.camera.center()).normalize();
            let across = sight.dot(&pitch_axis).abs().asin().to_degrees();
            assert!(across <= MAX_SIGHT_TO_PLANE_DEG, "{across}");
            assert!(s.kinematics.refusal(&p.joints).is_none());
        }
    }

    #[test]
    fn segments_distance() {
        let p = |x, y, z| Point3::new(x, y, z);
        assert!(
            (segment_distance(&p(0.0, 0.0, 0.0), &p(10.0, 0.0, 0.0), &p(5.0, 3.0, -5.0), &p(5.0, 3.0, 5.0)) - 3.0)
                .abs()
                < 1e-12
        );
        assert!(
            (segment_distance(&p(0.0, 0.0, 0.0), &p(1.0, 0.0, 0.0), &p(3.0, 0.0, 0.0), &p(4.0, 0.0, 0.0)) - 2.0).abs()
                < 1e-12
        );
    }
}
