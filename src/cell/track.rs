//! Following a moving object: its track from timestamped sightings (position, velocity, how long it has been still),
//! and the velocity-level controller that keeps the hand a safe height above it: a task-space velocity (the
//! object's own plus a proportional correction, capped) turned into joint velocities by damped least squares near
//! singularities, capped by the joint speed and acceleration limits. Pure: no I/O.

use super::tuning::{
    CHAIN_REACH_S, CHAIN_RMS_MM, CHAIN_S, CHAIN_STEP_MM, KEEP_S, MAX_MISSES, SAME_OBJECT_MM, VELOCITY_S,
};
use crate::kinematics::{Joints, Kinematics, SingularityGuard};
use crate::trajectory::MotionLimits;
use crate::vision::detect::Kind;
use nalgebra::{Point3, Vector3, Vector4};
use std::collections::VecDeque;

/// Timestamped sightings of one object.
#[derive(Clone, Debug, Default)]
pub struct Track {
    /// (time s, position mm), oldest first, at most `KEEP_S` old.
    sightings: VecDeque<(f64, Point3<f64>)>,
}

impl Track {
    /// Adds a sighting at `t_s`.
    pub fn push(&mut self, t_s: f64, p: Point3<f64>) {
        self.sightings.push_back((t_s, p));
        while self.sightings.front().is_some_and(|(t, _)| t_s - t > KEEP_S) {
            self.sightings.pop_front();
        }
    }

    /// The latest sighting.
    pub fn latest(&self) -> Option<(f64, Point3<f64>)> {
        self.sightings.back().copied()
    }

    /// Velocity (mm/s): least-squares slope of the sightings of the last `VELOCITY_S` (zero with fewer than two).
    pub fn velocity(&self) -> Vector3<f64> {
        let Some((t_last, _)) = self.latest() else { return Vector3::zeros() };
        let recent: Vec<&(f64, Point3<f64>)> =
            self.sightings.iter().filter(|(t, _)| t_last - t <= VELOCITY_S).collect();
        if recent.len() < 2 {
            return Vector3::zeros();
        }
        let n = recent.len() as f64;
        let t_mean = recent.iter().map(|(t, _)| t).sum::<f64>() / n;
        let p_mean = recent.iter().fold(Vector3::zeros(), |s, (_, p)| s + p.coords) / n;
        let stt: f64 = recent.iter().map(|(t, _)| (t - t_mean).powi(2)).sum();
        if stt <= 1e-9 {
            return Vector3::zeros();
        }
        recent.iter().fold(Vector3::zeros(), |s, (t, p)| s + (p.coords - p_mean) * (t - t_mean)) / stt
    }

    /// Where the object is expected at `t_s`: the latest sighting moved on at the fitted velocity.
    pub fn predict(&self, t_s: f64) -> Option<Point3<f64>> {
        let (t, p) = self.latest()?;
        Some(p + self.velocity() * (t_s - t).clamp(0.0, 0.5))
    }

    /// How long (s) the object has been seen still: from the first to the last sighting of the latest stretch within
    /// `tolerance_mm` of the last one. Time without sightings does not count: an object out of view is not still.
    pub fn still_for(&self, tolerance_mm: f64) -> f64 {
        let Some((t_last, last)) = self.latest() else { return 0.0 };
        let first_still =
            self.sightings.iter().rev().take_while(|(_, p)| (p - last).xy().norm() <= tolerance_mm).last();
        first_still.map_or(0.0, |(t, _)| t_last - t)
    }
}

/// The velocity-level controller that keeps the hand above a moving target.
#[derive(Clone, Debug)]
pub struct Follower {
    pub kin: Kinematics,
    pub guard: SingularityGuard,
    pub limits: MotionLimits,
    pub rate_hz: f64,
    /// Proportional gain on the position error (1/s).
    pub gain_per_s: f64,
    /// Hand speed cap (mm/s).
    pub max_speed_mm_s: f64,
    /// The hand's pitch held while following (deg).
    pub pitch_deg: f64,
}

impl Follower {
    /// The next goal from `q` (moving at `dq` rad/s) towards the hand at `target` (mm) moving at `target_velocity`
    /// (mm/s); returns the goal and its joint velocity. Joint speeds stay within 90% of the limits and each
    /// joint's velocity changes by at most its acceleration limit per cycle.
    pub fn step(
        &self,
        q: &Joints,
        dq: &Joints,
        target: &Point3<f64>,
        target_velocity: &Vector3<f64>,
    ) -> (Joints, Joints) {
        let dt = 1.0 / self.rate_hz;
        let pose = self.kin.fk(q);
        let hand = Point3::from(pose.position_mm);
        let mut v = target_velocity + (target - hand) * self.gain_per_s;
        if v.norm() > self.max_speed_mm_s {
            v *= self.max_speed_mm_s / v.norm();
        }
        // The task Jacobian's pitch row is the rate of q2 + q3 + q4; with the base turned away from the target the
        // hand's pitch is 180 deg minus that, so the correction flips sign.
        let facing = (q.0[0] - hand.y.atan2(hand.x)).cos() >= 0.0;
        let pitch_error = (self.pitch_deg - pose.pitch_rad.to_degrees()).to_radians();
        let w = self.gain_per_s * pitch_error * if facing { 1.0 } else { -1.0 };
        let mut want = self.kin.dls_joint_velocity(q, &Vector4::new(v.x, v.y, v.z, w), &self.guard);
        // Within the speed limits, and slow enough to stop before a joint limit: the whole vector scaled, so the
        // hand keeps its direction.
        let cap = |j: usize| {
            let to_limit =
                if want.0[j] > 0.0 { self.kin.limits.max.0[j] - q.0[j] } else { q.0[j] - self.kin.limits.min.0[j] };
            let stop = (2.0 * self.limits.acceleration_rad_s2[j] * (to_limit - 0.01).max(0.0)).sqrt();
            (0.9 * self.limits.velocity_rad_s[j]).min(stop).max(1e-9)
        };
        let over = (0..4).map(|j| want.0[j].abs() / cap(j)).fold(1.0, f64::max);
        want = Joints(want.0.map(|x| x / over));
        let next_dq = Joints(std::array::from_fn(|j| {
            let a = self.limits.acceleration_rad_s2[j] * dt;
            dq.0[j] + (want.0[j] - dq.0[j]).clamp(-a, a)
        }));
        (Joints(std::array::from_fn(|j| q.0[j] + next_dq.0[j] * dt)), next_dq)
    }
}

/// What one photo showed, for finding movers: when it was asked for (s), how long it took to arrive (s), and each
/// object's colour, kind and position (mm).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sighting {
    pub t_s: f64,
    pub capture_s: f64,
    pub objects: Vec<(String, Kind, Point3<f64>)>,
}

impl Sighting {
    /// When the photo arrived (s): its scene lies between [`Sighting::t_s`] and this.
    pub fn arrived_s(&self) -> f64 {
        self.t_s + self.capture_s
    }
}

/// An object seen moving: its colour, kind and sightings.
#[derive(Clone, Debug)]
pub struct Mover {
    pub color: String,
    pub kind: Kind,
    pub track: Track,
}

/// An object of the latest photo that has been moving at `min_speed_mm_s` or more: chained back through the
/// earlier photos (nearest of its colour, a step at most `CHAIN_STEP_MM`, missing from at most `MAX_MISSES` photos
/// in a row, and ending where a neighbour of its colour could explain a sighting: another one within a step, or
/// one within `SAME_OBJECT_MM` of where another object of its colour is in the latest photo); its longest recent
/// stretch of at least four sightings over at least `CHAIN_S` that moves steadily (a straight-line fit within
/// `CHAIN_RMS_MM`), so that a ball hidden by the arm for a photo, one seen lifted in the gripper, or touching balls
/// of one colour whose sightings swap or merge, are not taken for one. Objects within `exclude_mm` of `hand` (the
/// gripper's) are ignored.
pub fn find_mover(history: &[Sighting], min_speed_mm_s: f64, hand: &Point3<f64>, exclude_mm: f64) -> Option<Mover> {
    let latest = history.last()?;
    for (color, kind, p) in &latest.objects {
        if (p - hand).xy().norm() < exclude_mm {
            continue;
        }
        let others: Vec<&Point3<f64>> =
            latest.objects.iter().filter(|(c, _, q)| c == color && q != p).map(|(_, _, q)| q).collect();
        let mut chain = vec![(latest.t_s, *p)];
        let mut misses = 0;
        for s in history.iter().rev().skip(1) {
            // Back `2 * CHAIN_S + 0.3` s, or as far as four sightings when photos come slower (a loaded machine).
            let age = latest.t_s - s.t_s;
            if age > CHAIN_REACH_S || (age > 2.0 * CHAIN_S + 0.3 && chain.len() >= 4) {
                break;
            }
            let last = chain.last().map_or(*p, |c| c.1);
            let mut near = s.objects.iter().filter(|(c, _, q)| c == color && (q - last).xy().norm() <= CHAIN_STEP_MM);
            let (next, another) = (near.next(), near.next());
            // Sightings a neighbour of its colour can explain are not this object's: two within a step (which is
            // which cannot be told), or one where another object of its colour is now (touching balls of one
            // colour swap or merge between photos). The chain ends there.
            let neighbours = |q: &Point3<f64>| others.iter().any(|o| (q - *o).xy().norm() < SAME_OBJECT_MM);
            match next {
                Some((_, _, q)) if another.is_some() || neighbours(q) => break,
                Some((_, _, q)) => {
                    chain.push((s.t_s, *q));
                    misses = 0;
                }
                // Hidden by the arm in a photo or two.
                None if misses < MAX_MISSES => misses += 1,
                None => break,
            }
        }
        chain.reverse();
        // The longest recent stretch that is steady: a ball that has just started moving is one, its sightings at
        // rest before that are not part of its motion.
        for start in 0..chain.len().saturating_sub(3) {
            let stretch = &chain[start..];
            if stretch.last()?.0 - stretch.first()?.0 < CHAIN_S {
                break;
            }
            let mut track = Track::default();
            for (t, q) in stretch {
                track.push(*t, *q);
            }
            let v = track.velocity();
            let (t_last, p_last) = track.latest()?;
            let rms = (stretch.iter().map(|(t, q)| (q - (p_last + v * (t - t_last))).xy().norm_squared()).sum::<f64>()
                / stretch.len() as f64)
                .sqrt();
            if v.xy().norm() >= min_speed_mm_s && rms <= CHAIN_RMS_MM {
                return Some(Mover { color: color.clone(), kind: *kind, track });
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_track_fits_velocity_and_stillness() {
        let mut t = Track::default();
        for k in 0..20 {
            let s = f64::from(k) * 0.1;
            t.push(s, Point3::new(100.0 + 35.0 * s, 0.0, 10.0));
        }
        assert!((t.velocity() - Vector3::new(35.0, 0.0, 0.0)).norm() < 1e-9);
        assert!((t.predict(2.0).unwrap().x - (100.0 + 35.0 * 2.0)).abs() < 1e-9);
        for k in 20..35 {
            t.push(f64::from(k) * 0.1, Point3::new(100.0 + 35.0 * 1.9, 0.0, 10.0));
        }
        assert!((t.still_for(2.0) - 1.5).abs() < 1e-9);
        // Seen elsewhere after a gap: not still.
        t.push(5.0, Point3::new(100.0 + 35.0 * 1.9, 50.0, 10.0));
        assert_eq!(t.still_for(2.0), 0.0);
        assert!(t.velocity().norm() < 1e-9);
    }

    fn sighting(t: f64, objects: &[(&str, f64, f64)]) -> Sighting {
        let objects = objects.iter().map(|&(c, x, y)| (c.to_string(), Kind::Ball, Point3::new(x, y, 10.0))).collect();
        Sighting { t_s: t, capture_s: 0.05, objects }
    }

    #[test]
    fn a_steady_mover_is_found_and_a_jump_is_not() {
        let hand = Point3::new(0.0, 200.0, 40.0);
        let moving: Vec<Sighting> = (0..10)
            .map(|k| sighting(f64::from(k) * 0.1, &[("red", 150.0 + 3.5 * f64::from(k), 0.0), ("green", 120.0, 50.0)]))
            .collect();
        let m = find_mover(&moving, 10.0, &hand, 40.0).unwrap();
        assert_eq!(m.color, "red");
        assert!((m.track.velocity().x - 35.0).abs() < 1e-6);
        // A ball that vanishes (picked) and another of its colour 25 mm away: one jump, no steady motion.
        let jump: Vec<Sighting> =
            (0..10).map(|k| sighting(f64::from(k) * 0.1, &[("red", if k < 5 { 150.0 } else { 175.0 }, 0.0)])).collect();
        assert!(find_mover(&jump, 10.0, &hand, 40.0).is_none());
        // One that has just started moving after lying still, seen at 6 photos/s: its motion is found, at about its
        // speed (the fit may take in the last sighting at rest).
        let started: Vec<Sighting> = (0..10)
            .map(|k| sighting(f64::from(k) / 6.0, &[("red", 150.0 + 35.0 / 6.0 * f64::from((k - 5).max(0)), 0.0)]))
            .collect();
        let m = find_mover(&started, 10.0, &hand, 40.0).unwrap();
        assert!((m.track.velocity().x - 35.0).abs() < 5.0, "{:?}", m.track.velocity());
        // Two touching red balls, 22 mm apart and still, seen as one at first, then one sighting drifting from the
        // other to where it is: a steady line (found when the neighbour was not looked at), but one the neighbour
        // explains.
        let swapped: Vec<Sighting> = (0..10)
            .map(|k| {
                let drift = 172.0 - 22.0 * f64::from((k - 4).clamp(0, 5)) / 5.0;
                sighting(f64::from(k) / 6.0, &[("red", drift, 0.0), ("red", 172.0, 0.0)])
            })
            .map(|mut s| {
                s.objects.dedup_by(|a, b| (a.2 - b.2).norm() < 1.0);
                s
            })
            .collect();
        assert!(find_mover(&swapped, 10.0, &hand, 40.0).is_none());
        // A red ball moving past a still red one 25 mm from its path is not taken for a mover while it passes.
        let passing: Vec<Sighting> = (0..10)
            .map(|k| sighting(f64::from(k) * 0.1, &[("red", 150.0 + 3.5 * f64::from(k), 0.0), ("red", 165.0, 25.0)]))
            .collect();
        assert!(find_mover(&passing, 10.0, &hand, 40.0).is_none());
        // Still objects are not movers; nor is one next to the hand.
        let still: Vec<Sighting> = (0..10).map(|k| sighting(f64::from(k) * 0.1, &[("red", 150.0, 0.0)])).collect();
        assert!(find_mover(&still, 10.0, &hand, 40.0).is_none());
        assert!(find_mover(&moving, 10.0, &Point3::new(180.0, 0.0, 60.0), 40.0).is_none());
    }
}
