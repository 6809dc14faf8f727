//! The `sorter` command line: argument parsing and output formatting only.

use anyhow::{bail, Context, Result};
use clap::{ArgGroup, Args, Parser, Subcommand, ValueEnum};
use serde_json::json;
use sorter::arm::{self, Arm, ArmError, ArmSpec};
use sorter::cell;
use sorter::cell::plan::Planner;
use sorter::cell::run::{Cell, Options as RunOptions, Outcome, RunReport, Status};
use sorter::cell::{dry_run, perception};
use sorter::config::{Config, ConfigError, DEFAULT_PATH};
use sorter::dynamixel::{Client, ClientConfig};
use sorter::kinematics::{rows, IkError, Joints, Pose};
use sorter::sim::photos::{self, Lens, PhotoRequest};
use sorter::sim::scenario::Scenario;
use sorter::sim::servos::Faults;
use sorter::sim::session;
use sorter::vision::board::{self, Pattern};
use sorter::vision::calibration::{self, Model};
use sorter::vision::detect::{Detection, Detector, Frame};
use sorter::vision::localize::Localizer;
use sorter::vision::registration;
use sorter::vision::storage::{self, CameraFile, ExtrinsicsFile};
use sorter::vision::{annotate, color};
use sorter::InputError;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The simulated cell's objects when no --scenario is given.
const DEFAULT_SCENARIO: &str = "scenarios/demo.toml";

/// Set by Ctrl-C: long-running commands stop cleanly (a move holds position).
static STOP: AtomicBool = AtomicBool::new(false);

/// Vision-guided colour sorting on an OpenManipulator-X.
#[derive(Parser)]
#[command(name = "sorter", version, about)]
struct Cli {
    /// The cell's configuration file.
    #[arg(long, global = true, default_value = DEFAULT_PATH)]
    config: PathBuf,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Kinematics by hand: forward, inverse, Jacobian.
    #[command(subcommand)]
    Kin(Kin),
    /// The Dynamixel bus: find servos, serve a simulated arm, time the control cycle.
    #[command(subcommand)]
    Bus(Bus),
    /// Camera intrinsics from photos of the checkerboard; writes calib/camera.yml and a coverage picture.
    Calibrate {
        /// Folder of photos of the board in varied poses.
        #[arg(long)]
        images: PathBuf,
        /// Inner corners as OpenCV counts them, COLSxROWS (default: the config's board).
        #[arg(long)]
        pattern: Option<String>,
        /// Square size in mm (default: the config's).
        #[arg(long)]
        square_mm: Option<f64>,
        #[arg(long, value_enum, default_value_t = ModelArg::Pinhole)]
        model: ModelArg,
        /// Where to write the calibration (default: the config's camera.calibration).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// The camera's pose from one photo of the board on the table; writes calib/extrinsics.yml.
    Register {
        image: PathBuf,
        /// The camera calibration (default: the config's camera.calibration).
        #[arg(long)]
        calib: Option<PathBuf>,
        /// Where to write the registration (default: the config's camera.extrinsics).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// The sorting cell. Without --port, the simulated cell (servos on a pseudo-terminal, a rendered camera).
    Run {
        /// Serial port of the arm's bus (e.g. /dev/ttyUSB0); without it the simulated cell runs.
        #[arg(long)]
        port: Option<String>,
        /// With --port: a V4L2 camera index or path, or a folder of images (default: the config's camera.source).
        #[arg(long)]
        camera: Option<String>,
        /// With --port: register the camera again from its first photo (of the empty board) and save it.
        #[arg(long)]
        register: bool,
        /// The simulated cell's objects (default: scenarios/demo.toml).
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Faults injected on the simulated bus, e.g. `drop=0.01,corrupt=0.01,seed=3`.
        #[arg(long)]
        faults: Option<String>,
        /// Keep photographing an empty board instead of stopping.
        #[arg(long)]
        watch: bool,
        /// Keep every photo with its detections drawn in this folder.
        #[arg(long, value_name = "DIR")]
        annotate: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Coloured objects in one photo, with their robot-frame positions when the camera is calibrated and registered.
    Detect {
        image: PathBuf,
        /// The camera calibration (default: the config's camera.calibration, if it exists).
        #[arg(long)]
        calib: Option<PathBuf>,
        /// The registration (default: the config's camera.extrinsics, if it exists).
        #[arg(long)]
        extrinsics: Option<PathBuf>,
        /// Search the whole photo, not only the board.
        #[arg(long)]
        no_board: bool,
        /// Write the photo with the detections drawn on it.
        #[arg(long, value_name = "OUT.png")]
        annotate: Option<PathBuf>,
        /// Write each colour's mask (mask_COLOUR.png) into this folder, to tune the HSV ranges.
        #[arg(long, value_name = "DIR")]
        masks: Option<PathBuf>,
        /// Print the HSV spread of this region (pixels) and a range that covers it, to set a colour's range.
        #[arg(long, num_args = 4, value_names = ["X", "Y", "W", "H"])]
        hsv: Option<Vec<i32>>,
        #[arg(long)]
        json: bool,
    },
    /// The perception pipeline on recorded frames: each frame's detections and robot-frame positions; moves nothing.
    DryRun {
        /// Folder of frames (e.g. written by `sorter sim render`).
        #[arg(long)]
        images: PathBuf,
        /// Write each frame with its detections drawn into this folder.
        #[arg(long, value_name = "DIR")]
        annotate: Option<PathBuf>,
        /// The camera calibration (default: the config's camera.calibration, if it exists).
        #[arg(long)]
        calib: Option<PathBuf>,
        /// The registration (default: the config's camera.extrinsics, if it exists).
        #[arg(long)]
        extrinsics: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// The simulated cell: rendered photos.
    #[command(subcommand)]
    Sim(Sim),
    /// One smooth move: reads where the arm is, enables torque and streams a quintic to the target.
    #[command(group(ArgGroup::new("target").required(true).args(["joints", "pose"])))]
    Move {
        /// Serial port of the bus (e.g. /dev/ttyUSB0, or the path `sorter bus sim` prints).
        #[arg(long)]
        port: String,
        /// Target joint angles (degrees).
        #[arg(long, num_args = 4, value_names = ["Q1", "Q2", "Q3", "Q4"], allow_negative_numbers = true)]
        joints: Option<Vec<f64>>,
        /// Target grasp point (mm) and pitch (degrees, 90 = pointing down).
        #[arg(long, num_args = 4, value_names = ["X", "Y", "Z", "PITCH"], allow_negative_numbers = true)]
        pose: Option<Vec<f64>>,
        /// Open or close the gripper after the move.
        #[arg(long)]
        gripper: Option<GripperArg>,
        /// Take at least this long (seconds); by default as fast as the configured limits allow.
        #[arg(long, default_value_t = 0.0)]
        duration: f64,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum ModelArg {
    Pinhole,
    Fisheye,
}

#[derive(Subcommand)]
enum Sim {
    /// Write rendered frames of a scenario from the cell camera, with their ground truth (truth.json), and with
    /// --calibration-views, photos of a hand-held board for `calibrate`.
    Render {
        /// The objects (default: none, an empty board).
        #[arg(long)]
        scenario: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Frames of the scenario, 1/fps apart from t = 0.
        #[arg(long, default_value_t = 1)]
        frames: usize,
        #[arg(long, default_value_t = 10.0)]
        fps: f64,
        /// Also this many photos of a hand-held board in varied poses.
        #[arg(long, default_value_t = 0)]
        calibration_views: usize,
        /// The simulated camera's lens.
        #[arg(long, value_enum, default_value_t = ModelArg::Pinhole)]
        lens: ModelArg,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum GripperArg {
    Open,
    Closed,
}

#[derive(Subcommand)]
enum Bus {
    /// Find servos: id, model and firmware of every servo that answers a broadcast ping.
    Scan {
        #[arg(long)]
        port: String,
        /// Baud rate (default: the config's).
        #[arg(long)]
        baud: Option<u32>,
        #[arg(long)]
        json: bool,
    },
    /// Serve a simulated arm (the config's five XM430-W350s) on a pseudo-terminal until interrupted.
    Sim {
        /// Also make a symlink at this path to the pseudo-terminal, for a stable name.
        #[arg(long)]
        link: Option<PathBuf>,
        /// Faults to inject, e.g. `drop=0.01,corrupt=0.01,delay=0.02:3ms,silent=13,seed=7`.
        #[arg(long)]
        faults: Option<String>,
    },
    /// Control-cycle timing: sync write of goals (the present positions: nothing moves) + sync read of positions.
    Bench {
        #[arg(long)]
        port: String,
        #[arg(long, default_value_t = 1000)]
        cycles: usize,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum Kin {
    /// Forward kinematics: the grasp point and pitch for joint angles (degrees).
    #[command(allow_negative_numbers = true)]
    Fk {
        #[command(flatten)]
        joints: JointArgs,
        #[arg(long)]
        json: bool,
    },
    /// Inverse kinematics: joint angles (degrees) for a grasp point (mm) and pitch (degrees, 90 = pointing down).
    #[command(allow_negative_numbers = true)]
    Ik {
        x: f64,
        y: f64,
        z: f64,
        pitch: f64,
        /// Choose the solution nearest these joint angles (degrees); default the init pose.
        #[arg(long, num_args = 4, value_names = ["Q1", "Q2", "Q3", "Q4"], allow_negative_numbers = true)]
        near: Option<Vec<f64>>,
        #[arg(long)]
        json: bool,
    },
    /// The geometric Jacobian (6x4) and manipulability at joint angles (degrees).
    #[command(allow_negative_numbers = true)]
    Jacobian {
        #[command(flatten)]
        joints: JointArgs,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
struct JointArgs {
    q1: f64,
    q2: f64,
    q3: f64,
    q4: f64,
}

impl JointArgs {
    fn joints(&self) -> Joints {
        Joints::from_deg([self.q1, self.q2, self.q3, self.q4])
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            // Input that cannot be used exits 2; failures while running exit 1 (design.md).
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

fn run(cli: Cli) -> Result<()> {
    let config = Config::load(&cli.config)?;
    ctrlc::set_handler(|| STOP.store(true, Ordering::Relaxed)).context("installing the Ctrl-C handler")?;
    match cli.command {
        Command::Kin(k) => kin(&config, k),
        Command::Bus(b) => bus(&config, b),
        Command::Move { port, joints, pose, gripper, duration } => {
            move_arm(&config, &port, joints, pose, gripper, duration)
        }
        Command::Calibrate { images, pattern, square_mm, model, out, json } => {
            calibrate(&config, &images, pattern.as_deref(), square_mm, model, out, json)
        }
        Command::Register { image, calib, out, json } => register(&config, &image, calib, out, json),
        Command::Run { port, camera, register, scenario, faults, watch, annotate, json } => {
            let options = RunOptions { watch, annotate };
            match port {
                None => {
                    if camera.is_some() || register {
                        return Err(InputError("--camera and --register need --port (a real arm)".into()).into());
                    }
                    run_simulated(&config, scenario, faults.as_deref(), &options, json)
                }
                Some(port) => {
                    if scenario.is_some() || faults.is_some() {
                        return Err(InputError(
                            "--scenario and --faults are for the simulated cell (no --port)".into(),
                        )
                        .into());
                    }
                    run_hardware(&config, &port, camera, register, &options, json)
                }
            }
        }
        Command::Detect { image, calib, extrinsics, no_board, annotate, masks, hsv, json } => {
            let localizer = localizer(&config, calib, extrinsics)?;
            let tools = Tuning { masks, hsv };
            detect(&config, &image, localizer, !no_board, annotate, &tools, json)
        }
        Command::DryRun { images, annotate, calib, extrinsics, json } => {
            let localizer = localizer(&config, calib, extrinsics)?;
            dry_run(&config, &images, localizer, annotate, json)
        }
        Command::Sim(Sim::Render { scenario, out, frames, fps, calibration_views, lens, seed }) => {
            if !(fps.is_finite() && fps > 0.0) {
                return Err(InputError(format!("--fps {fps}: must be above 0")).into());
            }
            let scenario = match scenario {
                Some(path) => Scenario::load(&path, &config)?,
                None => Scenario::default(),
            };
            let lens = match lens {
                ModelArg::Pinhole => Lens::Pinhole,
                ModelArg::Fisheye => Lens::Fisheye,
            };
            let req = PhotoRequest { frames, fps, calibration_views, lens, seed };
            let truth = photos::render_photos(&config, &scenario, &out, &req)?;
            let n = |k: &str| truth[k].as_array().map_or(0, Vec::len);
            println!(
                "wrote {} frame(s) and {} calibration photo(s) with truth.json to {}",
                n("frames"),
                n("calibration_views"),
                out.display()
            );
            Ok(())
        }
    }
}

/// "10x4" as a pattern of the config's square size (or `square_mm`).
fn pattern_arg(config: &Config, text: Option<&str>, square_mm: Option<f64>) -> Result<Pattern> {
    let [cols, rows] = match text {
        None => config.board.inner_corners,
        Some(t) => {
            let bad = || InputError(format!("--pattern {t}: expected COLSxROWS inner corners, e.g. 10x4"));
            let (c, r) = t.split_once(['x', 'X']).ok_or_else(bad)?;
            let (c, r): (u32, u32) = (c.trim().parse().map_err(|_| bad())?, r.trim().parse().map_err(|_| bad())?);
            if c < 2 || r < 2 {
                return Err(bad().into());
            }
            [c, r]
        }
    };
    let square_mm = square_mm.unwrap_or(config.board.square_mm);
    if !(square_mm.is_finite() && square_mm > 0.0) {
        return Err(InputError(format!("--square-mm {square_mm}: must be above 0")).into());
    }
    Ok(Pattern { cols, rows, square_mm })
}

/// A one-line progress bar on stderr, when stderr is a terminal.
fn progress(label: &str, i: usize, n: usize, item: &Path) {
    use std::io::{IsTerminal, Write};
    let mut err = std::io::stderr();
    if !err.is_terminal() {
        return;
    }
    let width = 30;
    let done = (i + 1) * width / n.max(1);
    let name = item.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
    let _ = write!(err, "\r{label} [{}{}] {}/{n} {name:<30}", "#".repeat(done), ".".repeat(width - done), i + 1);
    if i + 1 == n {
        let _ = writeln!(err);
    }
    let _ = err.flush();
}

fn calibrate(
    config: &Config,
    images: &Path,
    pattern: Option<&str>,
    square_mm: Option<f64>,
    model: ModelArg,
    out: Option<PathBuf>,
    json: bool,
) -> Result<()> {
    let pattern = pattern_arg(config, pattern, square_mm)?;
    let model = match model {
        ModelArg::Pinhole => Model::Pinhole,
        ModelArg::Fisheye => Model::Fisheye,
    };
    let out = out.unwrap_or_else(|| config.camera.calibration.clone());
    let files = board::image_files(images)?;
    let n = files.len();
    let detection = calibration::detect(&files, &pattern, |i, f| progress("finding corners", i, n, f))?;
    let (width, height) = (detection.width, detection.height);
    let cal = calibration::calibrate(detection, &pattern, model)?;
    let file = CameraFile {
        intrinsics: cal.intrinsics,
        avg_reprojection_error: cal.rms_px,
        per_view_errors: cal.per_view.clone(),
    };
    // The picture first: if it cannot be written, the old calibration stays as it was.
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "camera".into());
    let coverage = out.with_file_name(format!("{stem}_coverage.png"));
    storage::write_png(&coverage, &calibration::coverage_picture(&cal.views, width, height)?)?;
    storage::save_camera(&out, &file)?;
    let i = &cal.intrinsics;
    let (sector, classic) = calibration::detector_counts(&cal.views);
    if json {
        return print_json(json!({
            "rms_px": cal.rms_px,
            "images_used": cal.views.len(),
            "images_rejected": cal.rejected.iter().map(|r| json!({"file": r.file, "reason": r.reason})).collect::<Vec<_>>(),
            "per_view_errors": cal.per_view.iter().map(|(f, e)| json!({"file": f, "error_px": e})).collect::<Vec<_>>(),
            "camera_matrix": i.camera_matrix(),
            "distortion": i.distortion.coefficients(),
            "distortion_model": match model { Model::Pinhole => "pinhole", Model::Fisheye => "fisheye" },
            "image_size": [width, height],
            "output": out,
            "coverage": coverage,
        }));
    }
    println!(
        "calibrated from {} of {n} photos ({sector} by the sector detector, {classic} by the classic one)",
        cal.views.len()
    );
    println!("rms reprojection error {:.3} px", cal.rms_px);
    println!("fx {:.2}  fy {:.2}  cx {:.2}  cy {:.2} px ({width}x{height})", i.fx, i.fy, i.cx, i.cy);
    println!(
        "distortion ({}) {}",
        match model {
            Model::Pinhole => "k1 k2 p1 p2 k3",
            Model::Fisheye => "k1 k2 k3 k4",
        },
        fmt3(&i.distortion.coefficients())
    );
    for (f, e) in &cal.per_view {
        println!("  {f:<28} {e:.3} px");
    }
    for r in &cal.rejected {
        println!("  {:<28} rejected: {}", r.file, r.reason);
    }
    println!("wrote {} and the coverage picture {}", out.display(), coverage.display());
    Ok(())
}

fn register(config: &Config, image: &Path, calib: Option<PathBuf>, out: Option<PathBuf>, json: bool) -> Result<()> {
    let calib = calib.unwrap_or_else(|| config.camera.calibration.clone());
    let out = out.unwrap_or_else(|| config.camera.extrinsics.clone());
    let camera = storage::load_camera(&calib)?;
    let gray = board::load_gray(image)?;
    let pattern = pattern_arg(config, None, None)?;
    let hint = nalgebra::Point3::from(config.camera.position_hint_mm);
    let reg = registration::register(&gray, &camera.intrinsics, &pattern, &config.robot_from_board(), &hint)
        .with_context(|| format!("registering {}", image.display()))?;
    storage::save_extrinsics(
        &out,
        &ExtrinsicsFile { camera_from_board: reg.camera_from_board, reprojection_error: reg.rms_px },
    )?;
    let p = reg.camera_in_robot_mm;
    if json {
        return print_json(json!({
            "camera_from_board": rows(&reg.camera_from_board.to_homogeneous()),
            "reprojection_error_px": reg.rms_px,
            "camera_position_robot_mm": [p.x, p.y, p.z],
            "reordered": reg.reordered,
            "hint_distance_mm": reg.hint_distance_mm,
            "output": out,
        }));
    }
    println!("camera at ({}) mm in the robot frame, reprojection error {:.3} px", fmt3(&[p.x, p.y, p.z]), reg.rms_px);
    if reg.reordered {
        println!("note: the detector listed the corners from the board's far end; reordered to match the config");
    }
    if reg.hint_distance_mm > 150.0 {
        eprintln!(
            "warning: that is {:.0} mm from camera.position_hint_mm; check the board's pose in the config",
            reg.hint_distance_mm
        );
    }
    println!("wrote {}", out.display());
    Ok(())
}

/// The simulated cell, end to end: its report, and the simulator's truth.
fn run_simulated(
    config: &Config,
    scenario: Option<PathBuf>,
    faults: Option<&str>,
    options: &RunOptions,
    json: bool,
) -> Result<()> {
    let path = scenario.unwrap_or_else(|| PathBuf::from(DEFAULT_SCENARIO));
    let scenario = Scenario::load(&path, config)?;
    let faults = fault_arg(faults)?;
    eprintln!(
        "sorter: running the simulated cell ({} objects from {}): simulated servos on a pseudo-terminal, rendered camera",
        scenario.objects.len(),
        path.display()
    );
    let mut log = |line: &str| eprintln!("{line}");
    let (report, result) = session::run(config, &scenario, faults, options, &STOP, &mut log)?;
    if json {
        print_json(serde_json::to_value(&report)?)?;
    } else {
        print_run_summary(&report.run);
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

/// A `--faults` spec (none: no faults).
fn fault_arg(spec: Option<&str>) -> Result<Faults> {
    match spec {
        Some(spec) => Ok(spec.parse().map_err(|e| InputError(format!("--faults: {e}")))?),
        None => Ok(Faults::default()),
    }
}

/// The cell on a real arm and camera, after the start-up checks.
fn run_hardware(
    config: &Config,
    port: &str,
    camera: Option<String>,
    register: bool,
    options: &RunOptions,
    json: bool,
) -> Result<()> {
    let mut arm = connect(config, port)?;
    let source = camera.unwrap_or_else(|| config.camera.source.clone());
    let mut camera = sorter::camera::open(&source, config.camera.width, config.camera.height)?;
    let calib = storage::load_camera(&config.camera.calibration)?;
    let i = &calib.intrinsics;
    if (i.width, i.height) != (config.camera.width, config.camera.height) {
        return Err(InputError(format!(
            "{} is for {}x{} photos but the camera is set to {}x{} (camera.width, camera.height): calibrate again",
            config.camera.calibration.display(),
            i.width,
            i.height,
            config.camera.width,
            config.camera.height
        ))
        .into());
    }
    let first = camera.grab().with_context(|| format!("photographing with {}", camera.describe()))?;
    cell::startup::check_registration(config, &calib, &first, register, &mut |l| eprintln!("{l}"))?;
    let localizer = storage::load_localizer(config, &config.camera.calibration, &config.camera.extrinsics)?;
    let detector = Detector::new(config, Some(localizer), true);
    eprintln!("sorter: running the cell on {port} with {}", camera.describe());
    let mut log = |line: &str| eprintln!("{line}");
    let mut cell = Cell { arm: &mut arm, detector: &detector, config, stop: &STOP, log: &mut log };
    let (report, result) = cell.run(camera.as_mut(), options);
    if json {
        print_json(serde_json::to_value(&report)?)?;
    } else {
        print_run_summary(&report);
    }
    result
}

fn print_run_summary(report: &RunReport) {
    let count = |o: Outcome| report.objects.iter().filter(|x| x.outcome == o).count();
    let status = match &report.status {
        Status::Done => "done".to_string(),
        Status::Interrupted => "interrupted (Ctrl-C; the arm holds where it was)".to_string(),
        Status::Failed(e) => format!("stopped: {e}"),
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

/// The localizer from the given calibration files, or the config's if both exist; None (pixels only) otherwise.
fn localizer(config: &Config, calib: Option<PathBuf>, extrinsics: Option<PathBuf>) -> Result<Option<Localizer>> {
    let given = calib.is_some() || extrinsics.is_some();
    let calib = calib.unwrap_or_else(|| config.camera.calibration.clone());
    let extrinsics = extrinsics.unwrap_or_else(|| config.camera.extrinsics.clone());
    if !(given || calib.exists() && extrinsics.exists()) {
        eprintln!(
            "note: no calibration and registration ({} and {}), so no robot-frame positions; \
             sizes from objects.min_radius_px..max_radius_px",
            calib.display(),
            extrinsics.display()
        );
        return Ok(None);
    }
    Ok(Some(storage::load_localizer(config, &calib, &extrinsics)?))
}

/// The HSV tuning aids of `detect`.
struct Tuning {
    masks: Option<PathBuf>,
    hsv: Option<Vec<i32>>,
}

fn detect(
    config: &Config,
    image: &Path,
    localizer: Option<Localizer>,
    board: bool,
    annotate: Option<PathBuf>,
    tools: &Tuning,
    json: bool,
) -> Result<()> {
    let bgr = board::load_color(image)?;
    let detector = Detector::new(config, localizer, board);
    let frame = detector.detect(&bgr).with_context(|| format!("detecting in {}", image.display()))?;
    if let Some(out) = &annotate {
        storage::write_png(out, &annotate::annotate(&bgr, &frame, detector.colors())?)?;
    }
    if let Some(dir) = &tools.masks {
        let masks = detector.masks(&bgr)?.masks;
        let size = opencv::prelude::MatTraitConst::size(&bgr)?;
        for (k, c) in config.colors.iter().enumerate() {
            let mask = color::full_mask(&masks, k, size.width, size.height)?;
            storage::write_png(&dir.join(format!("mask_{}.png", c.name)), &mask)?;
        }
    }
    let spread = match tools.hsv.as_deref() {
        Some(&[x, y, w, h]) => {
            let map = frame.white_balance.as_ref().and_then(|wb| wb.map());
            Some(color::hsv_spread(&bgr, opencv::core::Rect::new(x, y, w, h), map.as_ref())?)
        }
        _ => None,
    };
    if json {
        let mut doc = json!({
            "image": image,
            "detections": frame.detections.iter().map(Detection::json).collect::<Vec<_>>(),
            "rejected": frame.rejected.iter().map(|r| json!({"pixel": [r.pixel.x, r.pixel.y], "reason": r.reason})).collect::<Vec<_>>(),
        });
        if let Some(s) = &spread {
            doc["hsv"] = json!({"pixels": s.pixels, "h": s.h, "s": s.s, "v": s.v, "suggested": s.suggested_ranges()});
        }
        return print_json(doc);
    }
    for d in &frame.detections {
        let at = d.robot_mm.map_or(String::new(), |p| format!(" at ({}) mm", fmt3(&[p.x, p.y, p.z])));
        println!(
            "{} {} at pixel ({:.1}, {:.1}), radius {:.1} px{at}",
            d.color, d.kind, d.pixel.x, d.pixel.y, d.radius_px
        );
    }
    for r in &frame.rejected {
        eprintln!("  ignored at pixel ({:.0}, {:.0}): {}", r.pixel.x, r.pixel.y, r.reason);
    }
    println!("{} object(s) in {}", frame.detections.len(), image.display());
    if let Some(s) = &spread {
        println!(
            "HSV over {} px: H {}..{} (median {}), S {}..{} ({}), V {}..{} ({}) [5th..95th percentile]",
            s.pixels, s.h[0], s.h[2], s.h[1], s.s[0], s.s[2], s.s[1], s.v[0], s.v[2], s.v[1]
        );
        println!("suggested: hsv = {:?}", s.suggested_ranges());
    }
    if let Some(out) = annotate {
        println!("wrote {}", out.display());
    }
    if let Some(dir) = &tools.masks {
        println!("wrote the masks into {}", dir.display());
    }
    Ok(())
}

fn dry_run(
    config: &Config,
    images: &Path,
    localizer: Option<Localizer>,
    annotate: Option<PathBuf>,
    json: bool,
) -> Result<()> {
    let files = board::image_files(images)?;
    let detector = Detector::new(config, localizer, true);
    let planner = Planner::new(config);
    let n = files.len();
    let show = |k: usize| progress("perceiving and planning", k - 1, n, images);
    let plan = |frame: &Frame| dry_run::plan_passes(&planner, &detector, config, &frame.detections);
    let frames = perception::perceive(&files, &detector, annotate.as_deref(), &show, &plan)?;
    if json {
        let doc: Vec<_> = frames
            .iter()
            .map(|f| match &f.result {
                Ok((frame, passes)) => json!({
                    "file": f.file,
                    "detections": frame.detections.iter().map(Detection::json).collect::<Vec<_>>(),
                    "passes": passes,
                }),
                Err(e) => json!({"file": f.file, "error": e}),
            })
            .collect();
        return print_json(json!({ "frames": doc }));
    }
    for f in &frames {
        let name = f.file.file_name().map_or_else(|| f.file.display().to_string(), |n| n.to_string_lossy().into());
        let (frame, passes) = match &f.result {
            Ok(found) => found,
            Err(e) => {
                println!("{name}: not used: {e}");
                continue;
            }
        };
        println!("{name}: {} object(s)", frame.detections.len());
        let planned: std::collections::HashSet<usize> =
            passes.iter().flat_map(|p| p.picks.iter().map(|k| k.detection)).collect();
        for (_, d) in frame.detections.iter().enumerate().filter(|(i, _)| !planned.contains(i)) {
            println!("  {} {} at pixel ({:.0}, {:.0}): no robot-frame position", d.color, d.kind, d.pixel.x, d.pixel.y);
        }
        for pass in passes {
            for pick in &pass.picks {
                let d = &frame.detections[pick.detection];
                let p = d.robot_mm.map_or([f64::NAN; 3], |p| [p.x, p.y, p.z]);
                match (&pick.plan, &pick.skipped) {
                    (Some(s), _) => println!(
                        "  {} {} at ({}) mm -> bin {}: pitch {:.0}, grasp joints ({}) deg, {:.2} s of motion",
                        d.color,
                        d.kind,
                        fmt3(&p),
                        pick.bin,
                        s.pitch_deg,
                        fmt3(&s.grasp_deg),
                        s.durations_s.iter().sum::<f64>()
                    ),
                    (None, why) => println!(
                        "  {} {} at ({}) mm: skipped, {}",
                        d.color,
                        d.kind,
                        fmt3(&p),
                        why.as_deref().unwrap_or("")
                    ),
                }
            }
        }
    }
    if let Some(dir) = annotate {
        println!("wrote the annotated frames into {}", dir.display());
    }
    Ok(())
}

/// Connects to the arm on `port`, warning about a slow FTDI latency timer.
fn connect(config: &Config, port: &str) -> Result<Arm<serialport::TTYPort>> {
    let spec = ArmSpec::from_config(config);
    if let Some(w) = arm::latency_warning(port) {
        eprintln!("{w}");
    }
    let link = arm::open_port(port, spec.baud)?;
    Arm::connect(link, spec).with_context(|| format!("connecting to the arm on {port}"))
}

fn bus(config: &Config, command: Bus) -> Result<()> {
    match command {
        Bus::Scan { port, baud, json } => {
            let baud = baud.unwrap_or(config.servos.baud);
            if let Some(w) = arm::latency_warning(&port) {
                eprintln!("{w}");
            }
            let link = arm::open_port(&port, baud)?;
            let margin = Duration::from_secs_f64(config.servos.reply_margin_ms / 1e3);
            let mut client = Client::new(link, ClientConfig { baud, margin, ..ClientConfig::default() });
            let found = client.scan().with_context(|| format!("scanning {port}"))?;
            if json {
                print_json(json!({
                    "port": port,
                    "baud": baud,
                    "servos": found.iter().map(|s| json!({"id": s.id, "model": s.model, "firmware": s.firmware}))
                        .collect::<Vec<_>>(),
                }))?;
            } else {
                for s in &found {
                    let alert = if s.alert { "  ALERT: hardware error" } else { "" };
                    println!("id {:3}  model {:5}  firmware {}{alert}", s.id, s.model, s.firmware);
                }
            }
            if found.is_empty() {
                bail!(
                    "no servo answered at {baud} baud on {port}: check power and cable, try the factory rate \
                     (--baud 57600) or the others (9600, 115200, 2000000...), and on a U2D2 the latency timer"
                );
            }
            eprintln!("{} servo(s) at {baud} baud on {port}", found.len());
            Ok(())
        }
        Bus::Sim { link, faults } => {
            let faults = fault_arg(faults.as_deref())?;
            let handle =
                sorter::sim::arm_bus(config).with_faults(faults).spawn().context("starting the simulated bus")?;
            let path = match &link {
                Some(l) => {
                    if l.symlink_metadata().is_ok() {
                        std::fs::remove_file(l).with_context(|| format!("replacing {}", l.display()))?;
                    }
                    std::os::unix::fs::symlink(handle.path(), l)
                        .with_context(|| format!("linking {} to {}", l.display(), handle.path()))?;
                    l.display().to_string()
                }
                None => handle.path().to_owned(),
            };
            let ids = ArmSpec::from_config(config).ids();
            println!("{path}");
            eprintln!("simulated arm: XM430-W350 ids {ids:?} on {path}; Ctrl-C to stop");
            while !STOP.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50));
            }
            let violations = handle.lock().violations().to_vec();
            handle.stop();
            if let Some(l) = &link {
                let _ = std::fs::remove_file(l);
            }
            eprintln!("stopped; the safety monitor saw {} violation(s)", violations.len());
            for v in violations.iter().take(20) {
                eprintln!("  {:.3} s: {}", v.time_s, v.text);
            }
            Ok(())
        }
        Bus::Bench { port, cycles, json } => {
            if cycles == 0 {
                return Err(InputError("--cycles must be at least 1".into()).into());
            }
            let mut arm = connect(config, &port)?;
            match arm.configure() {
                Ok(()) => {}
                Err(e @ ArmError::TorqueOn { .. }) => eprintln!("warning: not configured, timing as is: {e}"),
                Err(e) => return Err(e.into()),
            }
            let r = arm.bench(cycles)?;
            if json {
                return print_json(json!({
                    "cycles": r.cycles,
                    "hz": r.hz,
                    "cycle_us": {"p50": r.p50_us, "p99": r.p99_us, "max": r.max_us},
                    "wire_us": r.wire_us,
                    "wire_limit_hz": 1e6 / r.wire_us,
                    "baud": config.servos.baud,
                }));
            }
            println!("{} cycles of sync write + sync read, 5 servos: {:.0} Hz", r.cycles, r.hz);
            println!("cycle time: p50 {:.0} us, p99 {:.0} us, max {:.0} us", r.p50_us, r.p99_us, r.max_us);
            println!(
                "wire time at {} baud: {:.0} us per cycle, so at most {:.0} Hz on a real bus",
                config.servos.baud,
                r.wire_us,
                1e6 / r.wire_us
            );
            Ok(())
        }
    }
}

fn move_arm(
    config: &Config,
    port: &str,
    joints: Option<Vec<f64>>,
    pose: Option<Vec<f64>>,
    gripper: Option<GripperArg>,
    duration: f64,
) -> Result<()> {
    if !(duration.is_finite() && duration >= 0.0) {
        return Err(InputError(format!("--duration {duration}: must be a number of seconds >= 0")).into());
    }
    let kin = config.kinematics();
    let mut arm = connect(config, port)?;
    let here = arm.read_state()?.joints;
    let target = match (joints, pose) {
        (Some(q), _) => {
            let q = Joints::from_deg([q[0], q[1], q[2], q[3]]);
            if let Some(v) = kin.limits.violation(&q) {
                return Err(InputError(format!("--joints: outside the joint limits: {v}")).into());
            }
            q
        }
        (None, Some(p)) => kin.ik(&Pose::new(p[0], p[1], p[2], p[3]), &here)?,
        (None, None) => unreachable!("clap requires --joints or --pose"),
    };
    arm.configure()?;
    let report = arm.move_to(target, &config.motion_limits(), duration, &STOP)?;
    if let Some(g) = gripper {
        arm.gripper(matches!(g, GripperArg::Open))?;
    }
    let end = arm.read_state()?;
    let p = kin.fk(&end.joints);
    println!(
        "moved in {:.2} s ({} setpoints, max following error {:.2} deg, {} retries)",
        report.duration_s,
        report.setpoints,
        report.max_following_error_rad.to_degrees(),
        report.retries
    );
    println!("joints ({}) deg", fmt3(&end.joints.to_deg()));
    println!("grasp point ({}) mm, pitch {:.1} deg", fmt3(p.position_mm.as_slice()), p.pitch_rad.to_degrees());
    Ok(())
}

/// A number for people: three decimals, and no "-0.000" for rounding noise.
fn num(x: f64) -> String {
    let s = format!("{x:.3}");
    if s == "-0.000" {
        "0.000".into()
    } else {
        s
    }
}

fn fmt3(v: &[f64]) -> String {
    v.iter().map(|&x| num(x)).collect::<Vec<_>>().join(", ")
}

/// One matrix row, in aligned columns.
fn fmt_row(r: &[f64]) -> String {
    r.iter().map(|&x| format!("{:>9}", num(x))).collect::<Vec<_>>().join(" ")
}

fn print_json(value: serde_json::Value) -> Result<()> {
    use std::io::Write;
    let text = serde_json::to_string_pretty(&value).context("writing JSON")?;
    match writeln!(std::io::stdout().lock(), "{text}") {
        // A reader that stopped reading (`| head`) is not a failure of ours.
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r.context("writing JSON to stdout"),
    }
}

fn kin(config: &Config, command: Kin) -> Result<()> {
    let kin = config.kinematics();
    match command {
        Kin::Fk { joints, json } => {
            let q = joints.joints();
            let pose = kin.fk(&q);
            let frames = kin.frames(&q);
            let transform = rows(&frames[5]);
            let refused = kin.refusal(&q).map(|r| r.to_string());
            if json {
                return print_json(json!({
                    "joints_deg": q.to_deg(),
                    "position_mm": pose.position_mm.as_slice(),
                    "pitch_deg": pose.pitch_rad.to_degrees(),
                    "transform": transform,
                    "frames_mm": frames.iter().map(|f| [f[(0, 3)], f[(1, 3)], f[(2, 3)]]).collect::<Vec<_>>(),
                    "refused": refused,
                }));
            }
            println!("position  ({}) mm", fmt3(pose.position_mm.as_slice()));
            println!("pitch     {:.3} deg below horizontal", pose.pitch_rad.to_degrees());
            for (name, f) in ["shoulder", "elbow", "wrist"].iter().zip(&frames[2..5]) {
                println!("{name:<9} ({}) mm", fmt3(&[f[(0, 3)], f[(1, 3)], f[(2, 3)]]));
            }
            println!("transform (tool in robot frame, mm):");
            for r in transform {
                println!("  [{}]", fmt_row(&r));
            }
            if let Some(r) = refused {
                println!("warning: the arm may not be here: {r}");
            }
            Ok(())
        }
        Kin::Ik { x, y, z, pitch, near, json } => {
            let target = Pose::new(x, y, z, pitch);
            let current = near.map(|v| Joints::from_deg([v[0], v[1], v[2], v[3]])).unwrap_or_default();
            let candidates = kin.ik_candidates(&target, &current)?;
            let q = kin.ik(&target, &current)?;
            if json {
                return print_json(json!({
                    "joints_deg": q.to_deg(),
                    "solutions": candidates.iter().map(|c| json!({
                        "branch": c.branch.to_string(),
                        "joints_deg": c.joints.to_deg(),
                        "refused": c.refusal.map(|r| r.to_string()),
                    })).collect::<Vec<_>>(),
                }));
            }
            println!("joints ({}) deg", fmt3(&q.to_deg()));
            println!("solutions:");
            for c in &candidates {
                let mark = if c.joints == q { "*" } else { " " };
                let note = c.refusal.map(|r| format!("  refused: {r}")).unwrap_or_default();
                println!("{mark} {:<32} ({}) deg{note}", c.branch.to_string(), fmt3(&c.joints.to_deg()));
            }
            Ok(())
        }
        Kin::Jacobian { joints, json } => {
            let q = joints.joints();
            let j = kin.jacobian(&q);
            let w = kin.manipulability(&q);
            let guard = config.singularity_guard();
            let near = guard.check(&kin, &q).err().map(|e| e.to_string());
            if json {
                return print_json(json!({
                    "jacobian": rows(&j),
                    "manipulability": w,
                    "singularity_threshold": guard.threshold,
                    "near_singularity": near,
                }));
            }
            println!("jacobian (rows vx vy vz in mm/rad, then wx wy wz; columns q1..q4):");
            for r in rows(&j) {
                println!("  [{}]", fmt_row(&r));
            }
            println!("manipulability {w:.4e} mm^4 (threshold {:.4e})", guard.threshold);
            if let Some(n) = near {
                println!("warning: {n}");
            }
            Ok(())
        }
    }
}
