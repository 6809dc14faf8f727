//! Perception: the checkerboard in photos, camera calibration, camera-to-board registration, and the calibration
//! files; colour masks, object detection and localization in the robot frame; the board as the white reference.

pub mod annotate;
pub mod board;
pub mod calibration;
pub mod color;
pub mod detect;
pub mod learn;
pub mod localize;
pub mod origin;
pub mod registration;
pub mod storage;
pub mod white_balance;
