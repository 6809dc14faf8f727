//! FK, IK, Jacobian and trajectory sampling speed (targets: IK <= 1 us, FK <= 0.3 us).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use sorter::kinematics::{Joints, Kinematics, Pose};
use sorter::trajectory::{MotionLimits, Profile, Trajectory};

fn benches(c: &mut Criterion) {
    let kin = Kinematics::default();
    let q = Joints::from_deg([20.0, 10.0, 15.0, 40.0]);
    let pose = kin.fk(&q);
    c.bench_function("fk", |b| b.iter(|| kin.fk(black_box(&q))));
    c.bench_function("fk_all_frames", |b| b.iter(|| kin.frames(black_box(&q))));
    c.bench_function("ik", |b| b.iter(|| kin.ik(black_box(&pose), black_box(&q)).unwrap()));
    c.bench_function("jacobian", |b| b.iter(|| kin.jacobian(black_box(&q))));
    c.bench_function("manipulability", |b| b.iter(|| kin.manipulability(black_box(&q))));
    let limits = MotionLimits { velocity_rad_s: [4.8; 4], acceleration_rad_s2: [20.0; 4] };
    let to = Joints::from_deg([-60.0, 30.0, 20.0, 60.0]);
    let joint = Trajectory::joint(q, to, Profile::Quintic, &limits, 2.0);
    assert!((joint.duration_s() - 2.0).abs() < 1e-12);
    c.bench_function("quintic_2s_at_100hz", |b| b.iter(|| black_box(&joint).sample_at_rate(100.0)));
    let (from, down) = (Pose::new(200.0, 0.0, 80.0, 90.0), Pose::new(200.0, 0.0, 10.0, 90.0));
    let start = kin.ik(&from, &Joints::default()).unwrap();
    c.bench_function("line_plan", |b| {
        b.iter(|| Trajectory::line(&kin, start, black_box(from), down, Profile::Quintic, &limits, 0.0).unwrap())
    });
    let line = Trajectory::line(&kin, start, from, down, Profile::Quintic, &limits, 2.0).unwrap();
    c.bench_function("line_2s_at_100hz", |b| b.iter(|| black_box(&line).sample_at_rate(100.0)));
}

criterion_group!(kinematics, benches);
criterion_main!(kinematics);
