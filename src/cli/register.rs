//! `sorter register`: the camera's pose from one photo of the board on the table, and the board's light in it (the
//! white reference later photos are brought back to).

use super::args::{self, RegisterArgs};
use super::check_stop;
use super::output::{fmt3, print_json};
use anyhow::{Context, Result};
use opencv::core::Mat;
use opencv::imgproc;
use serde_json::json;
use sorter::config::Config;
use sorter::files;
use sorter::kinematics::rows;
use sorter::vision::annotate;
use sorter::vision::registration::{OriginFrom, Registration};
use sorter::vision::storage::{self, ExtrinsicsFile};
use sorter::vision::white_balance::{board_light_of, reference_warnings};
use sorter::vision::{photo, registration};

/// Registers the camera from `image` and writes the registration, and with `--annotate` the photo with the board's
/// frame drawn on it (first: if it cannot be written, the old registration stays as it was).
pub fn run(config: &Config, RegisterArgs { image, calib, out, annotate, json }: RegisterArgs) -> Result<()> {
    let calib = calib.unwrap_or_else(|| config.camera.calibration.clone());
    let out = out.unwrap_or_else(|| config.camera.extrinsics.clone());
    files::refuse_overwrite(&[&out], &[&image, &calib])?;
    if let Some(picture) = &annotate {
        files::refuse_overwrite(&[picture], &[&image])?;
    }
    let camera = storage::load_camera(&calib)?;
    // In colour: the board's light is measured in it too.
    let bgr = photo::load_color(&image)?;
    let mut gray = Mat::default();
    imgproc::cvt_color(&bgr, &mut gray, imgproc::COLOR_BGR2GRAY, 0)?;
    let pattern = args::pattern(config, None, None)?;
    let hint = nalgebra::Point3::from(config.camera.position_hint_mm);
    let reg = registration::register(&gray, &camera.intrinsics, &pattern, &config.robot_from_board(), &hint)
        .with_context(|| format!("registering {}", image.display()))?;
    check_stop()?;
    if let Some(picture) = &annotate {
        storage::write_png(picture, &annotate::registration(&bgr, &reg, &camera.intrinsics, &pattern)?)?;
    }
    let board_light = board_light_of(&bgr, &camera.intrinsics, &reg.camera_from_board, &pattern)?;
    let warnings = board_light.as_ref().map(reference_warnings).unwrap_or_default();
    let reference = board_light.as_ref().map(|l| {
        json!({
            "white_rgb": l.median_rgb(true),
            "black_rgb": l.median_rgb(false),
            "squares": l.squares.len(),
            "warnings": warnings,
        })
    });
    let file = ExtrinsicsFile {
        camera_from_board: reg.camera_from_board,
        reprojection_error: reg.rms_px,
        board_light,
        robot_from_camera: None,
    };
    storage::save_extrinsics(&out, &file)?;
    let p = reg.camera_in_robot_mm;
    let warning = reg.hint_warning();
    if json {
        return print_json(json!({
            "camera_from_board": rows(&reg.camera_from_board.to_homogeneous()),
            "reprojection_error_px": reg.rms_px,
            "camera_position_robot_mm": [p.x, p.y, p.z],
            "detector": reg.detector.name(),
            "reordered": reg.reordered,
            "origin_from": reg.origin_from.name(),
            "contrast_grey": reg.contrast_grey,
            "hint_distance_mm": reg.hint_distance_mm,
            "white_reference": reference,
            "warning": warning,
            "annotated": annotate,
            "output": out,
        }));
    }
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    println!("camera at ({}) mm in the robot frame, reprojection error {:.3} px", fmt3(&[p.x, p.y, p.z]), reg.rms_px);
    println!("origin: {}", describe_origin(&reg, &pattern));
    match &file.board_light {
        Some(l) => {
            let (w, k) = (l.median_rgb(true), l.median_rgb(false));
            println!(
                "white reference: {} squares, white ({}) and black ({}) in linear light",
                l.squares.len(),
                fmt3(&w),
                fmt3(&k)
            );
        }
        None => eprintln!("warning: too little of the board is in view to store a white reference"),
    }
    if reg.reordered {
        println!(
            "note: the {} detector listed the corners in another order; they were put in the board's order",
            reg.detector.name()
        );
    }
    if let Some(w) = warning {
        eprintln!("warning: {w}");
    }
    if let Some(picture) = &annotate {
        println!("wrote {} (the board's origin, axes and corner numbers on the photo)", picture.display());
    }
    println!("wrote {}", out.display());
    Ok(())
}

/// How the origin was found, in a line.
fn describe_origin(reg: &Registration, pattern: &sorter::vision::board::Pattern) -> String {
    match reg.origin_from {
        OriginFrom::Squares => format!(
            "the inner corner diagonal to the black corner square, by the squares' colours{}",
            reg.contrast_grey.map_or(String::new(), |c| format!(" (told apart by {c:.0} grey levels)"))
        ),
        OriginFrom::Hint => format!(
            "the black corner that puts the camera nearest camera.position_hint_mm, {:.0} mm from it (a {pattern} \
             board looks the same turned about its centre)",
            reg.hint_distance_mm
        ),
    }
}
