//! Perception: the checkerboard in photos, camera calibration, camera-to-board registration, and the calibration
//! files. (Colour masks, detection and localization come with the detection issue.)

pub mod board;
pub mod calibration;
pub mod registration;
pub mod storage;
