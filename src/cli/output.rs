//! How the commands print: numbers for people, matrix rows, JSON on stdout (progress bars: `sorter::progress`).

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

/// A file's name, for a bar's message.
pub fn file_name(path: &Path) -> String {
    path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default()
}
