//! How the commands print: numbers for people, matrix rows, JSON on stdout, a progress bar on stderr.

use anyhow::{Context, Result};
use std::path::Path;

/// A number for people: three decimals, and no "-0.000" for rounding noise.
pub fn num(x: f64) -> String {
    let s = format!("{x:.3}");
    if s == "-0.000" {
        "0.000".into()
    } else {
        s
    }
}

/// A vector as "x, y, z" (any length), each number as [`num`] writes it.
pub fn fmt3(v: &[f64]) -> String {
    v.iter().map(|&x| num(x)).collect::<Vec<_>>().join(", ")
}

/// One matrix row, in aligned columns.
pub fn fmt_row(r: &[f64]) -> String {
    r.iter().map(|&x| format!("{:>9}", num(x))).collect::<Vec<_>>().join(" ")
}

/// One pretty-printed JSON document on stdout.
pub fn print_json(value: serde_json::Value) -> Result<()> {
    use std::io::Write;
    let text = serde_json::to_string_pretty(&value).context("writing JSON")?;
    match writeln!(std::io::stdout().lock(), "{text}") {
        // A reader that stopped reading (`| head`) is not a failure of ours.
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r.context("writing JSON to stdout"),
    }
}

/// A one-line progress bar on stderr, when stderr is a terminal.
pub fn progress(label: &str, i: usize, n: usize, item: &Path) {
    use std::io::{IsTerminal, Write};
    let mut err = std::io::stderr();
    if !err.is_terminal() {
        return;
    }
    let width = 30;
    let done = (i + 1) * width / n.max(1);
    let name = item.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
    let _ = write!(err, "\r{label} [{}{}] {}/{n} {name:<30}", "#".repeat(done), ".".repeat(width - done), i + 1);
    if i + 1 == n {
        let _ = writeln!(err);
    }
    let _ = err.flush();
}
