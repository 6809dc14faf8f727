//! `sorter doctor` against the simulated arm on a pseudo-terminal (`sorter bus sim`, its servos at the config's or
//! other IDs and baud rates, or in Protocol 1.0: a servo at another rate than the line hears nothing), and against
//! ports that cannot be used.

mod common;

use common::{sorter, sorter_command, temp_dir};
use serde_json::Value;
use sorter::projection::{Distortion, Intrinsics};
use sorter::vision::storage::{self, CameraFile};
use std::os::unix::fs::PermissionsExt;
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
fn servos_left_in_protocol_1_are_found_and_named() {
    // All five switched to Protocol 1.0, at the factory rate, one still at ID 1: nothing answers in 2.0 at any rate;
    // the 1.0 pings of the missing IDs and of ID 1 find them. (Servos in 2.0 ignore those pings: the factory-rate
    // case above pings 11 and 1 in 1.0 too and finds nothing more.)
    let dir = temp_dir("doctor-protocol1");
    let link = dir.join("arm");
    let sim = start_sim(&link, &["--ids", "1,12,13,14,15", "--baud", "57600", "--protocol", "1"]);
    let (code, checks) = doctor(&["--port", link.to_str().unwrap()]);
    stop_sim(sim);
    assert_eq!(code, Some(1));
    let servos = section(&checks, "servos");
    assert_eq!(servos.len(), 1, "{servos:?}");
    assert_eq!(servos[0].1, "problem");
    let found = "5 answer(s) in Protocol 1.0 only (id 1 at 57600 baud, id 12 at 57600 baud, id 13 at 57600 baud, \
                 id 14 at 57600 baud, id 15 at 57600 baud)";
    assert!(servos[0].2.contains(found), "{servos:?}");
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

/// `sorter doctor --port PORT --json` run as `nobody` (root changes user with setpriv); its JSON.
fn doctor_as_nobody(port: &Path) -> Value {
    let out = Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups", env!("CARGO_BIN_EXE_sorter")])
        .args(["--config", "config/sorter.toml", "doctor", "--no-camera", "--json", "--port"])
        .arg(port)
        .output()
        .expect("setpriv (util-linux)");
    serde_json::from_slice(&out.stdout).expect("one JSON document")
}

#[test]
fn a_port_this_user_may_not_open_is_a_problem_with_the_group_fix() {
    // The simulated arm's pseudo-terminal is its owner's alone (mode 600): another user may not open it. Run as
    // root (CI is), the doctor runs as `nobody`; as anyone else the test cannot change user and says so.
    if !Command::new("id").arg("-u").output().is_ok_and(|o| o.stdout.starts_with(b"0\n")) {
        eprintln!("not root: the port-permission check was not exercised");
        return;
    }
    // Under /tmp, which every user may enter (a private TMPDIR would hide the port from `nobody` altogether: that
    // case is checked below).
    let dir = Path::new("/tmp").join(format!("sorter-doctor-access-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let link = dir.join("arm");
    let sim = start_sim(&link, &[]);
    // The folder closed to others: the doctor says it cannot reach the port, not that it is not there.
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700)).unwrap();
    let closed = doctor_as_nobody(&link);
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let port: Vec<&Value> = closed["checks"].as_array().unwrap().iter().filter(|c| c["section"] == "port").collect();
    assert!(port.last().unwrap()["what"].as_str().unwrap().contains("this user may not reach it"), "{port:?}");
    let v = doctor_as_nobody(&link);
    stop_sim(sim);
    let port: Vec<&Value> = v["checks"].as_array().unwrap().iter().filter(|c| c["section"] == "port").collect();
    let last = port.last().unwrap();
    assert_eq!(last["status"], "problem", "{port:?}");
    assert!(last["what"].as_str().unwrap().contains("this user may not open it"), "{port:?}");
    assert!(last["fix"].as_str().unwrap().contains("its group has no access"), "{port:?}");
    assert!(v["checks"].as_array().unwrap().iter().all(|c| c["section"] != "servos"), "no scan without access");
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

#[test]
fn the_camera_is_checked_against_its_calibration_and_a_fresh_photo_against_the_registration() {
    // A cell folder: the repository's config, the renderer's own lens as the calibration, the registration made by
    // `sorter register` from a rendered photo of the empty board. The camera is a folder of rendered photos.
    let dir = temp_dir("doctor-camera");
    let d = |p: &str| dir.join(p).to_str().unwrap().to_string();
    std::fs::create_dir_all(dir.join("config")).unwrap();
    std::fs::create_dir_all(dir.join("calib")).unwrap();
    std::fs::copy("config/sorter.toml", dir.join("config/sorter.toml")).unwrap();
    let config = d("config/sorter.toml");
    let ok = |args: &[&str]| {
        let out = sorter(args);
        assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    };
    ok(&["sim", "render", "--out", &d("empty"), "--frames", "1"]);
    let truth: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("empty/truth.json")).unwrap()).unwrap();
    let t = &truth["camera"]["intrinsics"];
    let (f, k) = (|key: &str| t[key].as_f64().unwrap(), |i: usize| t["distortion"][i].as_f64().unwrap());
    let intrinsics = Intrinsics {
        fx: f("fx"),
        fy: f("fy"),
        cx: f("cx"),
        cy: f("cy"),
        width: 1280,
        height: 720,
        distortion: Distortion::Pinhole { k1: k(0), k2: k(1), p1: k(2), p2: k(3), k3: k(4) },
    };
    let file = CameraFile { intrinsics, avg_reprojection_error: 0.1, per_view_errors: Vec::new() };
    storage::save_camera(&dir.join("calib/camera.yml"), &file).unwrap();
    ok(&["--config", &config, "register", &d("empty/frame_000.png")]);
    let camera = |photos: &str| {
        let out = sorter(&["--config", &config, "doctor", "--camera", photos, "--json"]);
        let v: Value = serde_json::from_slice(&out.stdout).expect("one JSON document");
        let checks: Vec<(String, String)> = v["checks"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| c["section"] == "camera")
            .map(|c| (c["status"].as_str().unwrap().to_string(), c["what"].as_str().unwrap().to_string()))
            .collect();
        (out.status.code(), checks)
    };

    // The same place: every check ok, the fresh photo within a fraction of a millimetre.
    let (code, checks) = camera(&d("empty"));
    assert_eq!(code, Some(0), "{checks:?}");
    assert_eq!(checks.len(), 2, "{checks:?}");
    assert!(checks.iter().all(|c| c.0 == "ok"), "{checks:?}");
    assert!(checks[0].1.ends_with("a 1280x720 photo"), "{checks:?}");
    assert!(checks[1].1.starts_with("a fresh photo: registration checked: within 0."), "{checks:?}");

    // The board 12 mm and 2.5 degrees from where it was registered: the fresh photo disagrees.
    std::fs::write(
        dir.join("moved.toml"),
        "[board_error]\ntranslation_mm = [8.0, -9.0, 0.0]\nrotation_deg = [0.0, 0.0, 2.5]\n",
    )
    .unwrap();
    ok(&["sim", "render", "--out", &d("moved"), "--frames", "1", "--scenario", &d("moved.toml")]);
    let (code, checks) = camera(&d("moved"));
    assert_eq!(code, Some(1), "{checks:?}");
    let last = checks.last().unwrap();
    assert!(last.0 == "problem" && last.1.contains("has moved since it was registered"), "{checks:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}
