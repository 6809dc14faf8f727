//! Planning a pick before the arm moves: where to grasp, with which hand pitch, the approach, the straight descent
//! and lift, the carry over the bin; every segment solved by IK and time-scaled to the motion limits, and every
//! setpoint checked against the joint limits, the table and the speed limits; the fingers' solids along the descent
//! kept off every other object seen. And planning a push that separates objects that block each other's fingers.
//! Pure: no I/O.

use super::tuning::{BLEND_RAD, FINGER_CHECK_MM, ROUND_BELOW_MM, STRAIGHT_MM};
use super::tuning::{CLOSING_ROOM_MM, GRASP_SHIFT_MM, GRASP_SHIFT_STEP_MM, OPENING_STEP_MM};
use super::tuning::{
    EDGE_ROOM_MM, FINGER_ROOM_MM, JOINT_SAMPLES, LIFT_STEP_MM, LINE_SAMPLES, PITCH_STEP_DEG, PUSH_CONTACT_MM_S,
    PUSH_FACE_SHIFT_MM, PUSH_GAP_MM, PUSH_LANDING_MM, PUSH_MIN_MM, PUSH_MM, PUSH_ROOM_MM, PUSH_SPEED_UP_MM_S2,
    PUSH_STEP_MM, PUSH_TOP_MM_S, RELEASE_WITHIN_MM, SEPARATE_MM, TIMING_MARGIN,
};
use crate::arm::{check_setpoints, ArmSpec};
use crate::config::{Config, GripperConfig};
use crate::kinematics::{Joints, Kinematics, Pose};
use crate::solids::fingers::{hand_closing, hand_fingers, Finger, FINGER_THICKNESS_MM, FINGER_WIDTH_MM};
use crate::solids::Shape;
use crate::trajectory::{lerp_pose, line_path, time_optimal_along, MotionLimits, Progress, Setpoint};
use crate::vision::board::{Pattern, PRINTED_BORDER_SQUARES};
use crate::vision::detect::Kind;
use nalgebra::{Isometry3, Point2, Point3, Vector2, Vector4};
use std::fmt;

/// Something on the board the fingers must keep off, as the controller knows it: its centre (robot frame, mm) and
/// its solid (a ball as seen; anything else, or a region not taken for an object, as an upright cylinder around it).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obstacle {
    pub center_mm: Point3<f64>,
    pub shape: Shape,
}

impl Obstacle {
    /// The same, `margin_mm` larger all round: room kept for where it may be.
    pub fn grown(&self, margin_mm: f64) -> Obstacle {
        let shape = match self.shape {
            Shape::Ball { radius_mm } => Shape::Ball { radius_mm: radius_mm + margin_mm },
            Shape::Cylinder { diameter_mm, height_mm } => {
                Shape::Cylinder { diameter_mm: diameter_mm + 2.0 * margin_mm, height_mm: height_mm + 2.0 * margin_mm }
            }
            Shape::Cube { size_mm, yaw_rad } => Shape::Cube { size_mm: size_mm + 2.0 * margin_mm, yaw_rad },
        };
        Obstacle { shape, ..*self }
    }

    /// How far it reaches horizontally from its centre (mm).
    pub fn radius_mm(&self) -> f64 {
        match self.shape {
            Shape::Ball { radius_mm } => radius_mm,
            Shape::Cylinder { diameter_mm, .. } => diameter_mm / 2.0,
            Shape::Cube { size_mm, .. } => size_mm * std::f64::consts::FRAC_1_SQRT_2,
        }
    }
}

/// A planned push: the closed fingers set down beside a ball, moved straight so that it rolls from `from_mm` to
/// `to_mm` ahead of them, and lifted; each segment as setpoints at the control rate.
#[derive(Clone, Debug, PartialEq)]
pub struct PushPlan {
    pub from_mm: Point3<f64>,
    pub to_mm: Point3<f64>,
    /// From the present configuration down beside the ball: the approach (rounded into the descent, as a pick's, where
    /// that fits), then from setpoint `descend_at` on the grasp point's straight line down.
    pub to_push: Vec<Setpoint>,
    pub descend_at: usize,
    /// Straight along the push: meeting the ball at `PUSH_CONTACT_MM_S` at most, then up to `PUSH_TOP_MM_S`, slowing
    /// no harder than `cell.push_brake_mm_s2`.
    pub push: Vec<Setpoint>,
    /// Straight back up as high as a pick's straight descent starts (`STRAIGHT_MM`, or `cell.approach_mm` if less),
    /// rounded (as a pick's lift into its carry, where that fits) into the move over to that height above where the
    /// ball lands: the pushed ball's pick goes straight down from there.
    pub lift: Vec<Setpoint>,
    /// The gripper angle (deg) the pushed ball's pick opens the fingers to, and the setpoint of `lift` from which on
    /// they can be that far open without meeting anything (the ball where it was pushed to, or anything else): the
    /// gripper is told to open there, so that it is open for the pick before it starts. None if nowhere.
    pub open_deg: f64,
    pub open_at: Option<usize>,
}

impl PushPlan {
    /// Its segments in order, named.
    pub fn segments(&self) -> [(&'static str, &[Setpoint]); 4] {
        let (approach, descend) = self.to_push.split_at(self.descend_at);
        [("approach", approach), ("descend", descend), ("push", &self.push), ("lift", &self.lift)]
    }

    /// How long the approach takes (s): the part of the move before the straight line down.
    pub fn approach_s(&self) -> f64 {
        time_at(&self.to_push, self.descend_at)
    }
}

/// Something to pick: where to grasp it (robot frame, mm) and its bin's drop point.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Target {
    grasp_mm: Point3<f64>,
    drop_mm: Point3<f64>,
    /// Half its width across the gripper's closing direction (mm).
    half_width_mm: f64,
}

/// How a grasp holds an object: the grasp point this far (mm) from the object's centre along the arm's reach
/// (outwards positive), and the fingers opened this far (mm).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Grasp {
    shift_mm: f64,
    opening_mm: f64,
}

/// A planned pick: two moves, each from rest to rest as setpoints at the control rate. The arm stops only at the
/// grasp and over the bin: the approach runs into the descent, and the lift into the carry, without stopping above
/// the object (unless nothing else fits).
#[derive(Clone, Debug, PartialEq)]
pub struct PickPlan {
    /// Hand pitch used for the grasp (deg; 90 = straight down).
    pub pitch_deg: f64,
    /// The gripper angle (deg) to descend with: the fingers open to the object's width plus the clearance, or wider
    /// where that keeps them off a neighbour.
    pub open_deg: f64,
    /// How far (mm) the grasp point is from the object's centre along the arm's reach (outwards positive): 0 unless
    /// that keeps the fingers off a neighbour.
    pub shift_mm: f64,
    /// The configuration `cell.approach_mm` above the grasp point (the corner the blended moves round).
    pub above: Joints,
    pub grasp: Joints,
    pub over_bin: Joints,
    /// From the present configuration to the grasp: the approach, then from setpoint `descend_at` on the grasp
    /// point's straight line down.
    pub to_grasp: Vec<Setpoint>,
    pub descend_at: usize,
    /// From the grasp to over the bin's drop point: the grasp point's straight line up, then from setpoint
    /// `carry_at` on the carry.
    pub to_bin: Vec<Setpoint>,
    pub carry_at: usize,
    /// The setpoint of `to_bin` from which on the grasp point stays over the bin's opening: the gripper is told to
    /// open there.
    pub release_at: usize,
}

impl PickPlan {
    /// The phases in order, named, as setpoints (each phase's times are counted from the start of its move):
    /// approach, descend (the straight part of the move to the grasp), lift (the straight part of the move from
    /// it), carry.
    pub fn segments(&self) -> [(&'static str, &[Setpoint]); 4] {
        let (approach, descend) = self.to_grasp.split_at(self.descend_at);
        let (lift, carry) = self.to_bin.split_at(self.carry_at);
        [("approach", approach), ("descend", descend), ("lift", lift), ("carry", carry)]
    }

    /// The planned duration of every phase (s): approach, descend, lift, carry. Where a move blends two phases,
    /// the split is where the grasp point enters (or leaves) the straight part.
    pub fn durations_s(&self) -> [f64; 4] {
        let t = time_at;
        let (a, b) = (t(&self.to_grasp, self.descend_at), t(&self.to_grasp, self.to_grasp.len()));
        let (c, d) = (t(&self.to_bin, self.carry_at), t(&self.to_bin, self.to_bin.len()));
        [a, b - a, c, d - c]
    }
}

/// The time (s) of setpoint `k` of a move (its last one's past the end; 0 for no move): where a blended move's
/// phases meet.
fn time_at(setpoints: &[Setpoint], k: usize) -> f64 {
    setpoints.get(k).or(setpoints.last()).map_or(0.0, |p| p.t_s)
}

/// Why an object is not picked.
#[derive(Clone, Debug, PartialEq)]
pub enum Skip {
    /// No grasp pitch in the allowed range reaches it (the last reason tried).
    Unreachable(String),
    /// A neighbour is where a finger would go (its solid within `FINGER_ROOM_MM` of a finger's, somewhere on the
    /// descent).
    TooClose { neighbour_mm: Point3<f64> },
    /// Its bin cannot be reached from above it.
    BinUnreachable(String),
    /// Wider across the fingers' closing direction than they open, with room to spare (mm).
    TooWide { width_mm: f64, open_mm: f64 },
    /// Its colour has no bin.
    NoBin(String),
}

impl fmt::Display for Skip {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Skip::Unreachable(why) => write!(f, "unreachable: {why}"),
            Skip::TooClose { neighbour_mm: p } => write!(
                f,
                "too close to the object at ({:.1}, {:.1}) mm: a finger would come within {FINGER_ROOM_MM} mm of it",
                p.x, p.y
            ),
            Skip::BinUnreachable(why) => write!(f, "its bin cannot be reached: {why}"),
            Skip::NoBin(color) => write!(f, "colour `{color}` has no bin"),
            Skip::TooWide { width_mm, open_mm } => write!(
                f,
                "too wide to grasp with the hand pointing down: {width_mm:.1} mm across the fingers, which open to \
                 {open_mm:.1} mm (the arm has no wrist roll to turn them)"
            ),
        }
    }
}

/// Plans picks for a cell.
#[derive(Clone, Debug)]
pub struct Planner {
    kin: Kinematics,
    spec: ArmSpec,
    limits: MotionLimits,
    rate_hz: f64,
    approach_mm: f64,
    min_pitch_deg: f64,
    /// The gripper's calibrated opening, and the clearance a grasp opens the fingers to beyond the object's width.
    gripper: GripperConfig,
    grasp_clearance_mm: f64,
    /// How hard a push's stroke may slow down (mm/s^2, `cell.push_brake_mm_s2`).
    push_brake_mm_s2: f64,
    check_neighbours: bool,
    park: Joints,
    ball_radius_mm: f64,
    object_height_mm: f64,
    /// The board's frame from the robot's, and its outline in it (border included, mm): a push stays on it.
    board_from_robot: Isometry3<f64>,
    board_outline_mm: (Point2<f64>, Point2<f64>),
    /// Each colour and its bin's drop point.
    drops: Vec<(String, Point3<f64>)>,
}

impl Planner {
    /// The planner of a config.
    pub fn new(config: &Config) -> Planner {
        Planner {
            kin: config.kinematics(),
            spec: ArmSpec::from_config(config),
            limits: config.motion_limits(),
            rate_hz: config.motion.control_rate_hz,
            approach_mm: config.cell.approach_mm,
            min_pitch_deg: config.cell.min_grasp_pitch_deg,
            gripper: config.gripper.clone(),
            grasp_clearance_mm: config.cell.grasp_clearance_mm,
            push_brake_mm_s2: config.cell.push_brake_mm_s2,
            check_neighbours: config.cell.check_neighbours,
            park: Joints::from_deg(config.motion.park_deg),
            ball_radius_mm: config.objects.ball_radius_mm,
            object_height_mm: config.objects.object_height_mm,
            board_from_robot: config.robot_from_board().inverse(),
            board_outline_mm: {
                let [cols, rows] = config.board.inner_corners;
                Pattern { cols, rows, square_mm: config.board.square_mm }.outline_mm(PRINTED_BORDER_SQUARES)
            },
            drops: config
                .colors
                .iter()
                .filter_map(|c| config.bins.get(&c.bin).map(|b| (c.name.clone(), b.position_mm.into())))
                .collect(),
        }
    }

    /// Half an object's width across the fingers (mm): a ball's radius; for anything else, half the diagonal of a
    /// square as wide as the configured object height (a cube turned 45 degrees).
    pub fn half_width_mm(&self, kind: Kind) -> f64 {
        match kind {
            Kind::Ball => self.ball_radius_mm,
            Kind::Object => self.object_height_mm / std::f64::consts::SQRT_2,
        }
    }

    /// An object of `kind` seen at `center_mm`, as something the fingers keep off: a ball of the configured radius;
    /// anything else an upright cylinder as wide as a cube of the configured height turned 45 degrees, reaching from
    /// its centre an object's height up and down.
    pub fn obstacle(&self, kind: Kind, center_mm: Point3<f64>) -> Obstacle {
        let shape = match kind {
            Kind::Ball => Shape::Ball { radius_mm: self.ball_radius_mm },
            Kind::Object => {
                Shape::Cylinder { diameter_mm: 2.0 * self.half_width_mm(kind), height_mm: 2.0 * self.object_height_mm }
            }
        };
        Obstacle { center_mm, shape }
    }

    /// A region of the photo not taken for an object, centred at `center_mm` (a ball's centre height) and reaching
    /// `reach_mm` from it: an upright cylinder that wide, two balls tall.
    pub fn region_obstacle(&self, center_mm: Point3<f64>, reach_mm: f64) -> Obstacle {
        let shape = Shape::Cylinder { diameter_mm: 2.0 * reach_mm, height_mm: 4.0 * self.ball_radius_mm };
        Obstacle { center_mm, shape }
    }

    /// The pick of an object of `color` and `kind` grasped at `grasp_mm` (with its measured width across the
    /// fingers, if known) among `neighbours`, planned from `from`: the checks and the plan `run` and `dry-run` share.
    pub fn plan_object(
        &self,
        from: Joints,
        color: &str,
        kind: Kind,
        grasp_mm: Point3<f64>,
        width_across_mm: Option<f64>,
        neighbours: &[Obstacle],
    ) -> Result<PickPlan, Skip> {
        let drop_mm = self.drop_point(color).ok_or_else(|| Skip::NoBin(color.into()))?;
        let half_width_mm = width_across_mm.map_or_else(|| self.half_width_mm(kind), |w| w / 2.0);
        let full_mm = self.full_opening_mm();
        let target = Target { grasp_mm, drop_mm, half_width_mm };
        if 2.0 * (target.half_width_mm + FINGER_ROOM_MM) > full_mm {
            return Err(Skip::TooWide { width_mm: 2.0 * target.half_width_mm, open_mm: full_mm });
        }
        let neighbours = if self.check_neighbours { neighbours } else { &[] };
        self.pick(from, &target, neighbours)
    }

    /// The first of `obstacles` that a finger, `opening_mm` apart from the other and grown by `FINGER_ROOM_MM`,
    /// meets at some of `path`'s setpoints (the first, every one `FINGER_CHECK_MM` of grasp-point travel from the
    /// last checked, and the last).
    fn fingers_meet<'o>(&self, path: &[Setpoint], opening_mm: f64, obstacles: &'o [Obstacle]) -> Option<&'o Obstacle> {
        if obstacles.is_empty() {
            return None;
        }
        let mut last: Option<Point3<f64>> = None;
        let checked = path
            .iter()
            .filter(|s| {
                let p = self.grasp_point(&s.joints);
                let due = last.is_none_or(|l| (p - l).norm() >= FINGER_CHECK_MM);
                if due {
                    last = Some(p);
                }
                due
            })
            .chain(path.last());
        checked
            .map(|s| hand_fingers(&self.kin, &s.joints, opening_mm).map(|f| f.grown(FINGER_ROOM_MM)))
            .find_map(|fingers| meets_any(&fingers, obstacles))
    }

    /// A push of the ball `object` that separates it from the `others`: the fingers closed and set down beside it, then
    /// moved straight (along the arm's reach or across it, the fingers' faces square to the way) so that it ends
    /// `SEPARATE_MM` clear of every other object and `EDGE_ROOM_MM` inside the board's edge, passing no object closer
    /// than it already is (or than `PUSH_ROOM_MM`); the shortest such push (up to `PUSH_MM`), every segment checked
    /// as a pick's is and the fingers kept off the others. Why none can be planned otherwise.
    pub fn plan_push(&self, from: Joints, object: &Obstacle, others: &[Obstacle]) -> Result<PushPlan, String> {
        let Shape::Ball { radius_mm: r } = object.shape else { return Err("only balls are pushed".into()) };
        let a = object.center_mm;
        let closed_mm = self.gripper.opening_mm(self.gripper.closed_deg);
        let radial = a.xy().coords.try_normalize(1e-9).unwrap_or(Vector2::x());
        let across = Planner::closing_direction(&a);
        // Each way: the direction, how far ahead of the grasp point the leading face is, and the grasp point's offset
        // across the way (along the reach, one finger's narrow face is centred on the ball, the other finger on either
        // side of it, so that it can pass beside a neighbour such as a cube; across it, a finger's broad face, centred
        // on the ball or shifted to either side by `PUSH_FACE_SHIFT_MM`).
        let side = across * (closed_mm + FINGER_THICKNESS_MM) / 2.0;
        let shift = radial * PUSH_FACE_SHIFT_MM;
        let broad = closed_mm / 2.0 + FINGER_THICKNESS_MM;
        let ways = [
            (radial, FINGER_WIDTH_MM / 2.0, side),
            (radial, FINGER_WIDTH_MM / 2.0, -side),
            (-radial, FINGER_WIDTH_MM / 2.0, side),
            (-radial, FINGER_WIDTH_MM / 2.0, -side),
            (across, broad, Vector2::zeros()),
            (-across, broad, Vector2::zeros()),
            (across, broad, shift),
            (across, broad, -shift),
            (-across, broad, shift),
            (-across, broad, -shift),
        ];
        // Where it ends, it can be picked with `PUSH_LANDING_MM` more room than usual: right away, before a photo. By
        // the usual grasp, at its centre: the pick goes straight down from where the way up leaves the fingers, over
        // it and opened that far (a grasp off its centre would start with a move at that height, slower than a
        // longer push, and blocked where the fingers pass low beside a neighbour).
        let landing_room: Vec<Obstacle> = others.iter().map(|o| o.grown(PUSH_LANDING_MM)).collect();
        let landing_opening_mm = self.usual_opening_mm(2.0 * r);
        let mut everything = others.to_vec();
        everything.push(*object);
        // Whether the closed fingers fit where a way's push starts, at some pitch: the same for every distance.
        let mut fits: Vec<Option<bool>> = vec![None; ways.len()];
        let mut last = format!("no free place within {PUSH_MM} mm on the board");
        let steps = ((PUSH_MM - PUSH_MIN_MM) / PUSH_STEP_MM).floor() as usize;
        for distance_mm in (0..=steps).map(|k| PUSH_MIN_MM + PUSH_STEP_MM * k as f64) {
            for (i, &(way, lead_mm, offset)) in ways.iter().enumerate() {
                let to = a.xy() + way * distance_mm;
                let to_mm = Point3::new(to.x, to.y, a.z);
                if !self.on_board(to, r + EDGE_ROOM_MM)
                    || !clear_path(&a.xy(), &to, r, others)
                    || !self.fingers_fit(from, &to_mm, landing_opening_mm, &landing_room, self.quick_pitches())
                {
                    continue;
                }
                let start = a.xy() - way * (r + lead_mm + PUSH_GAP_MM) + offset;
                let at = Point3::new(start.x, start.y, a.z);
                if !*fits[i].get_or_insert_with(|| self.fingers_fit(from, &at, closed_mm, &everything, self.pitches()))
                {
                    last = "the closed fingers would meet a neighbour where the push would start".into();
                    continue;
                }
                let end = start + way * (distance_mm + PUSH_GAP_MM);
                match self.push_at(from, start, end, to_mm, object, others) {
                    Ok(plan) => return Ok(plan),
                    Err(why) => last = why,
                }
            }
        }
        Err(last)
    }

    /// Whether an object `width_mm` wide at `at_mm` could be picked with the hand straight down (or at the lowest
    /// pitch, where that does not reach) by one of its grasps ([`Planner::grasp_that_fits`]): whether it is free once
    /// what blocks it is gone.
    pub fn room_to_pick(&self, from: Joints, at_mm: &Point3<f64>, width_mm: f64, others: &[Obstacle]) -> bool {
        self.grasp_that_fits(from, at_mm, width_mm, others, self.quick_pitches()).is_some()
    }

    /// The openings (mm) a grasp of an object `width_mm` wide is tried with, in order: its width plus
    /// `cell.grasp_clearance_mm` (the usual one), then wider by `OPENING_STEP_MM` at a time up to fully open.
    fn openings(&self, width_mm: f64) -> impl Iterator<Item = f64> {
        let full_mm = self.full_opening_mm();
        let usual_mm = self.usual_opening_mm(width_mm);
        let wider = ((full_mm - usual_mm) / OPENING_STEP_MM).ceil() as usize;
        (0..=wider).map(move |k| (usual_mm + OPENING_STEP_MM * k as f64).min(full_mm))
    }

    /// The usual opening (mm) for an object `width_mm` wide: its width plus `cell.grasp_clearance_mm`, at most fully
    /// open.
    fn usual_opening_mm(&self, width_mm: f64) -> f64 {
        (width_mm + self.grasp_clearance_mm).min(self.full_opening_mm())
    }

    /// The first grasp, in order, with which an object `width_mm` wide at `at_mm` is held at one of `pitches` (deg,
    /// IK from `from`) with the open fingers meeting none of `obstacles` (nor within `FINGER_ROOM_MM` of one) and,
    /// closing on it, passing none nearer than `CLOSING_ROOM_MM`: the grasp point at its centre, then ever farther
    /// along the reach (inwards first) by `GRASP_SHIFT_STEP_MM` up to `GRASP_SHIFT_MM`; at each, the narrowest of
    /// its openings that fits. None if none does.
    fn grasp_that_fits(
        &self,
        from: Joints,
        at_mm: &Point3<f64>,
        width_mm: f64,
        obstacles: &[Obstacle],
        pitches: impl Iterator<Item = f64> + Clone,
    ) -> Option<Grasp> {
        let steps = (GRASP_SHIFT_MM / GRASP_SHIFT_STEP_MM).round() as usize;
        let shifts =
            (0..=2 * steps).map(|k| GRASP_SHIFT_STEP_MM * k.div_ceil(2) as f64 * if k % 2 == 1 { -1.0 } else { 1.0 });
        let fits = |q: &Joints, opening_mm: f64| {
            meets_any(&hand_fingers(&self.kin, q, opening_mm).map(|f| f.grown(FINGER_ROOM_MM)), obstacles).is_none()
                && meets_any(
                    &hand_closing(&self.kin, q, opening_mm, width_mm).map(|f| f.grown(CLOSING_ROOM_MM)),
                    obstacles,
                )
                .is_none()
        };
        shifts.flat_map(|shift_mm| pitches.clone().map(move |pitch| (shift_mm, pitch))).find_map(|(shift_mm, pitch)| {
            let p = along_reach(at_mm, shift_mm);
            let q = self.kin.ik(&Pose::new(p.x, p.y, p.z, pitch), &from).ok()?;
            self.openings(width_mm).find(|&o| fits(&q, o)).map(|opening_mm| Grasp { shift_mm, opening_mm })
        })
    }

    /// Whether the fingers, `opening_mm` apart, with the grasp point at `at_mm` at one of `pitches` (deg, IK from
    /// `from`), meet none of `obstacles`.
    fn fingers_fit(
        &self,
        from: Joints,
        at_mm: &Point3<f64>,
        opening_mm: f64,
        obstacles: &[Obstacle],
        mut pitches: impl Iterator<Item = f64>,
    ) -> bool {
        pitches.any(|pitch| {
            self.kin
                .ik(&Pose::new(at_mm.x, at_mm.y, at_mm.z, pitch), &from)
                .is_ok_and(|q| self.fingers_meet(&[at_rest(q)], opening_mm, obstacles).is_none())
        })
    }

    /// Whether a horizontal robot-frame point is on the board `margin_mm` inside its edge.
    fn on_board(&self, p: Point2<f64>, margin_mm: f64) -> bool {
        let b = self.board_from_robot * Point3::new(p.x, p.y, 0.0);
        let (lo, hi) = self.board_outline_mm;
        b.x >= lo.x + margin_mm && b.x <= hi.x - margin_mm && b.y >= lo.y + margin_mm && b.y <= hi.y - margin_mm
    }

    /// The push of `object` to `to_mm` with the grasp point from `start` to `end` at the ball's height (the steepest
    /// pitch that works): the move down beside the ball (the approach rounded into the descent where that fits, as a
    /// pick's; the fingers kept off `object` and the `others`), the push (kept off the others), the lift.
    fn push_at(
        &self,
        from: Joints,
        start: Point2<f64>,
        end: Point2<f64>,
        to_mm: Point3<f64>,
        object: &Obstacle,
        others: &[Obstacle],
    ) -> Result<PushPlan, String> {
        let z_mm = object.center_mm.z;
        let closed_mm = self.gripper.opening_mm(self.gripper.closed_deg);
        let mut everything = others.to_vec();
        everything.push(*object);
        // After the push, the fingers open for its pick clear of the ball where it lands and of everything else.
        let opening_mm = self.usual_opening_mm(2.0 * object.radius_mm());
        let mut landed = others.to_vec();
        landed.push(Obstacle { center_mm: to_mm, ..*object }.grown(PUSH_LANDING_MM));
        let mut last = String::from("no pitch tried");
        let plan_at = |pitch: f64| -> Result<PushPlan, String> {
            let pose = |p: Point2<f64>, dz: f64| Pose::new(p.x, p.y, z_mm + dz, pitch);
            let above = self.kin.ik(&pose(start, self.approach_mm), &from).map_err(|e| e.to_string())?;
            // First a quick look at the fingers where the stroke starts and ends, before anything is timed.
            let ends = [pose(start, 0.0), pose(end, 0.0)].map(|p| self.kin.ik(&p, &above).map(at_rest));
            let [Ok(first), Ok(last)] = ends else { return Err("the stroke is out of reach".into()) };
            if let Some(o) =
                self.fingers_meet(&[first], closed_mm, &everything).or(self.fingers_meet(&[last], closed_mm, others))
            {
                return Err(format!(
                    "a finger would meet the object at ({:.1}, {:.1}) mm at the stroke's ends",
                    o.center_mm.x, o.center_mm.y
                ));
            }
            let stroke = line_path(&self.kin, first.joints, &pose(start, 0.0), &pose(end, 0.0), LINE_SAMPLES)
                .map_err(|e| e.to_string())?;
            let probe: Vec<Setpoint> = stroke.iter().copied().map(at_rest).collect();
            if let Some(o) = self.fingers_meet(&probe, closed_mm, others) {
                return Err(format!(
                    "a finger would meet the object at ({:.1}, {:.1}) mm on the way",
                    o.center_mm.x, o.center_mm.y
                ));
            }
            let corner = Corner { q: above, pose: pose(start, self.approach_mm), end: pose(start, 0.0) };
            let to_push = self.clear_move_in(from, &corner, closed_mm, &everything).map_err(|b| match b {
                Blocked::Unreachable(why) => why,
                Blocked::Finger(o) => {
                    format!(
                        "a finger would meet the object at ({:.1}, {:.1}) mm going down",
                        o.center_mm.x, o.center_mm.y
                    )
                }
            })?;
            let down = to_push.last().map_or(above, |s| s.joints);
            let descend_at = to_push.len() - self.low_count(to_push.iter().rev(), z_mm);
            let length_mm = (end - start).norm();
            let along = Progress {
                speed_per_s: PUSH_TOP_MM_S / length_mm,
                start_until: (PUSH_GAP_MM + FINGER_ROOM_MM) / length_mm,
                start_speed_per_s: PUSH_CONTACT_MM_S / length_mm,
                acceleration_per_s2: PUSH_SPEED_UP_MM_S2 / length_mm,
                braking_per_s2: self.push_brake_mm_s2 / length_mm,
            };
            // The stroke's line as solved for the quick look (from the same pose the move down ends at).
            let push = self.timed_along(down, &stroke, &along)?;
            if let Some(o) = self.fingers_meet(&push, closed_mm, others) {
                return Err(format!(
                    "a finger would meet the object at ({:.1}, {:.1}) mm on the way",
                    o.center_mm.x, o.center_mm.y
                ));
            }
            let pushed = push.last().map_or(down, |s| s.joints);
            let (lift, open_at) = self.lift_over(pushed, pitch, &pose(end, 0.0), &to_mm, others, &landed)?;
            let open_deg = self.gripper.angle_deg(opening_mm);
            Ok(PushPlan {
                from_mm: object.center_mm,
                to_mm,
                to_push,
                descend_at,
                push,
                lift,
                open_deg,
                open_at: Some(open_at),
            })
        };
        for pitch in self.pitches() {
            match plan_at(pitch) {
                Ok(plan) => return Ok(plan),
                Err(why) => last = format!("{why} (at pitch {pitch:.0} deg)"),
            }
        }
        Err(last)
    }

    /// After a push that ended with the grasp point at `end` (configuration `pushed`), the closed fingers against
    /// the ball that landed at `to_mm`: straight up, rounded (where that fits) into the move over to as high above the
    /// ball, at the hand pitch `pitch_deg`; the lowest such height, in steps of `LIFT_STEP_MM` up to `STRAIGHT_MM` (or
    /// `cell.approach_mm` if less), at which the closed fingers keep off the `others` all the way and off the ball
    /// (`landed` has it, grown) once they leave its side, and the fingers open for its pick keep off everything in
    /// `landed` from some setpoint on: the move, and that setpoint (where the gripper is told to open).
    fn lift_over(
        &self,
        pushed: Joints,
        pitch_deg: f64,
        end: &Pose,
        to_mm: &Point3<f64>,
        others: &[Obstacle],
        landed: &[Obstacle],
    ) -> Result<(Vec<Setpoint>, usize), String> {
        let closed_mm = self.gripper.opening_mm(self.gripper.closed_deg);
        let opening_mm = self.usual_opening_mm(2.0 * self.ball_radius_mm);
        let top_mm = STRAIGHT_MM.min(self.approach_mm);
        let mut last = format!("no lift within {top_mm} mm clears the ball");
        let heights = (1..).map(|k| k as f64 * LIFT_STEP_MM).take_while(|h| *h <= top_mm + 1e-6);
        for up_mm in heights {
            let at = |x: f64, y: f64| Pose::new(x, y, end.position_mm.z + up_mm, pitch_deg);
            let ik = |pose: &Pose, near: &Joints| self.kin.ik(pose, near).map_err(|e| e.to_string());
            let top_pose = at(end.position_mm.x, end.position_mm.y);
            let top = ik(&top_pose, &pushed)?;
            let over = ik(&at(to_mm.x, to_mm.y), &top)?;
            // Where it ends, open or closed, the fingers must be clear (a quick look before anything is timed).
            let end_clear = |mm: f64| self.fingers_meet(&[at_rest(over)], mm, landed).is_none();
            if !end_clear(closed_mm) || !end_clear(opening_mm) {
                last = format!("the fingers {up_mm} mm above where the ball lands would meet it");
                continue;
            }
            let corner = Corner { q: top, pose: top_pose, end: *end };
            let lift = self.move_out(over, &corner, true).or_else(|_| self.move_out(over, &corner, false))?;
            // The straight part up: the fingers leave the ball's side.
            let up = lift
                .iter()
                .take_while(|s| (self.grasp_point(&s.joints).coords.xy() - end.position_mm.xy()).norm() < 0.5)
                .count();
            if let Some(o) =
                self.fingers_meet(&lift, closed_mm, others).or(self.fingers_meet(&lift[up..], closed_mm, landed))
            {
                last = format!(
                    "a finger would meet the object at ({:.1}, {:.1}) mm on the way up",
                    o.center_mm.x, o.center_mm.y
                );
                continue;
            }
            match (0..lift.len()).find(|&k| self.fingers_meet(&lift[k..], opening_mm, landed).is_none()) {
                Some(open_at) => return Ok((lift, open_at)),
                None => last = format!("the fingers cannot open {up_mm} mm above where the ball lands"),
            }
        }
        Err(last)
    }

    /// The fingers' opening (mm) with the gripper at `gripper.open_deg`, by its calibrated table.
    fn full_opening_mm(&self) -> f64 {
        self.gripper.opening_mm(self.gripper.open_deg)
    }

    /// The drop point of `color`'s bin (robot frame, mm), if it has one.
    pub fn drop_point(&self, color: &str) -> Option<Point3<f64>> {
        self.drops.iter().find(|(c, _)| c == color).map(|(_, p)| *p)
    }

    /// The arm's kinematic model the planner checks with.
    pub fn kinematics(&self) -> &Kinematics {
        &self.kin
    }

    /// The park configuration (out of the camera's way).
    pub fn park(&self) -> Joints {
        self.park
    }

    /// A checked joint-space move from `from` to `to`, straight in joint space, in the shortest time the limits
    /// allow.
    pub fn joint_move(&self, from: Joints, to: Joints) -> Result<Vec<Setpoint>, String> {
        let path: Vec<Joints> = (0..=JOINT_SAMPLES).map(|k| from.lerp(&to, k as f64 / JOINT_SAMPLES as f64)).collect();
        self.timed(from, &path)
    }

    /// A checked straight line of the grasp point from `from` (solved by `start`) to `to`, in the shortest time the
    /// limits allow.
    fn line(&self, start: Joints, from: Pose, to: Pose) -> Result<Vec<Setpoint>, String> {
        let path = line_path(&self.kin, start, &from, &to, LINE_SAMPLES).map_err(|e| e.to_string())?;
        self.timed(start, &path)
    }

    /// The setpoints of a joint path from `start` (q at evenly spaced points of it), time-optimal within the motion
    /// limits less `TIMING_MARGIN`, every one checked.
    fn timed(&self, start: Joints, path: &[Joints]) -> Result<Vec<Setpoint>, String> {
        self.timed_along(start, path, &Progress::UNLIMITED)
    }

    /// [`Planner::timed`], the progress along the path also within `along`.
    fn timed_along(&self, start: Joints, path: &[Joints], along: &Progress) -> Result<Vec<Setpoint>, String> {
        let limits = MotionLimits {
            velocity_rad_s: self.limits.velocity_rad_s.map(|v| v * (1.0 - TIMING_MARGIN)),
            acceleration_rad_s2: self.limits.acceleration_rad_s2.map(|a| a * (1.0 - TIMING_MARGIN)),
        };
        let setpoints = time_optimal_along(path, &limits, self.rate_hz, along);
        check_setpoints(&self.spec, &start, &setpoints, self.rate_hz).map_err(|e| e.to_string())?;
        Ok(setpoints)
    }

    /// The direction (unit, horizontal) in which the fingers close over a point: across the arm's vertical plane.
    pub fn closing_direction(target_mm: &Point3<f64>) -> Vector2<f64> {
        let radial = target_mm.xy().coords.try_normalize(1e-9).unwrap_or(Vector2::x());
        Vector2::new(-radial.y, radial.x)
    }

    /// The pitches (deg) a quick look at whether a grasp fits tries: straight down, else the lowest allowed (where
    /// straight down does not reach).
    fn quick_pitches(&self) -> std::array::IntoIter<f64, 2> {
        [90.0, self.min_pitch_deg].into_iter()
    }

    /// The hand pitches a grasp or a push is tried at, steepest first (deg): 90, 85, ... and the lowest allowed
    /// pitch itself.
    fn pitches(&self) -> impl Iterator<Item = f64> + '_ {
        let steps = ((90.0 - self.min_pitch_deg) / PITCH_STEP_DEG).ceil() as usize;
        (0..=steps).map(move |k| (90.0 - PITCH_STEP_DEG * k as f64).max(self.min_pitch_deg))
    }

    /// Plans a whole pick from configuration `from`: above the object at the steepest pitch that works, down, up,
    /// over the bin. Nothing is returned unless every segment is within all limits.
    fn pick(&self, from: Joints, target: &Target, neighbours: &[Obstacle]) -> Result<PickPlan, Skip> {
        let mut last = Skip::Unreachable("no pitch tried".into());
        for pitch in self.pitches() {
            match self.pick_at(from, target, pitch, neighbours) {
                Ok(plan) => return Ok(plan),
                Err(Skip::Unreachable(why)) => last = Skip::Unreachable(format!("{why} (at pitch {pitch:.0} deg)")),
                // A lower pitch puts the hand elsewhere over the object, and the carry starts from there.
                Err(other) => last = other,
            }
        }
        Err(last)
    }

    fn pick_at(
        &self,
        from: Joints,
        target: &Target,
        pitch_deg: f64,
        neighbours: &[Obstacle],
    ) -> Result<PickPlan, Skip> {
        // The first grasp that fits where it holds the object; if none does, the usual one (the check of its move
        // says what is in the way).
        let width_mm = 2.0 * target.half_width_mm;
        let usual = Grasp { shift_mm: 0.0, opening_mm: self.usual_opening_mm(width_mm) };
        let grasp = self
            .grasp_that_fits(from, &target.grasp_mm, width_mm, neighbours, std::iter::once(pitch_deg))
            .unwrap_or(usual);
        let p = along_reach(&target.grasp_mm, grasp.shift_mm);
        let grasp_pose = Pose::new(p.x, p.y, p.z, pitch_deg);
        // Starting right above the grasp point, lower than `cell.approach_mm` (as a push leaves the hand over the ball
        // it pushed), the descent starts there.
        let start = self.grasp_point(&from);
        let up_mm = start.z - p.z;
        let approach_mm = match (start - p).xy().norm() < 1.0 && up_mm >= LIFT_STEP_MM - 1e-6 {
            true => up_mm.min(self.approach_mm),
            false => self.approach_mm,
        };
        let above_pose = Pose::new(p.x, p.y, p.z + approach_mm, pitch_deg);
        let unreachable = |e: String| Skip::Unreachable(e);
        let above = self.kin.ik(&above_pose, &from).map_err(|e| unreachable(e.to_string()))?;
        let d = target.drop_mm;
        let over_bin =
            self.kin.ik(&Pose::new(d.x, d.y, d.z, 90.0), &above).map_err(|e| Skip::BinUnreachable(e.to_string()))?;
        let corner = Corner { q: above, pose: above_pose, end: grasp_pose };
        let to_grasp = self.clear_move_in(from, &corner, grasp.opening_mm, neighbours).map_err(|b| match b {
            Blocked::Unreachable(why) => Skip::Unreachable(why),
            Blocked::Finger(o) => Skip::TooClose { neighbour_mm: o.center_mm },
        })?;
        // The way back up and over the bin is the way from the bin down to the grasp, backwards.
        let to_bin = match self.move_out(over_bin, &corner, true) {
            Ok(setpoints) => setpoints,
            Err(_) => self.move_out(over_bin, &corner, false).map_err(Skip::BinUnreachable)?,
        };
        let descend_at = to_grasp.len() - self.low_count(to_grasp.iter().rev(), p.z);
        let carry_at = self.low_count(to_bin.iter(), p.z);
        let open_deg = self.gripper.angle_deg(grasp.opening_mm);
        let shift_mm = grasp.shift_mm;
        let release_at = self.release_at(&to_bin, &d);
        let grasp = to_grasp.last().map_or(above, |s| s.joints);
        Ok(PickPlan {
            pitch_deg,
            open_deg,
            shift_mm,
            above,
            grasp,
            over_bin,
            to_grasp,
            descend_at,
            to_bin,
            carry_at,
            release_at,
        })
    }

    /// How many `setpoints` in a row, from the first, have the grasp point no higher than the top of the straight
    /// line down to the height `bottom_mm` (`STRAIGHT_MM` above it, or `cell.approach_mm` if less): counted from a
    /// move's end, where its descent starts; from its start, where its lift ends.
    fn low_count<'s>(&self, setpoints: impl Iterator<Item = &'s Setpoint>, bottom_mm: f64) -> usize {
        let top_mm = bottom_mm + STRAIGHT_MM.min(self.approach_mm);
        setpoints.take_while(|s| self.grasp_point(&s.joints).z <= top_mm + 1e-6).count()
    }

    /// The straight line back up from a pick's grasp to above it (when the gripper closed on nothing).
    pub fn retreat(&self, plan: &PickPlan) -> Result<Vec<Setpoint>, String> {
        let (grasp, above) = (self.kin.fk(&plan.grasp), self.kin.fk(&plan.above));
        self.line(plan.grasp, grasp, above)
    }

    /// The move from `from` into `corner`'s line with no finger, `opening_mm` apart, meeting any of `obstacles`:
    /// rounded where that fits and keeps them off, else stopping at the corner; or why not (the unrounded move's).
    fn clear_move_in<'o>(
        &self,
        from: Joints,
        corner: &Corner,
        opening_mm: f64,
        obstacles: &'o [Obstacle],
    ) -> Result<Vec<Setpoint>, Blocked<'o>> {
        let mut result = Err(Blocked::Unreachable("not planned".into()));
        for round in [true, false] {
            // The path is looked at before it is timed (the timing is the costly part), and what is sent after.
            let meets = |path: &[Setpoint]| self.fingers_meet(path, opening_mm, obstacles).map(Blocked::Finger);
            let pieces = self.pieces(from, corner, round).map_err(Blocked::Unreachable).and_then(|pieces| {
                let path: Vec<Setpoint> = pieces.iter().flatten().copied().map(at_rest).collect();
                meets(&path).map_or(Ok(pieces), Err)
            });
            result = pieces.and_then(|pieces| {
                let setpoints = self.timed_pieces(from, &pieces).map_err(Blocked::Unreachable)?;
                meets(&setpoints).map_or(Ok(setpoints), Err)
            });
            if result.is_ok() {
                break;
            }
        }
        result
    }

    /// The checked move backwards: from the end of `corner`'s line (at rest) to `to` (at rest).
    fn move_out(&self, to: Joints, corner: &Corner, round: bool) -> Result<Vec<Setpoint>, String> {
        let mut pieces = self.pieces(to, corner, round)?;
        pieces.reverse();
        pieces.iter_mut().for_each(|p| p.reverse());
        let start = pieces.first().and_then(|p| p.first()).copied().unwrap_or(to);
        self.timed_pieces(start, &pieces)
    }

    /// The joint paths of a move from `from` into `corner`'s line, each timed from rest to rest: one path when
    /// rounded (or when `from` is the corner), else the joint-space approach to the corner and the line.
    fn pieces(&self, from: Joints, corner: &Corner, round: bool) -> Result<Vec<Vec<Joints>>, String> {
        let (a, b) = (corner.pose, corner.end);
        let f = (STRAIGHT_MM / (a.position_mm - b.position_mm).norm()).min(1.0);
        let top_pose = lerp_pose(&b, &a, f);
        let line =
            |start, from: &Pose, to: &Pose, n| line_path(&self.kin, start, from, to, n).map_err(|e| e.to_string());
        // A corner no higher than the straight part's top is where it starts.
        let mut down = if f < 1.0 { line(corner.q, &a, &top_pose, JOINT_SAMPLES)? } else { vec![corner.q] };
        let straight = line(down.last().copied().unwrap_or(corner.q), &top_pose, &b, LINE_SAMPLES)?;
        let approach_rad = joint_distance(&from, &corner.q);
        if round && approach_rad > 1e-9 {
            if let Some(path) = self.rounding(from, corner.q, &straight, top_pose.position_mm.z) {
                return Ok(vec![path]);
            }
        }
        down.extend_from_slice(&straight[1..]);
        if approach_rad <= 1e-9 {
            return Ok(vec![down]);
        }
        let approach = (0..=JOINT_SAMPLES).map(|k| from.lerp(&corner.q, k as f64 / JOINT_SAMPLES as f64)).collect();
        Ok(vec![approach, down])
    }

    /// The approach from `from` straight in joint space towards `corner`, left `BLEND_RAD` before it (at most half
    /// way) and rounded into the joint path `straight` by a quintic Hermite curve in joint space, tangent to both and
    /// without bend where it meets them (so the timing's acceleration has no jump there); the
    /// whole evenly spaced in joint-space arc length. None if the curve takes the grasp point more than
    /// `ROUND_BELOW_MM` below the straight part's top `top_mm` (nor does a rounding half or a quarter that size).
    fn rounding(&self, from: Joints, corner: Joints, straight: &[Joints], top_mm: f64) -> Option<Vec<Joints>> {
        let v = |q: &Joints| Vector4::from(q.0);
        let (q0, qc, q2) = (v(&from), v(&corner), v(straight.first()?));
        let t1 = (qc - q0).try_normalize(1e-12)?;
        let t2 = (v(straight.get(1)?) - q2).try_normalize(1e-12)?;
        let mut r = BLEND_RAD.min((qc - q0).norm() / 2.0);
        for _ in 0..3 {
            let q1 = qc - t1 * r;
            let c = (q2 - q1).norm();
            let curve: Vec<Joints> = (0..=JOINT_SAMPLES)
                .map(|k| {
                    let u = k as f64 / JOINT_SAMPLES as f64;
                    let (u3, u4, u5) = (u * u * u, u * u * u * u, u * u * u * u * u);
                    let q = q1 * (1.0 - 10.0 * u3 + 15.0 * u4 - 6.0 * u5)
                        + t1 * c * (u - 6.0 * u3 + 8.0 * u4 - 3.0 * u5)
                        + q2 * (10.0 * u3 - 15.0 * u4 + 6.0 * u5)
                        + t2 * c * (-4.0 * u3 + 7.0 * u4 - 3.0 * u5);
                    Joints([q[0], q[1], q[2], q[3]])
                })
                .collect();
            if curve.iter().all(|q| self.grasp_point(q).z >= top_mm - ROUND_BELOW_MM) {
                let mut path = vec![from];
                path.extend(curve);
                path.extend_from_slice(&straight[1..]);
                return Some(evenly_spaced(&path, JOINT_SAMPLES + LINE_SAMPLES));
            }
            r /= 2.0;
        }
        None
    }

    /// Joint paths timed one after the other, each from rest to rest, checked from `start`: one move's setpoints.
    fn timed_pieces(&self, start: Joints, pieces: &[Vec<Joints>]) -> Result<Vec<Setpoint>, String> {
        let mut setpoints: Vec<Setpoint> = Vec::new();
        for piece in pieces {
            let here = setpoints.last().map_or(start, |s| s.joints);
            let offset_s = setpoints.last().map_or(0.0, |s| s.t_s);
            let skip = usize::from(!setpoints.is_empty());
            let timed = self.timed(here, piece)?;
            setpoints.extend(timed.into_iter().skip(skip).map(|s| Setpoint { t_s: s.t_s + offset_s, ..s }));
        }
        Ok(setpoints)
    }

    /// The first setpoint of `carry` from which on to its end the grasp point stays within `RELEASE_WITHIN_MM` of
    /// the drop point `drop_mm` horizontally and no lower than that below it (the last setpoint if none before).
    fn release_at(&self, carry: &[Setpoint], drop_mm: &Point3<f64>) -> usize {
        let over = |s: &&Setpoint| {
            let p = self.grasp_point(&s.joints);
            (p - drop_mm).xy().norm() <= RELEASE_WITHIN_MM && p.z >= drop_mm.z - RELEASE_WITHIN_MM
        };
        let within = carry.iter().rev().take_while(over).count().max(1);
        carry.len().saturating_sub(within)
    }

    /// The height of the grasp point above the table at a configuration (for checks and reports).
    pub fn grasp_point(&self, q: &Joints) -> Point3<f64> {
        Point3::from(self.kin.fk(q).position_mm)
    }
}

/// Why a move into a corner's line cannot be made: out of reach or limits, or a finger would meet this obstacle.
enum Blocked<'o> {
    Unreachable(String),
    Finger(&'o Obstacle),
}

/// A corner of a pick's path: the configuration `q` at `pose`, above the grasp, from which the grasp point goes
/// straight to `end` (or back up from it).
#[derive(Clone, Copy, Debug)]
struct Corner {
    q: Joints,
    pose: Pose,
    end: Pose,
}

/// A configuration as a setpoint at rest (for a check of the fingers there).
fn at_rest(joints: Joints) -> Setpoint {
    Setpoint { t_s: 0.0, joints, velocity: Joints::default() }
}

/// The distance between two configurations in joint space (rad, Euclidean).
fn joint_distance(a: &Joints, b: &Joints) -> f64 {
    (Vector4::from(a.0) - Vector4::from(b.0)).norm()
}

/// `n` + 1 points evenly spaced in joint-space arc length along the polyline `path` (its first and last included).
fn evenly_spaced(path: &[Joints], n: usize) -> Vec<Joints> {
    let mut along = vec![0.0];
    for w in path.windows(2) {
        along.push(along[along.len() - 1] + joint_distance(&w[0], &w[1]));
    }
    let total = along[along.len() - 1];
    let mut k = 0;
    (0..=n)
        .map(|i| {
            let at = total * i as f64 / n as f64;
            while k + 2 < path.len() && along[k + 1] < at {
                k += 1;
            }
            let span = along[k + 1] - along[k];
            let f = if span > 0.0 { ((at - along[k]) / span).clamp(0.0, 1.0) } else { 1.0 };
            path[k].lerp(&path[k + 1], f)
        })
        .collect()
}

/// The point `shift_mm` from `at_mm` along the arm's reach (outwards positive, horizontal).
fn along_reach(at_mm: &Point3<f64>, shift_mm: f64) -> Point3<f64> {
    let radial = at_mm.xy().coords.try_normalize(1e-9).unwrap_or(Vector2::x());
    at_mm + (radial * shift_mm).push(0.0)
}

/// The first of `obstacles` that one of `fingers` meets.
fn meets_any<'o>(fingers: &[Finger; 2], obstacles: &'o [Obstacle]) -> Option<&'o Obstacle> {
    obstacles.iter().find(|o| fingers.iter().any(|f| f.meets(&o.shape, &o.center_mm)))
}

/// Whether a ball of radius `r_mm` moved straight from `from` to `to` passes none of `others` closer than it
/// already is to it or than `PUSH_ROOM_MM`, and ends no closer to any than `SEPARATE_MM` unless it was so already
/// and now is farther.
fn clear_path(from: &Point2<f64>, to: &Point2<f64>, r_mm: f64, others: &[Obstacle]) -> bool {
    let way = to - from;
    others.iter().all(|o| {
        let c = o.center_mm.xy();
        let touching = r_mm + o.radius_mm();
        let t = ((c - from).dot(&way) / way.norm_squared()).clamp(0.0, 1.0);
        let closest = (c - (from + way * t)).norm();
        let (start, end) = ((c - from).norm(), (c - to).norm());
        closest >= (touching + PUSH_ROOM_MM).min(start) && (end >= touching + SEPARATE_MM || end > start)
    })
}

/// The index in `places` of the one nearest `hand` horizontally: the cell picks nearest first.
pub fn nearest(hand: &Point3<f64>, places: &[(usize, Point3<f64>)]) -> Option<usize> {
    places
        .iter()
        .enumerate()
        .map(|(i, (_, p))| (i, (p - hand).xy().norm()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn planner() -> Planner {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml"));
        Planner::new(&Config::load(path).unwrap())
    }

    /// Balls (robot frame, mm, at a ball's centre height) as the planner keeps off them.
    fn balls(planner: &Planner, at: &[[f64; 2]]) -> Vec<Obstacle> {
        at.iter().map(|p| planner.obstacle(Kind::Ball, Point3::new(p[0], p[1], 10.0))).collect()
    }

    /// Three touching balls (1 mm apart) around `center`, one of them `turn_deg` from straight out along the reach.
    fn triangle(center: [f64; 2], turn_deg: f64) -> Vec<[f64; 2]> {
        let reach = Vector2::from(center).normalize();
        let r = 21.0 / 3f64.sqrt();
        (0..3)
            .map(|k| {
                let d = nalgebra::Rotation2::new((turn_deg + 120.0 * k as f64).to_radians()) * reach * r;
                [center[0] + d.x, center[1] + d.y]
            })
            .collect()
    }

    /// The pick of a red ball at `at` among `others` from park.
    fn pick(planner: &Planner, at: &Obstacle, others: &[Obstacle]) -> Result<PickPlan, Skip> {
        planner.plan_object(planner.park(), "red", Kind::Ball, at.center_mm, None, others)
    }

    #[test]
    fn a_diagonal_neighbour_is_cleared_with_the_fingers_wider_or_the_grasp_point_along_the_reach() {
        let p = planner();
        let target = Point3::new(180.0, 0.0, 10.0);
        let usual_mm = p.usual_opening_mm(2.0 * p.ball_radius_mm);
        let down = std::iter::once(90.0);
        for (deg, opening_mm, shift_mm) in [(24.0, 30.0, 0.0), (30.0, usual_mm, 2.0), (35.0, 36.0, 2.0)] {
            // Touching (1 mm apart), `deg` off the reach, behind the ball or ahead of it: the grasp point moves away.
            for side in [-1.0f64, 1.0] {
                let a = f64::to_radians(deg);
                let others = balls(&p, &[[180.0 + side * 21.0 * a.cos(), 21.0 * a.sin()]]);
                assert!(!p.fingers_fit(p.park(), &target, usual_mm, &others, down.clone()), "{deg} {side}");
                let plan = pick(&p, &p.obstacle(Kind::Ball, target), &others).unwrap();
                let opened_mm = p.gripper.opening_mm(plan.open_deg);
                assert!((opened_mm - opening_mm).abs() < 1e-6, "{deg} {side}: {opened_mm}");
                assert_eq!(plan.shift_mm, -side * shift_mm, "{deg} {side}");
                let at = p.grasp_point(&plan.grasp);
                assert!((at - along_reach(&target, plan.shift_mm)).norm() < 0.1, "{deg} {side}: {at}");
                // The fingers as sent keep off the neighbour over the whole move down.
                assert!(p.fingers_meet(&plan.to_grasp, opened_mm, &others).is_none());
            }
        }
        // Fully open (40 mm) at the ball's centre, the fingers clear a neighbour 30 deg off the reach; but closing,
        // one passes within 0.2 mm of it: the grasp point moves instead.
        let a = f64::to_radians(30.0);
        let others = balls(&p, &[[180.0 + 21.0 * a.cos(), 21.0 * a.sin()]]);
        assert!(p.fingers_fit(p.park(), &target, 40.0, &others, down.clone()));
        let q = p.kin.ik(&Pose::new(target.x, target.y, target.z, 90.0), &p.park()).unwrap();
        let closing = hand_closing(&p.kin, &q, 40.0, 20.0).map(|f| f.grown(CLOSING_ROOM_MM));
        assert!(meets_any(&closing, &others).is_some());
    }

    #[test]
    fn of_a_triangle_with_a_corner_along_the_reach_that_ball_is_picked_then_the_other_two_pushed_apart() {
        let p = planner();
        // The corner out from the base, or towards it, up to 10 deg off.
        for turn_deg in [0.0, 5.0, 10.0, 50.0, 55.0, 60.0] {
            let obstacles = balls(&p, &triangle([160.0, 0.0], turn_deg));
            let others = |i: usize| -> Vec<Obstacle> { (0..3).filter(|&j| j != i).map(|j| obstacles[j]).collect() };
            let picked: Vec<usize> = (0..3).filter(|&i| pick(&p, &obstacles[i], &others(i)).is_ok()).collect();
            assert_eq!(picked.len(), 1, "{turn_deg} deg: {picked:?}");
            let corner = picked[0];
            let at = obstacles[corner].center_mm;
            assert!(p.room_to_pick(p.park(), &at, 20.0, &others(corner)), "{turn_deg} deg");
            // Then the two left lie across the closing direction: each blocks the other, and one is pushed apart.
            let pair: Vec<Obstacle> = others(corner);
            for (i, j) in [(0, 1), (1, 0)] {
                assert!(matches!(pick(&p, &pair[i], &pair[j..=j]), Err(Skip::TooClose { .. })), "{turn_deg} deg");
            }
            let pushed = [(0, 1), (1, 0)].map(|(i, j)| p.plan_push(p.park(), &pair[i], &pair[j..=j]).map(|q| q.to_mm));
            assert!(pushed.iter().any(Result::is_ok), "{turn_deg} deg {pair:?} {pushed:?}");
        }
    }

    #[test]
    fn a_triangle_with_no_corner_along_the_reach_is_left_for_no_ball_can_be_picked_or_pushed() {
        let p = planner();
        for turn_deg in [20.0, 30.0, 40.0, 90.0] {
            let obstacles = balls(&p, &triangle([160.0, 0.0], turn_deg));
            for i in 0..3 {
                let others: Vec<Obstacle> = (0..3).filter(|&j| j != i).map(|j| obstacles[j]).collect();
                let skip = pick(&p, &obstacles[i], &others).unwrap_err();
                assert!(matches!(skip, Skip::TooClose { .. }), "{turn_deg} deg, ball {i}: {skip}");
                assert!(!p.room_to_pick(p.park(), &obstacles[i].center_mm, 20.0, &others));
                let push = p.plan_push(p.park(), &obstacles[i], &others);
                assert!(push.is_err(), "{turn_deg} deg, ball {i}: pushed to {:?}", push.map(|q| q.to_mm));
            }
        }
    }
}
