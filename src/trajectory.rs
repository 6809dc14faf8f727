//! Smooth motion: cubic and quintic polynomial segments, rest-to-rest moves in joint space and straight lines in
//! task space, time-scaled to joint velocity and acceleration limits, and sampled at a fixed control rate.
//!
//! Pure math, no I/O; radians, seconds and millimetres.

use crate::kinematics::{IkError, Joints, Kinematics, Pose};
use nalgebra::Vector3;
use std::fmt;

/// A polynomial of degree at most five in time: p(t) = c0 + c1 t + ... + c5 t^5.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Polynomial {
    pub coefficients: [f64; 6],
}

impl Polynomial {
    /// The cubic from position p0 and velocity v0 at t = 0 to p1, v1 at t = duration.
    pub fn cubic(p0: f64, v0: f64, p1: f64, v1: f64, duration: f64) -> Self {
        let t = duration;
        let d = p1 - p0;
        let c2 = (3.0 * d - (2.0 * v0 + v1) * t) / (t * t);
        let c3 = (-2.0 * d + (v0 + v1) * t) / (t * t * t);
        Polynomial { coefficients: [p0, v0, c2, c3, 0.0, 0.0] }
    }

    /// The quintic from (position, velocity, acceleration) `start` at t = 0 to `end` at t = duration.
    pub fn quintic(start: [f64; 3], end: [f64; 3], duration: f64) -> Self {
        let [p0, v0, a0] = start;
        let [p1, v1, a1] = end;
        let t = duration;
        let (t2, t3) = (t * t, t * t * t);
        let (t4, t5) = (t3 * t, t3 * t2);
        let d = p1 - p0 - v0 * t - 0.5 * a0 * t2;
        let dv = v1 - v0 - a0 * t;
        let da = a1 - a0;
        let c3 = (10.0 * d - 4.0 * dv * t + 0.5 * da * t2) / t3;
        let c4 = (-15.0 * d + 7.0 * dv * t - da * t2) / t4;
        let c5 = (6.0 * d - 3.0 * dv * t + 0.5 * da * t2) / t5;
        Polynomial { coefficients: [p0, v0, 0.5 * a0, c3, c4, c5] }
    }

    /// Position, velocity and acceleration at time t.
    pub fn eval(&self, t: f64) -> [f64; 3] {
        let c = &self.coefficients;
        let p = c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))));
        let v = c[1] + t * (2.0 * c[2] + t * (3.0 * c[3] + t * (4.0 * c[4] + t * 5.0 * c[5])));
        let a = 2.0 * c[2] + t * (6.0 * c[3] + t * (12.0 * c[4] + t * 20.0 * c[5]));
        [p, v, a]
    }
}

/// How a rest-to-rest move is timed: the normalised progress s(tau) from 0 to 1 as tau goes from 0 to 1.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Profile {
    /// 3 tau^2 - 2 tau^3: starts and ends at rest, with a jump in acceleration at both ends.
    Cubic,
    /// 10 tau^3 - 15 tau^4 + 6 tau^5: also zero acceleration at both ends; the report found it smoother.
    Quintic,
}

impl Profile {
    fn polynomial(self) -> Polynomial {
        match self {
            Profile::Cubic => Polynomial::cubic(0.0, 0.0, 1.0, 0.0, 1.0),
            Profile::Quintic => Polynomial::quintic([0.0; 3], [1.0, 0.0, 0.0], 1.0),
        }
    }

    /// Peak |ds/dtau| over the move (exact): 3/2 for the cubic, 15/8 for the quintic.
    pub fn peak_velocity(self) -> f64 {
        match self {
            Profile::Cubic => 1.5,
            Profile::Quintic => 1.875,
        }
    }

    /// Peak |d2s/dtau2| over the move (exact): 6 for the cubic, 10/sqrt(3) for the quintic.
    pub fn peak_acceleration(self) -> f64 {
        match self {
            Profile::Cubic => 6.0,
            Profile::Quintic => 10.0 / 3f64.sqrt(),
        }
    }

    /// (s, ds/dtau, d2s/dtau2) at tau in [0, 1].
    pub fn eval(self, tau: f64) -> [f64; 3] {
        self.polynomial().eval(tau.clamp(0.0, 1.0))
    }
}

/// Per-joint speed and acceleration limits for planning.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotionLimits {
    pub velocity_rad_s: [f64; 4],
    pub acceleration_rad_s2: [f64; 4],
}

/// One control-cycle setpoint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Setpoint {
    /// Seconds since the start of the move.
    pub t_s: f64,
    pub joints: Joints,
    /// Joint velocities (rad/s).
    pub velocity: Joints,
}

/// Why a move could not be planned.
#[derive(Clone, Debug, PartialEq)]
pub enum PlanError {
    /// A point along a task-space line has no IK solution.
    Unreachable { fraction: f64, source: IkError },
    /// The start configuration does not solve the line's first pose (it is on another branch, or elsewhere).
    StartMismatch { jump_rad: f64 },
    /// Consecutive IK solutions along a line jump (a singularity or a change of posture on it): the line cannot
    /// be followed at bounded joint speed.
    Discontinuous { fraction: f64, at_mm: Vector3<f64>, joint: usize, jump_rad: f64 },
}

impl fmt::Display for PlanError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PlanError::Unreachable { fraction, source } => {
                write!(f, "straight line is not reachable {:.0}% of the way: {source}", fraction * 100.0)
            }
            PlanError::StartMismatch { jump_rad } => write!(
                f,
                "straight line's start pose is {:.1} deg (in some joint) from the arm's configuration: plan from \
                 where the arm is",
                jump_rad.to_degrees()
            ),
            PlanError::Discontinuous { fraction, at_mm, joint, jump_rad } => write!(
                f,
                "straight line needs a {:.1} deg jump of q{} at ({:.1}, {:.1}, {:.1}) mm, {:.0}% of the way: \
                 a singularity or a change of posture lies on it",
                jump_rad.to_degrees(),
                joint + 1,
                at_mm.x,
                at_mm.y,
                at_mm.z,
                fraction * 100.0
            ),
        }
    }
}

impl std::error::Error for PlanError {}

/// Number of geometry samples taken along a task-space line to find its joint-space path and its peaks.
const LINE_SAMPLES: usize = 256;

/// The shape of a move: joint positions as a function of progress s in [0, 1].
#[derive(Clone, Debug, PartialEq)]
enum Path {
    /// Straight in joint space.
    Joint { from: Joints, to: Joints },
    /// Straight in task space, through IK; `samples` is q at tau = k / LINE_SAMPLES, seeding each IK call.
    Line { from: Pose, to: Pose, kin: Kinematics, samples: Vec<Joints> },
}

/// A time-scaled move from rest to rest.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    path: Path,
    profile: Profile,
    duration_s: f64,
}

/// Shortest duration whose peaks stay within limits, given per-joint peak |dq/dtau| (for T = 1) and
/// peak |d2q/dtau2|: velocity scales as 1/T and acceleration as 1/T^2.
fn shortest_duration(peak_v: [f64; 4], peak_a: [f64; 4], limits: &MotionLimits) -> f64 {
    (0..4)
        .map(|i| {
            let tv = peak_v[i] / limits.velocity_rad_s[i];
            let ta = (peak_a[i] / limits.acceleration_rad_s2[i]).sqrt();
            tv.max(ta)
        })
        .fold(0.0, f64::max)
}

impl Trajectory {
    /// A rest-to-rest move straight in joint space, in the shortest time the limits allow (at least `min_s`).
    pub fn joint(from: Joints, to: Joints, profile: Profile, limits: &MotionLimits, min_s: f64) -> Self {
        let d = [0, 1, 2, 3].map(|i| (to.0[i] - from.0[i]).abs());
        let duration = shortest_duration(
            d.map(|x| x * profile.peak_velocity()),
            d.map(|x| x * profile.peak_acceleration()),
            limits,
        );
        Trajectory { path: Path::Joint { from, to }, profile, duration_s: duration.max(min_s) }
    }

    /// A rest-to-rest straight line of the grasp point (and linear pitch change) from `from` to `to`, starting in
    /// configuration `start` (which should solve `from`), in the shortest time the limits allow (at least `min_s`).
    ///
    /// The joint path is solved by IK at `LINE_SAMPLES` + 1 instants evenly spaced in normalised time tau, each
    /// seeded by the last; with tau = t / T, dq/dt = (dq/dtau) / T and d2q/dt2 = (d2q/dtau2) / T^2, so T follows
    /// exactly from the peaks of the finite differences, with 1% margin for the sampling.
    pub fn line(
        kin: &Kinematics,
        start: Joints,
        from: Pose,
        to: Pose,
        profile: Profile,
        limits: &MotionLimits,
        min_s: f64,
    ) -> Result<Self, PlanError> {
        let n = LINE_SAMPLES;
        let samples = solve_line(kin, start, &from, &to, (0..=n).map(|k| profile.eval(k as f64 / n as f64)[0]))?;
        let h = 1.0 / n as f64;
        let mut peak_v = [0.0f64; 4];
        let mut peak_a = [0.0f64; 4];
        // At the ends the move is at rest; its acceleration there is dq/ds * s''(0) (non-zero for the cubic).
        let (s1, s_last) = (profile.eval(h)[0], profile.eval(1.0 - h)[0]);
        let end_accel = profile.eval(0.0)[2].abs();
        for j in 0..4 {
            let start_slope = (samples[1].0[j] - samples[0].0[j]) / s1;
            let end_slope = (samples[n].0[j] - samples[n - 1].0[j]) / (1.0 - s_last);
            peak_a[j] = start_slope.abs().max(end_slope.abs()) * end_accel;
            for k in 1..n {
                let (a, b, c) = (samples[k - 1].0[j], samples[k].0[j], samples[k + 1].0[j]);
                peak_v[j] = peak_v[j].max(((c - a) / (2.0 * h)).abs());
                peak_a[j] = peak_a[j].max(((c - 2.0 * b + a) / (h * h)).abs());
            }
        }
        let duration = shortest_duration(peak_v.map(|v| v * 1.01), peak_a.map(|a| a * 1.01), limits);
        Ok(Trajectory { path: Path::Line { from, to, kin: *kin, samples }, profile, duration_s: duration.max(min_s) })
    }

    /// The move's duration (s).
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// Joint positions at normalised time tau in [0, 1].
    fn at(&self, tau: f64) -> Joints {
        let tau = tau.clamp(0.0, 1.0);
        let s = self.profile.eval(tau)[0];
        match &self.path {
            Path::Joint { from, to } => from.lerp(to, s),
            Path::Line { from, to, kin, samples } => {
                let x = tau * LINE_SAMPLES as f64;
                let k = (x.floor() as usize).min(LINE_SAMPLES - 1);
                let between = samples[k].lerp(&samples[k + 1], x - k as f64);
                // Every sample solved at planning time; an instant between two of them that does not (at the very
                // edge of the workspace) takes the joint-space interpolation of its neighbours instead.
                kin.ik(&lerp_pose(from, to, s), &between).unwrap_or(between)
            }
        }
    }

    /// The setpoint at time t (clamped to the move); its velocity by a central difference in time.
    pub fn sample(&self, t_s: f64) -> Setpoint {
        let t = t_s.clamp(0.0, self.duration_s);
        if self.duration_s <= 0.0 {
            return Setpoint { t_s: t, joints: self.at(1.0), velocity: Joints::default() };
        }
        let tau = t / self.duration_s;
        // dq/dt = dq/ds * s'(tau) / T: the path's slope by a difference quotient, the profile's rate exactly, so
        // the velocity is exactly zero at both ends.
        let eps = 1e-5;
        let (lo, hi) = ((tau - eps).max(0.0), (tau + eps).min(1.0));
        let ds = self.profile.eval(hi)[0] - self.profile.eval(lo)[0];
        let rate = self.profile.eval(tau)[1] / self.duration_s;
        let (a, b) = (self.at(lo), self.at(hi));
        let velocity = Joints(std::array::from_fn(|i| if ds > 0.0 { (b.0[i] - a.0[i]) / ds * rate } else { 0.0 }));
        Setpoint { t_s: t, joints: self.at(tau), velocity }
    }

    /// Setpoints at a fixed control rate, from t = 0 to the end inclusive (the last one exactly at the target).
    pub fn sample_at_rate(&self, rate_hz: f64) -> Vec<Setpoint> {
        let dt = 1.0 / rate_hz;
        let n = (self.duration_s / dt).ceil() as usize;
        (0..=n).map(|k| self.sample((k as f64 * dt).min(self.duration_s))).collect()
    }
}

/// The joint path of a straight line of the grasp point (and linear pitch change) from `from` to `to`, starting in
/// configuration `start` (which should solve `from`): q at `n` + 1 evenly spaced points of it, for
/// [`time_optimal`].
pub fn line_path(kin: &Kinematics, start: Joints, from: &Pose, to: &Pose, n: usize) -> Result<Vec<Joints>, PlanError> {
    solve_line(kin, start, from, to, (0..=n).map(|k| k as f64 / n as f64))
}

/// q along the line from `from` to `to` at each fraction of `fractions` (increasing from 0, closely spaced), each
/// IK call seeded by the last solution, from `start`.
fn solve_line(
    kin: &Kinematics,
    start: Joints,
    from: &Pose,
    to: &Pose,
    fractions: impl Iterator<Item = f64>,
) -> Result<Vec<Joints>, PlanError> {
    let mut samples = Vec::new();
    let mut prev = start;
    for s in fractions {
        let pose = lerp_pose(from, to, s);
        let q = kin.ik(&pose, &prev).map_err(|source| PlanError::Unreachable { fraction: s, source })?;
        // A smooth line moves no joint by anything near 0.1 rad in 1/256 of it.
        let (joint, jump) =
            (0..4).map(|j| (j, (q.0[j] - prev.0[j]).abs())).fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
        if samples.is_empty() && jump > 1e-6 {
            return Err(PlanError::StartMismatch { jump_rad: jump });
        }
        if !samples.is_empty() && jump > 0.1 {
            return Err(PlanError::Discontinuous { fraction: s, at_mm: pose.position_mm, joint, jump_rad: jump });
        }
        samples.push(q);
        prev = q;
    }
    Ok(samples)
}

/// Linear interpolation between two poses (`s` = 0 at `a`, 1 at `b`).
pub fn lerp_pose(a: &Pose, b: &Pose, s: f64) -> Pose {
    Pose {
        position_mm: a.position_mm + (b.position_mm - a.position_mm) * s,
        pitch_rad: a.pitch_rad + (b.pitch_rad - a.pitch_rad) * s,
    }
}

/// The fastest timing of a geometric joint path within the limits: `path` is q at evenly spaced progress s = k / n
/// (k = 0..=n), from rest to rest; setpoints at `rate_hz` (the last one exactly at the path's end).
///
/// Time-optimal parameterisation by phase-plane integration: with x = (ds/dt)^2, every joint's speed
/// |q'(s)| sqrt(x) <= v and acceleration |q'(s) s'' + q''(s) x| <= a bound x at each grid point; a forward pass
/// accelerates as hard as the limits allow from rest, a backward pass brakes as hard as they allow into rest, and
/// the lower of the two is the profile (bang-bang in s'', so the acceleration jumps where a limit changes). Where the
/// path bends, the most s'' the limits allow may be negative (the bend's own acceleration leaves no room to keep the
/// speed): the forward pass then slows down, and the backward pass likewise speeds up where the least s'' is positive.
/// `limits` should carry a margin for the grid: the constraints hold exactly at its points only (between them, on
/// a curved joint path, the acceleration sampled at the control rate was seen up to 6% over).
pub fn time_optimal(path: &[Joints], limits: &MotionLimits, rate_hz: f64) -> Vec<Setpoint> {
    time_optimal_along(path, limits, rate_hz, &Progress::UNLIMITED)
}

/// Limits on the progress along a path itself, beyond the joints' own, in path lengths (for a straight line L mm long,
/// v mm/s is v / L): its top speed, and a lower one over its first stretch (a push's fingers meeting the ball); how
/// hard it may speed up, and how hard it may slow down (a pushed ball rolls on past fingers that stop harder than it
/// slows by itself).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Progress {
    /// Top speed (per s).
    pub speed_per_s: f64,
    /// No faster than `start_speed_per_s` up to this share of the path (0..=1).
    pub start_until: f64,
    pub start_speed_per_s: f64,
    /// Speeding up and slowing down (per s^2).
    pub acceleration_per_s2: f64,
    pub braking_per_s2: f64,
}

impl Progress {
    /// No limit but the joints'.
    pub const UNLIMITED: Progress = Progress {
        speed_per_s: f64::INFINITY,
        start_until: 0.0,
        start_speed_per_s: f64::INFINITY,
        acceleration_per_s2: f64::INFINITY,
        braking_per_s2: f64::INFINITY,
    };
}

/// [`time_optimal`], the progress along the path also within `along`: where that is what binds, a trapezoid (up at
/// its acceleration, at its speed, down at its braking) instead of a polynomial whose mean speed is about half its
/// peak.
pub fn time_optimal_along(path: &[Joints], limits: &MotionLimits, rate_hz: f64, along: &Progress) -> Vec<Setpoint> {
    let n = path.len().saturating_sub(1);
    if n == 0 {
        return path.iter().map(|q| Setpoint { t_s: 0.0, joints: *q, velocity: Joints::default() }).collect();
    }
    let h = 1.0 / n as f64;
    // dq/ds and d2q/ds2 at every grid point (one-sided at the ends).
    let d1: Vec<[f64; 4]> = (0..=n)
        .map(|k| {
            let (a, b) = (k.saturating_sub(1), (k + 1).min(n));
            std::array::from_fn(|j| (path[b].0[j] - path[a].0[j]) / ((b - a) as f64 * h))
        })
        .collect();
    let d2: Vec<[f64; 4]> = (0..=n)
        .map(|k| {
            if n < 2 {
                return [0.0; 4];
            }
            let m = k.clamp(1, n - 1);
            std::array::from_fn(|j| (path[m + 1].0[j] - 2.0 * path[m].0[j] + path[m - 1].0[j]) / (h * h))
        })
        .collect();
    // The range of s'' the acceleration limits allow at grid point k with x = s'^2 (empty if lo > hi).
    let accel_range = |k: usize, x: f64| -> (f64, f64) {
        (0..4).fold((-along.braking_per_s2, along.acceleration_per_s2), |(lo, hi), j| {
            let (a, b, c) = (limits.acceleration_rad_s2[j], d1[k][j], d2[k][j] * x);
            if b.abs() < 1e-12 {
                return (lo, hi);
            }
            let (l, u) = ((-a - c) / b, (a - c) / b);
            (lo.max(l.min(u)), hi.min(l.max(u)))
        })
    };
    // The highest x at each point: the speed limits, then as high as the acceleration limits leave s'' a range.
    let x_max: Vec<f64> = (0..=n)
        .map(|k| {
            let top = if k as f64 * h <= along.start_until { along.start_speed_per_s } else { along.speed_per_s };
            let by_speed = (0..4)
                .filter(|&j| d1[k][j].abs() > 1e-12)
                .map(|j| (limits.velocity_rad_s[j] / d1[k][j]).powi(2))
                .fold(along.speed_per_s.min(top).powi(2), f64::min);
            let feasible = |x: f64| {
                let (lo, hi) = accel_range(k, x);
                lo <= hi
            };
            if feasible(by_speed) {
                return by_speed;
            }
            let (mut lo, mut hi) = (0.0, by_speed.min(1e9));
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if feasible(mid) {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            lo
        })
        .collect();
    let mut x = vec![0.0; n + 1];
    // Each step's s'' within the limits at both of its ends (a few rounds: the far end's range depends on x there).
    for k in 0..n {
        let mut next = x_max[k + 1];
        for _ in 0..4 {
            let up = accel_range(k, x[k]).1.min(accel_range(k + 1, next).1);
            next = (x[k] + 2.0 * h * up).clamp(0.0, x_max[k + 1]);
        }
        x[k + 1] = next;
    }
    x[n] = 0.0;
    for k in (0..n).rev() {
        let mut before = x[k];
        for _ in 0..4 {
            let down = accel_range(k + 1, x[k + 1]).0.max(accel_range(k, before).0);
            before = x[k].min(x[k + 1] - 2.0 * h * down).max(0.0);
        }
        x[k] = before;
    }
    // The time at each grid point, s'' constant between them.
    let mut t = vec![0.0; n + 1];
    for k in 0..n {
        let v = x[k].sqrt() + x[k + 1].sqrt();
        t[k + 1] = t[k] + if v > 0.0 { 2.0 * h / v } else { 0.0 };
    }
    let total = t[n];
    let dt = 1.0 / rate_hz;
    let steps = (total / dt).ceil() as usize;
    let mut k = 0;
    (0..=steps)
        .map(|m| {
            let at = (m as f64 * dt).min(total);
            while k + 1 < n && t[k + 1] < at {
                k += 1;
            }
            let span = t[k + 1] - t[k];
            let u = (x[k + 1] - x[k]) / (2.0 * h);
            let tau = (at - t[k]).clamp(0.0, span);
            let rate = x[k].sqrt() + u * tau;
            let f = if span > 0.0 { ((x[k].sqrt() * tau + 0.5 * u * tau * tau) / h).clamp(0.0, 1.0) } else { 1.0 };
            let joints = if m == steps { path[n] } else { path[k].lerp(&path[k + 1], f) };
            let velocity = Joints(std::array::from_fn(|j| (path[k + 1].0[j] - path[k].0[j]) / h * rate.max(0.0)));
            Setpoint { t_s: at, joints, velocity: if m == steps { Joints::default() } else { velocity } }
        })
        .collect()
}
