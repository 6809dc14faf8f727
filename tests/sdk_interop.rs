//! The official ROBOTIS DynamixelSDK for Python drives `sorter bus sim`: ping, register reads and writes, a goal
//! reached, sync and bulk transfers. The SDK is installed from PyPI into a venv under target/ on first use.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const SDK: &str = "dynamixel-sdk==4.1.0";

/// A Python with the SDK: target/sdk-venv, made on first use.
fn sdk_python() -> PathBuf {
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/sdk-venv");
    let python = venv.join("bin/python");
    let has_sdk = |p: &Path| Command::new(p).args(["-c", "import dynamixel_sdk"]).status().is_ok_and(|s| s.success());
    if !has_sdk(&python) {
        let ok = Command::new("python3").arg("-m").arg("venv").arg(&venv).status().expect("python3 -m venv");
        assert!(ok.success(), "creating {}", venv.display());
        let ok = Command::new(&python).args(["-m", "pip", "install", "-q", SDK]).status().expect("pip");
        assert!(ok.success(), "pip install {SDK}");
    }
    assert!(has_sdk(&python), "{} cannot import dynamixel_sdk", python.display());
    python
}

/// `sorter bus sim --link PATH`, waited for until the link exists.
fn start_sim(link: &Path) -> Child {
    let child = Command::new(env!("CARGO_BIN_EXE_sorter"))
        .args(["bus", "sim", "--link"])
        .arg(link)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start sorter bus sim");
    let t0 = Instant::now();
    while link.symlink_metadata().is_err() {
        assert!(t0.elapsed() < Duration::from_secs(10), "bus sim made no link");
        std::thread::sleep(Duration::from_millis(20));
    }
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
    let dir = std::env::temp_dir().join(format!("sorter-sdk-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let link = dir.join("arm");
    let sim = start_sim(&link);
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
