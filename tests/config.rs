//! Loading the shipped config, and every refusal naming its key.

mod common;

use sorter::config::{Config, ConfigError};
use std::path::Path;
use toml::Value;

const SHIPPED: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml");

fn shipped() -> Value {
    std::fs::read_to_string(SHIPPED).unwrap().parse::<Value>().unwrap()
}

/// Parse the shipped config after `edit`, expecting a refusal; returns it.
fn refused(edit: impl FnOnce(&mut Value)) -> ConfigError {
    let mut v = shipped();
    edit(&mut v);
    let text = toml::to_string(&v).unwrap();
    Config::parse(&text, Path::new("test.toml")).expect_err("config should be refused")
}

fn at<'a>(v: &'a mut Value, path: &[&str]) -> &'a mut Value {
    path.iter().fold(v, |v, k| match k.parse::<usize>() {
        Ok(i) => &mut v.as_array_mut().unwrap()[i],
        Err(_) => v.get_mut(*k).unwrap_or_else(|| panic!("no key {k}")),
    })
}

fn assert_names(e: &ConfigError, key: &str, reason_has: &str) {
    let msg = e.to_string();
    assert_eq!(e.key, key, "{msg}");
    assert!(msg.contains(&format!("`{key}`")), "{msg}");
    assert!(msg.contains(reason_has), "{msg}");
    assert!(msg.starts_with("test.toml"), "{msg}");
}

#[test]
fn the_shipped_config_loads_and_describes_the_reports_cell() {
    let c = Config::load(Path::new(SHIPPED)).unwrap();
    assert_eq!(c.board.inner_corners, [10, 4]);
    assert_eq!(c.board.square_mm, 25.0);
    assert_eq!(c.objects.ball_radius_mm, 10.0);
    let names: Vec<_> = c.colors.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["red", "orange", "yellow", "green"]);
    assert_eq!((c.servos.joint_ids, c.servos.gripper_id, c.servos.baud), ([11, 12, 13, 14], 15, 1_000_000));
    let t = c.robot_from_board();
    // Board origin at (113, -83, 0); board x runs along robot y, board y along robot x, board z down.
    let p = t * nalgebra::Point3::new(25.0, 50.0, 10.0);
    assert!((p.coords - nalgebra::Vector3::new(163.0, -58.0, -10.0)).norm() < 1e-9, "{p}");
    assert_eq!(c.kinematics(), sorter::kinematics::Kinematics { limits: c.kinematics().limits, ..Default::default() });
}

#[test]
fn unknown_keys_are_refused_by_name() {
    let e = refused(|v| {
        at(v, &["arm", "links"]).as_table_mut().unwrap().insert("elbow_mm".into(), Value::Float(1.0));
    });
    assert!(e.reason.contains("unknown field `elbow_mm`"), "{e}");
    assert_eq!(e.key, "arm.links.elbow_mm", "{e}");
    let e = refused(|v| {
        v.as_table_mut().unwrap().insert("extra".into(), Value::Table(Default::default()));
    });
    assert!(e.to_string().contains("unknown field `extra`"), "{e}");
}

#[test]
fn wrong_types_are_refused_by_key() {
    let e = refused(|v| *at(v, &["board", "square_mm"]) = Value::String("25".into()));
    assert_names(&e, "board.square_mm", "invalid type");
    let e = refused(|v| *at(v, &["servos", "joint_ids", "2"]) = Value::Float(13.5));
    assert_names(&e, "servos.joint_ids[2]", "invalid type");
    let e = refused(|v| {
        at(v, &["motion"]).as_table_mut().unwrap().remove("control_rate_hz");
    });
    assert!(e.to_string().contains("missing field `control_rate_hz`"), "{e}");
}

#[test]
fn joint_limits_out_of_order_are_refused() {
    let e = refused(|v| *at(v, &["arm", "joint_min_deg", "2"]) = Value::Float(100.0));
    assert_names(&e, "arm.joint_min_deg[2]", "limits out of order");
}

#[test]
fn hsv_values_out_of_range_are_refused() {
    let e = refused(|v| *at(v, &["colors", "1", "hsv", "0", "3"]) = Value::Integer(200));
    assert_names(&e, "colors[1].hsv[0][3]", "hue 200");
    let e = refused(|v| *at(v, &["colors", "2", "hsv", "0", "1"]) = Value::Integer(-1));
    assert_names(&e, "colors[2].hsv[0][1]", "saturation -1");
    let e = refused(|v| *at(v, &["colors", "0", "hsv", "0", "0"]) = Value::Integer(30));
    assert_names(&e, "colors[0].hsv[0]", "low bound 30 is above high bound");
}

#[test]
fn an_improper_rotation_is_refused() {
    // The report's own matrix: determinant -1.
    let e = refused(|v| *at(v, &["board", "robot_from_board", "rotation", "2", "2"]) = Value::Integer(1));
    assert_names(&e, "board.robot_from_board.rotation", "determinant -1");
    let e = refused(|v| *at(v, &["board", "robot_from_board", "rotation", "0", "1"]) = Value::Float(1.1));
    assert_names(&e, "board.robot_from_board.rotation", "not");
}

#[test]
fn a_bin_out_of_reach_with_the_gripper_down_is_refused() {
    let e = refused(|v| {
        *at(v, &["bins", "red", "position_mm"]) =
            Value::Array(vec![Value::Integer(0), Value::Integer(300), Value::Integer(40)])
    });
    assert_names(&e, "bins.red.position_mm", "cannot reach this bin with the gripper pointing down");
    assert!(e.reason.contains("254.2 mm"), "{e}");
}

#[test]
fn other_refusals_name_their_keys() {
    let e = refused(|v| *at(v, &["colors", "3", "bin"]) = Value::String("blue".into()));
    assert_names(&e, "colors[3].bin", "bin `blue`");
    let e = refused(|v| *at(v, &["motion", "speed_deg_s", "1"]) = Value::Float(400.0));
    assert_names(&e, "motion.speed_deg_s[1]", "hard limit");
    let e = refused(|v| *at(v, &["servos", "baud"]) = Value::Integer(12345));
    assert_names(&e, "servos.baud", "not an XM430 baud rate");
    let e = refused(|v| *at(v, &["servos", "gripper_id"]) = Value::Integer(11));
    assert_names(&e, "servos.joint_ids", "repeat");
    let e = refused(|v| *at(v, &["motion", "park_deg", "2"]) = Value::Float(120.0));
    assert_names(&e, "motion.park_deg", "outside the joint limits");
    let e = refused(|v| *at(v, &["gripper", "open_deg"]) = Value::Float(60.0));
    assert_names(&e, "gripper.open_deg", "below gripper.closed_deg");
}

#[test]
fn a_missing_file_is_named() {
    let e = Config::load(Path::new("/nonexistent/sorter.toml")).unwrap_err();
    assert!(e.to_string().starts_with("/nonexistent/sorter.toml: no such file"), "{e}");
}

#[test]
fn values_that_would_break_safety_later_are_refused_now() {
    let e = refused(|v| *at(v, &["arm", "min_height_mm"]) = Value::Float(f64::NAN));
    assert_names(&e, "arm.min_height_mm", "must be -100..=200 mm, got NaN");
    let e = refused(|v| *at(v, &["servos", "watchdog_ms"]) = Value::Integer(20));
    assert_names(&e, "servos.watchdog_ms", "too short for motion.control_rate_hz");
    let e = refused(|v| *at(v, &["gripper", "open_deg"]) = Value::Float(-178.0));
    assert_names(&e, "gripper.open_deg", "5 deg margin");
}

#[test]
fn a_camera_resolution_of_zero_is_refused() {
    let e = refused(|v| *at(v, &["camera", "width"]) = Value::Integer(0));
    assert_names(&e, "camera.width", "not a camera resolution");
}

#[test]
fn scenarios_are_checked_against_the_config() {
    let c = Config::load(Path::new(SHIPPED)).unwrap();
    let dir = common::temp_dir("scenario");
    let check = |text: &str| {
        let p = dir.join("s.toml");
        std::fs::write(&p, text).unwrap();
        sorter::sim::scenario::Scenario::load(&p, &c)
    };
    let demo = sorter::sim::scenario::Scenario::load(
        Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/demo.toml")),
        &c,
    );
    assert!(demo.unwrap().objects.len() >= 8);
    let e = check("[[objects]]\ncolor = \"purple\"\nboard_mm = [0.0, 0.0]\n").unwrap_err();
    assert!(e.key == "objects[0].color" && e.reason.contains("not configured"), "{e}");
    let e = check("[[objects]]\ncolor = \"red\"\nboard_mm = [0.0, 0.0]\nspeed_mm_s = 30.0\n").unwrap_err();
    assert!(e.key == "objects[0].speed_mm_s", "{e}");
    let e = check(
        "[[objects]]\ncolor = \"red\"\nboard_mm = [0.0, 0.0]\npath_mm = [[5.0, 5.0], [50.0, 5.0]]\nspeed_mm_s = 30.0\n",
    )
    .unwrap_err();
    assert!(e.key == "objects[0].path_mm", "{e}");
    let e = check("[[objects]]\ncolor = \"red\"\nkind = \"duck\"\nboard_mm = [0.0, 0.0]\n").unwrap_err();
    assert!(e.key == "objects[0].kind", "{e}");
    let e = check("camera_lag_s = 2.5\n[[objects]]\ncolor = \"red\"\nboard_mm = [0.0, 0.0]\n").unwrap_err();
    assert!(e.key == "camera_lag_s" && e.reason.contains("not within 0..=1"), "{e}");
    let e = check("roll_decel_mm_s2 = 0.0\n[[objects]]\ncolor = \"red\"\nboard_mm = [0.0, 0.0]\n").unwrap_err();
    assert!(e.key == "roll_decel_mm_s2" && e.reason.contains("not within 10..=10000"), "{e}");
    let s = check("[[objects]]\ncolor = \"red\"\nboard_mm = [0.0, 0.0]\npath_mm = [[0.0, 0.0], [30.0, 40.0]]\nspeed_mm_s = 10.0\nmove_after_s = 1.0\n").unwrap();
    let o = &s.objects[0];
    assert_eq!(o.board_position_at(0.5), Some([0.0, 0.0]));
    let p = o.board_position_at(3.5).unwrap();
    assert!((p[0] - 15.0).abs() < 1e-9 && (p[1] - 20.0).abs() < 1e-9, "{p:?}");
    assert_eq!(o.board_position_at(100.0), Some([30.0, 40.0]));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn cell_and_tracking_settings_are_checked() {
    let e = refused(|v| *at(v, &["cell", "approach_mm"]) = Value::Float(-5.0));
    assert_names(&e, "cell.approach_mm", "must be above 0 and at most 200 mm, got -5");
    let e = refused(|v| *at(v, &["cell", "push_brake_mm_s2"]) = Value::Float(0.0));
    assert_names(&e, "cell.push_brake_mm_s2", "must be above 0 and at most 2000 mm/s^2, got 0");
    let e = refused(|v| *at(v, &["tracking", "still_s"]) = Value::Float(0.0));
    assert_names(&e, "tracking.still_s", "must be above 0 and at most 60 s, got 0");
    let e = refused(|v| *at(v, &["cell", "min_grasp_pitch_deg"]) = Value::Float(120.0));
    assert_names(&e, "cell.min_grasp_pitch_deg", "0..90");
    let e = refused(|v| {
        at(v, &["colors", "0"]).as_table_mut().unwrap().insert("object_height_mm".into(), Value::Float(-1.0));
    });
    assert_names(&e, "colors[0].object_height_mm", "must be above 0");
    // A colour's own object height, or the default.
    let mut v = shipped();
    at(&mut v, &["colors", "1"]).as_table_mut().unwrap().insert("object_height_mm".into(), Value::Float(30.0));
    let c = Config::parse(&toml::to_string(&v).unwrap(), Path::new("test.toml")).unwrap();
    assert_eq!((c.object_height_mm("red"), c.object_height_mm("orange")), (20.0, 30.0));
}
