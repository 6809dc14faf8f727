//! A new cell's folder, ready to edit (`sorter init`): the commented default config, a `calib/` folder with a note
//! on what goes there, and the demo scenario. Never overwrites, and leaves nothing half-written.

use crate::config::BUILT_IN;
use crate::files::FileError;
use std::io::Write;
use std::path::{Path, PathBuf};

/// What goes into `calib/` and how it is made, written there as README.md.
pub const CALIB_README: &str = include_str!("../calib/README.md");

/// The demo scenario, as the simulated cell runs it without `--scenario`.
const DEMO: &str = include_str!("../scenarios/demo.toml");

/// The files of a new cell folder: path inside it, and contents.
pub const FILES: [(&str, &str); 3] =
    [("config/sorter.toml", BUILT_IN), ("calib/README.md", CALIB_README), ("scenarios/demo.toml", DEMO)];

/// Writes [`FILES`] into `dir` (made if missing) and returns their paths. Refused, with nothing written, if any of
/// them is already there; a failure halfway removes what was written (and the folders it made).
pub fn init(dir: &Path) -> Result<Vec<PathBuf>, FileError> {
    let targets: Vec<PathBuf> = FILES.iter().map(|(rel, _)| dir.join(rel)).collect();
    if let Some(there) = targets.iter().find(|p| p.symlink_metadata().is_ok()) {
        return Err(FileError::Exists { path: there.clone() });
    }
    let mut made = Vec::new();
    let mut written = Vec::new();
    let result = (|| {
        for (target, (_, text)) in targets.iter().zip(FILES) {
            let folder = target.parent().unwrap_or(dir);
            let missing: Vec<&Path> =
                folder.ancestors().take_while(|a| !a.as_os_str().is_empty() && !a.exists()).collect();
            std::fs::create_dir_all(folder).map_err(|e| not_writable(folder, &e))?;
            made.extend(missing.into_iter().map(Path::to_owned));
            write_new(target, text.as_bytes())?;
            written.push(target.clone());
        }
        Ok(())
    })();
    if let Err(e) = result {
        for file in &written {
            let _ = std::fs::remove_file(file);
        }
        // Innermost first: each folder made here is empty once its files are gone.
        made.sort_by_key(|p| std::cmp::Reverse(p.components().count()));
        for folder in &made {
            let _ = std::fs::remove_dir(folder);
        }
        return Err(e);
    }
    Ok(targets)
}

/// Writes `bytes` to the new file `path`, never over something that appeared there meanwhile; a failed write
/// leaves no file.
fn write_new(path: &Path, bytes: &[u8]) -> Result<(), FileError> {
    let mut f = std::fs::File::create_new(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::AlreadyExists => FileError::Exists { path: path.to_owned() },
        _ => not_writable(path, &e),
    })?;
    f.write_all(bytes).and_then(|()| f.sync_all()).map_err(|e| {
        let _ = std::fs::remove_file(path);
        not_writable(path, &e)
    })
}

fn not_writable(path: &Path, e: &std::io::Error) -> FileError {
    FileError::NotWritable { path: path.to_owned(), reason: format!("cannot write it: {e}") }
}
