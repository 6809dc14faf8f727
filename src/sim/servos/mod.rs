//! A simulated bus of XM430-W350 servos, served on the device side of the Protocol 2.0 codec
//! behind a pseudo-terminal, with fault injection, a goal log and an independent safety monitor.
//!
//! The simulator shares only the wire format and the control table with the controller: the
//! controller opens [`SimHandle::path`] like any serial port. For tests of the controller's logic,
//! [`memory`] is a line in memory to the same bus, on its simulated clock.
//!
//! Modelled: the control table with factory values and access rules (Access error for
//! read-only and undefined addresses and for EEPROM writes with torque on, Data Range, Data
//! Length, Data Limit for a goal outside the position limits in position modes); a
//! velocity-based trapezoidal profile (Profile Velocity 0 = Velocity Limit, Profile
//! Acceleration 0 = infinite) advanced by real or stepped time; Moving, Moving Status, Present
//! Velocity and a plausible Present Current; hardware errors (Alert bit on every status, torque
//! off, cleared only by Reboot); the Bus Watchdog; Status Return Level; Return Delay Time;
//! Reg Write / Action; Reboot; Factory Reset; Clear.
//!
//! Simulator choices where the e-manual is silent: an instruction packet with a bad CRC is
//! ignored (no status); enabling torque sets Goal Position to Present Position; enabling torque
//! while a hardware error is latched fails with Result Fail; while the Bus Watchdog reads -1
//! only writing 0 to it is accepted (Data Range otherwise); the watchdog counts instruction
//! packets addressed to the servo (its ID, broadcast, or naming it in a sync/bulk packet).

mod bus;
mod faults;
pub mod memory;
mod monitor;
mod pty;
mod xm430;

pub use bus::{GripperState, Reply, SimBus, GOAL_LOG_CAPACITY, LINE_QUIET};
pub use faults::{FaultSpecError, FaultStats, Faults};
pub use monitor::{GoalCheck, GoalSample, JointLimit, Monitor, MonitorConfig, Violation, ViolationKind};
pub use pty::SimHandle;
pub use xm430::Xm430;
