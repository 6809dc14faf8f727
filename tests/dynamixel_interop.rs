//! The driver against servos that are not our simulator: tests/peer/xm430.py is a bus of XM430-W350s written in
//! Python from the ROBOTIS e-manual (its own CRC table, packet parser, byte stuffing and control table with access
//! rules; it checks itself against the e-manual's example packets before serving) on a pseudo-terminal that the
//! client opens like a serial port. What the peer did is read from its own account (its control table and the
//! instructions it logged), not back through the client. The peer can also be made wrong on the wire (a CRC sent
//! high byte first, a status with the wrong instruction code, a model number in the wrong byte order), and the
//! same checks then fail: they can tell.

mod peer;

use peer::{instructions, Peer, MARGIN};
use sorter::dynamixel::control_table as ct;
use sorter::dynamixel::packet::ErrorCode;
use sorter::dynamixel::Error;
use std::process::Command;
use std::time::Duration;

const ARM: [u8; 5] = [11, 12, 13, 14, 15];

/// Ping, scan, reads and writes (byte stuffing both ways), sync and bulk transfers: every answer checked against
/// what the peer holds. Returns the first thing that did not hold.
fn exchanges(peer: &mut Peer) -> Result<(), String> {
    let mut c = peer.client();
    let e = |what: &str, err: Error| format!("{what}: {err}");
    let p = c.ping(13).map_err(|x| e("ping 13", x))?;
    if (p.id, p.model, p.firmware, p.alert) != (13, 1020, 48, false) {
        return Err(format!("ping 13 answered {p:?}"));
    }
    let found: Vec<(u8, u16)> = c.scan().map_err(|x| e("scan", x))?.servos.iter().map(|p| (p.id, p.model)).collect();
    if found != ARM.map(|id| (id, 1020)) {
        return Err(format!("scan found {found:?}"));
    }
    let model = c.read_u16(11, ct::MODEL_NUMBER.address).map_err(|x| e("read model", x))?;
    let delay = c.read_u8(11, ct::RETURN_DELAY_TIME.address).map_err(|x| e("read return delay", x))?;
    let position = c.read_u32(11, ct::PRESENT_POSITION.address).map_err(|x| e("read position", x))?;
    if (model, delay, position) != (1020, 250, 2048) {
        return Err(format!("reads gave model {model}, return delay {delay}, position {position}"));
    }
    // Every servo to return delay 0 (fewer waits), checked in the peer's own table.
    for id in ARM {
        c.write_u8(id, ct::RETURN_DELAY_TIME.address, 0).map_err(|x| e("write return delay", x))?;
        if peer.table(id, ct::RETURN_DELAY_TIME.address, 1) != [0] {
            return Err(format!("servo {id}'s return delay is not 0 after the write"));
        }
    }
    c.config_mut().return_delay = Duration::ZERO;
    // FF FF FD in the data: stuffed on the way out (the peer says it unstuffed it) and on the way back.
    let offset: i32 = i32::from_le_bytes([0xFF, 0xFF, 0xFD, 0xFF]);
    c.write_register(12, &ct::HOMING_OFFSET, i64::from(offset)).map_err(|x| e("write homing offset", x))?;
    let log = peer.log();
    if !log.last().is_some_and(|w| w["stuffed"] == true) {
        return Err(format!("the homing offset's write was not stuffed: {:?}", log.last()));
    }
    if peer.table_i32(12, ct::HOMING_OFFSET.address) != offset {
        return Err(format!("the peer holds homing offset {}", peer.table_i32(12, ct::HOMING_OFFSET.address)));
    }
    let back = c.read_register(12, &ct::HOMING_OFFSET).map_err(|x| e("read homing offset", x))?;
    if back != i64::from(offset) {
        return Err(format!("homing offset read back as {back}, not {offset}"));
    }
    // Torque on, then goals by sync write; the peer's servos are where they are told at once.
    for id in ARM {
        c.write_u8(id, ct::TORQUE_ENABLE.address, 1).map_err(|x| e("torque on", x))?;
    }
    let goals = [(11, 1000), (12, 2000), (13, 3000), (14, 4000), (15, 2100)];
    c.sync_write_i32(ct::GOAL_POSITION.address, &goals).map_err(|x| e("sync write", x))?;
    for (id, goal) in goals {
        if peer.table_i32(id, ct::GOAL_POSITION.address) != goal {
            return Err(format!("servo {id} holds goal {}, not {goal}", peer.table_i32(id, 116)));
        }
    }
    let present = c.sync_read_i32(ct::PRESENT_POSITION.address, &ARM).map_err(|x| e("sync read", x))?;
    if present != goals.map(|g| g.1) {
        return Err(format!("sync read of present positions gave {present:?}"));
    }
    // A 10-byte block (current, velocity, position), as the arm reads its state, in the order asked.
    let order = [14, 11, 13];
    let blocks = c.sync_read(126, 10, &order).map_err(|x| e("sync read of 10 bytes", x))?;
    for (id, block) in order.iter().zip(&blocks) {
        if *block != peer.table(*id, 126, 10) {
            return Err(format!("servo {id}'s block {block:?} is not the peer's"));
        }
    }
    let bulk = c
        .bulk_read(&[(11, ct::PRESENT_POSITION.address, 4), (15, ct::MODEL_NUMBER.address, 2), (13, 64, 2)])
        .map_err(|x| e("bulk read", x))?;
    if bulk != [1000i32.to_le_bytes().to_vec(), 1020u16.to_le_bytes().to_vec(), vec![1, 0]] {
        return Err(format!("bulk read gave {bulk:?}"));
    }
    c.bulk_write(&[(11, ct::LED.address, &[1]), (12, ct::PROFILE_VELOCITY.address, &77u32.to_le_bytes())])
        .map_err(|x| e("bulk write", x))?;
    if (peer.table(11, ct::LED.address, 1), peer.table_i32(12, ct::PROFILE_VELOCITY.address)) != (vec![1], 77) {
        return Err("the bulk write did not land".into());
    }
    let stats = c.stats();
    if stats.frame_errors != 0 {
        return Err(format!("corrupted frames on a clean line: {stats:?}"));
    }
    Ok(())
}

#[test]
fn ping_reads_writes_sync_and_bulk_transfers_agree_with_an_independent_servo() {
    let mut peer = Peer::start(&[]);
    exchanges(&mut peer).unwrap();
}

#[test]
fn the_checks_fail_against_a_servo_with_a_wrong_crc_or_a_wrong_field() {
    for (bug, says) in [
        // Every status rejected: the client reports the servo whose statuses were corrupted.
        ("crc", "ping 13: no valid status from servo 13"),
        // A status with another instruction code is no status: nothing came.
        ("inst", "ping 13: no status from servo 13"),
        // A field in the wrong byte order is read as what it says.
        ("model", "ping 13 answered PingInfo { id: 13, model: 64515"),
    ] {
        let mut peer = Peer::start(&["--bug", bug]);
        let err = exchanges(&mut peer).expect_err(bug);
        assert!(err.starts_with(says), "--bug {bug}: {err}");
    }
}

fn servo_error(result: Result<(), Error>) -> (u8, ErrorCode, String) {
    match result {
        Err(e @ Error::Servo { .. }) => {
            let Error::Servo { id, code, .. } = &e else { unreachable!() };
            (*id, *code, e.to_string())
        }
        other => panic!("expected a servo's error status, got {other:?}"),
    }
}

#[test]
fn statuses_with_errors_are_reported_with_the_servo_and_the_code() {
    let mut peer = Peer::start(&[]);
    let mut c = peer.client();
    // Writing EEPROM with torque on, and a read-only register: Access Error.
    c.write_u8(11, ct::TORQUE_ENABLE.address, 1).unwrap();
    let (id, code, msg) = servo_error(c.write_u8(11, ct::RETURN_DELAY_TIME.address, 0));
    assert_eq!((id, code), (11, ErrorCode::Access), "{msg}");
    assert!(msg.starts_with("servo 11 reports"), "{msg}");
    assert!(msg.contains("write of 1 bytes at 9 to servo 11"), "{msg}");
    assert_eq!(servo_error(c.write_u32(12, ct::PRESENT_POSITION.address, 5)).1, ErrorCode::Access);
    // Out of the register's range (no operating mode 2), part of a register, beyond the position limits.
    assert_eq!(servo_error(c.write_u8(12, ct::OPERATING_MODE.address, 2)).1, ErrorCode::DataRange);
    assert_eq!(servo_error(c.write_u16(12, ct::GOAL_POSITION.address, 100)).1, ErrorCode::DataLength);
    c.write_u32(12, ct::MAX_POSITION_LIMIT.address, 3000).unwrap();
    assert_eq!(servo_error(c.write_u32(12, ct::GOAL_POSITION.address, 3500)).1, ErrorCode::DataLimit);
    // The refused writes changed nothing.
    assert_eq!(peer.table(11, ct::RETURN_DELAY_TIME.address, 1), [250]);
    assert_eq!(peer.table(12, ct::OPERATING_MODE.address, 1), [3]);
    assert_eq!(peer.table_i32(12, ct::GOAL_POSITION.address), 2048);
    // An instruction this servo does not have: Instruction Error.
    assert_eq!(servo_error(c.action(13)).1, ErrorCode::Instruction);
    // A hardware error (overheating) sets the Alert bit of every status: a ping still answers and says so, a
    // read fails naming the servo, Hardware Error Status decodes it, and a reboot clears it.
    peer.ask("set 14 70 04");
    assert!(c.ping(14).unwrap().alert);
    match c.read_u32(14, ct::PRESENT_POSITION.address) {
        Err(Error::Alert { id: 14, .. }) => {}
        other => panic!("{other:?}"),
    }
    let errors = c.hardware_errors(14).unwrap();
    assert_eq!(errors.0, 0x04);
    assert!(errors.to_string().to_lowercase().contains("overheat"), "{errors}");
    c.reboot(14).unwrap();
    assert!(!c.ping(14).unwrap().alert);
    assert_eq!(c.read_u32(14, ct::PRESENT_POSITION.address).unwrap(), 2048);
}

#[test]
fn a_corrupted_or_lost_reply_is_asked_again_and_a_persistent_one_is_named() {
    let mut peer = Peer::start(&[]);
    let mut c = peer.client();
    // One corrupted status: asked again, right value, counted.
    peer.ask("corrupt 1");
    assert_eq!(c.read_u16(11, ct::MODEL_NUMBER.address).unwrap(), 1020);
    let s = c.stats();
    assert_eq!((s.retries, s.frame_errors), (1, 1), "{s:?}");
    // Every status corrupted: the client gives up after its retries, naming the servo.
    peer.ask("corrupt 100");
    let err = c.read_u16(11, ct::MODEL_NUMBER.address).unwrap_err();
    assert!(matches!(&err, Error::Corrupt { ids, .. } if ids == &[11]), "{err:?}");
    let text = err.to_string();
    assert!(text.starts_with("no valid status from servo 11 (asked 3 times over "), "{text}");
    assert!(text.contains("3 of 3 replies corrupted: check the cable, termination and baud"), "{text}");
    assert_eq!(c.stats().retries, 1 + u64::from(c.config().read_retries));
    peer.ask("corrupt 0");
    // In a sync read, a corrupted status (the first, servo 11's) and a lost one (servo 13's): the retry asks
    // only those two, and every value is right.
    peer.log();
    peer.ask("corrupt 1");
    peer.ask("silent 13 1");
    let present = c.sync_read_i32(ct::PRESENT_POSITION.address, &ARM).unwrap();
    assert_eq!(present, [2048; 5]);
    let asked: Vec<Vec<u8>> =
        instructions(&peer.log()).into_iter().filter(|(inst, _)| *inst == 0x82).map(|(_, ids)| ids).collect();
    assert_eq!(asked, [ARM.to_vec(), vec![11, 13]]);
    // A reply so late that the client has asked again: the late one answers the retry, and the retry's own reply,
    // which follows, is not taken for the answer to the next read.
    c.config_mut().return_delay = Duration::ZERO;
    peer.ask(&format!("delay {} 1", (MARGIN * 3 / 2).as_millis()));
    assert_eq!(c.read_u32(11, ct::MAX_POSITION_LIMIT.address).unwrap(), 4095);
    assert_eq!(c.read_u32(11, ct::VELOCITY_LIMIT.address).unwrap(), 350);
    assert_eq!(c.read_u32(11, ct::MIN_POSITION_LIMIT.address).unwrap(), 0);
    // A servo that stays silent is named.
    peer.ask("silent 13 100");
    let err = c.sync_read_i32(ct::PRESENT_POSITION.address, &ARM).unwrap_err();
    assert!(matches!(&err, Error::NoStatus { ids, .. } if ids == &[13]), "{err:?}");
    assert!(err.to_string().starts_with("no status from servo 13"), "{err}");
}

fn sorter(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_sorter")).args(args).current_dir(env!("CARGO_MANIFEST_DIR")).output().unwrap()
}

#[test]
fn sorter_scans_and_moves_an_independent_arm() {
    let mut peer = Peer::start(&[]);
    let out = sorter(&["bus", "scan", "--port", &peer.path]);
    let (text, summary) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{summary}");
    // README's example output.
    let want: String = ARM.iter().map(|id| format!("id  {id}  model  1020  firmware 48\n")).collect();
    assert_eq!(text, want);
    assert_eq!(
        summary,
        format!("5 servo(s) at 1000000 baud on {} (2 broadcast rounds, every reply intact)\n", peer.path)
    );
    // README's move: configured, streamed, and where the peer's servos end up is what the command says.
    let out = sorter(&["move", "--port", &peer.path, "--pose", "200", "0", "50", "90", "--gripper", "closed"]);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("\njoints (0.000, 25.752, -17.578, 81.738) deg\n"), "{text}");
    assert!(text.contains("\ngrasp point (200.174, 0.000, 50.156) mm, pitch 89.9 deg"), "{text}");
    let counts: Vec<i32> = [11, 12, 13, 14].iter().map(|&id| peer.table_i32(id, ct::GOAL_POSITION.address)).collect();
    let degrees: Vec<f64> = counts.iter().map(|&n| ct::counts_to_rad(n).to_degrees()).collect();
    for (got, want) in degrees.iter().zip([0.0, 25.752, -17.578, 81.738]) {
        assert!((got - want).abs() < 5e-4, "the peer's goals {degrees:?}");
    }
    // The set-up README describes, in the peer's own tables: return delay 0, joints in position mode with the
    // config's limits, the gripper in current-based position mode, torque on, the watchdog off again.
    for id in ARM {
        assert_eq!(peer.table(id, ct::RETURN_DELAY_TIME.address, 1), [0], "servo {id}");
        assert_eq!(peer.table(id, ct::TORQUE_ENABLE.address, 1), [1], "servo {id}");
    }
    for id in [11, 12, 13, 14] {
        assert_eq!(peer.table(id, ct::OPERATING_MODE.address, 1), [3], "servo {id}");
        assert_eq!(peer.table(id, ct::BUS_WATCHDOG.address, 1), [0], "servo {id}");
    }
    // While streaming the watchdog was on: 100 ms, 5 units of 20 ms, written to every joint in one sync write
    // (address 98, one byte, then id and value for 11..14).
    let watchdog = peer.log().iter().filter(|e| e["inst"] == 0x83 && e["params"] == "620001000b050c050d050e05").count();
    assert_eq!(watchdog, 1);
    assert_eq!(peer.table(15, ct::OPERATING_MODE.address, 1), [5]);
    // q2's limits, -117.4..89.9 deg, in counts.
    assert_eq!(peer.table_i32(12, ct::MIN_POSITION_LIMIT.address), ct::rad_to_counts((-117.4f64).to_radians()));
    assert_eq!(peer.table_i32(12, ct::MAX_POSITION_LIMIT.address), ct::rad_to_counts(89.9f64.to_radians()));
    assert_eq!(peer.table_i32(15, ct::GOAL_POSITION.address), ct::rad_to_counts(50f64.to_radians()));
}

#[test]
fn the_wrong_servo_model_is_refused_before_anything_is_written() {
    // XM430-W210s (model 1030) where the config says XM430-W350s: `move` and the real-arm `run` refuse after the
    // pings, and no instruction but Ping reached the bus.
    let mut peer = Peer::start(&["--model", "1030"]);
    let frames = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/recorded");
    let port = peer.path.clone();
    for args in [
        vec!["move", "--port", port.as_str(), "--joints", "0", "0", "0", "0"],
        vec!["run", "--port", port.as_str(), "--camera", frames],
    ] {
        let out = sorter(&args);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(
            err.contains("servo 11 is model 1030 firmware 48; expected an XM430-W350 (model 1020)"),
            "{args:?}: {err}"
        );
        let sent = instructions(&peer.log());
        assert!(!sent.is_empty() && sent.iter().all(|(inst, _)| *inst == 0x01), "{args:?}: {sent:?}");
    }
}
