//! Progress bars for the long jobs (corner finding, dry-runs, the hand-eye poses): the count, the item in hand and
//! the time left, on stderr, drawn only when stderr is a terminal (so logs and pipes get none of it).

use indicatif::{ProgressBar, ProgressStyle};

/// A bar for `n` steps, named `label`; the message slot shows the item in hand.
pub fn bar(label: &str, n: usize) -> ProgressBar {
    let style = ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg:30!} {elapsed} elapsed, ETA {eta}")
        .map_or_else(|_| ProgressStyle::default_bar(), |s| s.progress_chars("#>."));
    let bar = ProgressBar::new(n as u64).with_style(style);
    bar.set_prefix(label.to_owned());
    bar
}
