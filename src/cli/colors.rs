//! `sorter colors learn`: the colours' HSV ranges learned from photos of balls on the board, printed, checked on the
//! photos, drawn as masks and, with `--write`, put into the config.

use super::args::{Colors, LearnArgs};
use super::detect::print_white_balance;
use super::output::print_json;
use anyhow::{Context, Result};
use serde_json::json;
use sorter::config::Config;
use sorter::files;
use sorter::vision::learn::{self, Naming};
use sorter::vision::{color, photo, storage};
use std::path::{Path, PathBuf};

/// Runs a `sorter colors` command.
pub fn run(config: &Config, config_path: Option<&Path>, command: Colors) -> Result<()> {
    match command {
        Colors::Learn(a) => learn_colors(config, config_path, a),
    }
}

fn learn_colors(config: &Config, config_path: Option<&Path>, a: LearnArgs) -> Result<()> {
    let LearnArgs { photos, colors, by_position, files, masks, write, json } = a;
    let write_to = write.then(|| super::config_to_write(config_path)).transpose()?;
    let calib = files.calib.unwrap_or_else(|| config.camera.calibration.clone());
    let extrinsics = files.extrinsics.unwrap_or_else(|| config.camera.extrinsics.clone());
    let (localizer, reference) = storage::load_registration(config, &calib, &extrinsics)
        .context("colors learn needs the camera's calibration and registration (the board's place and its light)")?;
    if reference.is_none() {
        eprintln!("{}", storage::no_reference_note(&extrinsics));
    }
    let names = if colors.is_empty() { config.colors.iter().map(|c| c.name.clone()).collect() } else { colors };
    // The masks are named before anything is learned: none may overwrite a photo.
    let mask_file = |photo: &Path, color: &str| {
        let stem = photo.file_stem().map_or("photo".into(), |s| s.to_string_lossy().into_owned());
        masks.as_ref().map(|dir| dir.join(format!("{stem}_mask_{color}.png")))
    };
    let outputs: Vec<_> = photos.iter().flat_map(|p| names.iter().filter_map(|n| mask_file(p, n))).collect();
    let inputs: Vec<&Path> = photos.iter().map(PathBuf::as_path).collect();
    files::refuse_overwrite(&outputs.iter().map(PathBuf::as_path).collect::<Vec<_>>(), &inputs)?;
    let images = photos.iter().map(|p| photo::load_color(p)).collect::<Result<Vec<_>, _>>()?;
    let naming = if by_position { Naming::ByPosition } else { Naming::AnyOrder };
    let learned = learn::learn(config, localizer, reference.clone(), &images, &names, naming)?;
    let checks = learned.check(config, localizer, reference.clone(), &images)?;
    if masks.is_some() {
        let with_learned = Config { colors: learned.colors(config), ..config.clone() };
        let detector = sorter::vision::detect::Detector::new(&with_learned, Some(localizer), true)
            .with_reference(reference.clone());
        for (photo, bgr) in photos.iter().zip(&images) {
            let search = detector.masks(bgr)?;
            let size = opencv::prelude::MatTraitConst::size(bgr)?;
            for (k, c) in with_learned.colors.iter().enumerate().filter(|(_, c)| names.contains(&c.name)) {
                let mask = color::full_mask(&search.masks, k, size.width, size.height)?;
                if let Some(file) = mask_file(photo, &c.name) {
                    storage::write_png(&file, &mask)?;
                }
            }
        }
    }
    let written = if let Some(config_path) = write_to {
        let text = files::read_text(config_path)?;
        let ranges: Vec<(String, Vec<[i64; 6]>)> =
            learned.colors.iter().map(|c| (c.name.clone(), c.hsv.clone())).collect();
        let out = Config::with_color_ranges(&text, config_path, &ranges)?;
        storage::write_file_atomically(config_path, out.as_bytes())?;
        Some(config_path.to_owned())
    } else {
        None
    };
    if json {
        return print_json(json!({
            "colors": learned.colors.iter().map(|c| json!({
                "name": c.name, "hsv": c.hsv, "balls": c.blobs.len(), "hue_core": c.core_hue,
            })).collect::<Vec<_>>(),
            "balls": learned.blobs.iter().enumerate().map(|(k, b)| json!({
                "photo": photos[b.photo], "pixel": [b.pixel.x, b.pixel.y], "radius_px": b.radius_px,
                "board_mm": b.board_mm.map(|p| [p.x, p.y]), "hsv": b.hsv, "color": learned.color_of(k),
            })).collect::<Vec<_>>(),
            "white_balance": learned.white_balance,
            "check": checks.iter().map(|c| json!({
                "photo": photos[c.photo], "balls": c.balls, "found": c.found, "right": c.right, "false": c.other,
            })).collect::<Vec<_>>(),
            "written": written,
        }));
    }
    for (photo, wb) in photos.iter().zip(&learned.white_balance) {
        println!("{}:", photo.display());
        if let Some(wb) = wb {
            print_white_balance(wb);
        }
    }
    for c in &learned.colors {
        println!("{}: {} ball(s), hues {}..{}; hsv = {:?}", c.name, c.blobs.len(), c.core_hue[0], c.core_hue[1], c.hsv);
    }
    for c in &checks {
        println!(
            "check {}: {}/{} ball(s) detected with the learned ranges, {} with their colour, {} other detection(s)",
            photos[c.photo].display(),
            c.found,
            c.balls,
            c.right,
            c.other
        );
    }
    if let Some(dir) = &masks {
        println!("wrote the masks into {}", dir.display());
    }
    match written {
        Some(path) => println!("wrote the ranges into {} (comments and layout kept)", path.display()),
        None => match config_path {
            Some(path) => println!("(not written: --write puts them into {})", path.display()),
            None => println!("(not written: the built-in default config has no file; `sorter init DIR` writes one)"),
        },
    }
    Ok(())
}
