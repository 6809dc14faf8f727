//! The sorting loop: out of the camera's way (parked only if the arm is in its view of the board), photograph,
//! detect; then pick and drop every object the photo showed that can be picked, in the order with the least travel
//! (or, with `cell.order = "color"`, those of one colour, nearest first), and photograph again (so objects added
//! meanwhile are found); until the board has shown nothing to pick for a few photos. Every pick is planned in full before the arm moves; a grasp is confirmed from
//! the gripper's own position and current; Ctrl-C, a servo alert or a lost reply stop the arm where it is, and the
//! report is kept either way. Objects seen moving are followed and picked once still (see `follow`).

use super::feed::Feed;
use super::observe::{Event, Observer, Step};
use super::order::{least_travel, Stop};
use super::plan::{nearest, Obstacle, PickPlan, Planner, PushPlan, Skip};
use super::report::{
    ControlTiming, DropRecord, ObjectRecord, Outcome, PassRecord, PickTiming, PushRecord, RegionRecord, RunReport,
    TimeBreakdown, Verdict,
};
use super::track::Sighting;
use super::tuning::{
    DISPLACED_MM, GRIPPER_THERE_DEG, HELD_WIDTH_MM, IDLE_FPS, MAX_PUSHES, MOVED_MM, PUSH_LANDING_MM, SAME_OBJECT_MM,
    STOP_POLL,
};
use super::view::ArmView;
use crate::arm::{Arm, ArmError};
use crate::camera::FrameSource;
use crate::config::{Config, PickOrder};
use crate::dynamixel::Transport;
use crate::kinematics::Joints;
use crate::priority;
use crate::vision::annotate::annotate;
use crate::vision::detect::{Detection, Detector, Kind};
use crate::vision::storage::write_png;
use anyhow::Result;
use nalgebra::Point3;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How a run is run.
#[derive(Clone, Default)]
pub struct Options {
    /// Keep photographing an empty board instead of stopping.
    pub watch: bool,
    /// Keep every photo with its detections drawn, in this folder.
    pub annotate: Option<PathBuf>,
    /// Told of every photo, control cycle, planned move and step of the loop (a recording, a live view).
    pub observer: Option<Arc<dyn Observer>>,
}

/// What the steps of one run share: the pick planner, the camera feed, the camera's view of the board (None
/// without a camera model: then the arm parks for every photo), when the run began and who observes it.
pub(super) struct Run<'f> {
    pub planner: Planner,
    pub feed: &'f Feed,
    pub view: Option<ArmView>,
    pub start: Instant,
    pub observer: Option<&'f dyn Observer>,
}

impl Run<'_> {
    /// Tells the observer, if any, of `event`.
    pub fn tell(&self, event: Event<'_>) {
        if let Some(o) = self.observer {
            o.observe(&event);
        }
    }

    /// Tells the observer, if any, of a step of the loop.
    pub fn step(&self, step: Step) {
        self.tell(Event::Step(&step));
    }
}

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
        let mut report = RunReport::default();
        let feed = Feed::new(IDLE_FPS.min(self.config.tracking.max_fps), start);
        let detector = self.detector;
        let observer = options.observer.as_deref();
        if let Some(o) = &options.observer {
            let o = Arc::clone(o);
            self.arm.on_cycle(Some(Box::new(move |goal, state, late| o.observe(&Event::Cycle { goal, state, late }))));
        }
        // The servos set up before the camera thread starts taking the cores' time.
        let ready = self.prepare();
        let result = ready.and_then(|()| {
            std::thread::scope(|s| {
                let camera_thread = std::thread::Builder::new()
                    .name("camera".into())
                    .spawn_scoped(s, || {
                        if self.config.servos.realtime {
                            priority::lower();
                        }
                        feed.run(camera, detector, observer)
                    })
                    .map_err(anyhow::Error::from);
                let view = detector.camera().zip(detector.search_region_px()).map(|(camera, region)| {
                    ArmView::new(camera, self.config.kinematics(), region, self.config.cell.open_width_mm)
                });
                let run = Run { planner: Planner::new(self.config), feed: &feed, view, start, observer };
                let result = camera_thread.and_then(|_| self.sort(&run, options, &mut report));
                feed.finish();
                result
            })
        });
        self.arm.on_cycle(None);
        let bus_retries = self.arm.client_mut().stats().retries;
        report.finish(&result, start, bus_retries);
        report.control = ControlTiming::of(self.arm.cycle_timing(), self.arm.standing());
        (report, result)
    }

    /// The loop: a pass per photo, each picking everything it showed (or one colour: the next in the config's order
    /// that has something to pick), until enough photos in a row have had nothing to pick.
    fn sort(&mut self, run: &Run<'_>, options: &Options, report: &mut RunReport) -> Result<()> {
        // Photos in a row with nothing picked, and where the search for the next colour starts.
        let mut empty = 0;
        let mut turn = 0;
        loop {
            self.check_stop()?;
            self.clear_view(run, report)?;
            let (mut record, seen) = self.photograph(run, options, report)?;
            let pass = record.pass;
            let Some((todo, k)) = self.pass_targets(report, &seen, turn) else {
                let clear = record.detected == 0 && record.rejected.is_empty();
                let regions = regions_seen(&record);
                report.passes.push(record);
                if self.follow_movers(run, report)? || self.separate(run, report, &seen)? {
                    empty = 0;
                    continue;
                }
                empty += 1;
                if self.done_after(empty, options) {
                    (self.log)(&format!("pass {pass}: nothing to pick{regions}; {}", ending(clear)));
                    return Ok(());
                }
                (self.log)(&format!("pass {pass}: nothing to pick{regions}; looking again"));
                self.wait_empty(&mut report.time_s)?;
                continue;
            };
            if let Some(k) = k {
                turn = k + 1;
                record.color = Some(self.config.colors[k].name.clone());
            }
            let picked = self.pick_pass(run, report, &seen, todo, &mut record);
            let clear = record.detected == 0 && record.rejected.is_empty();
            report.passes.push(record);
            if picked? || self.separate(run, report, &seen)? {
                empty = 0;
            } else {
                // Everything there was skipped: as good as an empty board until something changes.
                empty += 1;
                if self.done_after(empty, options) {
                    (self.log)(&format!("pass {pass}: nothing that can be picked; {}", ending(clear)));
                    return Ok(());
                }
                self.wait_empty(&mut report.time_s)?;
            }
        }
    }

    /// Before a pass's photo: the arm stays where it is if no part of it covers the board's region in the image (by
    /// the camera model), else it parks. Each counted in the report.
    fn clear_view(&mut self, run: &Run<'_>, report: &mut RunReport) -> Result<()> {
        let here = self.arm.read_state()?.joints;
        if run.view.as_ref().is_some_and(|v| !v.covers(&here)) {
            report.pass_photos.in_place += 1;
            return Ok(());
        }
        report.pass_photos.parked += 1;
        self.park(run, &mut report.time_s)
    }

    /// Moves the arm to park, out of the camera's view (the time counted as parking).
    fn park(&mut self, run: &Run<'_>, time: &mut TimeBreakdown) -> Result<()> {
        let t = Instant::now();
        self.go(run, run.planner.park())?;
        time.parking += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// Starts a pass: the first photo taken from now (the time counted as photos), kept with its detections drawn
    /// if asked, its detections matched to the known objects. The pass's record (no colour yet) and the ids of the
    /// objects the photo showed.
    fn photograph(
        &mut self,
        run: &Run<'_>,
        options: &Options,
        report: &mut RunReport,
    ) -> Result<(PassRecord, Vec<usize>)> {
        let pass = report.passes.len() + 1;
        let t = Instant::now();
        let Some(shot) = run.feed.after(t, self.stop)? else { return Err(ArmError::Interrupted.into()) };
        report.time_s.photos += t.elapsed().as_secs_f64();
        let frame = &shot.frame;
        run.step(Step::PassStart { pass, photo: shot.index, detected: frame.detections.len() });
        if let Some(dir) = &options.annotate {
            write_png(
                &dir.join(format!("pass_{pass:03}.png")),
                &annotate(&shot.photo, frame, self.detector.colors())?,
            )?;
        }
        let rejected: Vec<RegionRecord> = frame
            .rejected
            .iter()
            .filter(|r| !r.speck)
            .map(|r| {
                let placed = self.detector.region_on_table(r);
                RegionRecord {
                    pixel: [r.pixel.x, r.pixel.y],
                    robot_mm: placed.map(|(c, _)| [c.x, c.y, c.z]),
                    reach_mm: placed.map(|(_, reach)| reach),
                    reason: r.reason.clone(),
                }
            })
            .collect();
        let known = report.objects.len();
        let (seen, moved) = self.update(report, &frame.detections, pass);
        for push in report.pushes.iter_mut().filter(|p| p.seen_in_pass.is_none()) {
            push.seen_in_pass = Some(pass);
            push.seen_mm = seen.contains(&push.object).then(|| report.objects[push.object].robot_mm);
        }
        for o in &report.objects[known..] {
            run.step(Step::Seen { object: o.id, color: o.color.clone(), kind: o.kind, robot_mm: o.robot_mm });
        }
        let pending: Vec<usize> =
            (0..report.drops.len()).filter(|&k| report.drops[k].verdict == Verdict::Pending).collect();
        self.judge_drops(report, &seen, &moved, &rejected);
        for d in pending.iter().map(|&k| &report.drops[k]) {
            let sorted = d.verdict == Verdict::Confirmed;
            run.step(Step::Judged { object: d.object, sorted, reason: d.reason.clone() });
        }
        let record = PassRecord {
            pass,
            t_s: run.start.elapsed().as_secs_f64(),
            photo_ms: shot.capture_ms,
            detect_ms: shot.detect_ms,
            detected: frame.detections.len(),
            color: None,
            attempted: Vec::new(),
            rejected,
            white_balance: frame.white_balance.clone(),
        };
        // What the photo says about the light, said again only when it changes from the last photo's.
        let warnings = |r: Option<&PassRecord>| r.and_then(|r| r.white_balance.as_ref()).map(|wb| wb.warnings.clone());
        let now = warnings(Some(&record)).unwrap_or_default();
        if now != warnings(report.passes.last()).unwrap_or_default() {
            for w in &now {
                (self.log)(&format!("pass {pass}: warning: {w}"));
            }
        }
        Ok((record, seen))
    }

    /// What a pass picks among the objects `seen`: all that can be picked, or with `cell.order = "color"` those of
    /// the next colour from `turn` on (in the config's order) that has any, with that colour's index. None if
    /// nothing can be picked.
    fn pass_targets(&self, report: &RunReport, seen: &[usize], turn: usize) -> Option<(Vec<usize>, Option<usize>)> {
        let colors = &self.config.colors;
        let of = |color: Option<&str>| -> Vec<usize> {
            let wanted = |o: &&ObjectRecord| pickable(o, seen) && color.is_none_or(|c| o.color == c);
            report.objects.iter().filter(wanted).map(|o| o.id).collect()
        };
        match self.config.cell.order {
            PickOrder::Travel => Some((of(None), None)).filter(|(todo, _)| !todo.is_empty()),
            PickOrder::Color => (0..colors.len())
                .map(|k| (turn + k) % colors.len())
                .map(|k| (of(Some(&colors[k].name)), Some(k)))
                .find(|(todo, _)| !todo.is_empty()),
        }
    }

    /// Whether `empty` photos in a row with nothing picked end the run: `cell.empty_photos` of them, unless watching.
    fn done_after(&self, empty: u32, options: &Options) -> bool {
        empty >= self.config.cell.empty_photos && !options.watch
    }

    /// Waits `cell.empty_wait_s` before looking at a board with nothing to pick again (the time counted as waiting).
    fn wait_empty(&self, time: &mut TimeBreakdown) -> Result<()> {
        let t = Instant::now();
        self.wait(Duration::from_secs_f64(self.config.cell.empty_wait_s))?;
        time.waiting += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// Picks the pass's objects `todo` (of the pass's photo), each time the next in the order of least travel from
    /// where the hand is (one colour: the one nearest the hand), until none is left or something is seen moving
    /// (followed and picked first; the rest waits for the next photo). Whether the arm went for anything.
    fn pick_pass(
        &mut self,
        run: &Run<'_>,
        report: &mut RunReport,
        seen: &[usize],
        mut todo: Vec<usize>,
        record: &mut PassRecord,
    ) -> Result<bool> {
        let what = record.color.as_deref().map_or_else(|| "least travel first".to_string(), |c| c.to_string());
        (self.log)(&format!(
            "pass {}: {} object(s){} seen, picking {} ({what})",
            record.pass,
            record.detected,
            regions_seen(record),
            todo.len()
        ));
        let mut moved = false;
        while !todo.is_empty() {
            if self.follow_movers(run, report)? {
                // Whatever else moved meanwhile is looked at again after the next photo.
                return Ok(true);
            }
            let Some(id) = self.take_next(&run.planner, report, &mut todo)? else { break };
            if near_pending_drop(report, id) {
                // Where an object was just picked: the next photo says first what that pick took.
                continue;
            }
            // What the pass's photo showed, and what the latest photo shows now (a ball rolled in since, or one the
            // arm hid from the pass's photo).
            let mut others = neighbours(&run.planner, report, seen, &record.rejected, id);
            others.extend(neighbours_now(run, report, &Point3::from(report.objects[id].robot_mm)));
            moved |= self.attempt(run, report, id, &others)?;
            record.attempted.push(id);
            // Those its fingers' way was blocked by are tried again in this pass once it has left the board.
            if report.objects[id].outcome.left_in_gripper() {
                let at = Point3::from(report.objects[id].robot_mm);
                for o in report.objects.iter_mut().filter(|o| o.outcome == Outcome::Skipped && seen.contains(&o.id)) {
                    if o.blocked_by.is_some_and(|b| (Point3::from(b) - at).xy().norm() < SAME_OBJECT_MM) {
                        (o.outcome, o.reason, o.blocked_by) = (Outcome::OnBoard, None, None);
                        todo.push(o.id);
                    }
                }
            }
        }
        Ok(moved)
    }

    /// The object of `todo` to pick next, taken off the list: the first of the order of least travel from where the
    /// hand is, or with `cell.order = "color"` the one nearest the hand.
    fn take_next(&mut self, planner: &Planner, report: &RunReport, todo: &mut Vec<usize>) -> Result<Option<usize>> {
        let here = self.hand(planner)?;
        let place = |id: usize| Point3::from(report.objects[id].robot_mm);
        let next = match self.config.cell.order {
            PickOrder::Travel => {
                let stops: Vec<Stop> = todo
                    .iter()
                    .map(|&id| {
                        let drop_mm = planner.drop_point(&report.objects[id].color).unwrap_or_else(|| place(id));
                        Stop { grasp_mm: place(id), drop_mm }
                    })
                    .collect();
                least_travel(&here, &stops).first().copied()
            }
            PickOrder::Color => {
                let places: Vec<(usize, Point3<f64>)> = todo.iter().map(|&id| (id, place(id))).collect();
                nearest(&here, &places)
            }
        };
        Ok(next.map(|i| todo.swap_remove(i)))
    }

    /// Tries to pick object `id` with `neighbours` (position and half width, mm) beside it; a drop over its bin is
    /// noted for the next photo to judge. Whether the arm moved for it (it did not if the pick was skipped).
    pub(super) fn attempt(
        &mut self,
        run: &Run<'_>,
        report: &mut RunReport,
        id: usize,
        neighbours: &[Obstacle],
    ) -> Result<bool> {
        let tries = report.objects[id].attempts.len();
        let picked_at_mm = report.objects[id].robot_mm;
        let beside = within_fingers(report, id, self.config.cell.open_width_mm / 2.0);
        // Known for a ball (its diameter) and for an object whose outline was measured across the fingers.
        let width_mm = match report.objects[id].kind {
            Kind::Ball => Some(2.0 * run.planner.half_width_mm(Kind::Ball)),
            Kind::Object => report.objects[id].width_across_mm,
        };
        let result = self.pick(run, &mut report.objects[id], neighbours, &mut report.time_s);
        let object = &report.objects[id];
        if let Some(t) = object.attempts.get(tries).and_then(|a| a.released) {
            let held_other = held_other(object.attempts[tries].held_mm, width_mm);
            report.drops.push(DropRecord {
                object: id,
                bin: object.bin.clone(),
                t_s: t.saturating_duration_since(run.start).as_secs_f64(),
                picked_at_mm,
                verdict: Verdict::Pending,
                reason: None,
                carried: Vec::new(),
                beside,
                held_other,
            });
        }
        result?;
        Ok(report.objects[id].attempts.len() > tries)
    }

    /// Judges the drops since the last photo by this one, which showed the objects `seen` (of which those `moved`
    /// were known elsewhere before) and the `regions` not taken for objects: a drop is confirmed (its object sorted)
    /// if the object's place is clear, or holds only a known object that moved there (a neighbour nudged, its own
    /// place now empty); if the object is still there, something else was carried; if something else is there, what
    /// was carried is not known. Objects within the fingers' span at the pick that this photo does not show were
    /// carried along.
    fn judge_drops(&mut self, report: &mut RunReport, seen: &[usize], moved: &[usize], regions: &[RegionRecord]) {
        for k in 0..report.drops.len() {
            if report.drops[k].verdict != Verdict::Pending {
                continue;
            }
            let d = &report.drops[k];
            let (id, bin, at) = (d.object, d.bin.clone(), Point3::from(d.picked_at_mm));
            let near = |p: &[f64; 3]| (Point3::from(*p) - at).xy().norm() < SAME_OBJECT_MM;
            let carried: Vec<usize> = d
                .beside
                .iter()
                .copied()
                .filter(|b| !seen.contains(b) && report.objects[*b].outcome.on_board())
                .collect();
            let there = seen
                .iter()
                .map(|&n| &report.objects[n])
                .find(|o| o.id != id && !moved.contains(&o.id) && near(&o.robot_mm));
            let (verdict, reason) = if seen.contains(&id) {
                (Verdict::StillOnBoard, Some("it is still where it was: something else was carried".to_string()))
            } else if let Some(why) = &d.held_other {
                (Verdict::Unconfirmed, Some(why.clone()))
            } else if let Some(o) = there {
                (Verdict::Unconfirmed, Some(format!("the photo after shows a {} {} where it was", o.color, o.kind)))
            } else if let Some(r) = regions.iter().find(|r| r.robot_mm.as_ref().is_some_and(near)) {
                (Verdict::Unconfirmed, Some(format!("the photo after shows a region where it was ({})", r.reason)))
            } else {
                (Verdict::Confirmed, None)
            };
            let o = &mut report.objects[id];
            let what = describe(o);
            match verdict {
                Verdict::StillOnBoard => (o.outcome, o.reason, o.dropped_in) = (Outcome::OnBoard, None, None),
                Verdict::Unconfirmed => {
                    o.reason = Some(format!("let go over bin {bin}, but {}", reason.as_deref().unwrap_or_default()));
                }
                _ => (o.outcome, o.reason) = (Outcome::Sorted, None),
            }
            if let Some(why) = &reason {
                (self.log)(&format!("  {what}: the drop over bin {bin} is not confirmed: {why}"));
            }
            for &b in &carried {
                let o = &mut report.objects[b];
                o.outcome = Outcome::Carried;
                o.reason =
                    Some(format!("left the board in the gripper with object {id} ({what}), let go over bin {bin}"));
                o.dropped_in = Some(bin.clone());
                (self.log)(&format!("  {}: carried along with object {id} into bin {bin}", describe(o)));
            }
            let d = &mut report.drops[k];
            (d.verdict, d.reason, d.carried) = (verdict, reason, carried);
        }
    }

    /// Where the gripper's grasp point is now (robot frame, mm).
    pub(super) fn hand(&mut self, planner: &Planner) -> Result<Point3<f64>> {
        Ok(planner.grasp_point(&self.arm.read_state()?.joints))
    }

    /// A newly seen object, on the board.
    pub(super) fn new_object(&self, id: usize, color: &str, kind: Kind, at: Point3<f64>, pass: usize) -> ObjectRecord {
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
            dropped_in: None,
        }
    }

    /// Configures the servos, holds the joints where they are and turns torque on (so nothing moves), opens the gripper.
    fn prepare(&mut self) -> Result<()> {
        self.arm.prepare()?;
        self.gripper(true)?;
        Ok(())
    }

    /// Matches a photo's detections to the objects known so far (same colour, within `SAME_OBJECT_MM`) and adds
    /// the new ones; the ids of the objects seen, and of those of them seen moved from where they were known.
    fn update(&self, report: &mut RunReport, detections: &[Detection], pass: usize) -> (Vec<usize>, Vec<usize>) {
        let located: Vec<(&Detection, Point3<f64>)> =
            detections.iter().filter_map(|d| d.robot_mm.map(|p| (d, p))).collect();
        let mut matched: Vec<Option<usize>> = vec![None; located.len()];
        // Each detection is the nearest object of its colour known on the board where it was (within
        // `SAME_OBJECT_MM`); then one dropped since the last photo, at the place it was picked from (the pick took
        // something else), unless a known object of its colour that was beside it (within `DISPLACED_MM`) is not
        // where it was: that one has moved there, and what was dropped was what was picked (the count tells). Then
        // those left are objects that moved: the nearest known one of their colour not seen in this photo (within
        // `MOVED_MM`). The rest are new.
        let match_round = |matched: &mut Vec<Option<usize>>, limit: f64, allowed: &dyn Fn(&ObjectRecord) -> bool| {
            for (k, (d, p)) in located.iter().enumerate() {
                if matched[k].is_some() {
                    continue;
                }
                let candidates = report
                    .objects
                    .iter()
                    .filter(|o| allowed(o) && o.color == d.color && !matched.contains(&Some(o.id)))
                    .map(|o| (o.id, (Point3::from(o.robot_mm) - p).xy().norm()));
                matched[k] = nearest_within(candidates, limit);
            }
        };
        match_round(&mut matched, SAME_OBJECT_MM, &|o| o.outcome.on_board());
        let unmatched: Vec<&ObjectRecord> =
            report.objects.iter().filter(|o| o.outcome.on_board() && !matched.contains(&Some(o.id))).collect();
        let picked_here: Vec<usize> = report
            .drops
            .iter()
            .filter(|d| d.verdict == Verdict::Pending)
            .filter(|d| {
                let (color, at) = (&report.objects[d.object].color, Point3::from(d.picked_at_mm));
                !unmatched
                    .iter()
                    .any(|o| &o.color == color && (Point3::from(o.robot_mm) - at).xy().norm() < DISPLACED_MM)
            })
            .map(|d| d.object)
            .collect();
        match_round(&mut matched, SAME_OBJECT_MM, &|o| picked_here.contains(&o.id));
        let before = matched.clone();
        match_round(&mut matched, MOVED_MM, &|o| o.outcome.on_board());
        let moved: Vec<usize> =
            matched.iter().zip(&before).filter(|(_, b)| b.is_none()).filter_map(|(m, _)| *m).collect();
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
        (seen, moved)
    }

    /// When the objects the last photo showed that are left to pick all block each other's fingers: pushes that
    /// separate them, each followed by the picks it freed (see `push_apart`), one after the other while the board is
    /// as that photo showed it but for what was picked; then everything still skipped for a neighbour is looked at
    /// again after the next photo. Whether the arm pushed anything.
    fn separate(&mut self, run: &Run<'_>, report: &mut RunReport, seen: &[usize]) -> Result<bool> {
        let mut pushed = false;
        while let Some(as_seen) = self.push_apart(run, report, seen)? {
            pushed = true;
            if !as_seen {
                break;
            }
        }
        if pushed {
            for o in report.objects.iter_mut().filter(|o| o.outcome == Outcome::Skipped && o.blocked_by.is_some()) {
                (o.outcome, o.reason, o.blocked_by) = (Outcome::OnBoard, None, None);
            }
        }
        Ok(pushed)
    }

    /// A push that moves one of the objects `seen` that block each other (the first of those blocked, or what blocks
    /// it, that can be pushed and has been pushed fewer than `MAX_PUSHES` times) into free space, moved with the
    /// gripper closed; then the pushed ball and those it blocked are picked (`pick_freed`). None if there was nothing
    /// to push or no push could be planned; else whether the board is still as the photo showed it but for what
    /// was picked (the pushed ball picked, no grasp that closed on nothing).
    fn push_apart(&mut self, run: &Run<'_>, report: &mut RunReport, seen: &[usize]) -> Result<Option<bool>> {
        let blocked: Vec<(usize, [f64; 3])> = seen
            .iter()
            .filter_map(|&id| {
                let o = &report.objects[id];
                o.blocked_by.filter(|_| o.outcome == Outcome::Skipped).map(|b| (id, b))
            })
            .collect();
        if blocked.is_empty() || !self.config.cell.check_neighbours {
            return Ok(None);
        }
        let regions = report.passes.last().map(|p| p.rejected.clone()).unwrap_or_default();
        let here = self.arm.read_state()?.joints;
        let t = Instant::now();
        // Each blocked object, and what blocks it, may be pushed (the other named in the log).
        let mut candidates: Vec<(usize, usize)> = Vec::new();
        for &(id, by) in &blocked {
            let blocker = seen
                .iter()
                .copied()
                .find(|&n| (Point3::from(report.objects[n].robot_mm) - Point3::from(by)).xy().norm() < SAME_OBJECT_MM);
            for (object, other) in [(id, blocker.unwrap_or(id))].into_iter().chain(blocker.map(|b| (b, id))) {
                let o = &report.objects[object];
                let pushed = report.pushes.iter().filter(|p| p.object == object).count();
                // Two that block each other are each other's blocker: each is a candidate once.
                if o.kind == Kind::Ball && pushed < MAX_PUSHES && !candidates.iter().any(|c| c.0 == object) {
                    candidates.push((object, other));
                }
            }
        }
        // The push that frees the most first (fewer pushes in all): stable, so otherwise in the order found.
        let freed_by: Vec<usize> = candidates
            .iter()
            .map(|&(object, _)| self.freed_by(run, report, seen, &regions, here, &blocked, object))
            .collect();
        let mut order: Vec<usize> = (0..candidates.len()).collect();
        order.sort_by_key(|&k| std::cmp::Reverse(freed_by[k]));
        let mut found: Option<(usize, usize, PushPlan)> = None;
        let mut why = Vec::new();
        for (object, other) in order.into_iter().map(|k| candidates[k]) {
            let o = &report.objects[object];
            let me = run.planner.obstacle(o.kind, Point3::from(o.robot_mm));
            let others = neighbours(&run.planner, report, seen, &regions, object);
            match run.planner.plan_push(here, &me, &others) {
                Ok(plan) => {
                    found = Some((object, other, plan));
                    break;
                }
                Err(e) => why.push(format!("object {object}: {e}")),
            }
        }
        report.time_s.planning += t.elapsed().as_secs_f64();
        let Some((object, from_next_to, plan)) = found else {
            (self.log)(&format!(
                "  {} object(s) block each other and none can be pushed apart: {}",
                blocked.len(),
                why.join("; ")
            ));
            return Ok(None);
        };
        let segments = plan.segments();
        run.tell(Event::Planned { what: "push", object: Some(object), segments: &segments });
        let started = Instant::now();
        // The fingers close during the approach, and are closed before they go down.
        self.fingers_during(self.config.gripper.closed_deg, plan.approach_s())?;
        self.arm.stream(&plan.to_push, self.stop)?;
        self.arm.stream(&plan.push, self.stop)?;
        // The fingers open for the pushed ball's pick on the way up, once they are clear of everything.
        match plan.open_at {
            Some(k) => self.arm.stream_gripping(&plan.lift, k, plan.open_deg.to_radians(), self.stop)?,
            None => self.arm.stream(&plan.lift, self.stop)?,
        };
        let duration_s = started.elapsed().as_secs_f64();
        report.time_s.pushing += duration_s;
        let (from, to) = (plan.from_mm, plan.to_mm);
        (self.log)(&format!(
            "  {}: pushed from ({:.1}, {:.1}) to ({:.1}, {:.1}) mm, away from object {from_next_to} ({duration_s:.2} s)",
            describe(&report.objects[object]),
            from.x,
            from.y,
            to.x,
            to.y
        ));
        report.pushes.push(PushRecord {
            object,
            blocked: vec![from_next_to],
            from_mm: from.coords.into(),
            to_mm: to.coords.into(),
            seen_mm: None,
            seen_in_pass: None,
            t_s: started.saturating_duration_since(run.start).as_secs_f64(),
            duration_s,
        });
        // What the pushed ball blocked is planned again right away; what something else blocks still is.
        let pushed_from = from.xy();
        let freed: Vec<usize> = blocked
            .iter()
            .filter(|&&(id, by)| id != object && (Point3::from(by).xy() - pushed_from).norm() < SAME_OBJECT_MM)
            .map(|&(id, _)| id)
            .collect();
        for &id in &freed {
            let o = &mut report.objects[id];
            (o.outcome, o.reason, o.blocked_by) = (Outcome::OnBoard, None, None);
        }
        self.pick_freed(run, report, seen, &regions, object, to, &freed).map(Some)
    }

    /// How many of the `blocked` objects (with what blocks them) a push of `object` would free: itself (pushed to
    /// where it can be picked) and each other that has room for the fingers at its grasp (with the hand from `here`)
    /// once `object` has left its place. A quick look at the grasp alone, to choose which to push: every pick is still
    /// planned and checked in full.
    #[allow(clippy::too_many_arguments, reason = "the pass's view of the board and the objects blocked in it")]
    fn freed_by(
        &self,
        run: &Run<'_>,
        report: &RunReport,
        seen: &[usize],
        regions: &[RegionRecord],
        here: Joints,
        blocked: &[(usize, [f64; 3])],
        object: usize,
    ) -> usize {
        let gone = Point3::from(report.objects[object].robot_mm);
        let others_free = blocked.iter().filter(|&&(id, _)| id != object).filter(|&&(id, _)| {
            let o = &report.objects[id];
            let mut others = neighbours(&run.planner, report, seen, regions, id);
            others.retain(|n| (n.center_mm - gone).xy().norm() > 1e-6);
            let width_mm = o.width_across_mm.unwrap_or_else(|| 2.0 * run.planner.half_width_mm(o.kind));
            run.planner.room_to_pick(here, &Point3::from(o.robot_mm), width_mm, &others)
        });
        1 + others_free.count()
    }

    /// Right after a push, before the next photo: the pushed ball `pushed` is picked where the push was planned to
    /// leave it (`to_mm`; the next photo finds pushed balls within about 2 mm of there) if the fingers keep
    /// `PUSH_LANDING_MM` more room than usual from everything else; then each ball of `freed` (skipped for a neighbour,
    /// on the board again) is tried once, with the pushed ball, if still there, kept off as if `PUSH_LANDING_MM`
    /// larger all round. What is not picked is planned again from the next photo, which also judges every drop.
    /// Whether the board is as the pass's photo showed it but for what was picked: the pushed ball picked, and no
    /// grasp closed on nothing.
    #[allow(clippy::too_many_arguments, reason = "the pass's view of the board and the push's outcome")]
    fn pick_freed(
        &mut self,
        run: &Run<'_>,
        report: &mut RunReport,
        seen: &[usize],
        regions: &[RegionRecord],
        pushed: usize,
        to_mm: Point3<f64>,
        freed: &[usize],
    ) -> Result<bool> {
        let seen_at = report.objects[pushed].robot_mm;
        report.objects[pushed].robot_mm = to_mm.coords.into();
        let room: Vec<Obstacle> = neighbours(&run.planner, report, seen, regions, pushed)
            .into_iter()
            .chain(neighbours_now(run, report, &to_mm))
            .map(|o| o.grown(PUSH_LANDING_MM))
            .collect();
        self.attempt(run, report, pushed, &room)?;
        if let Some(pass) = report.passes.last_mut() {
            pass.attempted.push(pushed);
        }
        let o = &mut report.objects[pushed];
        let mut as_seen = o.outcome.left_in_gripper();
        if o.outcome == Outcome::Skipped {
            (o.robot_mm, o.outcome, o.reason, o.blocked_by) = (seen_at, Outcome::OnBoard, None, None);
        }
        let landing = run.planner.obstacle(Kind::Ball, to_mm).grown(PUSH_LANDING_MM);
        for &id in freed {
            // Balls only: an object's place is the centroid of what the photo showed of it, which the pushed ball
            // may have hidden part of (its circle places a ball from the edge it showed).
            if !pickable(&report.objects[id], seen) || report.objects[id].kind != Kind::Ball {
                continue;
            }
            let mut others = neighbours(&run.planner, report, seen, regions, id);
            if report.objects[pushed].outcome.on_board() {
                others.retain(|o| (o.center_mm - Point3::from(seen_at)).xy().norm() > 1e-6);
                others.push(landing);
            }
            others.extend(neighbours_now(run, report, &Point3::from(report.objects[id].robot_mm)));
            let moved = self.attempt(run, report, id, &others)?;
            as_seen &= !moved || report.objects[id].outcome.left_in_gripper();
            if let Some(pass) = report.passes.last_mut() {
                pass.attempted.push(id);
            }
        }
        Ok(as_seen)
    }

    /// One attempt at an object: planned in full, then moved; its outcome recorded.
    fn pick(
        &mut self,
        run: &Run<'_>,
        object: &mut ObjectRecord,
        neighbours: &[Obstacle],
        time: &mut TimeBreakdown,
    ) -> Result<()> {
        let t = Instant::now();
        let here = self.arm.read_state()?.joints;
        let grasp = Point3::from(object.robot_mm);
        let plan = match run.planner.plan_object(
            here,
            &object.color,
            object.kind,
            grasp,
            object.width_across_mm,
            neighbours,
        ) {
            Ok(plan) => plan,
            Err(skip) => {
                if let Skip::TooClose { neighbour_mm: n } = skip {
                    object.blocked_by = Some([n.x, n.y, n.z]);
                }
                run.step(Step::Skip { object: object.id, reason: skip.to_string() });
                return self.skip(object, skip.to_string());
            }
        };
        let segments = plan.segments();
        run.tell(Event::Planned { what: "pick", object: Some(object.id), segments: &segments });
        run.step(Step::Pick {
            object: object.id,
            color: object.color.clone(),
            kind: object.kind,
            bin: object.bin.clone(),
            robot_mm: object.robot_mm,
            attempt: object.attempts.len() + 1,
        });
        let plan_ms = t.elapsed().as_secs_f64() * 1e3;
        time.planning += plan_ms / 1e3;
        let mut neighbours_mm: Vec<[f64; 2]> = Vec::new();
        for p in neighbours.iter().map(|o| [o.center_mm.x, o.center_mm.y]) {
            if !neighbours_mm.iter().any(|q| (p[0] - q[0]).hypot(p[1] - q[1]) < 1.0) {
                neighbours_mm.push(p);
            }
        }
        let (opening_mm, shift_mm) = (self.config.gripper.opening_mm(plan.open_deg), plan.shift_mm);
        let mut timing = PickTiming {
            plan_ms,
            pitch_deg: plan.pitch_deg,
            opening_mm,
            shift_mm,
            neighbours_mm,
            ..PickTiming::default()
        };
        let moved = self.execute(run, object, &plan, &mut timing);
        time.motion += timing.motion_s;
        time.gripper += timing.gripper_s;
        timing.total_s = t.elapsed().as_secs_f64();
        if let Err(e) = moved {
            if timing.held {
                // Stopped with the object in the gripper, or as it was being let go over its bin.
                let released = timing.released.is_some();
                object.outcome = if released { Outcome::Dropped } else { Outcome::Held };
                object.dropped_in = released.then(|| object.bin.clone());
                object.reason = Some(format!("in the gripper when the run stopped ({e:#})"));
                object.attempts.push(timing);
            }
            return Err(e);
        }
        let what = describe(object);
        match timing.held {
            true => {
                (self.log)(&format!(
                    "  {what} -> bin {}: dropped in {:.2} s (motion {:.2} s, gripper {:.2} s, plan {:.1} ms, pitch {:.0}, \
                     open {:.0} mm{})",
                    object.bin,
                    timing.total_s,
                    timing.motion_s,
                    timing.gripper_s,
                    timing.plan_ms,
                    timing.pitch_deg,
                    timing.opening_mm,
                    match timing.shift_mm.abs() < 1e-9 {
                        true => String::new(),
                        false => format!(", {:+.0} mm along the reach", timing.shift_mm),
                    }
                ));
                // Sorted once the next photo shows its place clear.
                object.outcome = Outcome::Dropped;
                object.reason = None;
                object.dropped_in = Some(object.bin.clone());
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
        (self.log)(&format!("  {}: skipped, {reason}", describe(object)));
        object.outcome = Outcome::Skipped;
        object.reason = Some(reason);
        Ok(())
    }

    /// Moves a planned pick: to the grasp (the approach blended into the descent), close, and if held up and over the
    /// bin (the lift blended into the carry), the gripper told to open once over the bin's opening; it ends once the
    /// fingers are half open (the object let go), and the next move starts while they finish opening. If not held,
    /// straight back up.
    fn execute(
        &mut self,
        run: &Run<'_>,
        object: &ObjectRecord,
        plan: &PickPlan,
        timing: &mut PickTiming,
    ) -> Result<()> {
        // The fingers go to the object's opening during the approach, and are there before the descent.
        let t = Instant::now();
        self.fingers_during(plan.open_deg, plan.durations_s()[0])?;
        timing.gripper_s += t.elapsed().as_secs_f64();
        timing.motion_s += self.arm.stream(&plan.to_grasp, self.stop)?.duration_s;
        let t = Instant::now();
        timing.closing = Some(t);
        let (closed_at, settled) = self.gripper(false)?;
        timing.gripper_s += t.elapsed().as_secs_f64();
        timing.gripper_ma = self.arm.read_state()?.gripper_current_ma;
        // Held: stopped short of closed, pushing. Still closing when the time was up is not confirmed.
        timing.held = self.arm.spec().holds(closed_at, settled, timing.gripper_ma, self.config.cell.holding_margin_deg);
        timing.held_mm = timing.held.then(|| self.config.gripper.opening_mm(closed_at));
        let (held, gripper_ma) = (timing.held, timing.gripper_ma);
        run.step(Step::Grasp { object: object.id, held, gripper_deg: closed_at, gripper_ma });
        if !timing.held {
            let retreat = run.planner.retreat(plan).map_err(|e| anyhow::anyhow!("lifting from a missed grasp: {e}"))?;
            timing.motion_s += self.arm.stream(&retreat, self.stop)?.duration_s;
            let t = Instant::now();
            self.gripper(true)?;
            timing.gripper_s += t.elapsed().as_secs_f64();
            return Ok(());
        }
        let before = Instant::now();
        let carried = self.arm.stream_opening(&plan.to_bin, plan.release_at, self.stop);
        timing.released = self.arm.opened_at().filter(|t| *t >= before);
        timing.motion_s += carried?.duration_s;
        let t = Instant::now();
        run.step(Step::Drop { object: object.id, bin: object.bin.clone() });
        let g = &self.config.gripper;
        let half_open = ((closed_at + g.open_deg) / 2.0).to_radians();
        let within = Duration::from_secs_f64(self.config.cell.gripper_s);
        if !self.arm.wait_gripper_open(half_open, within, self.stop)? {
            // Not half open in time: wait for it to stop, as when it opens standing still.
            self.gripper(true)?;
        }
        timing.let_go = timing.released.map(|_| Instant::now());
        timing.gripper_s += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// Tells the gripper to go to `deg` during an approach of `approach_s`, so that it is there before the descent:
    /// it gets anywhere within `cell.gripper_s`, so this first waits for what the approach is shorter than that.
    /// If the fingers are there already (opened on the way up from a push), it does not wait.
    fn fingers_during(&mut self, deg: f64, approach_s: f64) -> Result<()> {
        let within = Duration::from_secs_f64((self.config.cell.gripper_s - approach_s).max(0.0));
        let there = |arm: &mut Arm<T>| -> Result<bool> {
            Ok((arm.read_state()?.gripper_rad.to_degrees() - deg).abs() < GRIPPER_THERE_DEG)
        };
        match within.is_zero() || there(self.arm)? {
            true => self.arm.gripper_to(deg.to_radians())?,
            false => _ = self.arm.grip_to(deg.to_radians(), within, self.stop)?,
        }
        Ok(())
    }

    /// Opens or closes the gripper and waits until it stops moving ([`Arm::grip`]) or `cell.gripper_s` passes: where
    /// it is (deg), and whether it had stopped.
    fn gripper(&mut self, open: bool) -> Result<(f64, bool)> {
        Ok(self.arm.grip(open, Duration::from_secs_f64(self.config.cell.gripper_s), self.stop)?)
    }

    /// A checked joint move from where the arm is to `to`.
    fn go(&mut self, run: &Run<'_>, to: Joints) -> Result<()> {
        let plan = |here| {
            let setpoints = run.planner.joint_move(here, to).map_err(|e| anyhow::anyhow!("moving to park: {e}"))?;
            run.tell(Event::Planned { what: "park", object: None, segments: &[("park", &setpoints)] });
            Ok::<_, anyhow::Error>(vec![setpoints])
        };
        self.arm.go(to, plan, self.stop)?;
        Ok(())
    }

    /// Waits, but not past Ctrl-C.
    fn wait(&self, d: Duration) -> Result<()> {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.check_stop()?;
            std::thread::sleep(STOP_POLL);
        }
        Ok(())
    }

    /// An error if Ctrl-C has been pressed.
    fn check_stop(&self) -> Result<()> {
        match self.stop.load(Ordering::Relaxed) {
            true => Err(ArmError::Interrupted.into()),
            false => Ok(()),
        }
    }
}

/// Whether an object can be picked in this pass: on the board and seen in its photo.
fn pickable(o: &ObjectRecord, seen: &[usize]) -> bool {
    o.outcome == Outcome::OnBoard && seen.contains(&o.id)
}

/// What is beside an object at `at` now, for the fingers to keep off (a ball rolled in since the pass's photo, or
/// one the arm hid from it): every other detection of the newest photo, less what the cell changed on the board
/// (see [`on_board_now`]).
pub(super) fn neighbours_now(run: &Run<'_>, report: &RunReport, at: &Point3<f64>) -> Vec<Obstacle> {
    on_board_now(&run.feed.sightings(), &board_changes(report, run.feed))
        .into_iter()
        .map(|(kind, p)| run.planner.obstacle(kind, p))
        .filter(|o| (o.center_mm - at).xy().norm() > SAME_OBJECT_MM)
        .collect()
}

/// What the newest of `sightings` (oldest first) shows on the board now, given the cell's `changes`. A photo's scene
/// lies anywhere between asking for it and its arrival (a busy machine can keep the camera waiting), so: a photo that
/// may have been taken during a push is passed over for an older one (the ball was on its way); what a change took
/// away after the photo may have been taken is left out; and in a photo that may have been taken while an object was
/// held over the board, so is anything of the held object's colour that the last photo surely taken before the
/// grasp did not show (the held ball, seen from above and partly hidden by the fingers, lands on the board where no
/// ball is, and not always round).
fn on_board_now(sightings: &[Sighting], changes: &[BoardChange]) -> Vec<(Kind, Point3<f64>)> {
    let overlaps = |c: &BoardChange, s: &Sighting| c.from_s < s.arrived_s() && s.t_s < c.until_s;
    let pushing = |s: &Sighting| changes.iter().any(|c| c.held.is_none() && overlaps(c, s));
    let Some(sighting) = sightings.iter().rev().find(|s| !pushing(s)) else { return Vec::new() };
    let near = |a: &Point3<f64>, b: &Point3<f64>| (a - b).xy().norm() < SAME_OBJECT_MM;
    let gone = |color: &str, p: &Point3<f64>| {
        changes.iter().any(|c| {
            // Taken away after the photo, or held when it was taken: no longer where the photo shows it.
            if sighting.t_s < c.until_s && near(p, &c.place_mm) {
                return true;
            }
            match &c.held {
                Some((held_color, _)) if held_color == color && overlaps(c, sighting) => {
                    let before = sightings.iter().rev().find(|s| s.arrived_s() <= c.from_s);
                    !before.is_some_and(|b| b.objects.iter().any(|(bc, _, bp)| bc == color && near(bp, p)))
                }
                _ => false,
            }
        })
    };
    sighting.objects.iter().filter(|(c, _, p)| !gone(c, p)).map(|(_, kind, p)| (*kind, *p)).collect()
}

/// A stretch of the run (s since its start) during which the cell changed the board at `place_mm`: an object (of
/// `held`'s colour and kind) held from the moment the gripper began to close on it until the fingers had let it go
/// over its bin (or the run's end), or a push (`held` None).
struct BoardChange {
    from_s: f64,
    until_s: f64,
    place_mm: Point3<f64>,
    held: Option<(String, Kind)>,
}

/// Every change the cell made to the board so far: each grasp that held, and each push.
fn board_changes(report: &RunReport, feed: &Feed) -> Vec<BoardChange> {
    let picks = report.objects.iter().flat_map(|o| {
        o.attempts.iter().filter(|a| a.held).filter_map(move |a| {
            Some(BoardChange {
                from_s: feed.seconds(a.closing?),
                until_s: a.let_go.map_or(f64::INFINITY, |t| feed.seconds(t)),
                place_mm: Point3::from(o.robot_mm),
                held: Some((o.color.clone(), o.kind)),
            })
        })
    });
    let pushes = report.pushes.iter().map(|p| BoardChange {
        from_s: p.t_s,
        until_s: p.t_s + p.duration_s,
        place_mm: Point3::from(p.from_mm),
        held: None,
    });
    picks.chain(pushes).collect()
}

/// What is beside object `id`, for the fingers to keep off: everything else the pass's photo showed (objects, but
/// what has been taken away since, and the `regions` not taken for objects).
fn neighbours(
    planner: &Planner,
    report: &RunReport,
    seen: &[usize],
    regions: &[RegionRecord],
    id: usize,
) -> Vec<Obstacle> {
    let objects = seen
        .iter()
        .map(|&n| &report.objects[n])
        .filter(|o| o.id != id && !o.outcome.left_in_gripper())
        .map(|o| planner.obstacle(o.kind, Point3::from(o.robot_mm)));
    let regions = regions
        .iter()
        .filter_map(|r| r.robot_mm.zip(r.reach_mm))
        .map(|(c, reach)| planner.region_obstacle(Point3::from(c), reach));
    objects.chain(regions).collect()
}

/// Why what the fingers held, stopped `held_mm` apart, was not the object of `width_mm` across them, if it was not:
/// they stop on the widest thing between them, so on another width they held something else (an object its region
/// hid, one they shoved in) or more than it. None if either width is not known.
fn held_other(held_mm: Option<f64>, width_mm: Option<f64>) -> Option<String> {
    let (h, w) = held_mm.zip(width_mm).filter(|(h, w)| (h - w).abs() > HELD_WIDTH_MM)?;
    Some(format!(
        "the fingers stopped {h:.1} mm apart, on something not {w:.1} mm across as it is: what was carried is not known"
    ))
}

/// The item of `candidates` (each with its distance) nearest, if closer than `limit`.
pub(super) fn nearest_within<I>(candidates: impl Iterator<Item = (I, f64)>, limit: f64) -> Option<I> {
    candidates.filter(|(_, d)| *d < limit).min_by(|a, b| a.1.total_cmp(&b.1)).map(|(item, _)| item)
}

/// Whether object `id` is within `SAME_OBJECT_MM` of where an object was picked since the last photo.
fn near_pending_drop(report: &RunReport, id: usize) -> bool {
    let at = Point3::from(report.objects[id].robot_mm);
    report
        .drops
        .iter()
        .filter(|d| d.verdict == Verdict::Pending)
        .any(|d| (Point3::from(d.picked_at_mm) - at).xy().norm() < SAME_OBJECT_MM)
}

/// The other objects on the board seen in the same photo as object `id` whose centres lie within `span_mm` of it:
/// between the fingers when they close on it.
fn within_fingers(report: &RunReport, id: usize, span_mm: f64) -> Vec<usize> {
    let target = &report.objects[id];
    let at = Point3::from(target.robot_mm);
    report
        .objects
        .iter()
        .filter(|o| o.id != id && o.outcome.on_board() && o.last_seen == target.last_seen)
        .filter(|o| (Point3::from(o.robot_mm) - at).xy().norm() < span_mm)
        .map(|o| o.id)
        .collect()
}

/// An object for the log: colour, kind and where it was last seen.
fn describe(o: &ObjectRecord) -> String {
    let p = o.robot_mm;
    format!("{} {} at ({:.1}, {:.1}, {:.1}) mm", o.color, o.kind, p[0], p[1], p[2])
}

/// The regions a pass's photo showed that are not objects, for the log ("" if none).
fn regions_seen(record: &PassRecord) -> String {
    match record.rejected.len() {
        0 => String::new(),
        n => format!(" and {n} region(s) not taken for objects"),
    }
}

/// How a run that stops by itself ends in the log: done if its last photo showed nothing on the board.
fn ending(clear: bool) -> &'static str {
    if clear {
        "done"
    } else {
        "stopping with things left on the board"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ball(color: &str, x: f64) -> (String, Kind, Point3<f64>) {
        (color.into(), Kind::Ball, Point3::new(x, 0.0, 10.0))
    }

    fn sighting(t_s: f64, xs: &[f64]) -> Sighting {
        Sighting { t_s, capture_s: 0.05, objects: xs.iter().map(|&x| ball("red", x)).collect() }
    }

    fn xs(found: &[(Kind, Point3<f64>)]) -> Vec<f64> {
        found.iter().map(|(_, p)| p.x).collect()
    }

    #[test]
    fn a_held_ball_seen_over_the_board_and_what_was_taken_since_are_left_out() {
        // The red ball at 100 was grasped at 1.0 s and let go over its bin at 2.0 s; photos at 0.8 s (before the
        // grasp), at 1.5 s (held over the board: seen at 160, where no ball is) and, in one case, at 2.2 s.
        let changes = [BoardChange {
            from_s: 1.0,
            until_s: 2.0,
            place_mm: Point3::new(100.0, 0.0, 10.0),
            held: Some(("red".into(), Kind::Ball)),
        }];
        let before = sighting(0.8, &[100.0, 140.0]);
        let held = sighting(1.5, &[140.0, 160.0]);
        assert_eq!(xs(&on_board_now(&[before.clone(), held.clone()], &changes)), [140.0]);
        let after = sighting(2.2, &[140.0, 180.0]);
        assert_eq!(xs(&on_board_now(&[before.clone(), held.clone(), after], &changes)), [140.0, 180.0]);
        // Only photos taken while it was held: nothing of its colour is known beyond the pass's photo; a ball of
        // another colour rolled in meanwhile is.
        let mut held_only = held.clone();
        held_only.objects.push(ball("green", 200.0));
        assert_eq!(xs(&on_board_now(&[held_only], &changes)), [200.0]);
        // Partly hidden by the fingers, the held ball is not round: seen as another kind, it is still left out.
        let mut not_round = held.clone();
        not_round.objects[1].1 = Kind::Object;
        assert_eq!(xs(&on_board_now(&[before.clone(), not_round], &changes)), [140.0]);
        // Asked for at 0.9 s, before the grasp, but arrived at 1.2 s: its scene may be of the held ball.
        let late = Sighting { capture_s: 0.3, ..sighting(0.9, &[140.0, 160.0]) };
        assert_eq!(xs(&on_board_now(&[before.clone(), late.clone()], &changes)), [140.0]);
        // Nor is a photo that arrived after the grasp began one to compare with: nothing red is known then.
        assert!(on_board_now(&[late, held.clone()], &changes).is_empty());
        // A push from 120 between 3.0 and 4.0 s: a photo during it is passed over; an earlier one leaves 120 out.
        let push = BoardChange { from_s: 3.0, until_s: 4.0, place_mm: Point3::new(120.0, 0.0, 10.0), held: None };
        let found = on_board_now(&[sighting(2.5, &[120.0, 140.0]), sighting(3.5, &[125.0, 140.0])], &[push]);
        assert_eq!(xs(&found), [140.0]);
    }

    #[test]
    fn fingers_stopped_on_another_width_than_the_objects_leave_what_was_carried_unknown() {
        // A 20 mm ball held, and a ball of 20 mm a count's worth off: theirs; a ball where a 12 mm object was seen,
        // or a 27 mm thing where a ball was: something else.
        assert_eq!(held_other(Some(20.0), Some(20.0)), None);
        assert_eq!(held_other(Some(19.6), Some(20.0)), None);
        assert!(held_other(Some(20.0), Some(12.05)).unwrap().contains("stopped 20.0 mm apart, on something not 12.1"));
        assert!(held_other(Some(27.0), Some(20.0)).is_some());
        assert_eq!(held_other(None, Some(20.0)), None);
        assert_eq!(held_other(Some(20.0), None), None);
    }
}
