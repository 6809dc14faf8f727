//! The simulated cell's world: where every object of a scenario is (not yet there, on the board, in the gripper,
//! in a bin, on the floor), moved by the scenario's pushes and by the arm's gripper as the simulated servos report it.
//!
//! The world reads the servos' present positions; it acts on them only through the gripper servo's obstacle (an
//! object between closing fingers stops them). The fingers are solid (see `fingers`): one that meets an object on the
//! board other than the one between them pushes it out of its way (and that object pushes any it then overlaps),
//! or stops on a flat top, and every such contact is counted. A ball a finger pushes rolls: it leaves with the
//! finger's speed along the contact and slows by itself at the scenario's `roll_decel_mm_s2`, so fingers that stop
//! harder than that leave it rolling on; it stops against another object (shoving it out of the way) and falls off
//! the board's edge. Not modelled: the rest of the arm meeting objects, bins or the board (a link sweeping through
//! an object leaves it where it is), a finger stopped on a top holding the arm up (the contact is counted, the arm
//! goes on), a struck ball bouncing ahead of the finger (contact is inelastic), a shoved object moving on (it stops
//! where it was shoved to), cubes and cylinders sliding on (they stop with the finger), objects bouncing when dropped.

use super::board;
use super::photos::render_color;
use super::render::{ArmState, Bin, Board, Object, Rgb};
use super::scenario::{Scenario, ScenarioObject};
use super::servos::{GripperState, SimBus};
use super::SimError;
use crate::config::Config;
use crate::dynamixel::control_table as ct;
use crate::kinematics::{Joints, Kinematics};
use crate::solids::fingers::{hand_fingers, shove, touching_mm, Contact, Finger};
use crate::solids::Shape;
use nalgebra::{Isometry3, Point2, Point3, Vector2, Vector3};
use serde::Serialize;
use std::collections::VecDeque;
use std::f64::consts::FRAC_PI_2;

/// The simulated gripper's opening (mm between the fingers' inner faces) against its servo angle (deg): its own
/// truth, as a caliper would measure it, interpolated between rows (see [`crate::gripper`]). Not config keys: the
/// config's `[gripper] opening_mm_at_deg` is the controller's calibration of it, and the shipped one matches.
pub const GRIPPER_MM_AT_DEG: [[f64; 2]; 4] = [[-35.0, 40.0], [-10.0, 31.0], [15.0, 20.0], [50.0, 6.0]];

/// A grasp needs the grasp point this close to the object's centre horizontally...
const GRASP_REACH_XY_MM: f64 = 6.0;
/// ...and vertically.
const GRASP_REACH_Z_MM: f64 = 8.0;
/// A finger touching an object again within this time (s) of the last touch is the same contact going on (a
/// descent pushes a little at every step).
const CONTACT_GAP_S: f64 = 0.5;
/// Fingers at most this much (mm) wider apart than fully closed are closed: what they touch, they push.
const CLOSED_SLACK_MM: f64 = 0.5;
/// A pushed ball's velocity is its mean over this long (s): five of the controller's setpoints at 100 per second, so
/// that the simulated servos' small steps between them do not show as jolts that send it rolling ahead.
const TRACK_S: f64 = 0.05;
/// A held object drops once the fingers are this much wider than it.
const RELEASE_SLACK_MM: f64 = 2.0;

/// The finger opening (mm, inner faces) at gripper angle `angle_rad` (servo frame, 0 at raw 2048), by
/// [`GRIPPER_MM_AT_DEG`] (held at its ends).
pub fn gripper_opening_mm(angle_rad: f64) -> f64 {
    crate::gripper::opening_mm(&GRIPPER_MM_AT_DEG, angle_rad.to_degrees())
}

/// The gripper angle (rad) at which the fingers are `opening_mm` apart: the inverse of [`gripper_opening_mm`]
/// within the table's range.
pub fn gripper_angle_rad(opening_mm: f64) -> f64 {
    crate::gripper::angle_deg(&GRIPPER_MM_AT_DEG, opening_mm).to_radians()
}

/// The extent (mm) of an object across the fingers' closing direction, which points at `closing_rad` from the robot
/// x axis in the horizontal plane: what the fingers close on.
pub fn width_across_mm(shape: &Shape, closing_rad: f64) -> f64 {
    match *shape {
        Shape::Ball { radius_mm } => 2.0 * radius_mm,
        Shape::Cylinder { diameter_mm, .. } => diameter_mm,
        // A square of side s turned by a against the direction spans s (|cos a| + |sin a|) along it.
        Shape::Cube { size_mm, yaw_rad } => {
            let (s, c) = (yaw_rad - closing_rad).sin_cos();
            size_mm * (s.abs() + c.abs())
        }
    }
}

/// The radius of the smallest upright cylinder around the object: how far it reaches horizontally from its centre.
fn horizontal_radius_mm(shape: &Shape) -> f64 {
    match *shape {
        Shape::Ball { radius_mm } => radius_mm,
        Shape::Cylinder { diameter_mm, .. } => diameter_mm / 2.0,
        Shape::Cube { size_mm, .. } => size_mm * std::f64::consts::FRAC_1_SQRT_2,
    }
}

/// Where an object is.
#[derive(Clone, Debug, PartialEq)]
enum Place {
    /// Not yet appeared.
    Pending,
    /// Resting on the board or the table (robot frame x, y; its centre is at its half height above the surface).
    Board(Point2<f64>),
    /// Held by a person between the open fingers, for them to close on (the hand-eye marker).
    Offered,
    /// Taken back by the person.
    Taken,
    /// Between the fingers, its centre at the grasp point; a cube keeps its yaw against the closing direction.
    Gripper { yaw_vs_closing_rad: f64 },
    /// In the bin of that name.
    Bin(String),
    /// Fell off the board.
    Floor,
}

/// One object of the world.
#[derive(Clone, Debug)]
struct Thing {
    source: ScenarioObject,
    color: Rgb,
    /// Its shape now (a held cube turns with the hand).
    shape: Shape,
    expected_bin: String,
    place: Place,
    /// Held at least once: it no longer follows its scenario path.
    was_held: bool,
    /// Pushed by a finger (or by an object a finger pushed): it no longer follows its scenario path either.
    pushed: bool,
    /// Rolling on the board (mm/s, horizontal; zero at rest): only a ball a finger pushed rolls.
    velocity_mm_s: Vector2<f64>,
    /// The finger contact that last pushed it (index into the world's collisions): what it rolls into is shoved by
    /// that contact.
    pushed_by: Option<usize>,
    /// Its horizontal centre (mm) at the steps of the last `TRACK_S` on the board (bus time, s).
    track: VecDeque<(f64, Point2<f64>)>,
    /// Bus time it fell into a bin.
    binned_at_s: Option<f64>,
    /// The hand-eye marker, not one of the scenario's objects: where its centre sits in the tool frame when held.
    marker: Option<Vector3<f64>>,
}

/// The truth about one object, for the run report.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WorldObject {
    /// Index in the scenario.
    pub id: usize,
    pub color: String,
    /// "ball", "cube" or "cylinder".
    pub kind: &'static str,
    /// The bin its colour belongs in (the config's `[[colors]]` table).
    pub expected_bin: String,
    /// "pending" (not yet appeared), "board", "gripper", "bin:NAME" or "floor".
    #[serde(rename = "final")]
    pub final_place: String,
    /// Robot-frame centre (mm) while on the board or held.
    pub position_mm: Option<[f64; 3]>,
    /// Whether the gripper ever held it.
    pub was_held: bool,
    /// Bus time (s) it fell into a bin.
    pub binned_at_s: Option<f64>,
}

/// A finger meeting an object that was not between the fingers: from the first touch to the last (touches less
/// than 0.5 s apart are one contact).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FingerCollision {
    /// The object met (index in the scenario).
    pub object: usize,
    pub color: String,
    /// Bus time (s) of the first touch.
    pub t_s: f64,
    /// Robot-frame centre (mm) when first touched, and where the contact left it: where the finger last touched it, or,
    /// if it rolled on from there, where it came to rest (or is now, still rolling).
    pub from_mm: [f64; 3],
    pub to_mm: [f64; 3],
    /// Whether the finger came to rest on its top (it was not pushed then).
    pub stopped: bool,
    /// The object between the fingers at the first touch (the one being grasped), if any.
    pub grasping: Option<usize>,
    /// Other objects it was pushed into and moved in turn.
    pub shoved: Vec<usize>,
    /// Whether the fingers were closed (on nothing) at the first touch: a push with the closed gripper, not a finger
    /// landing where it should not.
    pub closed: bool,
}

impl FingerCollision {
    /// Notes objects moved in turn by this contact (once each).
    fn note_shoved(&mut self, shoved: Vec<usize>) {
        for s in shoved {
            if !self.shoved.contains(&s) {
                self.shoved.push(s);
            }
        }
    }
}

/// The physical state of the simulated cell's objects, advanced by [`World::step`] against the simulated bus.
///
/// Rules: an object appears on the board at its scenario time and is pushed along its scenario path until the
/// gripper first holds it. Closing fingers (gripper goal more closed than its present position) around an object on
/// the board (grasp point within 6 mm of its centre horizontally and 8 mm vertically, fingers wider than the object
/// across the closing direction) meet it: the gripper servo gets an obstacle at the angle of the object's width, and
/// once the servo is blocked there the object is held, its centre at the grasp point. It drops when the fingers open
/// 2 mm wider than it, or torque goes off: into a bin if it fits inside the cup's radius there, else onto the board
/// (border included) under the grasp point, else onto the floor. See the module comment for what is not modelled.
#[derive(Clone, Debug)]
pub struct World {
    things: Vec<Thing>,
    kinematics: Kinematics,
    joint_ids: [u8; 4],
    robot_from_board: Isometry3<f64>,
    board: Board,
    bins: Vec<(String, Bin)>,
    /// The object the fingers are closing on (the gripper's obstacle is set), not yet held.
    closing_on: Option<usize>,
    arm: ArmState,
    grasp_mm: Point3<f64>,
    /// Every finger contact so far; the ones going on (object, index into it, bus time last touched).
    collisions: Vec<FingerCollision>,
    touching: Vec<(usize, usize, f64)>,
    /// The finger opening (mm) with the gripper closed as far as the config's `closed_deg`.
    closed_mm: f64,
    /// How quickly a rolling ball slows down (mm/s^2).
    roll_decel_mm_s2: f64,
    /// Bus time (s) of the last step.
    stepped_s: Option<f64>,
    /// The grasp point's horizontal positions (mm) at the steps of the last `TRACK_S` (bus time, s).
    hand_track: VecDeque<(f64, Point2<f64>)>,
}

impl World {
    /// The world at the start of `scenario` in the cell of `config`: objects in the robot frame, the arm at the
    /// init pose with the gripper open (as [`super::arm_bus`] starts). A colour the renderer cannot draw, or that
    /// has no configured bin, is an input error.
    pub fn new(config: &Config, scenario: &Scenario) -> Result<World, SimError> {
        let things = scenario
            .objects
            .iter()
            .enumerate()
            .map(|(id, o)| {
                let color = render_color(&o.color)?.rgb();
                let expected_bin = config.colors.iter().find(|c| c.name == o.color).map(|c| c.bin.clone());
                let expected_bin =
                    expected_bin.ok_or_else(|| SimError::NoBin { object: id, color: o.color.clone() })?;
                Ok(Thing {
                    source: o.clone(),
                    color,
                    shape: o.shape(config.objects.ball_radius_mm, id),
                    expected_bin,
                    place: Place::Pending,
                    was_held: false,
                    pushed: false,
                    velocity_mm_s: Vector2::zeros(),
                    pushed_by: None,
                    track: VecDeque::new(),
                    binned_at_s: None,
                    marker: None,
                })
            })
            .collect::<Result<_, SimError>>()?;
        let bins = config
            .bins
            .iter()
            .map(|(name, b)| (name.clone(), Bin::under_drop_point(&Point3::from(b.position_mm))))
            .collect();
        let kinematics = config.kinematics();
        let arm = ArmState {
            joints: Joints::default(),
            gripper_opening_mm: gripper_opening_mm(config.gripper.open_deg.to_radians()),
        };
        Ok(World {
            things,
            kinematics,
            joint_ids: config.servos.joint_ids,
            robot_from_board: scenario.robot_from_board(config),
            board: board(config),
            bins,
            closing_on: None,
            grasp_mm: Point3::from(kinematics.fk(&arm.joints).position_mm),
            arm,
            collisions: Vec::new(),
            touching: Vec::new(),
            closed_mm: gripper_opening_mm(config.gripper.closed_deg.to_radians()),
            roll_decel_mm_s2: scenario.roll_decel_mm_s2(),
            stepped_s: None,
            hand_track: VecDeque::new(),
        })
    }

    /// Advances the world to bus time `t_s` (the scenario's clock): appearances and pushes, then the gripper against
    /// the present joint and gripper positions on `bus` (whose gripper servo gets or loses an obstacle).
    pub fn step(&mut self, t_s: f64, bus: &mut SimBus) {
        for thing in self.things.iter_mut().filter(|t| t.marker.is_none()) {
            let pushed = match thing.place {
                Place::Pending => true,
                Place::Board(_) => !thing.was_held && !thing.pushed,
                _ => false,
            };
            if let Some([x, y]) = thing.source.board_position_at(t_s).filter(|_| pushed) {
                thing.place = Place::Board((self.robot_from_board * Point3::new(x, y, 0.0)).xy());
            }
        }
        let dt_s = self.stepped_s.map_or(0.0, |t| (t_s - t).max(0.0));
        self.stepped_s = Some(t_s);
        self.roll(dt_s);
        let positions: Option<Vec<f64>> =
            self.joint_ids.iter().map(|&id| bus.servo(id).map(|s| s.position())).collect();
        let (Some(positions), Some(gripper)) = (positions, bus.gripper()) else { return };
        let joints = Joints(std::array::from_fn(|j| ct::counts_to_rad(positions[j].round() as i32)));
        let opening_mm = gripper_opening_mm(ct::counts_to_rad(gripper.position.round() as i32));
        self.arm = ArmState { joints, gripper_opening_mm: opening_mm };
        self.grasp_mm = Point3::from(self.kinematics.fk(&joints).position_mm);
        // The grasp point's horizontal track, from the servos' exact positions (not the encoder's steps).
        let exact = Joints(std::array::from_fn(|j| ct::fractional_counts_to_rad(positions[j])));
        note(&mut self.hand_track, t_s, self.kinematics.fk(&exact).position_mm.xy().into());
        self.fingers_meet(t_s);
        for thing in &mut self.things {
            match thing.place {
                Place::Board(at) => note(&mut thing.track, t_s, at),
                _ => thing.track.clear(),
            }
        }
        // The fingers close along the pitch axis: horizontal, square to the arm's vertical plane through the base.
        let closing_rad = joints.0[0] + FRAC_PI_2;
        if let Some((id, yaw_vs_closing_rad)) = self.held() {
            self.hold_or_release(id, yaw_vs_closing_rad, t_s, closing_rad, &gripper, bus);
            return;
        }
        let closing = gripper.torque && f64::from(gripper.goal) > gripper.position;
        if let Some(id) = self.closing_on {
            if gripper.blocked {
                let yaw_vs_closing_rad = match self.things[id].shape {
                    Shape::Cube { yaw_rad, .. } => yaw_rad - closing_rad,
                    _ => 0.0,
                };
                let thing = &mut self.things[id];
                thing.place = Place::Gripper { yaw_vs_closing_rad };
                thing.velocity_mm_s = Vector2::zeros();
                thing.was_held = true;
                self.closing_on = None;
                return;
            }
            if closing && self.between_fingers(id) {
                return;
            }
            set_gripper_obstacle(bus, &gripper, None);
            self.closing_on = None;
        }
        if !closing {
            return;
        }
        let nearest = (0..self.things.len())
            .filter(|&id| self.between_fingers(id))
            .map(|id| (id, self.grasp_offset_mm(id).0))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        let Some((id, _)) = nearest else { return };
        let width_mm = width_across_mm(&self.things[id].shape, closing_rad);
        let obstacle = ct::rad_to_counts(gripper_angle_rad(width_mm));
        // Fingers already narrower than the object (or an object wider than they open) cannot close on it.
        if width_mm < opening_mm && f64::from(obstacle) > gripper.position {
            set_gripper_obstacle(bus, &gripper, Some(obstacle));
            self.closing_on = Some(id);
        }
    }

    /// The fingers as they are now (see `fingers`).
    fn fingers(&self) -> [Finger; 2] {
        hand_fingers(&self.kinematics, &self.arm.joints, self.arm.gripper_opening_mm)
    }

    /// Each object on the board that a finger meets (but the one between the fingers, closed on or held) is pushed
    /// out of its way, and pushes in turn what it then overlaps; or the finger stops on it. Each contact is noted
    /// from its first step to its last.
    fn fingers_meet(&mut self, t_s: f64) {
        let fingers = self.fingers();
        let hand_mm_s = mean_velocity(&self.hand_track, None);
        // The object the hand is centred over, at any height: the one being grasped.
        let grasping = (0..self.things.len())
            .filter(|&id| matches!(self.things[id].place, Place::Board(_)))
            .map(|id| (id, self.grasp_offset_mm(id).0))
            .filter(|(_, xy)| *xy <= GRASP_REACH_XY_MM)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(id, _)| id);
        let mut touched = Vec::new();
        for id in 0..self.things.len() {
            if Some(id) == grasping || Some(id) == self.closing_on || self.things[id].marker.is_some() {
                continue;
            }
            let start = self.position_mm(id);
            let mut stopped = false;
            let mut met = false;
            let mut shoved = Vec::new();
            // A few rounds: a push out of one finger's way is checked against both again.
            for _ in 0..4 {
                let Place::Board(at) = self.things[id].place else { break };
                let Some(center) = self.position_mm(id) else { break };
                let free = |m: Vector2<f64>| self.clear_at(id, at + m);
                let contact = fingers.iter().find_map(|f| f.contact(&self.things[id].shape, &center, free));
                match contact {
                    None => break,
                    Some(Contact::Stop) => (met, stopped) = (true, true),
                    Some(Contact::Push(m)) => {
                        met = true;
                        let thing = &mut self.things[id];
                        thing.place = Place::Board(at + m);
                        thing.pushed = true;
                        // A ball goes on along the contact as fast as the finger moves along it, and no faster than
                        // it has been moving the ball (an inelastic push; each a mean over the last `TRACK_S`): a
                        // finger squeezing a ball aside as it comes down gives it no speed.
                        if let (Shape::Ball { .. }, Some(n)) = (thing.shape, m.try_normalize(1e-12)) {
                            let ball_mm_s = mean_velocity(&thing.track, Some((t_s, at + m)));
                            let speed = hand_mm_s.dot(&n).min(ball_mm_s.dot(&n));
                            let faster = speed - thing.velocity_mm_s.dot(&n);
                            thing.velocity_mm_s += n * faster.max(0.0);
                        }
                        shoved.extend(self.shove_from(id));
                    }
                }
                if stopped {
                    break;
                }
            }
            if met {
                touched.push((id, start, stopped, shoved));
            }
        }
        // A contact goes on while the finger touches the object again within `CONTACT_GAP_S`.
        self.touching.retain(|&(_, _, last)| t_s - last <= CONTACT_GAP_S);
        for (id, start, stopped, shoved) in touched {
            let here: [f64; 3] = self.position_mm(id).map_or([0.0; 3], |p| p.coords.into());
            let k = match self.touching.iter().position(|(o, _, _)| *o == id) {
                Some(i) => {
                    self.touching[i].2 = t_s;
                    self.touching[i].1
                }
                None => {
                    let from_mm = start.map_or(here, |p| p.coords.into());
                    self.collisions.push(FingerCollision {
                        object: id,
                        color: self.things[id].source.color.clone(),
                        t_s,
                        from_mm,
                        to_mm: here,
                        stopped,
                        grasping,
                        shoved: Vec::new(),
                        closed: self.arm.gripper_opening_mm <= self.closed_mm + CLOSED_SLACK_MM,
                    });
                    self.touching.push((id, self.collisions.len() - 1, t_s));
                    self.collisions.len() - 1
                }
            };
            self.things[id].pushed_by = Some(k);
            let c = &mut self.collisions[k];
            c.to_mm = here;
            c.stopped |= stopped;
            c.note_shoved(shoved);
        }
    }

    /// Balls rolling on the board go on for `dt_s`, slowing by `roll_decel_mm_s2` until they stop; one that meets
    /// another object stops against it (shoving it out of the way, counted with the contact that pushed the ball);
    /// one that leaves the board falls to the floor.
    fn roll(&mut self, dt_s: f64) {
        for id in 0..self.things.len() {
            let thing = &mut self.things[id];
            let (Place::Board(at), Some(dir)) = (&thing.place, thing.velocity_mm_s.try_normalize(1e-9)) else {
                thing.velocity_mm_s = Vector2::zeros();
                continue;
            };
            let speed = thing.velocity_mm_s.norm();
            let stop_s = speed / self.roll_decel_mm_s2;
            let t = dt_s.min(stop_s);
            let to = at + dir * (speed * t - self.roll_decel_mm_s2 * t * t / 2.0);
            thing.velocity_mm_s = dir * (speed - self.roll_decel_mm_s2 * t);
            if t >= stop_s {
                thing.velocity_mm_s = Vector2::zeros();
            }
            if self.board_height_mm(to).is_none() {
                let thing = &mut self.things[id];
                (thing.place, thing.velocity_mm_s) = (Place::Floor, Vector2::zeros());
                continue;
            }
            self.things[id].place = Place::Board(to);
            let here = self.position_mm(id).map(|p| p.coords.into());
            if let (Some(c), Some(here)) = (self.things[id].pushed_by.and_then(|k| self.collisions.get_mut(k)), here) {
                c.to_mm = here;
            }
            if !self.clear_at(id, to) {
                self.things[id].velocity_mm_s = Vector2::zeros();
                let shoved = self.shove_from(id);
                if let Some(c) = self.things[id].pushed_by.and_then(|k| self.collisions.get_mut(k)) {
                    c.note_shoved(shoved);
                }
            }
        }
    }

    /// Whether object `id` moved to `to` would overlap no other object on the board.
    fn clear_at(&self, id: usize, to: Point2<f64>) -> bool {
        let shape = &self.things[id].shape;
        self.things.iter().enumerate().all(|(other, t)| match t.place {
            Place::Board(p) if other != id && t.marker.is_none() => {
                (p - to).norm() >= touching_mm(shape, &t.shape) - 1e-6
            }
            _ => true,
        })
    }

    /// The objects on the board that object `id` now overlaps are moved straight away from it until they touch it
    /// (and those they then overlap, a few levels deep); the ones moved.
    fn shove_from(&mut self, id: usize) -> Vec<usize> {
        let mut moved = Vec::new();
        let mut from = vec![id];
        for _ in 0..4 {
            let mut next = Vec::new();
            for &a in &from {
                let Place::Board(pa) = self.things[a].place else { continue };
                for b in 0..self.things.len() {
                    if b == a || self.things[b].marker.is_some() || Some(b) == self.closing_on {
                        continue;
                    }
                    let Place::Board(mut pb) = self.things[b].place else { continue };
                    if shove(pa, &mut pb, touching_mm(&self.things[a].shape, &self.things[b].shape)) {
                        self.things[b].place = Place::Board(pb);
                        self.things[b].pushed = true;
                        if !moved.contains(&b) && b != id {
                            moved.push(b);
                        }
                        next.push(b);
                    }
                }
            }
            if next.is_empty() {
                break;
            }
            from = next;
        }
        moved
    }

    /// The held object `id` follows the hand, or drops when the fingers open wide enough or torque goes off.
    fn hold_or_release(
        &mut self,
        id: usize,
        yaw_vs_closing_rad: f64,
        t_s: f64,
        closing_rad: f64,
        gripper: &GripperState,
        bus: &mut SimBus,
    ) {
        let thing = &mut self.things[id];
        if let Shape::Cube { size_mm, .. } = thing.shape {
            thing.shape = Shape::Cube { size_mm, yaw_rad: closing_rad + yaw_vs_closing_rad };
        }
        let width_mm = width_across_mm(&thing.shape, closing_rad);
        if gripper.torque && self.arm.gripper_opening_mm <= width_mm + RELEASE_SLACK_MM {
            return;
        }
        set_gripper_obstacle(bus, gripper, None);
        let at = self.grasp_mm.xy();
        let reach_mm = horizontal_radius_mm(&thing.shape);
        let bin = self.bins.iter().find(|(_, b)| (at - b.center_mm).norm() <= b.radius_mm - reach_mm);
        let on_board = self.board_height_mm(at).is_some();
        let thing = &mut self.things[id];
        thing.place = if let Some((name, _)) = bin {
            thing.binned_at_s = Some(t_s);
            Place::Bin(name.clone())
        } else if on_board {
            Place::Board(at)
        } else {
            Place::Floor
        };
    }

    /// The held object, if any, with its yaw against the closing direction.
    fn held(&self) -> Option<(usize, f64)> {
        self.things.iter().enumerate().find_map(|(id, t)| match t.place {
            Place::Gripper { yaw_vs_closing_rad } => Some((id, yaw_vs_closing_rad)),
            _ => None,
        })
    }

    /// Horizontal and vertical distance (mm) from the grasp point to object `id`'s centre, if it has one.
    fn grasp_offset_mm(&self, id: usize) -> (f64, f64) {
        self.position_mm(id).map_or((f64::INFINITY, f64::INFINITY), |c| {
            ((c.xy() - self.grasp_mm.xy()).norm(), (c.z - self.grasp_mm.z).abs())
        })
    }

    /// Whether object `id` is on the board (or offered by hand) between the fingers.
    fn between_fingers(&self, id: usize) -> bool {
        let (xy, z) = self.grasp_offset_mm(id);
        matches!(self.things[id].place, Place::Board(_) | Place::Offered)
            && xy <= GRASP_REACH_XY_MM
            && z <= GRASP_REACH_Z_MM
    }

    /// The height (mm) of the true board's surface under robot-frame (x, y), or None off the board.
    fn board_height_mm(&self, at: Point2<f64>) -> Option<f64> {
        // Where the vertical through (x, y) meets the board's plane, in board coordinates.
        let down = self.robot_from_board.inverse_transform_vector(&-Vector3::z());
        let top = self.robot_from_board.inverse_transform_point(&Point3::new(at.x, at.y, 0.0));
        let hit = top - down * (top.z / down.z);
        let (lo, hi) = self.board.outline();
        ((lo.x..=hi.x).contains(&hit.x) && (lo.y..=hi.y).contains(&hit.y)).then(|| (self.robot_from_board * hit).z)
    }

    /// A person puts a ball of `color` and `radius_mm` between the open fingers, its centre at `offset_mm` in the
    /// tool frame (x along the hand): the hand-eye marker. The fingers then close on it as on any object.
    pub fn offer_marker(&mut self, color: Rgb, radius_mm: f64, offset_mm: Vector3<f64>) {
        self.things.retain(|t| t.marker.is_none());
        let source = ScenarioObject {
            color: "marker".into(),
            kind: super::scenario::Kind::Ball,
            board_mm: [0.0, 0.0],
            appear_after_s: 0.0,
            path_mm: Vec::new(),
            speed_mm_s: 0.0,
            move_after_s: 0.0,
            size_mm: None,
        };
        self.things.push(Thing {
            source,
            color,
            shape: Shape::Ball { radius_mm },
            expected_bin: String::new(),
            place: Place::Offered,
            was_held: false,
            pushed: false,
            velocity_mm_s: Vector2::zeros(),
            pushed_by: None,
            track: VecDeque::new(),
            binned_at_s: None,
            marker: Some(offset_mm),
        });
    }

    /// The person takes the marker back (out of the fingers, wherever it is); the gripper closes on nothing then.
    pub fn take_marker(&mut self, bus: &mut SimBus) {
        let Some(id) = self.things.iter().position(|t| t.marker.is_some()) else { return };
        if self.closing_on == Some(id) || matches!(self.things[id].place, Place::Gripper { .. }) {
            if let Some(gripper) = bus.gripper() {
                set_gripper_obstacle(bus, &gripper, None);
            }
            self.closing_on = None;
        }
        self.things[id].place = Place::Taken;
    }

    /// Whether the gripper holds the marker.
    pub fn holds_marker(&self) -> bool {
        self.things.iter().any(|t| t.marker.is_some() && matches!(t.place, Place::Gripper { .. }))
    }

    /// The objects on the board or held, as the renderer draws them.
    pub fn visible(&self) -> Vec<Object> {
        (0..self.things.len())
            .filter_map(|id| {
                let t = &self.things[id];
                self.position_mm(id).map(|center_mm| Object { shape: t.shape, color: t.color, center_mm })
            })
            .collect()
    }

    /// The arm as the last step saw it: present joints and finger opening.
    pub fn arm(&self) -> ArmState {
        self.arm
    }

    /// Every finger contact so far, in the order they began.
    pub fn finger_collisions(&self) -> &[FingerCollision] {
        &self.collisions
    }

    /// The truth about every object, in scenario order (the hand-eye marker is none of them).
    pub fn objects(&self) -> Vec<WorldObject> {
        self.things
            .iter()
            .enumerate()
            .filter(|(_, t)| t.marker.is_none())
            .map(|(id, t)| WorldObject {
                id,
                color: t.source.color.clone(),
                kind: t.source.kind.name(),
                expected_bin: t.expected_bin.clone(),
                final_place: match &t.place {
                    Place::Pending | Place::Offered | Place::Taken => "pending".into(),
                    Place::Board(_) => "board".into(),
                    Place::Gripper { .. } => "gripper".into(),
                    Place::Bin(name) => format!("bin:{name}"),
                    Place::Floor => "floor".into(),
                },
                position_mm: self.position_mm(id).map(|p| p.coords.into()),
                was_held: t.was_held,
                binned_at_s: t.binned_at_s,
            })
            .collect()
    }

    /// The robot-frame centre (mm) of object `id` while it is on the board or held.
    pub fn position_mm(&self, id: usize) -> Option<Point3<f64>> {
        let t = self.things.get(id)?;
        let held = |offset: &Vector3<f64>| {
            let tool = self.kinematics.tool_transform(&self.arm.joints);
            Point3::from(tool.fixed_view::<3, 3>(0, 0) * offset) + self.grasp_mm.coords
        };
        match t.place {
            Place::Board(p) => {
                let mut center = Object::on_table(t.shape, t.color, p.x, p.y).center_mm;
                center.z += self.board_height_mm(p).unwrap_or(0.0);
                Some(center)
            }
            Place::Gripper { .. } | Place::Offered => Some(t.marker.as_ref().map_or(self.grasp_mm, held)),
            _ => None,
        }
    }
}

/// Adds where something is at bus time `t_s` to its track, keeping the last `TRACK_S` of it.
fn note(track: &mut VecDeque<(f64, Point2<f64>)>, t_s: f64, at: Point2<f64>) {
    track.push_back((t_s, at));
    while track.len() > 2 && track[1].0 <= t_s - TRACK_S {
        track.pop_front();
    }
}

/// The mean velocity (mm/s) over a track, up to `now` (bus time, place) if given, else to its last point.
fn mean_velocity(track: &VecDeque<(f64, Point2<f64>)>, now: Option<(f64, Point2<f64>)>) -> Vector2<f64> {
    match (track.front(), now.or(track.back().copied())) {
        (Some(&(t0, p0)), Some((t1, p1))) if t1 - t0 > 1e-6 => (p1 - p0) / (t1 - t0),
        _ => Vector2::zeros(),
    }
}

/// Sets or clears the obstacle the gripper servo stops at.
fn set_gripper_obstacle(bus: &mut SimBus, gripper: &GripperState, counts: Option<i32>) {
    if let Some(servo) = bus.servo_mut(gripper.id) {
        servo.set_obstacle(counts);
    }
}
