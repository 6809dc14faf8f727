//! The simulated cell: servos behind a pseudo-terminal (with fault injection and an independent safety monitor),
//! the world of objects the gripper moves, the renderer that stands in for the camera, the running cell that ties
//! them together, scenarios, and rendered photos with their ground truth. It knows nothing of the controller: the
//! session that runs the controller against it is `simulated_cell`.

pub mod footprint;
pub mod live;
pub mod photos;
pub mod render;
pub mod scenario;
pub mod servos;
pub mod world;

use crate::config::Config;
use crate::dynamixel::control_table as ct;
use crate::kinematics::Joints;
use servos::{JointLimit, MonitorConfig, SimBus, Xm430};
use std::fmt;

/// What the simulator cannot simulate: a colour it cannot draw, an object whose colour has no bin.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SimError {
    /// The renderer has no such colour.
    CannotDraw { color: String, known: Vec<String> },
    /// A scenario object whose colour the config gives no bin.
    NoBin { object: usize, color: String },
}

impl fmt::Display for SimError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SimError::CannotDraw { color, known } => {
                write!(f, "the simulator cannot draw colour `{color}` (it draws {})", known.join(", "))
            }
            SimError::NoBin { object, color } => {
                write!(f, "object {object}: colour `{color}` has no bin in the config's [[colors]]")
            }
        }
    }
}

impl std::error::Error for SimError {}

/// The config's board as the renderer draws it.
pub fn board(config: &Config) -> render::Board {
    render::Board {
        inner_corners: config.board.inner_corners,
        square_mm: config.board.square_mm,
        border_squares: crate::vision::board::PRINTED_BORDER_SQUARES,
    }
}

/// The simulated OpenManipulator-X bus a config describes: its five servos, joints at the init pose (q = 0) and
/// the gripper open, watched by a monitor that knows the config's joint limits and hard speed limit, and checks
/// with forward kinematics that no goal vector puts any part of the arm below the table.
pub fn arm_bus(config: &Config) -> SimBus {
    let kin = config.kinematics();
    let ids = config.servos.joint_ids;
    let joints = (0..4)
        .map(|j| JointLimit {
            id: ids[j],
            min: ct::rad_to_counts(kin.limits.min.0[j]),
            max: ct::rad_to_counts(kin.limits.max.0[j]),
        })
        .collect();
    let max_speed = config.hard_limits().velocity_rad_s.iter().copied().fold(f64::INFINITY, f64::min);
    let monitor = MonitorConfig { joints, max_speed_rad_s: max_speed, ..MonitorConfig::default() };
    let gripper = config.servos.gripper_id;
    let mut servos: Vec<Xm430> = ids.iter().map(|&id| Xm430::new(id)).collect();
    servos.push(Xm430::new(gripper).with_position(ct::rad_to_counts(config.gripper.open_deg.to_radians())));
    // At the configured rate (validated to be an XM430 rate), as the arm's servos were set up.
    if let Some(value) = ct::BAUD_RATES.iter().position(|&b| b == config.servos.baud) {
        for s in &mut servos {
            s.put(&ct::BAUD_RATE, value as i64);
        }
    }
    let mut bus = SimBus::new(servos, monitor).with_gripper(gripper).with_baud_model();
    bus.add_check(Box::new(move |goals: &[(u8, i32)]| {
        let q = Joints(std::array::from_fn(|j| ct::counts_to_rad(goals[j].1)));
        let (part, low) = kin.lowest_point(&q);
        (low < kin.min_z_mm).then(|| {
            let d = q.to_deg();
            format!(
                "goals ({:.1}, {:.1}, {:.1}, {:.1}) deg put the {part} at {low:.1} mm, below the table ({:.1} mm)",
                d[0], d[1], d[2], d[3], kin.min_z_mm
            )
        })
    }));
    bus
}
