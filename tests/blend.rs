//! A pick's blended moves, as the planner hands them to the arm: the approach runs into the descent and the lift into
//! the carry without stopping, the last and first `STRAIGHT_MM` of them the grasp point's straight vertical line, and
//! every setpoint within the motion limits at the control rate. Pure planning, no simulator: 80 picks in about 0.3 s.

mod common;

use nalgebra::Point3;
use sorter::cell::plan::{PickPlan, Planner};
use sorter::cell::tuning::{ROUND_BELOW_MM, STRAIGHT_MM};
use sorter::config::Config;
use sorter::kinematics::Joints;
use sorter::trajectory::Setpoint;
use sorter::vision::detect::Kind;

/// Grasp points over the board (robot frame, mm; a ball's centre), near and far, left and right.
const GRASPS: [[f64; 3]; 6] = [
    [160.0, 20.0, 10.0],
    [120.0, -60.0, 10.0],
    [200.0, 90.0, 10.0],
    [100.0, 110.0, 10.0],
    [230.0, -30.0, 10.0],
    [150.0, -120.0, 10.0],
];

/// Every pick of `GRASPS` for every colour, planned from park and from over each bin.
fn picks(config: &Config) -> Vec<(Point3<f64>, PickPlan)> {
    let planner = Planner::new(config);
    let mut starts = vec![planner.park()];
    let mut plans = Vec::new();
    for color in config.colors.iter().map(|c| c.name.clone()) {
        for g in GRASPS {
            let grasp = Point3::from(g);
            for from in starts.clone() {
                let plan = planner.plan_object(from, &color, Kind::Ball, grasp, None, &[]).expect("a pick");
                if !starts.iter().any(|s| s.max_abs_diff(&plan.over_bin) < 1e-9) {
                    starts.push(plan.over_bin);
                }
                plans.push((grasp, plan));
            }
        }
    }
    plans
}

/// Joint speeds and accelerations between consecutive setpoints at the control rate, starting and ending at rest.
fn rates(from: &Joints, s: &[Setpoint], dt: f64) -> (Vec<[f64; 4]>, Vec<[f64; 4]>) {
    let q: Vec<Joints> =
        std::iter::once(*from).chain(s.iter().map(|p| p.joints)).chain(s.last().map(|p| p.joints)).collect();
    let v: Vec<[f64; 4]> = q.windows(2).map(|w| std::array::from_fn(|j| (w[1].0[j] - w[0].0[j]) / dt)).collect();
    let a = v.windows(2).map(|w| std::array::from_fn(|j| (w[1][j] - w[0][j]) / dt)).collect();
    (v, a)
}

fn norm(v: &[f64; 4]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

#[test]
fn blended_picks_stop_only_at_the_grasp_and_the_bin_within_the_limits_and_straight_near_the_board() {
    let config = common::config();
    let kin = config.kinematics();
    let limits = config.motion_limits();
    let dt = 1.0 / config.motion.control_rate_hz;
    let plans = picks(&config);
    assert!(plans.len() >= 24, "{}", plans.len());
    let (mut peak_v, mut peak_a, mut slowest, mut off_line, mut join_a) =
        (0.0f64, 0.0f64, f64::INFINITY, 0.0f64, 0.0f64);
    for (grasp, plan) in &plans {
        let top_mm = grasp.z + STRAIGHT_MM;
        let from = plan.to_grasp[0].joints;
        for (start, moved, join) in [(from, &plan.to_grasp, plan.descend_at), (plan.grasp, &plan.to_bin, plan.carry_at)]
        {
            let (v, a) = rates(&start, moved, dt);
            for j in 0..4 {
                peak_v = peak_v.max(v.iter().map(|x| x[j].abs() / limits.velocity_rad_s[j]).fold(0.0, f64::max));
                peak_a = peak_a.max(a.iter().map(|x| x[j].abs() / limits.acceleration_rad_s2[j]).fold(0.0, f64::max));
            }
            // At rest only at the ends: through the join, and everywhere but the first and last tenth of a second,
            // the arm moves (the unblended plan stopped above the object).
            let inner = &v[10..v.len() - 10];
            let min_speed = inner.iter().map(norm).fold(f64::INFINITY, f64::min);
            slowest = slowest.min(min_speed);
            assert!(join > 10 && join + 10 < moved.len(), "join {join} of {}", moved.len());
            // Continuous at the join: the steps on either side of it differ by less than the acceleration limit.
            let jump: [f64; 4] = std::array::from_fn(|j| (v[join + 1][j] - v[join][j]).abs() / dt);
            join_a = join_a.max((0..4).map(|j| jump[j] / limits.acceleration_rad_s2[j]).fold(0.0, f64::max));
            // The straight part: the grasp point on the vertical through the grasp, at the grasp's pitch.
            let straight = if std::ptr::eq(moved, &plan.to_grasp) { &moved[join..] } else { &moved[..join] };
            for s in straight {
                let p = kin.fk(&s.joints);
                off_line = off_line.max((p.position_mm.xy() - grasp.xy().coords).norm());
                assert!((p.pitch_rad.to_degrees() - plan.pitch_deg).abs() < 0.01, "{p:?} {}", plan.pitch_deg);
                assert!(p.position_mm.z <= top_mm + 1e-6);
            }
            // The rounding stays above the straight part.
            let rounded = if std::ptr::eq(moved, &plan.to_grasp) { &moved[..join] } else { &moved[join..] };
            for s in rounded {
                assert!(kin.fk(&s.joints).position_mm.z >= top_mm - ROUND_BELOW_MM - 1e-6);
            }
        }
        let [approach, descend, lift, carry] = plan.durations_s();
        let total = plan.to_grasp.last().unwrap().t_s + plan.to_bin.last().unwrap().t_s;
        assert!((approach + descend + lift + carry - total).abs() < 1e-9);
        assert!([approach, descend, lift, carry].iter().all(|&t| t > 0.0));
    }
    eprintln!(
        "{} picks: peak speed {:.3}, peak acceleration {:.3} of the limits at the control rate; slowest inside a \
         move {:.3} rad/s; at the joins {:.3} of the acceleration limit; straight part within {:.4} mm of the vertical",
        plans.len(),
        peak_v,
        peak_a,
        slowest,
        join_a,
        off_line
    );
    assert!(join_a <= 1.0, "{join_a}");
    assert!(peak_v <= 1.0 && peak_a <= 1.0, "{peak_v} {peak_a}");
    assert!(slowest > 0.05, "{slowest}");
    assert!(off_line < 0.05, "{off_line}");
}
