//! The run report: what the cell did as the controller saw it (passes, objects and their outcomes, follows, where
//! the time went), and how the run ended.

use crate::arm::ArmError;
use crate::vision::detect::Kind;
use crate::vision::white_balance::WhiteBalance;
use anyhow::Result;
use serde::Serialize;
use std::time::Instant;

/// What became of an object.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Still on the board when the run ended (not yet tried, or too close to another last time).
    OnBoard,
    /// Held, carried and released over its bin.
    Sorted,
    /// Not picked, and why.
    Skipped,
    /// Every grasp closed on nothing.
    Missed,
    /// Not seen in the last photo (moved off the board, or taken away).
    Gone,
}

/// Time spent on one attempt at an object (s; planning in ms).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PickTiming {
    pub plan_ms: f64,
    pub motion_s: f64,
    pub gripper_s: f64,
    pub total_s: f64,
    pub pitch_deg: f64,
    pub held: bool,
    /// The gripper's current once closed (mA).
    pub gripper_ma: f64,
}

/// One object as the controller saw it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ObjectRecord {
    pub id: usize,
    pub color: String,
    pub kind: Kind,
    pub bin: String,
    /// Where it was last seen (robot frame, mm).
    pub robot_mm: [f64; 3],
    pub outcome: Outcome,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub attempts: Vec<PickTiming>,
    /// The passes it was first and last seen in.
    pub first_seen: usize,
    pub last_seen: usize,
    /// The neighbour (robot frame, mm) that was in the way of a finger, while skipped for it.
    #[serde(skip)]
    pub blocked_by: Option<[f64; 3]>,
    /// For an object that is not a ball: its width across the gripper's closing direction where it was last seen.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub width_across_mm: Option<f64>,
}

/// One photograph and the colour picked after it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PassRecord {
    pub pass: usize,
    /// Since the start of the run.
    pub t_s: f64,
    pub photo_ms: f64,
    pub detect_ms: f64,
    pub detected: usize,
    /// The colour picked in this pass (none if nothing could be).
    pub color: Option<String>,
    /// The objects tried in this pass (sorted, missed or skipped: see each object).
    pub attempted: Vec<usize>,
    /// How the photo's colours were brought to the registration's light (None: the board was not measured).
    pub white_balance: Option<WhiteBalance>,
}

/// How the run ended.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    /// The board showed nothing to pick for `cell.empty_photos` photos.
    #[default]
    Done,
    /// Ctrl-C: the arm holds where it was.
    Interrupted,
    /// A failure stopped it (the message).
    Failed(String),
}

/// The run report (`sorter run --json`; docs/architecture.md): passes, objects and their outcomes, timings.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RunReport {
    pub status: RunStatus,
    pub passes: Vec<PassRecord>,
    pub objects: Vec<ObjectRecord>,
    pub elapsed_s: f64,
    /// When the last object was dropped in its bin (s from the start).
    pub last_sorted_s: f64,
    /// Objects sorted per minute, from the start to the last drop (the empty photos that end a run not counted).
    pub sorted_per_min: f64,
    /// Reads the bus had to ask again (lost or corrupted replies).
    pub bus_retries: u64,
    /// Where the time of the run went (s).
    pub time_s: TimeBreakdown,
    /// Every time the cell followed a moving object.
    pub follows: Vec<FollowRecord>,
}

/// One stretch of following a moving object, as the controller saw it.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct FollowRecord {
    /// The object followed.
    pub object: usize,
    pub color: String,
    /// From the run's start: following began (the hand above the object) and ended (s).
    pub started_s: f64,
    pub ended_s: f64,
    /// Why it ended: "still" (then picked), "lost", "timeout", or why a goal was refused.
    pub ended: String,
    /// Where the controller believed the object to be when following began (robot frame, mm).
    pub start_mm: [f64; 3],
    /// Control cycles, and the horizontal distance (mm) between the hand and where the controller believed the
    /// object to be (the simulator's report has the true one).
    pub cycles: usize,
    pub mean_error_mm: f64,
    pub max_error_mm: f64,
    /// From a photo being taken to the first setpoint computed from it (ms).
    pub latency_ms_mean: f64,
    pub latency_ms_max: f64,
    /// Photos used while following, per second.
    pub photo_rate_hz: f64,
}

/// Where a run's time went (s).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct TimeBreakdown {
    pub motion: f64,
    pub gripper: f64,
    pub photos: f64,
    pub planning: f64,
    pub parking: f64,
    pub waiting: f64,
}
impl RunStatus {
    /// How a run with this result ended: an interruption anywhere in the error's chain is Ctrl-C.
    fn of(result: &Result<()>) -> RunStatus {
        match result {
            Ok(()) => RunStatus::Done,
            Err(e) if e.chain().any(|c| matches!(c.downcast_ref::<ArmError>(), Some(ArmError::Interrupted))) => {
                RunStatus::Interrupted
            }
            Err(e) => RunStatus::Failed(format!("{e:#}")),
        }
    }
}

impl RunReport {
    /// Closes the report of a run begun at `start` that ended with `result`: how it ended, the objects the last
    /// photo did not show gone, the elapsed time, the bus's retries and the sorting rate.
    pub(super) fn finish(&mut self, result: &Result<()>, start: Instant, bus_retries: u64) {
        self.status = RunStatus::of(result);
        let last_pass = self.passes.len();
        for o in self.objects.iter_mut().filter(|o| o.outcome == Outcome::OnBoard && o.last_seen < last_pass) {
            (o.outcome, o.reason) = (Outcome::Gone, Some(format!("last seen in pass {}", o.last_seen)));
        }
        self.elapsed_s = start.elapsed().as_secs_f64();
        self.bus_retries = bus_retries;
        let sorted = self.objects.iter().filter(|o| o.outcome == Outcome::Sorted).count();
        let t = self.last_sorted_s;
        self.sorted_per_min = if t > 0.0 { sorted as f64 * 60.0 / t } else { 0.0 };
    }
}
