//! Perception: photos on disk, the checkerboard in photos, camera calibration, camera-to-board registration, and
//! the calibration files; colour masks, object detection and localization in the robot frame; the board as the
//! white reference.

pub mod annotate;
pub mod board;
pub mod calibration;
pub mod color;
pub mod detect;
pub mod learn;
pub mod localize;
pub mod origin;
pub mod photo;
pub mod registration;
pub mod storage;
pub mod white_balance;

use std::fmt;

/// What perception returns: its value, or why it could not.
pub type Result<T, E = VisionError> = std::result::Result<T, E>;

/// Why a photo, or a set of them, could not be used for calibration, registration or detection. All but `OpenCv`
/// are about the input (the photo, the board, the calibration it is used with); `OpenCv` is a failure of OpenCV
/// itself on an input it accepted.
#[derive(Debug)]
pub enum VisionError {
    /// A photo file that cannot be read.
    Photo(photo::PhotoError),
    /// An image that is not 8-bit, three-channel colour.
    NotColour,
    /// A photo of another size than the calibration's.
    SizeMismatch { photo: (u32, u32), calibration: (u32, u32) },
    /// The calibrated, registered camera does not see the board's area in this photo.
    BoardOutOfView,
    /// The checkerboard was not found in the photo.
    NoBoard { pattern: String },
    /// The checkerboard was found in none of the photos; `other` is a common size that was found, and in how many.
    NoBoardInAny { pattern: String, photos: usize, other: Option<(String, usize)> },
    /// Too few photos showed the board well enough to calibrate from.
    TooFewViews { used: usize, needed: usize, rejected: Vec<String> },
    /// Every pose the board's corners allow puts the camera somewhere it cannot be.
    PoseRefused { reasons: Vec<String> },
    /// The board's origin corner cannot be told from this photo (why, and what was seen).
    NoOrigin(String),
    /// A symmetric board's two candidate origins put the camera about as near `camera.position_hint_mm`: the hint
    /// cannot choose between them.
    AmbiguousOrigin { pattern: String, cameras_mm: [[f64; 3]; 2], distances_mm: [f64; 2], margin_mm: f64 },
    /// The registered camera is far from where the config says it roughly is.
    FarFromHint { distance_mm: f64, camera_mm: [f64; 3], limit_mm: f64 },
    /// A pixel the lens model cannot turn into a ray.
    Lens { pixel: (f64, f64), reason: String },
    /// A region of pixels that is not inside the photo.
    Region { rect: (i32, i32, i32, i32), photo: (i32, i32) },
    /// Stopped on request (Ctrl-C) before it was done; nothing was kept.
    Interrupted,
    /// OpenCV failed.
    OpenCv(opencv::Error),
}

impl fmt::Display for VisionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            VisionError::Photo(e) => write!(f, "{e}"),
            VisionError::NotColour => f.write_str("the photo is not an 8-bit colour image"),
            VisionError::SizeMismatch { photo: (w, h), calibration: (cw, ch) } => write!(
                f,
                "the photo is {w}x{h} px but the calibration is for {cw}x{ch} px: calibrate this camera at this \
                 resolution"
            ),
            VisionError::BoardOutOfView => f.write_str("the board is not in the photo (check the registration)"),
            VisionError::NoBoard { pattern } => write!(f, "no {pattern} board found in the photo"),
            VisionError::NoBoardInAny { pattern, photos, other } => {
                write!(f, "no {pattern} board found in any of the {photos} photos")?;
                if let Some((other, n)) = other {
                    write!(f, "; {other} found in {n} of {photos} photos (--pattern {other})")?;
                }
                Ok(())
            }
            VisionError::TooFewViews { used, needed, rejected } => write!(
                f,
                "only {used} usable view(s) (need at least {needed}); rejected: {}",
                if rejected.is_empty() { "none".into() } else { rejected.join("; ") }
            ),
            VisionError::PoseRefused { reasons } => {
                write!(f, "the board's pose puts the {}: refusing it", reasons.join(" or "))
            }
            VisionError::NoOrigin(why) => f.write_str(why),
            VisionError::AmbiguousOrigin { pattern, cameras_mm: [a, b], distances_mm: [da, db], margin_mm } => {
                write!(
                    f,
                    "the {pattern} board looks the same turned about its centre, and camera.position_hint_mm cannot \
                     choose its origin: its readings put the camera at ({:.0}, {:.0}, {:.0}) and ({:.0}, {:.0}, \
                     {:.0}) mm, {da:.0} and {db:.0} mm from the hint (one must be nearer by {margin_mm:.0} mm). Set \
                     the hint nearer where the camera is (with the camera off the board's centre line), or use a \
                     board with one count odd and the other even, whose squares give its origin",
                    a[0], a[1], a[2], b[0], b[1], b[2]
                )
            }
            VisionError::FarFromHint { distance_mm, camera_mm: [x, y, z], limit_mm } => write!(
                f,
                "the board puts the camera at ({x:.0}, {y:.0}, {z:.0}) mm, {distance_mm:.0} mm from \
                 camera.position_hint_mm (more than {limit_mm:.0} mm): the calibration, the board's pose in the \
                 config or the hint is wrong; nothing written"
            ),
            VisionError::Lens { pixel: (x, y), reason } => write!(f, "corner at ({x:.1}, {y:.1}) px: {reason}"),
            VisionError::Region { rect: (x, y, w, h), photo: (pw, ph) } => {
                write!(f, "region {w}x{h} at ({x}, {y}) is not inside the {pw}x{ph} photo")
            }
            VisionError::Interrupted => fmt::Display::fmt(&crate::Interrupted, f),
            VisionError::OpenCv(e) => write!(f, "OpenCV: {e}"),
        }
    }
}

impl std::error::Error for VisionError {}

impl From<opencv::Error> for VisionError {
    fn from(e: opencv::Error) -> Self {
        VisionError::OpenCv(e)
    }
}

impl From<photo::PhotoError> for VisionError {
    fn from(e: photo::PhotoError) -> Self {
        VisionError::Photo(e)
    }
}
