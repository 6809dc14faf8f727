//! Planning a pick before the arm moves: where to grasp, with which hand pitch, the approach, the straight descent
//! and lift, the carry over the bin; every segment solved by IK and time-scaled to the motion limits, and every
//! setpoint checked against the joint limits, the table and the speed limits. Pure: no I/O.

use super::tuning::{
    FINGER_MM, FINGER_ROOM_MM, JOINT_SAMPLES, LINE_SAMPLES, PITCH_STEP_DEG, RELEASE_WITHIN_MM, TIMING_MARGIN,
};
use crate::arm::{check_setpoints, ArmSpec};
use crate::config::{Config, GripperConfig};
use crate::kinematics::{Joints, Kinematics, Pose};
use crate::trajectory::{line_path, time_optimal, MotionLimits, Setpoint};
use crate::vision::detect::Kind;
use nalgebra::{Point3, Vector2};
use std::fmt;

/// Something to pick: where to grasp it (robot frame, mm) and its bin's drop point.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Target {
    grasp_mm: Point3<f64>,
    drop_mm: Point3<f64>,
    /// Half its width across the gripper's closing direction (mm).
    half_width_mm: f64,
    /// How far the fingers open for it (mm).
    opening_mm: f64,
}

/// A planned pick: the segments in order, each as setpoints at the control rate.
#[derive(Clone, Debug, PartialEq)]
pub struct PickPlan {
    /// Hand pitch used for the grasp (deg; 90 = straight down).
    pub pitch_deg: f64,
    /// The gripper angle (deg) to descend with: the fingers open to the object's width plus the clearance.
    pub open_deg: f64,
    pub above: Joints,
    pub grasp: Joints,
    pub over_bin: Joints,
    /// From the present configuration to above the object.
    pub approach: Vec<Setpoint>,
    /// Straight down to the grasp point.
    pub descend: Vec<Setpoint>,
    /// Straight back up.
    pub lift: Vec<Setpoint>,
    /// Over the bin's drop point.
    pub carry: Vec<Setpoint>,
    /// The setpoint of the carry from which on the grasp point stays over the bin's opening: the gripper is told to
    /// open there.
    pub release_at: usize,
}

impl PickPlan {
    /// The planned duration of every segment (s): approach, descend, lift, carry.
    pub fn durations_s(&self) -> [f64; 4] {
        [&self.approach, &self.descend, &self.lift, &self.carry].map(|s| s.last().map_or(0.0, |p| p.t_s))
    }
}

/// Why an object is not picked.
#[derive(Clone, Debug, PartialEq)]
pub enum Skip {
    /// No grasp pitch in the allowed range reaches it (the last reason tried).
    Unreachable(String),
    /// A neighbour is where a finger would go.
    TooClose { neighbour_mm: Point3<f64>, distance_mm: f64 },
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
            Skip::TooClose { neighbour_mm: p, distance_mm } => {
                write!(f, "too close to the object at ({:.1}, {:.1}) mm: {distance_mm:.1} mm from a finger", p.x, p.y)
            }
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
    check_neighbours: bool,
    park: Joints,
    ball_radius_mm: f64,
    object_height_mm: f64,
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
            check_neighbours: config.cell.check_neighbours,
            park: Joints::from_deg(config.motion.park_deg),
            ball_radius_mm: config.objects.ball_radius_mm,
            object_height_mm: config.objects.object_height_mm,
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

    /// The pick of an object of `color` and `kind` grasped at `grasp_mm` (with its measured width across the
    /// fingers, if known) among `neighbours`, planned from `from`: the checks and the plan `run` and `dry-run` share.
    pub fn plan_object(
        &self,
        from: Joints,
        color: &str,
        kind: Kind,
        grasp_mm: Point3<f64>,
        width_across_mm: Option<f64>,
        neighbours: &[(Point3<f64>, f64)],
    ) -> Result<PickPlan, Skip> {
        let drop_mm = self.drop_point(color).ok_or_else(|| Skip::NoBin(color.into()))?;
        let half_width_mm = width_across_mm.map_or_else(|| self.half_width_mm(kind), |w| w / 2.0);
        let opening_mm = (2.0 * half_width_mm + self.grasp_clearance_mm).min(self.full_opening_mm());
        let target = Target { grasp_mm, drop_mm, half_width_mm, opening_mm };
        if let Some(skip) = self.crowding(&target, neighbours) {
            return Err(skip);
        }
        self.pick(from, &target)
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
        let limits = MotionLimits {
            velocity_rad_s: self.limits.velocity_rad_s.map(|v| v * (1.0 - TIMING_MARGIN)),
            acceleration_rad_s2: self.limits.acceleration_rad_s2.map(|a| a * (1.0 - TIMING_MARGIN)),
        };
        let setpoints = time_optimal(path, &limits, self.rate_hz);
        check_setpoints(&self.spec, &start, &setpoints, self.rate_hz).map_err(|e| e.to_string())?;
        Ok(setpoints)
    }

    /// The direction (unit, horizontal) in which the fingers close over a point: across the arm's vertical plane.
    pub fn closing_direction(target_mm: &Point3<f64>) -> Vector2<f64> {
        let radial = target_mm.xy().coords.try_normalize(1e-9).unwrap_or(Vector2::x());
        Vector2::new(-radial.y, radial.x)
    }

    /// Why `target` cannot be grasped with the fingers opened for it: too wide for them, or a neighbour
    /// (robot-frame centre, with its half width) where a finger would be.
    fn crowding(&self, target: &Target, neighbours: &[(Point3<f64>, f64)]) -> Option<Skip> {
        let full_mm = self.full_opening_mm();
        if 2.0 * (target.half_width_mm + FINGER_ROOM_MM) > full_mm {
            return Some(Skip::TooWide { width_mm: 2.0 * target.half_width_mm, open_mm: full_mm });
        }
        if !self.check_neighbours {
            return None;
        }
        let across = Planner::closing_direction(&target.grasp_mm);
        let reach = target.opening_mm / 2.0 + FINGER_MM / 2.0;
        neighbours
            .iter()
            .filter_map(|(p, half)| {
                // Distance from the neighbour's edge to the nearer finger's face.
                let d = [1.0, -1.0]
                    .map(|side| (p.xy() - (target.grasp_mm.xy() + across * side * reach)).norm())
                    .into_iter()
                    .fold(f64::INFINITY, f64::min);
                let gap = d - half - FINGER_MM / 2.0;
                (gap < FINGER_ROOM_MM).then_some((*p, gap.max(0.0)))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(neighbour_mm, distance_mm)| Skip::TooClose { neighbour_mm, distance_mm })
    }

    /// Plans a whole pick from configuration `from`: above the object at the steepest pitch that works, down, up,
    /// over the bin. Nothing is returned unless every segment is within all limits.
    fn pick(&self, from: Joints, target: &Target) -> Result<PickPlan, Skip> {
        let mut last = Skip::Unreachable("no pitch tried".into());
        let steps = ((90.0 - self.min_pitch_deg) / PITCH_STEP_DEG).ceil() as usize;
        // 90, 85, ... and the lowest allowed pitch itself.
        for k in 0..=steps {
            let pitch = (90.0 - PITCH_STEP_DEG * k as f64).max(self.min_pitch_deg);
            match self.pick_at(from, target, pitch) {
                Ok(plan) => return Ok(plan),
                Err(Skip::Unreachable(why)) => last = Skip::Unreachable(format!("{why} (at pitch {pitch:.0} deg)")),
                // A lower pitch puts the hand elsewhere over the object, and the carry starts from there.
                Err(other) => last = other,
            }
        }
        Err(last)
    }

    fn pick_at(&self, from: Joints, target: &Target, pitch_deg: f64) -> Result<PickPlan, Skip> {
        let p = target.grasp_mm;
        let grasp_pose = Pose::new(p.x, p.y, p.z, pitch_deg);
        let above_pose = Pose::new(p.x, p.y, p.z + self.approach_mm, pitch_deg);
        let unreachable = |e: String| Skip::Unreachable(e);
        let above = self.kin.ik(&above_pose, &from).map_err(|e| unreachable(e.to_string()))?;
        let descend = self.line(above, above_pose, grasp_pose).map_err(unreachable)?;
        let grasp = descend.last().map_or(above, |s| s.joints);
        let lift = self.line(grasp, grasp_pose, above_pose).map_err(unreachable)?;
        let approach = self.joint_move(from, above).map_err(unreachable)?;
        let d = target.drop_mm;
        let over_bin =
            self.kin.ik(&Pose::new(d.x, d.y, d.z, 90.0), &above).map_err(|e| Skip::BinUnreachable(e.to_string()))?;
        let carry = self.joint_move(above, over_bin).map_err(Skip::BinUnreachable)?;
        let open_deg = self.gripper.angle_deg(target.opening_mm);
        let release_at = self.release_at(&carry, &d);
        Ok(PickPlan { pitch_deg, open_deg, above, grasp, over_bin, approach, descend, lift, carry, release_at })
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

/// The index in `places` of the one nearest `hand` horizontally: the cell picks nearest first.
pub fn nearest(hand: &Point3<f64>, places: &[(usize, Point3<f64>)]) -> Option<usize> {
    places
        .iter()
        .enumerate()
        .map(|(i, (_, p))| (i, (p - hand).xy().norm()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}
