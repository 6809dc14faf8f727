//! `sorter bus sim`, `bus scan`, `bus bench` and `move` as processes, and the official ROBOTIS DynamixelSDK for
//! Python driving `sorter bus sim` (ping, register reads and writes, a goal reached, sync and bulk transfers; the
//! SDK is installed from PyPI into a venv under target/ on first use).

mod common;

use common::{sorter, sorter_command, temp_dir};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

const SDK: &str = "dynamixel-sdk==4.1.0";

/// A Python with the package: target/sdk-venv, made on first use.
fn sdk_python() -> PathBuf {
    common::python_with("sdk-venv", SDK, "dynamixel_sdk")
}

/// `sorter bus sim --link PATH [extra]`, waited for until the link exists.
fn start_sim(link: &Path, extra: &[&str]) -> Child {
    let child = sorter_command()
        .args(["bus", "sim", "--link"])
        .arg(link)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start sorter bus sim");
    common::wait_for("bus sim to make its link", Duration::from_secs(10), || link.symlink_metadata().is_ok());
    child
}

/// Ctrl-C to the simulator, then its stderr.
fn stop_sim(child: Child) -> String {
    let ok = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(ok.success());
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "bus sim exited with {:?}", out.status);
    String::from_utf8(out.stderr).unwrap()
}

#[test]
fn the_official_python_sdk_drives_the_simulated_arm() {
    let python = sdk_python();
    let dir = temp_dir("sdk");
    let link = dir.join("arm");
    let sim = start_sim(&link, &[]);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/sdk/interop.py");
    let out = Command::new(&python).arg(&script).arg(&link).output().expect("run the SDK script");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let log = stop_sim(sim);
    assert!(out.status.success(), "SDK checks failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("interop: all checks passed"), "{stdout}");
    assert!(stdout.lines().filter(|l| l.starts_with("ok ")).count() >= 20, "{stdout}");
    assert!(log.contains("the safety monitor saw 0 violation(s)"), "{log}");
    assert!(link.symlink_metadata().is_err(), "bus sim left its link behind");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn scan_bench_and_move_against_the_simulated_arm() {
    let dir = temp_dir("bus");
    let link = dir.join("arm");
    let sim = start_sim(&link, &[]);
    let port = link.to_str().unwrap();

    let out = sorter(&["bus", "scan", "--port", port, "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ids: Vec<u64> = v["servos"].as_array().unwrap().iter().map(|s| s["id"].as_u64().unwrap()).collect();
    assert_eq!(ids, [11, 12, 13, 14, 15]);
    assert!(v["servos"].as_array().unwrap().iter().all(|s| s["model"] == 1020));

    let out = sorter(&["bus", "bench", "--port", port, "--cycles", "300", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["cycles"], 300);
    let c = &v["cycle_us"];
    assert!(c["p50"].as_f64().unwrap() <= c["p99"].as_f64().unwrap());
    assert!(c["p99"].as_f64().unwrap() <= c["max"].as_f64().unwrap());
    assert!(v["hz"].as_f64().unwrap() > 0.0);
    // 1 Mbps, five servos: 133 bytes of sync write, sync read and statuses per cycle.
    assert_eq!(v["wire_us"].as_f64().unwrap(), 1330.0);

    let out = sorter(&["move", "--port", port, "--pose", "180", "-40", "40", "90", "--gripper", "closed"]);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("grasp point (1"), "{text}");

    // Unreachable: exits 2, moves nothing.
    let out = sorter(&["move", "--port", port, "--pose", "500", "0", "40", "90"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("out of reach"));

    let log = stop_sim(sim);
    assert!(log.contains("the safety monitor saw 0 violation(s)"), "{log}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_silent_servo_and_a_missing_port_are_named() {
    let dir = temp_dir("silent");
    let link = dir.join("arm");
    let sim = start_sim(&link, &["--faults", "silent=13"]);
    let out = sorter(&["move", "--port", link.to_str().unwrap(), "--joints", "0", "0", "0", "0"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(err.contains("no answer from servo(s) 13"), "{err}");
    stop_sim(sim);

    let out = sorter(&["bus", "scan", "--port", "/dev/nonexistent-sorter"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot open serial port /dev/nonexistent-sorter"));
    let out = sorter(&["bus", "sim", "--faults", "jitter=1"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown key `jitter`"));
    std::fs::remove_dir_all(&dir).unwrap();
}
