//! `sorter doctor`: the first-day problems of a cell checked in one place, in the order they bite: the serial port
//! (there, a terminal, this user may open it, nobody else has it open), a USB adapter's latency timer, the servos
//! (IDs and baud against the config), the calibration files and the camera. Each check says ok, warning or
//! problem, what it found, and the fix in words with the command to run.

use crate::config::{CameraConfig, ServoConfig};
use crate::dynamixel::control_table::BAUD_RATES;
use crate::dynamixel::{Client, ClientConfig, PingInfo};
use serde::Serialize;
use std::os::unix::fs::FileTypeExt;
use std::path::Path;
use std::time::Duration;

/// How a check came out.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Ok,
    Warning,
    Problem,
}

/// One check: its outcome, what was found, and how to fix it (None when nothing needs fixing).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Check {
    pub status: Status,
    pub what: String,
    pub fix: Option<String>,
}

impl Check {
    fn ok(what: impl Into<String>) -> Check {
        Check { status: Status::Ok, what: what.into(), fix: None }
    }
    fn warning(what: impl Into<String>, fix: impl Into<String>) -> Check {
        Check { status: Status::Warning, what: what.into(), fix: Some(fix.into()) }
    }
    fn problem(what: impl Into<String>, fix: impl Into<String>) -> Check {
        Check { status: Status::Problem, what: what.into(), fix: Some(fix.into()) }
    }
}

/// The port: it exists, is a character device, this user may open it for reading and writing, and no other
/// process has it open. A problem ends the list (the later checks need the one before).
pub fn port(port: &str) -> Vec<Check> {
    let path = Path::new(port);
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) => {
            return vec![Check::problem(
                format!("{port}: not there ({e})"),
                "plug the USB adapter (U2D2) in and power the arm; `ls /dev/ttyUSB* /dev/ttyACM*` lists the serial \
                 ports, `dmesg | tail` says what the last one plugged in was called",
            )]
        }
    };
    if !meta.file_type().is_char_device() {
        return vec![Check::problem(
            format!("{port}: not a character device (a serial port is one)"),
            "pass the adapter's device, e.g. --port /dev/ttyUSB0 (`ls /dev/ttyUSB* /dev/ttyACM*`)",
        )];
    }
    let mut checks = vec![Check::ok(format!("{port}: a character device"))];
    match std::fs::OpenOptions::new().read(true).write(true).open(path) {
        Ok(_) => checks.push(Check::ok(format!("{port}: this user may open it"))),
        Err(e) if e.kind() == std::io::ErrorKind::PermissionDenied => {
            checks.push(Check::problem(
                format!("{port}: this user may not open it ({e})"),
                "join the group that owns serial ports, then log out and in again: `sudo usermod -aG dialout $USER` \
                 (`ls -l` on the port shows the group)",
            ));
            return checks;
        }
        Err(e) => {
            checks.push(Check::problem(format!("{port}: cannot open it ({e})"), "unplug and plug the adapter again"));
            return checks;
        }
    }
    let holders = holders(path);
    checks.push(match holders.is_empty() {
        true => Check::ok(format!("{port}: no other process has it open")),
        false => Check::problem(
            format!("{port}: also open in {}", holders.join(", ")),
            "close that program (Dynamixel Wizard, a ROS node, another sorter, a serial monitor), or `kill PID`",
        ),
    });
    checks
}

/// The other processes that have `port` open, as "NAME (pid N)", from /proc/*/fd.
fn holders(port: &Path) -> Vec<String> {
    let Ok(target) = std::fs::canonicalize(port) else { return Vec::new() };
    let me = std::process::id().to_string();
    let Ok(procs) = std::fs::read_dir("/proc") else { return Vec::new() };
    let mut found = Vec::new();
    for p in procs.flatten() {
        let pid = p.file_name().to_string_lossy().into_owned();
        if !pid.bytes().all(|b| b.is_ascii_digit()) || pid == me {
            continue;
        }
        let Ok(fds) = std::fs::read_dir(p.path().join("fd")) else { continue };
        let open: Vec<_> = fds.flatten().filter_map(|fd| std::fs::read_link(fd.path()).ok()).collect();
        // A process holding a pseudo-terminal's master (/dev/ptmx) too serves the terminal (a simulated bus, a
        // terminal window): it is the other end of the line, not a second program on it.
        let serves = target.starts_with("/dev/pts") && open.iter().any(|t| t == Path::new("/dev/ptmx"));
        if open.contains(&target) && !serves {
            let name = std::fs::read_to_string(p.path().join("comm")).unwrap_or_default();
            found.push(format!("{} (pid {pid})", name.trim()));
        }
    }
    found
}

/// On an FTDI USB adapter (ttyUSB*), its latency timer: above 1 ms every reply waits for it. None on other ports.
pub fn latency(port: &str) -> Option<Check> {
    let (file, ms) = crate::arm::latency_timer(port)?;
    Some(match ms {
        0 | 1 => Check::ok(format!("{port}: latency timer {ms} ms")),
        _ => Check::warning(
            format!("{port}: latency timer {ms} ms, so every reply waits up to {ms} ms"),
            format!(
                "set it to 1 now: `echo 1 | sudo tee {file}`; and for good, a udev rule: `echo 'ACTION==\"add\", \
                 SUBSYSTEM==\"usb-serial\", DRIVER==\"ftdi_sio\", ATTR{{latency_timer}}=\"1\"' | sudo tee \
                 /etc/udev/rules.d/99-dynamixel-latency.rules`"
            ),
        ),
    })
}

/// The rate a new XM430 comes at.
const FACTORY_BAUD: u32 = 57_600;

/// The servos found at one baud rate.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Found {
    pub baud: u32,
    pub servos: Vec<(u8, u16, u8)>,
}

/// Scans at the configured rate and, unless every configured servo answered there, at every XM430 rate
/// (Protocol 2.0); the checks: what answered where, and what differs from the config.
pub fn servos(port: &str, servos: &ServoConfig) -> (Vec<Check>, Vec<Found>) {
    let want: Vec<u8> = servos.joint_ids.iter().copied().chain([servos.gripper_id]).collect();
    let margin = Duration::from_secs_f64(servos.reply_margin_ms / 1e3);
    let scan = |baud: u32| -> Result<Vec<PingInfo>, String> {
        let link = crate::arm::open_port(port, baud).map_err(|e| e.to_string())?;
        let mut client = Client::new(link, ClientConfig { baud, margin, ..ClientConfig::default() });
        client.scan().map(|r| r.servos).map_err(|e| e.to_string())
    };
    let mut found = Vec::new();
    let mut checks = Vec::new();
    let configured = servos.baud;
    // The configured rate, then the factory's 57600, then the rest fastest first (a silent rate costs a few
    // timeouts, long ones at 9600).
    let mut rates = vec![configured];
    if configured != FACTORY_BAUD {
        rates.push(FACTORY_BAUD);
    }
    rates.extend(BAUD_RATES.iter().rev().copied().filter(|&b| b != configured && b != FACTORY_BAUD));
    for baud in rates {
        match scan(baud) {
            Ok(s) if !s.is_empty() => {
                found.push(Found { baud, servos: s.iter().map(|p| (p.id, p.model, p.firmware)).collect() })
            }
            Ok(_) => {}
            Err(e) => {
                checks.push(Check::problem(format!("scanning {port} at {baud} baud: {e}"), "check the port above"));
                return (checks, found);
            }
        }
        // As many servos as the arm has: there are no more to look for.
        if found.iter().map(|f| f.servos.len()).sum::<usize>() >= want.len() {
            break;
        }
    }
    for f in &found {
        let list: Vec<String> =
            f.servos.iter().map(|(id, model, fw)| format!("id {id} (model {model}, firmware {fw})")).collect();
        checks.push(Check::ok(format!("at {} baud: {}", f.baud, list.join(", "))));
    }
    let at_config = found.iter().find(|f| f.baud == configured);
    let missing: Vec<u8> =
        want.iter().copied().filter(|id| !at_config.is_some_and(|f| f.servos.iter().any(|s| s.0 == *id))).collect();
    if found.is_empty() {
        checks.push(Check::problem(
            format!("no servo answered on {port} at any XM430 baud rate (Protocol 2.0)"),
            "check the arm's 12 V power (the servos' LEDs blink once at power-on), the cable from the adapter to the \
             first servo, and that the servos speak Protocol 2.0 (Dynamixel Wizard can switch a servo's protocol)",
        ));
    } else if missing.is_empty() {
        checks.push(Check::ok(format!("every configured servo {want:?} answers at the configured {configured} baud")));
    } else {
        let elsewhere: Vec<String> = found
            .iter()
            .filter(|f| f.baud != configured)
            .map(|f| {
                format!(
                    "{} at {} baud",
                    f.servos.iter().map(|s| s.0.to_string()).collect::<Vec<_>>().join(", "),
                    f.baud
                )
            })
            .collect();
        let mut what = format!("servos {missing:?} of the config ([servos] baud = {configured}) do not answer there");
        if !elsewhere.is_empty() {
            what += &format!("; found instead: ids {}", elsewhere.join("; ids "));
        }
        let mut steps: Vec<String> = found
            .iter()
            .filter(|f| f.baud != configured)
            .flat_map(|f| f.servos.iter().map(move |s| (f.baud, s.0)))
            .map(|(baud, id)| format!("`sorter bus set-baud --port {port} --baud {baud} --id {id} {configured}`"))
            .collect();
        let strangers: Vec<u8> =
            found.iter().flat_map(|f| f.servos.iter().map(|s| s.0)).filter(|id| !want.contains(id)).collect();
        let nowhere: Vec<u8> =
            want.iter().copied().filter(|id| !found.iter().any(|f| f.servos.iter().any(|s| s.0 == *id))).collect();
        if !strangers.is_empty() {
            steps.push(format!(
                "then give ids {strangers:?} the missing ids {nowhere:?}, one servo connected at a time: \
                 `sorter bus set-id --port {port} --id OLD NEW`"
            ));
        }
        checks.push(Check::problem(
            what,
            format!(
                "set the servos to the config's rate and IDs ({}), or change [servos] in the config to what was \
                 found; then `sorter doctor` again",
                steps.join("; ")
            ),
        ));
    }
    (checks, found)
}

/// The calibration files the config names: present, readable and sane, for the configured resolution, and how
/// old the registration is.
pub fn calibration(camera: &CameraConfig) -> Vec<Check> {
    let mut checks = Vec::new();
    let calib = &camera.calibration;
    match crate::vision::storage::load_camera(calib) {
        Ok(c) => {
            let i = &c.intrinsics;
            let size_ok = (i.width, i.height) == (camera.width, camera.height);
            checks.push(match size_ok {
                true => Check::ok(format!(
                    "{}: {}x{}, reprojection error {:.2} px",
                    calib.display(),
                    i.width,
                    i.height,
                    c.avg_reprojection_error
                )),
                false => Check::problem(
                    format!(
                        "{}: for {}x{} photos, the config's camera is {}x{}",
                        calib.display(),
                        i.width,
                        i.height,
                        camera.width,
                        camera.height
                    ),
                    "calibrate again at the configured resolution: `sorter calibrate --images PHOTOS/`, or set \
                     [camera] width and height to the calibration's",
                ),
            });
        }
        Err(e) => checks.push(Check::problem(
            format!("{e}"),
            "calibrate the camera: 15 to 20 photos of the board in varied poses, then `sorter calibrate --images \
             PHOTOS/` (calib/README.md)",
        )),
    }
    let ext = &camera.extrinsics;
    match crate::vision::storage::load_extrinsics(ext) {
        Ok(e) => {
            let age_days = std::fs::metadata(ext)
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .map(|d| d.as_secs_f64() / 86_400.0);
            let age = age_days.map_or(String::new(), |d| format!(", registered {d:.1} days ago"));
            checks.push(Check::ok(format!(
                "{}: reprojection error {:.2} px{age} (`sorter run --port` checks it against its first photo)",
                ext.display(),
                e.reprojection_error
            )));
        }
        Err(e) => checks.push(Check::problem(
            format!("{e}"),
            "register the camera: one photo of the empty board in its place, then `sorter register PHOTO.png`",
        )),
    }
    checks
}

/// The camera `source`: it opens and delivers a photo of the configured size.
pub fn camera(source: &str, camera: &CameraConfig) -> Vec<Check> {
    let mut cam = match crate::camera::open(source, camera.width, camera.height) {
        Ok(c) => c,
        Err(e) => {
            return vec![Check::problem(
                format!("{e}"),
                "plug the camera in (`v4l2-ctl --list-devices` lists them) and pass it: --camera /dev/video0",
            )]
        }
    };
    match cam.grab() {
        Ok(photo) => {
            use opencv::prelude::MatTraitConst;
            let (w, h) = (photo.cols(), photo.rows());
            let what = format!("camera {}: a {w}x{h} photo", cam.describe());
            match (w as u32, h as u32) == (camera.width, camera.height) {
                true => vec![Check::ok(what)],
                false => vec![Check::problem(
                    format!("{what}, the config says {}x{}", camera.width, camera.height),
                    "set [camera] width and height to what the camera delivers (and calibrate at it)",
                )],
            }
        }
        Err(e) => vec![Check::problem(
            format!("camera {}: no photo ({e:#})", cam.describe()),
            "another program may hold it: close it",
        )],
    }
}
