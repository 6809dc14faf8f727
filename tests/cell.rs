//! The whole cell on the simulator, through the binary as a user runs it: `sorter run --json` on scenarios, judged
//! by the simulator's own account of where every object ended up and by its safety monitor.

mod common;

use serde_json::Value;
use std::sync::RwLock;

/// The runs are real-time control loops that leave most of a core idle (about 0.45 core each): they run side by
/// side as the test harness schedules them (one per core), except those whose figures depend on the machine (the
/// one that loads every core, and following a moving ball from photos), which run alone so that they measure what
/// they say.
static CORES: RwLock<()> = RwLock::new(());

/// How a run shares the machine.
#[derive(Clone, Copy, PartialEq)]
enum Load {
    /// Beside another run.
    Shared,
    /// Alone.
    Alone,
    /// Alone, on a busy machine (`scripts/busy`: two busy loops a core, 2 GB kept touched, a file written).
    Busy,
}

fn run(args: &[&str]) -> (Value, String) {
    run_loaded(args, Load::Shared)
}

/// `sorter run --json` with `args`, sharing the machine as `load` says.
fn run_loaded(args: &[&str], load: Load) -> (Value, String) {
    let _alone = (load != Load::Shared).then(|| CORES.write().unwrap_or_else(|p| p.into_inner()));
    let _shared = (load == Load::Shared).then(|| CORES.read().unwrap_or_else(|p| p.into_inner()));
    let mut command = common::sorter_command();
    if load == Load::Busy {
        let sorter = command.get_program().to_owned();
        command = std::process::Command::new("scripts/busy");
        command.current_dir(env!("CARGO_MANIFEST_DIR")).env_remove("SORTER_CONFIG").arg(sorter);
    }
    let out = command.args(["run", "--json"]).args(args).output().expect("run sorter");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{args:?}: {stderr}");
    (serde_json::from_slice(&out.stdout).expect("one JSON document"), stderr)
}

/// config/sorter.toml with `from` replaced by `to`, written to a file of its own (its path).
fn config_with(name: &str, from: &str, to: &str) -> common::TempFile {
    let text = std::fs::read_to_string("config/sorter.toml").unwrap();
    let changed = text.replace(from, to);
    assert_ne!(changed, text, "{from}");
    let path = common::temp_dir(name).file("sorter.toml");
    std::fs::write(&path, changed).unwrap();
    path
}

/// The shipped scenario `name` with `line` put before its tables, in a folder `folder` of its own.
fn scenario_with(folder: &str, name: &str, line: &str) -> common::TempFile {
    let text = std::fs::read_to_string(format!("scenarios/{name}.toml")).unwrap();
    let path = common::temp_dir(folder).file(&format!("{name}.toml"));
    std::fs::write(&path, format!("{line}\n{text}")).unwrap();
    path
}

/// The config with one colour per photo (`cell.order = "color"`), in a folder `name` of its own.
fn by_color(name: &str) -> common::TempFile {
    config_with(name, "order = \"travel\"", "order = \"color\"")
}

fn objects(report: &Value, key: &str) -> Vec<Value> {
    report[key].as_array().unwrap_or_else(|| panic!("no {key} in {report}")).clone()
}

/// Every world object in its expected bin except those listed (by world id), zero violations, the controller
/// reporting as sorted exactly what the simulator has in the right bins, and the run done only if the board is clear.
fn check(report: &Value, stderr: &str, not_binned: &[usize]) {
    let status = if not_binned.is_empty() { "done" } else { "not_cleared" };
    assert_eq!(report["status"], status, "{stderr}");
    assert_eq!(report["violations"], 0, "{}", report["violation_details"]);
    assert_eq!(report["world"]["finger_collisions"], 0, "{}", report["world"]["finger_collision_details"]);
    let world = objects(&report["world"], "objects");
    let mut binned = 0;
    for o in &world {
        let id = o["id"].as_u64().unwrap() as usize;
        let want = format!("bin:{}", o["expected_bin"].as_str().unwrap());
        if not_binned.contains(&id) {
            assert_eq!(o["final"], "board", "{o}");
        } else {
            assert_eq!(o["final"], want.as_str(), "{o}\n{stderr}");
            assert_eq!(o["was_held"], true);
            binned += 1;
        }
    }
    let sorted = objects(report, "objects").iter().filter(|o| o["outcome"] == "sorted").count();
    assert_eq!(sorted, binned, "the controller's sorted count vs the simulator's bins\n{stderr}");
    assert!(report["elapsed_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn the_default_scenario_is_sorted() {
    let (report, stderr) = run(&[]);
    // The first line names the config (the repository's own, found in the working directory), the next the cell.
    let mut lines = stderr.lines();
    assert_eq!(lines.next(), Some("sorter: config config/sorter.toml (in the working directory)"), "{stderr}");
    assert!(lines.next().is_some_and(|l| l.starts_with("sorter: running the simulated cell")), "{stderr}");
    check_default(&report, &stderr);
    // The photos after the drops are taken over a bin, out of the board's view; only where the arm starts parks.
    let passes = objects(&report, "passes");
    let photos = &report["pass_photos"];
    assert_eq!(photos["parked"].as_u64().unwrap() + photos["in_place"].as_u64().unwrap(), passes.len() as u64);
    assert!(photos["in_place"].as_u64().unwrap() >= 2, "{photos}");
    let rate = report["sorted_per_min"].as_f64().unwrap();
    eprintln!("default scenario: {rate:.1} objects/min, time {}, photos {photos}", report["time_s"]);
}

/// The default scenario sorted, in the passes it takes: the first pass picks all seven objects its photo shows,
/// whatever their colours (least travel first), none skipped; the one put down later is picked after the next
/// photo, and the cell stops after the configured empty photos.
fn check_default(report: &Value, stderr: &str) {
    check(report, stderr, &[]);
    assert_eq!(objects(&report["world"], "objects").len(), 8);
    let passes = objects(report, "passes");
    let attempted = |p: &Value| p["attempted"].as_array().unwrap().len();
    assert_eq!((attempted(&passes[0]), attempted(&passes[1])), (7, 1), "{stderr}");
    assert!(passes.iter().all(|p| p["color"].is_null()));
    assert!(passes.iter().filter(|p| attempted(p) == 0).count() >= 2);
    assert!(!stderr.contains(": skipped,"), "{stderr}");
    // Nothing stands still in it but what the cell picks: every grasp was planned around objects that were there.
    let xy = |p: &Value| [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()];
    let seen: Vec<[f64; 2]> = objects(report, "objects").iter().map(|o| xy(&o["robot_mm"])).collect();
    for o in objects(report, "objects") {
        for n in o["attempts"].as_array().unwrap().iter().flat_map(|a| a["neighbours_mm"].as_array().unwrap()) {
            let n = xy(n);
            let real = seen.iter().any(|p| (p[0] - n[0]).hypot(p[1] - n[1]) < 10.0);
            assert!(real, "the grasp of {o} was planned around {n:?}, where nothing was\n{stderr}");
        }
    }
}

/// A camera kept waiting 0.3 s between being asked for a photo and taking it (a busy laptop): many photos are of a
/// ball being carried over the board, which seen from above, partly hidden by the fingers, lands on the board where
/// no ball is, and not round. None of them is taken for a ball in the way of the next pick.
#[test]
fn the_default_scenario_is_sorted_with_a_lagging_camera() {
    let scenario = scenario_with("cell-lag", "demo", "camera_lag_s = 0.3");
    let (report, stderr) = run(&["--scenario", scenario.to_str().unwrap()]);
    check_default(&report, &stderr);
}

#[test]
fn ten_balls_spread_over_the_board_are_sorted() {
    let (report, stderr) = run(&["--scenario", "scenarios/spread.toml"]);
    check(&report, &stderr, &[]);
    assert_eq!(objects(&report["world"], "objects").len(), 10);
    let rate = report["sorted_per_min"].as_f64().unwrap();
    eprintln!("spread: {rate:.1} objects/min, time {}, photos {}", report["time_s"], report["pass_photos"]);
}

#[test]
fn balls_added_while_it_works_are_found_and_sorted() {
    let (report, stderr) = run(&["--scenario", "scenarios/added.toml"]);
    check(&report, &stderr, &[]);
    let seen_late = objects(&report, "objects").iter().filter(|o| o["first_seen"].as_u64().unwrap() > 1).count();
    assert_eq!(seen_late, 2, "the two late balls are first seen after the first photo\n{stderr}");
}

#[test]
fn an_unreachable_ball_is_skipped_with_the_reason() {
    // With the hand held straight down, the far corner is out of reach.
    let config = config_with("cell-strict", "min_grasp_pitch_deg = 45.0", "min_grasp_pitch_deg = 90.0");
    let (report, stderr) = run(&["--config", config.to_str().unwrap(), "--scenario", "scenarios/far-corner.toml"]);
    check(&report, &stderr, &[0]);
    let skipped: Vec<Value> = objects(&report, "objects").into_iter().filter(|o| o["outcome"] == "skipped").collect();
    assert_eq!(skipped.len(), 1, "{stderr}");
    assert!(skipped[0]["reason"].as_str().unwrap().contains("unreachable"), "{}", skipped[0]);
    assert_eq!(skipped[0]["color"], "green");
    // The default config tilts the hand and reaches it.
    let (report, stderr) = run(&["--scenario", "scenarios/far-corner.toml"]);
    check(&report, &stderr, &[]);
    let tilted = objects(&report, "objects")
        .iter()
        .filter(|o| o["color"] == "green")
        .map(|o| o["attempts"][0]["pitch_deg"].as_f64().unwrap())
        .next()
        .unwrap();
    assert!(tilted < 90.0, "{tilted}");
}

/// Also the per-colour order (`cell.order = "color"`), on the same short run: one pass per colour, in the config's
/// order.
#[test]
fn bus_faults_are_ridden_out() {
    let config = by_color("cell-faults");
    let faults = "drop=0.001,corrupt=0.001,seed=7";
    let (report, stderr) =
        run(&["--config", config.to_str().unwrap(), "--scenario", "scenarios/three.toml", "--faults", faults]);
    check(&report, &stderr, &[]);
    let colors: Vec<&str> = report["passes"].as_array().unwrap().iter().filter_map(|p| p["color"].as_str()).collect();
    assert_eq!(colors, ["red", "orange", "green"], "{stderr}");
    let faults = &report["faults"];
    assert!(faults["dropped"].as_u64().unwrap() + faults["corrupted"].as_u64().unwrap() > 20, "{faults}");
}

/// A noisy bus, half a percent of the bytes dropped and half a percent corrupted each way (about a third of the
/// replies spoilt): the default scenario is still sorted completely, with no violation, the faults really injected.
/// (At the --help example's 1% each way, about half the replies are spoilt and a status is occasionally lost for
/// the whole Bus Watchdog window, which stops the arm as it must; 10 of 10 runs sorted all the same when measured.)
#[test]
fn realtime_the_default_scenario_is_sorted_through_a_noisy_bus() {
    let (report, stderr) = run(&["--faults", "drop=0.005,corrupt=0.005,seed=3"]);
    check(&report, &stderr, &[]);
    assert_eq!(objects(&report["world"], "objects").len(), 8);
    let faults = &report["faults"];
    assert!(faults["dropped"].as_u64().unwrap() > 1000 && faults["corrupted"].as_u64().unwrap() > 1000, "{faults}");
}

/// On a busy machine (two busy loops a core, 2 GB kept touched, a file written continuously) the default scenario
/// is sorted with no violation (the default config: the loop at ordinary priority); with `servos.realtime` on and a
/// real-time priority permitted, no cycle later than a quarter of the Bus Watchdog window and 99% within 5 ms.
#[test]
fn realtime_the_default_scenario_is_sorted_on_a_busy_machine() {
    let (report, stderr) = run_loaded(&[], Load::Busy);
    check(&report, &stderr, &[]);
    assert_eq!(objects(&report["world"], "objects").len(), 8);
    let control = &report["control"];
    if control["priority"].as_str().is_some_and(|p| p.starts_with("real-time")) {
        assert_eq!(control["late_over_alarm"], 0, "{control}");
        assert!(control["late_p99_ms"].as_f64().unwrap() <= 5.0, "{control}");
    }
}

#[test]
fn a_pushed_ball_is_followed_closely_then_sorted() {
    // One colour per photo: the red balls first, while the green one is pushed (the least-travel order would pick
    // the green one first, before it moves).
    let config = by_color("cell-pushed");
    let (report, stderr) =
        run_loaded(&["--config", config.to_str().unwrap(), "--scenario", "scenarios/pushed.toml"], Load::Alone);
    check(&report, &stderr, &[]);
    // The simulator's own account of the hand against the ball while the cell followed it (35 mm/s).
    let t = &report["tracking"];
    assert!(t.is_object(), "the cell never followed the ball\n{stderr}");
    let (mean, max, samples) =
        (t["mean_error_mm"].as_f64().unwrap(), t["max_error_mm"].as_f64().unwrap(), t["samples"].as_u64().unwrap());
    // README's figures, measured on the quiet development machine: mean 1.6 mm, max 11.3 mm (at the path's corner);
    // checked at about 2.5 times that.
    assert!(mean <= 4.0, "mean {mean} mm\n{stderr}");
    assert!(max <= 25.0, "max {max} mm\n{stderr}");
    assert!(samples >= 50, "followed for only {samples} samples\n{stderr}");
    let follows = objects(&report, "follows");
    assert_eq!(follows.len(), 1, "{stderr}");
    let f = &follows[0];
    assert_eq!(f["ended"], "still");
    // The cell's own account (the hand when each photo was taken against where it showed the ball) agrees with the
    // simulator's.
    let told = f["mean_error_mm"].as_f64().unwrap();
    assert!((told - mean).abs() <= 2.0, "the cell says {told:.1} mm, the simulator {mean:.1} mm\n{stderr}");
    // It followed from photos (how many per second depends on the machine's load: printed, not asserted).
    assert!(f["photo_rate_hz"].as_f64().unwrap() > 0.0, "{f}");
    eprintln!(
        "tracking: mean {mean:.1} mm, max {max:.1} mm over {samples} samples; latency {:.0} ms (max {:.0}), {:.1} photos/s",
        f["latency_ms_mean"].as_f64().unwrap(),
        f["latency_ms_max"].as_f64().unwrap(),
        f["photo_rate_hz"].as_f64().unwrap()
    );
}

#[test]
fn cubes_and_caps_are_sorted_and_a_block_too_wide_is_reported() {
    let (report, stderr) = run(&["--scenario", "scenarios/objects.toml"]);
    check(&report, &stderr, &[2]);
    let controller = objects(&report, "objects");
    let wide: Vec<&Value> = controller.iter().filter(|o| o["outcome"] == "skipped").collect();
    assert_eq!(wide.len(), 1, "{stderr}");
    assert_eq!((&wide[0]["color"], &wide[0]["kind"]), (&Value::from("yellow"), &Value::from("object")));
    assert!(wide[0]["reason"].as_str().unwrap().contains("too wide"), "{}", wide[0]);
    let world = objects(&report["world"], "objects");
    for kind in ["cube", "cylinder"] {
        assert!(world
            .iter()
            .any(|o| o["kind"] == kind && o["final"] == format!("bin:{}", o["expected_bin"].as_str().unwrap())));
    }
}

#[test]
fn grabbing_without_the_crowding_check_makes_the_fingers_hit_neighbours() {
    // The simulator sees what the check prevents: with it off, the fingers land on the touching red and green.
    let config = config_with("blind", "grasp_attempts = 2", "grasp_attempts = 2\ncheck_neighbours = false");
    let (report, stderr) = run(&["--config", config.to_str().unwrap(), "--scenario", "scenarios/crowded.toml"]);
    assert_eq!(report["violations"], 0, "{}", report["violation_details"]);
    let hits = objects(&report["world"], "finger_collision_details");
    assert!(!hits.is_empty(), "no finger collision while grabbing blindly\n{stderr}");
    assert_eq!(report["world"]["finger_collisions"].as_u64(), Some(hits.len() as u64));
    // The neighbours met are the touching red (0) and green (1), first while the hand went for the other (later a
    // shoved one may be met again where the hand went for it as seen before).
    for h in &hits {
        assert!(h["object"].as_u64().unwrap() <= 1, "{h}");
    }
    let (first, grasping) = (hits[0]["object"].as_u64(), hits[0]["grasping"].as_u64());
    assert!(grasping.is_some_and(|g| g <= 1 && Some(g) != first), "{}", hits[0]);
}

/// A report's point (mm), horizontally.
fn point(v: &Value) -> [f64; 2] {
    v.as_array().map(|a| [0, 1].map(|k| a[k].as_f64().unwrap())).unwrap()
}

/// The horizontal distance (mm) between two points.
fn apart(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The cell's pushes against the simulator's: each push of the report is one contact of the closed fingers with
/// that ball in the world, which moved no other object and left the ball within 3 mm of where the push was planned
/// to leave it (the room the cell keeps when it picks the ball right after the push); the photo after, if it came
/// before the ball was picked, saw it within 5 mm of there. The number of pushes.
fn check_pushes(report: &Value, stderr: &str) -> usize {
    let pushes = objects(report, "pushes");
    let world = objects(&report["world"], "pushes");
    assert_eq!(pushes.len(), world.len(), "the cell's pushes against the world's\n{world:?}\n{stderr}");
    for (p, w) in pushes.iter().zip(&world) {
        assert_eq!(w["shoved"].as_array().map(Vec::len), Some(0), "a push moved another object: {w}");
        let to = point(&p["to_mm"]);
        assert!(apart(to, point(&w["to_mm"])) < 3.0, "pushed elsewhere than planned: {p}\n{w}");
        if !p["seen_mm"].is_null() {
            assert!(apart(to, point(&p["seen_mm"])) < 5.0, "seen elsewhere than planned: {p}");
        }
    }
    pushes.len()
}

#[test]
fn touching_balls_are_sorted_when_the_fingers_fit_and_pushed_apart_when_not() {
    let (report, stderr) = run(&["--scenario", "scenarios/crowded.toml"]);
    // Red and green block each other's fingers: one is pushed away, then both are sorted.
    check(&report, &stderr, &[]);
    assert_eq!(check_pushes(&report, &stderr), 1, "{stderr}");
    // The oranges 34 mm apart are both picked at once: the fingers open to the ball plus the clearance, not fully
    // (fully open, the first one tried is skipped for the other).
    assert!(!stderr.lines().any(|l| l.contains("orange") && l.contains("skipped")), "{stderr}");
    assert!(objects(&report, "passes").len() < 10, "the cell kept photographing\n{stderr}");
}

/// Where each push of the report left its ball against where it was planned to (mm, horizontal).
fn landing_errors_mm(report: &Value) -> Vec<f64> {
    let world = objects(&report["world"], "pushes");
    objects(report, "pushes").iter().zip(&world).map(|(p, w)| apart(point(&p["to_mm"]), point(&w["to_mm"]))).collect()
}

/// On a slick board (balls slow by themselves at 60 mm/s^2, the simulator's default being 300) the shipped push,
/// braking at 185 mm/s^2, leaves the pushed ball rolling on past where it was planned to stop; with
/// `cell.push_brake_mm_s2` set under what the board does, the pushes land where planned and the board is cleared.
#[test]
fn on_a_slick_board_pushed_balls_roll_on_unless_the_push_brakes_as_gently_as_the_board() {
    let slick = scenario_with("cell-slick", "crowded", "roll_decel_mm_s2 = 60.0");
    let (report, stderr) = run(&["--scenario", slick.to_str().unwrap()]);
    let off = landing_errors_mm(&report);
    assert!(off.iter().any(|&e| e > 5.0), "every push landed within 5 mm of its plan: {off:?}\n{stderr}");
    let gentle = config_with("gentle", "push_brake_mm_s2 = 185.0", "push_brake_mm_s2 = 36.0");
    let (report, stderr) = run(&["--config", gentle.to_str().unwrap(), "--scenario", slick.to_str().unwrap()]);
    check(&report, &stderr, &[]);
    assert_eq!(check_pushes(&report, &stderr), 1, "{stderr}");
}

#[test]
fn groups_of_touching_balls_are_cleared_with_no_finger_touching_a_neighbour() {
    // Pairs in both directions and askew, and a row of four across the closing direction, on one board.
    let (report, stderr) = run(&["--scenario", "scenarios/crowd-groups.toml"]);
    check(&report, &stderr, &[]);
    let pushes = check_pushes(&report, &stderr);
    assert!((1..=6).contains(&pushes), "{pushes} pushes\n{stderr}");
}

#[test]
fn triangles_of_touching_balls_with_a_corner_along_the_reach_are_cleared() {
    let (report, stderr) = run(&["--scenario", "scenarios/triangle.toml"]);
    check(&report, &stderr, &[]);
    // Each corner ball is picked with its grasp point moved 2 mm out of the triangle along the reach; of the pair
    // left, one is pushed away from the other, which is then picked at its centre.
    assert_eq!(check_pushes(&report, &stderr), 2, "{stderr}");
    let pushed: Vec<u64> = objects(&report, "pushes").iter().map(|p| p["object"].as_u64().unwrap()).collect();
    let objects = objects(&report, "objects");
    assert!(objects.iter().all(|o| o["attempts"].as_array().map(Vec::len) == Some(1)), "{stderr}");
    let mut shifts: Vec<f64> = objects
        .iter()
        .filter(|o| !pushed.contains(&o["id"].as_u64().unwrap()))
        .map(|o| o["attempts"][0]["shift_mm"].as_f64().unwrap())
        .collect();
    shifts.sort_by(f64::total_cmp);
    assert_eq!(shifts, [-2.0, 0.0, 0.0, 2.0], "{stderr}");
}

#[test]
fn a_cluster_of_five_a_ball_against_a_cube_and_a_ball_pushed_against_another_are_cleared() {
    // With the crowding check off, the fingers hit a neighbour in each of these groups (measured: five contacts).
    let (report, stderr) = run(&["--scenario", "scenarios/crowd-shapes.toml"]);
    check(&report, &stderr, &[]);
    let pushes = check_pushes(&report, &stderr);
    assert!((1..=8).contains(&pushes), "{pushes} pushes\n{stderr}");
}
