//! The board's origin is a physical corner: boards of several sizes rendered on the table, photographed from every
//! side and from overhead, registered from the corners of each detector in turn, must give the same physical
//! origin and axes as the renderer's truth.

mod common;

use common::{config, temp_dir};
use nalgebra::{Isometry3, Point2, Point3, Vector3};
use opencv::core::Mat;
use opencv::imgproc;
use opencv::prelude::MatTraitConst;
use sorter::cell::startup;
use sorter::config::Config;
use sorter::kinematics::Kinematics;
use sorter::projection::Camera;
use sorter::sim::photos::{self, Lens, PhotoRequest};
use sorter::sim::render::{default_cell_camera, Board, CellRenderer, CellScene};
use sorter::sim::scenario::Scenario;
use sorter::vision::board::{self, Corners, Pattern};
use sorter::vision::registration;
use sorter::vision::storage::{self, CameraFile, ExtrinsicsFile};
use std::path::{Path, PathBuf};

/// Where the camera stands, in the robot frame around the board's centre.
#[derive(Clone, Copy, Debug)]
enum Side {
    /// Beyond the board, away from the arm (robot +x).
    Front,
    /// Between the arm and the board, behind it (robot -x).
    Back,
    /// Robot +y.
    Left,
    /// Robot -y.
    Right,
    Overhead,
}

const SIDES: [Side; 5] = [Side::Front, Side::Back, Side::Left, Side::Right, Side::Overhead];

/// A board of `cols` x `rows` inner corners lying where the config puts its board, and a 640x480 camera on `side`
/// looking at its centre.
fn scene(config: &Config, cols: u32, rows: u32, side: Side) -> (CellScene, Camera) {
    let robot_from_board = config.robot_from_board();
    let board = Board { inner_corners: [cols, rows], square_mm: 25.0, border_squares: 1.0 };
    let scene = CellScene { robot_from_board, board, bins: Vec::new(), kinematics: Kinematics::default() };
    let centre = robot_from_board * board.center();
    let (away, up) = match side {
        Side::Front => (Vector3::new(330.0, 0.0, 300.0), Vector3::z()),
        Side::Back => (Vector3::new(-330.0, 0.0, 300.0), Vector3::z()),
        Side::Left => (Vector3::new(0.0, 330.0, 300.0), Vector3::z()),
        Side::Right => (Vector3::new(0.0, -330.0, 300.0), Vector3::z()),
        // Turned 30 degrees about the vertical, so the squares' edges do not run along the pixel rows (the
        // renderer's four subsamples per pixel alias such edges, biasing the corners by up to 0.2 px).
        Side::Overhead => (Vector3::new(0.0, 0.0, 340.0), Vector3::new(0.87, 0.5, 0.0)),
    };
    let intrinsics = default_cell_camera(&robot_from_board, 640, 480).intrinsics;
    (scene, Camera::look_at(intrinsics, &(centre + away), &centre, &up))
}

fn gray(renderer: &CellRenderer, seed: u64) -> Mat {
    let mut g = Mat::default();
    let bgr = renderer.render(&[], None, seed).to_mat().unwrap();
    imgproc::cvt_color(&bgr, &mut g, imgproc::COLOR_BGR2GRAY, 0).unwrap();
    g
}

/// How far the registered board frame is from the true one: the registered origin's distance from the true origin
/// (mm) and the angle between the two frames (degrees).
fn origin_error(registered: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    let origin = truth.inverse() * registered * Point3::origin();
    (origin.coords.norm(), (registered.rotation.inverse() * truth.rotation).angle().to_degrees())
}

/// The index of the true corner nearest each detected one: the detector's order, in the board's numbering.
fn detector_order(corners: &Corners, truth_px: &[Point2<f64>]) -> Vec<usize> {
    corners
        .points
        .iter()
        .map(|c| (0..truth_px.len()).min_by(|&a, &b| (truth_px[a] - c).norm().total_cmp(&(truth_px[b] - c).norm())))
        .map(Option::unwrap)
        .collect()
}

/// Registers a `cols` x `rows` board seen from every side with each detector, printing the origin's error, and fails
/// on any case out of tolerance. Checks that the test can fail: on an asymmetric board some detector must list the
/// corners from another corner than the origin.
fn same_origin_from_every_side(cols: u32, rows: u32) {
    let c = config();
    let pattern = Pattern { cols, rows, square_mm: 25.0 };
    let mut failures = Vec::new();
    let mut listed_from_elsewhere = 0;
    for side in SIDES {
        let (scene, camera) = scene(&c, cols, rows, side);
        let truth = camera.camera_from_world * scene.robot_from_board;
        let truth_px: Vec<Point2<f64>> =
            pattern.object_points().iter().map(|p| camera.intrinsics.project(&(truth * p)).unwrap()).collect();
        // Roughly where the camera is, as a person would measure it.
        let hint = camera.center() + Vector3::new(40.0, -30.0, 25.0);
        let renderer = CellRenderer::new(camera, scene);
        let g = gray(&renderer, 3);
        let detectors = [
            ("sector", board::find_corners_sector(&g, &pattern)),
            ("classic", board::find_corners_classic(&g, &pattern)),
        ];
        for (name, found) in detectors {
            let label = format!("{pattern} {side:?} {name}");
            let Some(found) = found.unwrap() else {
                failures.push(format!("{label}: board not found"));
                continue;
            };
            let order = detector_order(&found, &truth_px);
            listed_from_elsewhere += usize::from(order[0] != 0);
            let reg =
                registration::register_corners(&g, &found, &camera.intrinsics, &pattern, &c.robot_from_board(), &hint);
            // From straight above a symmetric board, the camera is in the same place whichever end is the
            // origin: no position hint can choose, and registration must say so.
            let ambiguous = pattern.is_symmetric() && matches!(side, Side::Overhead);
            match reg {
                Ok(reg) if ambiguous => {
                    failures.push(format!("{label}: chose {:?} where no hint can", reg.origin_from))
                }
                Err(e) if ambiguous => {
                    println!("{label:<22} refused: {e:#}");
                    if !e.to_string().contains("cannot choose its origin") {
                        failures.push(format!("{label}: {e:#}"));
                    }
                }
                Ok(reg) => {
                    let (mm, deg) = origin_error(&reg.camera_from_board, &truth);
                    println!(
                        "{label:<22} origin {mm:.3} mm, axes {deg:.4} deg; detector listed corner {} first, reordered \
                         {}, origin from {:?}, contrast {:.0} grey levels",
                        order[0],
                        reg.reordered,
                        reg.origin_from,
                        reg.contrast_grey.unwrap_or(f64::NAN)
                    );
                    let misplaced =
                        reg.corners_px.iter().zip(&truth_px).filter(|(c, t)| (*c - *t).norm() > 1.0).count();
                    if misplaced > 0 {
                        failures.push(format!("{label}: {misplaced} corner(s) out of the board's order"));
                    }
                    if mm > 1.0 || deg > 0.1 {
                        failures.push(format!("{label}: origin {mm:.2} mm, axes {deg:.3} deg from the truth"));
                    }
                    assert!(reg.hint_warning().is_none(), "{label}: {:?}", reg.hint_warning());
                }
                Err(e) => failures.push(format!("{label}: {e:#}")),
            }
        }
    }
    if !pattern.is_symmetric() {
        assert!(listed_from_elsewhere > 0, "no detector listed the {pattern} board from another corner");
    }
    assert!(failures.is_empty(), "{} case(s) wrong:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn a_9x6_board_has_the_same_origin_from_every_side_with_either_detector() {
    same_origin_from_every_side(9, 6);
}

#[test]
fn a_7x4_board_has_the_same_origin_from_every_side_with_either_detector() {
    same_origin_from_every_side(7, 4);
}

#[test]
fn a_10x4_board_has_the_same_origin_from_every_side_with_either_detector() {
    same_origin_from_every_side(10, 4);
}

#[test]
fn an_8x5_board_has_the_same_origin_from_every_side_with_either_detector() {
    same_origin_from_every_side(8, 5);
}

/// The camera hint of an asymmetric board only warns: far off (at the board's other end), the origin stays where
/// the squares put it, and the warning names the distance.
#[test]
fn a_hint_far_off_for_an_asymmetric_board_is_a_warning_not_a_flip() {
    let c = config();
    let pattern = Pattern { cols: 9, rows: 6, square_mm: 25.0 };
    let (scene, camera) = scene(&c, 9, 6, Side::Front);
    let truth = camera.camera_from_world * scene.robot_from_board;
    let centre = scene.robot_from_board * scene.board.center();
    let eye = camera.center();
    let opposite = Point3::new(2.0 * centre.x - eye.x, 2.0 * centre.y - eye.y, eye.z);
    let intrinsics = camera.intrinsics;
    let g = gray(&CellRenderer::new(camera, scene), 5);
    let reg = registration::register(&g, &intrinsics, &pattern, &c.robot_from_board(), &opposite).unwrap();
    let (mm, deg) = origin_error(&reg.camera_from_board, &truth);
    assert!(mm < 1.0 && deg < 0.1, "{mm} mm, {deg} deg");
    let warning = reg.hint_warning().expect("a warning");
    let distance = (eye - opposite).norm();
    println!("{warning}");
    assert!((reg.hint_distance_mm - distance).abs() < 5.0, "{} vs {distance}", reg.hint_distance_mm);
    assert!(warning.contains(&format!("{:.0} mm from camera.position_hint_mm", reg.hint_distance_mm)), "{warning}");
    // Turned about the board's centre, the camera would be where the hint is.
    assert!(reg.turned_hint_distance_mm < 10.0, "{}", reg.turned_hint_distance_mm);
    assert!(warning.contains("opposite corner"), "{warning}");
}

/// A copy of the shipped config in `dir` with a 9x6 board, 640x480 photos, its calibration files in `dir` and the
/// camera hint at `hint`; the config and its path.
fn nine_by_six(dir: &Path, hint: [f64; 3]) -> (Config, PathBuf) {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml")).unwrap();
    let mut v: toml::Value = text.parse().unwrap();
    let mut set = |table: &str, key: &str, value: toml::Value| {
        *v.get_mut(table).and_then(|t| t.get_mut(key)).unwrap_or_else(|| panic!("no {table}.{key}")) = value;
    };
    set("board", "inner_corners", toml::Value::try_from([9, 6]).unwrap());
    set("camera", "width", 640.into());
    set("camera", "height", 480.into());
    set("camera", "position_hint_mm", toml::Value::try_from(hint).unwrap());
    set("camera", "calibration", dir.join("camera.yml").to_str().unwrap().into());
    set("camera", "extrinsics", dir.join("extrinsics.yml").to_str().unwrap().into());
    let path = dir.join("nine.toml");
    std::fs::write(&path, toml::to_string(&v).unwrap()).unwrap();
    (Config::load(&path).unwrap(), path)
}

/// `sorter register --annotate` on a rendered 9x6 board with the hint at the board's other end: the registration is
/// the renderer's truth, the warning names the distance, the picture is written; and it never writes over the photo.
#[test]
fn register_annotates_and_warns_but_never_writes_over_its_photo() {
    let dir = temp_dir("registration-cli");
    let (c, config_path) = nine_by_six(&dir, [113.0, -200.0, 180.0]);
    let req = PhotoRequest { frames: 1, fps: 1.0, calibration_views: 0, lens: Lens::Pinhole, seed: 4 };
    let truth = photos::render_photos(&c, &Scenario::default(), &dir, &req, &std::sync::atomic::AtomicBool::new(false))
        .unwrap();
    let intrinsics = photos::cell_camera(&c, Lens::Pinhole).intrinsics;
    let file = CameraFile { intrinsics, avg_reprojection_error: 0.1, per_view_errors: Vec::new() };
    storage::save_camera(&c.camera.calibration, &file).unwrap();
    let frame = dir.join("frame_000.png");
    let picture = dir.join("frame_annotated.png");
    let sorter =
        |args: &[&str]| common::sorter_command().arg("--config").arg(&config_path).args(args).output().unwrap();
    let out = sorter(&["register", frame.to_str().unwrap(), "--annotate", picture.to_str().unwrap()]);
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stderr}");
    println!("{stdout}{stderr}");
    assert!(stdout.contains("origin: the inner corner diagonal to the black corner square"), "{stdout}");
    let eye: Vec<f64> =
        truth["camera"]["position_robot_mm"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let distance = ((eye[0] - 113.0).powi(2) + (eye[1] + 200.0).powi(2) + (eye[2] - 180.0).powi(2)).sqrt();
    assert!(
        stderr.contains(&format!("warning: the camera is {distance:.0} mm from camera.position_hint_mm")),
        "{stderr}"
    );
    let stored = storage::load_extrinsics(&c.camera.extrinsics).unwrap();
    let true_pose = photos::cell_camera(&c, Lens::Pinhole).camera_from_world * c.robot_from_board();
    let (mm, deg) = origin_error(&stored.camera_from_board, &true_pose);
    assert!(mm < 1.0 && deg < 0.1, "{mm} mm, {deg} deg");
    let drawn = sorter::vision::photo::load_color(&picture).unwrap();
    assert_eq!((drawn.cols(), drawn.rows()), (640, 480));
    // Over the photo itself, by any name: refused, and nothing written.
    let before = std::fs::read(&frame).unwrap();
    let fresh = dir.join("fresh.yml");
    let same = dir.join(".").join("frame_000.png");
    let out = sorter(&[
        "register",
        frame.to_str().unwrap(),
        "--annotate",
        same.to_str().unwrap(),
        "--out",
        fresh.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("an input of this command"), "{stderr}");
    assert_eq!(std::fs::read(&frame).unwrap(), before);
    assert!(!fresh.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The start-up check registers as `register` does: a stored registration with the board's origin at its other end
/// is refused, saying so; the right one passes.
#[test]
fn the_start_up_check_refuses_a_registration_with_the_origin_at_the_other_end() {
    let dir = temp_dir("registration-startup");
    let (c, _) = nine_by_six(&dir, [113.0, 282.0, 180.0]);
    let camera = photos::cell_camera(&c, Lens::Pinhole);
    let calib = CameraFile { intrinsics: camera.intrinsics, avg_reprojection_error: 0.1, per_view_errors: Vec::new() };
    let renderer = CellRenderer::new(camera, photos::cell_scene(&c));
    let photo = renderer.render(&[], None, 2).to_mat().unwrap();
    let truth = camera.camera_from_world * c.robot_from_board();
    // The board turned end for end about its centre.
    let centre = Vector3::new(4.0 * 25.0, 2.5 * 25.0, 0.0);
    let turned = truth
        * Isometry3::translation(centre.x, centre.y, 0.0)
        * Isometry3::rotation(Vector3::z() * std::f64::consts::PI)
        * Isometry3::translation(-centre.x, -centre.y, 0.0);
    let mut log = Vec::new();
    for (pose, ok) in [(turned, false), (truth, true)] {
        storage::save_extrinsics(
            &c.camera.extrinsics,
            &ExtrinsicsFile {
                camera_from_board: pose,
                reprojection_error: 0.1,
                board_light: None,
                robot_from_camera: None,
            },
        )
        .unwrap();
        let result = startup::check_registration(&c, &calib, &photo, startup::Registration::Check, &mut |l| {
            log.push(l.to_string())
        });
        match result {
            Ok(()) => assert!(ok, "the turned registration passed: {log:?}"),
            Err(e) => {
                assert!(!ok, "{e:#}");
                assert!(e.to_string().contains("origin at its opposite corner"), "{e:#}");
            }
        }
    }
    assert!(log.iter().any(|l| l.starts_with("registration checked")), "{log:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}
