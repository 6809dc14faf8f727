//! `sorter run` without hardware: the simulated cell in one process. The controller gets exactly what it gets on a
//! real cell: a serial device (the simulated servos behind a pseudo-terminal), photos (rendered from the simulator's
//! world), and a calibration it made itself by running calibration and registration on rendered photos. The
//! simulator's truth (where every object ended up, the monitor's violations) is read only afterwards, for the report.
//! Above both the controller (`cell`, `handeye`) and the simulator (`sim`), which know nothing of each other.

pub mod operator;

use crate::arm::{self, Arm, ArmSpec};
use crate::camera::FrameSource;
use crate::cell::report::RunReport;
use crate::cell::run::{Cell, Options};
use crate::cell::tuning::STOP_POLL;
use crate::config::RigidConfig;
use crate::config::{CameraConfig, Config};
use crate::handeye::{self, HandEye, Setup};
use crate::sim::live::{SimCell, Tracking};
use crate::sim::photos::{self, Lens, PhotoRequest};
use crate::sim::render::Illuminant;
use crate::sim::scenario::Scenario;
use crate::sim::servos::{FaultStats, Faults};
use crate::sim::world::{FingerCollision, WorldObject};
use crate::vision::calibration::{self, Model};
use crate::vision::detect::Detector;
use crate::vision::localize::Localizer;
use crate::vision::photo::{image_files, load_color};
use crate::vision::registration;
use crate::vision::storage::{self, CameraFile, ExtrinsicsFile};
use crate::vision::white_balance::board_light_of;
use anyhow::{Context, Result};
use nalgebra::Point3;
use nix::errno::Errno;
use nix::fcntl::{Flock, FlockArg};
use opencv::core::Mat;
use operator::{SimOperator, MARKER_OFFSET_MM};
use serde::Serialize;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

/// A simulated run: the controller's report and the simulator's own account.
#[derive(Serialize)]
pub struct SimReport {
    #[serde(flatten)]
    pub run: RunReport,
    pub world: World,
    /// Setpoints the servo simulator's monitor saw outside joint, speed or table limits.
    pub violations: usize,
    pub violation_details: Vec<String>,
    pub faults: FaultCounts,
    /// While the cell followed a moving object: how far the hand was from it, by the simulator's account.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tracking: Option<Tracking>,
    /// The calibration the controller used, made from rendered photos.
    pub calibration: PathBuf,
    /// The registration the controller used, made from a rendered photo of the empty cell.
    pub extrinsics: PathBuf,
    /// With `--handeye`: the board's pose as measured first, against the simulator's truth.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub handeye: Option<Measured>,
}

/// How the board's pose is measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Measure {
    /// Hand-eye calibration with the held marker in this many poses.
    Marker { poses: usize },
    /// Touch-off: the fingertips guided to the board's corners.
    Touch,
}

/// A measurement of the simulated cell and the simulator's truth to judge it by.
#[derive(Clone, Debug, Serialize)]
pub struct Measured {
    #[serde(flatten)]
    pub handeye: HandEye,
    pub simulator: Truth,
}

/// The simulator's truth about what hand-eye calibration or touch-off measured.
#[derive(Clone, Debug, Serialize)]
pub struct Truth {
    /// Where the board truly is.
    pub robot_from_board: RigidConfig,
    /// The measured board pose against the true one: the translation (mm) and the angle (deg) between them.
    pub board_error_mm: f64,
    pub board_error_deg: f64,
    /// The largest distance between a corner of the measured board and the same corner of the true one (mm).
    pub corner_error_mm: f64,
    /// Where the camera truly is, and how far the measured camera is from it (mm).
    pub camera_in_robot_mm: [f64; 3],
    pub camera_error_mm: Option<f64>,
    /// Where the simulated person put the marker in the tool frame (mm).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub marker_offset_mm: Option<[f64; 3]>,
    /// Setpoints the monitor saw outside joint, speed or table limits during the measurement.
    pub violations: usize,
}

/// The simulator's truth at the end of the run.
#[derive(Serialize)]
pub struct World {
    pub objects: Vec<WorldObject>,
    /// How many times a finger, open, met an object other than the one between the fingers (pushed it or stopped
    /// on it).
    pub finger_collisions: usize,
    /// Each of those contacts: the object, where it was and where the finger left it.
    pub finger_collision_details: Vec<FingerCollision>,
    /// Each contact of the closed fingers with an object: the pushes (with the objects each pushed object moved in
    /// turn, none if it was pushed into free space).
    pub pushes: Vec<FingerCollision>,
}

/// What fault injection did.
#[derive(Serialize)]
pub struct FaultCounts {
    pub dropped: u64,
    pub corrupted: u64,
}

impl From<FaultStats> for FaultCounts {
    fn from(s: FaultStats) -> Self {
        FaultCounts { dropped: s.dropped, corrupted: s.corrupted }
    }
}

/// The simulated camera as the controller sees it: a source of photos.
struct Photos<'a>(&'a SimCell);

impl FrameSource for Photos<'_> {
    fn grab(&mut self) -> Result<Mat> {
        self.0.photograph()
    }

    fn describe(&self) -> String {
        "the simulated cell's camera".into()
    }
}

/// The cache folder of a config's simulated calibration: keyed by everything that shapes the rendered photos (not
/// where the config keeps its own calibration files, which the simulated cell does not use), one per user (the
/// temporary folder is shared, and another user's cache cannot be written: its lock could not be taken).
fn cache_dir(config: &Config) -> PathBuf {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    env!("CARGO_PKG_VERSION").hash(&mut h);
    let camera = CameraConfig {
        calibration: PathBuf::new(),
        extrinsics: PathBuf::new(),
        source: String::new(),
        ..config.camera.clone()
    };
    format!("{camera:?}{:?}", config.board).hash(&mut h);
    // /proc/self belongs to the user the process runs as.
    let uid = std::fs::metadata("/proc/self").map_or(0, |m| std::os::unix::fs::MetadataExt::uid(&m));
    std::env::temp_dir().join(format!("sorter-sim-calibration-{uid}-{:016x}", h.finish()))
}

/// The controller's calibration of the simulated camera, as a user would make it: 18 rendered photos of a hand-held
/// board through `calibrate` (cached per config: it takes seconds), and one photo of the empty cell, its board where
/// the scenario truly puts it, through `register` (cached per board pose). The camera file and the registration.
/// Setting `stop` (Ctrl-C) ends it between photos, caching nothing.
pub fn calibration(
    config: &Config,
    scenario: &Scenario,
    log: &mut dyn FnMut(&str),
    stop: &AtomicBool,
) -> Result<(PathBuf, PathBuf)> {
    let dir = cache_dir(config);
    // Sorters starting at once (parallel tests) make the calibration once: the others wait for it.
    let _lock = lock_cache(&dir, stop)?;
    let camera_path = dir.join("camera.yml");
    if !camera_path.exists() {
        log(&format!("calibrating the simulated camera (once; cached in {})", dir.display()));
        make_calibration(config, &dir.join("photos"), &camera_path, stop)?;
    }
    let board = scenario.robot_from_board(config);
    let mut h = std::collections::hash_map::DefaultHasher::new();
    format!("{:?}", board.to_homogeneous()).hash(&mut h);
    // "-white": with the board's light as white reference (a registration cached by a sorter that stored none is
    // not taken for one).
    let extrinsics_path = dir.join(format!("extrinsics-{:016x}-white.yml", h.finish()));
    if !extrinsics_path.exists() {
        register_empty_cell(config, scenario, &dir.join("photos"), &camera_path, &extrinsics_path, stop)?;
    }
    Ok((camera_path, extrinsics_path))
}

/// The calibration cache `dir` (made if missing) locked for this process alone until the lock is dropped (or the
/// process ends): waits while another sorter holds it, ending with [`crate::Interrupted`] when `stop` is set.
fn lock_cache(dir: &Path, stop: &AtomicBool) -> Result<Flock<std::fs::File>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join("lock");
    let mut file = std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    loop {
        match Flock::lock(file, FlockArg::LockExclusiveNonblock) {
            Ok(lock) => return Ok(lock),
            Err((f, Errno::EWOULDBLOCK)) => file = f,
            Err((_, e)) => return Err(e).with_context(|| format!("locking {}", path.display())),
        }
        if stop.load(Ordering::Relaxed) {
            return Err(crate::Interrupted.into());
        }
        std::thread::sleep(STOP_POLL);
    }
}

fn make_calibration(config: &Config, photos_dir: &Path, camera_path: &Path, stop: &AtomicBool) -> Result<()> {
    let req = PhotoRequest { frames: 0, fps: 1.0, calibration_views: 18, lens: Lens::Pinhole, seed: 1 };
    // This process's own folder: two sorters calibrating at once (parallel tests) must not read each other's
    // half-written photos.
    let dir = photos_dir.join(format!("calib-{}", std::process::id()));
    let views = photos::render_photos(config, &Scenario::default(), &dir, &req, stop).and_then(|_| {
        Ok(image_files(&dir)?
            .into_iter()
            .filter(|f| f.file_name().is_some_and(|n| n.to_string_lossy().starts_with("calib_")))
            .collect::<Vec<PathBuf>>())
    });
    let pattern = crate::sim::board(config).pattern();
    let cal = views.and_then(|views| {
        let detection = calibration::detect(&views, &pattern, |_, _| {}, stop)?;
        Ok(calibration::calibrate(detection, &pattern, Model::Pinhole, stop)?)
    });
    let _ = std::fs::remove_dir_all(&dir);
    let cal = cal?;
    storage::save_camera(
        camera_path,
        &CameraFile { intrinsics: cal.intrinsics, avg_reprojection_error: cal.rms_px, per_view_errors: cal.per_view },
    )
}

/// Registers the simulated camera from a rendered photo of the empty cell, the board where `scenario` puts it.
fn register_empty_cell(
    config: &Config,
    scenario: &Scenario,
    photos_dir: &Path,
    camera_path: &Path,
    extrinsics_path: &Path,
    stop: &AtomicBool,
) -> Result<()> {
    // Registered in neutral light, as a real cell is set up; the scenario's light is what it then works under.
    let empty = Scenario { objects: Vec::new(), light: Illuminant::NEUTRAL, ..scenario.clone() };
    let req = PhotoRequest { frames: 1, fps: 1.0, calibration_views: 0, lens: Lens::Pinhole, seed: 1 };
    let dir = photos_dir.join(format!("empty-{}", std::process::id()));
    photos::render_photos(config, &empty, &dir, &req, stop)?;
    let photo = load_color(&dir.join("frame_000.png"));
    let _ = std::fs::remove_dir_all(&dir);
    let photo = photo?;
    let mut gray = Mat::default();
    opencv::imgproc::cvt_color(&photo, &mut gray, opencv::imgproc::COLOR_BGR2GRAY, 0)?;
    let camera = storage::load_camera(camera_path)?;
    let hint = Point3::from(config.camera.position_hint_mm);
    let pattern = crate::sim::board(config).pattern();
    let reg = registration::register(&gray, &camera.intrinsics, &pattern, &config.robot_from_board(), &hint)
        .context("registering the simulated camera")?;
    let board_light = board_light_of(&photo, &camera.intrinsics, &reg.camera_from_board, &pattern)?;
    storage::save_extrinsics(
        extrinsics_path,
        &ExtrinsicsFile {
            camera_from_board: reg.camera_from_board,
            reprojection_error: reg.rms_px,
            board_light,
            robot_from_camera: None,
        },
    )
}

/// Measures the board's pose on the running simulated cell with the simulator as the person at the cell, and
/// judges it by the simulator's truth.
#[allow(
    clippy::too_many_arguments,
    reason = "the simulated cell, the arm, what to measure and where it is stored are all separate inputs"
)]
fn measure_on<T: crate::dynamixel::Transport>(
    sim: &SimCell,
    arm: &mut Arm<T>,
    config: &Config,
    scenario: &Scenario,
    measure: Measure,
    (camera_path, extrinsics_path): (&Path, &Path),
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<Measured> {
    let intrinsics = storage::load_camera(camera_path)?.intrinsics;
    let stored = storage::load_extrinsics(extrinsics_path)?;
    let truth = scenario.robot_from_board(config);
    let mut operator = SimOperator { cell: sim, config, robot_from_board: truth, log };
    let measured = match measure {
        Measure::Marker { poses } => {
            let setup = Setup { config, intrinsics, stored: Some(stored), poses, stop };
            handeye::calibrate(arm, &mut Photos(sim), &setup, &mut operator)?
        }
        Measure::Touch => handeye::touch_off(arm, config, Some(&stored), &mut operator, stop)?,
    };
    let d = truth.inverse() * measured.board;
    let pattern = crate::sim::board(config).pattern();
    let corner_error_mm =
        handeye::corners(&pattern).iter().map(|(_, c)| (measured.board * c - truth * c).norm()).fold(0.0, f64::max);
    let camera = photos::cell_camera(config, Lens::Pinhole).center();
    let simulator = Truth {
        robot_from_board: (&truth).into(),
        board_error_mm: d.translation.vector.norm(),
        board_error_deg: d.rotation.angle().to_degrees(),
        corner_error_mm,
        camera_in_robot_mm: camera.coords.into(),
        camera_error_mm: measured.camera_in_robot_mm.map(|c| (Point3::from(c) - camera).norm()),
        marker_offset_mm: (measure != Measure::Touch).then(|| MARKER_OFFSET_MM.into()),
        violations: sim.violations().len(),
    };
    Ok(Measured { handeye: measured, simulator })
}

/// The controller's arm connected to the simulated cell.
fn connect(config: &Config, sim: &SimCell) -> Result<Arm<serialport::TTYPort>> {
    let spec = ArmSpec::from_config(config);
    let port = arm::open_port(sim.path(), spec.baud)?;
    Arm::connect(port, spec).context("connecting to the simulated arm")
}

/// `sorter handeye` without hardware: the board's pose measured on the simulated cell of `scenario`, judged by the
/// simulator's truth.
pub fn handeye(
    config: &Config,
    scenario: &Scenario,
    measure: Measure,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<Measured> {
    let (camera, extrinsics) = calibration(config, scenario, log, stop)?;
    let sim = SimCell::start(config, scenario, Faults::default())?;
    let mut arm = connect(config, &sim)?;
    measure_on(&sim, &mut arm, config, scenario, measure, (&camera, &extrinsics), stop, log)
}

/// Runs the simulated cell on `scenario` to the end (or Ctrl-C); with `handeye`, measures the board's pose first and
/// sorts with it. The report, and the failure if there was one. Once the simulator has started there is a report
/// whatever happens (a connection or a measurement that fails included); an error before that (the camera's
/// calibration) has none.
pub fn run(
    config: &Config,
    scenario: &Scenario,
    faults: Faults,
    options: &Options,
    handeye: Option<Measure>,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<(SimReport, Result<()>)> {
    let (calibration, extrinsics) = calibration(config, scenario, log, stop)?;
    let sim = SimCell::start(config, scenario, faults)?;
    let mut measured = None;
    let mut sort = || -> Result<(f64, (RunReport, Result<()>))> {
        let mut arm = connect(config, &sim)?;
        if let Some(m) = handeye {
            let paths = (calibration.as_path(), extrinsics.as_path());
            measured = Some(measure_on(&sim, &mut arm, config, scenario, m, paths, stop, log)?);
        }
        // Sorting uses the measured board pose, if there is one, with the registration it was measured through.
        let mut config = config.clone();
        let (localizer, reference) = match &measured {
            Some(m) => {
                config.board.robot_from_board = (&m.handeye.board).into();
                let e = m.handeye.extrinsics.as_ref().context("the measurement has no registration")?;
                let intrinsics = storage::load_camera(&calibration)?.intrinsics;
                let localizer =
                    Localizer::new(intrinsics, &e.camera_from_board, &m.handeye.board, config.objects.ball_radius_mm);
                // The white reference of the registration measured through, or the stored one's.
                let reference = match &e.board_light {
                    Some(light) => Some(light.clone()),
                    None => storage::load_registration(&config, &calibration, &extrinsics)?.1,
                };
                (localizer, reference)
            }
            None => storage::load_registration(&config, &calibration, &extrinsics)?,
        };
        let detector = Detector::new(&config, Some(localizer), true).with_reference(reference);
        let mut cell = Cell { arm: &mut arm, detector: &detector, config: &config, stop, log };
        // The run's clock starts now; the report's times are from here.
        let t0 = sim.now_s();
        Ok((t0, cell.run(&mut Photos(&sim), options)))
    };
    let (t0, (run, result)) = match sort() {
        Ok(sorted) => sorted,
        // Nothing was sorted, but the simulator's account is still the report's.
        Err(e) => (sim.now_s(), (RunReport::failed(&e), Err(e))),
    };
    let stretches: Vec<(f64, f64, [f64; 3])> =
        run.follows.iter().filter(|f| f.cycles > 0).map(|f| (t0 + f.started_s, t0 + f.ended_s, f.start_mm)).collect();
    let tracking = sim.tracking(&stretches);
    let violation_details = sim.violations();
    let report = SimReport {
        run,
        world: {
            let (pushes, details): (Vec<_>, Vec<_>) = sim.finger_collisions().into_iter().partition(|c| c.closed);
            World {
                objects: sim.objects(),
                finger_collisions: details.len(),
                finger_collision_details: details,
                pushes,
            }
        },
        violations: violation_details.len(),
        violation_details,
        faults: sim.fault_stats().into(),
        tracking,
        calibration,
        extrinsics,
        handeye: measured,
    };
    Ok((report, result))
}
