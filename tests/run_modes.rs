//! `sorter run` beyond a plain simulated run. On the real-arm path (`--port`, a folder of photos as the camera):
//! the start-up checks README promises before anything moves (the servos, the calibration's resolution, the stored
//! registration against what the camera sees now, `--register`), on `sorter bus sim` where the cell then runs, and
//! on the independent servos of tests/peer where the point is that nothing moves (their log shows what reached the
//! bus). And `--watch`, which keeps looking after the board is empty until Ctrl-C.

mod common;

mod peer;

use common::sorter;
use nalgebra::{Point3, Translation3};
use peer::{instructions, Peer};
use serde_json::Value;
use sorter::vision::storage::{self, CameraFile};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;
use std::time::Duration;

/// Runs with a moving arm are real-time control loops: one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn manifest(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A cell on disk for `run --port`: a config whose calibration and registration are files of this folder (the
/// shipped recorded calibration of the simulated camera, and a registration of `stored`), stopping after one empty
/// photo; and photo folders: the empty board, and the board hidden in the first photo.
struct Cell {
    dir: common::TempDir,
    config: PathBuf,
    camera: PathBuf,
    extrinsics: PathBuf,
    empty: PathBuf,
    hidden: PathBuf,
    /// The simulated camera's true position (robot frame, mm), from the renderer.
    true_camera_mm: Point3<f64>,
}

impl Cell {
    fn new(name: &str) -> Cell {
        let dir = common::temp_dir(&format!("run-{name}"));
        let (camera, extrinsics) = (dir.join("camera.yml"), dir.join("extrinsics.yml"));
        std::fs::copy(manifest("examples/recorded/camera.yml"), &camera).unwrap();
        std::fs::copy(manifest("examples/recorded/extrinsics.yml"), &extrinsics).unwrap();
        let text = std::fs::read_to_string(manifest("config/sorter.toml")).unwrap();
        let mut edited = text.clone();
        for (from, to) in [
            ("calibration = \"../calib/camera.yml\"", format!("calibration = {:?}", camera.to_str().unwrap())),
            ("extrinsics = \"../calib/extrinsics.yml\"", format!("extrinsics = {:?}", extrinsics.to_str().unwrap())),
            ("empty_photos = 2 ", "empty_photos = 1 ".into()),
            ("empty_wait_s = 1.0 ", "empty_wait_s = 0.2 ".into()),
        ] {
            assert!(edited.contains(from), "config/sorter.toml has no `{from}`");
            edited = edited.replace(from, &to);
        }
        let config = dir.join("sorter.toml");
        std::fs::write(&config, edited).unwrap();
        // The empty cell as the camera sees it, and the demo scenario's objects on it.
        let rendered = dir.join("rendered");
        let out = sorter(&["sim", "render", "--out", rendered.to_str().unwrap()]);
        assert!(out.status.success(), "{}", stderr(&out));
        let truth: Value = serde_json::from_slice(&std::fs::read(rendered.join("truth.json")).unwrap()).unwrap();
        let p: Vec<f64> =
            truth["camera"]["position_robot_mm"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        let (empty, hidden) = (dir.join("empty"), dir.join("hidden"));
        for folder in [&empty, &hidden] {
            std::fs::create_dir_all(folder).unwrap();
            // Enough photos for a run that ends after one empty photo (the camera takes 6 a second).
            for k in 0..60 {
                std::os::unix::fs::symlink(rendered.join("frame_000.png"), folder.join(format!("frame_{k:03}.png")))
                    .unwrap_or_else(|e| assert_eq!(e.kind(), std::io::ErrorKind::AlreadyExists));
            }
        }
        // The first photo of `hidden` shows no board at all: a plain, dull blue-grey picture of the camera's size (a
        // colour photo, of no configured colour).
        std::fs::remove_file(hidden.join("frame_000.png")).unwrap();
        let plain = opencv::core::Mat::new_rows_cols_with_default(
            720,
            1280,
            opencv::core::CV_8UC3,
            opencv::core::Scalar::new(140.0, 120.0, 110.0, 0.0),
        )
        .unwrap();
        storage::write_png(&hidden.join("frame_000.png"), &plain).unwrap();
        Cell { dir, config, camera, extrinsics, empty, hidden, true_camera_mm: Point3::new(p[0], p[1], p[2]) }
    }

    /// Stores a registration moved by `mm` along the camera's x from the shipped one.
    fn store_moved_registration(&self, mm: f64) {
        let mut e = storage::load_extrinsics(&manifest("examples/recorded/extrinsics.yml")).unwrap();
        e.camera_from_board = Translation3::new(mm, 0.0, 0.0) * e.camera_from_board;
        storage::save_extrinsics(&self.extrinsics, &e).unwrap();
    }

    /// `sorter --config CELL run --port PORT --camera FOLDER [extra]`.
    fn run(&self, port: &str, camera: &Path, extra: &[&str]) -> Output {
        let mut args = vec!["--config", self.config.to_str().unwrap(), "run", "--port", port, "--camera"];
        args.push(camera.to_str().unwrap());
        args.extend(extra);
        sorter(&args)
    }
}

impl Drop for Cell {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Only pings reached the peer's bus since the last look: nothing was written, nothing moved.
fn only_pings(peer: &mut Peer, what: &str) {
    let sent = instructions(&peer.log());
    assert!(!sent.is_empty() && sent.iter().all(|(inst, _)| *inst == 0x01), "{what}: {sent:?}");
}

fn exits_2_saying(out: &Output, says: &str, what: &str) {
    let err = stderr(out);
    assert_eq!(out.status.code(), Some(2), "{what}: {err}");
    assert!(err.contains(says), "{what}: expected `{says}` in\n{err}");
}

#[test]
fn the_start_up_checks_refuse_before_anything_is_written() {
    let cell = Cell::new("refuse");
    let mut peer = Peer::start(&[]);
    let port = peer.path.clone();
    let ext = cell.extrinsics.display().to_string();

    // The camera or the board has moved 5 mm since the registration was stored.
    cell.store_moved_registration(5.0);
    let out = cell.run(&port, &cell.empty, &[]);
    let says = format!(
        "{ext}: the camera or the board has moved since it was registered (5.0 mm, 0.00 deg from what the camera \
         sees now); run with --register on an empty board"
    );
    exits_2_saying(&out, &says, "moved registration");
    only_pings(&mut peer, "moved registration");

    // --register, but the first photo does not show the board: refused, and the stored file is left alone.
    let before = std::fs::read(&cell.extrinsics).unwrap();
    let out = cell.run(&port, &cell.hidden, &["--register"]);
    let err = stderr(&out);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("--register: the first photo must show the whole, empty board"), "{err}");
    assert_eq!(std::fs::read(&cell.extrinsics).unwrap(), before);
    only_pings(&mut peer, "--register without a board");

    // A calibration for photos of another size than the camera's.
    let mut small = storage::load_camera(&cell.camera).unwrap();
    // A valid one, at half the resolution (a calibration of another camera mode).
    let i = &mut small.intrinsics;
    (i.width, i.height, i.fx, i.fy, i.cx, i.cy) = (640, 480, i.fx / 2.0, i.fy / 2.0, i.cx / 2.0, i.cy / 2.0);
    let file = CameraFile { per_view_errors: vec![], ..small };
    storage::save_camera(&cell.camera, &file).unwrap();
    let says = format!(
        "{}: `image_width` is for 640x480 photos but the camera is set to 1280x720 (camera.width, camera.height): \
         calibrate again",
        cell.camera.display()
    );
    exits_2_saying(&cell.run(&port, &cell.empty, &[]), &says, "calibration of another size");
    only_pings(&mut peer, "calibration of another size");

    // No calibration at all.
    std::fs::remove_file(&cell.camera).unwrap();
    let out = cell.run(&port, &cell.empty, &[]);
    exits_2_saying(&out, &cell.camera.display().to_string(), "no calibration");
    only_pings(&mut peer, "no calibration");

    // Options of the other kind of run, before anything is opened.
    let dir = cell.empty.to_str().unwrap();
    exits_2_saying(
        &sorter(&["run", "--register"]),
        "--camera, --register, --skip-registration-check: need --port (a real arm)",
        "--register",
    );
    exits_2_saying(
        &sorter(&["run", "--camera", dir]),
        "--camera, --register, --skip-registration-check: need --port (a real arm)",
        "--camera",
    );
    exits_2_saying(
        &sorter(&["run", "--port", &port, "--scenario", "scenarios/three.toml"]),
        "--scenario, --faults: are for the simulated cell (no --port)",
        "--scenario with --port",
    );
    assert!(instructions(&peer.log()).is_empty());
}

/// A process of ours that is stopped when the test ends, even by a panic.
struct Running(Option<Child>);

impl Running {
    fn child(&mut self) -> &mut Child {
        self.0.as_mut().unwrap()
    }

    /// Ctrl-C (SIGINT), as a user stops it, then what it wrote.
    fn interrupt(mut self) -> Output {
        let child = self.0.take().unwrap();
        let ok = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
        assert!(ok.success());
        child.wait_with_output().unwrap()
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(mut child) = self.0.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// `sorter bus sim --link PATH`, waited for until the link exists.
fn start_bus_sim(link: &Path) -> Running {
    let child = common::sorter_command()
        .args(["bus", "sim", "--link"])
        .arg(link)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start sorter bus sim");
    let sim = Running(Some(child));
    common::wait_for("bus sim's link", Duration::from_secs(10), || link.symlink_metadata().is_ok());
    sim
}

fn report(out: &Output, what: &str) -> Value {
    assert!(out.status.success(), "{what}: {}", stderr(out));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{what}: {e}"))
}

#[test]
fn the_checks_pass_a_fresh_registration_and_run_the_cell_on_the_simulated_arm() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let cell = Cell::new("pass");
    let link = cell.dir.join("arm");
    let sim = start_bus_sim(&link);
    let port = link.to_str().unwrap();
    let ext = cell.extrinsics.display().to_string();

    // A moved board, registered again from the first photo: saved, and the cell runs on the new registration.
    cell.store_moved_registration(5.0);
    let out = cell.run(port, &cell.empty, &["--register", "--json"]);
    let done = report(&out, "--register");
    assert_eq!(done["status"], "done", "{}", stderr(&out));
    assert!(stderr(&out).contains(&format!("wrote {ext}")), "{}", stderr(&out));
    assert!(stderr(&out).contains("registered the camera again ("), "{}", stderr(&out));
    let fresh = storage::load_extrinsics(&cell.extrinsics).unwrap();
    let camera = fresh.camera_from_board.inverse() * Point3::origin();
    let robot = sorter::config::Config::load(&cell.config).unwrap().robot_from_board() * camera;
    // Through the shipped calibration, as README says of registration on rendered photos (within 1 mm).
    assert!((robot - cell.true_camera_mm).norm() < 1.0, "camera at {robot} vs {}", cell.true_camera_mm);

    // Run again without --register: the stored registration is checked against the first photo and agrees.
    let out = cell.run(port, &cell.empty, &["--json"]);
    let done = report(&out, "checked");
    assert_eq!(done["status"], "done");
    assert!(stderr(&out).contains(&format!("registration checked: within 0.0 mm and 0.00 deg of {ext}")), "{}", {
        stderr(&out)
    });
    assert!(done["objects"].as_array().unwrap().is_empty(), "{done}");

    // A first photo without the board cannot check anything: nothing moves (exit 2, saying how to go on), unless
    // the stored registration is trusted explicitly.
    let out = cell.run(port, &cell.hidden, &["--json"]);
    let refusal = format!("{ext} cannot be checked against the first photo");
    exits_2_saying(&out, &refusal, "hidden");
    exits_2_saying(
        &out,
        "clear the board, or run with --register on the empty board, or pass --skip-registration-check",
        "hidden",
    );
    let out = cell.run(port, &cell.hidden, &["--skip-registration-check", "--json"]);
    assert_eq!(report(&out, "trusted")["status"], "done");
    let note = format!("note: {ext} not checked against the camera (--skip-registration-check)");
    assert!(stderr(&out).contains(&note), "{}", stderr(&out));

    let out = sim.interrupt();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && log.contains("the safety monitor saw 0 violation(s)"), "{log}");
}

#[test]
fn watch_keeps_looking_after_the_board_is_empty_until_ctrl_c() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let dir = common::temp_dir("run-watch");
    // One ball, put down long after a run without --watch would have ended (two empty photos, 1 s apart).
    let scenario = dir.join("late.toml");
    std::fs::write(&scenario, "[[objects]]\ncolor = \"red\"\nboard_mm = [100.0, 40.0]\nappear_after_s = 5.0\n")
        .unwrap();
    let annotate = dir.join("passes");
    let child = common::sorter_command()
        .args(["run", "--watch", "--json", "--scenario", scenario.to_str().unwrap(), "--annotate"])
        .arg(&annotate)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start sorter run --watch");
    let mut run = Running(Some(child));
    // Read its log as it comes. Without --watch the cell stops at its second empty photo in a row ("nothing to
    // pick; done"); with it, Ctrl-C once the ball is sorted and two empty photos in a row have been looked past.
    let mut lines = BufReader::new(run.child().stderr.take().unwrap()).lines();
    let mut seen = Vec::new();
    let (mut sorted, mut empty_after) = (false, 0);
    while empty_after < 2 {
        let Some(line) = lines.next() else { break };
        let line = line.unwrap();
        // Let go over its bin (the photo after confirms it sorted: see the report below).
        sorted |= line.contains("-> bin red: dropped");
        if sorted && line.contains("nothing to pick; looking again") {
            empty_after += 1;
        }
        seen.push(line);
    }
    assert!(sorted && empty_after == 2, "{}", seen.join("\n"));
    // The log stays open while it stops (it still writes), and is read to its end.
    let out = run.interrupt();
    seen.extend(lines.map(Result::unwrap));
    let log = seen.join("\n");
    let run: Value = serde_json::from_slice(&out.stdout).expect("the report is written after Ctrl-C");
    assert_eq!(run["status"], "interrupted", "{log}");
    assert_eq!(run["violations"], 0, "{}", run["violation_details"]);
    let world = &run["world"]["objects"][0];
    assert_eq!((&world["final"], &world["was_held"]), (&Value::from("bin:red"), &Value::from(true)), "{world}");
    let objects = run["objects"].as_array().unwrap();
    assert_eq!(objects.len(), 1);
    assert_eq!(objects[0]["outcome"], "sorted");
    assert!(!log.contains("; done"), "{log}");
    let passes = run["passes"].as_array().unwrap();
    let first_seen = objects[0]["first_seen"].as_u64().unwrap() as usize;
    assert!(passes[first_seen..].iter().filter(|p| p["detected"] == 0).count() >= 2, "{log}");
    // --annotate kept every photo.
    for p in passes {
        let file = annotate.join(format!("pass_{:03}.png", p["pass"].as_u64().unwrap()));
        assert!(file.exists(), "{}", file.display());
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
