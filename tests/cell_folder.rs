//! A new user's first steps, from any folder: which config is used (`--config`, `$SORTER_CONFIG`,
//! `./config/sorter.toml`, the built-in default), paths in a config relative to its folder, and `sorter init`.

mod common;

use common::temp_dir;
use serde_json::Value;
use sorter::config::{Config, ConfigSource, BUILT_IN};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The binary run in `dir` with `$SORTER_CONFIG` set to `env` (or unset).
fn sorter_in(dir: &Path, env: Option<&Path>, args: &[&str]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sorter"));
    c.current_dir(dir).env_remove("SORTER_CONFIG").args(args);
    if let Some(e) = env {
        c.env("SORTER_CONFIG", e);
    }
    c.output().expect("run sorter")
}

/// The grasp point's x at the init pose (mm): upper_arm_forward + forearm + hand, so the hand length tells the
/// configs apart.
fn fk_x_mm(dir: &Path, env: Option<&Path>, args: &[&str]) -> f64 {
    let mut all = args.to_vec();
    all.extend(["kin", "fk", "0", "0", "0", "0", "--json"]);
    let out = sorter_in(dir, env, &all);
    assert!(out.status.success(), "{all:?}: {}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    v["position_mm"][0].as_f64().unwrap()
}

/// The default config with the hand `hand_mm` long, written at `path`.
fn config_with_hand(path: &Path, hand_mm: f64) -> PathBuf {
    let text = BUILT_IN.replace("hand_mm = 133.4", &format!("hand_mm = {hand_mm}"));
    assert_ne!(text, BUILT_IN);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
    path.to_owned()
}

#[test]
fn the_config_is_found_in_order_flag_env_working_dir_built_in() {
    let dir = temp_dir("config-order");
    // Nothing anywhere: the built-in default (hand 133.4 mm).
    assert!((fk_x_mm(&dir, None, &[]) - 281.4).abs() < 1e-9);
    let local = config_with_hand(&dir.join("config/sorter.toml"), 100.0);
    assert!((fk_x_mm(&dir, None, &[]) - 248.0).abs() < 1e-9);
    let env = config_with_hand(&dir.join("elsewhere/env.toml"), 110.0);
    assert!((fk_x_mm(&dir, Some(&env), &[]) - 258.0).abs() < 1e-9);
    let flag = config_with_hand(&dir.join("elsewhere/flag.toml"), 120.0);
    assert!((fk_x_mm(&dir, Some(&env), &["--config", flag.to_str().unwrap()]) - 268.0).abs() < 1e-9);
    // An empty variable is as if unset.
    assert!((fk_x_mm(&dir, Some(Path::new("")), &[]) - 248.0).abs() < 1e-9);
    std::fs::remove_file(local).unwrap();

    // A config named by the variable must exist: never a silent fall back to the default.
    let missing = dir.join("nowhere.toml");
    let out = sorter_in(&dir, Some(&missing), &["kin", "fk", "0", "0", "0", "0"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("nowhere.toml") && err.contains("$SORTER_CONFIG"), "{err}");
}

#[test]
fn run_says_on_its_first_line_which_config_it_uses() {
    let dir = temp_dir("config-first-line");
    let first_line = |env: Option<&Path>| {
        let out = sorter_in(&dir, env, &["run", "--scenario", "missing.toml"]);
        assert_eq!(out.status.code(), Some(2));
        String::from_utf8_lossy(&out.stderr).lines().next().unwrap_or_default().to_string()
    };
    let line = first_line(None);
    assert!(line.contains("built-in default config") && line.contains("./calib/"), "{line}");
    let env = dir.join("cell.toml");
    std::fs::write(&env, BUILT_IN).unwrap();
    let line = first_line(Some(&env));
    assert!(line.contains(&env.display().to_string()) && line.contains("$SORTER_CONFIG"), "{line}");
}

#[test]
fn relative_paths_in_a_config_are_relative_to_its_folder() {
    let dir = temp_dir("config-relative");
    let path = dir.join("cell/config/sorter.toml");
    let text = BUILT_IN.replace("source = \"0\"", "source = \"../frames\"");
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, text).unwrap();
    let c = Config::load(&path).unwrap();
    assert_eq!(c.camera.calibration, dir.join("cell/calib/camera.yml"));
    assert_eq!(c.camera.extrinsics, dir.join("cell/calib/extrinsics.yml"));
    assert_eq!(c.camera.source, dir.join("cell/frames").display().to_string());
    // A device index and an absolute path stay as they are.
    std::fs::write(&path, BUILT_IN.replace("source = \"0\"", "source = \"/dev/video2\"")).unwrap();
    assert_eq!(Config::load(&path).unwrap().camera.source, "/dev/video2");
    std::fs::write(&path, BUILT_IN).unwrap();
    assert_eq!(Config::load(&path).unwrap().camera.source, "0");
    // The built-in default reads as if it were ./config/sorter.toml: its calibration is ./calib/.
    let built_in = ConfigSource::BuiltIn.load().unwrap();
    assert_eq!(built_in.camera.calibration, Path::new("calib/camera.yml"));
    assert_eq!(built_in.camera.extrinsics, Path::new("calib/extrinsics.yml"));
    // The repository's own config is the built-in default, so its paths name the repository's calib/.
    let shipped = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sorter.toml")).unwrap();
    assert_eq!(shipped, BUILT_IN);
}

#[test]
fn init_writes_a_cell_folder_that_runs_from_anywhere() {
    let dir = temp_dir("init");
    let cell = dir.join("cell");
    let out = sorter_in(&dir, None, &["init", "cell"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let read = |rel: &str| std::fs::read_to_string(cell.join(rel)).unwrap();
    assert_eq!(read("config/sorter.toml"), BUILT_IN);
    assert_eq!(read("scenarios/demo.toml"), sorter::sim::scenario::DEMO);
    assert!(read("calib/README.md").contains("sorter calibrate --images"));
    // Its config is the one found there, and its calibration files are its own calib/.
    let c = Config::load(&cell.join("config/sorter.toml")).unwrap();
    assert_eq!(c.camera.calibration, cell.join("calib/camera.yml"));
    assert!((fk_x_mm(&cell, None, &[]) - 281.4).abs() < 1e-9);
    // Its scenario loads against its config.
    sorter::sim::scenario::Scenario::load(&cell.join("scenarios/demo.toml"), &c).unwrap();

    // Again: refused, naming the file, nothing changed.
    std::fs::write(cell.join("config/sorter.toml"), "# mine\n").unwrap();
    let out = sorter_in(&dir, None, &["init", "cell"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("cell/config/sorter.toml") && err.contains("already exists"), "{err}");
    assert_eq!(read("config/sorter.toml"), "# mine\n");
}

#[test]
fn init_writes_nothing_when_one_file_is_there_or_a_write_fails() {
    let dir = temp_dir("init-refused");
    // Only the scenario is there: refused before the config or calib/ is written.
    std::fs::create_dir_all(dir.join("a/scenarios")).unwrap();
    std::fs::write(dir.join("a/scenarios/demo.toml"), "# mine\n").unwrap();
    let out = sorter_in(&dir, None, &["init", "a"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("a/scenarios/demo.toml"));
    assert!(!dir.join("a/config").exists() && !dir.join("a/calib").exists());
    // scenarios is a file: the config and calib/ are written first, then taken back.
    std::fs::create_dir_all(dir.join("b")).unwrap();
    std::fs::write(dir.join("b/scenarios"), "").unwrap();
    let out = sorter_in(&dir, None, &["init", "b"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("b/scenarios"));
    let left: Vec<_> = std::fs::read_dir(dir.join("b")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left, ["scenarios"], "only what was there before");
}

#[test]
fn write_is_refused_with_the_built_in_config() {
    let dir = temp_dir("built-in-write");
    let out = sorter_in(&dir, None, &["colors", "learn", "photo.png", "--write"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--write") && err.contains("built-in default") && err.contains("sorter init"), "{err}");
}
