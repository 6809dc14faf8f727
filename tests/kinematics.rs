//! Forward and inverse kinematics, the Jacobian and the singularity guard, checked against each other and
//! against the published numbers.

use nalgebra::{Vector3, Vector4};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use sorter::kinematics::{IkError, JointLimits, Joints, Kinematics, Pose, SingularityGuard};

fn kin() -> Kinematics {
    Kinematics::default()
}

/// The arm with every joint free to turn a full circle, to reach every IK branch.
fn unlimited() -> Kinematics {
    let pi = std::f64::consts::PI;
    Kinematics { limits: JointLimits { min: Joints([-pi; 4]), max: Joints([pi; 4]) }, ..kin() }
}

/// A random configuration within the joint limits whose arm stays above the table.
fn random_reachable(kin: &Kinematics, rng: &mut SmallRng) -> Joints {
    loop {
        let q = Joints(std::array::from_fn(|i| rng.gen_range(kin.limits.min.0[i]..=kin.limits.max.0[i])));
        if kin.refusal(&q).is_none() {
            return q;
        }
    }
}

#[test]
fn fk_at_zero_is_the_init_pose() {
    let pose = kin().fk(&Joints::default());
    assert!((pose.position_mm - Vector3::new(281.4, 0.0, 224.326)).norm() < 1e-9, "{pose:?}");
    assert!(pose.pitch_rad.abs() < 1e-12);
}

#[test]
fn fk_matches_the_dh_chain() {
    let k = kin();
    let mut rng = SmallRng::seed_from_u64(1);
    for _ in 0..1000 {
        let q = random_reachable(&k, &mut rng);
        let t = k.tool_transform(&q);
        let p = k.fk(&q).position_mm;
        assert!((Vector3::new(t[(0, 3)], t[(1, 3)], t[(2, 3)]) - p).norm() < 1e-9);
        let f = k.frames(&q);
        let lowest = f[3..].iter().map(|m| m[(2, 3)]).fold(f64::INFINITY, f64::min);
        assert!((k.lowest_point(&q).1 - lowest).abs() < 1e-9);
    }
}

#[test]
fn pitch_is_the_hand_angle_below_horizontal() {
    let k = kin();
    let mut rng = SmallRng::seed_from_u64(2);
    for _ in 0..1000 {
        let q = random_reachable(&k, &mut rng);
        let f = k.frames(&q);
        let (wrist, tool) = (f[4].fixed_view::<3, 1>(0, 3).into_owned(), f[5].fixed_view::<3, 1>(0, 3).into_owned());
        let hand = tool - wrist;
        // The angle below the horizontal, in the vertical plane through the grasp point, 0 pointing away from the base.
        let outward = Vector3::new(tool.x, tool.y, 0.0).normalize();
        let expected = (-hand.z).atan2(hand.dot(&outward));
        let got = k.fk(&q).pitch_rad;
        let d = (got - expected + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
        assert!(d.abs() < 1e-9, "q {:?}: pitch {} vs {}", q.to_deg(), got.to_degrees(), expected.to_degrees());
    }
}

#[test]
fn ik_round_trips_ten_thousand_random_poses() {
    let k = kin();
    let mut rng = SmallRng::seed_from_u64(3);
    let mut worst_mm = 0.0f64;
    let mut worst_pitch = 0.0f64;
    let mut same_joints = 0;
    let n = 20_000;
    for _ in 0..n {
        let q = random_reachable(&k, &mut rng);
        let pose = k.fk(&q);
        let solved = k.ik(&pose, &q).unwrap_or_else(|e| panic!("q {:?}: {e}", q.to_deg()));
        let back = k.fk(&solved);
        worst_mm = worst_mm.max((back.position_mm - pose.position_mm).norm());
        let dp = (back.pitch_rad - pose.pitch_rad).sin().abs();
        worst_pitch = worst_pitch.max(dp);
        if solved.max_abs_diff(&q) < 1e-6 {
            same_joints += 1;
        }
    }
    assert!(worst_mm < 1e-6, "worst position error {worst_mm:e} mm");
    assert!(worst_pitch < 1e-9, "worst pitch error {worst_pitch:e}");
    // The nearest solution to the configuration that made the pose is that configuration.
    assert!(same_joints as f64 >= 0.999 * n as f64, "only {same_joints} of {n} came back as the same joints");
}

#[test]
fn ik_gives_all_four_branches_and_each_solves_the_pose() {
    let k = unlimited();
    let target = Pose::new(150.0, 60.0, 80.0, 45.0);
    let candidates = k.ik_candidates(&target, &Joints::default()).unwrap();
    assert_eq!(candidates.len(), 4);
    for c in &candidates {
        let p = k.fk(&c.joints);
        assert!((p.position_mm - target.position_mm).norm() < 1e-9, "{}: {:?}", c.branch, p);
        assert!((p.pitch_rad - target.pitch_rad).abs() < 1e-9, "{}", c.branch);
    }
    let forward = candidates.iter().filter(|c| c.branch.base_forward).count();
    assert_eq!(forward, 2);
}

#[test]
fn ik_chooses_the_solution_nearest_the_current_configuration() {
    let k = unlimited();
    let target = Pose::new(150.0, 60.0, 80.0, 45.0);
    for c in k.ik_candidates(&target, &Joints::default()).unwrap() {
        let nudged = Joints(std::array::from_fn(|i| c.joints.0[i] + 0.05));
        let chosen = k.ik(&target, &nudged).unwrap();
        assert!(chosen.max_abs_diff(&c.joints) < 1e-12, "from near {} got {:?}", c.branch, chosen.to_deg());
    }
}

#[test]
fn reaching_over_the_back_uses_the_turned_base() {
    let k = kin();
    // Behind the base, hand down: the base turns to face it (q1 near 180) or turns around from 0.
    let target = Pose::new(-150.0, 10.0, 40.0, 90.0);
    let q = k.ik(&target, &Joints::default()).unwrap();
    let p = k.fk(&q);
    assert!((p.position_mm - target.position_mm).norm() < 1e-9);
    assert!((p.pitch_rad - target.pitch_rad).abs() < 1e-9);
}

#[test]
fn unreachable_targets_say_which_limit_with_numbers() {
    let k = kin();
    let far = k.ik(&Pose::new(600.0, 0.0, 100.0, 0.0), &Joints::default()).unwrap_err();
    assert!(matches!(far, IkError::OutOfReach { .. }));
    let msg = far.to_string();
    assert!(msg.starts_with("target (600, 0, 100) mm is out of reach"), "{msg}");
    assert!(msg.contains("387.6 mm"), "{msg}");

    let wrist = k.ik(&Pose::new(250.0, 100.0, 10.0, 90.0), &Joints::default()).unwrap_err();
    assert!(matches!(wrist, IkError::WristTooFar { .. }), "{wrist}");
    assert!(wrist.to_string().contains("254.2 mm"), "{wrist}");

    let below = k.ik(&Pose::new(200.0, 0.0, -5.0, 90.0), &Joints::default()).unwrap_err();
    assert!(below.to_string().contains("below the table"), "{below}");

    // Reachable in geometry, but q3 would have to fold past its limit.
    let folded = k.ik(&Pose::new(50.0, 0.0, 150.0, 0.0), &Joints::default()).unwrap_err();
    let msg = folded.to_string();
    assert!(matches!(folded, IkError::NoValidSolution { .. }), "{msg}");
    assert!(msg.contains("deg max") || msg.contains("deg min"), "{msg}");
    assert!(k.ik(&Pose::new(f64::NAN, 0.0, 0.0, 0.0), &Joints::default()).is_err());
}

#[test]
fn jacobian_matches_finite_differences_of_fk() {
    let k = kin();
    let mut rng = SmallRng::seed_from_u64(4);
    let h = 1e-6;
    for _ in 0..2000 {
        let q = random_reachable(&k, &mut rng);
        let j = k.jacobian(&q);
        for i in 0..4 {
            let (mut qp, mut qm) = (q, q);
            qp.0[i] += h;
            qm.0[i] -= h;
            let (tp, tm) = (k.tool_transform(&qp), k.tool_transform(&qm));
            let dp = (tp.fixed_view::<3, 1>(0, 3) - tm.fixed_view::<3, 1>(0, 3)) / (2.0 * h);
            // Angular velocity from the rotation's derivative: skew(w) = dR/dq * R^T.
            let dr = (tp.fixed_view::<3, 3>(0, 0) - tm.fixed_view::<3, 3>(0, 0)) / (2.0 * h);
            let w = dr * k.tool_transform(&q).fixed_view::<3, 3>(0, 0).transpose();
            let w = Vector3::new(w[(2, 1)], w[(0, 2)], w[(1, 0)]);
            for r in 0..3 {
                assert!((j[(r, i)] - dp[r]).abs() < 1e-4, "v row {r} col {i}: {} vs {}", j[(r, i)], dp[r]);
                assert!((j[(r + 3, i)] - w[r]).abs() < 1e-6, "w row {r} col {i}: {} vs {}", j[(r + 3, i)], w[r]);
            }
        }
    }
}

#[test]
fn tool_velocity_is_the_jacobian_times_joint_velocity_and_matches_motion() {
    let k = kin();
    let q = Joints::from_deg([20.0, 10.0, 15.0, 40.0]);
    let qd = Joints([0.3, -0.2, 0.1, 0.4]);
    let v = k.tool_velocity(&q, &qd);
    let dt = 1e-6;
    let q2 = Joints(std::array::from_fn(|i| q.0[i] + qd.0[i] * dt));
    let dp = (k.fk(&q2).position_mm - k.fk(&q).position_mm) / dt;
    assert!((dp - v.fixed_rows::<3>(0)).norm() < 1e-3, "{dp} vs {v}");
}

#[test]
fn manipulability_vanishes_at_singularities_and_the_guard_refuses_them() {
    let k = kin();
    let guard = SingularityGuard { threshold: 1e6, max_damping_mm: 133.4 };
    // Elbow straight: the forearm continues the upper arm (q3 = -beta).
    let straight = Joints::from_deg([0.0, 20.0, -79.3803, 10.0]);
    // Grasp point on the base axis: turning the base no longer moves it.
    let axis = unlimited().ik(&Pose::new(0.0, 0.0, 150.0, 90.0), &Joints::default()).unwrap();
    for q in [straight, axis] {
        let w = k.manipulability(&q);
        assert!(w < 1e3, "{:?}: {w:e}", q.to_deg());
        let e = guard.check(&k, &q).unwrap_err();
        assert!(e.to_string().contains("near a singularity"), "{e}");
    }
    let middle = Joints::from_deg([0.0, 20.0, 20.0, 40.0]);
    assert!(k.manipulability(&middle) > 1e8);
    assert!(guard.check(&k, &middle).is_ok());
}

#[test]
fn damped_least_squares_tracks_away_from_singularities_and_stays_bounded_at_them() {
    let k = kin();
    let guard = SingularityGuard { threshold: 1e6, max_damping_mm: 133.4 };
    let q = Joints::from_deg([10.0, 20.0, 20.0, 40.0]);
    let want = Vector4::new(30.0, -20.0, 10.0, 0.2);
    let dq = k.dls_joint_velocity(&q, &want, &guard);
    let v = k.tool_velocity(&q, &dq);
    let jt = k.task_jacobian(&q) * Vector4::from(dq.0);
    assert!((v.fixed_rows::<3>(0) - want.fixed_rows::<3>(0)).norm() < 1e-6);
    assert!((jt[3] / 133.4 - want.w).abs() < 1e-9);
    // At the stretched elbow, a velocity along the lost direction gives bounded joint speeds.
    let straight = Joints::from_deg([0.0, 20.0, -79.3803, 10.0]);
    let dq = k.dls_joint_velocity(&straight, &Vector4::new(50.0, 0.0, 0.0, 0.0), &guard);
    assert!(dq.0.iter().all(|v| v.is_finite() && v.abs() < 5.0), "{:?}", dq.0);
}

#[test]
fn ik_refuses_solutions_that_put_the_arm_under_the_table_naming_the_part() {
    let k = kin();
    // The grasp point is above the table, but reaching this far out, pointing up, drops the wrist below it.
    let e = k.ik(&Pose::new(300.0, 0.0, 5.0, -20.0), &Joints::default()).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("the wrist would be at z = -") && msg.contains("below the table"), "{msg}");
}

#[test]
fn not_a_number_is_outside_every_limit() {
    let k = kin();
    let q = Joints([f64::NAN, 0.0, 0.0, 0.0]);
    let v = k.limits.violation(&q).expect("NaN is refused");
    assert_eq!(v.to_string(), "q1 is not a number");
    assert!(k.refusal(&Joints([0.0, 0.0, 0.0, f64::NAN])).is_some());
}
