//! `sorter record-writer DIR` (hidden): the recording's writer process, started by `sorter run --record`. It leaves
//! the sorter's session first, so that the kernel charges its CPU time to a session of its own, not to the control
//! loop's, and runs at idle priority; Ctrl-C at the terminal then reaches only the sorter, which finishes the
//! recording by closing the pipe.

use crate::cli::args::RecordWriterArgs;
use anyhow::Result;

pub fn run(a: &RecordWriterArgs) -> Result<()> {
    if let Err(e) = nix::unistd::setsid() {
        eprintln!("warning: the recording's writer stays in the sorter's session ({e}): it shares its CPU time");
    }
    // At idle priority in its own session: its session still has an ordinary share of a busy machine's CPU (so it
    // keeps up), but a thread of the cell that wakes on its core takes the core at once.
    if let Err(e) = sorter::priority::idle() {
        eprintln!("warning: the recording's writer runs at ordinary priority ({e})");
    }
    sorter::cell::record_writer::serve(&a.dir, &mut std::io::stdin().lock(), &mut std::io::stdout().lock())
}
