//! Polynomial segments, time scaling to limits, and sampling at the control rate.

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use sorter::kinematics::{Joints, Kinematics, Pose};
use sorter::trajectory::{line_path, time_optimal, MotionLimits, Polynomial, Profile, Setpoint, Trajectory};

const LIMITS: MotionLimits =
    MotionLimits { velocity_rad_s: [4.8, 4.0, 3.0, 4.8], acceleration_rad_s2: [20.0, 15.0, 25.0, 30.0] };

/// Peak |velocity| and |acceleration| per joint, by finite differences of positions sampled at 10 kHz.
fn measured_peaks(t: &Trajectory) -> ([f64; 4], [f64; 4]) {
    let dt = 1e-4;
    let n = (t.duration_s() / dt) as usize;
    let q: Vec<Joints> = (0..=n).map(|k| t.sample(k as f64 * dt).joints).collect();
    let mut v = [0.0f64; 4];
    let mut a = [0.0f64; 4];
    for k in 1..n {
        for j in 0..4 {
            v[j] = v[j].max(((q[k + 1].0[j] - q[k - 1].0[j]) / (2.0 * dt)).abs());
            a[j] = a[j].max(((q[k + 1].0[j] - 2.0 * q[k].0[j] + q[k - 1].0[j]) / (dt * dt)).abs());
        }
    }
    (v, a)
}

fn assert_within(t: &Trajectory, limits: &MotionLimits, tight_somewhere: bool) {
    let (v, a) = measured_peaks(t);
    let mut tightest = 0.0f64;
    for j in 0..4 {
        assert!(
            v[j] <= limits.velocity_rad_s[j] * 1.001,
            "joint {j}: velocity {} > {}",
            v[j],
            limits.velocity_rad_s[j]
        );
        assert!(
            a[j] <= limits.acceleration_rad_s2[j] * 1.01,
            "joint {j}: acceleration {} > {}",
            a[j],
            limits.acceleration_rad_s2[j]
        );
        tightest = tightest.max(v[j] / limits.velocity_rad_s[j]).max(a[j] / limits.acceleration_rad_s2[j]);
    }
    if tight_somewhere {
        // Shortest: some joint is at one of its limits (not needlessly slow).
        assert!(tightest > 0.97, "no joint near its limit: {tightest}");
    }
}

fn assert_rest_at_ends(samples: &[Setpoint], from: &Joints, to: &Joints) {
    let first = samples.first().unwrap();
    let last = samples.last().unwrap();
    assert!(first.joints.max_abs_diff(from) < 1e-9 && last.joints.max_abs_diff(to) < 1e-9);
    assert!(first.velocity.0.iter().chain(&last.velocity.0).all(|v| v.abs() < 1e-6), "{first:?} {last:?}");
}

#[test]
fn polynomials_meet_their_boundary_conditions() {
    let mut rng = SmallRng::seed_from_u64(5);
    for _ in 0..1000 {
        let mut r = || rng.gen_range(-3.0f64..3.0);
        let (start, end, t) = ([r(), r(), r()], [r(), r(), r()], 0.2 + r().abs());
        let q = Polynomial::quintic(start, end, t);
        let (a, b) = (q.eval(0.0), q.eval(t));
        for i in 0..3 {
            assert!((a[i] - start[i]).abs() < 1e-9 && (b[i] - end[i]).abs() < 1e-9, "{a:?} {b:?} vs {start:?} {end:?}");
        }
        let c = Polynomial::cubic(start[0], start[1], end[0], end[1], t);
        let (a, b) = (c.eval(0.0), c.eval(t));
        assert!((a[0] - start[0]).abs() < 1e-9 && (a[1] - start[1]).abs() < 1e-9);
        assert!((b[0] - end[0]).abs() < 1e-9 && (b[1] - end[1]).abs() < 1e-9);
    }
}

#[test]
fn profile_peaks_are_exact() {
    for p in [Profile::Cubic, Profile::Quintic] {
        let (mut v, mut a) = (0.0f64, 0.0f64);
        for k in 0..=100_000 {
            let [_, sv, sa] = p.eval(k as f64 / 100_000.0);
            v = v.max(sv.abs());
            a = a.max(sa.abs());
        }
        assert!((v - p.peak_velocity()).abs() < 1e-6, "{p:?} velocity {v}");
        assert!((a - p.peak_acceleration()).abs() < 1e-3, "{p:?} acceleration {a}");
    }
}

#[test]
fn joint_moves_start_and_end_at_rest_and_are_as_fast_as_the_limits_allow() {
    let kin = Kinematics::default();
    let mut rng = SmallRng::seed_from_u64(6);
    for profile in [Profile::Quintic, Profile::Cubic] {
        for _ in 0..200 {
            let mut q = || Joints(std::array::from_fn(|i| rng.gen_range(kin.limits.min.0[i]..kin.limits.max.0[i])));
            let (from, to) = (q(), q());
            let t = Trajectory::joint(from, to, profile, &LIMITS, 0.0);
            let samples = t.sample_at_rate(100.0);
            assert_rest_at_ends(&samples, &from, &to);
            assert_within(&t, &LIMITS, true);
            // 100 Hz: consecutive samples 10 ms apart, the last exactly at the end.
            assert!((samples[1].t_s - 0.01).abs() < 1e-12);
            assert_eq!(samples.last().unwrap().t_s, t.duration_s());
            if profile == Profile::Quintic {
                let eps = 1e-5;
                let a0 = (t.sample(2.0 * eps).velocity.0[0] - t.sample(0.0).velocity.0[0]) / (2.0 * eps);
                assert!(a0.abs() < 1e-2, "quintic starts with acceleration {a0}");
            }
        }
    }
}

#[test]
fn a_zero_length_move_takes_the_minimum_time_and_stays_put() {
    let q = Joints::from_deg([10.0, 20.0, 30.0, 40.0]);
    let t = Trajectory::joint(q, q, Profile::Quintic, &LIMITS, 0.5);
    assert_eq!(t.duration_s(), 0.5);
    assert!(t.sample_at_rate(100.0).iter().all(|s| s.joints == q));
}

#[test]
fn task_space_lines_are_straight_within_limits_and_at_rest_at_the_ends() {
    let kin = Kinematics::default();
    let cases = [
        (Pose::new(200.0, 0.0, 80.0, 90.0), Pose::new(200.0, 0.0, 10.0, 90.0)),
        (Pose::new(150.0, -80.0, 40.0, 90.0), Pose::new(180.0, 120.0, 40.0, 70.0)),
        (Pose::new(120.0, 100.0, 100.0, 45.0), Pose::new(220.0, -50.0, 30.0, 80.0)),
    ];
    for (from, to) in cases {
        let start = kin.ik(&from, &Joints::default()).unwrap();
        let t = Trajectory::line(&kin, start, from, to, Profile::Quintic, &LIMITS, 0.0).unwrap();
        let samples = t.sample_at_rate(100.0);
        let end = kin.ik(&to, &samples[samples.len() - 2].joints).unwrap();
        assert_rest_at_ends(&samples, &start, &end);
        assert_within(&t, &LIMITS, true);
        // Every setpoint lies on the segment.
        let dir = (to.position_mm - from.position_mm).normalize();
        for s in &samples {
            let p = kin.fk(&s.joints).position_mm - from.position_mm;
            let off = (p - dir * p.dot(&dir)).norm();
            assert!(off < 1e-6, "{off} mm off the line at t = {}", s.t_s);
        }
    }
}

#[test]
fn a_line_through_unreachable_space_is_refused_with_where() {
    let kin = Kinematics::default();
    let from = Pose::new(200.0, 0.0, 40.0, 90.0);
    let start = kin.ik(&from, &Joints::default()).unwrap();
    // Straight up until the wrist cannot bend far enough.
    let to = Pose::new(200.0, 0.0, 300.0, 90.0);
    let msg = Trajectory::line(&kin, start, from, to, Profile::Quintic, &LIMITS, 0.0).unwrap_err().to_string();
    assert!(msg.contains("is not reachable") && msg.contains("% of the way") && msg.contains("q4 ="), "{msg}");
    // Out through the stretched-elbow singularity: joint speed would grow without bound.
    let to = Pose::new(350.0, 0.0, 40.0, 90.0);
    let msg = Trajectory::line(&kin, start, from, to, Profile::Quintic, &LIMITS, 0.0).unwrap_err().to_string();
    assert!(msg.contains("a singularity or a change of posture"), "{msg}");
}

#[test]
fn a_line_from_a_configuration_that_is_not_at_its_start_is_refused() {
    let kin = Kinematics::default();
    let from = Pose::new(200.0, 0.0, 40.0, 90.0);
    let elsewhere = kin.ik(&Pose::new(150.0, 50.0, 40.0, 90.0), &Joints::default()).unwrap();
    let e = Trajectory::line(&kin, elsewhere, from, Pose::new(200.0, 0.0, 10.0, 90.0), Profile::Quintic, &LIMITS, 0.0)
        .unwrap_err();
    assert!(e.to_string().contains("plan from where the arm is"), "{e}");
}

/// Peak |velocity| and |acceleration| per joint of setpoints, by finite differences over their times (the last
/// step may be shorter than the others).
fn setpoint_peaks(s: &[Setpoint]) -> ([f64; 4], [f64; 4]) {
    let (mut v, mut a) = ([0.0f64; 4], [0.0f64; 4]);
    let rate = |k: usize, j: usize| (s[k].joints.0[j] - s[k - 1].joints.0[j]) / (s[k].t_s - s[k - 1].t_s);
    for k in 1..s.len() {
        for j in 0..4 {
            v[j] = v[j].max(rate(k, j).abs());
            if k + 1 < s.len() {
                a[j] = a[j].max((2.0 * (rate(k + 1, j) - rate(k, j)) / (s[k + 1].t_s - s[k - 1].t_s)).abs());
            }
        }
    }
    (v, a)
}

#[test]
fn time_optimal_timing_is_within_limits_at_rest_at_the_ends_and_faster_than_the_quintic() {
    let rate = 1000.0;
    // A long joint move (speed-limited: accelerate, cruise, brake) and a short one (never reaches the speed).
    for (to, cruise) in [(Joints([1.5, -0.8, 0.6, 0.4]), true), (Joints([0.1, 0.05, 0.0, -0.05]), false)] {
        let from = Joints::default();
        let path: Vec<Joints> = (0..=64).map(|k| from.lerp(&to, f64::from(k) / 64.0)).collect();
        let s = time_optimal(&path, &LIMITS, rate);
        assert_rest_at_ends(&s, &from, &to);
        let (v, a) = setpoint_peaks(&s);
        for j in 0..4 {
            assert!(v[j] <= LIMITS.velocity_rad_s[j] * 1.001, "joint {j}: {} rad/s", v[j]);
            assert!(a[j] <= LIMITS.acceleration_rad_s2[j] * 1.02, "joint {j}: {} rad/s2", a[j]);
        }
        // The exact time-optimal duration for the limiting joint (0: 1.5 rad at 4.8 rad/s, 20 rad/s2).
        let d = (to.0[0] - from.0[0]).abs();
        let (vm, am) = (LIMITS.velocity_rad_s[0], LIMITS.acceleration_rad_s2[0]);
        let best = if cruise { d / vm + vm / am } else { 2.0 * (d / am).sqrt() };
        let took = s.last().unwrap().t_s;
        assert!((took - best).abs() < 0.01, "{took} s against {best} s");
        let quintic = Trajectory::joint(from, to, Profile::Quintic, &LIMITS, 0.0).duration_s();
        assert!(took < 0.9 * quintic, "{took} s against the quintic's {quintic} s");
    }
    // A straight line of the grasp point at the control rate (the path is linear between its solved points, so a
    // much finer sampling sees its curvature at those points only): within the limits, on the line, at rest at
    // both ends.
    let kin = Kinematics::default();
    let (from, to) = (Pose::new(150.0, -80.0, 40.0, 90.0), Pose::new(180.0, 120.0, 40.0, 70.0));
    let start = kin.ik(&from, &Joints::default()).unwrap();
    let s = time_optimal(&line_path(&kin, start, &from, &to, 256).unwrap(), &LIMITS, 100.0);
    let end = s.last().unwrap().joints;
    assert_rest_at_ends(&s, &start, &end);
    assert!((kin.fk(&end).position_mm - to.position_mm).norm() < 1e-6);
    let (v, a) = setpoint_peaks(&s);
    for j in 0..4 {
        assert!(v[j] <= LIMITS.velocity_rad_s[j] * 1.01, "joint {j}: {} rad/s", v[j]);
        assert!(a[j] <= LIMITS.acceleration_rad_s2[j] * 1.07, "joint {j}: {} rad/s2", a[j]);
    }
    let dir = (to.position_mm - from.position_mm).normalize();
    for p in &s {
        let off = kin.fk(&p.joints).position_mm - from.position_mm;
        assert!((off - dir * off.dot(&dir)).norm() < 0.1, "{off:?} off the line");
    }
    let quintic = Trajectory::line(&kin, start, from, to, Profile::Quintic, &LIMITS, 0.0).unwrap().duration_s();
    assert!(s.last().unwrap().t_s < quintic, "{} s against the quintic's {quintic} s", s.last().unwrap().t_s);
}
