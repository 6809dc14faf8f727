//! Measuring where the board is with the arm itself: hand-eye calibration (the camera's pose in the robot frame
//! from photos of a marker the arm holds, then the board's pose through the camera's registration) and touch-off
//! (the fingertips guided to the board's corners).

pub mod solve;
