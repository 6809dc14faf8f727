//! Frame sources: a V4L2 camera through OpenCV's videoio, a folder of recorded images, and (in `sim`) the simulated
//! cell's camera. The cell asks a source for a photo and knows nothing else about it.

pub mod settings;

use crate::vision::photo::{image_files, load_color, PhotoError};
use anyhow::Result;
use opencv::core::Mat;
use opencv::prelude::*;
use opencv::videoio;
use settings::CameraSettings;
use std::fmt;
use std::path::{Path, PathBuf};

/// A frame source that cannot be used, or stopped delivering.
#[derive(Debug)]
pub enum CameraError {
    /// The camera cannot be opened.
    CannotOpen { source: String, reason: String },
    /// The camera cannot deliver the configured resolution.
    WrongSize { source: String, got: (f64, f64), want: (u32, u32) },
    /// The camera delivered no frame.
    NoFrame { source: String },
    /// A folder of recorded frames has none left.
    NoMoreFrames { used: usize },
    /// A recorded frame that cannot be read.
    Photo(PhotoError),
    /// OpenCV's capture failed.
    OpenCv { source: String, error: opencv::Error },
}

impl fmt::Display for CameraError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CameraError::CannotOpen { source, reason } => write!(f, "camera {source}: cannot open it ({reason})"),
            CameraError::WrongSize { source, got: (w, h), want: (cw, ch) } => write!(
                f,
                "camera {source} delivers {w}x{h}, not the configured {cw}x{ch} (camera.width, camera.height)"
            ),
            CameraError::NoFrame { source } => write!(f, "camera {source}: no frame"),
            CameraError::NoMoreFrames { used } => write!(f, "no more recorded frames ({used} used)"),
            CameraError::Photo(e) => write!(f, "{e}"),
            CameraError::OpenCv { source, error } => write!(f, "camera {source}: {error}"),
        }
    }
}

impl std::error::Error for CameraError {}

impl From<PhotoError> for CameraError {
    fn from(e: PhotoError) -> Self {
        CameraError::Photo(e)
    }
}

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
    pub fn open(dir: &Path) -> Result<Folder, CameraError> {
        Ok(Folder { files: image_files(dir)?, next: 0 })
    }
}

impl FrameSource for Folder {
    fn grab(&mut self) -> Result<Mat> {
        let file = self.files.get(self.next).ok_or(CameraError::NoMoreFrames { used: self.files.len() })?;
        self.next += 1;
        Ok(load_color(file).map_err(CameraError::Photo)?)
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
    pub fn open(source: &str, width: u32, height: u32) -> Result<Device, CameraError> {
        let cv = |error| CameraError::OpenCv { source: source.to_string(), error };
        let mut capture = match source.parse::<i32>() {
            Ok(index) => videoio::VideoCapture::new(index, videoio::CAP_V4L2),
            Err(_) => videoio::VideoCapture::from_file(source, videoio::CAP_V4L2),
        }
        .map_err(|e| CameraError::CannotOpen { source: source.to_string(), reason: e.message })?;
        if !capture.is_opened().map_err(cv)? {
            return Err(CameraError::CannotOpen {
                source: source.to_string(),
                reason: "is it plugged in? try `v4l2-ctl --list-devices`".into(),
            });
        }
        capture.set(videoio::CAP_PROP_FRAME_WIDTH, f64::from(width)).map_err(cv)?;
        capture.set(videoio::CAP_PROP_FRAME_HEIGHT, f64::from(height)).map_err(cv)?;
        // Only the newest frame: a queued old one would show the board as it was before the last pick.
        capture.set(videoio::CAP_PROP_BUFFERSIZE, 1.0).map_err(cv)?;
        let w = capture.get(videoio::CAP_PROP_FRAME_WIDTH).map_err(cv)?;
        let h = capture.get(videoio::CAP_PROP_FRAME_HEIGHT).map_err(cv)?;
        if (w as u32, h as u32) != (width, height) {
            return Err(CameraError::WrongSize { source: source.to_string(), got: (w, h), want: (width, height) });
        }
        let settings = settle(&mut capture).map_err(cv)?;
        Ok(Device { capture, name: source.to_string(), settings })
    }
}

/// Leaves a fresh camera on auto for [`settings::AUTO_SETTLE_S`] (its photos thrown away), turns auto exposure and
/// white balance off at what they settled on, and throws photos away until they are steady.
fn settle(capture: &mut videoio::VideoCapture) -> opencv::Result<CameraSettings> {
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
            return Err(CameraError::NoFrame { source: self.name.clone() }.into());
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
pub fn open(source: &str, width: u32, height: u32) -> Result<Box<dyn FrameSource + Send>, CameraError> {
    let path = Path::new(source);
    if path.is_dir() {
        return Ok(Box::new(Folder::open(path)?));
    }
    Ok(Box::new(Device::open(source, width, height)?))
}
