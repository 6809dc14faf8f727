//! What several commands open from their flags: the arm on a serial port, the camera with its calibration, the
//! camera's localizer from its files.

use super::args::LocalizerArgs;
use anyhow::{Context, Result};
use sorter::arm::{self, Arm, ArmSpec};
use sorter::camera::FrameSource;
use sorter::config::Config;
use sorter::sim::scenario::{Scenario, DEMO_NAME};
use sorter::vision::localize::Localizer;
use sorter::vision::storage::{self, CameraFile, StorageError};
use sorter::vision::white_balance::BoardLight;

/// The simulated cell's objects: the scenario file `path`, or the built-in demo without one; with how to name it.
pub fn scenario(config: &Config, path: Option<&std::path::Path>) -> Result<(Scenario, String)> {
    Ok(match path {
        Some(p) => (Scenario::load(p, config)?, p.display().to_string()),
        None => (Scenario::demo(config)?, DEMO_NAME.to_string()),
    })
}

/// Connects to the arm on `port`, warning about a slow FTDI latency timer.
pub fn connect(config: &Config, port: &str) -> Result<Arm<serialport::TTYPort>> {
    let spec = ArmSpec::from_config(config);
    if let Some(w) = arm::latency_warning(port) {
        eprintln!("{w}");
    }
    let link = arm::open_port(port, spec.baud)?;
    Arm::connect(link, spec).with_context(|| format!("connecting to the arm on {port}"))
}

/// The camera of a real cell and its calibration, which must be for the camera's resolution.
pub fn open_camera(config: &Config, source: Option<String>) -> Result<(Box<dyn FrameSource + Send>, CameraFile)> {
    let source = source.unwrap_or_else(|| config.camera.source.clone());
    let camera = sorter::camera::open(&source, config.camera.width, config.camera.height)?;
    for line in camera.settings().map(|s| s.summary()).unwrap_or_default() {
        eprintln!("{line}");
    }
    let calib = storage::load_camera(&config.camera.calibration)?;
    let i = &calib.intrinsics;
    if (i.width, i.height) != (config.camera.width, config.camera.height) {
        return Err(StorageError::BadValue {
            path: config.camera.calibration.clone(),
            key: "image_width",
            reason: format!(
                "is for {}x{} photos but the camera is set to {}x{} (camera.width, camera.height): calibrate again",
                i.width, i.height, config.camera.width, config.camera.height
            ),
        }
        .into());
    }
    Ok((camera, calib))
}

/// The localizer from the given calibration files, or the config's if both exist, with the board's light the
/// registration stored (photos are brought to it; said when the registration has none). Without the files, None
/// (positions in pixels only).
pub fn localizer(config: &Config, given: LocalizerArgs) -> Result<(Option<Localizer>, Option<BoardLight>)> {
    let LocalizerArgs { calib, extrinsics } = given;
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
        return Ok((None, None));
    }
    let (localizer, reference) = storage::load_registration(config, &calib, &extrinsics)?;
    if reference.is_none() {
        eprintln!("{}", storage::no_reference_note(&extrinsics));
    }
    Ok((Some(localizer), reference))
}
