//! The cell's tuning constants in one place: what each is, its unit, and why it has that value. What a user may want
//! to change is a config key (`[cell]`, `[tracking]`, `[gripper]`); these follow from the hardware, from how precisely
//! objects are located, or from the rest of the design. The figures they are set against: 20 mm balls, location
//! within 1 mm in a photo, an XM430 encoder count of 0.088 deg, photos at 6 per second while sorting and up to
//! `tracking.max_fps` (15) while following.

use std::time::Duration;

// Knowing objects again from photo to photo.

/// A detection within this horizontal distance (mm) of a known object of its colour is that object. Far above
/// the location error, so an object that has not moved is always found again, and below a ball's diameter (20 mm),
/// so two touching balls are never taken for one.
pub const SAME_OBJECT_MM: f64 = 15.0;

/// A known object no longer where it was, and a new detection of its colour within this distance (mm): the object
/// moved there (pushed by a finger, rolled) rather than a new one arriving. About the board's length (275 mm): a
/// known object turning up elsewhere on the board is far more likely than a new one of its colour.
pub const MOVED_MM: f64 = 250.0;

/// An object seen moving is the known object of its colour (not yet sorted) nearest to it within this distance (mm),
/// else a new one. Smaller than `MOVED_MM`: a mover is matched from where it is seen moving, which is near where the
/// last pass's photo saw it (seconds earlier, at the tens of mm/s that are followed).
pub const MOVER_KNOWN_MM: f64 = 150.0;

// The camera feed and following moving objects.

/// Photos per second while nothing is followed. Enough to notice a mover (a chain of 4 sightings over
/// `CHAIN_S` takes well under a second), few enough that rendering and detection leave the cores to the control
/// loop.
pub const IDLE_FPS: f64 = 6.0;

/// How much of the past the feed keeps (s): as far as a mover's chain reaches back (`CHAIN_REACH_S`).
pub const HISTORY_S: f64 = 2.0;
/// The farthest back a mover's chain reaches (s): `2 * CHAIN_S + 0.3` s normally, farther (up to this) until it has
/// four sightings when photos come slowly.
pub const CHAIN_REACH_S: f64 = 1.6;

/// While following: a sighting farther than this (mm, horizontal) from where the followed object was expected is
/// another object. A ball at the hand's top speed (150 mm/s) moves 10 mm between photos at 15 per second: this
/// leaves room for the prediction's error and the photo's latency. Also the radius around a low hand in which a
/// moving object is the one it holds or has just let go of, and is not followed.
pub const MATCH_MM: f64 = 40.0;

/// Below this height (mm) the hand may hold, or have just let go of, an object: between a grasp's approach height
/// (`cell.approach_mm`, 50, above a grasp point 10 mm up) and the park pose, where it holds nothing.
pub const HAND_LOW_MM: f64 = 120.0;

/// With no sighting for this long (s) the followed object is lost: over 20 photos at the following rate, far longer
/// than the arm hides an object passing over it.
pub const LOST_S: f64 = 1.5;

/// Within this distance (mm, horizontal) of its last sighting an object counts as not moving (for
/// `tracking.still_s`): twice the location error, so noise does not keep a still object "moving".
pub const STILL_MM: f64 = 2.0;

/// When the follow has ended, the arm slows until every joint moves slower than this (rad/s, 0.06 deg/s): at rest.
pub const AT_REST_RAD_S: f64 = 1e-3;

/// Sightings a track keeps (s): longer than `tracking.still_s` (1 s), which is measured over them. The latest
/// stretch the velocity is fitted over (s): 4 to 10 photos (at 6 to 15 per second), enough to average the location
/// noise, short enough to follow a change of speed.
pub const KEEP_S: f64 = 3.0;
pub const VELOCITY_S: f64 = 0.6;

/// Sightings of one object in consecutive photos are at most this far apart (mm): an object at the hand's top
/// speed (150 mm/s) moves 25 mm between photos at 6 per second.
pub const CHAIN_STEP_MM: f64 = 30.0;
/// A mover's chain of sightings spans at least this long (s), and fits a straight line within `CHAIN_RMS_MM`
/// (mm): a ball set down or knocked for an instant, or seen lifted in the gripper, does not move steadily for 0.3 s.
pub const CHAIN_S: f64 = 0.3;
pub const CHAIN_RMS_MM: f64 = 3.0;
/// Photos in a row a chained object may be missing from: the arm passing over it hides it for a photo or two.
pub const MAX_MISSES: usize = 2;

// Grasping.

/// The room (mm) a plan leaves between a finger's solid and anything else seen: twice the location error.
pub const FINGER_ROOM_MM: f64 = 2.0;

/// A grasp whose fingers, opened to the object's width plus `cell.grasp_clearance_mm`, would meet a neighbour is
/// tried with them wider, this much (mm) at a time up to fully open: twice the location error. Wider, a finger may
/// sit beyond a neighbour lying diagonally to the reach instead of on it.
pub const OPENING_STEP_MM: f64 = 2.0;
/// ... and with the grasp point up to this far (mm) from the object's centre along the arm's reach, either way, in
/// steps of `GRASP_SHIFT_STEP_MM`: the fingers' 16 mm wide faces still meet a ball 4 mm in from their edges (as a
/// push's broad face does, `PUSH_FACE_SHIFT_MM`), and their edges keep that much farther from a neighbour lying
/// diagonally behind or ahead of it.
pub const GRASP_SHIFT_MM: f64 = 4.0;
pub const GRASP_SHIFT_STEP_MM: f64 = 2.0;
/// Closing on the object, each finger passes this far (mm) or farther from everything else seen: the location error.
/// A grasp opened to a ball's width plus the clearance and keeping `FINGER_ROOM_MM` from touching balls keeps 1.4 mm
/// or more as its fingers close; opened wider, a finger closes past a neighbour it did not meet open.
pub const CLOSING_ROOM_MM: f64 = 1.0;

/// Closed on an object, the fingers stop this close (mm) to its width across them (a ball's diameter, an object's
/// measured width): the gripper table's error and the object's measured width's (its outline located within 1 mm
/// each side) together, twice over. Further from it, they hold something else: less than half the grasp clearance
/// (8 mm), the most anything between the open fingers can be wider than the object.
pub const HELD_WIDTH_MM: f64 = 4.0;

/// A known object of a dropped one's colour that was within this (mm, horizontal) of where it was picked, and is no
/// longer where it was, is the one a photo after shows at that place: a touching neighbour nudged onto it (the
/// fingers' reach from the object's centre: half a full opening, 20 mm, and a ball's diameter, 20 mm).
pub const DISPLACED_MM: f64 = 40.0;

// Separating objects that block each other.

/// A push moves a ball at most this far (mm): far enough to take it out of a cluster of touching balls (two diameters
/// and more), short enough to stay near where it was seen. The shortest push that frees it is taken, tried from
/// `PUSH_MIN_MM` on in steps of `PUSH_STEP_MM` (mm): twice the location error, so that a push is at most that much
/// longer than it needs to be.
pub const PUSH_MM: f64 = 60.0;
pub const PUSH_MIN_MM: f64 = 10.0;
pub const PUSH_STEP_MM: f64 = 2.0;
/// A pushed ball ends where it can be picked, and with this gap (mm) to every other object it has not moved away
/// from: a finger (6 mm) with the grasp clearance's half (4 mm) and `FINGER_ROOM_MM` on each side, so that they can
/// be picked too.
pub const SEPARATE_MM: f64 = 14.0;
/// On its way it passes no other object closer than this (mm, edge to edge), unless it already is: the location
/// error.
pub const PUSH_ROOM_MM: f64 = 1.0;
/// It ends at least this far (mm) inside the board's edge from its own edge.
pub const EDGE_ROOM_MM: f64 = 10.0;
/// The fingers go down this far (mm) from the ball before they push it: more than `FINGER_ROOM_MM`.
pub const PUSH_GAP_MM: f64 = 4.0;
/// A push across the reach may also set the fingers' broad face this far (mm) to either side of the ball's line: the
/// ball still meets the face 4 mm in from its edge and goes straight on, and the fingers pass further from a
/// neighbour beside the way (a pair lying askew to the reach).
pub const PUSH_FACE_SHIFT_MM: f64 = 4.0;
/// A pushed ball may end this far (mm) from where its push was planned to leave it: nearly twice the most measured in
/// the simulated cell with pushed balls rolling on (1.7 mm over 20 pushes; 1.5 mm before they rolled). A push ends where the ball can be picked with that much more room than usual, and right
/// after it the ball is picked there, or kept off as if that much larger all round.
pub const PUSH_LANDING_MM: f64 = 3.0;
/// After a push the fingers go up beside the ball and over it no higher than they must to clear it: tried this many
/// mm apart (up to `STRAIGHT_MM`). About a fifth of the 10 mm the fingers must rise from the ball's side to above it.
pub const LIFT_STEP_MM: f64 = 2.0;
/// A ball is pushed at most this many times: a push that did not free it (it ended elsewhere than planned, or others
/// moved) is tried once more, and then the cell goes on without (so a run always ends).
pub const MAX_PUSHES: usize = 2;
/// A push's fingers meet the ball no faster than this (mm/s), over the stroke's first `PUSH_GAP_MM` and
/// `FINGER_ROOM_MM` (where the ball may be, located within 1 mm each way): a ball struck harder bounces ahead of them.
pub const PUSH_CONTACT_MM_S: f64 = 40.0;
/// Then, the ball against the fingers' face, the stroke speeds up no harder than this (mm/s^2; a tenth of g: the
/// ball stays pressed to the face and rolls with it) to at most `PUSH_TOP_MM_S` (the hand's speed while following a
/// ball, `tracking.max_speed_mm_s`'s default), and slows down no harder than `cell.push_brake_mm_s2`: no harder than
/// a ball rolling on the board slows by itself, so that it stays against the face and stops where the fingers do.
pub const PUSH_SPEED_UP_MM_S2: f64 = 1000.0;
pub const PUSH_TOP_MM_S: f64 = 150.0;

/// Pitches tried for a grasp, from straight down (90 deg) to `cell.min_grasp_pitch_deg`, this far apart (deg): a
/// handful of inverse kinematics solves per pick, and a pitch within 5 deg of the steepest one that reaches.
pub const PITCH_STEP_DEG: f64 = 5.0;

// Moving and waiting.

/// The gripper is told to open during the carry from the setpoint on which the grasp point is within this (mm,
/// horizontally and below) of the bin's drop point to the carry's end, so the fingers let go while the hand closes
/// in. A bin's opening must be wider than this plus an object's radius: the simulated cups' 40 mm radius leaves a
/// 20 mm ball 30 mm of room, twice this.
pub const RELEASE_WITHIN_MM: f64 = 15.0;

/// The gripper within this (deg) of an angle it was sent to is there, and a grasp's descent does not wait for it:
/// under a third of a mm of the fingers' opening (about 0.4 mm a degree), far inside the grasp clearance's 4 mm a side.
pub const GRIPPER_THERE_DEG: f64 = 1.0;

/// While waiting, Ctrl-C is looked at this often: a stop is felt at once.
pub const STOP_POLL: Duration = Duration::from_millis(20);

// Start-up.

/// The stored registration may differ from a fresh one by this much (mm, deg) and still be trusted. Registration
/// repeats within 0.04 mm and 0.012 deg on a rendered scene (a real camera is noisier); 3 mm off still centres a
/// 20 mm ball between fingers open 40 mm, and 0.5 deg moves a point 300 mm away by 2.6 mm, about as much.
pub const AGREE_MM: f64 = 3.0;
pub const AGREE_DEG: f64 = 0.5;

// Timing planned moves.

/// Points along a joint-space move and along a straight line of the grasp point at which the time-optimal timing
/// checks the limits (a line's solved by IK at each).
pub const JOINT_SAMPLES: usize = 64;
pub const LINE_SAMPLES: usize = 256;
/// The share of the motion limits the time-optimal timing leaves unused: the limits hold exactly at its points
/// and, on a line, the acceleration overshoots them by up to about 6% between them (measured at the control rate).
pub const TIMING_MARGIN: f64 = 0.08;

// Blending a pick's moves.

/// The last this many mm of a descent, and the first of a lift, are the grasp point's straight vertical line; above
/// it the approach is rounded into the descent (and the lift into the carry) without stopping. The fingers reach 6 mm
/// past the grasp point, so where the rounding ends their tips are 24 mm above the grasp point: 14 mm above the top
/// of an object grasped at half its 20 mm height (`objects.object_height_mm`, a ball's diameter). The finger check
/// runs over the whole path sent, so anything taller in the way is still kept off.
pub const STRAIGHT_MM: f64 = 30.0;
/// The rounding starts this far (rad, joint space) before the corner it replaces on the approach (at most half the
/// approach): the corner is cut by a curve from there into the straight part, tangent to both.
pub const BLEND_RAD: f64 = 0.4;
/// The rounding may take the grasp point at most this far (mm) below the straight part's top (the curve's own
/// bulge where it meets the line); a rounding that goes deeper is made smaller.
pub const ROUND_BELOW_MM: f64 = 0.5;
/// The finger check looks at the setpoints of a path at least this far apart (mm of grasp-point travel), and the
/// last: as densely as an eighth of a 50 mm descent, which a 20 mm ball cannot slip through.
pub const FINGER_CHECK_MM: f64 = 5.0;
