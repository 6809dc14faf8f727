//! The user's files: small text files (a config, a scenario, a calibration) read only within a size limit, so a
//! huge or endless file is refused before it is parsed; and outputs that would overwrite one of the command's own
//! inputs refused before anything is written.

use std::fmt;
use std::io::Read;
use std::path::{Path, PathBuf};

/// The largest config, scenario or calibration file read (1 MiB; the shipped ones are a few KiB).
pub const MAX_TEXT_BYTES: u64 = 1 << 20;

/// A file that cannot be used, named with the reason.
#[derive(Debug)]
pub enum FileError {
    /// Nothing at that path.
    Missing { path: PathBuf },
    /// Something that is not a regular file (a folder, a device).
    NotAFile { path: PathBuf },
    /// Larger than its kind of file may be.
    TooLarge { path: PathBuf, bytes: u64, max: u64 },
    /// The operating system refused to read it.
    Unreadable { path: PathBuf, source: std::io::Error },
    /// Text that is not UTF-8.
    NotText { path: PathBuf },
    /// Writing `output` would overwrite `input`, which the command reads.
    Overwrite { output: PathBuf, input: PathBuf },
    /// Writing into the folder `output` would put files among the inputs, which it holds (`input` is one).
    FolderOfInputs { output: PathBuf, input: PathBuf },
    /// An output folder that cannot be created or written to.
    NotWritable { path: PathBuf, reason: String },
    /// Something is already there, and the command never overwrites.
    Exists { path: PathBuf },
}

impl FileError {
    /// The path the error is about.
    pub fn path(&self) -> &Path {
        match self {
            FileError::Missing { path }
            | FileError::NotAFile { path }
            | FileError::TooLarge { path, .. }
            | FileError::Unreadable { path, .. }
            | FileError::NotText { path } => path,
            FileError::Overwrite { output, .. } | FileError::FolderOfInputs { output, .. } => output,
            FileError::NotWritable { path, .. } | FileError::Exists { path } => path,
        }
    }

    /// The reason, without the path (for messages that name the file themselves).
    pub fn reason(&self) -> String {
        match self {
            FileError::Missing { .. } => "no such file".into(),
            FileError::NotAFile { .. } => "is not a regular file".into(),
            FileError::TooLarge { bytes, max, .. } => {
                format!("is {}, more than the {} such a file may be: not the right file?", size(*bytes), size(*max))
            }
            FileError::Unreadable { source, .. } => format!("cannot read it: {source}"),
            FileError::NotText { .. } => "is not text (UTF-8)".into(),
            FileError::Overwrite { input, .. } => {
                format!("is {}, an input of this command: writing there would overwrite it", input.display())
            }
            FileError::NotWritable { reason, .. } => reason.clone(),
            FileError::Exists { .. } => "already exists: nothing was written (move it away, or choose another folder)".into(),
            FileError::FolderOfInputs { input, .. } => format!(
                "holds the inputs ({} among them): writing there would overwrite or mix with them; choose another folder",
                input.display()
            ),
        }
    }
}

/// A byte count for people: "200.0 MB", "1.0 MB", "512 bytes".
fn size(bytes: u64) -> String {
    if bytes >= 1_000_000 {
        format!("{:.1} MB", bytes as f64 / 1e6)
    } else if bytes >= 1000 {
        format!("{:.1} kB", bytes as f64 / 1e3)
    } else {
        format!("{bytes} bytes")
    }
}

impl fmt::Display for FileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path().display(), self.reason())
    }
}

impl std::error::Error for FileError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            FileError::Unreadable { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// The size of the regular file at `path` (following links), refused if it is missing, not a file, or above `max`
/// bytes.
pub fn check_size(path: &Path, max: u64) -> Result<u64, FileError> {
    let meta = std::fs::metadata(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => FileError::Missing { path: path.to_owned() },
        _ => FileError::Unreadable { path: path.to_owned(), source: e },
    })?;
    if !meta.is_file() {
        return Err(FileError::NotAFile { path: path.to_owned() });
    }
    if meta.len() > max {
        return Err(FileError::TooLarge { path: path.to_owned(), bytes: meta.len(), max });
    }
    Ok(meta.len())
}

/// The bytes of the file at `path`, refused as [`check_size`] refuses it; never more than `max` bytes are read,
/// even from a file that grows meanwhile.
pub fn read_bytes(path: &Path, max: u64) -> Result<Vec<u8>, FileError> {
    let len = check_size(path, max)?;
    let unreadable = |e| FileError::Unreadable { path: path.to_owned(), source: e };
    let file = std::fs::File::open(path).map_err(unreadable)?;
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(max + 1).read_to_end(&mut bytes).map_err(unreadable)?;
    if bytes.len() as u64 > max {
        return Err(FileError::TooLarge { path: path.to_owned(), bytes: bytes.len() as u64, max });
    }
    Ok(bytes)
}

/// The text of a small file (at most [`MAX_TEXT_BYTES`]): a config, a scenario.
pub fn read_text(path: &Path) -> Result<String, FileError> {
    String::from_utf8(read_bytes(path, MAX_TEXT_BYTES)?).map_err(|_| FileError::NotText { path: path.to_owned() })
}

/// Whether `a` and `b` are the same file on disk (through links, `..` or hard links alike); false if either is
/// missing.
fn same_file(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(a), Ok(b)) => (a.dev(), a.ino()) == (b.dev(), b.ino()),
        _ => false,
    }
}

/// Refuses outputs that would overwrite an input: any of `outputs` (files to be written) that is one of `inputs`.
pub fn refuse_overwrite(outputs: &[&Path], inputs: &[&Path]) -> Result<(), FileError> {
    for output in outputs {
        if let Some(input) = inputs.iter().find(|i| same_file(output, i)) {
            return Err(FileError::Overwrite { output: output.to_path_buf(), input: input.to_path_buf() });
        }
    }
    Ok(())
}

/// Makes sure `folder` can take a command's output before the command does anything: not a folder of `inputs`
/// (see [`refuse_folder_of_inputs`]), created if missing, and writable (a probe file is written and removed).
pub fn prepare_output_dir(folder: &Path, inputs: &[&Path]) -> Result<(), FileError> {
    refuse_folder_of_inputs(folder, inputs)?;
    let bad = |reason: String| FileError::NotWritable { path: folder.to_path_buf(), reason };
    std::fs::create_dir_all(folder).map_err(|e| bad(format!("cannot create the folder: {e}")))?;
    let probe = folder.join(format!(".sorter-write-check-{}", std::process::id()));
    std::fs::write(&probe, b"").map_err(|e| bad(format!("cannot write there: {e}")))?;
    std::fs::remove_file(&probe).map_err(|e| bad(format!("cannot remove {}: {e}", probe.display())))
}

/// Refuses a folder to write into that holds any of `inputs` or is one of them (outputs there would overwrite
/// them, or be taken for inputs the next time).
pub fn refuse_folder_of_inputs(folder: &Path, inputs: &[&Path]) -> Result<(), FileError> {
    let in_folder = |input: &Path| {
        input.is_dir() && same_file(folder, input)
            || match input.parent() {
                Some(p) if p.as_os_str().is_empty() => same_file(folder, Path::new(".")),
                Some(p) => same_file(folder, p),
                None => false,
            }
    };
    match inputs.iter().find(|i| in_folder(i)) {
        Some(input) => Err(FileError::FolderOfInputs { output: folder.to_path_buf(), input: input.to_path_buf() }),
        None => Ok(()),
    }
}
