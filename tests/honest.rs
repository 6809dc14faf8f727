//! The cell's account of itself against what the simulator shows: boards it cannot clear are not reported done and
//! everything left on them is accounted for, a drop is only "sorted" when the photo after confirms it, scenario files
//! refuse what the simulator could not show, nothing moves on an unchecked registration or into an unusable output
//! folder, and `run --json` prints a report whatever happens.

mod common;

use common::{config, sorter, temp_dir};
use serde_json::Value;
use sorter::sim::scenario::Scenario;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
const COLORS: [&str; 4] = ["red", "orange", "yellow", "green"];

/// A scenario file of balls at board positions, each with its colour.
fn scenario_file(dir: &Path, name: &str, balls: &[(&str, [f64; 2])]) -> PathBuf {
    let text: String = balls
        .iter()
        .map(|(color, [x, y])| format!("[[objects]]\ncolor = \"{color}\"\nboard_mm = [{x:.3}, {y:.3}]\n\n"))
        .collect();
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// A grid of `cols` x `rows` balls `pitch_mm` apart from `origin` (board frame), colours in a fixed mixed order.
fn grid(origin: [f64; 2], cols: usize, rows: usize, pitch_mm: f64) -> Vec<(&'static str, [f64; 2])> {
    (0..rows * cols)
        .map(|i| {
            let (c, r) = (i % cols, i / cols);
            (COLORS[(i * 7 + i / 5) % 4], [origin[0] + c as f64 * pitch_mm, origin[1] + r as f64 * pitch_mm])
        })
        .collect()
}

/// `sorter run --json` on the simulated cell: the report, and the log.
fn run_json(args: &[&str]) -> (Value, String) {
    let out = sorter(&[&["run", "--json"], args].concat());
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{args:?}: {stderr}");
    (serde_json::from_slice(&out.stdout).expect("one JSON document"), stderr)
}

fn array<'a>(v: &'a Value, key: &str) -> &'a Vec<Value> {
    v[key].as_array().unwrap_or_else(|| panic!("no {key} in {v}"))
}

fn point(v: &Value) -> [f64; 3] {
    let a = v.as_array().unwrap_or_else(|| panic!("not a point: {v}"));
    [0, 1, 2].map(|k| a[k].as_f64().unwrap())
}

fn horizontal(a: [f64; 3], b: [f64; 3]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The controller's account matches the simulator's: what it calls sorted, colour by colour, is what the simulator
/// has in that colour's bin; a board with anything left is not "done"; and every object the simulator has on the
/// board is in the report's `left` (a left object within 15 mm of it, or a left region reaching over it).
fn assert_accounted(report: &Value, stderr: &str) {
    assert_eq!(report["violations"], 0, "{}", report["violation_details"]);
    let world = array(&report["world"], "objects");
    let objects = array(report, "objects");
    for color in COLORS {
        let binned = world.iter().filter(|o| o["color"] == color && o["final"] == format!("bin:{color}")).count();
        let sorted = objects.iter().filter(|o| o["color"] == color && o["outcome"] == "sorted").count();
        assert_eq!(sorted, binned, "{color}: the controller's sorted against the simulator's bin\n{stderr}");
    }
    let on_board: Vec<[f64; 3]> =
        world.iter().filter(|o| o["final"] == "board").map(|o| point(&o["position_mm"])).collect();
    let want = if on_board.is_empty() { "done" } else { "not_cleared" };
    assert_eq!(report["status"], want, "{} objects on the board\n{stderr}", on_board.len());
    let left = &report["left"];
    let left_objects: Vec<[f64; 3]> =
        array(left, "objects").iter().map(|id| point(&objects[id.as_u64().unwrap() as usize]["robot_mm"])).collect();
    let regions: Vec<([f64; 3], f64)> =
        array(left, "regions").iter().map(|r| (point(&r["robot_mm"]), r["reach_mm"].as_f64().unwrap())).collect();
    for p in &on_board {
        let seen = left_objects.iter().any(|q| horizontal(*p, *q) < 15.0);
        let inside = regions.iter().any(|(c, reach)| horizontal(*p, *c) <= reach + 10.0);
        assert!(seen || inside, "the ball at {p:?} on the board is not in the report's left: {left}\n{stderr}");
    }
}

#[test]
fn a_board_of_44_touching_balls_is_not_reported_done_and_every_ball_left_is_accounted_for() {
    // 11 x 4 balls 22 mm apart, colours mixed: touching clusters of several colours are regions the detector cannot
    // take for objects (it used to end "done: ... 0 left on the board" with 29 balls still there).
    let dir = temp_dir("honest-b44");
    let file = scenario_file(&dir, "b44.toml", &grid([0.0, 0.0], 11, 4, 22.0));
    let (report, stderr) = run_json(&["--scenario", file.to_str().unwrap()]);
    assert_accounted(&report, &stderr);
    let left = &report["left"];
    assert!(!array(left, "regions").is_empty() || !array(left, "objects").is_empty(), "{stderr}");
    for r in array(left, "regions") {
        assert!(!r["reason"].as_str().unwrap().is_empty(), "{r}");
    }
}

#[test]
fn a_board_covered_in_touching_balls_reports_them_left() {
    // 16 x 8 balls touching (20 mm apart), the whole board and its border: once it reported "done: 0 sorted, 0
    // skipped, 0 missed, 0 left on the board" for a board it could not see one ball on.
    let dir = temp_dir("honest-b128");
    let file = scenario_file(&dir, "b128.toml", &grid([-40.0, -40.0], 16, 8, 20.0));
    let (report, stderr) = run_json(&["--scenario", file.to_str().unwrap()]);
    assert_accounted(&report, &stderr);
    assert_eq!(report["status"], "not_cleared", "{stderr}");
}

#[test]
fn the_summary_says_the_board_is_not_clear_and_why() {
    // Seven balls of four colours packed in a hexagon, 0.1 mm apart: one region of mixed colours, nothing the cell
    // can pick.
    let out = sorter(&["run", "--scenario", "scenarios/mixed-cluster.toml"]);
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stderr}");
    let first = stdout.lines().next().unwrap_or_default();
    assert!(first.starts_with("stopped, the board is not clear: "), "{stdout}");
    assert!(!first.contains(" 0 left on the board"), "{stdout}");
    assert!(stdout.lines().any(|l| l.starts_with("  a region at (") && l.contains(": ")), "{stdout}");
    assert!(stdout.contains("simulator: 0 of 7 objects in their bins"), "{stdout}");
    assert!(!stderr.contains("; done"), "{stderr}");
}

#[test]
fn overlapping_objects_are_refused_in_files_and_never_claimed_sorted() {
    // A green, a red and a yellow ball overlapping (6 mm apart): impossible on a real table, refused in a file; given
    // to the simulator directly, the first photo shows one object of mixed colours (the fingers meet the others
    // going for it: the simulator counts that), and whatever happens next, the cell never claims one sorted that the
    // simulator does not have in its bin.
    let text = "[[objects]]\ncolor = \"green\"\nboard_mm = [100.0, 40.0]\n\n[[objects]]\ncolor = \"red\"\n\
                board_mm = [106.0, 40.0]\n\n[[objects]]\ncolor = \"yellow\"\nboard_mm = [100.0, 46.0]\n";
    let dir = temp_dir("honest-overlap");
    std::fs::write(dir.join("overlap.toml"), text).unwrap();
    let out = sorter(&["run", "--scenario", dir.join("overlap.toml").to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("`objects[0].board_mm`: objects[0] (a green ball at [100, 40] mm) overlaps objects[1]"),
        "{stderr}"
    );

    let config = config();
    let scenario: Scenario = toml::from_str(text).unwrap();
    let stop = AtomicBool::new(false);
    let mut log = |line: &str| eprintln!("{line}");
    let (report, result) =
        sorter::simulated_cell::run(&config, &scenario, Default::default(), &Default::default(), None, &stop, &mut log)
            .unwrap();
    result.unwrap();
    let report = serde_json::to_value(&report).unwrap();
    assert_accounted(&report, "");
    // Every confirmed drop is one object of that colour into its bin by the simulator's truth; every drop is one
    // object into a bin: what the cell let go of, it accounts for.
    let world = array(&report["world"], "objects");
    let drops = array(&report, "drops");
    let binned = world.iter().filter(|o| o["final"].as_str().unwrap().starts_with("bin:")).count();
    assert_eq!(drops.len(), binned, "{drops:?}\n{world:?}");
    let confirmed = drops.iter().filter(|d| d["verdict"] == "confirmed").count();
    let sorted = array(&report, "objects").iter().filter(|o| o["outcome"] == "sorted").count();
    assert_eq!(confirmed, sorted);
}

#[test]
fn scenario_files_refuse_objects_where_they_cannot_be_naming_each() {
    let dir = temp_dir("honest-places");
    // A board that reaches under the base and to the red bin, for those two rules (the shipped one reaches neither).
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml")).unwrap();
    let near = text.replace("translation_mm = [113, -83, 0]", "translation_mm = [-20, -100, 0]");
    assert_ne!(near, text);
    let near_config = dir.join("near.toml");
    std::fs::write(&near_config, near).unwrap();
    let ball = |x: f64, y: f64| format!("[[objects]]\ncolor = \"red\"\nboard_mm = [{x}, {y}]\n\n");
    let cases: Vec<(&str, String, bool, &str)> = vec![
        (
            "overlap",
            ball(60.0, 60.0) + &ball(10.0, 10.0) + &ball(25.0, 15.0),
            false,
            "`objects[1].board_mm`: objects[1] (a red ball at [10, 10] mm) overlaps objects[2]",
        ),
        (
            "off",
            ball(40.0, 20.0) + &ball(270.0, 20.0),
            false,
            "`objects[1].board_mm`: objects[1] (a red ball at [270, 20] mm) lies off the board by 5.0 mm",
        ),
        (
            "pushed-off",
            ball(40.0, 20.0) + "path_mm = [[40.0, 20.0], [40.0, 200.0]]\nspeed_mm_s = 20.0\n",
            false,
            "objects[0] (a red ball at [40, 20] mm) pushed to [40.0, 116.0] mm lies off the board",
        ),
        (
            "pushed-into",
            ball(40.0, 20.0) + "path_mm = [[40.0, 20.0], [100.0, 20.0]]\nspeed_mm_s = 20.0\n\n" + &ball(90.0, 20.0),
            false,
            "objects[0] (a red ball at [40, 20] mm) pushed to [71.0, 20.0] mm overlaps objects[1]",
        ),
        (
            "base",
            ball(100.0, 20.0),
            true,
            "`objects[0].board_mm`: objects[0] (a red ball at [100, 20] mm) lies under the arm's base",
        ),
        (
            "bin",
            ball(40.0, 20.0) + &ball(265.0, 20.0),
            true,
            "`objects[1].board_mm`: objects[1] (a red ball at [265, 20] mm) lies in bin `red`",
        ),
        (
            "three",
            "[[objects]]\ncolor = \"red\"\nboard_mm = [1.0, 2.0, 3.0]\n".into(),
            false,
            "`objects[0].board_mm`: invalid length 3",
        ),
        (
            "short-point",
            ball(40.0, 20.0) + "path_mm = [[40.0, 20.0], [50.0]]\nspeed_mm_s = 20.0\n",
            false,
            "`objects[0].path_mm[1]`: invalid length 1",
        ),
        (
            "word",
            "[[objects]]\ncolor = \"red\"\nboard_mm = \"middle\"\n".into(),
            false,
            "`objects[0].board_mm`: invalid type",
        ),
        ("missing", "[[objects]]\ncolor = \"red\"\n".into(), false, "`objects[0]`: missing field `board_mm`"),
        (
            "nan",
            "[[objects]]\ncolor = \"red\"\nboard_mm = [nan, 10.0]\n".into(),
            false,
            "`objects[0]`: has a number that is not finite",
        ),
        (
            "one-point",
            ball(40.0, 20.0) + "path_mm = [[40.0, 20.0]]\nspeed_mm_s = 20.0\n",
            false,
            "`objects[0].path_mm`: a path needs at least two points",
        ),
    ];
    for (name, text, near, want) in cases {
        let file = dir.join(format!("{name}.toml"));
        std::fs::write(&file, text).unwrap();
        let mut args = vec!["run", "--scenario", file.to_str().unwrap()];
        if near {
            args = [&["--config", near_config.to_str().unwrap()], args.as_slice()].concat();
        }
        let out = sorter(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{name}: {stderr}");
        assert!(stderr.contains(want), "{name}: {stderr}");
        assert!(out.stdout.is_empty(), "{name}");
        // With --json, the refusal is a report too.
        args.push("--json");
        let out = sorter(&args);
        assert_eq!(out.status.code(), Some(2), "{name}");
        let report: Value = serde_json::from_slice(&out.stdout).expect("a report");
        assert!(report["status"]["failed"].as_str().unwrap().contains(want), "{name}: {report}");
    }
    // The shipped scenarios are all possible.
    for entry in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios")).unwrap() {
        let path = entry.unwrap().path();
        Scenario::load(&path, &config()).unwrap_or_else(|e| panic!("{e}"));
    }
}

/// A config whose calibration and registration are copies of the recorded example's (in `dir`).
fn recorded_config(dir: &Path) -> PathBuf {
    let recorded = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/recorded"));
    for f in ["camera.yml", "extrinsics.yml"] {
        std::fs::copy(recorded.join(f), dir.join(f)).unwrap();
    }
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml")).unwrap();
    let text = text
        .replace("calibration = \"../calib/camera.yml\"", &format!("calibration = {:?}", dir.join("camera.yml")))
        .replace("extrinsics = \"../calib/extrinsics.yml\"", &format!("extrinsics = {:?}", dir.join("extrinsics.yml")));
    let path = dir.join("sorter.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Whether the simulated arm was ever told to do anything: torque on, or a goal written, on any servo.
fn moved(bus: &sorter::sim::servos::SimHandle) -> bool {
    let b = bus.lock();
    (11..=15).any(|id| b.servo(id).unwrap().torque() || b.goal_log(id).is_some_and(|l| !l.is_empty()))
}

#[test]
fn nothing_moves_on_a_registration_that_cannot_be_checked() {
    // The recorded frames show the board with objects on it, hiding corners: the registration cannot be checked.
    let dir = temp_dir("honest-startup");
    let config_file = recorded_config(&dir);
    let config = config_file.to_str().unwrap();
    let bus = sorter::sim::arm_bus(&self::config()).spawn().unwrap();
    let port = bus.path().to_string();
    let base = ["--config", config, "run", "--port", &port, "--camera", "examples/recorded"];

    let out = sorter(&[&base[..], &["--json"]].concat());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    for how in ["clear the board", "--register", "--skip-registration-check", "cannot be checked"] {
        assert!(stderr.contains(how), "{how}: {stderr}");
    }
    let report: Value = serde_json::from_slice(&out.stdout).expect("a report");
    assert!(report["status"]["failed"].as_str().unwrap().contains("--skip-registration-check"), "{report}");
    assert!(!moved(&bus), "the arm was told to move");

    // --register needs the whole, empty board too.
    let out = sorter(&[&base[..], &["--register"]].concat());
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!moved(&bus), "the arm was told to move");
    assert_eq!(
        std::fs::read(dir.join("extrinsics.yml")).unwrap(),
        std::fs::read("examples/recorded/extrinsics.yml").unwrap()
    );

    // Said explicitly, the arm moves (and the run ends when the three recorded frames are used up).
    let out = sorter(&[&base[..], &["--skip-registration-check"]].concat());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("not checked against the camera (--skip-registration-check)"), "{stderr}");
    assert!(moved(&bus), "--skip-registration-check did not let the arm move: {stderr}");
}

#[test]
fn output_folders_are_checked_before_anything_moves() {
    let dir = temp_dir("honest-outputs");
    let config_file = recorded_config(&dir);
    let config = config_file.to_str().unwrap();
    std::fs::write(dir.join("a-file"), "").unwrap();
    let bus = sorter::sim::arm_bus(&self::config()).spawn().unwrap();
    let port = bus.path().to_string();
    let under_file = dir.join("a-file").join("pictures");
    let cases = [
        ("examples/recorded", "holds the inputs (examples/recorded among them)"),
        (under_file.to_str().unwrap(), "cannot create the folder"),
    ];
    for (folder, want) in cases {
        let args = ["--config", config, "run", "--port", &port, "--camera", "examples/recorded"];
        let out = sorter(&[&args[..], &["--skip-registration-check", "--annotate", folder, "--json"]].concat());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{folder}: {stderr}");
        assert!(stderr.contains("--annotate") && stderr.contains(folder) && stderr.contains(want), "{stderr}");
        let report: Value = serde_json::from_slice(&out.stdout).expect("a report");
        assert!(report["status"]["failed"].as_str().unwrap().contains(want), "{report}");
        assert!(!moved(&bus), "{folder}: the arm was told to move");
    }
    // The simulated cell checks its folder before it starts too.
    let out = sorter(&["run", "--annotate", under_file.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot create the folder"));
    let recorded = std::fs::read_dir("examples/recorded").unwrap().count();
    assert_eq!(recorded, 5, "something was written among the recorded frames");
}

#[test]
fn run_json_prints_a_report_when_the_start_fails() {
    // The simulated cell with servo 13 silent: the connection fails, and the simulator's account is still there.
    let out = sorter(&["run", "--json", "--scenario", "scenarios/three.toml", "--faults", "silent=13"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    let report: Value = serde_json::from_slice(&out.stdout).expect("a report");
    let why = report["status"]["failed"].as_str().unwrap();
    assert!(why.contains("connecting to the simulated arm") && why.contains("13"), "{why}");
    assert!(array(&report, "passes").is_empty() && report["left"].is_null(), "{report}");
    assert_eq!(report["violations"], 0);
    let world = array(&report["world"], "objects");
    assert!(world.len() == 3 && world.iter().all(|o| o["final"] == "board"), "{world:?}");

    // The real cell: a camera that cannot be opened, and a calibration that is not there.
    let dir = temp_dir("honest-start");
    let config_file = recorded_config(&dir);
    let missing = std::fs::read_to_string(&config_file).unwrap().replace("camera.yml", "missing.yml");
    std::fs::write(dir.join("missing.toml"), missing).unwrap();
    let bus = sorter::sim::arm_bus(&config()).spawn().unwrap();
    let port = bus.path().to_string();
    let cases = [
        (config_file.clone(), "/nonexistent/camera", 2, "camera /nonexistent/camera"),
        (dir.join("missing.toml"), "examples/recorded", 2, "missing.yml"),
    ];
    for (config, camera, code, want) in cases {
        let args = ["--config", config.to_str().unwrap(), "run", "--port", &port, "--camera", camera, "--json"];
        let out = sorter(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "{stderr}");
        let report: Value = serde_json::from_slice(&out.stdout).expect("a report");
        assert!(report["status"]["failed"].as_str().unwrap().contains(want), "{report}");
        assert!(!moved(&bus));
    }
}
