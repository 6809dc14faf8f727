//! Following a moving object, in the sorting loop: when the feed shows one, the hand is brought above where it will
//! be by a planned, checked move, kept above it by velocity-level control from each new photo until it has been
//! still for `tracking.still_s` (or is lost, or the time is up), and it is then picked.

use super::feed::Feed;
use super::observe::Step;
use super::report::{FollowRecord, Outcome, RunReport};
use super::run::{nearest_within, neighbours_now, Cell, Run};
use super::track::{find_mover, Follower, Mover, Track};
use super::tuning::{AT_REST_RAD_S, HAND_LOW_MM, IDLE_FPS, KEEP_S, LOST_S, MATCH_MM, MOVER_KNOWN_MM, STILL_MM};
use crate::arm::{ArmError, StreamReport};
use crate::config::TrackingConfig;
use crate::dynamixel::Transport;
use crate::kinematics::{Joints, Kinematics, Pose};
use crate::trajectory::Setpoint;
use anyhow::Result;
use nalgebra::{Point3, Vector3};
use std::collections::VecDeque;
use std::time::Instant;

impl<T: Transport> Cell<'_, T> {
    /// Follows, then picks, an object the feed has seen moving; whether there was one.
    pub(super) fn follow_movers(&mut self, run: &Run<'_>, report: &mut RunReport) -> Result<bool> {
        let Some(mover) = self.spot_mover(run)? else { return Ok(false) };
        let Some((_, seen)) = mover.track.latest() else { return Ok(false) };
        let id = self.object_of(report, &mover, seen);
        let (record, last) = self.follow_at_full_rate(run, id, mover)?;
        let still = record.ended == "still";
        let unreachable = record.cycles == 0;
        let reason = format!("followed, then {}", record.ended);
        let (color, ended, cycles) = (record.color.clone(), record.ended.clone(), record.cycles);
        run.step(Step::Follow { object: id, color, ended, cycles });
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
            let others = neighbours_now(run, report, &last);
            self.attempt(run, report, id, &others)?;
        }
        Ok(true)
    }

    /// An object the feed has seen moving, but not one a low hand holds or has just let go of (it moves with the
    /// hand); a parked hand holds nothing.
    fn spot_mover(&mut self, run: &Run<'_>) -> Result<Option<Mover>> {
        let hand = self.hand(&run.planner)?;
        let exclude = if hand.z < HAND_LOW_MM { MATCH_MM } else { 0.0 };
        Ok(find_mover(&run.feed.sightings(), self.config.tracking.min_speed_mm_s, &hand, exclude))
    }

    /// Which object a mover seen at `seen` is, as known from the photos so far: the nearest of its colour not yet
    /// sorted (within `MOVER_KNOWN_MM`), or a new one.
    fn object_of(&self, report: &mut RunReport, mover: &Mover, seen: Point3<f64>) -> usize {
        let candidates = report
            .objects
            .iter()
            .filter(|o| o.color == mover.color && !o.outcome.left_in_gripper())
            .map(|o| (o.id, (Point3::from(o.robot_mm) - seen).xy().norm()));
        nearest_within(candidates, MOVER_KNOWN_MM).unwrap_or_else(|| {
            let id = report.objects.len();
            let record = self.new_object(id, &mover.color, mover.kind, seen, report.passes.len());
            report.objects.push(record);
            id
        })
    }

    /// Follows object `id` with the feed at its full rate (`tracking.max_fps`), logging the start and the end.
    fn follow_at_full_rate(&mut self, run: &Run<'_>, id: usize, mover: Mover) -> Result<(FollowRecord, Point3<f64>)> {
        let max_fps = self.config.tracking.max_fps;
        let (_, seen) = mover.track.latest().unwrap_or((0.0, Point3::origin()));
        let v = mover.track.velocity().xy().norm();
        (self.log)(&format!(
            "  {} {} moving at {v:.0} mm/s at ({:.1}, {:.1}) mm: following it",
            mover.color, mover.kind, seen.x, seen.y
        ));
        run.feed.set_fps(max_fps);
        let followed = self.follow(run, id, mover);
        run.feed.set_fps(IDLE_FPS.min(max_fps));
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
        Ok((record, last))
    }

    /// Moves the hand above a moving object and keeps it there, at the configured height, with velocity-level
    /// control from each new photo, until the object has been still for `tracking.still_s` (or is lost, or the
    /// time is up); then slows to rest. The record of it, and where the object was last seen.
    fn follow(&mut self, run: &Run<'_>, id: usize, mover: Mover) -> Result<(FollowRecord, Point3<f64>)> {
        let tc = self.config.tracking.clone();
        let kin = self.config.kinematics();
        let mut track = mover.track;
        let mut record = FollowRecord { object: id, color: mover.color.clone(), ..FollowRecord::default() };
        let approach = match self.plan_approach(run, &track, &kin, tc.height_mm)? {
            Ok(setpoints) => setpoints,
            Err(why) => {
                record.ended = format!("unreachable: {why}");
                return Ok((record, last_seen(&track)));
            }
        };
        self.arm.stream(&approach, self.stop)?;
        catch_up(&mut track, run.feed, &mover.color);
        let follower = Follower {
            kin,
            guard: self.config.singularity_guard(),
            limits: self.config.motion_limits(),
            rate_hz: self.config.motion.control_rate_hz,
            gain_per_s: tc.gain_per_s,
            max_speed_mm_s: tc.max_speed_mm_s,
            pitch_deg: 90.0,
        };
        let mut following = Following::start(run.feed, track, follower, tc, mover.color)?;
        record.started_s = (following.began - run.start).as_secs_f64();
        let believed = following.track.predict(run.feed.seconds(following.began)).unwrap_or_else(Point3::origin);
        record.start_mm = [believed.x, believed.y, believed.z];
        let result = self.arm.follow(&mut |_, _, last| following.step(last), self.stop);
        following.finish(result, record, run.start)
    }

    /// The move that brings the hand above where the object will be once the hand gets there: planned (and
    /// checked) once for where it is now, then again for where it will be after that move's duration. Why not, if
    /// it cannot be planned.
    fn plan_approach(
        &mut self,
        run: &Run<'_>,
        track: &Track,
        kin: &Kinematics,
        height_mm: f64,
    ) -> Result<Result<Vec<Setpoint>, String>> {
        let here = self.arm.read_state()?.joints;
        let plan_to = |lead_s: f64| -> Result<Vec<Setpoint>, String> {
            let (t_seen, p) = track.latest().unwrap_or((0.0, Point3::origin()));
            let ahead = p + track.velocity() * (run.feed.seconds(Instant::now()) + lead_s - t_seen);
            let above = Pose::new(ahead.x, ahead.y, ahead.z + height_mm, 90.0);
            kin.ik(&above, &here).map_err(|e| e.to_string()).and_then(|q| run.planner.joint_move(here, q))
        };
        Ok(plan_to(0.0).and_then(|first| plan_to(first.last().map_or(0.0, |s| s.t_s))))
    }
}

/// Where the track last saw the object (the origin if never).
fn last_seen(track: &Track) -> Point3<f64> {
    track.latest().map_or_else(Point3::origin, |(_, p)| p)
}

/// Adds to `track` what the photos taken since its latest sighting showed (those of the approach).
fn catch_up(track: &mut Track, feed: &Feed, color: &str) {
    let (t_known, _) = track.latest().unwrap_or((0.0, Point3::origin()));
    for sighting in feed.sightings().iter().filter(|s| s.t_s > t_known) {
        let expected = track.predict(sighting.t_s).unwrap_or_else(Point3::origin);
        let found = sighting.objects.iter().filter(|(c, _, _)| c == color).map(|(_, _, p)| *p);
        if let Some(p) = matching(found, &expected) {
            track.push(sighting.t_s, p);
        }
    }
}

/// The sighting nearest where the object was expected, unless farther than `MATCH_MM` (then it is another object).
fn matching(sightings: impl Iterator<Item = Point3<f64>>, expected: &Point3<f64>) -> Option<Point3<f64>> {
    nearest_within(sightings.map(|p| (p, (p - expected).xy().norm())), MATCH_MM)
}

/// The follow loop's state, from the first control cycle to the last.
struct Following<'f> {
    feed: &'f Feed,
    track: Track,
    follower: Follower,
    tc: TrackingConfig,
    color: String,
    began: Instant,
    /// The joint velocity of the last goal (rad/s).
    dq: Joints,
    /// The last photo looked at.
    last_photo: u64,
    /// Where the hand's goals put it in the last cycles (feed s, mm), to be set against each photo's sighting.
    hands: VecDeque<(f64, Point3<f64>)>,
    /// Control cycles while following; per photo used, the horizontal distance between the hand when it was taken
    /// and where it showed the object (mm), and from its being taken to the setpoint computed from it (ms); photos
    /// looked at.
    cycles: usize,
    errors: Vec<f64>,
    latencies: Vec<f64>,
    photos: usize,
    /// Why following ended, and when it was decided.
    ended: Option<String>,
    ended_at: Option<Instant>,
}

impl<'f> Following<'f> {
    /// The follow begins now, with the track of the object of `color` as it is.
    fn start(
        feed: &'f Feed,
        track: Track,
        follower: Follower,
        tc: TrackingConfig,
        color: String,
    ) -> Result<Following<'f>> {
        let began = Instant::now();
        let last_photo = feed.latest()?.map_or(0, |s| s.index);
        Ok(Following {
            feed,
            track,
            follower,
            tc,
            color,
            began,
            dq: Joints::default(),
            last_photo,
            hands: VecDeque::new(),
            cycles: 0,
            errors: Vec::new(),
            latencies: Vec::new(),
            photos: 0,
            ended: None,
            ended_at: None,
        })
    }

    /// One control cycle from the goal `last`: the next goal, or None once the follow has ended and the arm is at
    /// rest (or the track is empty).
    fn step(&mut self, last: &Joints) -> Option<Joints> {
        let now = Instant::now();
        let now_s = self.feed.seconds(now);
        let hand = Point3::from(self.follower.kin.fk(last).position_mm);
        self.hands.push_back((now_s, hand));
        while self.hands.front().is_some_and(|(t, _)| now_s - t > KEEP_S) {
            self.hands.pop_front();
        }
        self.look(now);
        if self.ended.is_none() {
            self.ended_at = Some(now);
            let (t_last, _) = self.track.latest()?;
            self.ended = self.reason_to_end(now_s - t_last);
        }
        let (q, next_dq) = if self.ended.is_some() {
            // Slow to rest within the acceleration limits, then end.
            if self.dq.0.iter().all(|v| v.abs() < AT_REST_RAD_S) {
                return None;
            }
            self.follower.step(last, &self.dq, &hand, &Vector3::zeros())
        } else {
            let object = self.track.predict(now_s)?;
            self.cycles += 1;
            let v = self.track.velocity();
            let above = object + Vector3::z() * self.tc.height_mm;
            self.follower.step(last, &self.dq, &above, &Vector3::new(v.x, v.y, 0.0))
        };
        self.dq = next_dq;
        Some(q)
    }

    /// Adds the object's sighting in the feed's newest photo, if it is one not looked at yet.
    fn look(&mut self, now: Instant) {
        let Ok(Some(shot)) = self.feed.latest() else { return };
        if shot.index == self.last_photo {
            return;
        }
        self.last_photo = shot.index;
        self.photos += 1;
        let t_shot = self.feed.seconds(shot.taken);
        let expected = self.track.predict(t_shot).unwrap_or_else(Point3::origin);
        let found = shot.frame.detections.iter().filter(|d| d.color == self.color).filter_map(|d| d.robot_mm);
        if let Some(p) = matching(found, &expected) {
            self.track.push(t_shot, p);
            self.latencies.push((now - shot.taken).as_secs_f64() * 1e3);
            // The hand's goal of the cycle nearest the photo, once following has begun and until it ends.
            let when = self.hands.iter().min_by(|a, b| (a.0 - t_shot).abs().total_cmp(&(b.0 - t_shot).abs()));
            if let Some((_, hand)) = when.filter(|(t, _)| self.ended.is_none() && t_shot >= *t - 0.05) {
                self.errors.push((hand - p).xy().norm());
            }
        }
    }

    /// Why the follow ends now, with the object last seen `unseen_s` ago: lost, still, or out of time (if any).
    fn reason_to_end(&self, unseen_s: f64) -> Option<String> {
        if unseen_s > LOST_S {
            Some("lost".into())
        } else if self.track.still_for(STILL_MM) >= self.tc.still_s {
            Some("still".into())
        } else if self.began.elapsed().as_secs_f64() > self.tc.max_follow_s {
            Some("timeout".into())
        } else {
            None
        }
    }

    /// The follow's record, completed from how the streaming ended (`start`: the run's), and where the object was
    /// last seen; a failure other than a refused goal is the run's.
    fn finish(
        self,
        result: Result<StreamReport, ArmError>,
        mut record: FollowRecord,
        start: Instant,
    ) -> Result<(FollowRecord, Point3<f64>)> {
        record.ended = match result {
            Ok(_) => self.ended.unwrap_or_else(|| "lost".into()),
            Err(ArmError::Refused { reason, .. }) => format!("stopped: a goal was refused: {reason}"),
            Err(e) => return Err(e.into()),
        };
        record.ended_s = (self.ended_at.unwrap_or_else(Instant::now) - start).as_secs_f64();
        record.cycles = self.cycles;
        record.mean_error_mm = self.errors.iter().sum::<f64>() / self.errors.len().max(1) as f64;
        record.max_error_mm = self.errors.iter().copied().fold(0.0, f64::max);
        record.latency_ms_mean = self.latencies.iter().sum::<f64>() / self.latencies.len().max(1) as f64;
        record.latency_ms_max = self.latencies.iter().copied().fold(0.0, f64::max);
        record.photo_rate_hz = self.photos as f64 / self.began.elapsed().as_secs_f64().max(1e-3);
        Ok((record, last_seen(&self.track)))
    }
}
