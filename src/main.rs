//! The `sorter` binary: parses the command line, hands each command to its module in [`cli`], and maps errors to
//! the exit status (0 success, 2 input that cannot be used, 1 a failure while running or Ctrl-C).

mod cli;

use anyhow::{Context, Result};
use clap::Parser;
use cli::args::{Cli, Command};
use cli::BadArgument;
use sorter::arm::{ArmError, PortError};
use sorter::camera::CameraError;
use sorter::cell::startup::RegistrationRefused;
use sorter::config::{ConfigError, ConfigSource, ENV_VAR};
use sorter::files::FileError;
use sorter::handeye;
use sorter::kinematics::IkError;
use sorter::sim::servos::FaultSpecError;
use sorter::sim::SimError;
use sorter::vision::learn::LearnError;
use sorter::vision::photo::PhotoError;
use sorter::vision::storage::StorageError;
use sorter::vision::VisionError;
use std::process::ExitCode;
use std::sync::atomic::Ordering;

fn main() -> ExitCode {
    // First, so that Ctrl-C at any moment from here on is seen by the command (which stops cleanly), never the
    // default that kills the process halfway through writing a file.
    let handler = ctrlc::set_handler(|| cli::STOP.store(true, Ordering::Relaxed));
    let args = Cli::parse();
    match handler.context("installing the Ctrl-C handler").and_then(|()| run(args)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(if bad_input(&e) { 2 } else { 1 })
        }
    }
}

/// Whether an error is about input that cannot be used (exit status 2), rather than a failure while running or
/// Ctrl-C (exit status 1): any error of an input kind in its chain decides (docs/architecture.md).
fn bad_input(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.is::<ConfigError>()
            || c.is::<IkError>()
            || c.is::<BadArgument>()
            || c.is::<FileError>()
            || c.is::<PhotoError>()
            || c.is::<StorageError>()
            || c.is::<PortError>()
            || c.is::<FaultSpecError>()
            || c.is::<SimError>()
            || c.is::<RegistrationRefused>()
            || c.is::<handeye::Refused>()
            || matches!(c.downcast_ref::<LearnError>(), Some(LearnError::Refused(_)))
            || matches!(c.downcast_ref::<ArmError>(), Some(ArmError::Refused { .. }))
            || matches!(c.downcast_ref::<LearnError>(), Some(LearnError::Vision(v)) if vision_bad_input(v))
            || c.downcast_ref::<VisionError>().is_some_and(vision_bad_input)
            || matches!(c.downcast_ref::<CameraError>(), Some(v) if !matches!(v, CameraError::NoFrame { .. } | CameraError::OpenCv { .. }))
    })
}

/// Whether a perception error is about its input (not OpenCV's own failure, nor Ctrl-C).
fn vision_bad_input(e: &VisionError) -> bool {
    !matches!(e, VisionError::OpenCv(_) | VisionError::Interrupted)
}

/// Runs the command with the config it names (a replayed recording's own config for `dry-run` without `--config`).
fn run(args: Cli) -> Result<()> {
    match &args.command {
        Command::Init(a) => return cli::init::run(a),
        Command::RecordWriter(a) => return cli::record_writer::run(a),
        _ => {}
    }
    let cwd = std::env::current_dir().context("reading the working directory")?;
    let recorded = match (&args.command, &args.config) {
        (Command::DryRun(a), None) => cli::dry_run::recorded_config(&a.images),
        _ => None,
    };
    let flag = args.config.as_deref().or(recorded.as_deref());
    let source = ConfigSource::find(flag, std::env::var_os(ENV_VAR).as_deref(), &cwd);
    let config = source.load()?;
    let config_file = source.file();
    match args.command {
        Command::Kin(c) => cli::kin::run(&config, c),
        Command::Bus(c) => cli::bus::run(&config, c),
        Command::Calibrate(a) => cli::calibrate::run(&config, a),
        Command::Register(a) => cli::register::run(&config, a),
        Command::Run(a) => cli::run::run(&config, &source, a),
        Command::Detect(a) => cli::detect::run(&config, a),
        Command::DryRun(a) => cli::dry_run::run(&config, a),
        Command::Colors(c) => cli::colors::run(&config, config_file, c),
        Command::Sim(c) => cli::sim::run(&config, c),
        Command::Move(a) => cli::move_arm::run(&config, a),
        Command::Handeye(a) => cli::handeye::run(&config, config_file, a),
        Command::Doctor(a) => cli::doctor::run(&config, a),
        Command::Init(_) | Command::RecordWriter(_) => unreachable!("handled before the config is loaded"),
    }
}
