//! Rendered photos with their ground truth (`sorter sim render`): frames of a scenario from the cell's camera, and
//! photos of a hand-held board for `calibrate`, with a `truth.json` that says exactly what each one shows.

use super::render::{
    calibration_poses, default_cell_camera, ArmState, Bin, BoardViewRenderer, CellRenderer, CellScene, NamedColor,
    Object,
};
use super::scenario::Scenario;
use super::{board, SimError};
use crate::config::Config;
use crate::kinematics::Joints;
use crate::projection::{Camera, Distortion, Intrinsics};
use anyhow::{Context, Result};
use nalgebra::{Isometry3, Point3};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

/// The simulated camera's lens.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lens {
    /// The report's webcam: a pinhole with mild barrel distortion.
    Pinhole,
    /// A wide fisheye webcam at the same place.
    Fisheye,
}

/// The simulated cell camera of a config (its board pose, resolution) with `lens`.
pub fn cell_camera(config: &Config, lens: Lens) -> Camera {
    let camera = default_cell_camera(&config.robot_from_board(), config.camera.width, config.camera.height);
    match lens {
        Lens::Pinhole => camera,
        Lens::Fisheye => {
            let i = camera.intrinsics;
            let scale = f64::from(i.width) / 1280.0;
            let distortion = Distortion::Fisheye { k1: 0.03, k2: -0.01, k3: 0.004, k4: -0.001 };
            Camera { intrinsics: Intrinsics { fx: 560.0 * scale, fy: 560.0 * scale, distortion, ..i }, ..camera }
        }
    }
}

/// The static cell of a config: its board, its bins, its arm (a scenario may put the board elsewhere: see
/// [`Scenario::robot_from_board`]).
pub fn cell_scene(config: &Config) -> CellScene {
    let bins = config.bins.values().map(|b| Bin::under_drop_point(&Point3::from(b.position_mm))).collect();
    CellScene {
        robot_from_board: config.robot_from_board(),
        board: board(config),
        bins,
        kinematics: config.kinematics(),
    }
}

/// The rendering colour of a configured colour name.
pub fn render_color(name: &str) -> Result<NamedColor, SimError> {
    NamedColor::from_name(name).ok_or_else(|| SimError::CannotDraw {
        color: name.to_string(),
        known: NamedColor::ALL.iter().map(|c| c.name().to_string()).collect(),
    })
}

fn matrix_rows(m: &Isometry3<f64>) -> Vec<Vec<f64>> {
    let h = m.to_homogeneous();
    (0..4).map(|r| (0..4).map(|c| h[(r, c)]).collect()).collect()
}

fn intrinsics_json(i: &Intrinsics) -> Value {
    let model = match i.distortion {
        Distortion::Pinhole { .. } => "pinhole",
        Distortion::Fisheye { .. } => "fisheye",
    };
    json!({
        "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "width": i.width, "height": i.height,
        "distortion_model": model, "distortion": i.distortion.coefficients(),
    })
}

/// What to render.
#[derive(Clone, Debug)]
pub struct PhotoRequest {
    /// Frames of the scenario, `1 / fps` apart from t = 0.
    pub frames: usize,
    pub fps: f64,
    /// Hand-held board photos for calibration.
    pub calibration_views: usize,
    pub lens: Lens,
    pub seed: u64,
}

/// Renders the request into `out` (frame_NNN.png, calib_NNN.png, truth.json) and returns the truth document.
/// Setting `stop` (Ctrl-C) ends it between photos with [`crate::Interrupted`], removing the photos it wrote (and
/// `out`, if it made it), so no folder is left without its truth.
pub fn render_photos(
    config: &Config,
    scenario: &Scenario,
    out: &Path,
    req: &PhotoRequest,
    stop: &AtomicBool,
) -> Result<Value> {
    let made = !out.exists();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = Vec::new();
    let result = render_into(config, scenario, out, req, stop, &mut written);
    if result.is_err() {
        for f in &written {
            let _ = std::fs::remove_file(f);
        }
        if made {
            let _ = std::fs::remove_dir(out);
        }
    }
    result
}

/// `make()` on a thread of its own, given up with [`crate::Interrupted`] as soon as `stop` is set: a cell renderer
/// pre-renders the static scene when it is made, seconds of work under load with no step to stop at in between.
fn unless_stopped<R: Send + 'static>(
    stop: &AtomicBool,
    make: impl FnOnce() -> R + Send + 'static,
) -> Result<R, crate::Interrupted> {
    let worker = std::thread::spawn(make);
    while !worker.is_finished() {
        if stop.load(Ordering::Relaxed) {
            return Err(crate::Interrupted);
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    worker.join().map_err(|e| std::panic::resume_unwind(e))
}

/// [`render_photos`]' work; every file written is added to `written`.
fn render_into(
    config: &Config,
    scenario: &Scenario,
    out: &Path,
    req: &PhotoRequest,
    stop: &AtomicBool,
    written: &mut Vec<PathBuf>,
) -> Result<Value> {
    let check = || match stop.load(Ordering::Relaxed) {
        true => Err(crate::Interrupted),
        false => Ok(()),
    };
    let camera = cell_camera(config, req.lens);
    let robot_from_board = scenario.robot_from_board(config);
    let colors: Vec<NamedColor> = scenario.objects.iter().map(|o| render_color(&o.color)).collect::<Result<_, _>>()?;
    let park = ArmState { joints: Joints::from_deg(config.motion.park_deg), gripper_opening_mm: 30.0 };
    let mut frames = Vec::new();
    if req.frames > 0 {
        let scene = CellScene { robot_from_board, ..cell_scene(config) };
        let renderer = unless_stopped(stop, move || CellRenderer::new(camera, scene))?.with_illuminant(scenario.light);
        for k in 0..req.frames {
            check()?;
            let t = k as f64 / req.fps;
            let mut objects = Vec::new();
            let mut truth = Vec::new();
            for (id, (o, color)) in scenario.objects.iter().zip(&colors).enumerate() {
                let Some(b) = o.board_position_at(t) else { continue };
                let s = o.shape(config.objects.ball_radius_mm, id);
                let on_board = robot_from_board * Point3::new(b[0], b[1], 0.0);
                let mut object = Object::on_table(s, color.rgb(), on_board.x, on_board.y);
                object.center_mm.z += on_board.z;
                let pixel = renderer.pixel_of(&object.center_mm).ok().map(|p| [p.x, p.y]);
                truth.push(json!({
                    "id": id, "color": o.color, "kind": o.kind.name(), "board_mm": b,
                    "robot_mm": object.center_mm.coords.as_slice(), "pixel": pixel,
                }));
                objects.push(object);
            }
            let file = format!("frame_{k:03}.png");
            written.push(out.join(&file));
            renderer.render(&objects, Some(&park), req.seed.wrapping_add(k as u64)).write_png(&out.join(&file))?;
            frames.push(json!({"file": file, "t_s": t, "objects": truth}));
        }
    }
    let mut views = Vec::new();
    if req.calibration_views > 0 {
        let b = board(config);
        let poses = calibration_poses(&camera.intrinsics, &b, req.calibration_views, req.seed)?;
        let renderer = BoardViewRenderer::new(camera.intrinsics, b);
        for (k, pose) in poses.iter().enumerate() {
            check()?;
            let file = format!("calib_{k:03}.png");
            written.push(out.join(&file));
            renderer.render(pose, req.seed.wrapping_add(1000 + k as u64)).write_png(&out.join(&file))?;
            views.push(json!({"file": file, "camera_from_board": matrix_rows(pose)}));
        }
    }
    let camera_from_board = camera.camera_from_world * robot_from_board;
    let truth = json!({
        "camera": {
            "intrinsics": intrinsics_json(&camera.intrinsics),
            "camera_from_robot": matrix_rows(&camera.camera_from_world),
            "camera_from_board": matrix_rows(&camera_from_board),
            "position_robot_mm": camera.center().coords.as_slice(),
        },
        "board": {
            "inner_corners": config.board.inner_corners,
            "square_mm": config.board.square_mm,
            "robot_from_board": matrix_rows(&robot_from_board),
        },
        "light": {
            "kelvin": scenario.light.kelvin,
            "green_tint": scenario.light.green_tint,
            "exposure_ev": scenario.light.exposure_ev,
            "gains_rgb": scenario.light.gains_rgb(),
        },
        "frames": frames,
        "calibration_views": views,
    });
    check()?;
    let path = out.join("truth.json");
    written.push(path.clone());
    std::fs::write(&path, serde_json::to_string_pretty(&truth)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(truth)
}
