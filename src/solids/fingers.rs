//! The gripper's two fingers as solids, and what a finger does to an object on the table that it meets: pushes it
//! sideways out of its way, or stops on its top. Pure geometry (robot frame, mm), shared by the planner (which
//! keeps them clear), the renderer (which draws them) and the world (which moves what they push).
//!
//! The model: each finger is a box along the hand from the palm (38 mm back from the grasp point) to 6 mm past it,
//! 6 mm thick along the pitch axis (the fingers' closing direction) and 16 mm wide across it, its inner face at half
//! the present opening from the grasp point. An object meets a finger where a point of the finger (sampled every
//! 2 mm or finer over its volume) lies inside the object's solid (a sphere, an upright cube turned about the vertical,
//! an upright cylinder). The object cannot sink into the table, so it escapes sideways: it is moved horizontally by
//! the least that takes the deepest such point out of it (a cube or cylinder slides straight away from the finger's
//! face); a ball met on its side (the finger's point nearest its centre beside it rather than above) is moved
//! exactly as far as it must go straight away from that point, along the contact's horizontal direction. A flat top met from above (a cube's,
//! a cylinder's) when that is shallower than the way out sideways does not move: the finger stops on it.

use super::Shape;
use crate::kinematics::{Joints, Kinematics};
use nalgebra::{Matrix3, Point2, Point3, Vector2, Vector3};

/// How far the fingers reach back from the grasp point along the hand, and past it (mm).
pub const FINGER_BACK_MM: f64 = 38.0;
/// See [`FINGER_BACK_MM`].
pub const FINGER_PAST_MM: f64 = 6.0;
/// A finger's thickness along the closing direction (mm).
pub const FINGER_THICKNESS_MM: f64 = 6.0;
/// A finger's width across the closing direction and the hand (mm).
pub const FINGER_WIDTH_MM: f64 = 16.0;

/// Finger points are sampled at most this far apart (mm): a push is found within this of its true depth.
const SAMPLE_MM: f64 = 2.0;

/// One finger: an oriented box. The columns of `axes` are its unit axes (along the hand, along the closing
/// direction, across both), `half` its half extents along them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Finger {
    pub center: Point3<f64>,
    pub axes: Matrix3<f64>,
    pub half: Vector3<f64>,
}

/// What a finger does to an object it meets.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Contact {
    /// The object must move this far (horizontal, mm) to clear the finger.
    Push(Vector2<f64>),
    /// The finger rests on the object's flat top.
    Stop,
}

/// The two fingers of a hand whose grasp point is `tool`, pointing along the unit `hand` axis, closing along the
/// unit `closing` axis (the pitch axis), `opening_mm` apart (inner faces).
pub fn fingers(tool: Point3<f64>, hand: Vector3<f64>, closing: Vector3<f64>, opening_mm: f64) -> [Finger; 2] {
    let u = hand.normalize();
    let v = (closing - u * closing.dot(&u)).normalize();
    let w = u.cross(&v);
    let palm = tool - u * FINGER_BACK_MM;
    let tip = tool + u * FINGER_PAST_MM;
    [-1.0, 1.0].map(|side| {
        let offset = v * side * (opening_mm + FINGER_THICKNESS_MM) / 2.0;
        Finger {
            center: nalgebra::center(&palm, &tip) + offset,
            axes: Matrix3::from_columns(&[u, v, w]),
            half: Vector3::new((tip - palm).norm() / 2.0, FINGER_THICKNESS_MM / 2.0, FINGER_WIDTH_MM / 2.0),
        }
    })
}

/// The two fingers of the arm at joints `q`, `opening_mm` apart: along the tool's x axis, closing along the pitch
/// axis (the z axis of the shoulder's frame).
pub fn hand_fingers(kin: &Kinematics, q: &Joints, opening_mm: f64) -> [Finger; 2] {
    let f = kin.frames(q);
    let column = |m: &nalgebra::Matrix4<f64>, c: usize| m.fixed_view::<3, 1>(0, c).into_owned();
    let tool = Point3::from(column(&f[5], 3));
    fingers(tool, column(&f[5], 0), column(&f[2], 2), opening_mm)
}

/// The room the two fingers of the arm at joints `q` pass through as they close from `open_mm` apart to `closed_mm`
/// (or open from one to the other): each finger's box stretched along the closing direction over its whole way.
pub fn hand_closing(kin: &Kinematics, q: &Joints, open_mm: f64, closed_mm: f64) -> [Finger; 2] {
    hand_fingers(kin, q, (open_mm + closed_mm) / 2.0).map(|f| f.thickened((open_mm - closed_mm).abs() / 4.0))
}

impl Finger {
    /// The finger `mm` thicker on each side along the closing direction.
    fn thickened(&self, mm: f64) -> Finger {
        Finger { half: self.half + Vector3::new(0.0, mm, 0.0), ..*self }
    }

    /// The finger grown by `margin_mm` on every side: the room a plan keeps between a finger and what it must not
    /// touch.
    pub fn grown(&self, margin_mm: f64) -> Finger {
        Finger { half: self.half.add_scalar(margin_mm), ..*self }
    }

    /// Whether the finger meets an object of `shape` whose centre is at `center` (a sample of the finger inside
    /// it: grow the finger by the sample spacing, 2 mm, to be sure of a meeting that shallow).
    pub fn meets(&self, shape: &Shape, center: &Point3<f64>) -> bool {
        if (self.center - center).norm() > self.bounding_radius_mm() + reach_mm(shape) {
            return false;
        }
        // A ball is met or not by its distance from the box where that decides it: no sample is inside a ball the box
        // does not reach into, and one is wherever the box reaches in deeper than a sample can be from its nearest.
        if let Shape::Ball { radius_mm } = *shape {
            let distance_mm = (center - self.nearest(center)).norm();
            let counts = self.sample_counts();
            let farthest_mm = (0..3).map(|k| self.half[k] / counts[k] as f64).fold(0.0, |a, h| a + h * h).sqrt();
            if distance_mm >= radius_mm || distance_mm < radius_mm - farthest_mm {
                return distance_mm < radius_mm;
            }
        }
        self.sampled_meets(shape, center)
    }

    /// Whether one of the finger's samples is inside an object of `shape` whose centre is at `center`.
    fn sampled_meets(&self, shape: &Shape, center: &Point3<f64>) -> bool {
        self.samples()
            .any(|p| inside_along(shape, &(p - center), &Vector2::x()).is_some_and(|(lo, hi)| lo < 0.0 && hi > 0.0))
    }

    /// The finger's lowest point's height (mm).
    pub fn lowest_mm(&self) -> f64 {
        self.center.z - (0..3).map(|k| (self.axes[(2, k)] * self.half[k]).abs()).sum::<f64>()
    }

    /// The radius of a sphere around the finger's centre that holds it.
    fn bounding_radius_mm(&self) -> f64 {
        self.half.norm()
    }

    /// How many steps apart the samples are along each axis: at most `SAMPLE_MM` each.
    fn sample_counts(&self) -> Vector3<usize> {
        self.half.map(|h| (2.0 * h / SAMPLE_MM).ceil().max(1.0) as usize)
    }

    /// Sample points over the finger's volume, at most `SAMPLE_MM` apart along each axis.
    fn samples(&self) -> impl Iterator<Item = Point3<f64>> + '_ {
        let n = self.sample_counts();
        let along = move |k: usize, i: usize| -self.half[k] + 2.0 * self.half[k] * i as f64 / n[k] as f64;
        (0..=n[0]).flat_map(move |i| {
            (0..=n[1]).flat_map(move |j| {
                (0..=n[2]).map(move |l| self.center + self.axes * Vector3::new(along(0, i), along(1, j), along(2, l)))
            })
        })
    }

    /// What the finger does to an object of `shape` whose centre is at `center` (resting on a surface below it):
    /// nothing if they do not meet; else the least horizontal move (over `DIRECTIONS` directions) that takes the
    /// whole finger out of it and that `free` allows (the way is clear; if no way is, the least move of all), or a
    /// stop on its flat top if the finger is in it less deep than that from above.
    pub fn contact(&self, shape: &Shape, center: &Point3<f64>, free: impl Fn(Vector2<f64>) -> bool) -> Option<Contact> {
        if (self.center - center).norm() > self.bounding_radius_mm() + reach_mm(shape) {
            return None;
        }
        if let Some(contact) = self.ball_on_side(shape, center, &free) {
            return contact;
        }
        let offsets: Vec<Vector3<f64>> = self.samples().map(|p| p - center).collect();
        let is_inside =
            |d: &Vector3<f64>| inside_along(shape, d, &Vector2::x()).is_some_and(|(lo, hi)| lo < 0.0 && hi > 0.0);
        let inside: Vec<&Vector3<f64>> = offsets.iter().filter(|d| is_inside(d)).collect();
        if inside.is_empty() {
            return None;
        }
        let mut moves: Vec<(f64, Vector2<f64>)> = (0..DIRECTIONS)
            .map(|k| {
                let dir = Vector2::new(1.0, 0.0).rotate_deg(360.0 * k as f64 / DIRECTIONS as f64);
                // The finger and the object are convex: the moves along `dir` at which they meet form one interval
                // around 0, the union of every point's; out of it past its end.
                let t =
                    offsets.iter().filter_map(|d| inside_along(shape, d, &dir).map(|(_, hi)| hi)).fold(0.0, f64::max);
                (t, dir)
            })
            .collect();
        moves.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (push, along) = moves.iter().copied().find(|(t, dir)| free(dir * *t)).unwrap_or(moves[0]);
        let from_above = match *shape {
            Shape::Ball { .. } => f64::INFINITY,
            _ => inside.iter().map(|d| shape.half_height_mm() - d.z).fold(0.0, f64::max),
        };
        // Just past touching, so that the finger and the object then no longer meet despite rounding.
        Some(if from_above < push { Contact::Stop } else { Contact::Push(along * (push + 1e-6)) })
    }

    /// The point of the finger nearest to `p`.
    fn nearest(&self, p: &Point3<f64>) -> Point3<f64> {
        let local = self.axes.transpose() * (p - self.center);
        self.center + self.axes * local.zip_map(&self.half, |x, h| x.clamp(-h, h))
    }

    /// A ball met on its side (the finger's point nearest its centre mostly beside it, not above): the exact least
    /// move straight away from that point that clears it, if `free` allows it; None if the ball is not met on its
    /// side (then the sampled search of [`Finger::contact`] decides). Some(None) if it is not met at all. Exact,
    /// so that a finger's face pushes a ball straight on: the sampled search, a step of `SAMPLE_MM` across a narrow
    /// face, turned it up to 5 degrees aside.
    fn ball_on_side(
        &self,
        shape: &Shape,
        center: &Point3<f64>,
        free: &impl Fn(Vector2<f64>) -> bool,
    ) -> Option<Option<Contact>> {
        let Shape::Ball { radius_mm: r } = *shape else { return None };
        let out = center - self.nearest(center);
        if out.norm() >= r {
            return Some(None);
        }
        let dir = out.xy().try_normalize(1e-9).filter(|_| out.xy().norm() >= 0.5 * out.norm())?;
        // Moving away from the finger's convex solid along `dir`, the distance to it only grows: bisect for r.
        let clear = |t: f64| {
            let moved = center + Vector3::new(dir.x, dir.y, 0.0) * t;
            (moved - self.nearest(&moved)).norm() >= r
        };
        let (mut lo, mut hi) = (0.0, 2.0 * r);
        while hi - lo > 1e-4 {
            let mid = (lo + hi) / 2.0;
            if clear(mid) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        free(dir * hi).then_some(Some(Contact::Push(dir * (hi + 1e-6))))
    }
}

/// The radius of a sphere around an object's centre that holds it (mm).
fn reach_mm(shape: &Shape) -> f64 {
    match *shape {
        Shape::Ball { radius_mm } => radius_mm,
        Shape::Cube { size_mm, .. } => size_mm * 0.87,
        Shape::Cylinder { diameter_mm, height_mm } => (diameter_mm / 2.0).hypot(height_mm / 2.0),
    }
}

/// Horizontal directions tried for a push.
const DIRECTIONS: usize = 36;

/// Turning a horizontal direction.
trait Turn {
    fn rotate_deg(self, deg: f64) -> Self;
}

impl Turn for Vector2<f64> {
    fn rotate_deg(self, deg: f64) -> Self {
        nalgebra::Rotation2::new(deg.to_radians()) * self
    }
}

/// For a point at `d` from an object's centre: the moves `t` of the object along the horizontal unit `dir` (its
/// centre at `t dir`) for which the point is inside it, an open interval; None if there are none.
fn inside_along(shape: &Shape, d: &Vector3<f64>, dir: &Vector2<f64>) -> Option<(f64, f64)> {
    let xy = Vector2::new(d.x, d.y);
    // Inside a disc of radius^2 `r2` about the moved centre: |xy - t dir|^2 < r2.
    let disc = |r2: f64| {
        let b = xy.dot(dir);
        let s = b * b - (xy.norm_squared() - r2);
        (s > 0.0).then(|| (b - s.sqrt(), b + s.sqrt()))
    };
    let h = shape.half_height_mm();
    if d.z.abs() >= h {
        return None;
    }
    match *shape {
        Shape::Ball { radius_mm } => disc(radius_mm * radius_mm - d.z * d.z),
        Shape::Cylinder { diameter_mm, .. } => disc(diameter_mm * diameter_mm / 4.0),
        Shape::Cube { size_mm, yaw_rad } => {
            let half = size_mm / 2.0;
            let rot = nalgebra::Rotation2::new(yaw_rad);
            let mut range = (f64::NEG_INFINITY, f64::INFINITY);
            for axis in [rot * Vector2::x(), rot * Vector2::y()] {
                let (o, v) = (xy.dot(&axis), dir.dot(&axis));
                let slab = if v.abs() < 1e-12 {
                    if o.abs() >= half {
                        return None;
                    }
                    (f64::NEG_INFINITY, f64::INFINITY)
                } else {
                    let (a, b) = ((o - half) / v, (o + half) / v);
                    (a.min(b), a.max(b))
                };
                range = (range.0.max(slab.0), range.1.min(slab.1));
            }
            (range.0 < range.1).then_some(range)
        }
    }
}

/// The horizontal footprint radius (mm) two objects keep between their centres when they touch, for objects pushed
/// into one another: the sum of their horizontal radii (a cube counted by its inscribed circle).
pub fn touching_mm(a: &Shape, b: &Shape) -> f64 {
    let r = |s: &Shape| match *s {
        Shape::Ball { radius_mm } => radius_mm,
        Shape::Cube { size_mm, .. } => size_mm / 2.0,
        Shape::Cylinder { diameter_mm, .. } => diameter_mm / 2.0,
    };
    r(a) + r(b)
}

/// Moves `b` (a horizontal centre) straight away from `a` until they are `touching_mm` apart; whether it moved.
pub fn shove(a: Point2<f64>, b: &mut Point2<f64>, touching_mm: f64) -> bool {
    let d = *b - a;
    let gap = d.norm();
    if gap >= touching_mm - 1e-6 {
        return false;
    }
    let dir = d.try_normalize(1e-9).unwrap_or(Vector2::x());
    *b = a + dir * touching_mm;
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fingers pointing straight down with the grasp point at `tool`, closing along y, `opening_mm` apart.
    fn down(tool: Point3<f64>, opening_mm: f64) -> [Finger; 2] {
        fingers(tool, -Vector3::z(), Vector3::y(), opening_mm)
    }

    /// A finger meeting an object with every way free.
    fn meet(f: &Finger, shape: &Shape, center: &Point3<f64>) -> Option<Contact> {
        f.contact(shape, center, |_| true)
    }

    const BALL: Shape = Shape::Ball { radius_mm: 10.0 };

    #[test]
    fn open_fingers_around_a_ball_do_not_touch_it() {
        let ball = Point3::new(0.0, 0.0, 10.0);
        for f in down(ball, 22.0) {
            assert_eq!(meet(&f, &BALL, &ball), None);
        }
        // The finger's inner face at 11 mm, its outer at 17 mm; its tip 6 mm below the grasp point.
        assert!((down(ball, 22.0)[0].lowest_mm() - 4.0).abs() < 1e-9);
    }

    #[test]
    fn a_finger_landing_beside_a_ball_pushes_it_away_along_the_contact() {
        // A neighbour 20 mm from the target across the fingers opened to 28 mm: the finger (14..20 mm) is in it.
        let target = Point3::new(0.0, 0.0, 10.0);
        let neighbour = Point3::new(0.0, 20.0, 10.0);
        let [_, right] = down(target, 28.0);
        let Some(Contact::Push(m)) = meet(&right, &BALL, &neighbour) else { panic!("no push") };
        // Out along +y by the finger's reach into it (its outer face at 20 mm, the ball's near side at 10 mm).
        assert!(m.x.abs() < 1e-6 && (m.y - 10.0).abs() < 0.3, "{m}");
        let moved = neighbour + Vector3::new(m.x, m.y, 0.0);
        assert_eq!(meet(&right, &BALL, &moved), None);
        // Open wide (40 mm: the finger at 20..26 mm) beside a ball 34 mm away: 2 mm of overlap.
        let far = Point3::new(0.0, 34.0, 10.0);
        let Some(Contact::Push(m)) = meet(&down(target, 40.0)[1], &BALL, &far) else { panic!("no push") };
        assert!((m.y - 2.0).abs() < 0.3, "{m}");
        // Where that way is not free, the ball goes the other way.
        let [_, right] = down(target, 40.0);
        let Some(Contact::Push(m)) = right.contact(&BALL, &far, |m| m.y < 0.0) else { panic!("no push") };
        assert!(m.y < 0.0 && m.norm() > 2.5, "{m}");
        assert_eq!(meet(&right, &BALL, &(far + Vector3::new(m.x, m.y, 0.0))), None);
        // Fingers up high pass over it.
        assert_eq!(meet(&down(Point3::new(0.0, 0.0, 40.0), 40.0)[1], &BALL, &far), None);
    }

    #[test]
    fn a_finger_stops_on_a_cube_it_lands_on_and_pushes_one_it_slides_beside() {
        let cube = Shape::Cube { size_mm: 20.0, yaw_rad: 0.0 };
        // The finger (y 14..20) over a cube whose top is 20 mm up, its tip 2 mm into it, its side 6 mm in.
        let under = Point3::new(0.0, 17.0, 10.0);
        assert_eq!(meet(&down(Point3::new(0.0, 0.0, 24.0), 28.0)[1], &cube, &under), Some(Contact::Stop));
        // Beside it, low: pushed out along +y (the finger's outer face at 20, the cube's near face at 17 - 10).
        let beside = Point3::new(0.0, 27.0, 10.0);
        let Some(Contact::Push(m)) = meet(&down(Point3::new(0.0, 0.0, 10.0), 28.0)[1], &cube, &beside) else {
            panic!("no push")
        };
        assert!(m.x.abs() < 1e-6 && (m.y - 3.0).abs() < 0.3, "{m}");
    }

    #[test]
    fn closing_fingers_sweep_the_room_between_where_they_start_and_end() {
        let ball = Point3::new(0.0, 0.0, 10.0);
        // The way of fingers closing from 40 mm to 20 mm (a finger from 20..26 to 10..16 mm from the grasp point): a
        // neighbour 18 mm beside the ball's centre and 17.9 mm behind it meets neither end but the way between.
        let neighbour = Point3::new(17.9, 18.0, 10.0);
        for opening_mm in [40.0, 20.0] {
            assert!(down(ball, opening_mm).iter().all(|f| !f.meets(&BALL, &neighbour)), "{opening_mm}");
        }
        let way = down(ball, 30.0).map(|f| f.thickened(5.0));
        assert!(way.iter().any(|f| f.meets(&BALL, &neighbour)));
        // It spans the two ends and no more.
        let (inner, outer) = (way[1].center.y - way[1].half.y, way[1].center.y + way[1].half.y);
        assert!((inner - 10.0).abs() < 1e-9 && (outer - 26.0).abs() < 1e-9, "{inner} {outer}");
    }

    #[test]
    fn a_ball_is_met_as_the_samples_say() {
        // A finger of a hand tilted 30 degrees from straight down, grown as a plan grows it; balls all round it.
        let hand = Vector3::new(0.5, 0.0, -(0.75f64).sqrt());
        let finger = fingers(Point3::new(0.0, 0.0, 10.0), hand, Vector3::y(), 28.0)[1].grown(2.0);
        let mut met = [0, 0];
        for (x, y, z) in (0..41).flat_map(|i| (0..41).flat_map(move |j| (0..9).map(move |k| (i, j, k)))) {
            let center = Point3::new(-40.0 + 2.03 * x as f64, -20.0 + 1.51 * y as f64, -10.0 + 7.1 * z as f64);
            let meets = finger.meets(&BALL, &center);
            assert_eq!(meets, finger.sampled_meets(&BALL, &center), "{center}");
            met[usize::from(meets)] += 1;
        }
        assert!(met[0] > 1000 && met[1] > 1000, "{met:?}");
    }

    #[test]
    fn shoved_objects_end_touching() {
        let mut b = Point2::new(15.0, 0.0);
        assert!(shove(Point2::origin(), &mut b, 20.0));
        assert!((b.x - 20.0).abs() < 1e-9);
        assert!(!shove(Point2::origin(), &mut b, 20.0));
    }
}
