//! Perception over a folder of recorded frames: each frame decoded, searched and (optionally) drawn, on every core.

use crate::vision::annotate::annotate;
use crate::vision::detect::{Detector, Frame};
use crate::vision::photo::load_color;
use anyhow::Result;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

/// What one recorded frame showed and what `then` made of it, or why it could not be used.
#[derive(Clone, Debug)]
pub struct FrameResult<T> {
    pub file: PathBuf,
    pub result: Result<(Frame, T), String>,
}

/// Detects the objects of every frame in `files`, in order, with one worker per core, and runs `then` on each
/// frame's findings in the same worker; with `annotate`, writes each frame with its detections drawn into that folder
/// under the frame's own name (a folder that holds frames is refused). `progress` is called once per frame as it
/// finishes (in any order); setting `stop` ends it between frames, with [`crate::Interrupted`].
pub fn perceive<T: Send + Clone>(
    files: &[PathBuf],
    detector: &Detector,
    annotate_dir: Option<&Path>,
    progress: &(dyn Fn(usize) + Sync),
    then: &(dyn Fn(&Frame) -> T + Sync),
    stop: &AtomicBool,
) -> Result<Vec<FrameResult<T>>> {
    if let Some(dir) = annotate_dir {
        let inputs: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
        crate::files::prepare_output_dir(dir, &inputs)?;
    }
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<FrameResult<T>>>> = Mutex::new(vec![None; files.len()]);
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get()).min(files.len().max(1));
    std::thread::scope(|s| -> Result<()> {
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                s.spawn(|| -> Result<()> {
                    loop {
                        if stop.load(Ordering::Relaxed) {
                            return Err(crate::Interrupted.into());
                        }
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some(file) = files.get(k) else { return Ok(()) };
                        let result = one(file, detector, annotate_dir, then)?;
                        results.lock().unwrap_or_else(|p| p.into_inner())[k] = Some(result);
                        progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                    }
                })
            })
            .collect();
        for h in handles {
            h.join().map_err(|_| anyhow::anyhow!("a perception worker panicked"))??;
        }
        Ok(())
    })?;
    Ok(results.into_inner().unwrap_or_else(|p| p.into_inner()).into_iter().flatten().collect())
}

/// One frame: a frame that cannot be read or searched is reported as such; failing to write its picture is an error.
fn one<T>(
    file: &Path,
    detector: &Detector,
    annotate_dir: Option<&Path>,
    then: &(dyn Fn(&Frame) -> T + Sync),
) -> Result<FrameResult<T>> {
    let found = load_color(file).map_err(anyhow::Error::from).and_then(|bgr| Ok((detector.detect(&bgr)?, bgr)));
    let (frame, bgr) = match found {
        Ok(found) => found,
        Err(e) => return Ok(FrameResult { file: file.to_path_buf(), result: Err(format!("{e:#}")) }),
    };
    if let (Some(dir), Some(name)) = (annotate_dir, file.file_name()) {
        let picture = annotate(&bgr, &frame, detector.colors())?;
        crate::vision::storage::write_png(&dir.join(name).with_extension("png"), &picture)?;
    }
    let made = then(&frame);
    Ok(FrameResult { file: file.to_path_buf(), result: Ok((frame, made)) })
}
