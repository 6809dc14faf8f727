//! A pick's blended moves, as the planner hands them to the arm: the approach runs into the descent and the lift into
//! the carry without stopping, the last and first `STRAIGHT_MM` of them the grasp point's straight vertical line, and
//! every setpoint within the motion limits at the control rate; and a push's stroke at its speed, the way up from it
//! over the pushed ball, the fingers opening on it, and that ball's pick straight down from there. Pure planning, no simulator: 80 picks in about 0.3 s.

mod common;

use nalgebra::Point3;
use sorter::cell::plan::{PickPlan, Planner};
use sorter::cell::tuning::{
    FINGER_ROOM_MM, PUSH_CONTACT_MM_S, PUSH_GAP_MM, PUSH_LANDING_MM, PUSH_SPEED_UP_MM_S2, PUSH_TOP_MM_S,
    ROUND_BELOW_MM, STRAIGHT_MM,
};
use sorter::config::Config;
use sorter::kinematics::Joints;
use sorter::solids::fingers::hand_fingers;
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

/// The shortest time (s) a stroke `length_mm` long takes at the push's limits, the joints' aside: up to
/// PUSH_CONTACT_MM_S at PUSH_SPEED_UP_MM_S2, on at that speed to `contact_mm`, then up again at most to PUSH_TOP_MM_S
/// and down to rest braking at `brake_mm_s2`.
fn fastest_stroke_s(length_mm: f64, contact_mm: f64, brake_mm_s2: f64) -> f64 {
    let (vc, up) = (PUSH_CONTACT_MM_S, PUSH_SPEED_UP_MM_S2);
    let reach_s = vc / up + (contact_mm - vc * vc / (2.0 * up)) / vc;
    // From vc at contact_mm: up to v and down to rest within the rest of the stroke (capped at the top speed).
    let rest_mm = length_mm - contact_mm;
    let peak = ((rest_mm + vc * vc / (2.0 * up)) / (1.0 / (2.0 * up) + 1.0 / (2.0 * brake_mm_s2))).sqrt();
    let v = peak.min(PUSH_TOP_MM_S);
    let cruise_mm = rest_mm - (v * v - vc * vc) / (2.0 * up) - v * v / (2.0 * brake_mm_s2);
    reach_s + (v - vc) / up + cruise_mm / v + v / brake_mm_s2
}

/// The grasp point (robot frame, mm) at each of `s`.
fn grasp_points(planner: &Planner, s: &[Setpoint]) -> Vec<Point3<f64>> {
    s.iter().map(|p| planner.grasp_point(&p.joints)).collect()
}

#[test]
fn a_push_holds_its_speed_along_the_stroke_and_opens_the_fingers_on_the_way_up_once_clear() {
    let config = common::config();
    let planner = Planner::new(&config);
    let dt = 1.0 / config.motion.control_rate_hz;
    for at in [[160.0, 20.0, 10.0], [120.0, -60.0, 10.0], [200.0, 90.0, 10.0]] {
        let ball = planner.obstacle(Kind::Ball, Point3::from(at));
        // A neighbour touching it across the fingers' closing direction: neither can be picked without a push.
        let across = Planner::closing_direction(&ball.center_mm) * 20.0;
        let neighbour = planner.obstacle(Kind::Ball, ball.center_mm + nalgebra::Vector3::new(across.x, across.y, 0.0));
        let plan = planner.plan_push(planner.park(), &ball, &[neighbour]).expect("a push");
        // Along the stroke: meeting the ball no faster than PUSH_CONTACT_MM_S (over its first PUSH_GAP_MM and
        // FINGER_ROOM_MM), then speeding up no harder than PUSH_SPEED_UP_MM_S2 and braking no harder than
        // cell.push_brake_mm_s2 (1% for the joint-space interpolation between the line's samples; 5% for the
        // difference quotients), taking as long as that profile: no longer than the fastest one by 30 ms.
        let p = grasp_points(&planner, &plan.push);
        let along: Vec<f64> = p.iter().map(|q| (q - p[0]).norm()).collect();
        let v: Vec<f64> = p.windows(2).map(|w| (w[1] - w[0]).norm() / dt).collect();
        let contact_mm = PUSH_GAP_MM + FINGER_ROOM_MM;
        let at_contact =
            v.iter().zip(&along[1..]).filter(|(_, s)| **s <= contact_mm).map(|(v, _)| *v).fold(0.0, f64::max);
        assert!(at_contact <= PUSH_CONTACT_MM_S * 1.01, "{at_contact:.2} mm/s meeting the ball at {at:?}");
        let top_v = v.iter().copied().fold(0.0, f64::max);
        assert!(top_v <= PUSH_TOP_MM_S * 1.01 && top_v > 1.5 * PUSH_CONTACT_MM_S, "{top_v:.2} mm/s at {at:?}");
        let dv: Vec<f64> = v.windows(2).map(|w| (w[1] - w[0]) / dt).collect();
        let (up, brake) = (dv.iter().copied().fold(0.0, f64::max), -dv.iter().copied().fold(0.0, f64::min));
        assert!(up <= PUSH_SPEED_UP_MM_S2 * 1.05, "{up:.1} mm/s^2 speeding up at {at:?}");
        assert!(brake <= config.cell.push_brake_mm_s2 * 1.05, "{brake:.1} mm/s^2 braking at {at:?}");
        let length_mm = along[along.len() - 1];
        let took_s = plan.push.last().unwrap().t_s;
        let fastest_s = fastest_stroke_s(length_mm, contact_mm, config.cell.push_brake_mm_s2);
        assert!(
            took_s >= fastest_s - 0.01 && took_s < fastest_s + 0.03,
            "{took_s:.3} s, not {fastest_s:.3} s at {at:?}"
        );
        // The fingers open on the way up for the ball's pick where they are clear of it where it landed (and of the
        // neighbour), not before: opened at the bottom, a finger would be in it.
        let k = plan.open_at.expect("the fingers open on the way up");
        let opening_mm = config.gripper.opening_mm(plan.open_deg);
        let wanted_mm = 2.0 * config.objects.ball_radius_mm + config.cell.grasp_clearance_mm;
        assert!((opening_mm - wanted_mm).abs() < 0.5, "{opening_mm:.1} mm");
        let landed = planner.obstacle(Kind::Ball, plan.to_mm).grown(PUSH_LANDING_MM);
        let meets = |s: &Setpoint| {
            hand_fingers(planner.kinematics(), &s.joints, opening_mm)
                .iter()
                .any(|f| [landed, neighbour].iter().any(|o| f.grown(FINGER_ROOM_MM).meets(&o.shape, &o.center_mm)))
        };
        assert!(k > 0 && meets(&plan.lift[0]), "opened at the bottom the fingers meet nothing at {at:?}");
        assert!(!plan.lift[k..].iter().any(meets), "a finger opened at setpoint {k} meets the ball at {at:?}");
        // The way up ends right above where the ball landed, no higher than a pick's straight descent is long, and
        // once off the ball's side the closed fingers keep off it; its pick goes straight down from there.
        let up = grasp_points(&planner, &plan.lift);
        let top = up[up.len() - 1];
        assert!((top - plan.to_mm).xy().norm() < 0.5, "the lift ends at {top:?}, the ball at {:?}", plan.to_mm);
        let high_mm = top.z - plan.to_mm.z;
        assert!(
            high_mm > 2.0 * config.objects.ball_radius_mm - 1.0 && high_mm <= STRAIGHT_MM + 1e-6,
            "{high_mm:.1} mm"
        );
        let closed_mm = config.gripper.opening_mm(config.gripper.closed_deg);
        let side = up.iter().take_while(|p| (*p - up[0]).xy().norm() < 0.5).count();
        let closed_meets = |s: &Setpoint| {
            hand_fingers(planner.kinematics(), &s.joints, closed_mm)
                .iter()
                .any(|f| f.meets(&landed.shape, &landed.center_mm))
        };
        assert!(!plan.lift[side..].iter().any(closed_meets), "closed fingers meet the ball over it at {at:?}");
        let room = [neighbour.grown(PUSH_LANDING_MM)];
        let pick =
            planner.plan_object(plan.lift[plan.lift.len() - 1].joints, "red", Kind::Ball, plan.to_mm, None, &room);
        let pick = pick.expect("the pushed ball's pick");
        assert_eq!(pick.durations_s()[0], 0.0, "an approach after the push at {at:?}");
        let down = grasp_points(&planner, &pick.to_grasp);
        assert!(down.iter().all(|p| (p - plan.to_mm).xy().norm() < 0.5), "not straight down at {at:?}");
    }
}
