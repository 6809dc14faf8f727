//! `sorter init DIR`: a new cell folder ready to edit, and what to do next.

use super::args::InitArgs;
use anyhow::Result;
use sorter::cell_folder;

/// Writes the cell folder and prints its files and the next steps.
pub fn run(a: &InitArgs) -> Result<()> {
    let written = cell_folder::init(&a.dir)?;
    for path in &written {
        println!("wrote {}", path.display());
    }
    let dir = a.dir.display();
    println!(
        "next, in {dir}: edit config/sorter.toml (servo ids and baud, camera, board, colours, bins), then \
         `sorter doctor --port /dev/ttyUSB0` checks the arm, the camera and calib/; `sorter run` (no --port) runs \
         the simulated cell with this config"
    );
    Ok(())
}
