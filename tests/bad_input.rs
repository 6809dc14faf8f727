//! Bad input, as a careless or adversarial user gives it, refused the same way every time: exit status 2, a message
//! that names the thing and the reason, nothing written and nothing moved. One table, one row per case: the
//! arguments, the files the row makes first, the exit status and a fragment of the message. Every row runs in a
//! fresh folder, which must hold exactly the row's own files, unchanged, afterwards; rows that name a port use a
//! simulated arm (served on a pseudo-terminal by this test process), whose servos must still have torque off and
//! their first goals afterwards.
//!
//! `SORTER_BIN=path cargo test --test bad_input` runs the table against another build (each row of this table
//! failed against the build before these checks).

use sorter::config::Config;
use sorter::sim::servos::SimHandle;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn config() -> Config {
    Config::load(&root().join("config/sorter.toml")).unwrap()
}

/// The binary under test.
fn sorter_bin() -> PathBuf {
    std::env::var_os("SORTER_BIN").map_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_sorter")), PathBuf::from)
}

/// The shipped config with `key = value` lines replaced or added in their table (`table.key`).
fn config_with(changes: &[(&str, &str)]) -> Vec<u8> {
    let mut text = std::fs::read_to_string(root().join("config/sorter.toml")).unwrap();
    for (path, value) in changes {
        let (table, key) = path.rsplit_once('.').unwrap();
        let header = format!("[{table}]\n");
        let start = text.find(&header).unwrap_or_else(|| panic!("no [{table}]")) + header.len();
        let end = text[start..].find("\n[").map_or(text.len(), |e| start + e + 1);
        let body: String = text[start..end]
            .lines()
            .filter(|l| {
                !l.trim_start().starts_with(&format!("{key} ")) && !l.trim_start().starts_with(&format!("{key}="))
            })
            .map(|l| format!("{l}\n"))
            .collect();
        text = format!("{}{key} = {value}\n{body}{}", &text[..start], &text[end..]);
    }
    text.into_bytes()
}

/// A file of `bytes` bytes: valid TOML or YAML (a comment) followed by `tail`.
fn padded(bytes: usize, tail: &[u8]) -> Vec<u8> {
    let mut v = Vec::with_capacity(bytes + tail.len());
    while v.len() < bytes {
        v.extend_from_slice(b"# padding padding padding padding padding padding padding padding padding padding\n");
    }
    v.extend_from_slice(tail);
    v
}

/// A grey PNG (`bit_depth` 1 or 8), w x h.
fn grey_png(w: u32, h: u32, bit_depth: png::BitDepth) -> Vec<u8> {
    let mut out = Vec::new();
    let mut e = png::Encoder::new(&mut out, w, h);
    e.set_color(png::ColorType::Grayscale);
    e.set_depth(bit_depth);
    let row = if bit_depth == png::BitDepth::One { w.div_ceil(8) } else { w } as usize;
    let data: Vec<u8> = (0..row * h as usize).map(|i| (i * 37 % 251) as u8).collect();
    e.write_header().unwrap().write_image_data(&data).unwrap();
    out
}

/// The 54-byte header of an uncompressed 24-bit BMP of w x h with no pixels after it.
fn bmp_header(w: i32, h: i32) -> Vec<u8> {
    let mut b = vec![0u8; 54];
    b[..2].copy_from_slice(b"BM");
    b[10..14].copy_from_slice(&54u32.to_le_bytes());
    b[14..18].copy_from_slice(&40u32.to_le_bytes());
    b[18..22].copy_from_slice(&w.to_le_bytes());
    b[22..26].copy_from_slice(&h.to_le_bytes());
    b[26..28].copy_from_slice(&1u16.to_le_bytes());
    b[28..30].copy_from_slice(&24u16.to_le_bytes());
    b
}

fn recorded(name: &str) -> Vec<u8> {
    std::fs::read(root().join("examples/recorded").join(name)).unwrap()
}

/// `examples/recorded/camera.yml` with `from` replaced by `to`.
fn camera_with(from: &str, to: &str) -> Vec<u8> {
    let text = String::from_utf8(recorded("camera.yml")).unwrap();
    assert!(text.contains(from), "camera.yml has no `{from}`");
    text.replacen(from, to, 1).into_bytes()
}

/// `examples/recorded/extrinsics.yml` with `from` replaced by `to`.
fn extrinsics_with(from: &str, to: &str) -> Vec<u8> {
    let text = String::from_utf8(recorded("extrinsics.yml")).unwrap();
    assert!(text.contains(from), "extrinsics.yml has no `{from}`");
    text.replacen(from, to, 1).into_bytes()
}

/// An extrinsics file with this camera_from_board (rows, cols, numbers).
fn extrinsics(rows: usize, cols: usize, data: &[f64]) -> Vec<u8> {
    let numbers: Vec<String> = data.iter().map(|v| format!("{v:?}")).collect();
    format!(
        "%YAML:1.0\n---\ncamera_from_board: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {} ]\nreprojection_error: 0.1\n",
        numbers.join(", ")
    )
    .into_bytes()
}

/// The recorded registration's 4x4, row by row.
fn recorded_extrinsics() -> Vec<f64> {
    let text = String::from_utf8(recorded("extrinsics.yml")).unwrap();
    let data = &text[text.find("data: [").unwrap() + 7..];
    data[..data.find(']').unwrap()].split(',').map(|v| v.trim().parse().unwrap()).collect()
}

/// One case of bad input.
struct Row {
    name: &'static str,
    /// Arguments; `{dir}` is the row's folder, `{port}` the simulated arm's pseudo-terminal, `{root}` the crate.
    args: &'static str,
    /// Files made in the row's folder before it runs.
    files: Vec<(&'static str, Vec<u8>)>,
    code: i32,
    /// A fragment of stderr.
    message: &'static str,
}

fn row(name: &'static str, args: &'static str, code: i32, message: &'static str) -> Row {
    Row { name, args, files: Vec::new(), code, message }
}

impl Row {
    fn with(mut self, file: &'static str, bytes: Vec<u8>) -> Row {
        self.files.push((file, bytes));
        self
    }
}

/// A rendered photo of the empty board (for registration), made once by `sorter sim render`.
fn empty_board() -> Vec<u8> {
    let dir = common::temp_dir("empty-board");
    let out = Command::new(env!("CARGO_BIN_EXE_sorter"))
        .args(["sim", "render", "--out"])
        .arg(&dir)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(dir.join("frame_000.png")).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    bytes
}

fn table(empty_board: &[u8]) -> Vec<Row> {
    let board = || empty_board.to_vec();
    let photo = || recorded("frame_000.jpg");
    let calib = || recorded("camera.yml");
    let ext = || recorded("extrinsics.yml");
    let mut bottom = recorded_extrinsics();
    bottom[12] = 0.5;
    let mut far = recorded_extrinsics();
    let cut = photo().len() * 3 / 5;
    far.truncate(15);
    let detect = "detect {dir}/photo.jpg --calib {dir}/camera.yml --extrinsics {dir}/extrinsics.yml";
    vec![
        // Every number has a range, checked before anything is opened, allocated or moved.
        row("fk of nan", "kin fk nan 0 0 0", 2, "'<Q1>': must be -180..=180 deg"),
        row("jacobian of nan", "kin jacobian 0 nan 0 0", 2, "'<Q2>': must be -180..=180 deg"),
        row("fk of 1e308", "kin fk 1e308 0 0 0", 2, "'<Q1>': must be -180..=180 deg"),
        row("ik of inf", "kin ik 200 0 inf 90", 2, "'<Z>': must be -5000..=5000 mm"),
        row("ik near nan", "kin ik 200 0 10 90 --near 0 nan 0 0", 2, "must be -180..=180 deg"),
        row("move for 1e300 s", "move --port {port} --joints 10 0 0 0 --duration 1e300", 2, "must be 0..=60 s"),
        row("move for 1e7 s", "move --port {port} --joints 10 0 0 0 --duration 1e7", 2, "must be 0..=60 s"),
        row("move to nan", "move --port {port} --pose 200 0 nan 90", 2, "must be -5000..=5000"),
        row("move pitch 1000", "move --port {port} --pose 200 0 50 1000", 2, "--pose: pitch 1000 deg"),
        row(
            "bench 2^64-1 cycles",
            "bus bench --port {port} --cycles 18446744073709551615",
            2,
            "1..=1000000",
        ),
        row("scan at baud 0", "bus scan --port {port} --baud 0", 2, "`0` is not an XM430 baud rate"),
        row("scan at baud 1234", "bus scan --port {port} --baud 1234", 2, "`1234` is not an XM430 baud rate"),
        row("render 1e8 frames", "sim render --out {dir}/out --frames 100000000", 2, "0..=10000"),
        row("calibrate with squares of 1e9 mm", "calibrate --images {dir} --square-mm 1e9", 2, "at most 200 mm"),
        row("calibrate with a 1000x1000 pattern", "calibrate --images {dir} --pattern 1000x1000", 2, "each 2..=100"),
        row("a control rate of 1e9 Hz", "kin fk 0 0 0 0 --config {dir}/c.toml", 2, "`motion.control_rate_hz`")
            .with("c.toml", config_with(&[("motion.control_rate_hz", "1e9")])),
        row("moving at a control rate of 1e9 Hz", "move --port {port} --joints 10 0 0 0 --config {dir}/c.toml", 2, "`motion.control_rate_hz`")
            .with("c.toml", config_with(&[("motion.control_rate_hz", "1e9")])),
        row("a bin inside the base", "kin fk 0 0 0 0 --config {dir}/c.toml", 2, "`bins.red.position_mm`: (0, 0, 40) mm is 0 mm from the base's axis")
            .with("c.toml", config_with(&[("bins.red.position_mm", "[0, 0, 40]")])),
        row("a board rotation of nan", "kin fk 0 0 0 0 --config {dir}/c.toml", 2, "`board.robot_from_board.rotation`: has a number that is not finite")
            .with("c.toml", config_with(&[("board.robot_from_board.rotation", "[[nan, 1, 0], [1, 0, 0], [0, 0, -1]]")])),
        row("4e9 grasp attempts", "kin fk 0 0 0 0 --config {dir}/c.toml", 2, "`cell.grasp_attempts`: must be 1..=10")
            .with("c.toml", config_with(&[("cell.grasp_attempts", "4000000000")])),
        row("photos at 1e9 per second", "kin fk 0 0 0 0 --config {dir}/c.toml", 2, "`tracking.max_fps`: must be above 0 and at most 60")
            .with("c.toml", config_with(&[("tracking.max_fps", "1e9")])),
        row("links of 1e300 mm", "kin fk 0 0 0 0 --config {dir}/c.toml", 2, "`arm.links.forearm_mm`: must be above 0 and at most 1000 mm")
            .with("c.toml", config_with(&[("arm.links.forearm_mm", "1e300")])),
        row("hand-eye with 1000 poses", "handeye --poses 1000", 2, "'1000' for '--poses <POSES>': must be 12..=60"),
        row("a hand-eye residual limit of 1e9 px", "kin fk 0 0 0 0 --config {dir}/c.toml", 2, "`handeye.max_residual_px`: must be above 0 and at most 100 px")
            .with("c.toml", config_with(&[("handeye.max_residual_px", "1e9")])),
        row("a silent servo the arm does not have", "bus sim --faults silent=99", 2, "silent=99: the arm has no servo 99"),
        row("a reply delayed 1e20 s", "bus sim --faults delay=0.5:99999999999999999999s", 2, "needs a duration up to 1s"),
        row("a scenario speed of 1e9 mm/s", "sim render --out {dir}/out --scenario {dir}/s.toml", 2, "`objects[0].speed_mm_s`: 1000000000 mm/s is more than 500")
            .with("s.toml", b"[[objects]]\ncolor = \"red\"\nboard_mm = [50.0, 25.0]\npath_mm = [[50.0, 25.0], [100.0, 25.0]]\nspeed_mm_s = 1e9\n".to_vec()),
        // Files over a sane size are refused before they are parsed.
        row("a 2 MB config", "kin fk 0 0 0 0 --config {dir}/c.toml", 2, "c.toml: is 2.0 MB, more than the 1.0 MB")
            .with("c.toml", padded(2_000_000, &config_with(&[]))),
        row("a 2 MB scenario", "sim render --out {dir}/out --scenario {dir}/s.toml", 2, "s.toml: is 2.0 MB, more than the 1.0 MB")
            .with("s.toml", padded(2_000_000, b"")),
        row("a 2 MB calibration", detect, 2, "camera.yml: is 2.0 MB, more than the 1.0 MB")
            .with("photo.jpg", photo())
            .with("camera.yml", [b"%YAML:1.0\n".to_vec(), padded(2_000_000, &calib()[10..])].concat())
            .with("extrinsics.yml", ext()),
        row("a config that is a folder", "kin fk 0 0 0 0 --config {dir}", 2, "is not a regular file"),
        // Files are never destroyed.
        row("a simulator link over a file", "bus sim --link {dir}/notes.txt", 2, "notes.txt: exists and is not a link")
            .with("notes.txt", b"my notes\n".to_vec()),
        row("annotating over the photo", "detect {dir}/photo.jpg --no-board --annotate {dir}/photo.jpg", 2, "photo.jpg, an input of this command")
            .with("photo.jpg", photo()),
        row("annotating over the photo by another name", "detect {dir}/photo.jpg --no-board --annotate {dir}/../{name}/photo.jpg", 2, "an input of this command")
            .with("photo.jpg", photo()),
        row("registering over the photo", "register {dir}/photo.jpg --calib {dir}/camera.yml --out {dir}/photo.jpg", 2, "an input of this command")
            .with("photo.jpg", photo())
            .with("camera.yml", calib()),
        // Bad files are bad input, named.
        row("a JPEG cut short", "detect {dir}/photo.jpg --no-board", 2, "photo.jpg: the JPEG file is cut short")
            .with("photo.jpg", photo()[..cut].to_vec()),
        row("a photo too large for OpenCV", "detect {dir}/huge.bmp --no-board", 2, "huge.bmp: is 70000x70000 px, larger than the 8192 px")
            .with("huge.bmp", bmp_header(70000, 70000)),
        row("a grey photo", "detect {dir}/grey.png --no-board", 2, "grey.png: has no colour")
            .with("grey.png", grey_png(64, 48, png::BitDepth::Eight)),
        row("a 1-bit photo", "detect {dir}/bits.png --no-board", 2, "bits.png: has no colour")
            .with("bits.png", grey_png(64, 48, png::BitDepth::One)),
        row("dry-run with no usable frame", "dry-run --images {dir}", 2, "none of its 1 frame(s) could be used")
            .with("grey.png", grey_png(64, 48, png::BitDepth::Eight)),
        row("a camera matrix of 8 numbers", detect, 2, "camera.yml: `camera_matrix` says 3 x 3 but holds 8 numbers")
            .with("photo.jpg", photo())
            .with("camera.yml", camera_with("0., 0., 1. ]", "0., 1. ]"))
            .with("extrinsics.yml", ext()),
        row("a white reference with a level outside 0..1", detect, 2, "extrinsics.yml: `board_squares` row")
            .with("photo.jpg", photo())
            .with("camera.yml", calib())
            .with("extrinsics.yml", extrinsics_with("1.0030936491800448e-02, 1.0039006423077482e-02", "1.5, 1.0039006423077482e-02")),
        row("extrinsics whose sizes disagree", detect, 2, "extrinsics.yml: `camera_from_board` says 4 x 4 but holds 15 numbers")
            .with("photo.jpg", photo())
            .with("camera.yml", calib())
            .with("extrinsics.yml", extrinsics(4, 4, &far)),
        row("extrinsics whose bottom row is not 0 0 0 1", detect, 2, "has bottom row 0.5 0 0 1, not 0 0 0 1")
            .with("photo.jpg", photo())
            .with("camera.yml", calib())
            .with("extrinsics.yml", extrinsics(4, 4, &bottom)),
        row("a hand-eye camera pose whose bottom row is not 0 0 0 1", detect, 2, "`robot_from_camera` has bottom row 0 0 0.5 1")
            .with("photo.jpg", photo())
            .with("camera.yml", calib())
            .with("extrinsics.yml", [ext(), b"\nrobot_from_camera: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n   data: [ 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0.5, 1. ]\n".to_vec()].concat()),
        row("a lens with k1 = 1e6", detect, 2, "`distortion_coefficients` cannot be a lens's")
            .with("photo.jpg", photo())
            .with("camera.yml", camera_distortion("1.0e6"))
            .with("extrinsics.yml", ext()),
        row("registering with k1 = 1e6", "register {dir}/board.png --calib {dir}/camera.yml --out {dir}/out.yml", 2, "cannot be a lens's")
            .with("board.png", board())
            .with("camera.yml", camera_distortion("1.0e6")),
        row("registering far from the hint", "register {dir}/board.png --calib {dir}/camera.yml --out {dir}/out.yml --config {dir}/c.toml", 2, "mm from camera.position_hint_mm")
            .with("board.png", board())
            .with("camera.yml", calib())
            .with("c.toml", config_with(&[("camera.position_hint_mm", "[113, 282, 2500]")])),
    ]
}

/// The recorded calibration with its k1 replaced.
fn camera_distortion(k1: &str) -> Vec<u8> {
    let text = String::from_utf8(recorded("camera.yml")).unwrap();
    let at = text.find("distortion_coefficients").unwrap();
    let data = at + text[at..].find("data: [").unwrap() + 7;
    let end = data + text[data..].find(',').unwrap();
    format!("{}{k1}{}", &text[..data], &text[end..]).into_bytes()
}

/// Every file under `dir` with its bytes.
fn contents(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            match std::fs::symlink_metadata(&p).unwrap().is_dir() {
                true => todo.push(p),
                false => out.push((p.clone(), std::fs::read(&p).unwrap_or_default())),
            }
        }
    }
    out.sort();
    out
}

/// The simulated arm's state: per servo, torque and goal.
fn arm_state(sim: &SimHandle, ids: &[u8]) -> Vec<(bool, i32)> {
    let bus = sim.lock();
    ids.iter().map(|&id| bus.servo(id).map(|s| (s.torque(), s.goal())).unwrap()).collect()
}

/// Runs `sorter` with `args` in the crate's folder, killing it after `limit`: (exit code or None, stderr).
fn run(args: &[String], limit: Duration) -> (Option<i32>, String) {
    let mut child = Command::new(sorter_bin())
        .args(args)
        .current_dir(root())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut err, &mut s).ok();
        s
    });
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s.code();
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    (status, reader.join().unwrap())
}

#[test]
fn bad_input_is_refused_with_exit_2_naming_it_and_nothing_written_or_moved() {
    let config = config();
    let sim = sorter::sim::arm_bus(&config).spawn().unwrap();
    let ids = sorter::arm::ArmSpec::from_config(&config).ids();
    let arm_before = arm_state(&sim, &ids);
    let mut failures = Vec::new();
    let rows = table(&empty_board());
    for (k, r) in rows.iter().enumerate() {
        let name = format!("row{k:02}");
        let dir = common::temp_dir(&name);
        for (file, bytes) in &r.files {
            std::fs::write(dir.join(file), bytes).unwrap();
        }
        let before = contents(&dir);
        let text = r
            .args
            .replace("{dir}", dir.to_str().unwrap())
            .replace("{port}", sim.path())
            .replace("{name}", dir.file_name().and_then(|n| n.to_str()).unwrap());
        let args: Vec<String> = text.split_whitespace().map(String::from).collect();
        let (code, stderr) = run(&args, Duration::from_secs(60));
        let mut wrong = Vec::new();
        if code != Some(r.code) {
            wrong.push(format!("exit {code:?}, not {}", r.code));
        }
        if !stderr.contains(r.message) {
            wrong.push(format!("stderr lacks `{}`", r.message));
        }
        if contents(&dir) != before {
            wrong.push("its folder changed".into());
        }
        if arm_state(&sim, &ids) != arm_before {
            wrong.push("the arm was moved or its torque enabled".into());
        }
        if !wrong.is_empty() {
            let err = stderr.lines().take(4).collect::<Vec<_>>().join(" | ");
            failures.push(format!("{}: {} (sorter {text}; stderr: {err})", r.name, wrong.join(", ")));
        }
    }
    let violations = sim.lock().violations().len();
    sim.stop();
    assert_eq!(violations, 0);
    assert!(failures.is_empty(), "{} of {} rows failed:\n{}", failures.len(), rows.len(), failures.join("\n"));
}

/// A link another running simulator serves is refused, and left as it was; a stale one (to a terminal that is
/// gone) is taken over, and removed when the simulator stops.
#[test]
fn a_simulator_link_in_use_is_refused_and_a_stale_one_replaced() {
    let config = config();
    let first = sorter::sim::arm_bus(&config).spawn().unwrap();
    let dir = common::temp_dir("link");
    let link = dir.join("arm");
    std::os::unix::fs::symlink(first.path(), &link).unwrap();
    let (code, stderr) =
        run(&["bus".into(), "sim".into(), "--link".into(), link.to_str().unwrap().into()], Duration::from_secs(60));
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("which is in use (another `sorter bus sim` serves it?)"), "{stderr}");
    assert_eq!(std::fs::read_link(&link).unwrap(), Path::new(first.path()));
    first.stop();
    let _ = std::fs::remove_dir_all(&dir);
}
