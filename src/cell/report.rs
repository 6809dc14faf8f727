//! The run report: what the cell did as the controller saw it (passes, objects and their outcomes, follows, where
//! the time went), and how the run ended.

use crate::arm::{ArmError, CycleTiming};
use crate::priority::Standing;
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
    /// Held, carried and let go over its own colour's bin, and gone from its place in the photo after.
    Sorted,
    /// Not picked, and why.
    Skipped,
    /// Every grasp closed on nothing.
    Missed,
    /// Not seen in the last photo (moved off the board, or taken away).
    Gone,
    /// Held and let go over its bin, but not confirmed: the fingers stopped on something of another width than
    /// its own, the photo after showed something else where it was, or no photo came after (the reason says which).
    Dropped,
    /// In the gripper when the run stopped.
    Held,
    /// Left the board in the gripper along with the object the cell went for (within the fingers' span in the photo
    /// before, not seen in the photo after), so it was let go over that object's bin (`dropped_in`).
    Carried,
}

impl Outcome {
    /// Whether an object with this outcome is on the board as far as the cell knows (seen, not taken away).
    pub fn on_board(&self) -> bool {
        matches!(self, Outcome::OnBoard | Outcome::Skipped | Outcome::Missed)
    }

    /// Whether an object with this outcome left the board in the gripper.
    pub fn left_in_gripper(&self) -> bool {
        matches!(self, Outcome::Sorted | Outcome::Dropped | Outcome::Held | Outcome::Carried)
    }
}

/// Time spent on one attempt at an object (s; planning in ms).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PickTiming {
    pub plan_ms: f64,
    pub motion_s: f64,
    pub gripper_s: f64,
    pub total_s: f64,
    pub pitch_deg: f64,
    /// The fingers' opening the grasp went down with (mm, by the gripper's table), and how far its grasp point was
    /// from the object's centre along the arm's reach (mm, outwards positive): wider than the object plus the grasp
    /// clearance, or off its centre, only where that kept the fingers off a neighbour.
    pub opening_mm: f64,
    pub shift_mm: f64,
    pub held: bool,
    /// The gripper's current once closed (mA).
    pub gripper_ma: f64,
    /// When held: the fingers' opening where they stopped on what they hold (mm, by the gripper's table).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub held_mm: Option<f64>,
    /// Where the objects the grasp was planned around were (x, y in the robot frame, mm): those of the pass's photo
    /// and of the newest, each place once.
    pub neighbours_mm: Vec<[f64; 2]>,
    /// When the gripper began to close on the object, the arm at the grasp (from then on the object may move).
    #[serde(skip)]
    pub closing: Option<Instant>,
    /// When the gripper was told to open over the bin, if it got that far holding the object.
    #[serde(skip)]
    pub released: Option<Instant>,
    /// When the fingers, told to open over the bin, were half open: the object surely let go.
    #[serde(skip)]
    pub let_go: Option<Instant>,
}

/// One object as the controller saw it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ObjectRecord {
    pub id: usize,
    pub color: String,
    pub kind: Kind,
    pub bin: String,
    /// Where it was last seen (robot frame, mm); for a ball picked right after a push, before a photo saw it again,
    /// where the push was planned to leave it.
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
    /// The bin it was let go over (sorted, dropped or carried).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dropped_in: Option<String>,
}

/// A region of a configured colour that one photo showed and the detector could not take for objects (touching
/// balls of several colours, a piece too small or too large for an object), and why.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RegionRecord {
    pub pixel: [f64; 2],
    /// Its centroid on the table at a ball's centre height (robot frame, mm), and how far it reaches from there.
    pub robot_mm: Option<[f64; 3]>,
    pub reach_mm: Option<f64>,
    pub reason: String,
}

/// What the photo after a drop made of it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// No photo since (only while the run goes on: at the end such a drop is `Unconfirmed`).
    Pending,
    /// The object's place is clear: it is sorted.
    Confirmed,
    /// The object is still where it was: something else was carried and let go over the bin.
    StillOnBoard,
    /// The fingers held something of another width than the object, something else is where the object was, or no
    /// photo came after: what was carried is not known.
    Unconfirmed,
}

/// One time the gripper let go over a bin of something it had confirmed held.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DropRecord {
    /// The object the cell went for, and the bin of its colour it was let go over.
    pub object: usize,
    pub bin: String,
    /// When the gripper opened over the bin (s from the run's start).
    pub t_s: f64,
    /// Where the object was picked (robot frame, mm).
    pub picked_at_mm: [f64; 3],
    pub verdict: Verdict,
    /// Why the drop is not confirmed (what the fingers held, or what the photo after showed), when it is not.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Objects that left the board with it: within the fingers' span in the photo before, not seen after.
    pub carried: Vec<usize>,
    /// The objects within the fingers' span in the photo before.
    #[serde(skip)]
    pub beside: Vec<usize>,
    /// Why what the fingers held was not the object, if they stopped on something of another width than its own.
    #[serde(skip)]
    pub held_other: Option<String>,
}

/// What the last photo showed on the board: the objects left there, and the regions not taken for objects.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Left {
    pub objects: Vec<usize>,
    pub regions: Vec<RegionRecord>,
}

impl Left {
    /// Whether the last photo showed nothing of a configured colour on the board.
    pub fn is_empty(&self) -> bool {
        self.objects.is_empty() && self.regions.is_empty()
    }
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
    /// The objects tried in this pass (see each object's outcome).
    pub attempted: Vec<usize>,
    /// The regions of a configured colour its photo showed that are not objects (specks left out).
    pub rejected: Vec<RegionRecord>,
    /// How the photo's colours were brought to the registration's light (None: the board was not measured).
    pub white_balance: Option<WhiteBalance>,
}

/// How the run ended.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    /// The board is clear: the last photo showed nothing of a configured colour on it.
    #[default]
    Done,
    /// Nothing more could be picked, but the last photo still showed objects or regions of a configured colour on
    /// the board (each in `left`, with its outcome and reason).
    NotCleared,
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
    /// Where the arm was for the photos that began the passes.
    pub pass_photos: PhotoPlaces,
    /// Every time the cell followed a moving object.
    pub follows: Vec<FollowRecord>,
    /// Every time the gripper let go of something held over a bin, and what the photo after made of it.
    pub drops: Vec<DropRecord>,
    /// Every push that separated objects blocking each other's fingers.
    pub pushes: Vec<PushRecord>,
    /// What the last photo showed on the board (none if no photo was taken).
    pub left: Option<Left>,
    /// How late the control cycles started against their schedule.
    pub control: ControlTiming,
}

/// How late the control cycles of a run started against their schedule (ms, to 0.1 ms): the jitter of the loop;
/// the cycles later than a quarter of the Bus Watchdog window (a cycle that late has spent a quarter of the time
/// before the servos stop); and where the loop's thread stood while it streamed ("real-time (FIFO 10)", or a nice
/// value where none was permitted).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ControlTiming {
    pub cycles: u64,
    pub late_p50_ms: f64,
    pub late_p99_ms: f64,
    pub late_max_ms: f64,
    pub alarm_ms: f64,
    pub late_over_alarm: u64,
    pub priority: Option<String>,
}

impl ControlTiming {
    /// The figures of an arm's cycle timing, and where its loop stood.
    pub fn of(t: &CycleTiming, standing: Option<Standing>) -> ControlTiming {
        ControlTiming {
            cycles: t.cycles(),
            late_p50_ms: t.quantile_ms(0.5),
            late_p99_ms: t.quantile_ms(0.99),
            late_max_ms: t.max_ms(),
            alarm_ms: t.alarm().as_secs_f64() * 1e3,
            late_over_alarm: t.over_alarm(),
            priority: standing.map(|s| s.to_string()),
        }
    }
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
    /// Control cycles, and the horizontal distance (mm) between the hand (its goal) when each photo was taken and
    /// where that photo showed the object (the simulator's report has the true one).
    pub cycles: usize,
    pub mean_error_mm: f64,
    pub max_error_mm: f64,
    /// From a photo being taken to the first setpoint computed from it (ms).
    pub latency_ms_mean: f64,
    pub latency_ms_max: f64,
    /// Photos used while following, per second.
    pub photo_rate_hz: f64,
}

/// A push of an object with the closed gripper, to free it (and what blocked it) for the fingers: from where, to where
/// it was planned to go, and where the photo after saw it (None if that photo did not show it, or none came).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PushRecord {
    pub object: usize,
    /// The object it was pushed away from (whose fingers it blocked, or which blocked its).
    pub blocked: Vec<usize>,
    /// Robot frame (mm).
    pub from_mm: [f64; 3],
    pub to_mm: [f64; 3],
    /// The pass whose photo came next, and where it showed the object.
    pub seen_in_pass: Option<usize>,
    pub seen_mm: Option<[f64; 3]>,
    /// From the run's start (s), and how long it took (s).
    pub t_s: f64,
    pub duration_s: f64,
}

/// Where the arm was for the photos that began the passes: parked first (some part of it was in the camera's view of
/// the board), or left where it was (out of the view, over a bin for instance).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PhotoPlaces {
    pub parked: u32,
    pub in_place: u32,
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
    /// Pushing objects apart (all of it: moving to the push, the push, the lift).
    pub pushing: f64,
}
impl RunStatus {
    /// How a run with this result ended, with `left` what its last photo showed on the board: an interruption
    /// anywhere in the error's chain is Ctrl-C; a run that ended by itself is done only if the board is clear.
    fn of(result: &Result<()>, left: Option<&Left>) -> RunStatus {
        match result {
            Ok(()) if left.is_some_and(Left::is_empty) => RunStatus::Done,
            Ok(()) => RunStatus::NotCleared,
            Err(e) if e.chain().any(|c| matches!(c.downcast_ref::<ArmError>(), Some(ArmError::Interrupted))) => {
                RunStatus::Interrupted
            }
            Err(e) => RunStatus::Failed(format!("{e:#}")),
        }
    }
}

impl RunReport {
    /// The report of a run that failed before it began (nothing moved, nothing photographed).
    pub fn failed(error: &anyhow::Error) -> RunReport {
        RunReport { status: RunStatus::Failed(format!("{error:#}")), ..RunReport::default() }
    }

    /// Closes the report of a run begun at `start` that ended with `result`: drops no photo came after are not
    /// confirmed, the objects the last photo did not show are gone, what it did show is left; how the run ended, the
    /// elapsed time, the bus's retries and the sorting rate (to the last confirmed drop).
    pub(super) fn finish(&mut self, result: &Result<()>, start: Instant, bus_retries: u64) {
        for d in self.drops.iter_mut().filter(|d| d.verdict == Verdict::Pending) {
            d.verdict = Verdict::Unconfirmed;
            d.reason = Some("no photo after the drop".into());
            let o = &mut self.objects[d.object];
            o.reason = Some(format!("let go over bin {}, but no photo after the drop confirmed it", d.bin));
        }
        let last_pass = self.passes.len();
        let regions = self.passes.last().map(|p| p.rejected.clone()).unwrap_or_default();
        // An object the last photo did not show but whose place lies inside a region of it is still there, merged
        // into the region (touching others); only one whose place is clear is gone.
        let within = |o: &ObjectRecord| {
            regions.iter().find(|r| {
                r.robot_mm
                    .zip(r.reach_mm)
                    .is_some_and(|(c, reach)| (c[0] - o.robot_mm[0]).hypot(c[1] - o.robot_mm[1]) <= reach)
            })
        };
        for o in self.objects.iter_mut().filter(|o| o.outcome.on_board() && o.last_seen < last_pass) {
            match within(o) {
                Some(r) => {
                    o.reason = Some(format!(
                        "last seen in pass {}, now inside a region not taken for objects ({})",
                        o.last_seen, r.reason
                    ))
                }
                None if o.outcome == Outcome::OnBoard => {
                    (o.outcome, o.reason) = (Outcome::Gone, Some(format!("last seen in pass {}", o.last_seen)))
                }
                None => {}
            }
        }
        self.left = self.passes.last().map(|_| Left {
            objects: self
                .objects
                .iter()
                .filter(|o| o.outcome.on_board() && (o.last_seen == last_pass || within(o).is_some()))
                .map(|o| o.id)
                .collect(),
            regions: regions.clone(),
        });
        self.status = RunStatus::of(result, self.left.as_ref());
        self.elapsed_s = start.elapsed().as_secs_f64();
        self.bus_retries = bus_retries;
        let confirmed = self.drops.iter().filter(|d| d.verdict == Verdict::Confirmed);
        self.last_sorted_s = confirmed.map(|d| d.t_s).fold(0.0, f64::max);
        let sorted = self.objects.iter().filter(|o| o.outcome == Outcome::Sorted).count();
        let t = self.last_sorted_s;
        self.sorted_per_min = if t > 0.0 { sorted as f64 * 60.0 / t } else { 0.0 };
    }
}
