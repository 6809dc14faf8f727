//! `sorter`: a vision-guided colour-sorting controller for the ROBOTIS OpenManipulator-X.
//!
//! The data flow is camera frame -> vision -> cell -> motion (kinematics + trajectory) -> arm -> dynamixel; see
//! `docs/architecture.md`. Pure math (kinematics, trajectories) has no I/O.

// The library does not panic on what it is given: failures are errors that name the thing and the reason. An
// invariant that cannot fail is an `expect` saying why; tests may unwrap.
#![cfg_attr(not(test), warn(clippy::unwrap_used, clippy::panic))]

pub mod arm;
pub mod camera;
pub mod cell;
pub mod cell_folder;
pub mod config;
pub mod doctor;
pub mod dynamixel;
pub mod files;
pub mod gripper;
pub mod handeye;
pub mod kinematics;
pub mod priority;
pub mod progress;
pub mod projection;
pub mod sim;
pub mod simulated_cell;
pub mod solids;
pub mod trajectory;
pub mod vision;

/// Stopped on request (Ctrl-C) before the work was done; nothing half-done was kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted (Ctrl-C): stopped before it was done, nothing half-done kept")
    }
}

impl std::error::Error for Interrupted {}
