//! The `sorter` command line: the grammar in [`args`], one module per command, shared printing in [`output`].
//! Each command module's `run` takes the config and its parsed arguments and prints its results.

pub mod args;
pub mod bus;
pub mod calibrate;
pub mod colors;
pub mod detect;
pub mod dry_run;
pub mod handeye;
pub mod kin;
pub mod move_arm;
mod open;
mod output;
pub mod register;
pub mod run;
pub mod sim;

use std::sync::atomic::AtomicBool;

/// Set by Ctrl-C: long-running commands stop cleanly (a move holds position).
pub static STOP: AtomicBool = AtomicBool::new(false);
