//! The `sorter` binary as a user runs it: output, JSON contracts, exit statuses.

mod common;

use common::sorter;
use serde_json::Value;

fn json(args: &[&str]) -> Value {
    let out = sorter(args);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("one JSON document on stdout")
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

#[test]
fn kin_fk_prints_the_init_pose() {
    let out = sorter(&["kin", "fk", "0", "0", "0", "0"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("position  (281.400, 0.000, 224.326) mm"), "{text}");
    let v = json(&["kin", "fk", "0", "0", "0", "0", "--json"]);
    let p = floats(&v["position_mm"]);
    assert!((p[0] - 281.4).abs() < 1e-9 && p[1].abs() < 1e-9 && (p[2] - 224.326).abs() < 1e-9);
    assert_eq!(v["pitch_deg"].as_f64().unwrap(), 0.0);
    assert_eq!(v["transform"].as_array().unwrap().len(), 4);
}

#[test]
fn negative_numbers_are_ordinary_arguments() {
    let v = json(&["kin", "fk", "-30", "10", "0", "0", "--json"]);
    let p = floats(&v["position_mm"]);
    assert!(p[1] < -100.0, "{p:?}");
    assert!((v["pitch_deg"].as_f64().unwrap() - 10.0).abs() < 1e-9);
}

#[test]
fn kin_ik_inverts_kin_fk() {
    let fk = json(&["kin", "fk", "25", "15", "20", "35", "--json"]);
    let p = floats(&fk["position_mm"]);
    let args: Vec<String> = p.iter().map(|x| x.to_string()).chain([fk["pitch_deg"].to_string()]).collect();
    let mut argv = vec!["kin", "ik"];
    argv.extend(args.iter().map(String::as_str));
    argv.push("--json");
    let ik = json(&argv);
    let q = floats(&ik["joints_deg"]);
    for (got, want) in q.iter().zip([25.0, 15.0, 20.0, 35.0]) {
        assert!((got - want).abs() < 1e-6, "{q:?}");
    }
}

#[test]
fn an_unreachable_target_exits_2_with_the_reason() {
    let out = sorter(&["kin", "ik", "600", "0", "100", "90"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("(600, 0, 100) mm is out of reach: 600.0 mm from the shoulder"), "{err}");
    assert!(err.contains("387.6 mm"), "{err}");
    assert!(out.stdout.is_empty());
}

#[test]
fn kin_jacobian_reports_the_matrix_and_manipulability() {
    let v = json(&["kin", "jacobian", "0", "0", "0", "0", "--json"]);
    let j = v["jacobian"].as_array().unwrap();
    assert_eq!(j.len(), 6);
    assert!(j.iter().all(|r| r.as_array().unwrap().len() == 4));
    // At q = 0, turning the base moves the tool sideways at its 281.4 mm radius.
    assert!((j[1][0].as_f64().unwrap() - 281.4).abs() < 1e-9);
    assert!(v["manipulability"].as_f64().unwrap() > 0.0);
    let straight = json(&["kin", "jacobian", "0", "20", "-79.3803", "10", "--json"]);
    assert!(straight["near_singularity"].as_str().unwrap().contains("near a singularity"));
}

#[test]
fn a_bad_config_exits_2_naming_the_key() {
    let dir = common::temp_dir("cli");
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml")).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, text.replace("hand_mm = 133.4", "hand_mm = \"long\"")).unwrap();
    let out = sorter(&["--config", bad.to_str().unwrap(), "kin", "fk", "0", "0", "0", "0"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("`arm.links.hand_mm`"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_arguments_exit_2() {
    assert_eq!(sorter(&["kin", "fk", "1", "2", "3"]).status.code(), Some(2));
    assert_eq!(sorter(&["kin", "ik", "a", "0", "0", "0"]).status.code(), Some(2));
}
