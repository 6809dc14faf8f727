//! `sorter run`: the sorting cell, simulated in this process (no `--port`) or on the real arm and camera. With
//! `--json` there is a report whatever happens: a run that fails before it begins has one saying why.

use super::args::{self, RunArgs};
use super::open::{connect, open_camera};
use super::output::{fmt3, print_json};
use super::{BadArgument, STOP};
use anyhow::{Context, Result};
use sorter::camera::settings::CameraSettings;
use sorter::cell;
use sorter::cell::live_view::{self, LiveView};
use sorter::cell::observe::{Fanout, Observer};
use sorter::cell::record::{self, Recorder};
use sorter::cell::report::{Outcome, RunReport, RunStatus};
use sorter::cell::run::{Cell, Options as RunOptions};
use sorter::cell::startup::Registration;
use sorter::config::{Config, ConfigSource};
use sorter::files;
use sorter::handeye::{self, HandEye};
use sorter::priority;
use sorter::simulated_cell::{self, Measure, SimReport};
use sorter::vision::detect::Detector;
use sorter::vision::localize::Localizer;
use sorter::vision::storage;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What a run reports: the controller's account, and on the simulated cell the simulator's beside it; on the real
/// cell the board's pose as measured first (`--handeye`) and what was done to the camera's automatic settings.
enum Report {
    Simulated(Box<SimReport>),
    Real(Box<Hardware>),
}

/// The real cell's report: the controller's account, the board's pose as measured first (`--handeye`), and the
/// camera's settings (None for a folder of recorded photos).
struct Hardware {
    report: RunReport,
    measured: Option<HandEye>,
    camera_settings: Option<CameraSettings>,
}

/// Runs the cell: the simulated one without `--port`, the real one with it; each refuses the other's flags. Its
/// report is printed as JSON or as a summary; with `--json`, a run that failed before it began prints a report of
/// the failure. The exit status is the run's.
/// With `--record`, the recording's files are written once the run has ended: the inputs it used, the report.
pub fn run(config: &Config, source: &ConfigSource, a: RunArgs) -> Result<()> {
    eprintln!("sorter: {}", source.describe());
    let standing = config.servos.realtime.then(priority::control_standing);
    if let Some(standing) = standing.filter(|s| !s.is_realtime()) {
        eprintln!(
            "sorter: warning: no real-time priority here: the control loop runs at {standing}, and on a busy machine \
             it can stall until the servos' Bus Watchdog stops the arm; to grant one, {}",
            priority::how_to_grant()
        );
    }
    let json = a.json;
    let record = a.record.clone();
    let (report, result, recorder) = match start(config, a) {
        Ok((report, result, recorder)) => (Some(report), result, recorder),
        Err(e) => (None, Err(e), None),
    };
    let doc = match &report {
        Some(Report::Simulated(r)) => Some(serde_json::to_value(r)?),
        Some(Report::Real(h)) => {
            let mut v = serde_json::to_value(&h.report)?;
            if let Some(m) = &h.measured {
                v["handeye"] = serde_json::to_value(m)?;
            }
            v["camera_settings"] = serde_json::to_value(&h.camera_settings)?;
            Some(v)
        }
        None => None,
    };
    if let (Some(recorder), Some(dir), Some(report)) = (recorder, &record, &report) {
        let (calibration, extrinsics, measured) = match report {
            Report::Simulated(r) => (&r.calibration, &r.extrinsics, r.handeye.as_ref().map(|m| &m.handeye)),
            Report::Real(h) => (&config.camera.calibration, &config.camera.extrinsics, h.measured.as_ref()),
        };
        let stats = recorder.finish();
        let dropped = match (stats.dropped_photos, stats.dropped_messages) {
            (0, 0) => String::new(),
            (p, m) => format!("; fell behind and dropped {p} photo(s) and {m} message(s)"),
        };
        eprintln!(
            "sorter: recorded {} photo(s) and {} message(s) into {}{dropped}",
            stats.photos,
            stats.messages,
            dir.display()
        );
        if let Some(e) = &stats.error {
            eprintln!("warning: the recording stopped early: {e}");
        }
        let measured = measured.map(|m| record::Measured { board: &m.board, extrinsics: m.extrinsics.as_ref() });
        record::save_inputs(dir, source.file(), calibration, extrinsics, measured)?;
        record::save_report(dir, doc.clone().unwrap_or_default(), &stats)?;
    }
    match (doc, &report, &result) {
        (Some(v), _, _) if json => print_json(v)?,
        (None, _, Err(e)) if json => print_json(serde_json::to_value(RunReport::failed(e))?)?,
        (_, Some(Report::Simulated(r)), _) => print_simulated(r),
        (_, Some(Report::Real(h)), _) => print_summary(&h.report),
        _ => {}
    }
    result
}

/// A run's options with a recorder observing it too (beside the live view, if any), started into `dir` (checked
/// already), if one is asked for; its writer is this binary (`sorter record-writer`).
fn recording(options: &RunOptions, dir: Option<&Path>) -> Result<(RunOptions, Option<Arc<Recorder>>)> {
    let Some(dir) = dir else { return Ok((options.clone(), None)) };
    let program = std::env::current_exe().context("finding the sorter binary to start the recording's writer")?;
    let recorder = Recorder::start(dir, &program)?;
    let shared = Arc::clone(&recorder);
    let mut observers: Vec<Arc<dyn Observer>> = vec![shared];
    observers.extend(options.observer.clone());
    let observer: Arc<dyn Observer> = match observers.len() {
        1 => observers.remove(0),
        _ => Arc::new(Fanout(observers)),
    };
    Ok((RunOptions { observer: Some(observer), ..options.clone() }, Some(recorder)))
}

/// The live view asked for by `--view`, serving already (so a refused address or a port in use is an error
/// before anything moves), its address printed.
fn live_view(config: &Config, addr: Option<&str>, public: bool) -> Result<Option<Arc<dyn Observer>>> {
    let Some(text) = addr else { return Ok(None) };
    let addr = live_view::parse_addr(text, public).map_err(|e| BadArgument::new("--view", e))?;
    let live = LiveView::start(addr, &config.colors, std::time::Duration::from_millis(config.servos.watchdog_ms) / 4)
        .map_err(|e| BadArgument::new("--view", format!("{e:#}")))?;
    eprintln!("sorter: live view at {}", live.url());
    Ok(Some(live))
}

/// Checks the arguments and runs the cell they ask for: its report and how it ended, or an error before there was
/// anything to report.
fn start(config: &Config, a: RunArgs) -> Result<(Report, Result<()>, Option<Arc<Recorder>>)> {
    let RunArgs {
        port,
        camera,
        register,
        skip_registration_check,
        scenario,
        faults,
        watch,
        handeye,
        annotate,
        record,
        view,
        view_public,
        json: _,
    } = a;
    let observer = live_view(config, view.as_deref(), view_public)?;
    let options = RunOptions { watch, annotate, observer };
    let record = record.as_deref();
    let measure = handeye.then_some(Measure::Marker { poses: config.handeye.poses });
    match port {
        None => {
            if camera.is_some() || register || skip_registration_check {
                return Err(BadArgument::new(
                    "--camera, --register, --skip-registration-check",
                    "need --port (a real arm)",
                )
                .into());
            }
            let (report, result, recorder) = simulated(config, scenario, faults.as_deref(), &options, record, measure)?;
            Ok((Report::Simulated(Box::new(report)), result, recorder))
        }
        Some(port) => {
            if scenario.is_some() || faults.is_some() {
                return Err(BadArgument::new("--scenario, --faults", "are for the simulated cell (no --port)").into());
            }
            let registration = match (register, skip_registration_check) {
                (true, _) => Registration::Register,
                (false, true) => Registration::Trust,
                (false, false) => Registration::Check,
            };
            let (hardware, result, recorder) =
                hardware(config, &port, camera, registration, &options, record, measure)?;
            Ok((Report::Real(Box::new(hardware)), result, recorder))
        }
    }
}

/// Every folder the run writes into, checked before anything moves; `input` is where its photos come from. A
/// recording's folder must not hold one already.
fn check_outputs(options: &RunOptions, record: Option<&Path>, input: Option<&Path>) -> Result<()> {
    let inputs = input.into_iter().collect::<Vec<_>>();
    if let Some(dir) = &options.annotate {
        files::prepare_output_dir(dir, &inputs).map_err(|e| BadArgument::new("--annotate", e.to_string()))?;
    }
    if let Some(dir) = record {
        record::check_dir(dir).map_err(|e| BadArgument::new("--record", e))?;
        files::prepare_output_dir(dir, &inputs).map_err(|e| BadArgument::new("--record", e.to_string()))?;
    }
    Ok(())
}

/// The simulated cell, end to end (with `measure`, the board's pose measured first): its report with the
/// simulator's truth, and how it ended.
fn simulated(
    config: &Config,
    scenario: Option<PathBuf>,
    faults: Option<&str>,
    options: &RunOptions,
    record: Option<&Path>,
    measure: Option<Measure>,
) -> Result<(SimReport, Result<()>, Option<Arc<Recorder>>)> {
    let (scenario, name) = super::open::scenario(config, scenario.as_deref())?;
    let faults = args::faults(config, faults)?;
    check_outputs(options, record, None)?;
    eprintln!(
        "sorter: running the simulated cell ({} objects from {}): simulated servos on a pseudo-terminal, rendered camera",
        scenario.objects.len(),
        name
    );
    let mut log = |line: &str| eprintln!("{line}");
    let (options, recorder) = recording(options, record)?;
    match simulated_cell::run(config, &scenario, faults, &options, measure, &STOP, &mut log) {
        Ok((report, result)) => Ok((report, result, recorder)),
        Err(e) => {
            // Failed before the cell started (its calibration): nothing worth keeping was recorded.
            if let (Some(recorder), Some(dir)) = (recorder, record) {
                recorder.finish();
                record::discard(dir);
            }
            Err(e)
        }
    }
}

/// The simulated cell's summary: the controller's, then the simulator's truth.
fn print_simulated(report: &SimReport) {
    print_summary(&report.run);
    let in_bin = |o: &&sorter::sim::world::WorldObject| o.final_place == format!("bin:{}", o.expected_bin);
    let binned = report.world.objects.iter().filter(in_bin).count();
    println!(
        "simulator: {binned} of {} objects in their bins, {} monitor violation(s); calibration from rendered photos ({})",
        report.world.objects.len(),
        report.violations,
        report.calibration.display()
    );
    for o in report.world.objects.iter().filter(|o| !in_bin(o)) {
        println!("  object {} ({} {}) ended on {}", o.id, o.color, o.kind, o.final_place);
    }
}

/// The cell on a real arm and camera, after the start-up checks (which move nothing); with `measure`, the board's
/// pose measured first. Its report (with the measurement and the camera's settings), and how it ended.
fn hardware(
    config: &Config,
    port: &str,
    camera: Option<String>,
    registration: Registration,
    options: &RunOptions,
    record: Option<&Path>,
    measure: Option<Measure>,
) -> Result<(Hardware, Result<()>, Option<Arc<Recorder>>)> {
    let source = camera.unwrap_or_else(|| config.camera.source.clone());
    check_outputs(options, record, Some(Path::new(&source)).filter(|p| p.is_dir()))?;
    let mut arm = connect(config, port)?;
    let (mut camera, calib) = open_camera(config, Some(source))?;
    let first = camera.grab().with_context(|| format!("photographing with {}", camera.describe()))?;
    cell::startup::check_registration(config, &calib, &first, registration, &mut |l| eprintln!("{l}"))?;
    let mut config = config.clone();
    let (mut localizer, mut reference) =
        storage::load_registration(&config, &config.camera.calibration, &config.camera.extrinsics)?;
    let mut measured = None;
    if let Some(Measure::Marker { poses }) = measure {
        let stored = Some(storage::load_extrinsics(&config.camera.extrinsics)?);
        let setup = handeye::Setup { config: &config, intrinsics: calib.intrinsics, stored, poses, stop: &STOP };
        let m = handeye::calibrate(&mut arm, camera.as_mut(), &setup, &mut handeye::Terminal::default())?;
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
    let (options, recorder) = recording(options, record)?;
    let mut cell = Cell { arm: &mut arm, detector: &detector, config, stop: &STOP, log: &mut log };
    let (report, result) = cell.run(camera.as_mut(), &options);
    let camera_settings = camera.settings().cloned();
    Ok((Hardware { report, measured, camera_settings }, result, recorder))
}

/// The run report's text summary: how it ended, the counts, where the time went, and each object that was not
/// sorted and each region the last photo showed, with why.
fn print_summary(report: &RunReport) {
    let count = |o: Outcome| report.objects.iter().filter(|x| x.outcome == o).count();
    let status = match &report.status {
        RunStatus::Done => "done".to_string(),
        RunStatus::NotCleared => "stopped, the board is not clear".to_string(),
        RunStatus::Interrupted => "interrupted (Ctrl-C; the arm holds where it was)".to_string(),
        RunStatus::Failed(e) => format!("stopped: {e}"),
    };
    let mut counts = format!(
        "{} sorted, {} skipped, {} missed",
        count(Outcome::Sorted),
        count(Outcome::Skipped),
        count(Outcome::Missed)
    );
    for (outcome, what) in [
        (Outcome::Dropped, "dropped but not confirmed"),
        (Outcome::Carried, "carried along"),
        (Outcome::Held, "in the gripper"),
        (Outcome::Gone, "gone"),
    ] {
        if count(outcome.clone()) > 0 {
            counts += &format!(", {} {what}", count(outcome));
        }
    }
    let left = match report.left.as_ref().map(|l| (l.objects.len(), l.regions.len())) {
        None => "no photo taken".to_string(),
        Some((n, 0)) => format!("{n} left on the board"),
        Some((n, m)) => format!("{n} object(s) and {m} region(s) not taken for objects left on the board"),
    };
    println!(
        "{status}: {counts}, {left}, in {:.1} s over {} photos ({:.1} per minute)",
        report.elapsed_s,
        report.passes.len(),
        report.sorted_per_min
    );
    let t = &report.time_s;
    println!(
        "time: motion {:.1} s, gripper {:.1} s, photos {:.1} s, parking {:.1} s (for {} of {} photos), planning {:.3} s, \
         waiting {:.1} s",
        t.motion,
        t.gripper,
        t.photos,
        t.parking,
        report.pass_photos.parked,
        report.pass_photos.parked + report.pass_photos.in_place,
        t.planning,
        t.waiting
    );
    for o in report.objects.iter().filter(|o| o.outcome != Outcome::Sorted) {
        let why = o.reason.clone().unwrap_or_else(|| "on the board, not yet tried".into());
        println!("  {} {} at ({}): {why}", o.color, o.kind, fmt3(&o.robot_mm));
    }
    for r in report.left.iter().flat_map(|l| &l.regions) {
        let at = match (r.robot_mm, r.reach_mm) {
            (Some(p), Some(reach)) => format!("at ({}), reaching {reach:.0} mm from there", fmt3(&p)),
            _ => format!("at pixel ({:.0}, {:.0})", r.pixel[0], r.pixel[1]),
        };
        println!("  a region {at}, not taken for objects: {}", r.reason);
    }
}
