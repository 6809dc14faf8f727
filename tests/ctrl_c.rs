//! Ctrl-C, as the terminal sends it (SIGINT to the process), stops every long-running command: it says it was
//! interrupted, exits 1, and leaves nothing half-done on disk. Each test waits until the process has its handler
//! (the kernel lists SIGINT as caught), lets the command get going, then interrupts it; the time limits only keep a
//! command that ignores Ctrl-C from hanging the test (how fast it stops is measured by hand, not here).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn start(args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_sorter"))
        .args(args)
        .current_dir(root())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits until `child` catches SIGINT (bit 1 of SigCgt in /proc/PID/status).
fn wait_for_handler(child: &Child) {
    let t0 = Instant::now();
    loop {
        let status = std::fs::read_to_string(format!("/proc/{}/status", child.id())).unwrap_or_default();
        let caught = status
            .lines()
            .find_map(|l| l.strip_prefix("SigCgt:"))
            .and_then(|m| u64::from_str_radix(m.trim(), 16).ok())
            .is_some_and(|m| m & 2 != 0);
        if caught {
            return;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "sorter never installed its Ctrl-C handler");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn sigint(child: &Child) {
    let ok = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(ok.success());
}

/// Waits for `child` to end, killing it (and failing) after `limit`.
fn finish(mut child: Child, limit: Duration) -> Output {
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > limit {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!("still running {limit:?} after Ctrl-C: {}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    child.wait_with_output().unwrap()
}

/// Interrupts `child` `after` its handler is in, and checks it says so and exits 1.
fn interrupt(child: Child, after: Duration) -> String {
    wait_for_handler(&child);
    std::thread::sleep(after);
    sigint(&child);
    let out = finish(child, Duration::from_secs(120));
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("interrupted"), "{stderr}");
    stderr
}

fn listing(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(dir).map_or_else(|_| Vec::new(), |d| d.map(|e| e.unwrap().path()).collect());
    v.sort();
    v
}

#[test]
fn calibrate_stops_and_writes_no_calibration() {
    let dir = common::temp_dir("calibrate");
    let photos = dir.join("photos");
    let made = Command::new(env!("CARGO_BIN_EXE_sorter"))
        .args(["sim", "render", "--frames", "0", "--calibration-views", "24", "--out"])
        .arg(&photos)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let before = listing(&photos);
    let out = dir.join("camera.yml");
    let child = start(&["calibrate", "--images", photos.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    interrupt(child, Duration::from_millis(500));
    assert_eq!(listing(&dir), vec![photos.clone()], "nothing written beside the photos");
    assert_eq!(listing(&photos), before);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sim_render_stops_and_leaves_no_half_folder() {
    let dir = common::temp_dir("render");
    let out = dir.join("frames");
    let child = start(&[
        "sim",
        "render",
        "--scenario",
        "scenarios/demo.toml",
        "--frames",
        "10000",
        "--out",
        out.to_str().unwrap(),
    ]);
    interrupt(child, Duration::from_millis(1500));
    assert!(!out.exists(), "{:?}", listing(&out));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bus_bench_and_a_move_stop_and_the_arm_holds() {
    let sim = Command::new(env!("CARGO_BIN_EXE_sorter"))
        .args(["bus", "sim"])
        .current_dir(root())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut sim = Guard(Some(sim));
    let mut line = String::new();
    BufReader::new(sim.0.as_mut().unwrap().stdout.as_mut().unwrap()).read_line(&mut line).unwrap();
    let port = line.trim().to_string();
    let bench = start(&["bus", "bench", "--port", &port, "--cycles", "1000000"]);
    let stderr = interrupt(bench, Duration::from_millis(1500));
    assert!(stderr.contains("interrupted: streaming stopped, the arm holds its position"), "{stderr}");
    // A slow move, interrupted many times over (each signal may land in a wait for a servo's reply).
    let mv = start(&["move", "--port", &port, "--joints", "60", "0", "0", "0", "--duration", "20"]);
    wait_for_handler(&mv);
    std::thread::sleep(Duration::from_millis(2500));
    for _ in 0..30 {
        sigint(&mv);
        std::thread::sleep(Duration::from_millis(3));
    }
    let out = finish(mv, Duration::from_secs(120));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("interrupted: streaming stopped, the arm holds its position"), "{stderr}");
    assert!(!stderr.contains("Interrupted system call"), "{stderr}");
    sigint(sim.0.as_ref().unwrap());
    let out = finish(sim.0.take().unwrap(), Duration::from_secs(60));
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("the safety monitor saw 0 violation(s)"), "{log}");
}

/// Stops a child left running by a failed test.
struct Guard(Option<Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[test]
fn run_stops_while_calibrating_its_simulated_camera_and_caches_nothing() {
    // A camera hint of its own gives this config its own calibration cache, so the run has to calibrate.
    let dir = common::temp_dir("run");
    let text = std::fs::read_to_string(root().join("config/sorter.toml")).unwrap();
    let hint = format!("position_hint_mm = [113, 282, {}]", 180 + std::process::id() % 50);
    let config = dir.join("c.toml");
    std::fs::write(&config, text.replace("position_hint_mm = [113, 282, 180]", &hint)).unwrap();
    let mut child = start(&["run", "--config", config.to_str().unwrap()]);
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let cache = loop {
        let line = lines.next().expect("a log line").unwrap();
        if let Some(rest) = line.split_once("cached in ").map(|(_, r)| r.trim_end_matches(')').to_string()) {
            break PathBuf::from(rest);
        }
    };
    wait_for_handler(&child);
    std::thread::sleep(Duration::from_millis(1500));
    sigint(&child);
    let out = finish(child, Duration::from_secs(120));
    let log: Vec<String> = lines.map(Result::unwrap).collect();
    assert_eq!(out.status.code(), Some(1), "{log:?}");
    assert!(log.iter().any(|l| l.contains("interrupted")), "{log:?}");
    let cached: Vec<PathBuf> =
        listing(&cache).into_iter().filter(|p| p.extension().is_some_and(|e| e == "yml")).collect();
    assert!(cached.is_empty(), "half a calibration cached: {cached:?}");
    let _ = std::fs::remove_dir_all(&cache);
    let _ = std::fs::remove_dir_all(&dir);
}
