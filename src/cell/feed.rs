//! Photos taken continuously by a thread beside the motion, each searched as soon as it is taken: the sorting loop
//! takes the first one after the arm has parked, and watches the stream for objects that move.

use super::observe::{Event, Observer, Shot};
use super::track::Sighting;
use super::tuning::HISTORY_S;
use crate::camera::FrameSource;
use crate::vision::detect::Detector;
use anyhow::Result;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// The newest photo, shared between the camera thread and the loop.
pub struct Feed {
    start: Instant,
    latest: Mutex<Result<Option<Arc<Shot>>, String>>,
    /// What the photos of the last `HISTORY_S` showed (s since `start`).
    history: Mutex<VecDeque<Sighting>>,
    fresh: Condvar,
    done: AtomicBool,
    /// Photos per second at most, as f64 bits (the loop raises it while following).
    fps_bits: AtomicU64,
}

impl Feed {
    /// A feed of at most `fps` photos per second; times of sightings count from `start`.
    pub fn new(fps: f64, start: Instant) -> Feed {
        Feed {
            start,
            latest: Mutex::new(Ok(None)),
            history: Mutex::new(VecDeque::new()),
            fresh: Condvar::new(),
            done: AtomicBool::new(false),
            fps_bits: AtomicU64::new(fps.to_bits()),
        }
    }

    /// Sets the photo rate.
    pub fn set_fps(&self, fps: f64) {
        self.fps_bits.store(fps.to_bits(), Ordering::Relaxed);
    }

    /// The camera thread's body: photographs and searches until [`Feed::finish`]; a failure is kept for the loop.
    /// `observer` is told of every photo.
    pub fn run(&self, camera: &mut (dyn FrameSource + Send), detector: &Detector, observer: Option<&dyn Observer>) {
        // OpenCV's own worker threads would take the control loop's core.
        let _ = opencv::core::set_num_threads(1);
        let mut index = 0;
        while !self.done.load(Ordering::Relaxed) {
            let taken = Instant::now();
            let shot = camera.grab().and_then(|photo| {
                let capture_ms = taken.elapsed().as_secs_f64() * 1e3;
                let t = Instant::now();
                let frame = detector.detect(&photo)?;
                index += 1;
                Ok(Shot { taken, photo, frame, index, capture_ms, detect_ms: t.elapsed().as_secs_f64() * 1e3 })
            });
            if let Ok(shot) = &shot {
                let t_s = (shot.taken - self.start).as_secs_f64();
                let objects = shot
                    .frame
                    .detections
                    .iter()
                    .filter_map(|d| d.robot_mm.map(|p| (d.color.clone(), d.kind, p)))
                    .collect();
                let mut history = self.history.lock().unwrap_or_else(|p| p.into_inner());
                history.push_back(Sighting { t_s, capture_s: shot.capture_ms / 1e3, objects });
                while history.front().is_some_and(|h| t_s - h.t_s > HISTORY_S) {
                    history.pop_front();
                }
            }
            let failed = shot.is_err();
            let shot = shot.map(Arc::new);
            if let (Ok(shot), Some(o)) = (&shot, observer) {
                o.observe(&Event::Photo(shot));
            }
            let shot = shot.map(Some).map_err(|e| format!("{e:#}"));
            // Only the swap under the lock, which the control loop takes while following: the photo it replaces
            // is freed after.
            let old = std::mem::replace(&mut *self.latest.lock().unwrap_or_else(|p| p.into_inner()), shot);
            drop(old);
            self.fresh.notify_all();
            if failed {
                return;
            }
            let period = Duration::from_secs_f64(1.0 / f64::from_bits(self.fps_bits.load(Ordering::Relaxed)));
            if let Some(rest) = period.checked_sub(taken.elapsed()) {
                std::thread::sleep(rest);
            }
        }
    }

    /// The sightings of the last two seconds, oldest first.
    pub fn sightings(&self) -> Vec<Sighting> {
        self.history.lock().unwrap_or_else(|p| p.into_inner()).iter().cloned().collect()
    }

    /// Seconds since the feed's start at `t`.
    pub fn seconds(&self, t: Instant) -> f64 {
        t.saturating_duration_since(self.start).as_secs_f64()
    }

    /// Ends the camera thread after its current photo.
    pub fn finish(&self) {
        self.done.store(true, Ordering::Relaxed);
    }

    /// The newest shot so far, if any (or the camera's failure).
    pub fn latest(&self) -> Result<Option<Arc<Shot>>> {
        self.latest.lock().unwrap_or_else(|p| p.into_inner()).clone().map_err(anyhow::Error::msg)
    }

    /// The first shot asked for at or after `t`, waiting for it; `stop` (Ctrl-C) ends the wait with None.
    pub fn after(&self, t: Instant, stop: &AtomicBool) -> Result<Option<Arc<Shot>>> {
        let mut latest = self.latest.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            match &*latest {
                Err(e) => return Err(anyhow::Error::msg(e.clone())),
                Ok(Some(shot)) if shot.taken >= t => return Ok(Some(Arc::clone(shot))),
                _ => {}
            }
            if stop.load(Ordering::Relaxed) {
                return Ok(None);
            }
            latest = self.fresh.wait_timeout(latest, Duration::from_millis(50)).unwrap_or_else(|p| p.into_inner()).0;
        }
    }
}
