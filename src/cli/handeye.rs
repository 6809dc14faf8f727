//! `sorter handeye`: the board's pose measured with the arm, on the simulated cell (no `--port`) or the real one;
//! printed, and with `--write` stored in the config and the extrinsics file.

use super::args::HandeyeArgs;
use super::open::{connect, open_camera};
use super::output::{fmt3, print_json};
use super::{BadArgument, STOP};
use anyhow::Result;
use serde_json::json;
use sorter::config::Config;
use sorter::handeye;
use sorter::simulated_cell::{self, Measure};
use sorter::vision::storage;
use std::path::{Path, PathBuf};

/// Checks the flags against each other, then measures.
pub fn run(config: &Config, config_path: Option<&Path>, a: HandeyeArgs) -> Result<()> {
    let HandeyeArgs { port, camera, scenario, poses, touch, write, json } = a;
    let write_to = write.then(|| super::config_to_write(config_path)).transpose()?;
    let measure = match (touch, poses) {
        (true, Some(_)) => return Err(BadArgument::new("--poses", "is for marker poses, not --touch").into()),
        (true, None) => Measure::Touch,
        (false, poses) => Measure::Marker { poses: poses.unwrap_or(config.handeye.poses) },
    };
    let target = match port {
        None if camera.is_some() => return Err(BadArgument::new("--camera", "needs --port (a real arm)").into()),
        None => HandeyeCell::Simulated(scenario),
        Some(_) if scenario.is_some() => {
            return Err(BadArgument::new("--scenario", "is for the simulated cell (no --port)").into())
        }
        Some(port) => HandeyeCell::Hardware { port, camera },
    };
    if write && matches!(target, HandeyeCell::Simulated(_)) && config.camera.extrinsics.exists() {
        // The simulated camera's pose must not replace a real cell's registration.
        return Err(BadArgument::new(
            "--write",
            format!(
                "on the simulated cell it would replace {} with the simulated camera's pose: point \
                 camera.extrinsics at another file, or measure the real cell with --port",
                config.camera.extrinsics.display()
            ),
        )
        .into());
    }
    measure_and_print(config, write_to, target, measure, json)
}

/// Where `sorter handeye` measures.
enum HandeyeCell {
    /// The simulated cell of this scenario (the built-in demo without one).
    Simulated(Option<PathBuf>),
    /// The real arm on `port`, with `camera` (or the config's camera.source).
    Hardware { port: String, camera: Option<String> },
}

/// `sorter handeye`: measure the board's pose, print it (with the simulator's truth on the simulated cell), and
/// with `write` store it.
fn measure_and_print(
    config: &Config,
    write_to: Option<&Path>,
    target: HandeyeCell,
    measure: Measure,
    json: bool,
) -> Result<()> {
    let mut log = |line: &str| eprintln!("{line}");
    let (measured, truth) = match target {
        HandeyeCell::Simulated(path) => {
            let (scenario, name) = super::open::scenario(config, path.as_deref())?;
            eprintln!(
                "sorter: measuring the board on the simulated cell ({name}): simulated servos on a pseudo-terminal, \
                 rendered camera"
            );
            let m = simulated_cell::handeye(config, &scenario, measure, &STOP, &mut log)?;
            (m.handeye, Some(m.simulator))
        }
        HandeyeCell::Hardware { port, camera } => {
            let mut arm = connect(config, &port)?;
            let stored = config
                .camera
                .extrinsics
                .exists()
                .then(|| storage::load_extrinsics(&config.camera.extrinsics))
                .transpose()?;
            let mut operator = handeye::Terminal::default();
            let measured = match measure {
                Measure::Touch => handeye::touch_off(&mut arm, config, stored.as_ref(), &mut operator, &STOP)?,
                Measure::Marker { poses } => {
                    let (mut camera, calib) = open_camera(config, camera)?;
                    let setup = handeye::Setup { config, intrinsics: calib.intrinsics, stored, poses, stop: &STOP };
                    handeye::calibrate(&mut arm, camera.as_mut(), &setup, &mut operator)?
                }
            };
            (measured, None)
        }
    };
    let written = match write_to {
        Some(config_path) => handeye::write(config_path, config, &measured)?,
        None => Vec::new(),
    };
    if json {
        let mut v = serde_json::to_value(&measured)?;
        if let Some(t) = &truth {
            v["simulator"] = serde_json::to_value(t)?;
        }
        v["written"] = json!(written);
        return print_json(v);
    }
    let b = &measured.robot_from_board;
    println!("board pose (robot frame): translation ({}) mm", fmt3(&b.translation_mm));
    for row in &b.rotation {
        println!("  rotation row [{}]", fmt3(row));
    }
    if let Some(c) = measured.camera_in_robot_mm {
        println!("camera at ({}) mm in the robot frame", fmt3(&c));
    }
    let r = &measured.residuals_mm;
    let used = measured.poses.iter().filter(|p| p.residual_mm.is_some() && p.note.is_none()).count();
    match &measured.residuals_px {
        Some(px) => println!(
            "residuals over {used} of {} poses: mean {:.3} px / {:.3} mm, largest {:.3} px / {:.3} mm",
            measured.poses.len(),
            px.mean,
            r.mean,
            px.max,
            r.max
        ),
        None => println!("residuals over {used} corners: mean {:.2} mm, largest {:.2} mm", r.mean, r.max),
    }
    if let (Some(o), Some(mm), Some(deg)) =
        (measured.marker_offset_mm, measured.board_sigma_mm, measured.board_sigma_deg)
    {
        println!(
            "marker at ({}) mm in the hand; the board's pose is uncertain by {mm:.3} mm, {deg:.3} deg (one sigma)",
            fmt3(&o)
        );
    }
    println!("arm time {:.1} s (of {:.1} s)", measured.arm_time_s, measured.elapsed_s);
    if let Some(t) = &truth {
        println!(
            "simulator: the board is within {:.2} mm and {:.3} deg of its true pose (corners within {:.2} mm){}; {} monitor violation(s)",
            t.board_error_mm,
            t.board_error_deg,
            t.corner_error_mm,
            t.camera_error_mm.map_or(String::new(), |c| format!(", the camera within {c:.2} mm")),
            t.violations
        );
    }
    for p in written {
        println!("wrote {}", p.display());
    }
    Ok(())
}
