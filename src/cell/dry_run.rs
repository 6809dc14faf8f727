//! The planning half of `dry-run`: for one recorded frame's detections, the passes the cell makes with
//! `cell.order = "color"` (colour by colour in the config's order, nearest first from where the hand is), each pick
//! planned in full from where the previous one left the arm, exactly as the running cell plans them. Moves nothing.
//! (The default order, least travel over the whole board, is not planned here yet.)

use super::plan::{nearest, Obstacle, Planner};
use crate::config::Config;
use crate::vision::detect::{Detection, Detector};
use nalgebra::Point3;
use serde::Serialize;

/// One pick as planned.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlannedPick {
    /// Index into the frame's detections.
    pub detection: usize,
    pub bin: String,
    /// The plan...
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plan: Option<PickSummary>,
    /// ...or why there is none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skipped: Option<String>,
}

/// What a pick plan amounts to.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PickSummary {
    pub pitch_deg: f64,
    /// IK solutions: above the object, at the grasp, over the bin (q1..q4, degrees).
    pub above_deg: [f64; 4],
    pub grasp_deg: [f64; 4],
    pub over_bin_deg: [f64; 4],
    /// Durations of the approach, descent, lift and carry (s).
    pub durations_s: [f64; 4],
}

/// One colour's pass over a frame.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlannedPass {
    pub color: String,
    pub picks: Vec<PlannedPick>,
}

/// The passes the cell would make on a frame showing `detections`, starting from the park pose.
pub fn plan_passes(
    planner: &Planner,
    detector: &Detector,
    config: &Config,
    detections: &[Detection],
) -> Vec<PlannedPass> {
    let mut here = planner.park();
    let mut passes = Vec::new();
    for color in config.colors.iter().map(|c| &c.name) {
        let mut todo: Vec<usize> = (0..detections.len())
            .filter(|&i| &detections[i].color == color && detections[i].robot_mm.is_some())
            .collect();
        if todo.is_empty() {
            continue;
        }
        let mut picks = Vec::new();
        let mut taken: Vec<usize> = Vec::new();
        while !todo.is_empty() {
            let hand = planner.grasp_point(&here);
            let places: Vec<(usize, Point3<f64>)> =
                todo.iter().filter_map(|&i| detections[i].robot_mm.map(|p| (i, p))).collect();
            let Some(k) = nearest(&hand, &places) else { break };
            let i = todo.swap_remove(k);
            let d = &detections[i];
            let grasp = d.robot_mm.unwrap_or_else(Point3::origin);
            let Some(bin) = config.bin_of(&d.color) else { continue };
            let width = detector.width_across_mm(d, &Planner::closing_direction(&grasp));
            let neighbours: Vec<Obstacle> = detections
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i && !taken.contains(j))
                .filter_map(|(_, o)| o.robot_mm.map(|p| planner.obstacle(o.kind, p)))
                .collect();
            let plan =
                planner.plan_object(here, &d.color, d.kind, grasp, width, &neighbours).map_err(|s| s.to_string());
            let plan = plan.map(|p| {
                here = p.over_bin;
                taken.push(i);
                PickSummary {
                    pitch_deg: p.pitch_deg,
                    above_deg: p.above.to_deg(),
                    grasp_deg: p.grasp.to_deg(),
                    over_bin_deg: p.over_bin.to_deg(),
                    durations_s: p.durations_s(),
                }
            });
            let (plan, skipped) = match plan {
                Ok(p) => (Some(p), None),
                Err(why) => (None, Some(why)),
            };
            picks.push(PlannedPick { detection: i, bin: bin.to_string(), plan, skipped });
        }
        passes.push(PlannedPass { color: color.clone(), picks });
        // The cell parks to photograph between passes.
        here = planner.park();
    }
    passes
}
