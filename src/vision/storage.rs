//! Calibration files in OpenCV FileStorage YAML (readable by OpenCV and the usual tools), written atomically: the
//! file is written beside its destination and renamed over it, so a crash never leaves half a calibration. Reading
//! refuses a file that is too large, malformed, or says what no camera can be, naming the key and the reason.

use super::localize::Localizer;
use super::photo;
use super::white_balance::{BoardLight, SquareLight};
use crate::files::{self, FileError};
use crate::projection::{Distortion, Intrinsics};
use anyhow::{Context, Result};
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{self, FileNodeTraitConst, FileStorage, FileStorageTrait, FileStorageTraitConst, Mat};
use opencv::prelude::*;
use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};

/// A camera calibration as stored in `camera.yml`.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraFile {
    pub intrinsics: Intrinsics,
    pub avg_reprojection_error: f64,
    /// Per-view RMS errors (px), with the photos' file names.
    pub per_view_errors: Vec<(String, f64)>,
}

/// A registration as stored in `extrinsics.yml`.
#[derive(Clone, Debug, PartialEq)]
pub struct ExtrinsicsFile {
    pub camera_from_board: Isometry3<f64>,
    pub reprojection_error: f64,
    /// The board's light in the registration photo: the white reference later photos are brought back to. None in
    /// files written before it was stored (photos are then used as they are).
    pub board_light: Option<BoardLight>,
    /// The camera's pose in the robot frame as hand-eye calibration measured it (`robot_from_camera`, optional; a
    /// new registration drops it, since the camera may have moved).
    pub robot_from_camera: Option<Isometry3<f64>>,
}

/// A 4x4 rigid transform as rows, for FileStorage.
fn rows4(m: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let h = m.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| h[(r, c)]))
}

fn mat_from_rows<const R: usize, const C: usize>(rows: [[f64; C]; R]) -> Result<Mat> {
    Ok(Mat::from_slice_2d(&rows)?)
}

fn mat_to_vec(m: &Mat) -> opencv::Result<Vec<f64>> {
    if m.empty() {
        return Ok(Vec::new());
    }
    let mut m64 = Mat::default();
    m.convert_to(&mut m64, core::CV_64F, 1.0, 0.0)?;
    let flat = m64.reshape(1, 1)?;
    Ok(flat.data_typed::<f64>()?.to_vec())
}

/// Writes a FileStorage YAML at `path` atomically; `fill` writes the keys. OpenCV composes the document in memory
/// (its own file writes ignore errors such as a full disk); it is then written beside `path`, synced, and renamed
/// over it, so a crash or a full disk never leaves half a calibration.
fn write_atomically(path: &Path, fill: impl FnOnce(&mut FileStorage) -> Result<()>) -> Result<()> {
    let mode = core::FileStorage_Mode::WRITE as i32 | core::FileStorage_Mode::MEMORY as i32;
    let mut fs = FileStorage::new_def(".yml", mode)?;
    fill(&mut fs)?;
    write_file_atomically(path, fs.release_and_get_string()?.as_bytes())
}

/// Writes `bytes` beside `path`, syncs and renames the file over it: readers see the old file or the whole new one.
pub fn write_file_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name =
        path.file_name().and_then(|n| n.to_str()).with_context(|| format!("{}: no file name", path.display()))?;
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes).and_then(|()| f.sync_all()).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
        // The rename itself is durable once the folder is synced.
        std::fs::File::open(dir).and_then(|d| d.sync_all()).with_context(|| format!("syncing {}", dir.display()))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Encodes an image as PNG and writes it atomically.
pub fn write_png(path: &Path, image: &Mat) -> Result<()> {
    let mut buf = core::Vector::<u8>::new();
    let encoded = opencv::imgcodecs::imencode(".png", image, &mut buf, &core::Vector::new())
        .with_context(|| format!("encoding {}", path.display()))?;
    anyhow::ensure!(encoded, "encoding {}: OpenCV could not encode the PNG", path.display());
    write_file_atomically(path, buf.as_slice())
}

/// A calibration file that cannot be used: the file, the key and the reason.
#[derive(Debug)]
pub enum StorageError {
    /// Missing, not a file, too large for a calibration, or unreadable.
    File(FileError),
    /// Not a FileStorage document OpenCV can parse.
    NotFileStorage { path: PathBuf, reason: String },
    /// A key the file must have.
    MissingKey { path: PathBuf, key: &'static str },
    /// A key whose value cannot be used.
    BadValue { path: PathBuf, key: &'static str, reason: String },
}

impl fmt::Display for StorageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StorageError::File(e) => write!(f, "{e}"),
            StorageError::NotFileStorage { path, reason } => {
                write!(f, "{}: not an OpenCV FileStorage file: {reason}", path.display())
            }
            StorageError::MissingKey { path, key } => write!(f, "{}: missing key `{key}`", path.display()),
            StorageError::BadValue { path, key, reason } => write!(f, "{}: `{key}` {reason}", path.display()),
        }
    }
}

impl std::error::Error for StorageError {}

impl StorageError {
    /// Whether the file is simply not there (as opposed to there and unusable).
    pub fn is_missing(&self) -> bool {
        matches!(self, StorageError::File(FileError::Missing { .. }))
    }
}

/// A calibration file opened for reading: checked for size before OpenCV parses it.
struct Reader<'a> {
    fs: FileStorage,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn open(path: &'a Path) -> Result<Self, StorageError> {
        files::check_size(path, files::MAX_TEXT_BYTES).map_err(StorageError::File)?;
        let not_fs = |reason: String| StorageError::NotFileStorage { path: path.to_owned(), reason };
        let name = path.to_str().ok_or_else(|| not_fs("its path is not UTF-8".into()))?;
        let fs = FileStorage::new_def(name, core::FileStorage_Mode::READ as i32).map_err(|e| not_fs(e.message))?;
        if !fs.is_opened().unwrap_or(false) {
            return Err(not_fs("OpenCV cannot open it".into()));
        }
        Ok(Reader { fs, path })
    }

    fn bad(&self, key: &'static str, reason: impl Into<String>) -> StorageError {
        StorageError::BadValue { path: self.path.to_owned(), key, reason: reason.into() }
    }

    /// OpenCV's failure reading `key`, in words.
    fn cv(&self, key: &'static str) -> impl Fn(opencv::Error) -> StorageError + '_ {
        move |e| self.bad(key, format!("cannot be read: {}", e.message))
    }

    /// The node of a key, if the file has it.
    fn node(&self, key: &'static str) -> Result<Option<core::FileNode>, StorageError> {
        let node = self.fs.get(key).map_err(self.cv(key))?;
        let absent = node.empty().map_err(self.cv(key))? || node.is_none().map_err(self.cv(key))?;
        Ok((!absent).then_some(node))
    }

    fn required(&self, key: &'static str) -> Result<core::FileNode, StorageError> {
        self.node(key)?.ok_or(StorageError::MissingKey { path: self.path.to_owned(), key })
    }

    /// A matrix's numbers, row by row, with its rows and columns; its declared size must match its data (OpenCV
    /// would assert).
    fn matrix(&self, key: &'static str) -> Result<(usize, usize, Vec<f64>), StorageError> {
        let node = self.required(key)?;
        let cv = self.cv(key);
        let int = |k: &str| -> Result<Option<i32>, StorageError> {
            let n = node.get(k).map_err(&cv)?;
            Ok(if n.empty().map_err(&cv)? || n.is_none().map_err(&cv)? { None } else { Some(n.to_i32().map_err(&cv)?) })
        };
        let (Some(rows), Some(cols)) = (int("rows")?, int("cols")?) else {
            return Err(self.bad(key, "is not a matrix (an !!opencv-matrix with rows, cols, dt and data)"));
        };
        let data = node.get("data").map_err(&cv)?.size().map_err(&cv)?;
        if rows < 0 || cols < 0 || (rows as usize) * (cols as usize) != data {
            return Err(self.bad(key, format!("says {rows} x {cols} but holds {data} numbers")));
        }
        let m = node.mat().map_err(&cv)?;
        Ok((rows as usize, cols as usize, mat_to_vec(&m).map_err(cv)?))
    }

    fn real(&self, key: &'static str) -> Result<f64, StorageError> {
        let v = self.required(key)?.real().map_err(self.cv(key))?;
        if !v.is_finite() {
            return Err(self.bad(key, format!("must be a finite number, got {v}")));
        }
        Ok(v)
    }

    /// A rigid 4x4 transform (mm): finite, a proper rotation, a bottom row of 0 0 0 1, a translation within
    /// [`MAX_CAMERA_DISTANCE_MM`].
    fn rigid(&self, key: &'static str) -> Result<Isometry3<f64>, StorageError> {
        let (rows, cols, v) = self.matrix(key)?;
        if (rows, cols) != (4, 4) {
            return Err(self.bad(key, format!("is {rows}x{cols}, not 4x4")));
        }
        if !v.iter().all(|x| x.is_finite()) {
            return Err(self.bad(key, "has numbers that are not finite"));
        }
        let m = Matrix4::from_row_slice(&v);
        if (m.row(3) - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0)).amax() > 1e-9 {
            let b = m.row(3);
            return Err(self.bad(key, format!("has bottom row {} {} {} {}, not 0 0 0 1", b[0], b[1], b[2], b[3])));
        }
        let rot = Matrix3::from_fn(|i, j| m[(i, j)]);
        if (rot.determinant() - 1.0).abs() > 1e-6 || (rot.transpose() * rot - Matrix3::identity()).amax() > 1e-6 {
            return Err(self.bad(key, "has a rotation that is not proper (orthonormal, determinant +1)"));
        }
        let t = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        if t.norm() > MAX_CAMERA_DISTANCE_MM {
            return Err(self.bad(
                key,
                format!("puts its two frames {:.0} mm apart (at most {MAX_CAMERA_DISTANCE_MM} mm)", t.norm()),
            ));
        }
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot));
        Ok(Isometry3::from_parts(Translation3::from(t), rotation))
    }
}

/// Writes `camera.yml` (the keys of docs/architecture.md) atomically.
pub fn save_camera(path: &Path, cam: &CameraFile) -> Result<()> {
    let i = &cam.intrinsics;
    write_atomically(path, |fs| {
        core::write_mat(fs, "camera_matrix", &mat_from_rows(i.camera_matrix())?)?;
        let d = i.distortion.coefficients();
        core::write_mat(fs, "distortion_coefficients", &Mat::from_slice_2d(&[d.as_slice()])?)?;
        let model = match i.distortion {
            Distortion::Pinhole { .. } => "pinhole",
            Distortion::Fisheye { .. } => "fisheye",
        };
        core::write_str(fs, "distortion_model", model)?;
        core::write_i32(fs, "image_width", i.width as i32)?;
        core::write_i32(fs, "image_height", i.height as i32)?;
        core::write_f64(fs, "avg_reprojection_error", cam.avg_reprojection_error)?;
        let errors: Vec<f64> = cam.per_view_errors.iter().map(|(_, e)| e).copied().collect();
        core::write_mat(fs, "per_view_errors", &Mat::from_slice(&errors)?.try_clone()?)?;
        // The photos' names as a sequence (names may contain spaces).
        fs.start_write_struct_def("views", core::FileNode_SEQ)?;
        for (name, _) in &cam.per_view_errors {
            core::write_str(fs, "", name)?;
        }
        fs.end_write_struct()?;
        Ok(())
    })
}

/// Reads `camera.yml`: a camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with the principal point in the
/// image, and a lens model that sees the image's corners about where the camera matrix says (a real lens bends
/// them by tens of percent, not by a factor of two).
pub fn load_camera(path: &Path) -> Result<CameraFile, StorageError> {
    let r = Reader::open(path)?;
    let (rows, cols, k) = r.matrix("camera_matrix")?;
    if (rows, cols) != (3, 3) {
        return Err(r.bad("camera_matrix", format!("is {rows}x{cols}, not 3x3")));
    }
    let (_, _, d) = r.matrix("distortion_coefficients")?;
    let model = r.required("distortion_model")?.to_string().map_err(r.cv("distortion_model"))?;
    let distortion = match (model.as_str(), d.len()) {
        ("pinhole", 5) => Distortion::Pinhole { k1: d[0], k2: d[1], p1: d[2], p2: d[3], k3: d[4] },
        ("fisheye", 4) => Distortion::Fisheye { k1: d[0], k2: d[1], k3: d[2], k4: d[3] },
        _ => {
            return Err(r.bad(
                "distortion_model",
                format!("`{model}` with {} coefficients (need pinhole with 5 or fisheye with 4)", d.len()),
            ))
        }
    };
    if !(k.iter().all(|x| x.is_finite()) && k[0] > 0.0 && k[4] > 0.0) {
        return Err(r.bad("camera_matrix", format!("needs positive focal lengths and finite numbers, got {k:?}")));
    }
    if k[1].abs() > 1e-9 * k[0] || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
        return Err(r.bad("camera_matrix", format!("is not of the form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]: {k:?}")));
    }
    if !(0.5..=2.0).contains(&(k[0] / k[4])) {
        return Err(r.bad("camera_matrix", format!("fx {} and fy {} differ by more than a factor 2", k[0], k[4])));
    }
    if !d.iter().all(|x| x.is_finite()) {
        return Err(r.bad("distortion_coefficients", format!("are not all finite: {d:?}")));
    }
    let size = |key: &'static str| -> Result<u32, StorageError> {
        let v = r.required(key)?.to_i32().map_err(r.cv(key))?;
        u32::try_from(v)
            .ok()
            .filter(|v| (1..=photo::MAX_SIDE_PX).contains(v))
            .ok_or_else(|| r.bad(key, format!("must be a size of 1..={} px, got {v}", photo::MAX_SIDE_PX)))
    };
    let intrinsics = Intrinsics {
        fx: k[0],
        fy: k[4],
        cx: k[2],
        cy: k[5],
        width: size("image_width")?,
        height: size("image_height")?,
        distortion,
    };
    let (w, h) = (f64::from(intrinsics.width), f64::from(intrinsics.height));
    if !((0.0..=w).contains(&intrinsics.cx) && (0.0..=h).contains(&intrinsics.cy)) {
        return Err(r.bad(
            "camera_matrix",
            format!("puts the principal point ({}, {}) outside the {w}x{h} image", intrinsics.cx, intrinsics.cy),
        ));
    }
    check_lens(&intrinsics).map_err(|reason| r.bad("distortion_coefficients", reason))?;
    let per_view = match r.node("per_view_errors")? {
        Some(n) => mat_to_vec(&n.mat().map_err(r.cv("per_view_errors"))?).map_err(r.cv("per_view_errors"))?,
        None => Vec::new(),
    };
    let names: Vec<String> = match r.node("views")? {
        Some(n) => (0..n.size().map_err(r.cv("views"))? as i32)
            .map(|i| n.at(i)?.to_string())
            .collect::<opencv::Result<_>>()
            .map_err(r.cv("views"))?,
        None => Vec::new(),
    };
    Ok(CameraFile {
        intrinsics,
        avg_reprojection_error: r.real("avg_reprojection_error")?,
        per_view_errors: names.into_iter().zip(per_view).collect(),
    })
}

/// The lens seen at the image's corners: each must turn into a ray, at an angle from the axis within a factor two
/// of what the camera matrix alone gives (`k1 = 1e6` would squeeze a webcam's 39 degrees into half a degree).
fn check_lens(i: &Intrinsics) -> Result<(), String> {
    let (w, h) = (f64::from(i.width), f64::from(i.height));
    for (x, y) in [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)] {
        let d = i.normalized_of_pixel(nalgebra::Point2::new(x, y));
        let ray = i
            .undistort_ray(d)
            .map_err(|e| format!("cannot be the lens's: at the image's corner ({x}, {y}) px, {e}"))?;
        let (lens, matrix) = (ray.z.clamp(-1.0, 1.0).acos().to_degrees(), d.norm().atan().to_degrees());
        if !(0.5 * matrix..=3.0 * matrix).contains(&lens) {
            return Err(format!(
                "cannot be a lens's: they see the image's corner ({x}, {y}) px {lens:.1} deg from the axis where \
                 the camera matrix alone says {matrix:.1} deg; calibrate again"
            ));
        }
    }
    Ok(())
}

/// Writes `extrinsics.yml` atomically.
pub fn save_extrinsics(path: &Path, e: &ExtrinsicsFile) -> Result<()> {
    write_atomically(path, |fs| {
        core::write_mat(fs, "camera_from_board", &mat_from_rows(rows4(&e.camera_from_board))?)?;
        core::write_f64(fs, "reprojection_error", e.reprojection_error)?;
        if let Some(light) = &e.board_light {
            core::write_mat(fs, "board_white_rgb", &mat_from_rows([light.median_rgb(true)])?)?;
            core::write_mat(fs, "board_black_rgb", &mat_from_rows([light.median_rgb(false)])?)?;
            let squares: Vec<[f64; 6]> = light
                .squares
                .iter()
                .map(|q| {
                    let [r, g, b] = q.rgb;
                    [f64::from(q.square[0]), f64::from(q.square[1]), f64::from(u8::from(q.white)), r, g, b]
                })
                .collect();
            core::write_mat(fs, "board_squares", &Mat::from_slice_2d(&squares)?)?;
        }
        if let Some(m) = &e.robot_from_camera {
            core::write_mat(fs, "robot_from_camera", &mat_from_rows(rows4(m))?)?;
        }
        Ok(())
    })
}

/// The board's light of `extrinsics.yml` (`board_squares`, rows of a, b, white, r, g, b), if it has one.
fn load_board_light(r: &Reader<'_>) -> Result<Option<BoardLight>, StorageError> {
    const KEY: &str = "board_squares";
    if r.node(KEY)?.is_none() {
        return Ok(None);
    }
    let (_, cols, v) = r.matrix(KEY)?;
    if cols != 6 {
        return Err(r.bad(KEY, "must have 6 columns: a, b, white, r, g, b"));
    }
    let squares = v
        .chunks_exact(6)
        .map(|row| {
            let whole = |x: f64| x.is_finite() && x.fract() == 0.0 && x.abs() < 1e4;
            if !(whole(row[0]) && whole(row[1]) && (row[2] == 0.0 || row[2] == 1.0)) {
                return Err(r.bad(KEY, format!("row {row:?}: a and b must be whole numbers, white 0 or 1")));
            }
            if !row[3..].iter().all(|x| (0.0..=1.0).contains(x)) {
                return Err(r.bad(KEY, format!("row {row:?}: levels must be within 0..1")));
            }
            Ok(SquareLight {
                square: [row[0] as i32, row[1] as i32],
                white: row[2] == 1.0,
                rgb: [row[3], row[4], row[5]],
            })
        })
        .collect::<Result<Vec<_>, StorageError>>()?;
    Ok(Some(BoardLight { squares }))
}

/// Reads `extrinsics.yml`: `camera_from_board` and, if present, `robot_from_camera`, each a rigid 4x4 (a proper
/// rotation, a bottom row of 0 0 0 1), its frames within [`MAX_CAMERA_DISTANCE_MM`] of each other; and the board's
/// light (`board_squares`) if the registration stored it.
pub fn load_extrinsics(path: &Path) -> Result<ExtrinsicsFile, StorageError> {
    let r = Reader::open(path)?;
    let camera_from_board = r.rigid("camera_from_board")?;
    let robot_from_camera = match r.node("robot_from_camera")? {
        Some(_) => Some(r.rigid("robot_from_camera")?),
        None => None,
    };
    Ok(ExtrinsicsFile {
        camera_from_board,
        reprojection_error: r.real("reprojection_error")?,
        board_light: load_board_light(&r)?,
        robot_from_camera,
    })
}

/// The farthest a registered board may be from the camera (mm).
pub const MAX_CAMERA_DISTANCE_MM: f64 = 5000.0;

/// The localizer of a cell from its calibration and registration files, and the board's light the registration
/// stored (None in files written before it was).
pub fn load_registration(
    config: &crate::config::Config,
    calib: &Path,
    extrinsics: &Path,
) -> Result<(Localizer, Option<BoardLight>), StorageError> {
    let camera = load_camera(calib)?;
    let e = load_extrinsics(extrinsics)?;
    let localizer = Localizer::new(
        camera.intrinsics,
        &e.camera_from_board,
        &config.robot_from_board(),
        config.objects.ball_radius_mm,
    );
    Ok((localizer, e.board_light))
}

/// What to say when a registration has no board light: photos are used as they are.
pub fn no_reference_note(extrinsics: &Path) -> String {
    format!(
        "note: {} has no white reference (registered by an older sorter): photos are used as they are, not corrected \
         for changed light; register again to store one",
        extrinsics.display()
    )
}
