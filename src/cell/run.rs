//! The sorting loop: park out of the camera's way, photograph, detect; then for one colour, pick and drop every ball
//! of it that can be picked, and photograph again (so objects added meanwhile are found); until the board has shown
//! nothing to pick for a few photos. Every pick is planned in full before the arm moves; a grasp is confirmed from
//! the gripper's own position; Ctrl-C, a servo alert or a lost reply stop the arm where it is, and the report is
//! kept either way.

use super::feed::Feed;
use super::plan::{nearest, PickPlan, Planner, Skip};
use super::track::{find_mover, Follower, Mover, Track};
use crate::arm::{Arm, ArmError};
use crate::camera::FrameSource;
use crate::config::Config;
use crate::dynamixel::Transport;
use crate::kinematics::Joints;
use crate::vision::annotate::annotate;
use crate::vision::detect::{Detection, Detector, Kind};
use crate::vision::storage::write_png;
use crate::vision::white_balance::WhiteBalance;
use anyhow::Result;
use nalgebra::{Point3, Vector3};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How a run is run.
#[derive(Clone, Debug, Default)]
pub struct Options {
    /// Keep photographing an empty board instead of stopping.
    pub watch: bool,
    /// Keep every photo with its detections drawn, in this folder.
    pub annotate: Option<PathBuf>,
}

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
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// The board showed nothing to pick for `cell.empty_photos` photos.
    Done,
    /// Ctrl-C: the arm holds where it was.
    Interrupted,
    /// A failure stopped it (the message).
    Failed(String),
}

/// The run report (design.md): passes, objects and their outcomes, timings.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunReport {
    pub status: Status,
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

/// A detection seen again within this distance (mm) of a known object of its colour is that object.
const SAME_OBJECT_MM: f64 = 15.0;
/// An object not where it was, and a new one of its colour within this distance (mm): it moved there.
const MOVED_MM: f64 = 250.0;
/// Photos per second while nothing is followed (enough to notice a mover; rendering and detection share the cores
/// with the control loop).
const IDLE_FPS: f64 = 6.0;
/// While following: a sighting farther than this from where the object was expected is another object (mm); with
/// no sighting for `LOST_S` the object is lost; within `STILL_MM` it counts as not moving.
const MATCH_MM: f64 = 40.0;
const LOST_S: f64 = 1.5;
/// Closed on an object, the gripper pushes with at least this share of its current limit.
const HOLDING_CURRENT: f64 = 0.3;
/// Below this height (mm) the hand may hold or have just let go of an object.
const HAND_LOW_MM: f64 = 120.0;
const STILL_MM: f64 = 2.0;

/// The sorting loop over an arm and a camera.
pub struct Cell<'a, T: Transport> {
    pub arm: &'a mut Arm<T>,
    pub detector: &'a Detector,
    pub config: &'a Config,
    pub stop: &'a AtomicBool,
    /// One line per pick and per pass, for stderr.
    pub log: &'a mut dyn FnMut(&str),
}

impl<T: Transport> Cell<'_, T> {
    /// Runs the cell with `camera` photographing beside it until done, interrupted or failed; the report either
    /// way, and the failure if there was one.
    pub fn run(&mut self, camera: &mut (dyn FrameSource + Send), options: &Options) -> (RunReport, Result<()>) {
        let start = Instant::now();
        let mut report = RunReport {
            status: Status::Done,
            passes: Vec::new(),
            objects: Vec::new(),
            elapsed_s: 0.0,
            last_sorted_s: 0.0,
            sorted_per_min: 0.0,
            bus_retries: 0,
            time_s: TimeBreakdown::default(),
            follows: Vec::new(),
        };
        let feed = Feed::new(IDLE_FPS.min(self.config.tracking.max_fps), start);
        let detector = self.detector;
        // The servos set up before the camera thread starts taking the cores' time.
        let ready = self.prepare();
        let result = ready.and_then(|()| {
            std::thread::scope(|s| {
                let camera_thread = std::thread::Builder::new()
                    .name("camera".into())
                    .spawn_scoped(s, || feed.run(camera, detector))
                    .map_err(anyhow::Error::from);
                let result = camera_thread.and_then(|_| self.sort(options, start, &feed, &mut report));
                feed.finish();
                result
            })
        });
        report.status = match &result {
            Ok(()) => Status::Done,
            Err(e) if e.chain().any(|c| matches!(c.downcast_ref::<ArmError>(), Some(ArmError::Interrupted))) => {
                Status::Interrupted
            }
            Err(e) => Status::Failed(format!("{e:#}")),
        };
        let last_pass = report.passes.len();
        for o in report.objects.iter_mut().filter(|o| o.outcome == Outcome::OnBoard && o.last_seen < last_pass) {
            (o.outcome, o.reason) = (Outcome::Gone, Some(format!("last seen in pass {}", o.last_seen)));
        }
        report.elapsed_s = start.elapsed().as_secs_f64();
        report.bus_retries = self.arm.client_mut().stats().retries;
        let sorted = report.objects.iter().filter(|o| o.outcome == Outcome::Sorted).count();
        let t = report.last_sorted_s;
        report.sorted_per_min = if t > 0.0 { sorted as f64 * 60.0 / t } else { 0.0 };
        (report, result)
    }

    fn sort(&mut self, options: &Options, start: Instant, feed: &Feed, report: &mut RunReport) -> Result<()> {
        let planner = Planner::new(self.config);
        let mut empty = 0;
        let mut turn = 0;
        // What the last photo said about the light, said again only when it changes.
        let mut light_warnings = Vec::new();
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return Err(ArmError::Interrupted.into());
            }
            let t = Instant::now();
            self.go(&planner, planner.park())?;
            report.time_s.parking += t.elapsed().as_secs_f64();
            let pass = report.passes.len() + 1;
            let t = Instant::now();
            let Some(shot) = feed.after(t, self.stop)? else { return Err(ArmError::Interrupted.into()) };
            report.time_s.photos += t.elapsed().as_secs_f64();
            let (photo_ms, detect_ms, frame) = (shot.capture_ms, shot.detect_ms, &shot.frame);
            if let Some(dir) = &options.annotate {
                write_png(
                    &dir.join(format!("pass_{pass:03}.png")),
                    &annotate(&shot.photo, frame, self.detector.colors())?,
                )?;
            }
            let seen = self.update(report, &frame.detections, pass);
            let mut record = PassRecord {
                pass,
                t_s: start.elapsed().as_secs_f64(),
                photo_ms,
                detect_ms,
                detected: frame.detections.len(),
                color: None,
                attempted: Vec::new(),
                white_balance: frame.white_balance.clone(),
            };
            let warnings = frame.white_balance.as_ref().map(|wb| wb.warnings.clone()).unwrap_or_default();
            if warnings != light_warnings {
                for w in &warnings {
                    (self.log)(&format!("pass {pass}: warning: {w}"));
                }
                light_warnings = warnings;
            }
            // The next colour in the config's order that has something to pick.
            let colors = &self.config.colors;
            let pickable = |o: &ObjectRecord| o.outcome == Outcome::OnBoard && seen.contains(&o.id);
            let chosen = (0..colors.len())
                .map(|k| (turn + k) % colors.len())
                .find(|&k| report.objects.iter().any(|o| pickable(o) && o.color == colors[k].name));
            let Some(k) = chosen else {
                report.passes.push(record);
                if self.follow_movers(&planner, feed, start, report)? {
                    empty = 0;
                    continue;
                }
                empty += 1;
                if empty >= self.config.cell.empty_photos && !options.watch {
                    (self.log)(&format!("pass {pass}: nothing to pick; done"));
                    return Ok(());
                }
                (self.log)(&format!("pass {pass}: nothing to pick; looking again"));
                let t = Instant::now();
                self.wait(Duration::from_secs_f64(self.config.cell.empty_wait_s))?;
                report.time_s.waiting += t.elapsed().as_secs_f64();
                continue;
            };
            turn = k + 1;
            let color = colors[k].name.clone();
            record.color = Some(color.clone());
            let mut todo: Vec<usize> =
                report.objects.iter().filter(|o| pickable(o) && o.color == color).map(|o| o.id).collect();
            (self.log)(&format!(
                "pass {pass}: {} object(s) seen, picking {} {color}",
                frame.detections.len(),
                todo.len()
            ));
            let mut moved = false;
            while !todo.is_empty() {
                if self.follow_movers(&planner, feed, start, report)? {
                    // Whatever else moved meanwhile is looked at again after the next photo.
                    moved = true;
                    break;
                }
                let here = planner.grasp_point(&self.arm.read_state()?.joints);
                let places: Vec<(usize, Point3<f64>)> =
                    todo.iter().map(|&id| (id, Point3::from(report.objects[id].robot_mm))).collect();
                let Some(i) = nearest(&here, &places) else { break };
                let id = todo.swap_remove(i);
                // Everything else of this photo is on the board, but what was sorted since.
                let others: Vec<(Point3<f64>, f64)> = seen
                    .iter()
                    .map(|&n| &report.objects[n])
                    .filter(|o| o.id != id && o.outcome != Outcome::Sorted)
                    .map(|o| (Point3::from(o.robot_mm), planner.half_width_mm(o.kind)))
                    .collect();
                let tries = report.objects[id].attempts.len();
                self.pick(&planner, &mut report.objects[id], &others, &mut report.time_s)?;
                moved |= report.objects[id].attempts.len() > tries;
                if report.objects[id].outcome == Outcome::Sorted {
                    report.last_sorted_s = start.elapsed().as_secs_f64();
                }
                record.attempted.push(id);
            }
            if moved {
                empty = 0;
            } else {
                // Everything there was skipped: as good as an empty board until something changes.
                empty += 1;
                if empty >= self.config.cell.empty_photos && !options.watch {
                    report.passes.push(record);
                    (self.log)(&format!("pass {pass}: nothing that can be picked; done"));
                    return Ok(());
                }
                let t = Instant::now();
                self.wait(Duration::from_secs_f64(self.config.cell.empty_wait_s))?;
                report.time_s.waiting += t.elapsed().as_secs_f64();
            }
            report.passes.push(record);
        }
    }

    /// Follows, then picks, an object the feed has seen moving; whether there was one.
    fn follow_movers(
        &mut self,
        planner: &Planner,
        feed: &Feed,
        start: Instant,
        report: &mut RunReport,
    ) -> Result<bool> {
        let hand = planner.grasp_point(&self.arm.read_state()?.joints);
        let tc = &self.config.tracking;
        // A ball in (or just let go of by) a low hand moves with it; a parked hand holds nothing.
        let exclude = if hand.z < HAND_LOW_MM { MATCH_MM } else { 0.0 };
        let Some(mover) = find_mover(&feed.sightings(), tc.min_speed_mm_s, &hand, exclude) else { return Ok(false) };
        let Some((_, seen)) = mover.track.latest() else { return Ok(false) };
        // The object as known from the photos so far: the nearest of its colour still on the board, or a new one.
        let known = report
            .objects
            .iter()
            .filter(|o| o.color == mover.color && o.outcome != Outcome::Sorted)
            .map(|o| (o.id, (Point3::from(o.robot_mm) - seen).xy().norm()))
            .filter(|(_, d)| *d < 150.0)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(id, _)| id);
        let id = known.unwrap_or(report.objects.len());
        if known.is_none() {
            let record = self.new_object(id, &mover.color, mover.kind, seen, report.passes.len());
            report.objects.push(record);
        }
        let v = mover.track.velocity().xy().norm();
        (self.log)(&format!(
            "  {} {} moving at {v:.0} mm/s at ({:.1}, {:.1}) mm: following it",
            mover.color, mover.kind, seen.x, seen.y
        ));
        feed.set_fps(tc.max_fps);
        let followed = self.follow(planner, feed, start, id, mover);
        feed.set_fps(IDLE_FPS.min(tc.max_fps));
        let (record, last) = followed?;
        (self.log)(&format!(
            "  followed for {:.1} s ({}): hand {:.1} mm (mean) from where the object was seen, photo to setpoint \
             {:.0} ms, {:.1} photos/s",
            record.ended_s - record.started_s,
            record.ended,
            record.mean_error_mm,
            record.latency_ms_mean,
            record.photo_rate_hz
        ));
        let still = record.ended == "still";
        let unreachable = record.cycles == 0;
        let reason = format!("followed, then {}", record.ended);
        report.follows.push(record);
        let object = &mut report.objects[id];
        object.robot_mm = [last.x, last.y, last.z];
        object.outcome = Outcome::OnBoard;
        if unreachable {
            // Nothing moved: the cell goes on as if it had not seen it move (and may try again later).
            (object.outcome, object.reason) = (Outcome::Skipped, Some(reason));
            return Ok(false);
        }
        if still {
            let others: Vec<(Point3<f64>, f64)> = feed
                .latest()?
                .map(|shot| {
                    shot.frame
                        .detections
                        .iter()
                        .filter_map(|d| d.robot_mm.map(|p| (p, planner.half_width_mm(d.kind))))
                        .filter(|(p, _)| (p - last).xy().norm() > SAME_OBJECT_MM)
                        .collect()
                })
                .unwrap_or_default();
            self.pick(planner, &mut report.objects[id], &others, &mut report.time_s)?;
            if report.objects[id].outcome == Outcome::Sorted {
                report.last_sorted_s = start.elapsed().as_secs_f64();
            }
        }
        Ok(true)
    }

    /// Moves the hand above a moving object and keeps it there, at the configured height, with velocity-level
    /// control from each new photo, until the object has been still for `tracking.still_s` (or is lost, or the
    /// time is up); then slows to rest. The record of it, and where the object was last seen.
    fn follow(
        &mut self,
        planner: &Planner,
        feed: &Feed,
        start: Instant,
        id: usize,
        mover: Mover,
    ) -> Result<(FollowRecord, Point3<f64>)> {
        let tc = self.config.tracking.clone();
        let kin = self.config.kinematics();
        let mut track = mover.track;
        let mut record = FollowRecord { object: id, color: mover.color.clone(), ..FollowRecord::default() };
        let seen = |track: &Track| track.latest().map_or_else(Point3::origin, |(_, p)| p);
        // Above where it will be once the hand gets there, with a planned, checked move: planned once for where it
        // is now, then again for where it will be after that move's duration.
        let here = self.arm.read_state()?.joints;
        let plan_to = |lead_s: f64| -> Result<Vec<crate::trajectory::Setpoint>, String> {
            let (t_seen, p) = track.latest().unwrap_or((0.0, Point3::origin()));
            let ahead = p + track.velocity() * (feed.seconds(Instant::now()) + lead_s - t_seen);
            let above = crate::kinematics::Pose::new(ahead.x, ahead.y, ahead.z + tc.height_mm, 90.0);
            kin.ik(&above, &here).map_err(|e| e.to_string()).and_then(|q| planner.joint_move(here, q))
        };
        let approach = plan_to(0.0).and_then(|first| plan_to(first.last().map_or(0.0, |s| s.t_s)));
        let approach = match approach {
            Ok(setpoints) => setpoints,
            Err(why) => {
                record.ended = format!("unreachable: {why}");
                return Ok((record, seen(&track)));
            }
        };
        self.arm.stream(&approach, self.stop)?;
        // What the photos taken meanwhile showed.
        let (t_known, _) = track.latest().unwrap_or((0.0, Point3::origin()));
        for sighting in feed.sightings().iter().filter(|s| s.t_s > t_known) {
            let expected = track.predict(sighting.t_s).unwrap_or_else(Point3::origin);
            let found = sighting
                .objects
                .iter()
                .filter(|(c, _, _)| *c == mover.color)
                .map(|(_, _, p)| (*p, (p - expected).xy().norm()))
                .filter(|(_, d)| *d < MATCH_MM)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((p, _)) = found {
                track.push(sighting.t_s, p);
            }
        }
        let follower = Follower {
            kin,
            guard: self.config.singularity_guard(),
            limits: self.config.motion_limits(),
            rate_hz: self.config.motion.control_rate_hz,
            gain_per_s: tc.gain_per_s,
            max_speed_mm_s: tc.max_speed_mm_s,
            pitch_deg: 90.0,
        };
        let began = Instant::now();
        record.started_s = (began - start).as_secs_f64();
        let believed = track.predict(feed.seconds(began)).unwrap_or_else(Point3::origin);
        record.start_mm = [believed.x, believed.y, believed.z];
        let mut dq = Joints::default();
        let mut last_photo = feed.latest()?.map_or(0, |s| s.index);
        let (mut errors, mut latencies, mut photos) = (Vec::new(), Vec::new(), 0usize);
        let mut ended: Option<String> = None;
        let mut ended_at: Option<Instant> = None;
        let color = mover.color.clone();
        let mut next = |_: usize, _: f64, last: &Joints| -> Option<Joints> {
            let now = Instant::now();
            let now_s = feed.seconds(now);
            if let Ok(Some(shot)) = feed.latest() {
                if shot.index != last_photo {
                    last_photo = shot.index;
                    photos += 1;
                    let t_shot = feed.seconds(shot.taken);
                    let expected = track.predict(t_shot).unwrap_or_else(Point3::origin);
                    let found = shot
                        .frame
                        .detections
                        .iter()
                        .filter(|d| d.color == color)
                        .filter_map(|d| d.robot_mm)
                        .map(|p| (p, (p - expected).xy().norm()))
                        .filter(|(_, d)| *d < MATCH_MM)
                        .min_by(|a, b| a.1.total_cmp(&b.1));
                    if let Some((p, _)) = found {
                        track.push(t_shot, p);
                        latencies.push((now - shot.taken).as_secs_f64() * 1e3);
                    }
                }
            }
            if ended.is_none() {
                ended_at = Some(now);
                let (t_last, _) = track.latest()?;
                if now_s - t_last > LOST_S {
                    ended = Some("lost".into());
                } else if track.still_for(STILL_MM) >= tc.still_s {
                    ended = Some("still".into());
                } else if began.elapsed().as_secs_f64() > tc.max_follow_s {
                    ended = Some("timeout".into());
                }
            }
            let hand = Point3::from(follower.kin.fk(last).position_mm);
            let (q, next_dq) = if ended.is_some() {
                // Slow to rest within the acceleration limits, then end.
                if dq.0.iter().all(|v| v.abs() < 1e-3) {
                    return None;
                }
                follower.step(last, &dq, &hand, &Vector3::zeros())
            } else {
                let object = track.predict(now_s)?;
                errors.push((hand - object).xy().norm());
                let v = track.velocity();
                follower.step(last, &dq, &(object + Vector3::z() * tc.height_mm), &Vector3::new(v.x, v.y, 0.0))
            };
            dq = next_dq;
            Some(q)
        };
        let result = self.arm.follow(&mut next, self.stop);
        record.ended = match result {
            Ok(_) => ended.unwrap_or_else(|| "lost".into()),
            Err(ArmError::Refused { reason, .. }) => format!("stopped: a goal was refused: {reason}"),
            Err(e) => return Err(e.into()),
        };
        record.ended_s = (ended_at.unwrap_or_else(Instant::now) - start).as_secs_f64();
        record.cycles = errors.len();
        record.mean_error_mm = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
        record.max_error_mm = errors.iter().copied().fold(0.0, f64::max);
        record.latency_ms_mean = latencies.iter().sum::<f64>() / latencies.len().max(1) as f64;
        record.latency_ms_max = latencies.iter().copied().fold(0.0, f64::max);
        record.photo_rate_hz = photos as f64 / began.elapsed().as_secs_f64().max(1e-3);
        Ok((record, seen(&track)))
    }

    /// A newly seen object, on the board.
    fn new_object(&self, id: usize, color: &str, kind: Kind, at: Point3<f64>, pass: usize) -> ObjectRecord {
        ObjectRecord {
            id,
            color: color.to_string(),
            kind,
            bin: self.config.bin_of(color).unwrap_or_default().to_string(),
            robot_mm: [at.x, at.y, at.z],
            outcome: Outcome::OnBoard,
            reason: None,
            attempts: Vec::new(),
            first_seen: pass,
            last_seen: pass,
            blocked_by: None,
            width_across_mm: None,
        }
    }

    /// Configures the servos, holds the joints where they are and turns torque on (so nothing moves), opens the gripper.
    fn prepare(&mut self) -> Result<()> {
        self.arm.configure()?;
        // Goals where the joints are, so that torque coming on moves nothing.
        self.arm.hold()?;
        self.arm.torque(true)?;
        self.gripper(true)?;
        Ok(())
    }

    /// Matches a photo's detections to the objects known so far (same colour, within `SAME_OBJECT_MM`) and adds
    /// the new ones; the ids of the objects seen.
    fn update(&self, report: &mut RunReport, detections: &[Detection], pass: usize) -> Vec<usize> {
        let on_board = |o: &ObjectRecord| matches!(o.outcome, Outcome::OnBoard | Outcome::Skipped | Outcome::Missed);
        let located: Vec<(&Detection, Point3<f64>)> =
            detections.iter().filter_map(|d| d.robot_mm.map(|p| (d, p))).collect();
        let mut matched: Vec<Option<usize>> = vec![None; located.len()];
        // Each detection is the nearest known object of its colour where it was (within `SAME_OBJECT_MM`); then
        // those left are objects that moved: the nearest known one of their colour not seen in this photo (within
        // `MOVED_MM`). The rest are new.
        for limit in [SAME_OBJECT_MM, MOVED_MM] {
            for (k, (d, p)) in located.iter().enumerate() {
                if matched[k].is_some() {
                    continue;
                }
                matched[k] = report
                    .objects
                    .iter()
                    .filter(|o| o.color == d.color && on_board(o) && !matched.contains(&Some(o.id)))
                    .map(|o| (o.id, (Point3::from(o.robot_mm) - p).xy().norm()))
                    .filter(|(_, dist)| *dist < limit)
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .map(|(id, _)| id);
            }
        }
        let mut seen = Vec::with_capacity(located.len());
        for ((d, p), known) in located.iter().zip(matched) {
            let id = known.unwrap_or_else(|| {
                let id = report.objects.len();
                report.objects.push(self.new_object(id, &d.color, d.kind, *p, pass));
                id
            });
            let o = &mut report.objects[id];
            (o.robot_mm, o.kind, o.last_seen) = ([p.x, p.y, p.z], d.kind, pass);
            o.width_across_mm = self.detector.width_across_mm(d, &Planner::closing_direction(p));
            seen.push(id);
        }
        // One skipped for a neighbour in the way is tried again once that neighbour has gone.
        for o in report.objects.iter_mut().filter(|o| o.outcome == Outcome::Skipped) {
            let Some(b) = o.blocked_by else { continue };
            if !located.iter().any(|(_, p)| (p - Point3::from(b)).xy().norm() < SAME_OBJECT_MM) {
                (o.outcome, o.reason, o.blocked_by) = (Outcome::OnBoard, None, None);
            }
        }
        seen
    }

    /// One attempt at an object: planned in full, then moved; its outcome recorded.
    fn pick(
        &mut self,
        planner: &Planner,
        object: &mut ObjectRecord,
        neighbours: &[(Point3<f64>, f64)],
        time: &mut TimeBreakdown,
    ) -> Result<()> {
        let t = Instant::now();
        let here = self.arm.read_state()?.joints;
        let grasp = Point3::from(object.robot_mm);
        let plan =
            match planner.plan_object(here, &object.color, object.kind, grasp, object.width_across_mm, neighbours) {
                Ok(plan) => plan,
                Err(skip) => {
                    if let Skip::TooClose { neighbour_mm: n, .. } = skip {
                        object.blocked_by = Some([n.x, n.y, n.z]);
                    }
                    return self.skip(object, skip.to_string());
                }
            };
        let plan_ms = t.elapsed().as_secs_f64() * 1e3;
        time.planning += plan_ms / 1e3;
        let mut timing = PickTiming { plan_ms, pitch_deg: plan.pitch_deg, ..PickTiming::default() };
        let moved = self.execute(&plan, &mut timing);
        time.motion += timing.motion_s;
        time.gripper += timing.gripper_s;
        timing.total_s = t.elapsed().as_secs_f64();
        moved?;
        let p = object.robot_mm;
        let what = format!("{} {} at ({:.1}, {:.1}, {:.1}) mm", object.color, object.kind, p[0], p[1], p[2]);
        match timing.held {
            true => {
                (self.log)(&format!(
                    "  {what} -> bin {}: sorted in {:.2} s (motion {:.2} s, gripper {:.2} s, plan {:.1} ms, pitch {:.0})",
                    object.bin, timing.total_s, timing.motion_s, timing.gripper_s, timing.plan_ms, timing.pitch_deg
                ));
                object.outcome = Outcome::Sorted;
                object.reason = None;
                object.attempts.push(timing);
            }
            false => {
                object.attempts.push(timing);
                let n = object.attempts.len();
                if n >= self.config.cell.grasp_attempts as usize {
                    object.outcome = Outcome::Missed;
                    object.reason = Some(format!("the gripper closed on nothing {n} time(s)"));
                }
                (self.log)(&format!("  {what}: the gripper closed on nothing (attempt {n}); will look again"));
            }
        }
        Ok(())
    }

    fn skip(&mut self, object: &mut ObjectRecord, reason: String) -> Result<()> {
        let p = object.robot_mm;
        (self.log)(&format!(
            "  {} {} at ({:.1}, {:.1}, {:.1}) mm: skipped, {reason}",
            object.color, object.kind, p[0], p[1], p[2]
        ));
        object.outcome = Outcome::Skipped;
        object.reason = Some(reason);
        Ok(())
    }

    /// Moves a planned pick: approach, descend, close, lift, and if held, carry and open.
    fn execute(&mut self, plan: &PickPlan, timing: &mut PickTiming) -> Result<()> {
        for segment in [&plan.approach, &plan.descend] {
            timing.motion_s += self.arm.stream(segment, self.stop)?.duration_s;
        }
        let t = Instant::now();
        let (closed_at, settled) = self.gripper(false)?;
        timing.gripper_s += t.elapsed().as_secs_f64();
        timing.gripper_ma = self.arm.read_state()?.gripper_current_ma;
        let g = &self.config.gripper;
        // Held: stopped short of closed, pushing (current-based position mode squeezes with up to the current
        // limit). Still closing when the time was up is not confirmed.
        timing.held = settled
            && closed_at < g.closed_deg - self.config.cell.holding_margin_deg
            && timing.gripper_ma.abs() >= HOLDING_CURRENT * g.current_limit_ma;
        timing.motion_s += self.arm.stream(&plan.lift, self.stop)?.duration_s;
        if !timing.held {
            let t = Instant::now();
            self.gripper(true)?;
            timing.gripper_s += t.elapsed().as_secs_f64();
            return Ok(());
        }
        timing.motion_s += self.arm.stream(&plan.carry, self.stop)?.duration_s;
        let t = Instant::now();
        self.gripper(true)?;
        timing.gripper_s += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// Opens or closes the gripper and waits until it stops moving (or `cell.gripper_s` passes): where it is (deg),
    /// and whether it had stopped.
    fn gripper(&mut self, open: bool) -> Result<(f64, bool)> {
        self.arm.gripper(open)?;
        let deadline = Instant::now() + Duration::from_secs_f64(self.config.cell.gripper_s);
        let mut last = f64::NAN;
        let mut still = 0;
        loop {
            std::thread::sleep(Duration::from_millis(20));
            let now = self.arm.read_state()?.gripper_rad.to_degrees();
            still = if (now - last).abs() < 0.3 { still + 1 } else { 0 };
            last = now;
            if still >= 3 || Instant::now() >= deadline {
                return Ok((now, still >= 3));
            }
            if self.stop.load(Ordering::Relaxed) {
                return Err(ArmError::Interrupted.into());
            }
        }
    }

    /// A checked joint move from where the arm is to `to`.
    fn go(&mut self, planner: &Planner, to: Joints) -> Result<()> {
        let here = self.arm.read_state()?.joints;
        if here.max_abs_diff(&to) < 1e-3 {
            return Ok(());
        }
        let setpoints = planner.joint_move(here, to).map_err(|e| anyhow::anyhow!("moving to park: {e}"))?;
        self.arm.stream(&setpoints, self.stop)?;
        Ok(())
    }

    /// Waits, but not past Ctrl-C.
    fn wait(&self, d: Duration) -> Result<()> {
        let end = Instant::now() + d;
        while Instant::now() < end {
            if self.stop.load(Ordering::Relaxed) {
                return Err(ArmError::Interrupted.into());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(())
    }
}
