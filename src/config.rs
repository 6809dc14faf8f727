//! The cell's configuration (`config/sorter.toml`): schema, loading and validation.
//!
//! Loading refuses anything it cannot use and names the key and the reason: unknown keys, wrong types, joint
//! limits out of order, HSV values out of range, a board rotation that is not proper, a bin the arm cannot reach
//! with the gripper pointing down. Lengths are mm and angles degrees, as people write them.

use crate::kinematics::{Geometry, JointLimits, Joints, Kinematics, Pose, Refusal, SingularityGuard};
use crate::trajectory::MotionLimits;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

/// The whole cell.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub arm: ArmConfig,
    pub servos: ServoConfig,
    pub gripper: GripperConfig,
    pub motion: MotionConfig,
    pub camera: CameraConfig,
    pub board: BoardConfig,
    pub objects: ObjectConfig,
    pub colors: Vec<ColorConfig>,
    pub bins: BTreeMap<String, BinConfig>,
    pub cell: CellConfig,
    pub tracking: TrackingConfig,
    /// Measuring the board's pose with the arm (`sorter handeye`); optional.
    #[serde(default)]
    pub handeye: HandEyeConfig,
}

/// Hand-eye calibration and touch-off.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct HandEyeConfig {
    /// The marker held in the gripper: a ball of this configured colour (default: the first of `[[colors]]`).
    pub marker_color: Option<String>,
    /// Marker poses photographed (at least 12).
    pub poses: usize,
    /// A result is refused if a pose's reprojection residual is above this, or their mean above half of it (px).
    pub max_residual_px: f64,
    /// ...or a marker's distance from its sighting's ray above this, or their mean above half of it (mm).
    pub max_residual_mm: f64,
    /// Touch-off: how far the point that touches (the closed fingertips) lies past the grasp point along the hand
    /// (mm).
    pub touch_tip_mm: f64,
    /// Touch-off: a corner touched farther than this from the fitted board is refused (mm).
    pub touch_max_residual_mm: f64,
}

impl Default for HandEyeConfig {
    fn default() -> Self {
        HandEyeConfig {
            marker_color: None,
            poses: 16,
            max_residual_px: 1.5,
            max_residual_mm: 1.0,
            touch_tip_mm: 0.0,
            touch_max_residual_mm: 3.0,
        }
    }
}

/// The fewest marker poses hand-eye calibration takes.
pub const MIN_HANDEYE_POSES: usize = 12;

/// The most marker poses hand-eye calibration takes (each is a move and a photo).
pub const MAX_HANDEYE_POSES: usize = 60;

/// Following an object that moves.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrackingConfig {
    /// An object seen moving faster than this between photos is followed (mm/s).
    pub min_speed_mm_s: f64,
    /// The hand follows this far above the object's grasp point (mm).
    pub height_mm: f64,
    /// Once the object has been still this long it is picked (s).
    pub still_s: f64,
    /// Proportional gain on the hand's position error (1/s).
    pub gain_per_s: f64,
    /// The hand's speed while following (mm/s).
    pub max_speed_mm_s: f64,
    /// Photos per second at most (the camera thread beside the motion).
    pub max_fps: f64,
    /// Give up following after this long (s).
    pub max_follow_s: f64,
}

/// The first of `values` (config key, value, largest value, unit) that is not above 0 and at most its largest
/// value, as (key, reason).
fn positive_up_to(values: &[(&str, f64, f64, &str)]) -> Result<(), (String, String)> {
    match values.iter().find(|(_, v, max, _)| !(v.is_finite() && *v > 0.0 && v <= max)) {
        Some((key, v, max, unit)) => {
            Err((key.to_string(), format!("must be above 0 and at most {max} {unit}, got {v}")))
        }
        None => Ok(()),
    }
}

/// `value` of config key `key` within `lo..=hi` (in `unit`), or (key, reason).
fn between(key: &str, value: f64, lo: f64, hi: f64, unit: &str) -> Result<(), (String, String)> {
    match value.is_finite() && (lo..=hi).contains(&value) {
        true => Ok(()),
        false => Err((key.to_string(), format!("must be {lo}..={hi} {unit}, got {value}"))),
    }
}

/// The farthest any configured position may be from the robot's base (mm): a cell on a table.
pub const MAX_POSITION_MM: f64 = 5000.0;

/// The fastest control rate (Hz): a cycle of sync write and sync read of five servos takes 1.3 ms on the wire at
/// 1 Mbps, and the servos need time to answer.
pub const MAX_CONTROL_RATE_HZ: f64 = 500.0;

/// How far from the base's axis a bin's drop point must be (mm): the base and its first servo reach about 30 mm out,
/// and a bin is wider than the gripper.
pub const BIN_BASE_CLEARANCE_MM: f64 = 60.0;

/// The XM430's baud rates (bit/s), the Baud Rate register's values 0..7.
pub const BAUD_RATES: [u32; 8] = [9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000];

/// How the sorting loop picks and drops.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CellConfig {
    /// Descents start and lifts end this high above the grasp point (mm).
    pub approach_mm: f64,
    /// The hand points straight down (90) to grasp where it can; farther out it may tilt up to this pitch.
    pub min_grasp_pitch_deg: f64,
    /// The finger gap when open (mm): a neighbour closer to a finger than this leaves no room.
    pub open_width_mm: f64,
    /// Closed on an object the gripper stops at least this far short of `gripper.closed_deg`; closed on nothing it
    /// gets nearer (deg).
    pub holding_margin_deg: f64,
    /// How long the gripper may take to close or open (s).
    pub gripper_s: f64,
    /// Stop after this many photos in a row show nothing to pick (unless watching).
    pub empty_photos: u32,
    /// Time between photos of a board with nothing to pick (s).
    pub empty_wait_s: f64,
    /// Grasps tried on one object before it is given up as missed.
    pub grasp_attempts: u32,
    /// Whether a pick is refused when a neighbour is where a finger would go (default true). False grabs blindly:
    /// only for showing in the simulator what the check prevents (its fingers then meet the neighbours).
    #[serde(default = "checks_neighbours")]
    pub check_neighbours: bool,
    /// Before a grasp the fingers open to the object's measured width across them plus this (mm, both sides
    /// together), not wider (and never wider than `gripper.open_deg` opens them).
    #[serde(default = "default_grasp_clearance_mm")]
    pub grasp_clearance_mm: f64,
    /// How hard a push's stroke may slow down (mm/s^2): no harder than a ball rolling on the board slows by itself,
    /// or the ball rolls on past where the fingers stop (README: measuring it with a ramp).
    #[serde(default = "default_push_brake_mm_s2")]
    pub push_brake_mm_s2: f64,
    /// The order objects are picked in (default: the least travel over the whole board).
    #[serde(default)]
    pub order: PickOrder,
}

fn default_grasp_clearance_mm() -> f64 {
    8.0
}

fn default_push_brake_mm_s2() -> f64 {
    185.0
}

fn checks_neighbours() -> bool {
    true
}

/// The order the sorting loop picks a photo's objects in.
#[derive(Clone, Copy, Debug, Default, Deserialize, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PickOrder {
    /// Every object the photo showed, in the order with the least travel (hand to object, to its bin, to the next).
    #[default]
    Travel,
    /// One colour per photo, in the config's order, nearest first.
    Color,
}

/// Arm geometry and hard limits.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ArmConfig {
    /// Link lengths, `[arm.links]`.
    pub links: Geometry,
    pub joint_min_deg: [f64; 4],
    pub joint_max_deg: [f64; 4],
    pub max_speed_deg_s: [f64; 4],
    pub max_accel_deg_s2: [f64; 4],
    pub min_height_mm: f64,
}

/// The Dynamixel bus.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ServoConfig {
    pub baud: u32,
    pub joint_ids: [u8; 4],
    pub gripper_id: u8,
    /// Bus Watchdog window while streaming (ms, multiple of 20, up to 2540): the servos stop by themselves
    /// when no instruction reaches them for this long.
    pub watchdog_ms: u64,
    /// Slack added to every computed reply timeout (ms): the USB adapter's latency and the OS scheduler.
    pub reply_margin_ms: f64,
    /// A read whose reply is lost or corrupted is asked again up to this many times (each costs one reply
    /// timeout, so all of them must fit in the watchdog window).
    #[serde(default = "default_read_retries")]
    pub read_retries: u32,
    /// The control loop at a real-time priority while it streams (FIFO 10, where the system permits), and the
    /// camera thread below ordinary work; off, both run at ordinary priority.
    #[serde(default)]
    pub realtime: bool,
}

fn default_read_retries() -> u32 {
    8
}

/// Gripper angles (degrees, servo frame: 0 at raw 2048) and its current limit.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GripperConfig {
    pub open_deg: f64,
    pub closed_deg: f64,
    pub current_limit_ma: f64,
    /// The fingers' opening (mm, inner faces) at gripper angles (deg): `[deg, mm]` rows, angles rising, openings
    /// falling, covering `open_deg..closed_deg`; interpolated between rows (see [`crate::gripper`]).
    #[serde(default = "default_opening_table")]
    pub opening_mm_at_deg: Vec<[f64; 2]>,
}

/// The OpenManipulator-X gripper's opening as measured with a caliper (the shipped config's table).
fn default_opening_table() -> Vec<[f64; 2]> {
    vec![[-35.0, 40.0], [-10.0, 31.0], [15.0, 20.0], [50.0, 6.0]]
}

impl GripperConfig {
    /// The fingers' opening (mm) at gripper angle `deg`, by the calibrated table.
    pub fn opening_mm(&self, deg: f64) -> f64 {
        crate::gripper::opening_mm(&self.opening_mm_at_deg, deg)
    }

    /// The gripper angle (deg) that opens the fingers `opening_mm`, by the calibrated table (within its range).
    pub fn angle_deg(&self, opening_mm: f64) -> f64 {
        crate::gripper::angle_deg(&self.opening_mm_at_deg, opening_mm)
    }
}

/// What planned motion uses.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MotionConfig {
    pub speed_deg_s: [f64; 4],
    pub accel_deg_s2: [f64; 4],
    pub control_rate_hz: f64,
    pub singularity_threshold: f64,
    pub park_deg: [f64; 4],
    /// Largest tolerated lag of a joint behind its goal while streaming.
    pub max_following_error_deg: f64,
}

/// Where the camera and its calibration are.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub calibration: PathBuf,
    pub extrinsics: PathBuf,
    pub source: String,
    pub width: u32,
    pub height: u32,
    /// Roughly where the camera is, in the robot frame (mm): registration uses it to tell which end of a
    /// symmetric board is its origin.
    pub position_hint_mm: [f64; 3],
}

/// The checkerboard and where it lies.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BoardConfig {
    /// OpenCV's count of inner corners: columns x rows.
    pub inner_corners: [u32; 2],
    pub square_mm: f64,
    pub robot_from_board: RigidConfig,
}

/// A rigid transform as written in the config (and in JSON reports).
#[derive(Clone, Debug, Deserialize, PartialEq, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct RigidConfig {
    pub rotation: [[f64; 3]; 3],
    pub translation_mm: [f64; 3],
}

impl From<&Isometry3<f64>> for RigidConfig {
    fn from(m: &Isometry3<f64>) -> Self {
        let r = m.rotation.to_rotation_matrix();
        RigidConfig {
            rotation: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
            translation_mm: m.translation.vector.into(),
        }
    }
}

/// Object sizes.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ObjectConfig {
    pub ball_radius_mm: f64,
    pub min_radius_px: u32,
    pub max_radius_px: u32,
    /// Height of objects that are not balls (cubes, caps): they are grasped at half of it.
    #[serde(default = "default_object_height_mm")]
    pub object_height_mm: f64,
}

fn default_object_height_mm() -> f64 {
    20.0
}

/// One colour: its HSV ranges and its bin.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ColorConfig {
    pub name: String,
    /// [h_lo, s_lo, v_lo, h_hi, s_hi, v_hi] on OpenCV's scale (H 0..179, S and V 0..255).
    pub hsv: Vec<[i64; 6]>,
    pub bin: String,
    /// The height of this colour's objects that are not balls (mm; default `objects.object_height_mm`).
    #[serde(default)]
    pub object_height_mm: Option<f64>,
}

impl Config {
    /// The bin of colour `color`.
    pub fn bin_of(&self, color: &str) -> Option<&str> {
        self.colors.iter().find(|c| c.name == color).map(|c| c.bin.as_str())
    }

    /// The height of objects (not balls) of colour `color` (mm).
    pub fn object_height_mm(&self, color: &str) -> f64 {
        let own = self.colors.iter().find(|c| c.name == color).and_then(|c| c.object_height_mm);
        own.unwrap_or(self.objects.object_height_mm)
    }
}

/// A bin's drop point.
#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BinConfig {
    pub position_mm: [f64; 3],
}

/// A configuration that cannot be used: the file, the key (dotted path) and the reason.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigError {
    pub file: PathBuf,
    pub key: String,
    pub reason: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.key.is_empty() {
            write!(f, "{}: {}", self.file.display(), self.reason)
        } else {
            write!(f, "{}: `{}`: {}", self.file.display(), self.key, self.reason)
        }
    }
}

impl std::error::Error for ConfigError {}

impl ConfigError {
    /// A file that cannot be read at all (missing, too large, not text).
    pub fn of_file(path: &Path, e: &crate::files::FileError) -> ConfigError {
        ConfigError { file: path.to_owned(), key: String::new(), reason: e.reason() }
    }
}

/// The widest and tallest camera photo (px).
pub const MAX_CAMERA_SIDE_PX: u32 = 8192;

/// The highest angle a servo position can encode (4095 counts).
const SERVO_MAX_DEG: f64 = 4095.0 * 360.0 / 4096.0 - 180.0;

/// The config file looked for in the working directory when neither `--config` nor `$SORTER_CONFIG` names one.
pub const DEFAULT_PATH: &str = "config/sorter.toml";

/// The environment variable that names the config file when `--config` does not.
pub const ENV_VAR: &str = "SORTER_CONFIG";

/// The default config, built into the binary (the commented `config/sorter.toml`): used when no config file is
/// found, and what `sorter init` writes. Its relative paths are read as if it were `./config/sorter.toml`, so
/// `../calib/camera.yml` is `calib/camera.yml` in the working directory.
pub const BUILT_IN: &str = include_str!("../config/sorter.toml");

/// Where the config comes from, in the order they are tried.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ConfigSource {
    /// The file named by `--config`.
    Flag(PathBuf),
    /// The file named by `$SORTER_CONFIG`.
    Env(PathBuf),
    /// `./config/sorter.toml` in the working directory.
    WorkingDir(PathBuf),
    /// [`BUILT_IN`]: no file.
    BuiltIn,
}

impl ConfigSource {
    /// The config to use: `flag` (`--config`), else `env` (`$SORTER_CONFIG`, when set and not empty), else
    /// [`DEFAULT_PATH`] if it exists in `cwd`, else the built-in default. A file named by the flag or the variable
    /// must then load (a missing one is an error, never a silent fall back to the default).
    pub fn find(flag: Option<&Path>, env: Option<&std::ffi::OsStr>, cwd: &Path) -> ConfigSource {
        if let Some(path) = flag {
            return ConfigSource::Flag(path.to_owned());
        }
        if let Some(path) = env.filter(|v| !v.is_empty()) {
            return ConfigSource::Env(PathBuf::from(path));
        }
        let local = Path::new(DEFAULT_PATH);
        match cwd.join(local).exists() {
            true => ConfigSource::WorkingDir(local.to_owned()),
            false => ConfigSource::BuiltIn,
        }
    }

    /// The config file, None for the built-in default.
    pub fn file(&self) -> Option<&Path> {
        match self {
            ConfigSource::Flag(p) | ConfigSource::Env(p) | ConfigSource::WorkingDir(p) => Some(p),
            ConfigSource::BuiltIn => None,
        }
    }

    /// Read, validate and anchor the config: its relative paths made relative to the file's folder (to
    /// `./config/` for the built-in default).
    pub fn load(&self) -> Result<Config, ConfigError> {
        match self {
            ConfigSource::Env(path) => Config::load(path).map_err(|mut e| {
                e.reason = format!("{} (named by ${ENV_VAR})", e.reason);
                e
            }),
            ConfigSource::Flag(path) | ConfigSource::WorkingDir(path) => Config::load(path),
            ConfigSource::BuiltIn => {
                let mut config = Config::parse(BUILT_IN, Path::new("(built-in default config)"))?;
                config.anchor(Path::new("config"));
                Ok(config)
            }
        }
    }

    /// Which config this is and why, for the first line a command prints.
    pub fn describe(&self) -> String {
        match self {
            ConfigSource::Flag(p) => format!("config {} (--config)", p.display()),
            ConfigSource::Env(p) => format!("config {} (${ENV_VAR})", p.display()),
            ConfigSource::WorkingDir(p) => format!("config {} (in the working directory)", p.display()),
            ConfigSource::BuiltIn => format!(
                "the built-in default config (no --config, ${ENV_VAR} or ./{DEFAULT_PATH}; its calibration files are \
                 in ./calib/; `sorter init DIR` writes a cell folder to edit)"
            ),
        }
    }
}

/// `rel` joined to `base`, with each `..` taking back a named folder of `base` (so `config` and `../calib/x.yml` is
/// `calib/x.yml`); an absolute `rel` is itself.
fn join_lexically(base: &Path, rel: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = base.to_path_buf();
    for c in rel.components() {
        match c {
            Component::ParentDir if matches!(out.components().next_back(), Some(Component::Normal(_))) => {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other.as_os_str()),
        }
    }
    out
}

impl Config {
    /// Read and validate a config file, its relative paths (`camera.calibration`, `camera.extrinsics`, and
    /// `camera.source` when it is a path, not a device index) made relative to the file's folder.
    /// A file larger than [`crate::files::MAX_TEXT_BYTES`] is refused before it is read.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = crate::files::read_text(path).map_err(|e| ConfigError::of_file(path, &e))?;
        let mut config = Config::parse(&text, path)?;
        config.anchor(path.parent().unwrap_or(Path::new("")));
        Ok(config)
    }

    /// Makes the relative paths in the config relative to `folder` instead of the working directory.
    fn anchor(&mut self, folder: &Path) {
        let c = &mut self.camera;
        c.calibration = join_lexically(folder, &c.calibration);
        c.extrinsics = join_lexically(folder, &c.extrinsics);
        // An empty source or a V4L2 index ("0") is not a path.
        if !c.source.bytes().all(|b| b.is_ascii_digit()) {
            c.source = join_lexically(folder, Path::new(&c.source)).to_string_lossy().into_owned();
        }
    }

    /// Parse and validate config text; `file` only names it in errors.
    pub fn parse(text: &str, file: &Path) -> Result<Config, ConfigError> {
        let err = |key: String, reason: String| ConfigError { file: file.to_owned(), key, reason };
        let de = toml::Deserializer::new(text);
        let config: Config = serde_path_to_error::deserialize(de).map_err(|e| {
            let key = e.path().to_string();
            let inner = e.into_inner();
            let line = inner.span().map(|s| text[..s.start].matches('\n').count() + 1);
            let reason = match line {
                Some(l) => format!("{} (line {l})", inner.message()),
                None => inner.message().to_owned(),
            };
            err(if key == "." { String::new() } else { key }, reason)
        })?;
        config.validate().map_err(|(key, reason)| err(key, reason))?;
        Ok(config)
    }

    /// Every check that types alone cannot make; the first failure as (key, reason).
    fn validate(&self) -> Result<(), (String, String)> {
        let a = &self.arm;
        let g = &a.links;
        let lengths = [
            ("arm.links.base_mm", g.base_mm, 1000.0, "mm"),
            ("arm.links.shoulder_mm", g.shoulder_mm, 1000.0, "mm"),
            ("arm.links.upper_arm_up_mm", g.upper_arm_up_mm, 1000.0, "mm"),
            ("arm.links.upper_arm_forward_mm", g.upper_arm_forward_mm, 1000.0, "mm"),
            ("arm.links.forearm_mm", g.forearm_mm, 1000.0, "mm"),
            ("arm.links.hand_mm", g.hand_mm, 1000.0, "mm"),
            ("board.square_mm", self.board.square_mm, 200.0, "mm"),
            ("objects.ball_radius_mm", self.objects.ball_radius_mm, 100.0, "mm"),
            ("objects.object_height_mm", self.objects.object_height_mm, 200.0, "mm"),
            ("motion.control_rate_hz", self.motion.control_rate_hz, MAX_CONTROL_RATE_HZ, "Hz"),
            ("motion.singularity_threshold", self.motion.singularity_threshold, 1e9, "mm^4"),
            ("motion.max_following_error_deg", self.motion.max_following_error_deg, 90.0, "deg"),
        ];
        positive_up_to(&lengths)?;
        between("arm.min_height_mm", a.min_height_mm, -100.0, 200.0, "mm")?;
        for i in 0..4 {
            let (lo, hi) = (a.joint_min_deg[i], a.joint_max_deg[i]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err((
                    format!("arm.joint_min_deg[{i}]"),
                    format!("joint q{} limits out of order: min {lo} deg must be below max {hi} deg", i + 1),
                ));
            }
            // The servo encodes -180 deg as 0 and 179.91 deg as 4095: 180 itself does not exist.
            if lo < -180.0 || hi > SERVO_MAX_DEG {
                return Err((
                    format!("arm.joint_min_deg[{i}]"),
                    format!(
                        "joint q{} limits [{lo}, {hi}] deg go past the servo's range [-180, {SERVO_MAX_DEG}] deg",
                        i + 1
                    ),
                ));
            }
        }
        // The XM430-W350's Velocity Limit register tops out at 1023 x 0.229 rpm = 1406 deg/s.
        let per_joint = [
            ("arm.max_speed_deg_s", a.max_speed_deg_s, 1400.0, "deg/s"),
            ("arm.max_accel_deg_s2", a.max_accel_deg_s2, 100_000.0, "deg/s^2"),
            ("motion.speed_deg_s", self.motion.speed_deg_s, 1400.0, "deg/s"),
            ("motion.accel_deg_s2", self.motion.accel_deg_s2, 100_000.0, "deg/s^2"),
        ];
        for (key, values, max, unit) in per_joint {
            for (i, v) in values.iter().enumerate() {
                positive_up_to(&[(&format!("{key}[{i}]"), *v, max, unit)])?;
            }
        }
        let within = [
            ("speed_deg_s", "deg/s", self.motion.speed_deg_s, "max_speed_deg_s", a.max_speed_deg_s),
            ("accel_deg_s2", "deg/s^2", self.motion.accel_deg_s2, "max_accel_deg_s2", a.max_accel_deg_s2),
        ];
        for (key, unit, planned, hard_key, hard) in within {
            if let Some(i) = (0..4).find(|&i| planned[i] > hard[i]) {
                return Err((
                    format!("motion.{key}[{i}]"),
                    format!("{} {unit} is above the hard limit arm.{hard_key}[{i}] = {} {unit}", planned[i], hard[i]),
                ));
            }
        }
        let kin = self.kinematics();
        let park = Joints::from_deg(self.motion.park_deg);
        match kin.refusal(&park) {
            Some(r @ Refusal::Limit(_)) => {
                return Err(("motion.park_deg".into(), format!("outside the joint limits: {r}")))
            }
            Some(r) => return Err(("motion.park_deg".into(), r.to_string())),
            None => {}
        }
        let (w, h) = (self.camera.width, self.camera.height);
        if !(16..=MAX_CAMERA_SIDE_PX).contains(&w) || !(16..=MAX_CAMERA_SIDE_PX).contains(&h) {
            return Err((
                "camera.width".into(),
                format!("{w}x{h} px is not a camera resolution (16..={MAX_CAMERA_SIDE_PX} each way)"),
            ));
        }
        for (i, v) in self.camera.position_hint_mm.iter().enumerate() {
            between(&format!("camera.position_hint_mm[{i}]"), *v, -MAX_POSITION_MM, MAX_POSITION_MM, "mm")?;
        }
        self.validate_bus()?;
        self.validate_board()?;
        self.validate_cell()?;
        self.validate_handeye()?;
        self.validate_colors(&kin)
    }

    fn validate_handeye(&self) -> Result<(), (String, String)> {
        let h = &self.handeye;
        if let Some(name) = &h.marker_color {
            if !self.colors.iter().any(|c| &c.name == name) {
                let known: Vec<&str> = self.colors.iter().map(|c| c.name.as_str()).collect();
                return Err((
                    "handeye.marker_color".into(),
                    format!("colour `{name}` is not configured (the config has {})", known.join(", ")),
                ));
            }
        }
        if !(MIN_HANDEYE_POSES..=MAX_HANDEYE_POSES).contains(&h.poses) {
            return Err((
                "handeye.poses".into(),
                format!("{} poses: must be {MIN_HANDEYE_POSES}..={MAX_HANDEYE_POSES}", h.poses),
            ));
        }
        positive_up_to(&[
            ("handeye.max_residual_px", h.max_residual_px, 100.0, "px"),
            ("handeye.max_residual_mm", h.max_residual_mm, 100.0, "mm"),
            ("handeye.touch_max_residual_mm", h.touch_max_residual_mm, 100.0, "mm"),
        ])?;
        between("handeye.touch_tip_mm", h.touch_tip_mm, 0.0, 60.0, "mm")?;
        Ok(())
    }

    /// The hand-eye marker's colour: `handeye.marker_color`, or the first configured colour.
    pub fn marker_color(&self) -> &str {
        self.handeye.marker_color.as_deref().unwrap_or(&self.colors[0].name)
    }

    fn validate_cell(&self) -> Result<(), (String, String)> {
        let c = &self.cell;
        let positive = [
            ("cell.approach_mm", c.approach_mm, 200.0, "mm"),
            ("cell.open_width_mm", c.open_width_mm, 100.0, "mm"),
            ("cell.grasp_clearance_mm", c.grasp_clearance_mm, 40.0, "mm"),
            ("cell.push_brake_mm_s2", c.push_brake_mm_s2, 2000.0, "mm/s^2"),
            ("cell.holding_margin_deg", c.holding_margin_deg, 180.0, "deg"),
            ("cell.gripper_s", c.gripper_s, 10.0, "s"),
            ("cell.empty_wait_s", c.empty_wait_s, 60.0, "s"),
        ];
        positive_up_to(&positive)?;
        if !(c.min_grasp_pitch_deg.is_finite() && (0.0..=90.0).contains(&c.min_grasp_pitch_deg)) {
            return Err((
                "cell.min_grasp_pitch_deg".into(),
                format!("must be 0..90 deg, got {}", c.min_grasp_pitch_deg),
            ));
        }
        let t = &self.tracking;
        let tracking = [
            ("tracking.min_speed_mm_s", t.min_speed_mm_s, 500.0, "mm/s"),
            ("tracking.height_mm", t.height_mm, 200.0, "mm"),
            ("tracking.still_s", t.still_s, 60.0, "s"),
            ("tracking.gain_per_s", t.gain_per_s, 100.0, "1/s"),
            ("tracking.max_speed_mm_s", t.max_speed_mm_s, 1000.0, "mm/s"),
            ("tracking.max_fps", t.max_fps, 60.0, "photos/s"),
            ("tracking.max_follow_s", t.max_follow_s, 600.0, "s"),
        ];
        positive_up_to(&tracking)?;
        if !(1..=10).contains(&c.grasp_attempts) {
            return Err(("cell.grasp_attempts".into(), format!("must be 1..=10, got {}", c.grasp_attempts)));
        }
        if !(1..=100).contains(&c.empty_photos) {
            return Err(("cell.empty_photos".into(), format!("must be 1..=100, got {}", c.empty_photos)));
        }
        let span = self.gripper.closed_deg - self.gripper.open_deg;
        if c.holding_margin_deg >= span {
            return Err((
                "cell.holding_margin_deg".into(),
                format!("{} deg is the whole gripper travel ({span} deg) or more", c.holding_margin_deg),
            ));
        }
        Ok(())
    }

    fn validate_bus(&self) -> Result<(), (String, String)> {
        if !BAUD_RATES.contains(&self.servos.baud) {
            return Err((
                "servos.baud".into(),
                format!("{} is not an XM430 baud rate (one of {BAUD_RATES:?})", self.servos.baud),
            ));
        }
        if self.servos.read_retries > 20 {
            return Err(("servos.read_retries".into(), format!("must be 0..=20, got {}", self.servos.read_retries)));
        }
        let mut ids: Vec<u8> = self.servos.joint_ids.to_vec();
        ids.push(self.servos.gripper_id);
        if let Some(id) = ids.iter().find(|&&id| id > 252) {
            return Err(("servos.joint_ids".into(), format!("servo id {id} is outside 0..=252")));
        }
        let mut sorted = ids.clone();
        sorted.sort_unstable();
        sorted.dedup();
        if sorted.len() != ids.len() {
            return Err(("servos.joint_ids".into(), format!("servo ids {ids:?} (joints then gripper) repeat")));
        }
        let m = self.servos.reply_margin_ms;
        if !(m.is_finite() && (0.5..=100.0).contains(&m)) {
            return Err(("servos.reply_margin_ms".into(), format!("{m} ms is outside 0.5..=100 ms")));
        }
        let w = self.servos.watchdog_ms;
        if w == 0 || w > 2540 || w % 20 != 0 {
            return Err(("servos.watchdog_ms".into(), format!("{w} ms is not a multiple of 20 ms in 20..=2540")));
        }
        // The servos must hear from the controller several times per window, retries included.
        let period_ms = 1000.0 / self.motion.control_rate_hz;
        if (w as f64) < 3.0 * period_ms + 10.0 {
            return Err((
                "servos.watchdog_ms".into(),
                format!(
                    "{w} ms is too short for motion.control_rate_hz (need at least 3 periods + 10 ms = {:.0} ms)",
                    3.0 * period_ms + 10.0
                ),
            ));
        }
        let g = &self.gripper;
        if !(g.open_deg.is_finite() && g.closed_deg.is_finite() && g.open_deg < g.closed_deg) {
            return Err((
                "gripper.open_deg".into(),
                format!("must be below gripper.closed_deg: {} >= {}", g.open_deg, g.closed_deg),
            ));
        }
        // The gripper's position limits are set 5 deg outside its angles, within the servo's range.
        if g.open_deg - 5.0 < -180.0 || g.closed_deg + 5.0 > SERVO_MAX_DEG {
            return Err((
                "gripper.open_deg".into(),
                format!(
                    "[{}, {}] deg leaves no 5 deg margin inside the servo's [-180, {SERVO_MAX_DEG:.2}] deg",
                    g.open_deg, g.closed_deg
                ),
            ));
        }
        crate::gripper::check(&g.opening_mm_at_deg, g.open_deg, g.closed_deg)
            .map_err(|e| ("gripper.opening_mm_at_deg".to_string(), e))?;
        if !(g.current_limit_ma.is_finite() && g.current_limit_ma > 0.0 && g.current_limit_ma <= 3200.0) {
            return Err((
                "gripper.current_limit_ma".into(),
                format!("{} mA is outside (0, 3200] (XM430 Current Limit 1193 x 2.69 mA)", g.current_limit_ma),
            ));
        }
        Ok(())
    }

    fn validate_board(&self) -> Result<(), (String, String)> {
        let [c, r] = self.board.inner_corners;
        if !(2..=100).contains(&c) || !(2..=100).contains(&r) {
            return Err(("board.inner_corners".into(), format!("{c}x{r}: need 2..=100 inner corners each way")));
        }
        if self.board.robot_from_board.rotation.iter().flatten().any(|v| !v.is_finite()) {
            return Err(("board.robot_from_board.rotation".into(), "has a number that is not finite".into()));
        }
        let m = Matrix3::from_fn(|i, j| self.board.robot_from_board.rotation[i][j]);
        let det = m.determinant();
        if (det - 1.0).abs() > 1e-6 {
            let what = if det < 0.0 { " (a reflection, not a rotation)" } else { "" };
            return Err((
                "board.robot_from_board.rotation".into(),
                format!("is not a proper rotation: determinant {det:.4}{what}, must be +1"),
            ));
        }
        let off = (m.transpose() * m - Matrix3::identity()).amax();
        if off > 1e-6 {
            return Err((
                "board.robot_from_board.rotation".into(),
                format!("is not orthonormal: R^T R differs from I by {off:.2e}"),
            ));
        }
        for (i, v) in self.board.robot_from_board.translation_mm.iter().enumerate() {
            let key = format!("board.robot_from_board.translation_mm[{i}]");
            between(&key, *v, -MAX_POSITION_MM, MAX_POSITION_MM, "mm")?;
        }
        let o = &self.objects;
        if o.max_radius_px > MAX_CAMERA_SIDE_PX / 2 {
            return Err((
                "objects.max_radius_px".into(),
                format!(
                    "must be at most {} px (half the widest photo), got {}",
                    MAX_CAMERA_SIDE_PX / 2,
                    o.max_radius_px
                ),
            ));
        }
        if o.min_radius_px == 0 || o.min_radius_px >= o.max_radius_px {
            return Err((
                "objects.min_radius_px".into(),
                format!("must be positive and below objects.max_radius_px: {} vs {}", o.min_radius_px, o.max_radius_px),
            ));
        }
        Ok(())
    }

    fn validate_colors(&self, kin: &Kinematics) -> Result<(), (String, String)> {
        if self.colors.is_empty() {
            return Err(("colors".into(), "no colours configured: add at least one [[colors]] table".into()));
        }
        for (ci, c) in self.colors.iter().enumerate() {
            if self.colors[..ci].iter().any(|o| o.name == c.name) {
                return Err((format!("colors[{ci}].name"), format!("colour `{}` is configured twice", c.name)));
            }
            if c.hsv.is_empty() {
                return Err((format!("colors[{ci}].hsv"), format!("colour `{}` has no HSV range", c.name)));
            }
            if let Some(h) = c.object_height_mm {
                positive_up_to(&[(&format!("colors[{ci}].object_height_mm"), h, 200.0, "mm")])?;
            }
            for (ri, range) in c.hsv.iter().enumerate() {
                for (k, &v) in range.iter().enumerate() {
                    let (name, max) = [("hue", 179), ("saturation", 255), ("value", 255)][k % 3];
                    if !(0..=max).contains(&v) {
                        return Err((
                            format!("colors[{ci}].hsv[{ri}][{k}]"),
                            format!("{name} {v} of colour `{}` is outside 0..={max} (OpenCV's HSV scale)", c.name),
                        ));
                    }
                }
                if let Some(k) = (0..3).find(|&k| range[k] > range[k + 3]) {
                    return Err((
                        format!("colors[{ci}].hsv[{ri}]"),
                        format!(
                            "low bound {} is above high bound {} (a wrapping hue needs two ranges)",
                            range[k],
                            range[k + 3]
                        ),
                    ));
                }
            }
            if !self.bins.contains_key(&c.bin) {
                return Err((
                    format!("colors[{ci}].bin"),
                    format!("bin `{}` of colour `{}` is not defined (add a [bins.{}] table)", c.bin, c.name, c.bin),
                ));
            }
        }
        for (name, bin) in &self.bins {
            let [x, y, z] = bin.position_mm;
            let key = format!("bins.{name}.position_mm");
            if bin.position_mm.iter().any(|v| !v.is_finite()) {
                return Err((key, "has a number that is not finite".into()));
            }
            if x.hypot(y) < BIN_BASE_CLEARANCE_MM {
                return Err((
                    key,
                    format!(
                        "({x}, {y}, {z}) mm is {:.0} mm from the base's axis, inside the base or against it (a bin must \
                         be at least {BIN_BASE_CLEARANCE_MM} mm out)",
                        x.hypot(y)
                    ),
                ));
            }
            if let Err(e) = kin.ik(&Pose::new(x, y, z, 90.0), &Joints::default()) {
                return Err((
                    format!("bins.{name}.position_mm"),
                    format!("the arm cannot reach this bin with the gripper pointing down: {e}"),
                ));
            }
        }
        Ok(())
    }

    /// The arm's kinematic model.
    pub fn kinematics(&self) -> Kinematics {
        let a = &self.arm;
        Kinematics {
            geometry: a.links,
            limits: JointLimits { min: Joints::from_deg(a.joint_min_deg), max: Joints::from_deg(a.joint_max_deg) },
            min_z_mm: a.min_height_mm,
        }
    }

    /// Limits planned moves use.
    pub fn motion_limits(&self) -> MotionLimits {
        MotionLimits {
            velocity_rad_s: self.motion.speed_deg_s.map(f64::to_radians),
            acceleration_rad_s2: self.motion.accel_deg_s2.map(f64::to_radians),
        }
    }

    /// Hard limits nothing may exceed.
    pub fn hard_limits(&self) -> MotionLimits {
        MotionLimits {
            velocity_rad_s: self.arm.max_speed_deg_s.map(f64::to_radians),
            acceleration_rad_s2: self.arm.max_accel_deg_s2.map(f64::to_radians),
        }
    }

    /// The singularity guard; DLS damping at the singularity is one hand length.
    pub fn singularity_guard(&self) -> SingularityGuard {
        SingularityGuard { threshold: self.motion.singularity_threshold, max_damping_mm: self.arm.links.hand_mm }
    }

    /// Config text `text` (of `file`) with `[board.robot_from_board]` set to `pose`, every comment and all the layout
    /// kept; the result is checked as a config.
    pub fn with_board_pose(text: &str, file: &Path, pose: &Isometry3<f64>) -> Result<String, ConfigError> {
        let err = |reason: String| ConfigError { file: file.to_owned(), key: "board.robot_from_board".into(), reason };
        let mut doc: toml_edit::DocumentMut = text.parse().map_err(|e| err(format!("cannot parse: {e}")))?;
        let rigid = RigidConfig::from(pose);
        let round = |v: f64, places: i32| {
            let k = 10f64.powi(places);
            // No negative zeros in the file.
            (v * k).round() / k + 0.0
        };
        let rows: toml_edit::Array =
            rigid.rotation.iter().map(|row| row.iter().map(|&v| round(v, 9)).collect::<toml_edit::Array>()).collect();
        let translation: toml_edit::Array = rigid.translation_mm.iter().map(|&v| round(v, 4)).collect();
        let table = doc
            .get_mut("board")
            .and_then(|b| b.get_mut("robot_from_board"))
            .and_then(|t| t.as_table_like_mut())
            .ok_or_else(|| err("no [board.robot_from_board] table to update".into()))?;
        for (key, array) in [("rotation", rows), ("translation_mm", translation)] {
            let mut value = toml_edit::Value::Array(array);
            // In place, so that the key keeps the comments above it and the value the one after it.
            match table.get_mut(key) {
                Some(item) => {
                    if let Some(old) = item.as_value() {
                        *value.decor_mut() = old.decor().clone();
                    }
                    *item = toml_edit::Item::Value(value);
                }
                None => {
                    table.insert(key, toml_edit::Item::Value(value));
                }
            }
        }
        let out = doc.to_string();
        Config::parse(&out, file)?;
        Ok(out)
    }

    /// Config text `text` (of `file`) with the `hsv` ranges of the named colours (`[[colors]]` tables) replaced,
    /// every comment and all the layout kept; the result is checked as a config.
    pub fn with_color_ranges(
        text: &str,
        file: &Path,
        ranges: &[(String, Vec<[i64; 6]>)],
    ) -> Result<String, ConfigError> {
        let err = |key: &str, reason: String| ConfigError { file: file.to_owned(), key: key.into(), reason };
        let mut doc: toml_edit::DocumentMut = text.parse().map_err(|e| err("colors", format!("cannot parse: {e}")))?;
        let tables = doc
            .get_mut("colors")
            .and_then(|c| c.as_array_of_tables_mut())
            .ok_or_else(|| err("colors", "no [[colors]] tables to update".into()))?;
        for (name, hsv) in ranges {
            let table = tables
                .iter_mut()
                .find(|t| t.get("name").and_then(|n| n.as_str()) == Some(name.as_str()))
                .ok_or_else(|| err("colors", format!("no [[colors]] table named `{name}`")))?;
            let array: toml_edit::Array = hsv.iter().map(|r| r.iter().copied().collect::<toml_edit::Array>()).collect();
            let mut value = toml_edit::Value::Array(array);
            // In place, so that the key keeps the comments above it and the value the one after it.
            if let Some(old) = table.get("hsv").and_then(|i| i.as_value()) {
                *value.decor_mut() = old.decor().clone();
            }
            table.insert("hsv", toml_edit::Item::Value(value));
        }
        let out = doc.to_string();
        Config::parse(&out, file)?;
        Ok(out)
    }

    /// The board's pose in the robot frame (validated proper on load).
    pub fn robot_from_board(&self) -> Isometry3<f64> {
        let rb = &self.board.robot_from_board;
        let m = Matrix3::from_fn(|i, j| rb.rotation[i][j]);
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
        Isometry3::from_parts(Translation3::from(Vector3::from(rb.translation_mm)), rotation)
    }
}
