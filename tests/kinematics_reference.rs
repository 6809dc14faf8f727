//! Forward kinematics and the geometric Jacobian against two references written here, independently of
//! src/kinematics.rs: a plain product of the DH rows README publishes (Conventions), and the planar geometry of the
//! links (upper arm 128 mm up and 24 mm forward at q = 0, forearm and hand horizontal, positive q2..q4 tilting
//! down, the base turning it all about the vertical axis). Both references use plain arrays, not nalgebra, and the
//! published link lengths, not the crate's constants. Poses span every joint's whole range, extremes included.

use sorter::config::Config;
use sorter::kinematics::{Joints, Kinematics};
use std::path::Path;

type V3 = [f64; 3];
type M4 = [[f64; 4]; 4];

/// The published link lengths (mm): L0 table to the first joint's plate, L1 up to the shoulder axis, the upper
/// arm's 128 mm up and 24 mm forward, L3 the forearm, L4 wrist to the grasp point.
const L0: f64 = 36.076;
const L1: f64 = 60.25;
const UP: f64 = 128.0;
const FORWARD: f64 = 24.0;
const L3: f64 = 124.0;
const L4: f64 = 133.4;

/// Agreement asked of positions (mm) and of unit vectors and angles.
const MM: f64 = 1e-6;
const UNIT: f64 = 1e-9;

fn mul(a: &M4, b: &M4) -> M4 {
    let mut m = [[0.0; 4]; 4];
    for (r, row) in m.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[r][k] * b[k][c]).sum();
        }
    }
    m
}

/// One standard DH row: Rot_z(theta) Trans_z(d) Trans_x(a) Rot_x(alpha).
fn dh_row(theta: f64, d: f64, a: f64, alpha: f64) -> M4 {
    let (st, ct) = theta.sin_cos();
    let (sa, ca) = alpha.sin_cos();
    [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]]
}

/// README's table: (0, L0, 0, 0), (q1, L1, 0, -90), (q2 - beta, 0, L2, 0), (q3 + beta, 0, L3, 0), (q4, 0, L4, 0),
/// beta = atan2(128, 24). The frames after each row (five: the last is the tool's).
fn dh_frames(q: [f64; 4]) -> [M4; 5] {
    let beta = UP.atan2(FORWARD);
    let l2 = UP.hypot(FORWARD);
    let rows = [
        dh_row(0.0, L0, 0.0, 0.0),
        dh_row(q[0], L1, 0.0, -std::f64::consts::FRAC_PI_2),
        dh_row(q[1] - beta, 0.0, l2, 0.0),
        dh_row(q[2] + beta, 0.0, L3, 0.0),
        dh_row(q[3], 0.0, L4, 0.0),
    ];
    let mut frames = [[[0.0; 4]; 4]; 5];
    let mut t = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
    for (f, row) in frames.iter_mut().zip(&rows) {
        t = mul(&t, row);
        *f = t;
    }
    frames
}

fn origin(m: &M4) -> V3 {
    [m[0][3], m[1][3], m[2][3]]
}

fn z_axis(m: &M4) -> V3 {
    [m[0][2], m[1][2], m[2][2]]
}

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dist(a: V3, b: V3) -> f64 {
    let d = sub(a, b);
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// The arm by the geometry of its links: in the vertical plane of the arm (u forward, w up), each link is its
/// vector at q = 0 tilted down by the sum of the joint angles before it; the base turns that plane by q1.
struct Planar {
    shoulder: V3,
    elbow: V3,
    wrist: V3,
    tool: V3,
    /// Along the hand, from the wrist towards the grasp point.
    hand: V3,
    /// The axis of joints 2..4 (a positive turn about it tilts the arm down).
    pitch_axis: V3,
    /// The grasp point's signed distance from the base axis in the arm's plane (negative: over the back).
    reach_u: f64,
    /// The angle the hand is tilted down from the arm's forward horizontal: q2 + q3 + q4.
    tilt: f64,
}

fn planar(q: [f64; 4]) -> Planar {
    // A vector (u, w) of the arm's plane tilted down by `a`.
    let down = |a: f64, (u, w): (f64, f64)| (u * a.cos() + w * a.sin(), -u * a.sin() + w * a.cos());
    let add = |p: (f64, f64), d: (f64, f64)| (p.0 + d.0, p.1 + d.1);
    let shoulder = (0.0, L0 + L1);
    let elbow = add(shoulder, down(q[1], (FORWARD, UP)));
    let wrist = add(elbow, down(q[1] + q[2], (L3, 0.0)));
    let tilt = q[1] + q[2] + q[3];
    let hand = down(tilt, (1.0, 0.0));
    let tool = add(wrist, (L4 * hand.0, L4 * hand.1));
    let (s1, c1) = q[0].sin_cos();
    let space = |(u, w): (f64, f64)| [u * c1, u * s1, w];
    Planar {
        shoulder: space(shoulder),
        elbow: space(elbow),
        wrist: space(wrist),
        tool: space(tool),
        hand: space(hand),
        pitch_axis: [-s1, c1, 0.0],
        reach_u: tool.0,
        tilt,
    }
}

/// `n` angles evenly from `lo` to `hi`, both included.
fn span(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    (0..n).map(|k| lo + (hi - lo) * k as f64 / (n - 1) as f64).collect()
}

/// Every combination of 7 angles per joint over the joint's whole range (2401 poses, the limits included).
fn poses(kin: &Kinematics) -> Vec<[f64; 4]> {
    let s: Vec<Vec<f64>> = (0..4).map(|j| span(kin.limits.min.0[j], kin.limits.max.0[j], 7)).collect();
    let mut out = Vec::new();
    for &a in &s[0] {
        for &b in &s[1] {
            for &c in &s[2] {
                for &d in &s[3] {
                    out.push([a, b, c, d]);
                }
            }
        }
    }
    out
}

fn kin() -> Kinematics {
    Kinematics::default()
}

#[test]
fn the_arm_the_binary_uses_is_the_published_one() {
    let config = Config::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml"))).unwrap();
    let g = config.kinematics().geometry;
    let published = [L0, L1, UP, FORWARD, L3, L4];
    let used = [g.base_mm, g.shoulder_mm, g.upper_arm_up_mm, g.upper_arm_forward_mm, g.forearm_mm, g.hand_mm];
    assert_eq!(used, published, "config/sorter.toml's [arm.links]");
    assert_eq!(kin().geometry, g, "Kinematics::default() and the config");
}

#[test]
fn the_two_references_agree_with_each_other() {
    // The references are only worth something if they are two views of one arm.
    let k = kin();
    let mut worst: f64 = 0.0;
    for q in poses(&k) {
        let f = dh_frames(q);
        let p = planar(q);
        for (dh, geo) in [(origin(&f[1]), p.shoulder), (origin(&f[2]), p.elbow), (origin(&f[3]), p.wrist)] {
            worst = worst.max(dist(dh, geo));
        }
        worst = worst.max(dist(origin(&f[4]), p.tool));
        let x = [f[4][0][0], f[4][1][0], f[4][2][0]];
        assert!(dist(x, p.hand) < UNIT && dist(z_axis(&f[4]), p.pitch_axis) < UNIT, "q {q:?}");
    }
    assert!(worst < MM, "DH product vs planar geometry: {worst:e} mm");
}

#[test]
fn forward_kinematics_matches_both_references_over_the_whole_joint_range() {
    let k = kin();
    let poses = poses(&k);
    assert!(poses.len() >= 50);
    let (mut worst_mm, mut worst_unit): (f64, f64) = (0.0, 0.0);
    for q in &poses {
        let joints = Joints(*q);
        let reference = dh_frames(*q);
        let geo = planar(*q);
        // Every frame of the chain, rotation and translation, against the DH product.
        let frames = k.frames(&joints);
        for (i, r) in reference.iter().enumerate() {
            let got = &frames[i + 1];
            for row in 0..3 {
                for col in 0..3 {
                    worst_unit = worst_unit.max((got[(row, col)] - r[row][col]).abs());
                }
                worst_mm = worst_mm.max((got[(row, 3)] - r[row][3]).abs());
            }
        }
        // The fast path (grasp point and pitch) against the planar geometry.
        let pose = k.fk(&joints);
        let p = [pose.position_mm.x, pose.position_mm.y, pose.position_mm.z];
        worst_mm = worst_mm.max(dist(p, geo.tool));
        // README: below the horizontal, 0 pointing away from the base; over the back that is 180 - (q2 + q3 + q4).
        let expected = if geo.reach_u >= 0.0 { geo.tilt } else { std::f64::consts::PI - geo.tilt };
        let d = (pose.pitch_rad - expected).sin().abs() + ((pose.pitch_rad - expected).cos() - 1.0).abs();
        assert!(d < UNIT, "q {:?} deg: pitch {} vs {} deg", joints.to_deg(), pose.pitch_rad.to_degrees(), {
            expected.to_degrees()
        });
        assert!(pose.pitch_rad > -std::f64::consts::PI && pose.pitch_rad <= std::f64::consts::PI);
        // The lowest point the table check uses is the lowest of the elbow, wrist and grasp point.
        let lowest = [geo.elbow[2], geo.wrist[2], geo.tool[2]].into_iter().fold(f64::INFINITY, f64::min);
        assert!((k.lowest_point(&joints).1 - lowest).abs() < MM, "q {:?}", joints.to_deg());
    }
    eprintln!("{} poses: worst position {worst_mm:.1e} mm, worst rotation entry {worst_unit:.1e}", poses.len());
    assert!(worst_mm < MM, "{worst_mm:e} mm");
    assert!(worst_unit < UNIT, "{worst_unit:e}");
}

#[test]
fn the_jacobian_matches_independent_geometric_jacobians_at_non_zero_angles() {
    let k = kin();
    let mut checked = 0;
    let mut worst: f64 = 0.0;
    for q in poses(&k).into_iter().filter(|q| q.iter().all(|a| a.abs() > 0.05)) {
        let j = k.jacobian(&Joints(q));
        // From the DH product: joint i turns about z of the frame before its row, through that frame's origin.
        let f = dh_frames(q);
        let tool = origin(&f[4]);
        // From the planar geometry: the base about the vertical through the origin, the others about the pitch
        // axis through the shoulder, the elbow and the wrist.
        let g = planar(q);
        let planar_axes = [([0.0, 0.0, 1.0], [0.0; 3]), (g.pitch_axis, g.shoulder), (g.pitch_axis, g.elbow), {
            (g.pitch_axis, g.wrist)
        }];
        for i in 0..4 {
            let (z, o) = (z_axis(&f[i]), origin(&f[i]));
            for (axis, through, tip) in [(z, o, tool), (planar_axes[i].0, planar_axes[i].1, g.tool)] {
                let v = cross(axis, sub(tip, through));
                for r in 0..3 {
                    worst = worst.max((j[(r, i)] - v[r]).abs());
                    assert!((j[(r, i)] - v[r]).abs() < MM, "q {q:?}: v row {r} col {i}: {} vs {}", j[(r, i)], v[r]);
                    assert!((j[(r + 3, i)] - axis[r]).abs() < UNIT, "q {q:?}: w row {r} col {i}");
                }
            }
        }
        checked += 1;
    }
    eprintln!("{checked} poses, worst linear entry {worst:.1e} mm/rad");
    assert!(checked >= 50, "{checked}");
}
