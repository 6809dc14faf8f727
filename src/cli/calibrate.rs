//! `sorter calibrate`: the camera's intrinsics from photos of the checkerboard, with a coverage picture.

use super::args::{self, CalibrateArgs};
use super::output::{file_name, fmt3, print_json};
use super::{check_stop, STOP};
use anyhow::Result;
use serde_json::json;
use sorter::config::Config;
use sorter::files;
use sorter::progress::bar;
use sorter::vision::calibration::{self, Model};
use sorter::vision::photo;
use sorter::vision::storage::{self, CameraFile};
use std::path::{Path, PathBuf};

/// Calibrates from the photos in `--images` and writes the calibration and its coverage picture.
pub fn run(config: &Config, a: CalibrateArgs) -> Result<()> {
    let pattern = args::pattern(config, a.pattern.as_deref(), a.square_mm)?;
    let model = Model::from(a.model);
    let out = a.out.unwrap_or_else(|| config.camera.calibration.clone());
    let photos = photo::image_files(&a.images)?;
    let stem = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "camera".into());
    let coverage = out.with_file_name(format!("{stem}_coverage.png"));
    let inputs: Vec<&Path> = photos.iter().map(PathBuf::as_path).collect();
    files::refuse_overwrite(&[&out, &coverage], &inputs)?;
    let n = photos.len();
    let corners = bar("finding corners", n);
    let detection = calibration::detect(
        &photos,
        &pattern,
        |done, f| {
            corners.set_position(done as u64);
            corners.set_message(file_name(f));
        },
        &STOP,
    );
    corners.finish_and_clear();
    let detection = detection?;
    let (width, height) = (detection.width, detection.height);
    let cal = calibration::calibrate(detection, &pattern, model, &STOP)?;
    let file = CameraFile {
        intrinsics: cal.intrinsics,
        avg_reprojection_error: cal.rms_px,
        per_view_errors: cal.per_view.clone(),
    };
    // The picture first: if it cannot be written, the old calibration stays as it was.
    check_stop()?;
    storage::write_png(&coverage, &calibration::coverage_picture(&cal.views, width, height)?)?;
    storage::save_camera(&out, &file)?;
    let i = &cal.intrinsics;
    let (sector, classic) = calibration::detector_counts(&cal.views);
    if a.json {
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
