//! `sorter run`: the sorting cell, simulated in this process (no `--port`) or on the real arm and camera.

use super::args::{self, RunArgs};
use super::open::{connect, open_camera};
use super::output::{fmt3, print_json};
use super::STOP;
use anyhow::{Context, Result};
use sorter::cell;
use sorter::cell::report::{Outcome, RunReport, RunStatus};
use sorter::cell::run::{Cell, Options as RunOptions};
use sorter::config::Config;
use sorter::handeye;
use sorter::sim::scenario::Scenario;
use sorter::sim::session::{self, Measure};
use sorter::vision::detect::Detector;
use sorter::vision::localize::Localizer;
use sorter::vision::storage;
use sorter::InputError;
use std::path::PathBuf;

/// The simulated cell's objects when no --scenario is given.
const DEFAULT_SCENARIO: &str = "scenarios/demo.toml";

/// Runs the cell: the simulated one without `--port`, the real one with it; each refuses the other's flags.
pub fn run(config: &Config, a: RunArgs) -> Result<()> {
    let RunArgs { port, camera, register, scenario, faults, watch, handeye, annotate, json } = a;
    let options = RunOptions { watch, annotate };
    let measure = handeye.then_some(Measure::Marker { poses: config.handeye.poses });
    match port {
        None => {
            if camera.is_some() || register {
                return Err(InputError("--camera and --register need --port (a real arm)".into()).into());
            }
            simulated(config, scenario, faults.as_deref(), &options, measure, json)
        }
        Some(port) => {
            if scenario.is_some() || faults.is_some() {
                return Err(InputError("--scenario and --faults are for the simulated cell (no --port)".into()).into());
            }
            hardware(config, &port, camera, register, &options, measure, json)
        }
    }
}

/// The simulated cell, end to end: its report, and the simulator's truth.
fn simulated(
    config: &Config,
    scenario: Option<PathBuf>,
    faults: Option<&str>,
    options: &RunOptions,
    measure: Option<Measure>,
    json: bool,
) -> Result<()> {
    let path = scenario.unwrap_or_else(|| PathBuf::from(DEFAULT_SCENARIO));
    let scenario = Scenario::load(&path, config)?;
    let faults = args::faults(faults)?;
    eprintln!(
        "sorter: running the simulated cell ({} objects from {}): simulated servos on a pseudo-terminal, rendered camera",
        scenario.objects.len(),
        path.display()
    );
    let mut log = |line: &str| eprintln!("{line}");
    let (report, result) = session::run(config, &scenario, faults, options, measure, &STOP, &mut log)?;
    if json {
        print_json(serde_json::to_value(&report)?)?;
    } else {
        print_summary(&report.run);
        let binned = report.world.objects.iter().filter(|o| o.final_place == format!("bin:{}", o.expected_bin)).count();
        println!(
            "simulator: {binned} of {} objects in their bins, {} monitor violation(s); calibration from rendered photos ({})",
            report.world.objects.len(),
            report.violations,
            report.calibration.display()
        );
        for o in report.world.objects.iter().filter(|o| o.final_place != format!("bin:{}", o.expected_bin)) {
            println!("  object {} ({} {}) ended on {}", o.id, o.color, o.kind, o.final_place);
        }
    }
    result
}

/// The cell on a real arm and camera, after the start-up checks; with `measure`, the board's pose measured first.
fn hardware(
    config: &Config,
    port: &str,
    camera: Option<String>,
    register: bool,
    options: &RunOptions,
    measure: Option<Measure>,
    json: bool,
) -> Result<()> {
    let mut arm = connect(config, port)?;
    let (mut camera, calib) = open_camera(config, camera)?;
    let first = camera.grab().with_context(|| format!("photographing with {}", camera.describe()))?;
    cell::startup::check_registration(config, &calib, &first, register, &mut |l| eprintln!("{l}"))?;
    let mut config = config.clone();
    let (mut localizer, mut reference) =
        storage::load_registration(&config, &config.camera.calibration, &config.camera.extrinsics)?;
    let mut measured = None;
    if let Some(Measure::Marker { poses }) = measure {
        let stored = Some(storage::load_extrinsics(&config.camera.extrinsics)?);
        let setup = handeye::Setup { config: &config, intrinsics: calib.intrinsics, stored, poses, stop: &STOP };
        let m = handeye::calibrate(&mut arm, camera.as_mut(), &setup, &mut handeye::Terminal)?;
        let e = m.extrinsics.as_ref().context("the measurement has no registration")?;
        localizer = Localizer::new(calib.intrinsics, &e.camera_from_board, &m.board, config.objects.ball_radius_mm);
        reference = e.board_light.clone().or(reference);
        config.board.robot_from_board = (&m.board).into();
        measured = Some(m);
    }
    let config = &config;
    if reference.is_none() {
        eprintln!("{}", storage::no_reference_note(&config.camera.extrinsics));
    }
    let detector = Detector::new(config, Some(localizer), true).with_reference(reference);
    eprintln!("sorter: running the cell on {port} with {}", camera.describe());
    let mut log = |line: &str| eprintln!("{line}");
    let mut cell = Cell { arm: &mut arm, detector: &detector, config, stop: &STOP, log: &mut log };
    let (report, result) = cell.run(camera.as_mut(), options);
    if json {
        let mut v = serde_json::to_value(&report)?;
        if let Some(m) = &measured {
            v["handeye"] = serde_json::to_value(m)?;
        }
        v["camera_settings"] = serde_json::to_value(camera.settings())?;
        print_json(v)?;
    } else {
        print_summary(&report);
    }
    result
}

/// The run report's text summary: the counts, where the time went, and each object that was not sorted.
fn print_summary(report: &RunReport) {
    let count = |o: Outcome| report.objects.iter().filter(|x| x.outcome == o).count();
    let status = match &report.status {
        RunStatus::Done => "done".to_string(),
        RunStatus::Interrupted => "interrupted (Ctrl-C; the arm holds where it was)".to_string(),
        RunStatus::Failed(e) => format!("stopped: {e}"),
    };
    println!(
        "{status}: {} sorted, {} skipped, {} missed, {} left on the board, in {:.1} s over {} photos ({:.1} per minute)",
        count(Outcome::Sorted),
        count(Outcome::Skipped),
        count(Outcome::Missed),
        count(Outcome::OnBoard),
        report.elapsed_s,
        report.passes.len(),
        report.sorted_per_min
    );
    let t = &report.time_s;
    println!(
        "time: motion {:.1} s, gripper {:.1} s, photos {:.1} s, parking {:.1} s, planning {:.3} s, waiting {:.1} s",
        t.motion, t.gripper, t.photos, t.parking, t.planning, t.waiting
    );
    for o in report.objects.iter().filter(|o| o.reason.is_some()) {
        println!("  {} {} at ({}): {}", o.color, o.kind, fmt3(&o.robot_mm), o.reason.as_deref().unwrap_or(""));
    }
}
