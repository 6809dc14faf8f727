//! The `sorter` command line: the grammar in [`args`], one module per command, shared printing in [`output`].
//! Each command module's `run` takes the config and its parsed arguments and prints its results.

pub mod args;
pub mod bus;
pub mod calibrate;
pub mod colors;
pub mod detect;
pub mod doctor;
pub mod dry_run;
pub mod handeye;
pub mod init;
pub mod kin;
pub mod move_arm;
mod open;
mod output;
pub mod record_writer;
pub mod register;
pub mod run;
pub mod sim;

use std::sync::atomic::{AtomicBool, Ordering};

/// Set by Ctrl-C: long-running commands stop cleanly (a move holds position, nothing half-written is kept).
pub static STOP: AtomicBool = AtomicBool::new(false);

/// Ctrl-C's error if it was pressed: checked before a command writes what it made.
pub fn check_stop() -> Result<(), sorter::Interrupted> {
    match STOP.load(Ordering::Relaxed) {
        true => Err(sorter::Interrupted),
        false => Ok(()),
    }
}

/// An argument that cannot be used (exit status 2): the flag and the reason.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BadArgument {
    pub flag: String,
    pub reason: String,
}

impl BadArgument {
    /// `flag`'s value cannot be used, because `reason`.
    pub fn new(flag: &str, reason: impl Into<String>) -> BadArgument {
        BadArgument { flag: flag.to_string(), reason: reason.into() }
    }
}

impl std::fmt::Display for BadArgument {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.flag, self.reason)
    }
}

impl std::error::Error for BadArgument {}

/// The config file `--write` puts results into: refused (before anything is measured) when the config is the
/// built-in default, which has no file.
pub fn config_to_write(file: Option<&std::path::Path>) -> Result<&std::path::Path, BadArgument> {
    file.ok_or_else(|| {
        BadArgument::new(
            "--write",
            "the config is the built-in default, which has no file to write into: `sorter init DIR` writes one to \
             edit (then run from DIR, or pass --config DIR/config/sorter.toml)",
        )
    })
}
