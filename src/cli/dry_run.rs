//! `sorter dry-run`: the cell's perception and planning on recorded frames; moves nothing.

use super::args::{DryRunArgs, LocalizerArgs};
use super::output::{fmt3, print_json};
use super::{open, BadArgument, STOP};
use anyhow::Result;
use serde_json::json;
use sorter::cell::plan::Planner;
use sorter::cell::record::Replay;
use sorter::cell::{dry_run, perception};
use sorter::config::Config;
use sorter::progress::bar;
use sorter::vision::detect::{Detection, Detector, Frame};
use sorter::vision::photo;
use std::path::{Path, PathBuf};

/// Perceives and plans every frame in `--images` and prints each frame's picks or why they would be skipped; a
/// folder none of whose frames could be used is bad input.
/// A recording (`sorter run --record`) is replayed as it is: its photos, with its calibration and registration
/// unless the flags name others (its config is picked up by [`config_of`]).
pub fn run(config: &Config, DryRunArgs { images, annotate, files, json }: DryRunArgs) -> Result<()> {
    let (images, files) = match Replay::find(&images) {
        Some(r) => {
            eprintln!("sorter: replaying the recording in {}", images.display());
            let files =
                LocalizerArgs { calib: files.calib.or(r.calibration), extrinsics: files.extrinsics.or(r.extrinsics) };
            (r.photos, files)
        }
        None => (images, files),
    };
    let (localizer, reference) = open::localizer(config, files)?;
    let files = photo::image_files(&images)?;
    let detector = Detector::new(config, localizer, true).with_reference(reference);
    let planner = Planner::new(config);
    let n = files.len();
    let frames_done = bar("perceiving and planning", n);
    let show = |_done: usize| frames_done.inc(1);
    let plan = |frame: &Frame| dry_run::plan_passes(&planner, &detector, config, &frame.detections);
    let frames = perception::perceive(&files, &detector, annotate.as_deref(), &show, &plan, &STOP);
    frames_done.finish_and_clear();
    let frames = frames?;
    let unusable = || {
        let used = frames.iter().any(|f| f.result.is_ok());
        (!used).then(|| {
            BadArgument::new("--images", format!("{}: none of its {n} frame(s) could be used", images.display()))
        })
    };
    if json {
        let doc: Vec<_> = frames
            .iter()
            .map(|f| match &f.result {
                Ok((frame, passes)) => json!({
                    "file": f.file,
                    "detections": frame.detections.iter().map(Detection::json).collect::<Vec<_>>(),
                    "white_balance": frame.white_balance,
                    "passes": passes,
                }),
                Err(e) => json!({"file": f.file, "error": e}),
            })
            .collect();
        print_json(json!({ "frames": doc }))?;
        return unusable().map_or(Ok(()), |e| Err(e.into()));
    }
    for f in &frames {
        let name = f.file.file_name().map_or_else(|| f.file.display().to_string(), |n| n.to_string_lossy().into());
        let (frame, passes) = match &f.result {
            Ok(found) => found,
            Err(e) => {
                println!("{name}: not used: {e}");
                continue;
            }
        };
        println!("{name}: {} object(s)", frame.detections.len());
        let planned: std::collections::HashSet<usize> =
            passes.iter().flat_map(|p| p.picks.iter().map(|k| k.detection)).collect();
        for (_, d) in frame.detections.iter().enumerate().filter(|(i, _)| !planned.contains(i)) {
            println!("  {} {} at pixel ({:.0}, {:.0}): no robot-frame position", d.color, d.kind, d.pixel.x, d.pixel.y);
        }
        for pass in passes {
            for pick in &pass.picks {
                let d = &frame.detections[pick.detection];
                let p = d.robot_mm.map_or([f64::NAN; 3], |p| [p.x, p.y, p.z]);
                match (&pick.plan, &pick.skipped) {
                    (Some(s), _) => println!(
                        "  {} {} at ({}) mm -> bin {}: pitch {:.0}, grasp joints ({}) deg, {:.2} s of motion",
                        d.color,
                        d.kind,
                        fmt3(&p),
                        pick.bin,
                        s.pitch_deg,
                        fmt3(&s.grasp_deg),
                        s.durations_s.iter().sum::<f64>()
                    ),
                    (None, why) => println!(
                        "  {} {} at ({}) mm: skipped, {}",
                        d.color,
                        d.kind,
                        fmt3(&p),
                        why.as_deref().unwrap_or("")
                    ),
                }
            }
        }
    }
    if let Some(e) = unusable() {
        return Err(e.into());
    }
    if let Some(dir) = annotate {
        println!("wrote the annotated frames into {}", dir.display());
    }
    Ok(())
}

/// The config a recording in `images` was made with, if `images` is one and it kept its config.
pub fn recorded_config(images: &Path) -> Option<PathBuf> {
    Replay::find(images).and_then(|r| r.config)
}
