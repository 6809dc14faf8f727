//! The OpenManipulator-X's geometry: DH forward kinematics, closed-form inverse kinematics, the geometric
//! Jacobian, manipulability and a singularity guard.
//!
//! Pure math, no I/O. Lengths are millimetres and angles radians throughout this module; the CLI and the config
//! convert degrees at the edge. Joint conventions follow `docs/hardware.md`: q = 0 is the ROBOTIS init pose (upper arm
//! up, forearm and hand horizontal and forward), positive q2..q4 tilt the arm down, and the tool pitch (the hand's
//! angle below the horizontal, 90 degrees = pointing straight down) is q2 + q3 + q4 with the base facing the target.

use nalgebra::{Matrix4, Matrix4x1, Matrix6x4, SMatrix, Vector3, Vector4, Vector6};
use std::f64::consts::PI;
use std::fmt;

/// Joint angles q1..q4 in radians (q = 0 is the ROBOTIS init pose; people and files use degrees).
///
/// ```
/// use sorter::kinematics::Joints;
/// use std::f64::consts::FRAC_PI_2;
///
/// let q = Joints::from_deg([0.0, 90.0, -45.0, 30.0]);
/// assert!((q.0[1] - FRAC_PI_2).abs() < 1e-12);
/// assert!((q.to_deg()[2] + 45.0).abs() < 1e-12);
/// // Halfway from the init pose, joint by joint; the largest single-joint turn bounds the move.
/// let half = Joints::default().lerp(&q, 0.5);
/// assert!((half.to_deg()[1] - 45.0).abs() < 1e-12);
/// assert!((Joints::default().max_abs_diff(&q) - FRAC_PI_2).abs() < 1e-12);
/// ```
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Joints(pub [f64; 4]);

impl Joints {
    /// Joint angles given in degrees.
    pub fn from_deg(deg: [f64; 4]) -> Self {
        Joints(deg.map(f64::to_radians))
    }

    /// The angles in degrees, for people.
    pub fn to_deg(self) -> [f64; 4] {
        self.0.map(f64::to_degrees)
    }

    /// The point a fraction `f` of the way from `self` to `other`, joint by joint.
    pub fn lerp(&self, other: &Joints, f: f64) -> Joints {
        Joints(std::array::from_fn(|i| self.0[i] + (other.0[i] - self.0[i]) * f))
    }

    /// Largest absolute per-joint difference (radians): the distance that bounds how far any servo turns.
    pub fn max_abs_diff(&self, other: &Joints) -> f64 {
        (0..4).map(|i| (self.0[i] - other.0[i]).abs()).fold(0.0, f64::max)
    }
}

/// A tool pose: the grasp point in the robot frame (mm) and the hand's pitch below the horizontal (radians).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub position_mm: Vector3<f64>,
    pub pitch_rad: f64,
}

impl Pose {
    /// A pose from millimetres and a pitch in degrees.
    pub fn new(x_mm: f64, y_mm: f64, z_mm: f64, pitch_deg: f64) -> Self {
        Pose { position_mm: Vector3::new(x_mm, y_mm, z_mm), pitch_rad: pitch_deg.to_radians() }
    }
}

/// Link lengths of the arm (mm), as in the report's Table I (`[arm.links]` in the config).
#[derive(Clone, Copy, Debug, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Geometry {
    /// L0: table to the first joint's plate.
    pub base_mm: f64,
    /// L1: up to the shoulder axis.
    pub shoulder_mm: f64,
    /// Vertical part of the upper arm (the 128 mm of L2).
    pub upper_arm_up_mm: f64,
    /// Forward offset of the elbow (the 24 mm of L2).
    pub upper_arm_forward_mm: f64,
    /// L3: elbow to wrist.
    pub forearm_mm: f64,
    /// L4: wrist to the grasp point.
    pub hand_mm: f64,
}

impl Geometry {
    /// The OpenManipulator-X as published (docs/hardware.md).
    pub const OPEN_MANIPULATOR_X: Geometry = Geometry {
        base_mm: 36.076,
        shoulder_mm: 60.25,
        upper_arm_up_mm: 128.0,
        upper_arm_forward_mm: 24.0,
        forearm_mm: 124.0,
        hand_mm: 133.4,
    };

    /// L2, the straight-line length of the upper arm.
    pub fn upper_arm_mm(&self) -> f64 {
        self.upper_arm_up_mm.hypot(self.upper_arm_forward_mm)
    }

    /// beta = atan2(128, 24): the upper arm's offset angle in the DH table.
    pub fn beta_rad(&self) -> f64 {
        self.upper_arm_up_mm.atan2(self.upper_arm_forward_mm)
    }

    /// Height of the shoulder axis above the table.
    pub fn shoulder_height_mm(&self) -> f64 {
        self.base_mm + self.shoulder_mm
    }

    /// Distance from the shoulder axis to the grasp point with the arm stretched straight.
    pub fn reach_mm(&self) -> f64 {
        self.upper_arm_mm() + self.forearm_mm + self.hand_mm
    }

    /// The DH rows (theta, d, a, alpha) for joints `q`, as in docs/hardware.md.
    fn dh_rows(&self, q: &Joints) -> [[f64; 4]; 5] {
        let beta = self.beta_rad();
        [
            [0.0, self.base_mm, 0.0, 0.0],
            [q.0[0], self.shoulder_mm, 0.0, -PI / 2.0],
            [q.0[1] - beta, 0.0, self.upper_arm_mm(), 0.0],
            [q.0[2] + beta, 0.0, self.forearm_mm, 0.0],
            [q.0[3], 0.0, self.hand_mm, 0.0],
        ]
    }
}

/// Joint position limits (radians), inclusive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointLimits {
    pub min: Joints,
    pub max: Joints,
}

impl JointLimits {
    /// ROBOTIS open_manipulator_libs limits (docs/hardware.md).
    pub const ROBOTIS: JointLimits =
        JointLimits { min: Joints([-PI, -2.05, -1.57, -1.8]), max: Joints([PI, 1.57, 1.53, 2.0]) };

    /// The first joint outside its limits, if any; a NaN angle is outside every range.
    pub fn violation(&self, q: &Joints) -> Option<LimitViolation> {
        (0..4).find_map(|i| {
            let v = q.0[i];
            (!(v >= self.min.0[i] && v <= self.max.0[i])).then_some(LimitViolation {
                joint: i,
                value_rad: v,
                min_rad: self.min.0[i],
                max_rad: self.max.0[i],
            })
        })
    }
}

/// One joint outside its range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LimitViolation {
    /// 0-based joint index (q1 is 0).
    pub joint: usize,
    pub value_rad: f64,
    pub min_rad: f64,
    pub max_rad: f64,
}

impl fmt::Display for LimitViolation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (v, lo, hi) = (self.value_rad.to_degrees(), self.min_rad.to_degrees(), self.max_rad.to_degrees());
        if v.is_nan() {
            write!(f, "q{} is not a number", self.joint + 1)
        } else if v < lo {
            write!(f, "q{} = {v:.1} deg < {lo:.1} deg min", self.joint + 1)
        } else {
            write!(f, "q{} = {v:.1} deg > {hi:.1} deg max", self.joint + 1)
        }
    }
}

/// Which of the (up to four) inverse-kinematics solutions a joint vector is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Branch {
    /// The base faces the target (true) or is turned around, reaching over the back (false).
    pub base_forward: bool,
    /// The elbow is above the shoulder-to-wrist line.
    pub elbow_up: bool,
}

impl fmt::Display for Branch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let base = if self.base_forward { "base forward" } else { "base turned around" };
        let elbow = if self.elbow_up { "elbow up" } else { "elbow down" };
        write!(f, "{base}, {elbow}")
    }
}

/// Why an IK candidate cannot be used.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Refusal {
    /// A joint outside its limits.
    Limit(LimitViolation),
    /// A part of the arm under the lowest allowed height.
    BelowTable { part: &'static str, z_mm: f64, min_z_mm: f64 },
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Refusal::Limit(v) => write!(f, "{v}"),
            Refusal::BelowTable { part, z_mm, min_z_mm } => {
                write!(f, "the {part} would be at z = {z_mm:.1} mm < {min_z_mm:.1} mm (below the table)")
            }
        }
    }
}

/// One closed-form IK candidate and why it cannot be used, if it cannot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    pub branch: Branch,
    pub joints: Joints,
    pub refusal: Option<Refusal>,
}

/// Why a pose cannot be reached; every variant carries the numbers a person needs.
#[derive(Clone, Debug, PartialEq)]
pub enum IkError {
    /// The target is further from the shoulder than the stretched arm.
    OutOfReach { target_mm: Vector3<f64>, distance_mm: f64, reach_mm: f64 },
    /// With the requested pitch the wrist would have to be further than upper arm + forearm.
    WristTooFar { target_mm: Vector3<f64>, pitch_rad: f64, distance_mm: f64, max_mm: f64 },
    /// With the requested pitch the wrist would have to be closer than the arm can fold.
    WristTooClose { target_mm: Vector3<f64>, pitch_rad: f64, distance_mm: f64, min_mm: f64 },
    /// The target is below the lowest height the tool may go.
    BelowTable { target_mm: Vector3<f64>, min_z_mm: f64 },
    /// Geometry allows it, but every solution breaks a joint limit or puts the arm under the table.
    NoValidSolution { target_mm: Vector3<f64>, candidates: Vec<Candidate> },
    /// A coordinate is NaN or infinite.
    NotFinite,
}

fn fmt_point(p: &Vector3<f64>) -> String {
    format!("({}, {}, {}) mm", trim(p.x), trim(p.y), trim(p.z))
}

/// A number with at most one decimal, without a trailing ".0".
fn trim(v: f64) -> String {
    let s = format!("{:.1}", v + 0.0); // + 0.0 turns -0.0 into 0.0
    s.strip_suffix(".0").map(str::to_owned).unwrap_or(s)
}

impl fmt::Display for IkError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IkError::OutOfReach { target_mm, distance_mm, reach_mm } => write!(
                f,
                "target {} is out of reach: {distance_mm:.1} mm from the shoulder > {reach_mm:.1} mm (arm fully stretched)",
                fmt_point(target_mm)
            ),
            IkError::WristTooFar { target_mm, pitch_rad, distance_mm, max_mm } => write!(
                f,
                "target {} is out of reach at pitch {:.1} deg: the wrist would be {distance_mm:.1} mm from the shoulder > {max_mm:.1} mm (upper arm + forearm)",
                fmt_point(target_mm),
                pitch_rad.to_degrees()
            ),
            IkError::WristTooClose { target_mm, pitch_rad, distance_mm, min_mm } => write!(
                f,
                "target {} is too close at pitch {:.1} deg: the wrist would be {distance_mm:.1} mm from the shoulder < {min_mm:.1} mm (arm folded)",
                fmt_point(target_mm),
                pitch_rad.to_degrees()
            ),
            IkError::BelowTable { target_mm, min_z_mm } => write!(
                f,
                "target {} is below the table: z = {:.1} mm < {min_z_mm:.1} mm",
                fmt_point(target_mm),
                target_mm.z
            ),
            IkError::NoValidSolution { target_mm, candidates } => {
                let why: Vec<String> =
                    candidates.iter().filter_map(|c| c.refusal.map(|r| format!("{}: {r}", c.branch))).collect();
                write!(f, "target {} has no valid solution: {}", fmt_point(target_mm), why.join("; "))
            }
            IkError::NotFinite => write!(f, "target has a coordinate that is not a finite number"),
        }
    }
}

impl std::error::Error for IkError {}

/// The arm's kinematic model: geometry plus joint limits.
///
/// ```
/// use nalgebra::Vector3;
/// use sorter::kinematics::{Joints, Kinematics, Pose};
///
/// let kin = Kinematics::default();
/// // The init pose: upper arm up, forearm and hand level, pointing along x.
/// let home = kin.fk(&Joints::default());
/// assert!((home.position_mm - Vector3::new(281.4, 0.0, 224.326)).norm() < 1e-9);
/// assert_eq!(home.pitch_rad, 0.0);
///
/// // Above the board with the hand pointing down: IK, then FK lands on the same pose.
/// let target = Pose::new(200.0, 50.0, 30.0, 90.0);
/// let q = kin.ik(&target, &Joints::default())?;
/// assert!(kin.refusal(&q).is_none());
/// let reached = kin.fk(&q);
/// assert!((reached.position_mm - target.position_mm).norm() < 1e-6);
/// assert!((reached.pitch_rad - target.pitch_rad).abs() < 1e-9);
///
/// // Out of reach: the error says by how much.
/// let far = kin.ik(&Pose::new(600.0, 0.0, 100.0, 90.0), &Joints::default()).unwrap_err();
/// assert!(far.to_string().contains("600.0 mm from the shoulder > 387.6 mm"), "{far}");
/// # Ok::<(), sorter::kinematics::IkError>(())
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Kinematics {
    pub geometry: Geometry,
    pub limits: JointLimits,
    /// The lowest the grasp point may go (mm above the table); IK refuses targets below it.
    pub min_z_mm: f64,
}

impl Default for Kinematics {
    fn default() -> Self {
        Kinematics { geometry: Geometry::OPEN_MANIPULATOR_X, limits: JointLimits::ROBOTIS, min_z_mm: 0.0 }
    }
}

/// The homogeneous transform of one DH row.
fn dh(theta: f64, d: f64, a: f64, alpha: f64) -> Matrix4<f64> {
    let (st, ct) = theta.sin_cos();
    let (sa, ca) = alpha.sin_cos();
    Matrix4::new(ct, -st * ca, st * sa, a * ct, st, ct * ca, -ct * sa, a * st, 0.0, sa, ca, d, 0.0, 0.0, 0.0, 1.0)
}

/// Wrap an angle into (-pi, pi].
fn wrap(a: f64) -> f64 {
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w <= -PI {
        w + 2.0 * PI
    } else {
        w
    }
}

impl Kinematics {
    /// The six frames of the DH chain in the robot frame: the base (identity), then after each of the five rows;
    /// the last is the tool frame (its x axis points along the hand, its origin is the grasp point).
    pub fn frames(&self, q: &Joints) -> [Matrix4<f64>; 6] {
        let rows = self.geometry.dh_rows(q);
        let mut frames = [Matrix4::identity(); 6];
        for (i, r) in rows.iter().enumerate() {
            frames[i + 1] = frames[i] * dh(r[0], r[1], r[2], r[3]);
        }
        frames
    }

    /// The tool transform (4x4, mm).
    pub fn tool_transform(&self, q: &Joints) -> Matrix4<f64> {
        self.frames(q)[5]
    }

    /// Forward kinematics: the grasp point and hand pitch, computed in the arm's vertical plane (fast path of
    /// [`Kinematics::frames`], identical up to rounding). The pitch is docs/hardware.md's: measured in the vertical
    /// plane through the grasp point, 0 pointing away from the base, so with the grasp point behind the base (the
    /// base turned around) it is 180 deg - (q2 + q3 + q4), wrapped to (-180, 180].
    pub fn fk(&self, q: &Joints) -> Pose {
        let g = &self.geometry;
        let [q1, q2, q3, q4] = q.0;
        let a2 = q2 - g.beta_rad();
        let a3 = q2 + q3;
        let pitch = a3 + q4;
        let r = g.upper_arm_mm() * a2.cos() + g.forearm_mm * a3.cos() + g.hand_mm * pitch.cos();
        let z =
            g.shoulder_height_mm() - g.upper_arm_mm() * a2.sin() - g.forearm_mm * a3.sin() - g.hand_mm * pitch.sin();
        let (s1, c1) = q1.sin_cos();
        let pitch_rad = if r >= 0.0 { wrap(pitch) } else { wrap(PI - pitch) };
        Pose { position_mm: Vector3::new(r * c1, r * s1, z), pitch_rad }
    }

    /// The lowest of the elbow, wrist and grasp point (the shoulder never moves): its name and height (mm). A NaN
    /// height counts as lowest.
    pub fn lowest_point(&self, q: &Joints) -> (&'static str, f64) {
        // The heights in the arm's vertical plane, as in `fk` (IK checks every candidate with this: keep it cheap).
        let g = &self.geometry;
        let elbow = g.shoulder_height_mm() - g.upper_arm_mm() * (q.0[1] - g.beta_rad()).sin();
        let wrist = elbow - g.forearm_mm * (q.0[1] + q.0[2]).sin();
        let tool = wrist - g.hand_mm * (q.0[1] + q.0[2] + q.0[3]).sin();
        let parts = [("elbow", elbow), ("wrist", wrist), ("grasp point", tool)];
        parts.into_iter().fold(("elbow", f64::INFINITY), |low, p| if p.1.is_nan() || p.1 < low.1 { p } else { low })
    }

    /// Why the arm may not be at `q`: a joint outside its limits, or a part of it below the table.
    pub fn refusal(&self, q: &Joints) -> Option<Refusal> {
        if let Some(v) = self.limits.violation(q) {
            return Some(Refusal::Limit(v));
        }
        let (part, z_mm) = self.lowest_point(q);
        (z_mm.is_nan() || z_mm < self.min_z_mm).then_some(Refusal::BelowTable { part, z_mm, min_z_mm: self.min_z_mm })
    }

    /// All closed-form solutions for a pose (up to four: base forward or turned around, elbow up or down), each
    /// marked with the joint limit it breaks, or the geometric reason none exists.
    pub fn ik_candidates(&self, target: &Pose, current: &Joints) -> Result<Vec<Candidate>, IkError> {
        let g = &self.geometry;
        let p = target.position_mm;
        if !(p.iter().all(|v| v.is_finite()) && target.pitch_rad.is_finite()) {
            return Err(IkError::NotFinite);
        }
        if p.z < self.min_z_mm {
            return Err(IkError::BelowTable { target_mm: p, min_z_mm: self.min_z_mm });
        }
        let r = p.x.hypot(p.y);
        let h = p.z - g.shoulder_height_mm();
        let distance = r.hypot(h);
        if distance > g.reach_mm() {
            return Err(IkError::OutOfReach { target_mm: p, distance_mm: distance, reach_mm: g.reach_mm() });
        }
        // On the base axis the base angle is free: keep the current one.
        let heading = if r < 1e-9 { current.0[0] } else { p.y.atan2(p.x) };
        let (l2, l3) = (g.upper_arm_mm(), g.forearm_mm);
        let mut out = Vec::with_capacity(4);
        let mut geometric_error = None;
        for base_forward in [true, false] {
            // In the arm's own plane: radial distance and pitch (measured from the arm's forward direction).
            let (r_arm, phi) = if base_forward { (r, target.pitch_rad) } else { (-r, PI - target.pitch_rad) };
            let q1 = if base_forward { heading } else { wrap(heading + PI) };
            let wr = r_arm - g.hand_mm * phi.cos();
            let wz = h + g.hand_mm * phi.sin();
            let d2 = wr * wr + wz * wz;
            let d = d2.sqrt();
            if d > l2 + l3 {
                geometric_error = Some(IkError::WristTooFar {
                    target_mm: p,
                    pitch_rad: target.pitch_rad,
                    distance_mm: d,
                    max_mm: l2 + l3,
                });
                continue;
            }
            if d < (l2 - l3).abs() {
                geometric_error = Some(IkError::WristTooClose {
                    target_mm: p,
                    pitch_rad: target.pitch_rad,
                    distance_mm: d,
                    min_mm: (l2 - l3).abs(),
                });
                continue;
            }
            let cos_delta = ((d2 - l2 * l2 - l3 * l3) / (2.0 * l2 * l3)).clamp(-1.0, 1.0);
            let delta_abs = cos_delta.acos();
            for elbow_up in [true, false] {
                // Angles measured upwards from the arm's forward horizontal: upper arm theta2, forearm theta3.
                let delta = if elbow_up { -delta_abs } else { delta_abs };
                let theta2 = wz.atan2(wr) - (l3 * delta.sin()).atan2(l2 + l3 * delta.cos());
                let theta3 = theta2 + delta;
                let q2 = wrap(g.beta_rad() - theta2);
                let q3 = wrap(-theta3 - q2);
                let q4 = wrap(phi - q2 - q3);
                let joints = Joints([q1, q2, q3, q4]);
                let branch = Branch { base_forward, elbow_up };
                if delta_abs == 0.0 && !elbow_up {
                    continue; // stretched elbow: both branches coincide
                }
                out.push(Candidate { branch, joints, refusal: self.refusal(&joints) });
            }
        }
        if out.is_empty() {
            return Err(geometric_error.expect("no candidate implies a geometric error"));
        }
        Ok(out)
    }

    /// Inverse kinematics: the solution within joint limits and above the table nearest to `current` (largest
    /// per-joint difference, then sum of squares), or why there is none.
    pub fn ik(&self, target: &Pose, current: &Joints) -> Result<Joints, IkError> {
        let candidates = self.ik_candidates(target, current)?;
        let cost = |q: &Joints| {
            let d = Vector4::from(q.0) - Vector4::from(current.0);
            (d.amax(), d.norm_squared())
        };
        candidates
            .iter()
            .filter(|c| c.refusal.is_none())
            .min_by(|a, b| cost(&a.joints).partial_cmp(&cost(&b.joints)).expect("finite costs"))
            .map(|c| c.joints)
            .ok_or(IkError::NoValidSolution { target_mm: target.position_mm, candidates })
    }

    /// The geometric Jacobian (6x4): rows vx, vy, vz (mm/rad) then wx, wy, wz (rad/rad), one column per joint.
    pub fn jacobian(&self, q: &Joints) -> Matrix6x4<f64> {
        let frames = self.frames(q);
        let tool = frames[5].fixed_view::<3, 1>(0, 3).into_owned();
        let mut j = Matrix6x4::zeros();
        // Joint i turns about the z axis of the frame before the DH row that carries q_i (rows 2..5, frames 1..4).
        for i in 0..4 {
            let f = &frames[i + 1];
            let z = f.fixed_view::<3, 1>(0, 2).into_owned();
            let o = f.fixed_view::<3, 1>(0, 3).into_owned();
            let v = z.cross(&(tool - o));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        j
    }

    /// The tool's twist (vx, vy, vz in mm/s, wx, wy, wz in rad/s) for joint velocities `qd` (rad/s).
    pub fn tool_velocity(&self, q: &Joints, qd: &Joints) -> Vector6<f64> {
        self.jacobian(q) * Vector4::from(qd.0)
    }

    /// The 4x4 task Jacobian for (x, y, z, pitch): the Jacobian's linear rows and the pitch rate, which is the
    /// angular velocity about the pitch axis (the axis of joints 2..4), i.e. the rate of q2 + q3 + q4. That is the
    /// rate of [`Kinematics::fk`]'s pitch with the base facing the target; reaching over the back, that pitch is
    /// 180 deg - (q2 + q3 + q4) and its rate is the negative. The pitch row is scaled by the hand length so that
    /// every entry is in mm/rad and manipulability does not depend on the choice of angle unit.
    pub fn task_jacobian(&self, q: &Joints) -> Matrix4<f64> {
        let j = self.jacobian(q);
        let (s1, c1) = q.0[0].sin_cos();
        // The pitch axis is z of frame 2, (-sin q1, cos q1, 0): turning about it tilts the hand down.
        let pitch_axis = Vector3::new(-s1, c1, 0.0);
        let mut t = Matrix4::zeros();
        t.fixed_view_mut::<3, 4>(0, 0).copy_from(&j.fixed_view::<3, 4>(0, 0));
        let w = j.fixed_view::<3, 4>(3, 0);
        let pitch_row = (pitch_axis.transpose() * w) * self.geometry.hand_mm;
        t.fixed_view_mut::<1, 4>(3, 0).copy_from(&pitch_row);
        t
    }

    /// Yoshikawa's manipulability sqrt(det(J J^T)) of the task Jacobian (mm^4): zero where the arm loses a
    /// direction of motion (elbow straight, or the grasp point on the base axis), large in the middle of the workspace.
    pub fn manipulability(&self, q: &Joints) -> f64 {
        let j = self.task_jacobian(q);
        (j * j.transpose()).determinant().max(0.0).sqrt()
    }

    /// Damped least-squares joint velocities (rad/s) for a task velocity (vx, vy, vz in mm/s, pitch rate in
    /// rad/s): dq = J^T (J J^T + lambda^2 I)^-1 v. The damping grows as manipulability falls below the guard's
    /// threshold, so velocities stay bounded through a singularity at the cost of tracking error.
    pub fn dls_joint_velocity(&self, q: &Joints, task_velocity: &Vector4<f64>, guard: &SingularityGuard) -> Joints {
        let j = self.task_jacobian(q);
        let v =
            Vector4::new(task_velocity.x, task_velocity.y, task_velocity.z, task_velocity.w * self.geometry.hand_mm);
        let lambda2 = guard.damping_squared(self.manipulability(q));
        let jjt = j * j.transpose() + Matrix4::identity() * lambda2;
        let x: Matrix4x1<f64> = jjt.lu().solve(&v).unwrap_or_else(Matrix4x1::zeros);
        let dq = j.transpose() * x;
        Joints([dq[0], dq[1], dq[2], dq[3]])
    }
}

/// Refuses configurations too close to a singularity and sets the damping for velocity control near one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SingularityGuard {
    /// Manipulability (mm^4) below which the arm counts as near-singular.
    pub threshold: f64,
    /// The largest damping lambda (mm) used at the singularity itself.
    pub max_damping_mm: f64,
}

/// A configuration too close to a singularity.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SingularityError {
    pub manipulability: f64,
    pub threshold: f64,
    pub joints: Joints,
}

impl fmt::Display for SingularityError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let q = self.joints.to_deg();
        write!(
            f,
            "joints ({:.1}, {:.1}, {:.1}, {:.1}) deg are near a singularity: manipulability {:.3e} < threshold {:.3e}",
            q[0], q[1], q[2], q[3], self.manipulability, self.threshold
        )
    }
}

impl std::error::Error for SingularityError {}

impl SingularityGuard {
    /// Ok if `q` is far enough from a singularity.
    pub fn check(&self, kin: &Kinematics, q: &Joints) -> Result<(), SingularityError> {
        let w = kin.manipulability(q);
        if w < self.threshold {
            Err(SingularityError { manipulability: w, threshold: self.threshold, joints: *q })
        } else {
            Ok(())
        }
    }

    /// lambda^2 for DLS: zero above the threshold, rising smoothly to max_damping^2 at w = 0.
    pub fn damping_squared(&self, manipulability: f64) -> f64 {
        if manipulability >= self.threshold {
            0.0
        } else {
            let x = 1.0 - manipulability / self.threshold;
            x * x * self.max_damping_mm * self.max_damping_mm
        }
    }
}

/// A 4x4 matrix as nested rows, for printing and JSON.
pub fn rows<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> Vec<Vec<f64>> {
    (0..R).map(|r| (0..C).map(|c| m[(r, c)]).collect()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_stays_in_half_open_interval() {
        for a in [-3.0 * PI, -PI, 0.0, PI, 3.0 * PI, 7.5] {
            let w = wrap(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert!(((w - a) / (2.0 * PI)).round() * 2.0 * PI - (w - a) < 1e-12);
        }
    }

    #[test]
    fn damping_is_zero_above_threshold_and_max_at_zero() {
        let g = SingularityGuard { threshold: 100.0, max_damping_mm: 10.0 };
        assert_eq!(g.damping_squared(150.0), 0.0);
        assert_eq!(g.damping_squared(0.0), 100.0);
        assert!(g.damping_squared(50.0) > 0.0 && g.damping_squared(50.0) < 100.0);
    }
}
