//! What the cell tells whoever watches it (a recording, a live view): its photos, its control cycles, the moves it
//! planned and what happened, each as it happens. An observer is called from the control loop and the camera
//! thread, so it must return at once: hand the event on, never wait for a disk or a network.

use crate::arm::ArmState;
use crate::kinematics::Joints;
use crate::trajectory::Setpoint;
use crate::vision::detect::Frame;
use crate::vision::detect::Kind;
use opencv::core::Mat;
use serde::Serialize;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// One photo and what was found in it.
pub struct Shot {
    /// When the photo was asked for (the scene is as it was then, give or take the exposure).
    pub taken: Instant,
    pub photo: Mat,
    pub frame: Frame,
    /// Counts photos from 1.
    pub index: u64,
    pub capture_ms: f64,
    pub detect_ms: f64,
}

/// One thing the cell did or saw.
pub enum Event<'e> {
    /// A photo taken and searched by the camera thread (every one, not only those a pass starts from).
    Photo(&'e Arc<Shot>),
    /// One control cycle: the goal sent (None while the gripper is polled), the state read back, and for a streamed
    /// cycle how late it started against its schedule.
    Cycle { goal: Option<&'e Joints>, state: &'e ArmState, late: Option<Duration> },
    /// A move planned before the arm moves: what it is for, and its segments by name.
    Planned { what: &'e str, object: Option<usize>, segments: &'e [(&'e str, &'e [Setpoint])] },
    /// A step of the sorting loop.
    Step(&'e Step),
}

/// The sorting loop's steps an observer is told of.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Step {
    /// A pass starts from photo `photo` (the feed's count) showing `detected` objects.
    PassStart { pass: usize, photo: u64, detected: usize },
    /// An object newly seen.
    Seen { object: usize, color: String, kind: Kind, robot_mm: [f64; 3] },
    /// The arm goes for an object (attempt counts from 1).
    Pick { object: usize, color: String, kind: Kind, bin: String, robot_mm: [f64; 3], attempt: usize },
    /// The gripper closed: on the object (`held`) or on nothing.
    Grasp { object: usize, held: bool, gripper_deg: f64, gripper_ma: f64 },
    /// The gripper lets go over the object's bin.
    Drop { object: usize, bin: String },
    /// The photo after a drop: the object's place clear (sorted) or not (with why).
    Judged { object: usize, sorted: bool, reason: Option<String> },
    /// An object not picked, and why.
    Skip { object: usize, reason: String },
    /// A moving object followed, and how following ended.
    Follow { object: usize, color: String, ended: String, cycles: usize },
}

/// Whoever watches the cell. Called from several threads; each call must return at once.
pub trait Observer: Send + Sync {
    fn observe(&self, event: &Event<'_>);
}

/// Several observers told of each event in turn (a recording and a live view at once); each returns at once, so
/// the whole does.
pub struct Fanout(pub Vec<Arc<dyn Observer>>);

impl Observer for Fanout {
    fn observe(&self, event: &Event<'_>) {
        for o in &self.0 {
            o.observe(event);
        }
    }
}
