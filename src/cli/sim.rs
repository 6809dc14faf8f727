//! `sorter sim`: the simulated cell's camera, as photos on disk with their ground truth.

use super::args::{RenderArgs, Sim};
use super::STOP;
use anyhow::Result;
use sorter::config::Config;
use sorter::sim::photos::{self, PhotoRequest};
use sorter::sim::scenario::Scenario;

/// Runs one `sim` subcommand.
pub fn run(config: &Config, command: Sim) -> Result<()> {
    match command {
        Sim::Render(a) => render(config, a),
    }
}

/// Renders the scenario's frames (and calibration photos) with truth.json into `--out`.
fn render(
    config: &Config,
    RenderArgs { scenario, out, frames, fps, calibration_views, lens, seed }: RenderArgs,
) -> Result<()> {
    let scenario = match scenario {
        Some(path) => Scenario::load(&path, config)?,
        None => Scenario::default(),
    };
    let req = PhotoRequest {
        frames: frames as usize,
        fps,
        calibration_views: calibration_views as usize,
        lens: lens.into(),
        seed,
    };
    let truth = photos::render_photos(config, &scenario, &out, &req, &STOP)?;
    let n = |k: &str| truth[k].as_array().map_or(0, Vec::len);
    println!(
        "wrote {} frame(s) and {} calibration photo(s) with truth.json to {}",
        n("frames"),
        n("calibration_views"),
        out.display()
    );
    Ok(())
}
