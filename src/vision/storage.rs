//! Calibration files in OpenCV FileStorage YAML (readable by OpenCV and the usual tools), written atomically: the
//! file is written beside its destination and renamed over it, so a crash never leaves half a calibration.

use super::localize::Localizer;
use super::white_balance::{BoardLight, SquareLight};
use crate::projection::{Distortion, Intrinsics};
use crate::InputError;
use anyhow::{Context, Result};
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{self, FileNodeTraitConst, FileStorage, FileStorageTrait, FileStorageTraitConst, Mat};
use opencv::prelude::*;
use std::io::Write;
use std::path::Path;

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

/// A 4x4 matrix read from `key`: finite, rigid, with a proper rotation.
fn read_rigid(fs: &FileStorage, path: &Path, key: &str) -> Result<Isometry3<f64>> {
    let v = mat_to_vec(&required(fs, path, key)?.mat()?)?;
    if v.len() != 16 {
        return Err(InputError(format!("{}: {key} is not 4x4", path.display())).into());
    }
    if !v.iter().all(|x| x.is_finite()) {
        return Err(InputError(format!("{}: {key} has numbers that are not finite", path.display())).into());
    }
    let m = Matrix4::from_row_slice(&v);
    let r = Matrix3::from_fn(|i, j| m[(i, j)]);
    if (r.determinant() - 1.0).abs() > 1e-6 || (r.transpose() * r - Matrix3::identity()).amax() > 1e-6 {
        return Err(InputError(format!("{}: {key}'s rotation is not proper", path.display())).into());
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = Translation3::from(Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]));
    Ok(Isometry3::from_parts(t, rotation))
}

fn mat_from_rows<const R: usize, const C: usize>(rows: [[f64; C]; R]) -> Result<Mat> {
    Ok(Mat::from_slice_2d(&rows)?)
}

fn mat_to_vec(m: &Mat) -> Result<Vec<f64>> {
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

/// Refuses to write `output` (given with `flag`) over `input`: the same path, or another name for the same file.
pub fn refuse_overwriting(input: &Path, output: &Path, flag: &str) -> Result<()> {
    use std::os::unix::fs::MetadataExt;
    let id = |p: &Path| std::fs::metadata(p).ok().map(|m| (m.dev(), m.ino()));
    if input == output || id(output).is_some() && id(output) == id(input) {
        return Err(InputError(format!(
            "{flag} {}: that is the input photo {}; give another file to write",
            output.display(),
            input.display()
        ))
        .into());
    }
    Ok(())
}

/// Encodes an image as PNG and writes it atomically.
pub fn write_png(path: &Path, image: &Mat) -> Result<()> {
    let mut buf = core::Vector::<u8>::new();
    let encoded = opencv::imgcodecs::imencode(".png", image, &mut buf, &core::Vector::new())
        .with_context(|| format!("encoding {}", path.display()))?;
    anyhow::ensure!(encoded, "encoding {}: OpenCV could not encode the PNG", path.display());
    write_file_atomically(path, buf.as_slice())
}

fn open_read(path: &Path) -> Result<FileStorage> {
    if !path.exists() {
        return Err(InputError(format!("{}: no such file", path.display())).into());
    }
    let fs = FileStorage::new_def(path.to_str().context("path is not UTF-8")?, core::FileStorage_Mode::READ as i32)
        .map_err(|e| InputError(format!("{}: not an OpenCV FileStorage file: {e}", path.display())))?;
    if !fs.is_opened()? {
        return Err(InputError(format!("{}: cannot open it", path.display())).into());
    }
    Ok(fs)
}

fn required(fs: &FileStorage, path: &Path, key: &str) -> Result<core::FileNode> {
    let node = fs.get(key)?;
    if node.empty()? || node.is_none()? {
        return Err(InputError(format!("{}: missing key `{key}`", path.display())).into());
    }
    Ok(node)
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

/// Reads `camera.yml`.
pub fn load_camera(path: &Path) -> Result<CameraFile> {
    let fs = open_read(path)?;
    let k = mat_to_vec(&required(&fs, path, "camera_matrix")?.mat()?)?;
    let d = mat_to_vec(&required(&fs, path, "distortion_coefficients")?.mat()?)?;
    let model = required(&fs, path, "distortion_model")?.to_string()?;
    let distortion = match (model.as_str(), d.len()) {
        ("pinhole", 5) => Distortion::Pinhole { k1: d[0], k2: d[1], p1: d[2], p2: d[3], k3: d[4] },
        ("fisheye", 4) => Distortion::Fisheye { k1: d[0], k2: d[1], k3: d[2], k4: d[3] },
        _ => {
            return Err(InputError(format!(
                "{}: distortion_model `{model}` with {} coefficients (need pinhole with 5 or fisheye with 4)",
                path.display(),
                d.len()
            ))
            .into())
        }
    };
    if k.len() != 9 {
        return Err(InputError(format!("{}: camera_matrix is not 3x3", path.display())).into());
    }
    let bad =
        |key: &str, why: String| -> anyhow::Error { InputError(format!("{}: `{key}` {why}", path.display())).into() };
    if !(k[0].is_finite() && k[4].is_finite() && k[0] > 0.0 && k[4] > 0.0 && k[2].is_finite() && k[5].is_finite()) {
        return Err(bad("camera_matrix", format!("needs positive focal lengths and a finite centre, got {k:?}")));
    }
    if !d.iter().all(|x| x.is_finite()) {
        return Err(bad("distortion_coefficients", format!("are not all finite: {d:?}")));
    }
    let size = |key: &str| -> Result<u32> {
        let v = required(&fs, path, key)?.to_i32()?;
        u32::try_from(v).ok().filter(|&v| v > 0).ok_or_else(|| bad(key, format!("must be a positive size, got {v}")))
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
    let errors = fs.get("per_view_errors")?;
    let per_view = if errors.empty()? { Vec::new() } else { mat_to_vec(&errors.mat()?)? };
    let names_node = fs.get("views")?;
    let names: Vec<String> =
        (0..names_node.size()? as i32).map(|i| names_node.at(i)?.to_string()).collect::<opencv::Result<_>>()?;
    Ok(CameraFile {
        intrinsics,
        avg_reprojection_error: required(&fs, path, "avg_reprojection_error")?.real()?,
        per_view_errors: names.into_iter().zip(per_view).collect(),
    })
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

/// The board's light of `extrinsics.yml` (`board_squares`), if it has one.
fn load_board_light(fs: &FileStorage, path: &Path) -> Result<Option<BoardLight>> {
    let node = fs.get("board_squares")?;
    if node.empty()? || node.is_none()? {
        return Ok(None);
    }
    let bad = |why: &str| -> anyhow::Error { InputError(format!("{}: `board_squares` {why}", path.display())).into() };
    let m = node.mat()?;
    if m.cols() != 6 {
        return Err(bad("must have 6 columns: a, b, white, r, g, b"));
    }
    let v = mat_to_vec(&m)?;
    let squares = v
        .chunks_exact(6)
        .map(|row| {
            let whole = |x: f64| x.is_finite() && x.fract() == 0.0 && x.abs() < 1e4;
            if !(whole(row[0]) && whole(row[1]) && (row[2] == 0.0 || row[2] == 1.0)) {
                return Err(bad(&format!("row {row:?}: a and b must be whole numbers, white 0 or 1")));
            }
            if !row[3..].iter().all(|x| (0.0..=1.0).contains(x)) {
                return Err(bad(&format!("row {row:?}: levels must be within 0..1")));
            }
            Ok(SquareLight {
                square: [row[0] as i32, row[1] as i32],
                white: row[2] == 1.0,
                rgb: [row[3], row[4], row[5]],
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Some(BoardLight { squares }))
}

/// Reads `extrinsics.yml`; the rotations must be proper.
pub fn load_extrinsics(path: &Path) -> Result<ExtrinsicsFile> {
    let fs = open_read(path)?;
    let camera_from_board = read_rigid(&fs, path, "camera_from_board")?;
    let present = fs.get("robot_from_camera")?;
    let robot_from_camera =
        if present.empty()? || present.is_none()? { None } else { Some(read_rigid(&fs, path, "robot_from_camera")?) };
    Ok(ExtrinsicsFile {
        camera_from_board,
        reprojection_error: required(&fs, path, "reprojection_error")?.real()?,
        board_light: load_board_light(&fs, path)?,
        robot_from_camera,
    })
}

/// The localizer of a cell from its calibration and registration files, and the board's light the registration
/// stored (None in files written before it was).
pub fn load_registration(
    config: &crate::config::Config,
    calib: &Path,
    extrinsics: &Path,
) -> Result<(Localizer, Option<BoardLight>)> {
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
