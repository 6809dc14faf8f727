//! `sorter detect`: the coloured objects in one photo, and the aids for tuning the colours' HSV ranges.

use super::args::DetectArgs;
use super::check_stop;
use super::open;
use super::output::{fmt3, print_json};
use anyhow::{Context, Result};
use serde_json::json;
use sorter::config::Config;
use sorter::files;
use sorter::vision::detect::{Detection, Detector};
use sorter::vision::white_balance::{Reference, WhiteBalance};
use sorter::vision::{annotate, color, photo, storage};
use std::path::{Path, PathBuf};

/// Detects the objects in `image` and prints them, with the drawings and HSV figures asked for.
pub fn run(config: &Config, a: DetectArgs) -> Result<()> {
    let DetectArgs { image, files: calibration, no_board, annotate, masks, hsv, json } = a;
    // Nothing written may overwrite the photo (the same check as dry-run's for its frames).
    let mask_files: Vec<PathBuf> = match &masks {
        Some(dir) => config.colors.iter().map(|c| dir.join(format!("mask_{}.png", c.name))).collect(),
        None => Vec::new(),
    };
    let outputs: Vec<&Path> =
        annotate.iter().map(PathBuf::as_path).chain(mask_files.iter().map(PathBuf::as_path)).collect();
    files::refuse_overwrite(&outputs, &[&image])?;
    let (localizer, reference) = open::localizer(config, calibration)?;
    let bgr = photo::load_color(&image)?;
    let detector = Detector::new(config, localizer, !no_board).with_reference(reference);
    let frame = detector.detect(&bgr).with_context(|| format!("detecting in {}", image.display()))?;
    check_stop()?;
    if let Some(out) = &annotate {
        storage::write_png(out, &annotate::annotate(&bgr, &frame, detector.colors())?)?;
    }
    if !mask_files.is_empty() {
        let masks = detector.masks(&bgr)?.masks;
        let size = opencv::prelude::MatTraitConst::size(&bgr)?;
        for (k, file) in mask_files.iter().enumerate() {
            storage::write_png(file, &color::full_mask(&masks, k, size.width, size.height)?)?;
        }
    }
    let spread = match hsv.as_deref() {
        Some(&[x, y, w, h]) => {
            let map = frame.white_balance.as_ref().and_then(|wb| wb.map());
            Some(color::hsv_spread(&bgr, opencv::core::Rect::new(x, y, w, h), map.as_ref())?)
        }
        _ => None,
    };
    if json {
        let mut doc = json!({
            "image": image,
            "detections": frame.detections.iter().map(Detection::json).collect::<Vec<_>>(),
            "rejected": frame.rejected.iter().map(|r| json!({"pixel": [r.pixel.x, r.pixel.y], "reason": r.reason})).collect::<Vec<_>>(),
            "white_balance": frame.white_balance,
        });
        if let Some(s) = &spread {
            doc["hsv"] = json!({"pixels": s.pixels, "h": s.h, "s": s.s, "v": s.v, "suggested": s.suggested_ranges()});
        }
        return print_json(doc);
    }
    for d in &frame.detections {
        let at = d.robot_mm.map_or(String::new(), |p| format!(" at ({}) mm", fmt3(&[p.x, p.y, p.z])));
        println!(
            "{} {} at pixel ({:.1}, {:.1}), radius {:.1} px{at}",
            d.color, d.kind, d.pixel.x, d.pixel.y, d.radius_px
        );
    }
    for r in &frame.rejected {
        eprintln!("  ignored at pixel ({:.0}, {:.0}): {}", r.pixel.x, r.pixel.y, r.reason);
    }
    if let Some(wb) = &frame.white_balance {
        print_white_balance(wb);
    }
    println!("{} object(s) in {}", frame.detections.len(), image.display());
    if let Some(s) = &spread {
        println!(
            "HSV over {} px: H {}..{} (median {}), S {}..{} ({}), V {}..{} ({}) [5th..95th percentile]",
            s.pixels, s.h[0], s.h[2], s.h[1], s.s[0], s.s[2], s.s[1], s.v[0], s.v[2], s.v[1]
        );
        println!("suggested: hsv = {:?}", s.suggested_ranges());
    }
    if let Some(out) = annotate {
        println!("wrote {}", out.display());
    }
    if let Some(dir) = &masks {
        println!("wrote the masks into {}", dir.display());
    }
    Ok(())
}

/// The white balance of a photo in words: the light against the registration's, and why colours may not be trusted.
pub fn print_white_balance(wb: &WhiteBalance) {
    let [r, g, b] = wb.gains_rgb;
    let against = match wb.reference {
        Reference::Stored => "the registration photo's",
        Reference::Neutral => "no reference: used as it is",
    };
    let applied = if wb.applied { "" } else { ", within the noise: not corrected" };
    println!(
        "light: exposure {:+.2} EV, gains R {r:.2} G {g:.2} B {b:.2} (against {against}{applied})",
        wb.exposure_ev
    );
    for w in &wb.warnings {
        eprintln!("warning: {w}");
    }
}
