//! A ray-casting renderer of the simulated cell and of hand-held calibration photos, producing 8-bit BGR frames.
//!
//! Every subsample's ray is the exact unprojection of its pixel position through the camera model
//! ([`crate::projection`]), so a rendered image is consistent with its intrinsics to floating-point precision: this
//! is what lets calibration and registration tests recover the camera they were rendered with. Scenes are in the
//! robot frame (mm, z up, table at z = 0). Shading is Lambert plus ambient under one light with a smooth spatial
//! gradient, soft contact shadows under objects, four rotated-grid subsamples per pixel and Gaussian sensor noise,
//! deterministic for a seed. The light's colour temperature, a fluorescent tint and the exposure can be changed
//! ([`Illuminant`]), in linear light, as a webcam with fixed settings sees a room's light change.
//!
//! Speed: [`CellRenderer`] unprojects the rays and renders the static scene (table, board, bins) once; a frame then
//! re-renders only the 16 x 16 tiles that the screen-space bounding boxes of moving things (objects with their
//! shadows, the arm's solids) touch, and adds noise, on two threads.

mod board_view;
mod cell_view;
mod geometry;
mod illuminant;
mod raster;
mod scene;

pub use board_view::{calibration_poses, BoardViewRenderer};
pub use cell_view::{default_cell_camera, CellRenderer, CellScene, DEFAULT_CAMERA_EYE_BOARD_MM};
pub use illuminant::Illuminant;
pub use raster::Image;
pub use scene::{ArmState, Bin, Board, Light, NamedColor, Object, Rgb, BASE_HALF_MM};

/// Standard deviation of the sensor noise, in 8-bit levels.
pub const NOISE_SIGMA: f32 = 2.0;
