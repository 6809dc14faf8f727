//! `sorter move`: one smooth, checked move of the arm to joint angles or a pose, and the gripper after it.

use super::args::{GripperArg, MoveArgs};
use super::open::connect;
use super::output::fmt3;
use super::STOP;
use anyhow::Result;
use sorter::config::Config;
use sorter::kinematics::{Joints, Pose};
use sorter::InputError;

/// Moves the arm on `--port` to the target and says where it ended.
pub fn run(config: &Config, MoveArgs { port, joints, pose, gripper, duration }: MoveArgs) -> Result<()> {
    if !(duration.is_finite() && duration >= 0.0) {
        return Err(InputError(format!("--duration {duration}: must be a number of seconds >= 0")).into());
    }
    let kin = config.kinematics();
    let mut arm = connect(config, &port)?;
    let here = arm.read_state()?.joints;
    let target = match (joints, pose) {
        (Some(q), _) => {
            let q = Joints::from_deg([q[0], q[1], q[2], q[3]]);
            if let Some(v) = kin.limits.violation(&q) {
                return Err(InputError(format!("--joints: outside the joint limits: {v}")).into());
            }
            q
        }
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
