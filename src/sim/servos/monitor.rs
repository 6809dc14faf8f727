//! The independent safety monitor: every accepted goal checked against joint limits, streamed speed and Profile
//! Velocity, plus the owner's checks over all joints' goals.

use std::collections::VecDeque;
use std::time::Duration;

use crate::dynamixel::control_table as ct;

/// One joint's allowed raw range for the monitor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JointLimit {
    /// Servo ID.
    pub id: u8,
    /// Lowest allowed goal, counts.
    pub min: i32,
    /// Highest allowed goal, counts.
    pub max: i32,
}

/// An extra check over the latest goal of every joint, in the order of
/// [`MonitorConfig::joints`]; returns a description when the goals are unsafe.
pub type GoalCheck = Box<dyn FnMut(&[(u8, i32)]) -> Option<String> + Send>;

/// What the monitor enforces.
///
/// Rules: a Goal Position outside its joint's `[min, max]` is a violation; while streaming (goals
/// for one joint less than `streaming_window` apart) each goal and the one at least
/// `speed_window` before it imply the speed `|delta| / (dt + timing_slack)` (one count of
/// quantisation is forgiven), and a speed above `max_speed_rad_s * (1 + tolerance)` is a
/// violation. The window spans a few control periods because a pseudo-terminal sometimes delivers a
/// goal late, right before the next one: two goals 0.1 ms apart say nothing about speed. A goal
/// after a longer pause is a point-to-point move governed by the profile, so only an explicit
/// Profile Velocity above the limit is a violation (0 means the Velocity Limit and is not
/// flagged); the owner's [`GoalCheck`]s run after every packet that changes a joint's goal.
#[derive(Debug, Clone, PartialEq)]
pub struct MonitorConfig {
    /// The joints watched (the gripper is usually not one of them).
    pub joints: Vec<JointLimit>,
    /// Largest allowed joint speed, rad/s.
    pub max_speed_rad_s: f64,
    /// Fraction above the speed limit tolerated (default 0.1).
    pub tolerance: f64,
    /// Goals closer together than this count as streaming (default 100 ms).
    pub streaming_window: Duration,
    /// Time added to each step's interval for delivery jitter (default 2 ms).
    pub timing_slack: Duration,
    /// Speed is measured over at least this long (default 25 ms: two to three control periods).
    pub speed_window: Duration,
}

impl Default for MonitorConfig {
    /// The OpenManipulator-X: joints 11..14 within the ROBOTIS library limits, 4.8 rad/s.
    fn default() -> Self {
        let lim = |id, lo: f64, hi: f64| JointLimit { id, min: ct::rad_to_counts(lo), max: ct::rad_to_counts(hi) };
        MonitorConfig {
            joints: vec![
                lim(11, -std::f64::consts::PI, std::f64::consts::PI),
                lim(12, -2.05, 1.57),
                lim(13, -1.57, 1.53),
                lim(14, -1.8, 2.0),
            ],
            max_speed_rad_s: 4.8,
            tolerance: 0.1,
            streaming_window: Duration::from_millis(100),
            timing_slack: Duration::from_millis(2),
            speed_window: Duration::from_millis(25),
        }
    }
}

/// What a violation was about.
#[derive(Debug, Clone, PartialEq)]
pub enum ViolationKind {
    /// A goal outside the joint's limits.
    OutOfLimits {
        /// The goal, counts.
        goal: i32,
        /// The joint's lower limit.
        min: i32,
        /// The joint's upper limit.
        max: i32,
    },
    /// A streamed goal step faster than allowed.
    Speed {
        /// The implied speed.
        rad_s: f64,
    },
    /// A Profile Velocity above the speed limit.
    ProfileVelocity {
        /// The profile velocity.
        rad_s: f64,
    },
    /// An owner's check failed.
    Check,
}

/// One recorded violation.
#[derive(Debug, Clone, PartialEq)]
pub struct Violation {
    /// Bus time, seconds.
    pub time_s: f64,
    /// The servo, when one is to blame.
    pub id: Option<u8>,
    /// What kind.
    pub kind: ViolationKind,
    /// A sentence for people.
    pub text: String,
}

/// One logged Goal Position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoalSample {
    /// Bus time, seconds.
    pub time_s: f64,
    /// The goal, counts.
    pub goal: i32,
}

/// The independent safety monitor (see [`MonitorConfig`] for its rules).
pub struct Monitor {
    config: MonitorConfig,
    pub(super) checks: Vec<GoalCheck>,
    /// Per joint, its goals of the last `speed_window` and the one before (newest last).
    recent: Vec<VecDeque<GoalSample>>,
    pub(super) violations: Vec<Violation>,
}

impl Monitor {
    pub(super) fn new(config: MonitorConfig) -> Self {
        let recent = vec![VecDeque::new(); config.joints.len()];
        Monitor { config, checks: Vec::new(), recent, violations: Vec::new() }
    }

    fn record(&mut self, time_s: f64, id: Option<u8>, kind: ViolationKind, text: String) {
        self.violations.push(Violation { time_s, id, kind, text });
    }

    /// Looks at one accepted goal; returns whether it was a watched joint's.
    pub(super) fn goal(&mut self, time_s: f64, id: u8, goal: i32) -> bool {
        let Some(j) = self.config.joints.iter().position(|l| l.id == id) else {
            return false;
        };
        let JointLimit { min, max, .. } = self.config.joints[j];
        if !(min..=max).contains(&goal) {
            let text = format!("servo {id}: goal {goal} outside its limits [{min}, {max}]");
            self.record(time_s, Some(id), ViolationKind::OutOfLimits { goal, min, max }, text);
        }
        let recent = &mut self.recent[j];
        if recent.back().is_some_and(|last| time_s - last.time_s >= self.config.streaming_window.as_secs_f64()) {
            // A pause: the next goal is a point-to-point move, not a streamed step.
            recent.clear();
        }
        let window = self.config.speed_window.as_secs_f64();
        // The newest goal at least a window old, or failing that the oldest one kept.
        let base = recent.iter().rev().find(|g| time_s - g.time_s >= window).or(recent.front()).copied();
        if let Some(prev) = base {
            let dt = time_s - prev.time_s;
            let counts = (f64::from(goal - prev.goal).abs() - 1.0).max(0.0);
            let rad_s =
                counts * std::f64::consts::TAU / ct::COUNTS_PER_REV / (dt + self.config.timing_slack.as_secs_f64());
            let limit = self.config.max_speed_rad_s;
            if rad_s > limit * (1.0 + self.config.tolerance) {
                let text = format!(
                    "servo {id}: goal went {} -> {goal} in {:.1} ms, {rad_s:.2} rad/s > {limit} rad/s",
                    prev.goal,
                    dt * 1e3
                );
                self.violations.push(Violation { time_s, id: Some(id), kind: ViolationKind::Speed { rad_s }, text });
            }
        }
        recent.push_back(GoalSample { time_s, goal });
        while recent.len() > 2 && time_s - recent[1].time_s >= window {
            recent.pop_front();
        }
        true
    }

    pub(super) fn profile_velocity(&mut self, time_s: f64, id: u8, units: i64) {
        let rad_s = ct::velocity_to_rad_s(units as i32);
        let limit = self.config.max_speed_rad_s;
        if self.config.joints.iter().any(|l| l.id == id) && rad_s > limit * (1.0 + self.config.tolerance) {
            let text = format!("servo {id}: profile velocity {units} = {rad_s:.2} rad/s > {limit} rad/s");
            self.record(time_s, Some(id), ViolationKind::ProfileVelocity { rad_s }, text);
        }
    }

    pub(super) fn run_checks(&mut self, time_s: f64) {
        let Some(goals) = self
            .config
            .joints
            .iter()
            .zip(&self.recent)
            .map(|(l, s)| s.back().map(|s| (l.id, s.goal)))
            .collect::<Option<Vec<_>>>()
        else {
            return;
        };
        let texts: Vec<String> = self.checks.iter_mut().filter_map(|c| c(&goals)).collect();
        for text in texts {
            self.record(time_s, None, ViolationKind::Check, text);
        }
    }
}
