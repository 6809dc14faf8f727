//! `sorter`: a vision-guided colour-sorting controller for the ROBOTIS OpenManipulator-X.
//!
//! The data flow is camera frame -> vision -> cell -> motion (kinematics + trajectory) -> arm -> dynamixel; see
//! `design.md`. Pure math (kinematics, trajectories) has no I/O.

pub mod config;
pub mod dynamixel;
pub mod kinematics;
pub mod sim;
pub mod trajectory;
