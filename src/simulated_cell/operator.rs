//! The person at the simulated cell, played by the simulator: it puts the hand-eye marker between the fingers and
//! takes it back, and for touch-off guides the limp arm so that the fingertips touch each corner of the board where
//! the board truly is (the scenario's `board_error` included), the way a careful person would.

use crate::config::Config;
use crate::handeye::Operator;
use crate::kinematics::{Joints, Pose};
use crate::sim::live::SimCell;
use crate::sim::photos::render_color;
use anyhow::Result;
use nalgebra::{Isometry3, Point3, Vector3};
use std::time::Duration;

/// Where the simulated person puts the marker's centre in the tool frame (mm): a little farther out along the hand
/// than the grasp point and off it in the arm's plane; the fingers centre it along their closing direction.
pub const MARKER_OFFSET_MM: Vector3<f64> = Vector3::new(3.0, -2.0, 0.0);
/// Guiding the arm to a corner takes the simulated person this many steps, this far apart.
const GUIDE_STEPS: u32 = 25;
const GUIDE_STEP: Duration = Duration::from_millis(40);

/// The simulator as the person at the cell.
pub struct SimOperator<'a> {
    pub cell: &'a SimCell,
    pub config: &'a Config,
    /// Where the board truly is.
    pub robot_from_board: Isometry3<f64>,
    pub log: &'a mut dyn FnMut(&str),
}

impl Operator for SimOperator<'_> {
    fn say(&mut self, line: &str) {
        (self.log)(line);
    }

    fn confirm(&mut self, question: &str) -> Result<bool> {
        (self.log)(&format!("{question} yes (the simulator)"));
        Ok(true)
    }

    fn offer_marker(&mut self, color: &str) -> Result<()> {
        let rgb = render_color(color)?.rgb();
        self.cell.offer_marker(rgb, self.config.objects.ball_radius_mm, MARKER_OFFSET_MM);
        (self.log)(&format!("the simulator puts a {color} ball between the fingers"));
        Ok(())
    }

    fn take_marker(&mut self) -> Result<()> {
        self.cell.take_marker();
        Ok(())
    }

    fn touch(&mut self, name: &str, board_mm: Point3<f64>) -> Result<bool> {
        let kin = self.config.kinematics();
        let corner = self.robot_from_board * board_mm;
        // The hand straight down, the fingertips on the corner.
        let grasp = corner + Vector3::z() * self.config.handeye.touch_tip_mm;
        let from = self.cell.joints();
        let to = kin
            .ik(&Pose::new(grasp.x, grasp.y, grasp.z, 90.0), &from)
            .map_err(|e| anyhow::anyhow!("the simulated person cannot bring the fingertips to {name}: {e}"))?;
        for k in 1..=GUIDE_STEPS {
            let q: Joints = from.lerp(&to, f64::from(k) / f64::from(GUIDE_STEPS));
            self.cell.move_by_hand(&q, self.config.servos.joint_ids)?;
            std::thread::sleep(GUIDE_STEP);
        }
        (self.log)(&format!("the simulator guides the fingertips onto {name}"));
        Ok(true)
    }
}
