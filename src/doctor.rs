//! `sorter doctor`: the first-day problems of a cell checked in one place, in the order they bite: the serial port
//! (there, a terminal, this user may open it, nobody else has it open), a USB adapter's latency timer, the servos
//! (IDs and baud against the config), the calibration files and the camera. Each check says ok, warning or
//! problem, what it found, and the fix in words with the command to run.

use crate::camera::FrameSource;
use crate::cell::startup::{check_registration, Registration, RegistrationRefused};
use crate::config::{CameraConfig, Config, ServoConfig};
use crate::dynamixel::control_table::BAUD_RATES;
use crate::dynamixel::{Client, ClientConfig, PingInfo};
use crate::priority::{self, Standing};
use crate::vision::storage;
use serde::Serialize;
use std::os::unix::fs::FileTypeExt;
use std::path::Path;
use std::time::{Duration, Instant};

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

/// The control loop's footing on this machine: whether this user may run it at a real-time priority (without one a
/// busy machine can stall it past the servos' Bus Watchdog), and a `powersave` CPU frequency governor (slow cores
/// while lightly loaded: every cycle takes longer).
pub fn scheduling() -> Vec<Check> {
    let mut checks = vec![match priority::control_standing() {
        s @ Standing::Fifo(_) => Check::ok(format!("the control loop may run at a real-time priority: {s}")),
        s @ Standing::Nice(_) => Check::warning(
            format!(
                "this user may not use a real-time priority: the control loop runs at {s}, and on a busy machine \
                 (a build, a browser, a video call) it can stall past the servos' Bus Watchdog, which stops the arm"
            ),
            priority::how_to_grant(),
        ),
    }];
    let governors = priority::governors();
    if governors.iter().any(|g| g == "powersave") {
        checks.push(Check::warning(
            format!(
                "the CPU frequency governor is {} (on a laptop, often the battery's): the cores run slow until \
                     they are busy, and every control cycle takes longer",
                governors.join(", ")
            ),
            "while the arm works: `sudo cpupower frequency-set -g performance` (Debian package linux-cpupower), or \
             `echo performance | sudo tee /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor`",
        ));
    } else if !governors.is_empty() {
        checks.push(Check::ok(format!("the CPU frequency governor is {}", governors.join(", "))));
    }
    checks
}

/// The port: it exists, is a character device, this user may open it for reading and writing, and no other
/// process has it open. A problem ends the list (the later checks need the one before).
pub fn port(port: &str) -> Vec<Check> {
    let path = Path::new(port);
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        // A folder on the way this user may not enter: the port may well be there.
        Err(e) if e.kind() == std::io::ErrorKind::PermissionDenied => {
            return vec![Check::problem(
                format!("{port}: this user may not reach it ({e})"),
                "a folder on its path is closed to this user: use the port's own name under /dev (`ls -l /dev/serial/by-id` \
                 shows where a link points), or open the folder to this user",
            )]
        }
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
            checks.push(Check::problem(format!("{port}: this user may not open it ({e})"), access_fix(&meta)));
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

/// How to get access to a port this user may not open: join the group that owns it, or, when its mode gives its
/// group no access, a udev rule that does.
fn access_fix(meta: &std::fs::Metadata) -> String {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let group = group_name(meta.gid()).unwrap_or_else(|| "dialout".into());
    if meta.permissions().mode() & 0o060 == 0o060 {
        format!("join the group that owns it, `{group}`, then log out and in again: `sudo usermod -aG {group} $USER`")
    } else {
        "only its owner may open it (its group has no access): a udev rule gives serial adapters to `dialout`: \
         `echo 'SUBSYSTEM==\"tty\", KERNEL==\"ttyUSB*\", GROUP=\"dialout\", MODE=\"0660\"' | sudo tee \
         /etc/udev/rules.d/99-dynamixel-port.rules`, replug the adapter, then `sudo usermod -aG dialout $USER` and \
         log out and in again"
            .into()
    }
}

/// The name of group `gid`, from /etc/group.
fn group_name(gid: u32) -> Option<String> {
    let groups = std::fs::read_to_string("/etc/group").ok()?;
    groups.lines().find_map(|line| {
        let mut fields = line.split(':');
        let name = fields.next()?;
        (fields.nth(1)?.parse::<u32>().ok()? == gid).then(|| name.to_owned())
    })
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

/// The servos found at one baud rate: (id, model, firmware) each.
struct Found {
    baud: u32,
    servos: Vec<(u8, u16, u8)>,
}

/// Scans at the configured rate and, unless every configured servo answered there, at every XM430 rate
/// (Protocol 2.0), then pings the servos still missing (and ID 1) in Protocol 1.0 at every rate; the checks: what
/// answered where, and what differs from the config.
pub fn servos(port: &str, servos: &ServoConfig, progress: &dyn Fn(&str)) -> Vec<Check> {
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
    for &baud in &rates {
        progress(&format!("scanning {port} at {baud} baud (Protocol 2.0)"));
        match scan(baud) {
            Ok(s) if !s.is_empty() => {
                found.push(Found { baud, servos: s.iter().map(|p| (p.id, p.model, p.firmware)).collect() })
            }
            Ok(_) => {}
            Err(e) => {
                checks.push(Check::problem(format!("scanning {port} at {baud} baud: {e}"), "check the port above"));
                return checks;
            }
        }
        // As many servos as the arm has: there are no more to look for.
        if found.iter().map(|f| f.servos.len()).sum::<usize>() >= want.len() {
            break;
        }
    }
    let nowhere: Vec<u8> =
        want.iter().copied().filter(|id| !found.iter().any(|f| f.servos.iter().any(|s| s.0 == *id))).collect();
    let mut in_protocol1 = Vec::new();
    if !nowhere.is_empty() {
        progress(&format!("pinging {port} in Protocol 1.0 at every rate"));
        match protocol1(port, &rates, &nowhere, margin) {
            Ok(old) => in_protocol1 = old,
            Err(e) => {
                checks.push(Check::problem(format!("pinging {port} in Protocol 1.0: {e}"), "check the port above"));
                return checks;
            }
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
    if !in_protocol1.is_empty() {
        checks.push(protocol1_check(port, &in_protocol1));
    }
    if found.is_empty() {
        // Nothing in 2.0 anywhere: unless servos answered in 1.0 (said above), the wiring or power.
        if in_protocol1.is_empty() {
            checks.push(Check::problem(
                format!("no servo answered on {port} at any XM430 baud rate (Protocol 2.0)"),
                "check the arm's 12 V power (the servos' LEDs blink once at power-on), the cable from the adapter to the \
                 first servo, and that the servos speak Protocol 2.0 (Dynamixel Wizard can switch a servo's protocol)",
            ));
        }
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
    checks
}

/// The servos among `ids` (and the factory's ID 1) that answer a Protocol 1.0 ping, at each of `rates`: (baud, id).
fn protocol1(port: &str, rates: &[u32], ids: &[u8], margin: Duration) -> Result<Vec<(u32, u8)>, String> {
    let mut ask: Vec<u8> = ids.iter().copied().chain([1]).collect();
    ask.sort_unstable();
    ask.dedup();
    let mut answered = Vec::new();
    for &baud in rates {
        let link = crate::arm::open_port(port, baud).map_err(|e| e.to_string())?;
        let mut client = Client::new(link, ClientConfig { baud, margin, ..ClientConfig::default() });
        for &id in &ask {
            if client.ping_protocol1(id).map_err(|e| e.to_string())?.is_some() {
                answered.push((baud, id));
            }
        }
    }
    Ok(answered)
}

/// Servos that answer only in Protocol 1.0: what to switch.
fn protocol1_check(port: &str, old: &[(u32, u8)]) -> Check {
    let list: Vec<String> = old.iter().map(|(baud, id)| format!("id {id} at {baud} baud")).collect();
    Check::problem(
        format!("{port}: {} answer(s) in Protocol 1.0 only ({}); sorter speaks 2.0", old.len(), list.join(", ")),
        "switch each to Protocol 2.0: in DYNAMIXEL Wizard 2.0 (Protocol 1.0 selected in its scan options), select \
         the servo, set Protocol Type (address 13) to 2 (torque off; an EEPROM setting), then `sorter doctor` again",
    )
}

/// The calibration files the config names: present, readable and sane, for the configured resolution, and how
/// old the registration is.
pub fn calibration(camera: &CameraConfig) -> Vec<Check> {
    let mut checks = Vec::new();
    let calib = &camera.calibration;
    match storage::load_camera(calib) {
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
    match storage::load_extrinsics(ext) {
        Ok(e) => {
            let age_days = std::fs::metadata(ext)
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .map(|d| d.as_secs_f64() / 86_400.0);
            let age = age_days.map_or(String::new(), |d| format!(", registered {d:.1} days ago"));
            checks.push(Check::ok(format!(
                "{}: reprojection error {:.2} px{age} (the camera check compares it with a fresh photo)",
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

/// A live camera's frame rate is timed over this many photos.
const RATE_PHOTOS: u32 = 10;
/// Below this rate a live camera is a warning: following a moving object needs a few fresh photos a second.
const MIN_FPS: f64 = 5.0;

/// The camera `source`: it opens and delivers a photo of the configured size and of the calibration's, a live one
/// at a usable frame rate; and the stored registration agrees with a fresh photo (of the whole board), as `sorter
/// run --port` checks before it moves anything.
pub fn camera(source: &str, config: &Config) -> Vec<Check> {
    let camera = &config.camera;
    let mut cam = match crate::camera::open(source, camera.width, camera.height) {
        Ok(c) => c,
        Err(e) => {
            return vec![Check::problem(
                format!("{e}"),
                "plug the camera in (`v4l2-ctl --list-devices` lists them) and pass it: --camera /dev/video0",
            )]
        }
    };
    let photo = match cam.grab() {
        Ok(photo) => photo,
        Err(e) => {
            return vec![Check::problem(
                format!("camera {}: no photo ({e:#})", cam.describe()),
                "another program may hold it: close it",
            )]
        }
    };
    use opencv::prelude::MatTraitConst;
    let (w, h) = (photo.cols() as u32, photo.rows() as u32);
    let what = format!("camera {}: a {w}x{h} photo", cam.describe());
    let mut checks = vec![match (w, h) == (camera.width, camera.height) {
        true => Check::ok(what),
        false => Check::problem(
            format!("{what}, the config says {}x{}", camera.width, camera.height),
            "set [camera] width and height to what the camera delivers (and calibrate at it)",
        ),
    }];
    if cam.settings().is_some() {
        checks.push(frame_rate(cam.as_mut()));
    }
    // The calibration's own problems are the calibration section's; here only what the photo can tell.
    let Ok(calib) = storage::load_camera(&camera.calibration) else { return checks };
    let i = &calib.intrinsics;
    if (i.width, i.height) != (w, h) {
        checks.push(Check::problem(
            format!("{}: for {}x{} photos, the camera's are {w}x{h}", camera.calibration.display(), i.width, i.height),
            "calibrate again at the camera's resolution: `sorter calibrate --images PHOTOS/`",
        ));
        return checks;
    }
    if !camera.extrinsics.exists() {
        return checks;
    }
    let mut said = Vec::new();
    checks.push(
        match check_registration(config, &calib, &photo, Registration::Check, &mut |l| said.push(l.to_owned())) {
            Ok(()) => Check::ok(format!("a fresh photo: {}", said.join("; "))),
            Err(e) => match e.downcast_ref::<RegistrationRefused>() {
                Some(RegistrationRefused::Moved { .. }) => Check::problem(
                    format!("{e}"),
                    "register again on the empty board: `sorter register PHOTO.png` (a photo of it in its place), or \
                 `sorter run --port DEV --register`; if the board may have moved on the table, `sorter handeye`",
                ),
                Some(RegistrationRefused::Unchecked { .. }) => Check::warning(
                    format!("{e}"),
                    "clear the board (the whole board in view, nothing on it), then `sorter doctor` again",
                ),
                None => {
                    Check::problem(format!("checking the registration: {e:#}"), "see the calibration section above")
                }
            },
        },
    );
    checks
}

/// A live camera's frame rate over [`RATE_PHOTOS`] photos.
fn frame_rate(cam: &mut dyn FrameSource) -> Check {
    let t = Instant::now();
    for _ in 0..RATE_PHOTOS {
        if let Err(e) = cam.grab() {
            return Check::problem(format!("camera {}: stopped delivering ({e:#})", cam.describe()), "plug it again");
        }
    }
    let fps = f64::from(RATE_PHOTOS) / t.elapsed().as_secs_f64();
    let what = format!("camera {}: {fps:.1} photos/s", cam.describe());
    match fps >= MIN_FPS {
        true => Check::ok(what),
        false => Check::warning(
            what,
            format!(
                "below {MIN_FPS} photos/s: a lower resolution, more light (long exposures slow a webcam down), or \
                 a USB port of its own; `v4l2-ctl --list-formats-ext` lists what the camera offers"
            ),
        ),
    }
}
