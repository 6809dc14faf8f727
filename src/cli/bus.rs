//! `sorter bus`: scan a bus for servos, serve a simulated arm on a pseudo-terminal, time the control cycle.

use super::args::{self, BenchArgs, Bus, BusSimArgs, ScanArgs, ScanBaud, ServoAt, SetBaudArgs, SetIdArgs};
use super::open::connect;
use super::output::print_json;
use super::{BadArgument, STOP};
use anyhow::{bail, Context, Result};
use serde_json::json;
use sorter::arm::{self, ArmError, ArmSpec};
use sorter::config::Config;
use sorter::dynamixel::control_table::{self as ct, BAUD_RATES};
use sorter::dynamixel::{setup, Client, ClientConfig, ScanReport};
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Duration;

/// Runs one `bus` subcommand.
pub fn run(config: &Config, command: Bus) -> Result<()> {
    match command {
        Bus::Scan(a) => scan(config, a),
        Bus::Sim(a) => serve(config, a),
        Bus::Bench(a) => bench(config, a),
        Bus::SetId(a) => set_id(config, a),
        Bus::SetBaud(a) => set_baud(config, a),
    }
}

/// A client on `port` at `baud`, with the config's reply margin.
fn client_at(config: &Config, port: &str, baud: u32) -> Result<Client<serialport::TTYPort>> {
    let margin = Duration::from_secs_f64(config.servos.reply_margin_ms / 1e3);
    Ok(Client::new(arm::open_port(port, baud)?, ClientConfig { baud, margin, ..ClientConfig::default() }))
}

/// The servo `at` names, on a client at its rate, and the IDs a scan found there.
fn servo_at(config: &Config, at: &ServoAt) -> Result<(Client<serialport::TTYPort>, u8, Vec<u8>, u32)> {
    let baud = at.baud.unwrap_or(config.servos.baud);
    let mut client = client_at(config, &at.port, baud)?;
    let report = client.scan().with_context(|| format!("scanning {} at {baud} baud", at.port))?;
    let found: Vec<u8> = report.servos.iter().map(|s| s.id).collect();
    let id = setup::which(&found, at.id)
        .map_err(|e| BadArgument::new("--id", format!("{e} (on {} at {baud} baud)", at.port)))?;
    Ok((client, id, found, baud))
}

fn set_id(config: &Config, SetIdArgs { at, new_id }: SetIdArgs) -> Result<()> {
    let (mut client, id, found, baud) = servo_at(config, &at)?;
    match setup::set_id(&mut client, &found, id, new_id) {
        Err(e @ setup::SetupError::Taken(_)) => Err(BadArgument::new("NEW_ID", e.to_string()).into()),
        r => r.with_context(|| format!("setting servo {id}'s ID to {new_id}")),
    }?;
    println!("servo {id} is now id {new_id} (at {baud} baud on {}; read back)", at.port);
    Ok(())
}

fn set_baud(config: &Config, SetBaudArgs { at, new_baud }: SetBaudArgs) -> Result<()> {
    let (mut client, id, _, baud) = servo_at(config, &at)?;
    let value = setup::baud_value(new_baud)?;
    setup::write_baud(&mut client, id, value).with_context(|| format!("setting servo {id}'s baud to {new_baud}"))?;
    drop(client);
    let mut client = client_at(config, &at.port, new_baud)?;
    setup::verify_baud(&mut client, id, value).with_context(|| format!("setting servo {id}'s baud to {new_baud}"))?;
    println!("servo {id} is now at {new_baud} baud (was {baud}, on {}; read back)", at.port);
    Ok(())
}

fn scan(config: &Config, ScanArgs { port, baud, json }: ScanArgs) -> Result<()> {
    let bauds = match baud {
        Some(ScanBaud::All) => BAUD_RATES.to_vec(),
        Some(ScanBaud::Rate(rate)) => vec![rate],
        None => vec![config.servos.baud],
    };
    if let Some(w) = arm::latency_warning(&port) {
        eprintln!("{w}");
    }
    let margin = Duration::from_secs_f64(config.servos.reply_margin_ms / 1e3);
    let mut scans = Vec::new();
    for &baud in &bauds {
        if STOP.load(Ordering::Relaxed) {
            bail!("interrupted");
        }
        let link = arm::open_port(&port, baud)?;
        let mut client = Client::new(link, ClientConfig { baud, margin, ..ClientConfig::default() });
        let report = client.scan().with_context(|| format!("scanning {port} at {baud} baud"))?;
        if !json {
            for s in &report.servos {
                let alert = if s.alert { "  ALERT: hardware error" } else { "" };
                let at = if bauds.len() > 1 { format!("  baud {baud}") } else { String::new() };
                println!("id {:3}  model {:5}  firmware {}{at}{alert}", s.id, s.model, s.firmware);
            }
        }
        eprintln!("{}", scan_summary(&port, baud, &report));
        scans.push((baud, report));
    }
    if json {
        let doc = |baud: u32, r: &ScanReport| {
            json!({
                "baud": baud,
                "servos": r.servos.iter().map(|s| json!({"id": s.id, "model": s.model, "firmware": s.firmware}))
                    .collect::<Vec<_>>(),
                "rounds": r.rounds,
                "replies": r.replies,
                "bad_replies": r.bad_replies,
                "followed_up": r.followed_up,
                "unsure": r.unsure,
            })
        };
        let mut out = match scans.as_slice() {
            [(baud, r)] => doc(*baud, r),
            _ => json!({
                "servos": scans.iter().flat_map(|(baud, r)| r.servos.iter().map(move |s| {
                    json!({"id": s.id, "model": s.model, "firmware": s.firmware, "baud": baud})
                })).collect::<Vec<_>>(),
                "scans": scans.iter().map(|(baud, r)| doc(*baud, r)).collect::<Vec<_>>(),
            }),
        };
        out["port"] = json!(port);
        print_json(out)?;
    }
    if scans.iter().all(|(_, r)| r.servos.is_empty()) {
        let noisy = scans.iter().any(|(_, r)| r.bad_replies > 0);
        let rates = if bauds.len() > 1 { "any XM430 baud".to_string() } else { format!("{} baud", bauds[0]) };
        if noisy {
            bail!(
                "no servo answered intact at {rates} on {port}, but garbled replies came: check the cable, \
                 termination and baud (`--baud all` tries every rate)"
            );
        }
        bail!(
            "no servo answered at {rates} on {port}: check power and cable, try the factory rate (--baud 57600) \
             or every rate (--baud all), and on a U2D2 the latency timer"
        );
    }
    Ok(())
}

/// One line on what a scan at `baud` found and how clean the replies were.
fn scan_summary(port: &str, baud: u32, r: &ScanReport) -> String {
    let rounds = format!("{} broadcast round{}", r.rounds, if r.rounds == 1 { "" } else { "s" });
    let mut line = format!("{} servo(s) at {baud} baud on {port} ({rounds}", r.servos.len());
    if r.bad_replies == 0 {
        line += ", every reply intact)";
        return line;
    }
    line += &format!("; {} of {} replies corrupted or cut short", r.bad_replies, r.replies);
    if !r.followed_up.is_empty() {
        let ids: Vec<String> = r.followed_up.iter().map(u8::to_string).collect();
        line += &format!(", ids they named pinged one by one: {}", ids.join(", "));
    }
    line += "): check the cable, termination and baud";
    if r.unsure {
        line += "; the last round still had bad replies no servo found accounts for (or missed a servo found), so there may be more servos";
    }
    line
}

/// Serves the simulated arm until Ctrl-C, then says what its safety monitor saw.
fn serve(config: &Config, BusSimArgs { link, faults, ids: new_ids, baud, protocol }: BusSimArgs) -> Result<()> {
    let faults = args::faults(config, faults.as_deref())?;
    if let Some(l) = &link {
        refuse_link_in_use(l)?;
    }
    let config_ids = ArmSpec::from_config(config).ids();
    if !new_ids.is_empty() && new_ids.len() != config_ids.len() {
        let n = new_ids.len();
        return Err(BadArgument::new("--ids", format!("{n} ids: give five, joints q1..q4 then the gripper")).into());
    }
    let mut bus = sorter::sim::arm_bus(config).with_faults(faults);
    // The rate first, while each servo still has its own configured ID.
    for (i, old) in config_ids.iter().enumerate() {
        let servo = bus.servo_mut(*old).context("the simulated arm has every configured servo")?;
        if let Some(value) = baud.and_then(|b| BAUD_RATES.iter().position(|&r| r == b)) {
            servo.put(&ct::BAUD_RATE, value as i64);
        }
        if let Some(new) = new_ids.get(i) {
            servo.put(&ct::ID, i64::from(*new));
        }
        servo.put(&ct::PROTOCOL_TYPE, i64::from(protocol));
    }
    let handle = bus.spawn().context("starting the simulated bus")?;
    let path = match &link {
        Some(l) => {
            // Only a stale link is left there now (checked above); symlink() itself refuses anything made since.
            if l.symlink_metadata().is_ok() {
                std::fs::remove_file(l).with_context(|| format!("replacing the stale link {}", l.display()))?;
            }
            std::os::unix::fs::symlink(handle.path(), l)
                .with_context(|| format!("linking {} to {}", l.display(), handle.path()))?;
            l.display().to_string()
        }
        None => handle.path().to_owned(),
    };
    let ids = if new_ids.is_empty() { config_ids.to_vec() } else { new_ids };
    let baud = baud.unwrap_or(config.servos.baud);
    println!("{path}");
    eprintln!("simulated arm: XM430-W350 ids {ids:?} at {baud} baud, Protocol {protocol}.0, on {path}; Ctrl-C to stop");
    while !STOP.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let violations = handle.lock().violations().to_vec();
    // The link goes only if it is still ours (someone may have put something else there meanwhile).
    let ours = link.as_deref().filter(|l| std::fs::read_link(l).is_ok_and(|t| t == Path::new(handle.path())));
    if let Some(l) = ours {
        let _ = std::fs::remove_file(l);
    }
    handle.stop();
    eprintln!("stopped; the safety monitor saw {} violation(s)", violations.len());
    for v in violations.iter().take(20) {
        eprintln!("  {:.3} s: {}", v.time_s, v.text);
    }
    Ok(())
}

/// Refuses a `--link` path that holds something to keep: a file or folder, or a link to a terminal that exists (another
/// running `sorter bus sim` serves it, or a terminal that took its number). Nothing there, or a link to a terminal
/// that is gone (a simulator that died), can be used.
fn refuse_link_in_use(link: &Path) -> Result<(), BadArgument> {
    let Ok(meta) = link.symlink_metadata() else { return Ok(()) };
    let bad = |reason: String| BadArgument::new("--link", format!("{}: {reason}", link.display()));
    if !meta.file_type().is_symlink() {
        return Err(bad("exists and is not a link: refusing to replace it".into()));
    }
    match (std::fs::read_link(link), link.exists()) {
        (Ok(target), true) => Err(bad(format!(
            "links to {}, which is in use (another `sorter bus sim` serves it?): stop that one or choose another path",
            target.display()
        ))),
        _ => Ok(()),
    }
}

fn bench(config: &Config, BenchArgs { port, cycles, json }: BenchArgs) -> Result<()> {
    let cycles = cycles as usize;
    let mut arm = connect(config, &port)?;
    match arm.configure() {
        Ok(()) => {}
        Err(e @ ArmError::TorqueOn { .. }) => eprintln!("warning: not configured, timing as is: {e}"),
        Err(e) => return Err(e.into()),
    }
    let r = arm.bench(cycles, &STOP)?;
    if json {
        return print_json(json!({
            "cycles": r.cycles,
            "hz": r.hz,
            "cycle_us": {"p50": r.p50_us, "p99": r.p99_us, "max": r.max_us},
            "wire_us": r.wire_us,
            "wire_limit_hz": 1e6 / r.wire_us,
            "baud": config.servos.baud,
        }));
    }
    println!("{} cycles of sync write + sync read, 5 servos: {:.0} Hz", r.cycles, r.hz);
    println!("cycle time: p50 {:.0} us, p99 {:.0} us, max {:.0} us", r.p50_us, r.p99_us, r.max_us);
    println!(
        "wire time at {} baud: {:.0} us per cycle, so at most {:.0} Hz on a real bus",
        config.servos.baud,
        r.wire_us,
        1e6 / r.wire_us
    );
    Ok(())
}
