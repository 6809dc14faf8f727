//! `sorter run --record` on the simulated cell, read back by independent means: the MCAP file by the MCAP
//! project's Python reader (installed from PyPI into a venv under target/ on first use), the photos as files, and
//! the recording replayed by `sorter dry-run --images DIR` from a folder with no config of its own; and the writer
//! process's end: killed, the run goes on and says so; the sorter killed, the writer finishes the file and exits.

mod common;

use common::{sorter, sorter_command, temp_dir, wait_for};
use serde_json::Value;
use sorter::arm::ArmState;
use sorter::cell::observe::{Event, Observer};
use sorter::cell::record::Recorder;
use sorter::kinematics::Joints;
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

const MCAP: &str = "mcap==1.6.0";

/// A Python with the package: target/mcap-venv, made on first use.
fn mcap_python() -> PathBuf {
    common::python_with("mcap-venv", MCAP, "mcap.reader")
}

/// Two balls of two colours: a short run (a few seconds once the simulated camera's calibration is cached).
const SCENARIO: &str = "[[objects]]\ncolor = \"red\"\nboard_mm = [60.0, 30.0]\n\n\
                        [[objects]]\ncolor = \"green\"\nboard_mm = [170.0, 40.0]\n";

#[test]
fn a_recorded_run_reads_back_and_replays() {
    let dir = temp_dir("record");
    let scenario = dir.join("two.toml");
    std::fs::write(&scenario, SCENARIO).unwrap();
    let rec = dir.join("rec");
    let out = sorter(&["run", "--json", "--scenario", scenario.to_str().unwrap(), "--record", rec.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let printed: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(printed["status"], "done", "{stderr}");

    // The folder: photos, inputs, report (the printed one, with what the recording wrote).
    for f in ["run.mcap", "config.toml", "camera.yml", "extrinsics.yml", "report.json"] {
        assert!(rec.join(f).is_file(), "{f} missing from the recording");
    }
    let report: Value = serde_json::from_str(&std::fs::read_to_string(rec.join("report.json")).unwrap()).unwrap();
    let mut without = report.clone();
    let stats = without.as_object_mut().unwrap().remove("recording").unwrap();
    assert_eq!(without, printed);
    let mut photos: Vec<String> = std::fs::read_dir(rec.join("photos"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    photos.sort();
    assert_eq!(photos.len() as u64, stats["photos"].as_u64().unwrap(), "{stats}");
    assert!(photos.len() >= 3, "{photos:?}");
    // Named by count and capture time (ms), both rising; each a PNG.
    let times: Vec<u64> = photos.iter().map(|n| n[7..15].parse().unwrap()).collect();
    assert!(times.windows(2).all(|w| w[0] < w[1]), "{photos:?}");
    let head = std::fs::read(rec.join("photos").join(&photos[0])).unwrap();
    assert_eq!(&head[..8], b"\x89PNG\r\n\x1a\n");

    // The MCAP file by the independent reader.
    let out = Command::new(mcap_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/record/read_mcap.py"))
        .arg(rec.join("run.mcap"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let m: Value = serde_json::from_slice(&out.stdout).unwrap();
    let topics = &m["topics"];
    for (topic, schema) in [
        ("/camera/image", "foxglove.CompressedImage"),
        ("/detections", "sorter.Detections"),
        ("/arm/joint_states", "sorter.JointStates"),
        ("/arm/joint_goals", "sorter.JointGoals"),
        ("/plan", "sorter.PlannedMove"),
        ("/events", "sorter.Event"),
    ] {
        let t = &topics[topic];
        assert_eq!(t["schema"], schema, "{topic}: {t}");
        assert_eq!(t["schema_encoding"], "jsonschema", "{topic}");
        assert_eq!(t["message_encoding"], "json", "{topic}");
    }
    let count = |topic: &str| topics[topic]["count"].as_u64().unwrap();
    assert!(m["in_order"].as_bool().unwrap(), "log times go back");
    // Every photo written is in the file with its detections; the statistics agree with what was read.
    assert_eq!(count("/camera/image"), photos.len() as u64);
    assert_eq!(count("/detections"), photos.len() as u64);
    let total: u64 = topics.as_object().unwrap().values().map(|t| t["count"].as_u64().unwrap()).sum();
    assert_eq!(m["statistics_messages"].as_u64(), Some(total));
    assert_eq!(stats["messages"].as_u64(), Some(total));
    // A joint state per control cycle (streamed and gripper polls), a goal per streamed cycle.
    let cycles = printed["control"]["cycles"].as_u64().unwrap();
    assert!(count("/arm/joint_goals") >= cycles, "{} goals for {cycles} cycles", count("/arm/joint_goals"));
    assert!(count("/arm/joint_states") >= count("/arm/joint_goals"));
    assert_eq!(stats["dropped_messages"], 0, "{stats}");
    let keys = |k: &str| m[k].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_string()).collect::<Vec<_>>();
    assert_eq!(
        keys("state_keys"),
        ["current_ma", "gripper_current_ma", "gripper_rad", "position_rad", "timestamp", "velocity_rad_s"]
    );
    assert_eq!(keys("goal_keys"), ["position_rad", "timestamp"]);
    let image = &m["first_image"];
    assert_eq!(image["format"], "jpeg");
    assert_eq!(image["head"], "ffd8ff", "{image}");
    // The events: two picks, each grasped, dropped and judged sorted, after a pass start; in that order.
    let events = keys("events");
    let n = |e: &str| events.iter().filter(|x| *x == e).count();
    assert_eq!((n("seen"), n("pick"), n("drop"), n("judged")), (2, 2, 2, 2), "{events:?}");
    assert_eq!(n("grasp"), 2, "{events:?}");
    assert!(n("pass_start") >= 3, "{events:?}");
    let at = |e: &str| events.iter().position(|x| x == e).unwrap();
    assert!(at("pass_start") < at("pick") && at("pick") < at("grasp") && at("grasp") < at("drop"));
    assert!(at("drop") < at("judged"), "{events:?}");
    // Planned moves: a pick per object (and parking).
    assert!(count("/plan") >= 2);

    // Replayed from a folder with no config: the recording's own config, calibration and registration are used,
    // and each photo's detections come out as the run saw them.
    let elsewhere = temp_dir("record-replay");
    let out =
        sorter_command().current_dir(&elsewhere).args(["dry-run", "--json", "--images"]).arg(&rec).output().unwrap();
    let replay_err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{replay_err}");
    assert!(replay_err.contains("replaying the recording"), "{replay_err}");
    let replay: Value = serde_json::from_slice(&out.stdout).unwrap();
    let frames = replay["frames"].as_array().unwrap();
    assert_eq!(frames.len(), photos.len());
    let recorded = m["detections"].as_array().unwrap();
    let mut compared = 0;
    for (frame, seen) in frames.iter().zip(recorded) {
        let file = frame["file"].as_str().unwrap();
        assert!(file.ends_with(seen["file"].as_str().unwrap()), "{file} vs {}", seen["file"]);
        let (a, b) = (frame["detections"].as_array().unwrap(), seen["detections"].as_array().unwrap());
        assert_eq!(a.len(), b.len(), "{file}");
        for (x, y) in a.iter().zip(b) {
            assert_eq!(x["color"], y["color"]);
            for k in 0..3 {
                let (p, q) = (x["robot_mm"][k].as_f64().unwrap(), y["robot_mm"][k].as_f64().unwrap());
                assert!((p - q).abs() < 0.01, "{file}: replayed {p} vs recorded {q} mm");
            }
            compared += 1;
        }
    }
    assert!(compared >= 2, "only {compared} detections compared");

    // A folder that holds a recording already is refused before anything runs.
    let again = sorter(&["run", "--scenario", scenario.to_str().unwrap(), "--record", rec.to_str().unwrap()]);
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("already holds a recording"));
}

/// The pid of the writer process recording into `dir` (`sorter record-writer DIR`), if there is one.
fn writer_of(dir: &Path) -> Option<u32> {
    std::fs::read_dir("/proc").ok()?.filter_map(Result::ok).find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let cmdline = std::fs::read(e.path().join("cmdline")).ok()?;
        let args: Vec<&[u8]> = cmdline.split(|b| *b == 0).collect();
        (args.get(1) == Some(&&b"record-writer"[..]) && args.get(2) == Some(&dir.as_os_str().as_bytes())).then_some(pid)
    })
}

/// A process's state letter and session id (from /proc/PID/stat), None once it is gone.
fn state_and_session(pid: u32) -> Option<(char, u64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let fields: Vec<&str> = stat[stat.rfind(')')? + 2..].split(' ').collect();
    Some((fields[0].chars().next()?, fields[3].parse().ok()?))
}

/// A recorded run started, with its writer's pid once two photos have been written (the first one accounted for).
fn recorded_run(dir: &Path) -> (std::process::Child, PathBuf, u32) {
    let scenario = dir.join("two.toml");
    std::fs::write(&scenario, SCENARIO).unwrap();
    let rec = dir.join("rec");
    let run = sorter_command()
        .args(["run", "--json", "--scenario", scenario.to_str().unwrap(), "--record", rec.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut writer = None;
    wait_for("the recording's writer", Duration::from_secs(30), || {
        writer = writer_of(&rec);
        writer.is_some()
    });
    let photos = rec.join("photos");
    wait_for("two recorded photos", Duration::from_secs(60), || {
        std::fs::read_dir(&photos).is_ok_and(|d| d.count() >= 2)
    });
    (run, rec, writer.unwrap())
}

#[test]
fn the_writer_dying_leaves_the_run_going_and_the_sorter_dying_ends_the_writer() {
    // The writer, in a session of its own, killed halfway: the run sorts everything and reports the recording
    // failed, with what had been written.
    let dir = temp_dir("record-writer-killed");
    let (run, rec, writer) = recorded_run(&dir);
    let (_, writer_session) = state_and_session(writer).unwrap();
    let (_, run_session) = state_and_session(run.id()).unwrap();
    assert_ne!(writer_session, run_session, "the writer shares the sorter's session");
    assert!(Command::new("kill").args(["-KILL", &writer.to_string()]).status().unwrap().success());
    let out = run.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let printed: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(printed["status"], "done", "{stderr}");
    assert_eq!(printed["left"]["objects"], serde_json::json!([]), "{stderr}");
    let report: Value = serde_json::from_str(&std::fs::read_to_string(rec.join("report.json")).unwrap()).unwrap();
    let stats = &report["recording"];
    assert!(stats["error"].as_str().unwrap().contains("writer ended early"), "{stats}");
    assert!(stats["photos"].as_u64().unwrap() >= 1, "{stats}");
    assert!(stderr.contains("the recording stopped early"), "{stderr}");

    // The sorter killed: the writer sees its pipe close, finishes the MCAP file and exits (no orphan left).
    let dir = temp_dir("record-sorter-killed");
    let (mut run, rec, writer) = recorded_run(&dir);
    run.kill().unwrap();
    run.wait().unwrap();
    wait_for("the writer to exit", Duration::from_secs(20), || {
        state_and_session(writer).is_none_or(|(state, _)| state == 'Z')
    });
    let bytes = std::fs::read(rec.join("run.mcap")).unwrap();
    assert_eq!(&bytes[bytes.len() - 8..], b"\x89MCAP0\r\n", "the MCAP file is not finished");
}

/// Messages observed faster than they are written are either written or counted as dropped, never lost silently,
/// and the file is finished either way.
#[test]
fn every_message_is_written_or_counted_dropped() {
    let dir = temp_dir("record-dropped");
    let recorder = Recorder::start(&dir, Path::new(env!("CARGO_BIN_EXE_sorter"))).unwrap();
    let state = ArmState {
        joints: Joints([0.1, 0.2, 0.3, 0.4]),
        velocity: Joints::default(),
        current_ma: [1.0; 4],
        gripper_rad: 0.5,
        gripper_current_ma: 2.0,
    };
    let pushed = 30_000;
    for _ in 0..pushed {
        recorder.observe(&Event::Cycle { goal: None, state: &state, late: None });
    }
    let stats = recorder.finish();
    assert_eq!(stats.error, None);
    assert_eq!(stats.messages + stats.dropped_messages, pushed, "{stats:?}");
    assert!(stats.messages > 0, "{stats:?}");
    let bytes = std::fs::read(dir.join("run.mcap")).unwrap();
    assert_eq!(&bytes[bytes.len() - 8..], b"\x89MCAP0\r\n");
}
