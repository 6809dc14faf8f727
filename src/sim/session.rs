//! `sorter run` without hardware: the simulated cell in one process. The controller gets exactly what it gets on a
//! real cell: a serial device (the simulated servos behind a pseudo-terminal), photos (rendered from the simulator's
//! world), and a calibration it made itself by running calibration and registration on rendered photos. The
//! simulator's truth (where every object ended up, the monitor's violations) is read only afterwards, for the report.

use super::cell::{SimCell, Tracking};
use super::photos::{self, Lens, PhotoRequest};
use super::scenario::Scenario;
use super::servos::{FaultStats, Faults};
use super::world::WorldObject;
use crate::arm::{self, Arm, ArmSpec};
use crate::camera::FrameSource;
use crate::cell::run::{Cell, Options, RunReport};
use crate::config::Config;
use crate::vision::board::{image_files, load_color};
use crate::vision::calibration::{self, Model};
use crate::vision::detect::Detector;
use crate::vision::localize::Localizer;
use crate::vision::registration;
use crate::vision::storage::{self, CameraFile, ExtrinsicsFile};
use crate::vision::white_balance::{board_light_of, BoardLight};
use anyhow::{Context, Result};
use opencv::core::Mat;
use serde::Serialize;
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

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
}

/// The simulator's truth at the end of the run.
#[derive(Serialize)]
pub struct World {
    pub objects: Vec<WorldObject>,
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

/// The cache folder of a config's simulated calibration: keyed by everything that shapes the rendered photos.
fn cache_dir(config: &Config) -> PathBuf {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    env!("CARGO_PKG_VERSION").hash(&mut h);
    // Registrations made before the board's light was stored with them are made again.
    "with the board's light".hash(&mut h);
    format!("{:?}{:?}", config.camera, config.board).hash(&mut h);
    std::env::temp_dir().join(format!("sorter-sim-calibration-{:016x}", h.finish()))
}

/// The controller's calibration of the simulated camera, as a user would make it: 18 rendered photos of a hand-held
/// board through `calibrate`, and one of the empty cell in neutral light through `register` (which stores the
/// board's light as the white reference). Cached per config (it takes seconds).
pub fn calibration(config: &Config, log: &mut dyn FnMut(&str)) -> Result<(PathBuf, Localizer, Option<BoardLight>)> {
    let dir = cache_dir(config);
    let (camera_path, extrinsics_path) = (dir.join("camera.yml"), dir.join("extrinsics.yml"));
    if !(camera_path.exists() && extrinsics_path.exists()) {
        log(&format!("calibrating the simulated camera (once; cached in {})", dir.display()));
        make_calibration(config, &dir.join("photos"), &camera_path, &extrinsics_path)?;
    }
    let (localizer, board_light) = storage::load_registration(config, &camera_path, &extrinsics_path)?;
    Ok((camera_path, localizer, board_light))
}

fn make_calibration(config: &Config, photos_dir: &Path, camera_path: &Path, extrinsics_path: &Path) -> Result<()> {
    let req = PhotoRequest { frames: 1, fps: 1.0, calibration_views: 18, lens: Lens::Pinhole, seed: 1 };
    photos::render_photos(config, &Scenario::default(), photos_dir, &req)?;
    let pattern = photos::board(config).pattern();
    let views: Vec<PathBuf> = image_files(photos_dir)?
        .into_iter()
        .filter(|f| f.file_name().is_some_and(|n| n.to_string_lossy().starts_with("calib_")))
        .collect();
    let detection = calibration::detect(&views, &pattern, |_, _| {})?;
    let cal = calibration::calibrate(detection, &pattern, Model::Pinhole)?;
    let hint = nalgebra::Point3::from(config.camera.position_hint_mm);
    let empty = load_color(&photos_dir.join("frame_000.png"))?;
    let mut gray = Mat::default();
    opencv::imgproc::cvt_color(&empty, &mut gray, opencv::imgproc::COLOR_BGR2GRAY, 0)?;
    let reg = registration::register(&gray, &cal.intrinsics, &pattern, &config.robot_from_board(), &hint)
        .context("registering the simulated camera")?;
    let board_light = board_light_of(&empty, &cal.intrinsics, &reg.camera_from_board, &pattern)?;
    storage::save_extrinsics(
        extrinsics_path,
        &ExtrinsicsFile { camera_from_board: reg.camera_from_board, reprojection_error: reg.rms_px, board_light },
    )?;
    // camera.yml last: its presence says the cache is complete.
    storage::save_camera(
        camera_path,
        &CameraFile { intrinsics: cal.intrinsics, avg_reprojection_error: cal.rms_px, per_view_errors: cal.per_view },
    )
}

/// Runs the simulated cell on `scenario` to the end (or Ctrl-C); the report, and the failure if there was one.
pub fn run(
    config: &Config,
    scenario: &Scenario,
    faults: Faults,
    options: &Options,
    stop: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<(SimReport, Result<()>)> {
    let (calibration, localizer, board_light) = calibration(config, log)?;
    let detector = Detector::new(config, Some(localizer), true).with_reference(board_light);
    let sim = SimCell::start(config, scenario, faults)?;
    let spec = ArmSpec::from_config(config);
    let port = arm::open_port(sim.path(), spec.baud)?;
    let mut arm = Arm::connect(port, spec).context("connecting to the simulated arm")?;
    let mut camera = Photos(&sim);
    let mut cell = Cell { arm: &mut arm, detector: &detector, config, stop, log };
    // The run's clock starts now; the report's times are from here.
    let t0 = sim.now_s();
    let (run, result) = cell.run(&mut camera, options);
    let stretches: Vec<(f64, f64, [f64; 3])> =
        run.follows.iter().filter(|f| f.cycles > 0).map(|f| (t0 + f.started_s, t0 + f.ended_s, f.start_mm)).collect();
    let tracking = sim.tracking(&stretches);
    let violation_details = sim.violations();
    let report = SimReport {
        run,
        world: World { objects: sim.objects() },
        violations: violation_details.len(),
        violation_details,
        faults: sim.fault_stats().into(),
        tracking,
        calibration,
    };
    Ok((report, result))
}
