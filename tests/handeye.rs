//! Measuring the board with the arm, through the binary on the simulated cell: hand-eye calibration and touch-off
//! judged by the simulator's truth, a misplaced board (`[board_error]`) sorted with `run --handeye` and honestly
//! missed without it, `--write` keeping the config's comments, and bad input refused with exit status 2 and nothing
//! written.

mod common;

use common::sorter;
use serde_json::Value;
use std::path::{Path, PathBuf};
/// Runs `sorter ARGS --json` and returns its JSON and stderr; it must succeed.
fn json(args: &[&str]) -> (Value, String) {
    let out = sorter(&[args, &["--json"]].concat());
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{args:?}: {stderr}");
    (serde_json::from_slice(&out.stdout).expect("one JSON document"), stderr)
}

/// Runs `sorter ARGS`, which must fail with exit status 2; its stderr.
fn refused(args: &[&str]) -> String {
    let out = sorter(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
    stderr
}

/// The default config with `camera.extrinsics` in `dir` (so that --write cannot touch calib/), and `edit` applied.
fn config_in(dir: &Path, edit: impl Fn(String) -> String) -> PathBuf {
    let text = std::fs::read_to_string("config/sorter.toml").unwrap();
    let moved = text.replace(
        "extrinsics = \"../calib/extrinsics.yml\"",
        &format!("extrinsics = \"{}\"", dir.join("extrinsics.yml").display()),
    );
    assert_ne!(moved, text);
    let path = dir.join("sorter.toml");
    std::fs::write(&path, edit(moved)).unwrap();
    path
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// The measured board against the simulator's truth: within the goal's outer bounds (1 mm, 0.2 deg), and printed.
fn check_board(report: &Value, what: &str) -> (f64, f64) {
    let truth = &report["simulator"];
    let (mm, deg) = (f(&truth["board_error_mm"]), f(&truth["board_error_deg"]));
    eprintln!(
        "{what}: board within {mm:.3} mm and {deg:.4} deg (corners {:.3} mm), camera within {:.3} mm, arm time {:.1} s",
        f(&truth["corner_error_mm"]),
        f(&truth["camera_error_mm"]),
        f(&report["arm_time_s"])
    );
    assert!(mm < 1.0 && deg < 0.2 && f(&truth["corner_error_mm"]) < 1.0, "{what}: {truth}");
    assert_eq!(truth["violations"], 0, "{what}");
    (mm, deg)
}

/// `sorter handeye` on `scenario`: the board, the camera and the marker found, each within its bound of the truth.
fn hand_eye_calibration_finds_the_board_the_camera_and_the_marker(scenario: &str) {
    let (report, stderr) = json(&["handeye", "--scenario", scenario]);
    assert_eq!(report["method"], "marker");
    let poses = report["poses"].as_array().unwrap();
    assert!(poses.len() >= 12, "{}", poses.len());
    // A progress line per pose.
    assert_eq!(stderr.matches("pose ").count(), poses.len(), "{stderr}");
    let seen = poses.iter().filter(|p| p["marker_px"].is_array()).count();
    assert!(seen >= 12, "{seen} of {} seen\n{stderr}", poses.len());
    check_board(&report, scenario);
    assert!(f(&report["simulator"]["camera_error_mm"]) < 1.0);
    assert!(f(&report["residuals_px"]["max"]) < 1.5 && f(&report["residuals_mm"]["max"]) < 1.0);
    // The marker's offset from the grasp point, estimated too.
    let offset: Vec<f64> = report["marker_offset_mm"].as_array().unwrap().iter().map(f).collect();
    let truth: Vec<f64> = report["simulator"]["marker_offset_mm"].as_array().unwrap().iter().map(f).collect();
    let miss = offset.iter().zip(&truth).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
    assert!(miss < 0.5, "offset {offset:?} vs {truth:?}");
    assert!(f(&report["arm_time_s"]) < 60.0);
    // The rotation is a proper one and the translation is where the board truly is, to the millimetre.
    let measured = &report["robot_from_board"]["translation_mm"];
    let true_t = &report["simulator"]["robot_from_board"]["translation_mm"];
    for k in 0..3 {
        assert!((f(&measured[k]) - f(&true_t[k])).abs() < 1.0, "{measured} vs {true_t}");
    }
}

#[test]
fn hand_eye_calibration_finds_the_board_where_the_config_says() {
    hand_eye_calibration_finds_the_board_the_camera_and_the_marker("scenarios/demo.toml");
}

// `scenarios/board-error.toml`'s board (shifted and turned) is measured by `run --handeye` below, checked against
// the truth there; the board here is off in every way, so every check above runs on it.
#[test]
fn hand_eye_calibration_finds_a_raised_tilted_and_turned_board() {
    let dir = common::temp_dir("tilted");
    let tilted = dir.join("tilted.toml");
    // A board off in every way the simulator allows: shifted, raised 2 mm, tilted and turned.
    std::fs::write(
        &tilted,
        "[board_error]\ntranslation_mm = [-6.0, 10.0, 2.0]\nrotation_deg = [0.8, -0.5, -3.0]\n\n[[objects]]\ncolor = \"red\"\nboard_mm = [60.0, 40.0]\n",
    )
    .unwrap();
    hand_eye_calibration_finds_the_board_the_camera_and_the_marker(tilted.to_str().unwrap());
}

#[test]
fn a_misplaced_board_is_missed_without_handeye_and_sorted_with_it() {
    let (report, stderr) = json(&["run", "--scenario", "scenarios/board-error.toml"]);
    // The controller believes every ball about the board's error from where it is, so every grasp lands that far
    // off: it closes on nothing, or a finger lands on the ball and shoves it (sometimes into the grasp: the
    // simulator counts each such contact). Never a clean run, and the report says what the world shows.
    let world = report["world"]["objects"].as_array().unwrap();
    let objects = report["objects"].as_array().unwrap();
    assert_eq!(objects.len(), world.len());
    let missed = objects.iter().filter(|o| o["outcome"] == "missed").count();
    let shoved = report["world"]["finger_collisions"].as_u64().unwrap() as usize;
    assert!(missed + shoved >= objects.len(), "{missed} missed, {shoved} finger collisions\n{stderr}");
    let sorted = objects.iter().filter(|o| o["outcome"] == "sorted").count();
    let binned = world.iter().filter(|o| o["final"] == format!("bin:{}", o["expected_bin"].as_str().unwrap())).count();
    assert_eq!(sorted, binned, "{stderr}");
    let on_board = world.iter().filter(|o| o["final"] == "board").count();
    assert_eq!(report["left"]["objects"].as_array().map(Vec::len), Some(on_board), "{stderr}");
    assert_eq!(report["status"] == "not_cleared", on_board > 0, "{stderr}");
    // Where the missed ones were believed to be: about the board's error from the nearest ball.
    for o in objects.iter().filter(|o| o["outcome"] == "missed") {
        let seen = o["robot_mm"].as_array().unwrap();
        let nearest = world
            .iter()
            .filter_map(|w| w["position_mm"].as_array())
            .map(|p| (f(&p[0]) - f(&seen[0])).hypot(f(&p[1]) - f(&seen[1])))
            .fold(f64::INFINITY, f64::min);
        assert!((7.0..16.0).contains(&nearest), "believed {nearest:.1} mm from the truth: {o}");
    }

    let rec = common::temp_dir("record").file("rec");
    let _ = std::fs::remove_dir_all(&rec);
    let record = ["--record", rec.to_str().unwrap()];
    let (report, stderr) =
        json(&[&["run", "--handeye", "--scenario", "scenarios/board-error.toml"][..], &record].concat());
    assert_eq!(report["status"], "done", "{stderr}");
    assert_eq!(report["violations"], 0, "{}", report["violation_details"]);
    for o in report["world"]["objects"].as_array().unwrap() {
        assert_eq!(o["final"], format!("bin:{}", o["expected_bin"].as_str().unwrap()).as_str(), "{o}\n{stderr}");
    }
    let sorted = report["objects"].as_array().unwrap().iter().filter(|o| o["outcome"] == "sorted").count();
    assert_eq!(sorted, 3, "{stderr}");
    check_board(&report["handeye"], "run --handeye");

    // The recording keeps what the run sorted with: the measured board pose in its config (the config's own is
    // 12 mm off), and the registration measured through, not the one the run was given.
    let translation = |text: &str| -> Vec<f64> {
        let doc: toml::Value = toml::from_str(text).unwrap();
        doc["board"]["robot_from_board"]["translation_mm"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_float().or(v.as_integer().map(|i| i as f64)).unwrap())
            .collect()
    };
    let recorded = translation(&std::fs::read_to_string(rec.join("config.toml")).unwrap());
    let measured = report["handeye"]["robot_from_board"]["translation_mm"].as_array().unwrap();
    let given = translation(sorter::config::BUILT_IN);
    for k in 0..3 {
        assert!((recorded[k] - f(&measured[k])).abs() < 1e-3, "recorded {recorded:?}, measured {measured:?}");
    }
    assert!((recorded[0] - given[0]).hypot(recorded[1] - given[1]) > 5.0, "recorded {recorded:?}, given {given:?}");
    let registration = std::fs::read_to_string(rec.join("extrinsics.yml")).unwrap();
    let given = std::fs::read_to_string(report["extrinsics"].as_str().unwrap()).unwrap();
    assert_ne!(registration, given, "the recording has the registration the run was given");
    assert!(registration.contains("robot_from_camera"), "{registration}");
}

#[test]
fn touch_off_fits_the_board_from_its_corners() {
    let (report, stderr) = json(&["handeye", "--touch", "--scenario", "scenarios/board-error.toml"]);
    assert_eq!(report["method"], "touch");
    assert!(stderr.contains("Torque goes off now"), "{stderr}");
    let corners = report["poses"].as_array().unwrap();
    assert_eq!(corners.len(), 4);
    assert!(corners.iter().all(|c| c["corner"].is_string() && f(&c["residual_mm"]) < 1.0));
    assert!(report["residuals_px"].is_null());
    check_board(&report, "touch-off");
}

#[test]
fn write_stores_the_pose_and_keeps_the_comments() {
    let dir = common::temp_dir("write");
    let path = config_in(&dir, |t| t);
    let before = std::fs::read_to_string(&path).unwrap();
    let (report, _) = json(&[
        "--config",
        path.to_str().unwrap(),
        "handeye",
        "--touch",
        "--write",
        "--scenario",
        "scenarios/board-error.toml",
    ]);
    let after = std::fs::read_to_string(&path).unwrap();
    let comments = |t: &str| t.lines().filter(|l| l.contains('#')).map(str::to_owned).collect::<Vec<_>>();
    assert_eq!(comments(&before), comments(&after), "every comment kept");
    // Only the two lines of the board's pose changed.
    let changed: Vec<(&str, &str)> = before.lines().zip(after.lines()).filter(|(a, b)| a != b).collect();
    assert_eq!(before.lines().count(), after.lines().count());
    assert_eq!(changed.len(), 2, "{changed:?}");
    assert!(changed.iter().all(|(a, _)| a.starts_with("rotation") || a.starts_with("translation_mm")), "{changed:?}");
    let t = &report["robot_from_board"]["translation_mm"];
    let line = changed.iter().find(|(a, _)| a.starts_with("translation_mm")).unwrap().1;
    assert!(line.contains(&format!("{:.1}", f(&t[0]))), "{line} vs {t}");
    // The written config loads, and the camera's pose is in the extrinsics file beside the registration.
    let out = sorter(&["--config", path.to_str().unwrap(), "kin", "fk", "0", "0", "0", "0"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let extrinsics = std::fs::read_to_string(dir.join("extrinsics.yml")).unwrap();
    assert!(extrinsics.contains("camera_from_board") && extrinsics.contains("robot_from_camera"), "{extrinsics}");
    assert_eq!(report["written"].as_array().unwrap().len(), 2);
}

#[test]
fn bad_input_is_refused_and_nothing_is_written() {
    assert!(refused(&["handeye", "--poses", "5"]).contains("'5' for '--poses <POSES>': must be 12..=60"));
    assert!(refused(&["handeye", "--camera", "0"]).contains("--camera: needs --port"));
    assert!(refused(&["handeye", "--touch", "--poses", "14"]).contains("--poses: is for marker poses"));
    let dir = common::temp_dir("bad");
    let wild = dir.join("wild.toml");
    std::fs::write(&wild, "[board_error]\nrotation_deg = [0.0, 0.0, 45.0]\n").unwrap();
    let e = refused(&["handeye", "--scenario", wild.to_str().unwrap()]);
    assert!(e.contains("board_error.rotation_deg[2]") && e.contains("45"), "{e}");
    std::fs::write(&wild, "[board_error]\ntranslation_mm = [nan, 0.0, 0.0]\n").unwrap();
    assert!(refused(&["handeye", "--scenario", wild.to_str().unwrap()]).contains("not a finite number"));
    std::fs::write(&wild, "[board_error]\nshift_mm = [1.0, 0.0, 0.0]\n").unwrap();
    assert!(refused(&["handeye", "--scenario", wild.to_str().unwrap()]).contains("shift_mm"));
    let unknown = config_in(&dir, |t| t.replace("marker_color = \"red\"", "marker_color = \"purple\""));
    let e = refused(&["--config", unknown.to_str().unwrap(), "handeye"]);
    assert!(e.contains("handeye.marker_color") && e.contains("purple"), "{e}");
    // A marker the camera never sees (its colour's range admits no pixel): refused, and --write writes nothing.
    let blind = config_in(&dir, |t| {
        t.replace("hsv = [[21, 100, 70, 35, 255, 255]]", "hsv = [[100, 254, 254, 100, 255, 255]]")
            .replace("marker_color = \"red\"", "marker_color = \"yellow\"")
    });
    let before = std::fs::read_to_string(&blind).unwrap();
    let e = refused(&["--config", blind.to_str().unwrap(), "handeye", "--write", "--scenario", "scenarios/three.toml"]);
    assert!(e.contains("marker was not seen"), "{e}");
    assert_eq!(std::fs::read_to_string(&blind).unwrap(), before);
    assert!(!dir.join("extrinsics.yml").exists());
    // The simulated camera's pose never replaces a registration already stored, and nothing moves first.
    std::fs::write(dir.join("extrinsics.yml"), "a real cell's registration").unwrap();
    let e = refused(&["--config", blind.to_str().unwrap(), "handeye", "--write"]);
    assert!(e.contains("would replace") && e.contains("extrinsics.yml"), "{e}");
    assert_eq!(std::fs::read_to_string(dir.join("extrinsics.yml")).unwrap(), "a real cell's registration");
    assert!(!e.contains("measuring the board"), "{e}");
}
