//! The `sorter` binary: parses the command line, hands each command to its module in [`cli`], and maps errors to
//! the exit status (0 success, 2 input that cannot be used, 1 a failure while running).

mod cli;

use anyhow::{Context, Result};
use clap::Parser;
use cli::args::{Cli, Command};
use sorter::arm::ArmError;
use sorter::config::{Config, ConfigError};
use sorter::kinematics::IkError;
use sorter::InputError;
use std::process::ExitCode;
use std::sync::atomic::Ordering;

fn main() -> ExitCode {
    let args = Cli::parse();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            // Input that cannot be used exits 2; failures while running exit 1 (docs/architecture.md).
            let bad_input = e.chain().any(|c| {
                c.is::<ConfigError>()
                    || c.is::<IkError>()
                    || c.is::<InputError>()
                    || matches!(c.downcast_ref::<ArmError>(), Some(ArmError::Refused { .. }))
            });
            ExitCode::from(if bad_input { 2 } else { 1 })
        }
    }
}

fn run(args: Cli) -> Result<()> {
    let config = Config::load(&args.config)?;
    ctrlc::set_handler(|| cli::STOP.store(true, Ordering::Relaxed)).context("installing the Ctrl-C handler")?;
    match args.command {
        Command::Kin(c) => cli::kin::run(&config, c),
        Command::Bus(c) => cli::bus::run(&config, c),
        Command::Calibrate(a) => cli::calibrate::run(&config, a),
        Command::Register(a) => cli::register::run(&config, a),
        Command::Run(a) => cli::run::run(&config, a),
        Command::Detect(a) => cli::detect::run(&config, a),
        Command::DryRun(a) => cli::dry_run::run(&config, a),
        Command::Colors(c) => cli::colors::run(&config, &args.config, c),
        Command::Sim(c) => cli::sim::run(&config, c),
        Command::Move(a) => cli::move_arm::run(&config, a),
        Command::Handeye(a) => cli::handeye::run(&config, &args.config, a),
    }
}
