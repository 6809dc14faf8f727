//! The command line's grammar: every command, flag and positional, with the help `sorter <cmd> --help` prints and
//! the range each number must be in (checked as it is parsed, before anything is opened, allocated or moved: clap
//! refuses a number out of range with exit status 2, naming the flag), and the few flags whose text needs reading
//! (a board pattern, a fault spec) turned into the library's values.

use super::BadArgument;
use anyhow::Result;
use clap::{ArgGroup, Args, Parser, Subcommand, ValueEnum};
use sorter::arm::ArmSpec;
use sorter::config::{Config, BAUD_RATES, MAX_HANDEYE_POSES, MAX_POSITION_MM, MIN_HANDEYE_POSES};
use sorter::kinematics::Joints;
use sorter::sim::photos::Lens;
use sorter::sim::servos::Faults;
use sorter::vision::board::Pattern;
use sorter::vision::calibration::Model;
use std::path::PathBuf;

/// The longest `move --duration` (s).
pub const MAX_MOVE_S: f64 = 60.0;

/// A finite number `lo..=hi` (in `unit`), for a value parser; `open_lo` excludes `lo` itself.
fn number_in(text: &str, lo: f64, hi: f64, open_lo: bool, unit: &str) -> Result<f64, String> {
    let v: f64 = text.trim().parse().map_err(|_| format!("`{text}` is not a number"))?;
    let above = if open_lo { v > lo } else { v >= lo };
    match v.is_finite() && above && v <= hi {
        true => Ok(v),
        false if open_lo => Err(format!("must be above {lo} and at most {hi} {unit}")),
        false => Err(format!("must be {lo}..={hi} {unit}")),
    }
}

/// A joint angle: -180..=180 deg (one turn of a servo).
fn joint_deg(text: &str) -> Result<f64, String> {
    number_in(text, -180.0, 180.0, false, "deg")
}

/// A coordinate in the robot frame: within 5 m of the base.
fn position_mm(text: &str) -> Result<f64, String> {
    number_in(text, -MAX_POSITION_MM, MAX_POSITION_MM, false, "mm")
}

/// A hand pitch: -180..=180 deg.
fn pitch_deg(text: &str) -> Result<f64, String> {
    number_in(text, -180.0, 180.0, false, "deg")
}

/// A `--pose` value: coordinates (mm) then the pitch (deg), each -5000..=5000 here (the pitch is checked after).
fn pose_value(text: &str) -> Result<f64, String> {
    number_in(text, -MAX_POSITION_MM, MAX_POSITION_MM, false, "(mm, or deg for the pitch)")
}

/// A move's least duration: 0..=60 s.
fn duration_s(text: &str) -> Result<f64, String> {
    number_in(text, 0.0, MAX_MOVE_S, false, "s")
}

/// Frames per second of scenario time: above 0, at most 1000.
fn fps(text: &str) -> Result<f64, String> {
    number_in(text, 0.0, 1000.0, true, "frames/s")
}

/// A checkerboard square: above 0, at most 200 mm.
fn square_mm(text: &str) -> Result<f64, String> {
    number_in(text, 0.0, 200.0, true, "mm")
}

/// A whole number `lo..=hi`, for a value parser: any other text, however many digits, gets the same message.
fn count_in(text: &str, lo: u32, hi: u32) -> Result<u32, String> {
    match text.trim().parse::<u32>() {
        Ok(v) if (lo..=hi).contains(&v) => Ok(v),
        _ if !text.trim().is_empty() && text.trim().bytes().all(|b| b.is_ascii_digit()) => {
            Err(format!("must be {lo}..={hi}"))
        }
        _ => Err(format!("`{text}` is not a whole number {lo}..={hi}")),
    }
}

/// `bus bench --cycles`: 1..=1000000.
fn cycles(text: &str) -> Result<u32, String> {
    count_in(text, 1, 1_000_000)
}

/// `sim render --frames`: 0..=10000.
fn frames(text: &str) -> Result<u32, String> {
    count_in(text, 0, 10_000)
}

/// `sim render --calibration-views`: 0..=500.
fn calibration_views(text: &str) -> Result<u32, String> {
    count_in(text, 0, 500)
}

/// `handeye --poses`: 12..=60, as the config's `handeye.poses`.
fn poses(text: &str) -> Result<usize, String> {
    count_in(text, MIN_HANDEYE_POSES as u32, MAX_HANDEYE_POSES as u32).map(|v| v as usize)
}

/// Vision-guided colour sorting on an OpenManipulator-X.
#[derive(Parser)]
#[command(name = "sorter", version, about)]
pub struct Cli {
    /// The cell's configuration file: arm, servos, camera, board, colours and bins. Without it: $SORTER_CONFIG,
    /// else ./config/sorter.toml if there is one, else the built-in default.
    #[arg(long, global = true)]
    pub config: Option<PathBuf>,
    #[command(subcommand)]
    pub command: Command,
}

/// The commands, in the order `sorter --help` lists them.
#[derive(Subcommand)]
pub enum Command {
    /// Kinematics by hand: forward, inverse, Jacobian.
    #[command(subcommand)]
    Kin(Kin),
    /// The Dynamixel bus: find servos, serve a simulated arm, time the control cycle.
    #[command(subcommand)]
    Bus(Bus),
    /// Camera intrinsics from photos of the checkerboard; writes calib/camera.yml and a coverage picture.
    Calibrate(CalibrateArgs),
    /// The camera's pose from one photo of the board on the table; writes calib/extrinsics.yml.
    Register(RegisterArgs),
    /// The sorting cell. Without --port, the simulated cell (servos on a pseudo-terminal, a rendered camera).
    Run(RunArgs),
    /// Coloured objects in one photo, with their robot-frame positions when the camera is calibrated and registered.
    Detect(DetectArgs),
    /// The perception pipeline on recorded frames: each frame's detections and robot-frame positions; moves nothing.
    DryRun(DryRunArgs),
    /// The colours' HSV ranges: learned from photos of balls on the board.
    #[command(subcommand)]
    Colors(Colors),
    /// The simulated cell: rendered photos.
    #[command(subcommand)]
    Sim(Sim),
    /// One smooth move: reads where the arm is, enables torque and streams a quintic to the target.
    Move(MoveArgs),
    /// The board's pose measured with the arm: hand-eye calibration (the arm shows a marker ball to the camera) or,
    /// with --touch, touch-off (the fingertips guided to the board's corners). Without --port, the simulated cell.
    Handeye(HandeyeArgs),
    /// A new cell folder ready to edit: config/sorter.toml (the commented default), calib/ (with a README of what
    /// goes there and how it is made) and scenarios/demo.toml. Never overwrites: exit 2 naming what is there.
    Init(InitArgs),
    /// Checks the cell in order: the serial port (there, a terminal, may be opened, not held by another process), a
    /// USB adapter's latency timer, the servos (IDs and baud against the config, every XM430 rate tried), the
    /// calibration files and the camera. Each check: ok, warning or problem, with the fix and the command.
    Doctor(DoctorArgs),
    /// The recording's writer, started by `run --record` in its own session: reads the run from its standard input
    /// and writes it into DIR (not for use by hand).
    #[command(hide = true)]
    RecordWriter(RecordWriterArgs),
}

/// `sorter record-writer` (hidden).
#[derive(Args)]
pub struct RecordWriterArgs {
    /// The recording's folder.
    pub dir: PathBuf,
}

/// `sorter doctor`.
#[derive(Args)]
pub struct DoctorArgs {
    /// The arm's serial port (e.g. /dev/ttyUSB0); without it the port and servo checks are left out.
    #[arg(long)]
    pub port: Option<String>,
    /// The camera: a V4L2 index or path, or a folder of images (default: the config's camera.source).
    #[arg(long)]
    pub camera: Option<String>,
    /// Leave the camera out (no camera plugged in yet).
    #[arg(long)]
    pub no_camera: bool,
    /// Print the checks as one JSON document: checks [{section, status, what, fix}], problems, warnings.
    #[arg(long)]
    pub json: bool,
}

/// `sorter init`.
#[derive(Args)]
pub struct InitArgs {
    /// The cell's folder (made if missing; may already hold other files).
    pub dir: PathBuf,
}

/// `sorter handeye`.
#[derive(Args)]
pub struct HandeyeArgs {
    /// Serial port of the arm's bus (e.g. /dev/ttyUSB0): measure the real cell. Without it the simulated cell runs
    /// in this process.
    #[arg(long)]
    pub port: Option<String>,
    /// With --port: a V4L2 camera index or path, or a folder of images (default: the config's camera.source).
    #[arg(long)]
    pub camera: Option<String>,
    /// Without --port: the simulated cell's objects and board error (default: scenarios/demo.toml).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Marker poses to photograph (12..=60; default: the config's handeye.poses).
    #[arg(long, value_parser = poses)]
    pub poses: Option<usize>,
    /// Touch-off instead: torque off, the fingertips guided by hand to the board's corners (three at least).
    #[arg(long)]
    pub touch: bool,
    /// Store the board's pose in the config file (every comment kept) and the camera's in camera.extrinsics.
    #[arg(long)]
    pub write: bool,
    /// Print the measurement as one JSON document instead of the text summary (the progress log stays on stderr).
    #[arg(long)]
    pub json: bool,
}

/// `sorter kin ...`: the arm's geometry from the config, no hardware.
#[derive(Subcommand)]
pub enum Kin {
    /// Forward kinematics: the grasp point and pitch for joint angles (degrees).
    #[command(allow_negative_numbers = true)]
    Fk(FkArgs),
    /// Inverse kinematics: joint angles (degrees) for a grasp point (mm) and pitch (degrees, 90 = pointing down).
    #[command(allow_negative_numbers = true)]
    Ik(IkArgs),
    /// The geometric Jacobian (6x4) and manipulability at joint angles (degrees).
    #[command(allow_negative_numbers = true)]
    Jacobian(JacobianArgs),
}

/// Four joint angles as positionals.
#[derive(Args)]
pub struct JointArgs {
    /// Base (waist) angle in degrees (-180..=180); 0 faces the robot frame's +x, positive turns left.
    #[arg(value_parser = joint_deg)]
    pub q1: f64,
    /// Shoulder angle in degrees (-180..=180); 0 is the init pose (upper arm up), positive tilts the arm down.
    #[arg(value_parser = joint_deg)]
    pub q2: f64,
    /// Elbow angle in degrees (-180..=180); 0 is the init pose (forearm horizontal), positive tilts down.
    #[arg(value_parser = joint_deg)]
    pub q3: f64,
    /// Wrist angle in degrees (-180..=180); 0 is the init pose (hand horizontal), positive tilts down.
    #[arg(value_parser = joint_deg)]
    pub q4: f64,
}

impl JointArgs {
    /// The angles as joints (radians inside).
    pub fn joints(&self) -> Joints {
        Joints::from_deg([self.q1, self.q2, self.q3, self.q4])
    }
}

/// `sorter kin fk`.
#[derive(Args)]
pub struct FkArgs {
    #[command(flatten)]
    pub joints: JointArgs,
    /// Print one JSON document instead of text: position_mm, pitch_deg, transform (4x4), frames_mm, joints_deg,
    /// refused (null, or why the arm cannot be there).
    #[arg(long)]
    pub json: bool,
}

/// `sorter kin ik`.
#[derive(Args)]
pub struct IkArgs {
    /// Grasp point x in mm (robot frame: forward from the base axis; -5000..=5000).
    #[arg(value_parser = position_mm)]
    pub x: f64,
    /// Grasp point y in mm (robot frame: to the left; -5000..=5000).
    #[arg(value_parser = position_mm)]
    pub y: f64,
    /// Grasp point z in mm above the table (-5000..=5000).
    #[arg(value_parser = position_mm)]
    pub z: f64,
    /// Hand pitch in degrees below the horizontal (90 = pointing straight down, 0 = level; -180..=180).
    #[arg(value_parser = pitch_deg)]
    pub pitch: f64,
    /// Choose the valid solution nearest these joint angles (degrees, each -180..=180); default the init pose (all
    /// zeros).
    #[arg(long, num_args = 4, value_names = ["Q1", "Q2", "Q3", "Q4"], allow_negative_numbers = true,
          value_parser = joint_deg)]
    pub near: Option<Vec<f64>>,
    /// Print one JSON document instead of text: joints_deg (the chosen solution) and solutions [{branch,
    /// joints_deg, refused}].
    #[arg(long)]
    pub json: bool,
}

/// `sorter kin jacobian`.
#[derive(Args)]
pub struct JacobianArgs {
    #[command(flatten)]
    pub joints: JointArgs,
    /// Print one JSON document instead of text: jacobian (6x4), manipulability (mm^4), singularity_threshold,
    /// near_singularity (null or the reason).
    #[arg(long)]
    pub json: bool,
}

/// `sorter bus ...`: the servos' serial bus, real or simulated.
#[derive(Subcommand)]
pub enum Bus {
    /// Find servos: id, model and firmware of every servo that answers a broadcast ping.
    Scan(ScanArgs),
    /// Serve a simulated arm (the config's five XM430-W350s) on a pseudo-terminal until interrupted.
    Sim(BusSimArgs),
    /// Control-cycle timing: sync write of goals (the present positions: nothing moves) + sync read of positions.
    Bench(BenchArgs),
    /// Give one servo a new ID (torque off, EEPROM write, read back at the new ID); refused on a bus with more than
    /// one servo unless --id names it.
    SetId(SetIdArgs),
    /// Give one servo a new baud rate (torque off, EEPROM write, read back at the new rate); refused on a bus with
    /// more than one servo unless --id names it.
    SetBaud(SetBaudArgs),
}

/// Which servo `bus set-id` and `bus set-baud` change, and where it is.
#[derive(Args)]
pub struct ServoAt {
    /// Serial port of the bus (e.g. /dev/ttyUSB0).
    #[arg(long)]
    pub port: String,
    /// The rate the servo is at now (default: the config's servos.baud; new servos ship at 57600).
    #[arg(long, value_parser = xm430_baud)]
    pub baud: Option<u32>,
    /// The servo to change (needed when more than one answers).
    #[arg(long, value_parser = clap::value_parser!(u8).range(0..=252))]
    pub id: Option<u8>,
}

/// `sorter bus set-id`.
#[derive(Args)]
pub struct SetIdArgs {
    #[command(flatten)]
    pub at: ServoAt,
    /// The new ID (0..=252).
    #[arg(value_parser = clap::value_parser!(u8).range(0..=252))]
    pub new_id: u8,
}

/// `sorter bus set-baud`.
#[derive(Args)]
pub struct SetBaudArgs {
    #[command(flatten)]
    pub at: ServoAt,
    /// The new rate (an XM430 rate).
    #[arg(value_parser = xm430_baud)]
    pub new_baud: u32,
}

/// `sorter bus scan`.
#[derive(Args)]
pub struct ScanArgs {
    /// Serial port of the bus (e.g. /dev/ttyUSB0, or the path `sorter bus sim` prints).
    #[arg(long)]
    pub port: String,
    /// Baud rate to ping at: an XM430 rate (9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000, 4500000),
    /// or `all` for each of them in turn (default: the config's servos.baud; new servos ship at 57600).
    #[arg(long, value_parser = scan_baud)]
    pub baud: Option<ScanBaud>,
    /// Print one JSON document instead of text: port, baud, servos [{id, model, firmware}], rounds, replies,
    /// bad_replies, followed_up, unsure; with `--baud all`, port, servos (each with its baud) and scans [one such
    /// document per baud].
    #[arg(long)]
    pub json: bool,
}

/// The baud rate(s) of `sorter bus scan`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScanBaud {
    /// Every XM430 rate, lowest first.
    All,
    /// One rate.
    Rate(u32),
}

fn scan_baud(text: &str) -> Result<ScanBaud, String> {
    if text == "all" {
        return Ok(ScanBaud::All);
    }
    match text.parse::<u32>() {
        Ok(rate) if BAUD_RATES.contains(&rate) => Ok(ScanBaud::Rate(rate)),
        _ => Err(format!("`{text}` is not an XM430 baud rate (one of {BAUD_RATES:?}) or `all`")),
    }
}

/// `sorter bus sim`.
#[derive(Args)]
pub struct BusSimArgs {
    /// Also make a symlink at this path to the pseudo-terminal, for a stable name, removed on exit. Only a stale
    /// link (to a terminal that no longer exists) is replaced: a file, or a link another running simulator serves,
    /// is refused.
    #[arg(long)]
    pub link: Option<PathBuf>,
    /// Faults to inject, e.g. `drop=0.01,corrupt=0.01,delay=0.02:3ms,silent=13,seed=7` (default: none).
    ///
    /// A comma-separated list of KEY=VALUE: `drop=RATE` and `corrupt=RATE` drop or bit-flip bytes with that
    /// probability (0 to 1, each byte, both directions); `delay=RATE:DURATION` holds a reply back by DURATION
    /// (`3ms`, `500us`, `1s`; at most 1 s) with probability RATE; `silent=ID` makes that servo (one of the config's
    /// ids) never answer (it still acts on instructions; repeatable); `seed=N` makes the faults repeat for a seed
    /// (default 0).
    #[arg(long)]
    pub faults: Option<String>,
    /// The servos' IDs instead of the config's: five, joints q1..q4 then the gripper (each 0..=252), e.g. `1,1,2,3,4`
    /// for servos not yet set up (repeated IDs answer together, as on a real bus).
    #[arg(long, value_delimiter = ',', num_args = 1, value_parser = clap::value_parser!(u8).range(0..=252))]
    pub ids: Vec<u8>,
    /// The servos' baud rate instead of the config's (an XM430 rate, e.g. the factory's 57600): a controller at
    /// another rate hears nothing from them.
    #[arg(long, value_parser = xm430_baud)]
    pub baud: Option<u32>,
    /// The protocol the servos speak: 2 (what sorter speaks), or 1 for servos switched to Protocol 1.0, which hear
    /// nothing of 2.0 and answer only 1.0 pings here (what `sorter doctor` looks for).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub protocol: u8,
}

/// An XM430 baud rate.
fn xm430_baud(text: &str) -> Result<u32, String> {
    match text.parse::<u32>() {
        Ok(rate) if BAUD_RATES.contains(&rate) => Ok(rate),
        _ => Err(format!("`{text}` is not an XM430 baud rate (one of {BAUD_RATES:?})")),
    }
}

/// `sorter bus bench`.
#[derive(Args)]
pub struct BenchArgs {
    /// Serial port of the bus (e.g. /dev/ttyUSB0, or the path `sorter bus sim` prints).
    #[arg(long)]
    pub port: String,
    /// Control cycles to time (1..=1000000).
    #[arg(long, default_value_t = 1000, value_parser = cycles)]
    pub cycles: u32,
    /// Print one JSON document instead of text: cycles, hz, cycle_us {p50, p99, max}, wire_us, wire_limit_hz, baud.
    #[arg(long)]
    pub json: bool,
}

/// `sorter calibrate`.
#[derive(Args)]
pub struct CalibrateArgs {
    /// Folder of photos of the board in varied poses (15 to 20 is plenty; at least 5 must show the board).
    #[arg(long)]
    pub images: PathBuf,
    /// Inner corners as OpenCV counts them, COLSxROWS, each 2..=100 (default: the config's board.inner_corners).
    #[arg(long)]
    pub pattern: Option<String>,
    /// Square size in mm, above 0 and at most 200 (default: the config's board.square_mm).
    #[arg(long, value_parser = square_mm)]
    pub square_mm: Option<f64>,
    /// The lens model to fit: pinhole (k1 k2 p1 p2 k3) or fisheye (k1 k2 k3 k4).
    #[arg(long, value_enum, default_value_t = ModelArg::Pinhole)]
    pub model: ModelArg,
    /// Where to write the calibration (default: the config's camera.calibration); the coverage picture goes next
    /// to it as STEM_coverage.png.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print one JSON document instead of text: rms_px, images_used, images_rejected, per_view_errors,
    /// camera_matrix, distortion, distortion_model, image_size, output, coverage.
    #[arg(long)]
    pub json: bool,
}

/// `sorter register`.
#[derive(Args)]
pub struct RegisterArgs {
    /// Photo of the empty board lying in its place on the table, taken by the calibrated camera.
    pub image: PathBuf,
    /// The camera calibration (default: the config's camera.calibration).
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Where to write the registration (default: the config's camera.extrinsics).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write the photo with the board's frame drawn on it (the origin, the x and y axes, every corner
    /// numbered), to check the origin before measuring the board's pose from it; never over IMAGE itself.
    #[arg(long, value_name = "OUT.png")]
    pub annotate: Option<PathBuf>,
    /// Print one JSON document instead of text: camera_from_board (4x4, mm), reprojection_error_px,
    /// camera_position_robot_mm, detector, reordered, origin_from, contrast_grey, hint_distance_mm, warning,
    /// annotated, output.
    #[arg(long)]
    pub json: bool,
}

/// `sorter run`.
#[derive(Args)]
pub struct RunArgs {
    /// Serial port of the arm's bus (e.g. /dev/ttyUSB0): run the real arm and camera. Without it the simulated
    /// cell runs in this process.
    #[arg(long)]
    pub port: Option<String>,
    /// With --port: a V4L2 camera index or path, or a folder of images (default: the config's camera.source).
    #[arg(long)]
    pub camera: Option<String>,
    /// With --port: register the camera again from its first photo (of the empty board) and save it.
    #[arg(long)]
    pub register: bool,
    /// With --port: move without checking the stored registration against the first photo (which needs the whole
    /// board in view); the arm then goes where the stored registration says, even if the camera was bumped.
    #[arg(long, conflicts_with = "register")]
    pub skip_registration_check: bool,
    /// Without --port: the simulated cell's objects (default: scenarios/demo.toml).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Without --port: faults injected on the simulated bus, e.g. `drop=0.01,corrupt=0.01,seed=3`; the syntax is
    /// that of `sorter bus sim --faults` (default: none).
    #[arg(long)]
    pub faults: Option<String>,
    /// Keep photographing an empty board instead of stopping (until Ctrl-C).
    #[arg(long)]
    pub watch: bool,
    /// Measure the board's pose first by hand-eye calibration (the arm shows the marker ball to the camera), and
    /// sort with the measured pose (nothing is written).
    #[arg(long)]
    pub handeye: bool,
    /// Keep every photo with its detections drawn in this folder (pass_001.png...).
    #[arg(long, value_name = "DIR")]
    pub annotate: Option<PathBuf>,
    /// Record the run into this folder: every photo (photos/, lossless PNG named by count and capture time), the
    /// config, calibration and registration used, the report, and run.mcap (photos, detections, joint states and
    /// goals, planned moves, events) for Foxglove. `sorter dry-run --images DIR` replays it.
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Show the run live in a browser: serve a page on this address (default 127.0.0.1:8080) with the latest
    /// photo and its detections, each object's state, the joints, the passes and the counters; the JSON behind it
    /// at /api/state, the photo at /api/frame.jpg, server-sent events at /api/events. Loopback only, unless
    /// --view-public.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = sorter::cell::live_view::DEFAULT_ADDR)]
    pub view: Option<String>,
    /// Allow --view on an address other machines can reach (the page has no login: anyone who can reach it sees
    /// the cell).
    #[arg(long, requires = "view")]
    pub view_public: bool,
    /// Print the run report as one JSON document instead of the text summary (the progress log stays on stderr).
    #[arg(long)]
    pub json: bool,
}

/// The calibration files that turn pixels into robot-frame positions, for `detect` and `dry-run`.
#[derive(Args)]
pub struct LocalizerArgs {
    /// The camera calibration (default: the config's camera.calibration, used when it and the registration both
    /// exist; without them, positions are in pixels only).
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// The registration (default: the config's camera.extrinsics, used when it and the calibration both exist).
    #[arg(long)]
    pub extrinsics: Option<PathBuf>,
}

/// `sorter detect`.
#[derive(Args)]
pub struct DetectArgs {
    /// The photo to search (any format OpenCV reads).
    pub image: PathBuf,
    #[command(flatten)]
    pub files: LocalizerArgs,
    /// Search the whole photo, not only the board.
    #[arg(long)]
    pub no_board: bool,
    /// Write the photo with the detections drawn on it.
    #[arg(long, value_name = "OUT.png")]
    pub annotate: Option<PathBuf>,
    /// Write each colour's mask (mask_COLOUR.png) into this folder, to tune the HSV ranges.
    #[arg(long, value_name = "DIR")]
    pub masks: Option<PathBuf>,
    /// Print the HSV spread of this region (pixels, inside the photo) and a range that covers it, to set a colour's
    /// range.
    #[arg(long, num_args = 4, value_names = ["X", "Y", "W", "H"])]
    pub hsv: Option<Vec<i32>>,
    /// Print one JSON document instead of text: image, detections [{color, kind, pixel, radius_px, color_share,
    /// robot_mm}], rejected [{pixel, reason}], white_balance {gains_rgb, offsets_rgb, exposure_ev, white_rgb,
    /// black_rgb, reference, applied, warnings} (null without a registration), and hsv with --hsv.
    #[arg(long)]
    pub json: bool,
}

/// `sorter colors ...`.
#[derive(Subcommand)]
pub enum Colors {
    /// Learn the colours' HSV ranges from photos of balls on the board (the camera calibrated and registered): the
    /// balls found whatever their colour, brought to the registration's light, grouped by colour and given ranges
    /// that keep every pair of colours apart. Prints them; --write puts them into the config.
    Learn(LearnArgs),
}

/// `sorter colors learn`.
#[derive(Args)]
pub struct LearnArgs {
    /// Photos of the board with balls on it, apart from each other (any format OpenCV reads).
    #[arg(required = true)]
    pub photos: Vec<PathBuf>,
    /// The colours on the board, comma-separated configured names (default: every configured colour). In any order
    /// and number of balls each; with --by-position, the order of the balls along the board's x axis.
    #[arg(long, value_delimiter = ',', value_name = "NAME,...")]
    pub colors: Vec<String>,
    /// Each photo shows exactly one ball of each named colour, in the order named along the board's x axis
    /// (nearest the board's origin first), instead of being grouped by hue.
    #[arg(long)]
    pub by_position: bool,
    #[command(flatten)]
    pub files: LocalizerArgs,
    /// Write, per photo and colour, the learned range's mask (PHOTO_mask_COLOUR.png) into this folder.
    #[arg(long, value_name = "DIR")]
    pub masks: Option<PathBuf>,
    /// Put the learned ranges into the config file (each colour's hsv key; every comment and the layout kept).
    #[arg(long)]
    pub write: bool,
    /// Print one JSON document instead of text: colors [{name, hsv, balls, hue_core}], balls [{photo, pixel,
    /// radius_px, board_mm, hsv, color}], white_balance per photo, check [{photo, found, right, false}], written.
    #[arg(long)]
    pub json: bool,
}

/// `sorter dry-run`.
#[derive(Args)]
pub struct DryRunArgs {
    /// Folder of frames (e.g. written by `sorter sim render`).
    #[arg(long)]
    pub images: PathBuf,
    /// Write each frame with its detections drawn into this folder (not the frames' own folder).
    #[arg(long, value_name = "DIR")]
    pub annotate: Option<PathBuf>,
    #[command(flatten)]
    pub files: LocalizerArgs,
    /// Print one JSON document instead of text: frames [{file, detections, passes}], or {file, error} for a frame
    /// that could not be used.
    #[arg(long)]
    pub json: bool,
}

/// `sorter move`.
#[derive(Args)]
#[command(group(ArgGroup::new("target").required(true).args(["joints", "pose"])))]
pub struct MoveArgs {
    /// Serial port of the bus (e.g. /dev/ttyUSB0, or the path `sorter bus sim` prints).
    #[arg(long)]
    pub port: String,
    /// Target joint angles q1..q4 in degrees, within the config's joint limits.
    #[arg(long, num_args = 4, value_names = ["Q1", "Q2", "Q3", "Q4"], allow_negative_numbers = true,
          value_parser = joint_deg)]
    pub joints: Option<Vec<f64>>,
    /// Target grasp point (mm, robot frame, each -5000..=5000) and pitch (degrees, 90 = pointing down;
    /// -180..=180); the IK solution nearest where the arm is.
    #[arg(long, num_args = 4, value_names = ["X", "Y", "Z", "PITCH"], allow_negative_numbers = true,
          value_parser = pose_value)]
    pub pose: Option<Vec<f64>>,
    /// Open or close the gripper after the move.
    #[arg(long)]
    pub gripper: Option<GripperArg>,
    /// Take at least this long (seconds, 0..=60); by default as fast as the configured limits allow.
    #[arg(long, default_value_t = 0.0, value_parser = duration_s)]
    pub duration: f64,
}

/// `sorter sim ...`: the simulated cell's camera.
#[derive(Subcommand)]
pub enum Sim {
    /// Write rendered frames of a scenario from the cell camera, with their ground truth (truth.json), and with
    /// --calibration-views, photos of a hand-held board for `calibrate`.
    Render(RenderArgs),
}

/// `sorter sim render`.
#[derive(Args)]
pub struct RenderArgs {
    /// The objects (default: none, an empty board).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Folder to write the photos and truth.json into (made if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Frames of the scenario, 1/fps apart from t = 0 (0..=10000).
    #[arg(long, default_value_t = 1, value_parser = frames)]
    pub frames: u32,
    /// Frames per second of scenario time (above 0, at most 1000): moving and appearing objects are where they are
    /// at each frame's time.
    #[arg(long, default_value_t = 10.0, value_parser = fps)]
    pub fps: f64,
    /// Also this many photos of a hand-held board in varied poses (0..=500).
    #[arg(long, default_value_t = 0, value_parser = calibration_views)]
    pub calibration_views: u32,
    /// The simulated camera's lens.
    #[arg(long, value_enum, default_value_t = ModelArg::Pinhole)]
    pub lens: ModelArg,
    /// Seed of the sensor noise, lighting variation and calibration poses: the same seed renders the same photos.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// A camera lens model, for `calibrate --model` and `sim render --lens`.
#[derive(Clone, Copy, ValueEnum)]
pub enum ModelArg {
    /// The pinhole model with radial and tangential distortion (k1 k2 p1 p2 k3).
    Pinhole,
    /// The fisheye model (k1 k2 k3 k4).
    Fisheye,
}

impl From<ModelArg> for Model {
    fn from(m: ModelArg) -> Model {
        match m {
            ModelArg::Pinhole => Model::Pinhole,
            ModelArg::Fisheye => Model::Fisheye,
        }
    }
}

impl From<ModelArg> for Lens {
    fn from(m: ModelArg) -> Lens {
        match m {
            ModelArg::Pinhole => Lens::Pinhole,
            ModelArg::Fisheye => Lens::Fisheye,
        }
    }
}

/// The gripper's state after `move`.
#[derive(Clone, Copy, ValueEnum)]
pub enum GripperArg {
    /// Open to the config's gripper.open_deg.
    Open,
    /// Close to the config's gripper.closed_deg (stopping on an object at the current limit).
    Closed,
}

/// "10x4" as a pattern of the config's square size (or `square_mm`, already checked as it was parsed).
pub fn pattern(config: &Config, text: Option<&str>, square_mm: Option<f64>) -> Result<Pattern, BadArgument> {
    let [cols, rows] = match text {
        None => config.board.inner_corners,
        Some(t) => {
            let bad = || {
                BadArgument::new("--pattern", format!("{t}: expected COLSxROWS inner corners, each 2..=100, e.g. 10x4"))
            };
            let (c, r) = t.split_once(['x', 'X']).ok_or_else(bad)?;
            let (c, r): (u32, u32) = (c.trim().parse().map_err(|_| bad())?, r.trim().parse().map_err(|_| bad())?);
            if !(2..=100).contains(&c) || !(2..=100).contains(&r) {
                return Err(bad());
            }
            [c, r]
        }
    };
    Ok(Pattern { cols, rows, square_mm: square_mm.unwrap_or(config.board.square_mm) })
}

/// A `--faults` spec (none: no faults); a silent servo must be one of the config's arm.
pub fn faults(config: &Config, spec: Option<&str>) -> Result<Faults> {
    let Some(spec) = spec else { return Ok(Faults::default()) };
    let faults: Faults = spec.parse().map_err(|e| anyhow::Error::from(e).context("--faults"))?;
    let ids = ArmSpec::from_config(config).ids();
    if let Some(id) = faults.silent.iter().find(|id| !ids.contains(id)) {
        return Err(BadArgument::new(
            "--faults",
            format!("silent={id}: the arm has no servo {id} (its ids are {ids:?}, from the config)"),
        )
        .into());
    }
    Ok(faults)
}
