//! `sorter doctor` against the simulated arm on a pseudo-terminal (`sorter bus sim`, its servos at the config's or
//! other IDs and baud rates: a servo at another rate than the line hears nothing), and against ports that cannot be
//! used.

mod common;

use common::{sorter, sorter_command, temp_dir};
use serde_json::Value;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// `sorter bus sim --link PATH [extra]`, waited for until the link exists.
fn start_sim(link: &Path, extra: &[&str]) -> Child {
    let child = sorter_command()
        .args(["bus", "sim", "--link"])
        .arg(link)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start sorter bus sim");
    common::wait_for("bus sim to make its link", Duration::from_secs(10), || link.symlink_metadata().is_ok());
    child
}

fn stop_sim(mut child: Child) {
    let ok = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(ok.success());
    child.wait().unwrap();
}

/// `sorter doctor --no-camera --json` with `args`: its exit status and its checks as (section, status, what).
fn doctor(args: &[&str]) -> (Option<i32>, Vec<(String, String, String)>) {
    let mut all = vec!["doctor", "--no-camera", "--json"];
    all.extend(args);
    let out = sorter(&all);
    let v: Value = serde_json::from_slice(&out.stdout).expect("one JSON document");
    let checks = v["checks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            assert!(c["status"] == "ok" || c["fix"].as_str().is_some_and(|f| !f.is_empty()), "a fix for {c}");
            let s = |k: &str| c[k].as_str().unwrap().to_string();
            (s("section"), s("status"), s("what"))
        })
        .collect();
    (out.status.code(), checks)
}

fn section<'a>(checks: &'a [(String, String, String)], name: &str) -> Vec<&'a (String, String, String)> {
    checks.iter().filter(|c| c.0 == name).collect()
}

#[test]
fn a_configured_arm_passes_and_one_at_the_factory_rate_and_other_ids_is_found_and_named() {
    let dir = temp_dir("doctor-sim");
    let link = dir.join("arm");
    let port = link.to_str().unwrap();

    let sim = start_sim(&link, &[]);
    let (_, checks) = doctor(&["--port", port]);
    stop_sim(sim);
    let port_checks = section(&checks, "port");
    assert_eq!(port_checks.len(), 3, "{checks:?}");
    assert!(port_checks.iter().all(|c| c.1 == "ok"), "{checks:?}");
    let servos = section(&checks, "servos");
    assert!(servos.iter().all(|c| c.1 == "ok"), "{servos:?}");
    assert!(servos[0].2.starts_with("at 1000000 baud: id 11 (model 1020"), "{servos:?}");
    assert!(servos.last().unwrap().2.contains("every configured servo [11, 12, 13, 14, 15]"), "{servos:?}");

    // Factory rate, one servo still at ID 1: nothing at the configured rate, all five at 57600, the difference named.
    let sim = start_sim(&link, &["--ids", "1,12,13,14,15", "--baud", "57600"]);
    let (code, checks) = doctor(&["--port", port]);
    stop_sim(sim);
    assert_eq!(code, Some(1));
    let servos = section(&checks, "servos");
    assert_eq!(servos.len(), 2, "{servos:?}");
    assert_eq!(servos[0].1, "ok");
    assert!(servos[0].2.starts_with("at 57600 baud: id 1 (model 1020, firmware 48), id 12"), "{servos:?}");
    assert_eq!(servos[1].1, "problem");
    assert!(
        servos[1].2.contains("[11, 12, 13, 14, 15]") && servos[1].2.contains("ids 1, 12, 13, 14, 15 at 57600 baud"),
        "{servos:?}"
    );
    assert!(!checks.iter().any(|c| c.2.contains("at 1000000 baud:")), "nothing answers at the configured rate");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn set_id_and_set_baud_fix_what_doctor_found() {
    let dir = temp_dir("doctor-fix");
    let link = dir.join("arm");
    let port = link.to_str().unwrap();
    let sim = start_sim(&link, &["--ids", "1,12,13,14,15", "--baud", "57600"]);
    let run = |args: &[&str]| {
        let mut all = vec!["bus"];
        all.extend(args);
        all.extend(["--port", port]);
        sorter(&all)
    };
    // Five servos answer: without --id nothing is changed, and an ID another servo has is refused.
    let out = run(&["set-id", "--baud", "57600", "11"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("5 servos answer"));
    let out = run(&["set-id", "--baud", "57600", "--id", "1", "12"]);
    assert_eq!(out.status.code(), Some(2));
    let out = run(&["set-id", "--baud", "57600", "--id", "1", "11"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for id in ["11", "12", "13", "14", "15"] {
        let out = run(&["set-baud", "--baud", "57600", "--id", id, "1000000"]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stdout).contains("now at 1000000 baud"));
    }
    let (code, checks) = doctor(&["--port", port]);
    stop_sim(sim);
    assert_eq!(code, Some(1), "the calibration files are still missing");
    let servos = section(&checks, "servos");
    assert!(servos.iter().all(|c| c.1 == "ok"), "{servos:?}");
    assert!(servos.last().unwrap().2.contains("every configured servo [11, 12, 13, 14, 15]"), "{servos:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_missing_port_a_file_and_a_port_held_by_another_process_are_problems() {
    let dir = temp_dir("doctor-port");
    let (code, checks) = doctor(&["--port", "/dev/no-such-port"]);
    assert_eq!(code, Some(1));
    let port = section(&checks, "port");
    assert_eq!(port.len(), 1);
    assert!(port[0].1 == "problem" && port[0].2.contains("/dev/no-such-port: not there"), "{port:?}");
    assert!(section(&checks, "servos").is_empty(), "no scan without a port");

    let file = dir.join("not-a-port");
    std::fs::write(&file, "").unwrap();
    let (_, checks) = doctor(&["--port", file.to_str().unwrap()]);
    let port = section(&checks, "port");
    assert!(port.len() == 1 && port[0].1 == "problem" && port[0].2.contains("not a character device"), "{port:?}");

    // Another program holding the simulated arm's port is named (the simulator itself serves it: not counted).
    let link = dir.join("arm");
    let sim = start_sim(&link, &[]);
    let holder = Command::new("sleep").arg("30").stdin(std::fs::File::open(&link).unwrap()).spawn().unwrap();
    let (code, checks) = doctor(&["--port", link.to_str().unwrap()]);
    let mut holder = holder;
    let pid = holder.id();
    holder.kill().unwrap();
    holder.wait().unwrap();
    stop_sim(sim);
    assert_eq!(code, Some(1));
    let port = section(&checks, "port");
    let last = port.last().unwrap();
    assert!(last.1 == "problem" && last.2.contains(&format!("sleep (pid {pid})")), "{port:?}");
    assert!(section(&checks, "servos").is_empty(), "no scan while another program has the port");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn missing_calibration_files_are_named() {
    let dir = temp_dir("doctor-calib");
    // The built-in config in an empty folder: no calibration yet, each a problem naming its file.
    let out = Command::new(env!("CARGO_BIN_EXE_sorter"))
        .current_dir(&dir)
        .env_remove("SORTER_CONFIG")
        .args(["doctor", "--no-camera", "--json"])
        .output()
        .unwrap();
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let whats: Vec<&str> = v["checks"].as_array().unwrap().iter().map(|c| c["what"].as_str().unwrap()).collect();
    assert_eq!(v["problems"], 2, "{v}");
    assert!(whats.contains(&"calib/camera.yml: no such file") && whats.contains(&"calib/extrinsics.yml: no such file"));
    assert_eq!(out.status.code(), Some(1));
}
