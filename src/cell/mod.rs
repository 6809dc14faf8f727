//! The sorting cell: planning picks, the sorting loop and its report, the camera feed beside the motion, following
//! moving objects, what the cell tells an observer, a recording of it and its live view, the per-frame perception
//! and planning of `dry-run`, the pick order, whether the arm is in the camera's way, and the cell's tuning constants.

pub mod dry_run;
pub mod feed;
mod follow;
pub mod live_view;
pub mod observe;
pub mod order;
pub mod perception;
pub mod plan;
pub mod record;
pub mod record_writer;
pub mod report;
pub mod run;
pub mod startup;
pub mod track;
pub mod tuning;
pub mod view;
