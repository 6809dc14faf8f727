//! Calibration and registration on photos rendered with known intrinsics and poses, the calibration files, and
//! every refusal with its message.

use nalgebra::{Isometry3, Matrix4, Point3, Rotation3, UnitQuaternion};
use serde_json::Value;
use sorter::config::Config;
use sorter::sim::photos::{self, Lens, PhotoRequest};
use sorter::sim::scenario::Scenario;
use sorter::vision::board::{self, Pattern};
use sorter::vision::calibration::{self, Model};
use sorter::vision::storage::{self, CameraFile};
use sorter::vision::{photo, registration};
use std::path::Path;
use std::process::Command;
use std::sync::atomic::AtomicBool;

mod common;

use common::{config, sorter};

fn pattern(c: &Config) -> Pattern {
    Pattern { cols: c.board.inner_corners[0], rows: c.board.inner_corners[1], square_mm: c.board.square_mm }
}

fn temp_dir(name: &str) -> common::TempDir {
    common::temp_dir(&format!("cal-{name}"))
}

/// Renders `views` calibration photos (and `frames` cell frames) into a fresh folder; returns it and the truth.
fn render(name: &str, lens: Lens, frames: usize, views: usize) -> (common::TempDir, Value) {
    let dir = temp_dir(name);
    let req = PhotoRequest { frames, fps: 10.0, calibration_views: views, lens, seed: 7 };
    let truth = photos::render_photos(&config(), &Scenario::default(), &dir, &req, &AtomicBool::new(false)).unwrap();
    (dir, truth)
}

fn matrix(v: &Value) -> Matrix4<f64> {
    Matrix4::from_fn(|r, c| v[r][c].as_f64().unwrap())
}

fn calibrate_and_compare(lens: Lens, model: Model) {
    let (dir, truth) = render(&format!("{model:?}"), lens, 0, 18);
    let c = config();
    let files = photo::image_files(&dir).unwrap();
    let detection = calibration::detect(&files, &pattern(&c), |_, _| {}, &AtomicBool::new(false)).unwrap();
    assert_eq!(detection.views.len(), 18, "{:?}", detection.rejected);
    let cal = calibration::calibrate(detection, &pattern(&c), model, &AtomicBool::new(false)).unwrap();
    let t = &truth["camera"]["intrinsics"];
    let (fx, fy, cx, cy) =
        (t["fx"].as_f64().unwrap(), t["fy"].as_f64().unwrap(), t["cx"].as_f64().unwrap(), t["cy"].as_f64().unwrap());
    let i = &cal.intrinsics;
    println!(
        "{model:?}: fx {:.3} ({fx}), fy {:.3} ({fy}), cx {:.3} ({cx}), cy {:.3} ({cy}), rms {:.3} px",
        i.fx, i.fy, i.cx, i.cy, cal.rms_px
    );
    // Measured over four noise seeds (this one, 7, and 1..3): focal lengths within 0.071% (pinhole) and 0.047%
    // (fisheye) of the truth, the principal point within 0.35 px and 0.22 px; checked at about twice that.
    let (focal, centre_px) = match model {
        Model::Pinhole => (0.0015, 0.8),
        Model::Fisheye => (0.001, 0.5),
    };
    assert!((i.fx / fx - 1.0).abs() < focal, "fx {} vs {fx}", i.fx);
    assert!((i.fy / fy - 1.0).abs() < focal, "fy {} vs {fy}", i.fy);
    assert!((i.cx - cx).abs() < centre_px, "cx {} vs {cx}", i.cx);
    assert!((i.cy - cy).abs() < centre_px, "cy {} vs {cy}", i.cy);
    assert!(cal.rms_px < 0.3, "rms {}", cal.rms_px);
    // The lens as a whole, distortion included: a ray through any pixel of the middle of the image (where the
    // views put corners) lands within 1 px of it through the calibrated model (measured: 0.52 pinhole, 0.18 fisheye).
    let truth_lens = photos::cell_camera(&config(), lens).intrinsics;
    let mut worst = 0.0f64;
    for v in (90..630).step_by(30) {
        for u in (160..1120).step_by(30) {
            let pixel = nalgebra::Point2::new(u as f64, v as f64);
            let ray = truth_lens.unproject(pixel).unwrap();
            let back = i.project(&Point3::from(ray.into_inner())).unwrap();
            worst = worst.max((back - pixel).norm());
        }
    }
    println!("{model:?}: worst reprojection of the true lens through the calibrated one {worst:.3} px");
    assert!(worst < 1.0, "{worst} px");

    // camera.yml round trip, and the coverage picture.
    let out = dir.join("out/camera.yml");
    let mut per_view = cal.per_view.clone();
    per_view[0].0 = "a photo with spaces.png".into();
    let file = CameraFile {
        intrinsics: cal.intrinsics,
        avg_reprojection_error: cal.rms_px,
        per_view_errors: per_view.clone(),
    };
    storage::save_camera(&out, &file).unwrap();
    let back = storage::load_camera(&out).unwrap();
    assert_eq!(back.intrinsics, cal.intrinsics);
    assert_eq!(back.per_view_errors, per_view);
    assert!(std::fs::read_dir(dir.join("out")).unwrap().all(|e| !e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .contains("tmp")));
    let picture = calibration::coverage_picture(&cal.views, 1280, 720).unwrap();
    assert_eq!((picture.cols(), picture.rows()), (1280, 720));
    std::fs::remove_dir_all(&dir).unwrap();
}

use opencv::prelude::MatTraitConst;

#[test]
fn pinhole_calibration_recovers_the_rendered_intrinsics() {
    calibrate_and_compare(Lens::Pinhole, Model::Pinhole);
}

#[test]
fn fisheye_calibration_recovers_the_rendered_intrinsics() {
    calibrate_and_compare(Lens::Fisheye, Model::Fisheye);
}

fn rotation_deg(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    (a.rotation.inverse() * b.rotation).angle().to_degrees()
}

#[test]
fn registration_recovers_the_camera_pose_and_resolves_the_symmetric_board_from_the_hint() {
    let c = config();
    let (dir, truth) = render("register", Lens::Pinhole, 1, 0);
    let intrinsics = photos::cell_camera(&c, Lens::Pinhole).intrinsics;
    let gray = photo::load_gray(&dir.join("frame_000.png")).unwrap();
    let true_pose = {
        let m = matrix(&truth["camera"]["camera_from_board"]);
        let r = Rotation3::from_matrix_unchecked(m.fixed_view::<3, 3>(0, 0).into_owned());
        Isometry3::from_parts(m.fixed_view::<3, 1>(0, 3).into_owned().into(), UnitQuaternion::from_rotation_matrix(&r))
    };
    let hint = Point3::from(c.camera.position_hint_mm);
    let reg = registration::register(&gray, &intrinsics, &pattern(&c), &c.robot_from_board(), &hint).unwrap();
    let dp = (reg.camera_from_board.inverse() * Point3::origin() - true_pose.inverse() * Point3::origin()).norm();
    let dr = rotation_deg(&reg.camera_from_board, &true_pose);
    println!("registration: position error {dp:.3} mm, rotation error {dr:.4} deg, rms {:.3} px", reg.rms_px);
    // Measured over ten noise seeds: 0.040..0.048 mm, 0.011..0.013 deg, 0.051..0.055 px (this one: 0.041 mm,
    // 0.0115 deg); checked at about twice the worst.
    assert!(dp < 0.1 && dr < 0.03, "{dp} mm, {dr} deg");
    assert!(reg.rms_px < 0.12, "{} px", reg.rms_px);
    // 10 x 4 is symmetric: with the hint at the board's other end, the other reading is chosen, not a silent flip.
    let board_centre = c.robot_from_board() * Point3::new(112.5, 37.5, 0.0);
    let opposite = Point3::new(2.0 * board_centre.x - hint.x, 2.0 * board_centre.y - hint.y, hint.z);
    let other = registration::register(&gray, &intrinsics, &pattern(&c), &c.robot_from_board(), &opposite).unwrap();
    assert_ne!(other.reordered, reg.reordered);
    assert!(rotation_deg(&other.camera_from_board, &true_pose) > 179.0);
    // A board pose that puts the camera under the table is refused.
    let upside_down = c.robot_from_board() * Isometry3::rotation(nalgebra::Vector3::x() * std::f64::consts::PI);
    let e = registration::register(&gray, &intrinsics, &pattern(&c), &upside_down, &hint).unwrap_err();
    assert!(e.to_string().contains("under the table"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_commands_calibrate_then_register_and_write_their_files() {
    let (dir, truth) = render("cli", Lens::Pinhole, 1, 12);
    let frame = dir.join("frame_000.png");
    let photos_dir = dir.join("views");
    std::fs::create_dir_all(&photos_dir).unwrap();
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.file_name().unwrap().to_string_lossy().starts_with("calib_") {
            std::fs::rename(&p, photos_dir.join(p.file_name().unwrap())).unwrap();
        }
    }
    let cam = dir.join("calib/camera.yml");
    let out =
        sorter(&["calibrate", "--images", photos_dir.to_str().unwrap(), "--out", cam.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["images_used"], 12);
    assert!(v["rms_px"].as_f64().unwrap() < 0.3);
    assert_eq!(v["camera_matrix"].as_array().unwrap().len(), 3);
    assert_eq!(v["distortion"].as_array().unwrap().len(), 5);
    assert!(v["images_rejected"].as_array().unwrap().is_empty());
    assert!(dir.join("calib/camera_coverage.png").exists());
    let ext = dir.join("calib/extrinsics.yml");
    let out = sorter(&[
        "register",
        frame.to_str().unwrap(),
        "--calib",
        cam.to_str().unwrap(),
        "--out",
        ext.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let p: Vec<f64> = v["camera_position_robot_mm"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    let t: Vec<f64> =
        truth["camera"]["position_robot_mm"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    let err = ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2) + (p[2] - t[2]).powi(2)).sqrt();
    assert!(err < 1.0, "camera {p:?} vs {t:?}");
    let stored = storage::load_extrinsics(&ext).unwrap();
    assert!((stored.camera_from_board.to_homogeneous() - matrix(&v["camera_from_board"])).amax() < 1e-9);
    std::fs::remove_dir_all(&dir).unwrap();
}

fn fails_with(args: &[&str], message: &str) {
    let out = sorter(args);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
    assert!(err.contains(message), "{args:?}: {err}");
}

#[test]
fn bad_input_is_refused_with_what_and_why() {
    let (dir, _) = render("errors", Lens::Pinhole, 0, 3);
    let d = dir.to_str().unwrap();
    let empty = temp_dir("empty");
    fails_with(&["calibrate", "--images", empty.to_str().unwrap()], "no images");
    fails_with(&["calibrate", "--images", "/nonexistent/photos"], "cannot list the folder");
    fails_with(&["calibrate", "--images", d, "--pattern", "nine"], "--pattern: nine: expected COLSxROWS");
    // Three good photos of a 10 x 4 board (a wrong size is searched for long in each), asked for 9 x 6.
    fails_with(
        &["calibrate", "--images", d, "--pattern", "9x6"],
        "no 9x6 board found in any of the 3 photos; 10x4 found in 3 of 3 photos",
    );
    // Too few views.
    fails_with(
        &["calibrate", "--images", d, "--out", &format!("{d}/camera.yml")],
        "only 3 usable view(s) (need at least 5)",
    );
    assert!(!dir.join("camera.yml").exists(), "a failed calibration wrote a file");
    // An unreadable photo is named.
    std::fs::write(dir.join("broken.png"), b"not a png").unwrap();
    fails_with(&["calibrate", "--images", d], "broken.png: cannot read it as an image");
    // Registering a photo of another size than the calibration.
    let cam = dir.join("cam640.yml");
    let mut i = photos::cell_camera(&config(), Lens::Pinhole).intrinsics;
    // The same lens at half the resolution (a calibration that is whole, for another size of photo).
    (i.width, i.height, i.fx, i.fy, i.cx, i.cy) = (640, 480, i.fx / 2.0, i.fy / 2.0, i.cx / 2.0, 240.0);
    storage::save_camera(&cam, &CameraFile { intrinsics: i, avg_reprojection_error: 0.1, per_view_errors: vec![] })
        .unwrap();
    fails_with(
        &["register", &format!("{d}/calib_000.png"), "--calib", cam.to_str().unwrap(), "--out", &format!("{d}/e.yml")],
        "the photo is 1280x720 px but the calibration is for 640x480 px",
    );
    fails_with(
        &["register", &format!("{d}/calib_000.png"), "--calib", &format!("{d}/missing.yml")],
        "missing.yml: no such file",
    );
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&empty).unwrap();
}

#[test]
fn both_corner_detectors_find_the_rendered_corners_within_a_fraction_of_a_pixel() {
    let c = config();
    let (dir, truth) = render("corners", Lens::Pinhole, 1, 4);
    let intrinsics = photos::cell_camera(&c, Lens::Pinhole).intrinsics;
    let p = pattern(&c);
    let mut photos = vec![("frame_000.png".to_string(), matrix(&truth["camera"]["camera_from_board"]))];
    for v in truth["calibration_views"].as_array().unwrap() {
        photos.push((v["file"].as_str().unwrap().to_string(), matrix(&v["camera_from_board"])));
    }
    for (file, pose) in photos {
        let gray = photo::load_gray(&dir.join(&file)).unwrap();
        let expected: Vec<nalgebra::Point2<f64>> = p
            .object_points()
            .iter()
            .map(|o| intrinsics.project(&Point3::from((pose * o.to_homogeneous()).xyz())).unwrap())
            .collect();
        for (name, found) in
            [("sector", board::find_corners_sector(&gray, &p)), ("classic", board::find_corners_classic(&gray, &p))]
        {
            let found = found.unwrap().unwrap_or_else(|| panic!("{name} found no board in {file}"));
            // A symmetric board may be listed from either end.
            let rms = |pts: &mut dyn Iterator<Item = &nalgebra::Point2<f64>>| {
                (pts.zip(&expected).map(|(a, b)| (a - b).norm_squared()).sum::<f64>() / expected.len() as f64).sqrt()
            };
            let err = rms(&mut found.points.iter()).min(rms(&mut found.points.iter().rev()));
            println!("{file} {name}: {err:.3} px");
            assert!(err < 0.15, "{file} {name}: {err} px");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// OpenCV's sample photos of a 9 x 6 board (installed by `scripts/setup --test`).
const OPENCV_PHOTOS: &str = "/usr/share/doc/opencv-doc/examples/data";

#[test]
fn real_photos_calibrate_in_agreement_with_opencv_itself() {
    let src = Path::new(OPENCV_PHOTOS);
    assert!(src.join("left01.jpg").exists(), "no {OPENCV_PHOTOS}/left01.jpg: run scripts/setup --test");
    let dir = temp_dir("real");
    // left01..left14 and left.jpg, a photo of another size that must be rejected, not trusted.
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with("left") && name.ends_with(".jpg") {
            std::fs::copy(&p, dir.join(&name)).unwrap();
        }
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/real/opencv_calibrate.py");
    let out = Command::new("/usr/bin/python3").arg(&script).arg(&dir).args(["9", "6", "25"]).output().unwrap();
    assert!(out.status.success(), "OpenCV's calibration: {}", String::from_utf8_lossy(&out.stderr));
    let cv: Value = serde_json::from_slice(&out.stdout).unwrap();
    let cam = dir.join("out/camera.yml");
    let out = sorter(&[
        "calibrate",
        "--images",
        dir.to_str().unwrap(),
        "--pattern",
        "9x6",
        "--square-mm",
        "25",
        "--out",
        cam.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let ours: Value = serde_json::from_slice(&out.stdout).unwrap();
    let k = |v: &Value, r: usize, c: usize| v["camera_matrix"][r][c].as_f64().unwrap();
    println!(
        "OpenCV {}: fx {:.2} fy {:.2} cx {:.2} cy {:.2} rms {:.3} px from {} photos",
        cv["opencv"],
        k(&cv, 0, 0),
        k(&cv, 1, 1),
        k(&cv, 0, 2),
        k(&cv, 1, 2),
        cv["rms_px"].as_f64().unwrap(),
        cv["images_used"].as_array().unwrap().len()
    );
    println!(
        "sorter:      fx {:.2} fy {:.2} cx {:.2} cy {:.2} rms {:.3} px from {} photos",
        k(&ours, 0, 0),
        k(&ours, 1, 1),
        k(&ours, 0, 2),
        k(&ours, 1, 2),
        ours["rms_px"].as_f64().unwrap(),
        ours["images_used"]
    );
    for (r, c) in [(0, 0), (1, 1)] {
        assert!(
            (k(&ours, r, c) / k(&cv, r, c) - 1.0).abs() < 0.01,
            "focal length {} vs OpenCV {}",
            k(&ours, r, c),
            k(&cv, r, c)
        );
    }
    for (r, c) in [(0, 2), (1, 2)] {
        assert!(
            (k(&ours, r, c) - k(&cv, r, c)).abs() < 3.0,
            "principal point {} vs OpenCV {}",
            k(&ours, r, c),
            k(&cv, r, c)
        );
    }
    assert!(ours["rms_px"].as_f64().unwrap() <= cv["rms_px"].as_f64().unwrap());
    let rejected = ours["images_rejected"].as_array().unwrap();
    assert!(
        rejected.iter().any(|r| r["file"] == "left.jpg" && r["reason"].as_str().unwrap().contains("612x459")),
        "{rejected:?}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
