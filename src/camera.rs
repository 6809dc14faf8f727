//! Frame sources: a V4L2 camera through OpenCV's videoio, a folder of recorded images, and (in `sim`) the simulated
//! cell's camera. The cell asks a source for a photo and knows nothing else about it.

pub mod settings;

use crate::vision::board::{image_files, load_color};
use crate::InputError;
use anyhow::{Context, Result};
use opencv::core::Mat;
use opencv::prelude::*;
use opencv::videoio;
use settings::CameraSettings;
use std::path::{Path, PathBuf};

/// Something that takes photos of the cell (8-bit BGR).
pub trait FrameSource {
    /// A new photo, taken now.
    fn grab(&mut self) -> Result<Mat>;
    /// What the source is, for messages.
    fn describe(&self) -> String;
    /// What was done to a live camera's automatic exposure and white balance (None: not a live camera).
    fn settings(&self) -> Option<&CameraSettings> {
        None
    }
}

/// Recorded photos, in name order, one per grab; past the last one there are no more.
pub struct Folder {
    files: Vec<PathBuf>,
    next: usize,
}

impl Folder {
    /// The images of a folder (an error if it has none).
    pub fn open(dir: &Path) -> Result<Folder> {
        Ok(Folder { files: image_files(dir)?, next: 0 })
    }
}

impl FrameSource for Folder {
    fn grab(&mut self) -> Result<Mat> {
        let file = self
            .files
            .get(self.next)
            .ok_or_else(|| InputError(format!("no more recorded frames ({} used)", self.files.len())))?;
        self.next += 1;
        load_color(file)
    }

    fn describe(&self) -> String {
        let dir = self.files.first().and_then(|f| f.parent()).unwrap_or(Path::new("."));
        format!("{} recorded frames in {}", self.files.len(), dir.display())
    }
}

/// A live camera (V4L2 by index or device path) at a requested resolution.
pub struct Device {
    capture: videoio::VideoCapture,
    name: String,
    settings: CameraSettings,
}

impl Device {
    /// Opens `source` ("0", "/dev/video2") at `width` x `height`; a camera that cannot deliver that size is refused.
    /// Then its auto exposure and white balance settle for [`settings::AUTO_SETTLE_S`] and are turned off at the
    /// values they settled on (as far as the camera accepts), and photos are thrown away until it is steady.
    pub fn open(source: &str, width: u32, height: u32) -> Result<Device> {
        let mut capture = match source.parse::<i32>() {
            Ok(index) => videoio::VideoCapture::new(index, videoio::CAP_V4L2),
            Err(_) => videoio::VideoCapture::from_file(source, videoio::CAP_V4L2),
        }
        .with_context(|| format!("opening camera {source}"))?;
        if !capture.is_opened()? {
            return Err(InputError(format!(
                "camera {source}: cannot open it (is it plugged in? try `v4l2-ctl --list-devices`)"
            ))
            .into());
        }
        capture.set(videoio::CAP_PROP_FRAME_WIDTH, f64::from(width))?;
        capture.set(videoio::CAP_PROP_FRAME_HEIGHT, f64::from(height))?;
        // Only the newest frame: a queued old one would show the board as it was before the last pick.
        capture.set(videoio::CAP_PROP_BUFFERSIZE, 1.0)?;
        let (w, h) = (capture.get(videoio::CAP_PROP_FRAME_WIDTH)?, capture.get(videoio::CAP_PROP_FRAME_HEIGHT)?);
        if (w as u32, h as u32) != (width, height) {
            return Err(InputError(format!(
                "camera {source} delivers {w}x{h}, not the configured {width}x{height} (camera.width, camera.height)"
            ))
            .into());
        }
        let settings = settle(&mut capture).with_context(|| format!("camera {source}: settling"))?;
        Ok(Device { capture, name: source.to_string(), settings })
    }
}

/// Leaves a fresh camera on auto for [`settings::AUTO_SETTLE_S`] (its photos thrown away), turns auto exposure and
/// white balance off at what they settled on, and throws photos away until they are steady.
fn settle(capture: &mut videoio::VideoCapture) -> Result<CameraSettings> {
    let mut frame = Mat::default();
    let start = std::time::Instant::now();
    while start.elapsed().as_secs_f64() < settings::AUTO_SETTLE_S {
        capture.read(&mut frame)?;
    }
    let (controls, exposure_locked, white_balance_locked) = settings::lock(capture);
    let mut means = Vec::new();
    while !settings::steady(&means) && means.len() < settings::MAX_STEADY_FRAMES {
        if capture.read(&mut frame)? && !frame.empty() {
            let m = opencv::core::mean(&frame, &opencv::core::no_array())?;
            means.push((m[0] + m[1] + m[2]) / 3.0);
        } else {
            means.push(f64::NAN);
        }
    }
    Ok(CameraSettings {
        settle_s: settings::AUTO_SETTLE_S,
        controls,
        exposure_locked,
        white_balance_locked,
        discarded_frames: means.len(),
        steady: settings::steady(&means),
    })
}

impl FrameSource for Device {
    fn grab(&mut self) -> Result<Mat> {
        // Drop what the driver buffered while the arm moved; the photo must be of the board as it is now.
        self.capture.grab()?;
        let mut frame = Mat::default();
        if !self.capture.read(&mut frame)? || frame.empty() {
            anyhow::bail!("camera {}: no frame", self.name);
        }
        Ok(frame)
    }

    fn describe(&self) -> String {
        format!("camera {}", self.name)
    }

    fn settings(&self) -> Option<&CameraSettings> {
        Some(&self.settings)
    }
}

/// The source a `--camera` argument names: a folder of images, or a camera.
pub fn open(source: &str, width: u32, height: u32) -> Result<Box<dyn FrameSource + Send>> {
    let path = Path::new(source);
    if path.is_dir() {
        return Ok(Box::new(Folder::open(path)?));
    }
    Ok(Box::new(Device::open(source, width, height)?))
}
