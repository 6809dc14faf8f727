//! `sorter move`: one smooth, checked move of the arm to joint angles or a pose, and the gripper after it.

use super::args::{GripperArg, MoveArgs};
use super::open::connect;
use super::output::fmt3;
use super::{BadArgument, STOP};
use anyhow::Result;
use sorter::config::Config;
use sorter::kinematics::{Joints, Pose};

/// Moves the arm on `--port` to the target and says where it ended.
pub fn run(config: &Config, MoveArgs { port, joints, pose, gripper, duration }: MoveArgs) -> Result<()> {
    // The numbers are in range (checked as they were parsed); the pose's pitch and the joint limits are checked
    // here, before the port is opened.
    let kin = config.kinematics();
    if let Some(p) = &pose {
        if !(-180.0..=180.0).contains(&p[3]) {
            return Err(BadArgument::new("--pose", format!("pitch {} deg: must be -180..=180 deg", p[3])).into());
        }
    }
    let joints = joints.map(|q| Joints::from_deg([q[0], q[1], q[2], q[3]]));
    if let Some(v) = joints.as_ref().and_then(|q| kin.limits.violation(q)) {
        return Err(BadArgument::new("--joints", format!("outside the joint limits: {v}")).into());
    }
    let mut arm = connect(config, &port)?;
    let here = arm.read_state()?.joints;
    let target = match (joints, pose) {
        (Some(q), _) => q,
        (None, Some(p)) => kin.ik(&Pose::new(p[0], p[1], p[2], p[3]), &here)?,
        (None, None) => unreachable!("clap requires --joints or --pose"),
    };
    arm.configure()?;
    let report = arm.move_to(target, &config.motion_limits(), duration, &STOP)?;
    if let Some(g) = gripper {
        arm.gripper(matches!(g, GripperArg::Open))?;
    }
    let end = arm.read_state()?;
    let p = kin.fk(&end.joints);
    println!(
        "moved in {:.2} s ({} setpoints, max following error {:.2} deg, {} retries)",
        report.duration_s,
        report.setpoints,
        report.max_following_error_rad.to_degrees(),
        report.retries
    );
    println!("joints ({}) deg", fmt3(&end.joints.to_deg()));
    println!("grasp point ({}) mm, pitch {:.1} deg", fmt3(p.position_mm.as_slice()), p.pitch_rad.to_degrees());
    Ok(())
}
