//! The simulated XM430 bus on a manual clock: control table rules, motion, faults, monitor; and the in-memory line
//! to it (wire times, faults, the quiet line, events at bus times).

use std::time::Duration;

use sorter::dynamixel::control_table as ct;
use sorter::dynamixel::packet::{self, Decoder, ErrorCode, Packet};
use sorter::dynamixel::Transport;
use sorter::sim::servos::memory::{MemoryBus, MemoryLink};
use sorter::sim::servos::{Faults, JointLimit, MonitorConfig, SimBus, ViolationKind, Xm430};

/// Sends one instruction (built by `f`) to the bus; the statuses it answers with.
fn send(bus: &mut SimBus, f: impl FnOnce(&mut Vec<u8>) -> usize) -> Vec<Packet> {
    let mut tx = Vec::new();
    f(&mut tx);
    let mut d = Decoder::new();
    d.push(&tx);
    let p = d.next().unwrap().unwrap();
    let mut rx = Decoder::new();
    for r in bus.handle_packet(&p) {
        rx.push(&r.bytes);
    }
    rx.map(Result::unwrap).collect()
}

fn error_of(replies: &[Packet]) -> Option<ErrorCode> {
    assert_eq!(replies.len(), 1, "{replies:?}");
    replies[0].status().unwrap().error.code()
}

fn write(bus: &mut SimBus, id: u8, reg: &ct::Register, value: i64) -> Option<ErrorCode> {
    let (b, n) = reg.encode(value);
    error_of(&send(bus, |t| packet::write(t, id, reg.address, &b[..n])))
}

fn read(bus: &mut SimBus, id: u8, reg: &ct::Register) -> i64 {
    let r = send(bus, |t| packet::read(t, id, reg.address, u16::from(reg.size)));
    let s = r[0].status().unwrap();
    assert_eq!(s.error.code(), None);
    reg.decode(s.params)
}

fn arm() -> SimBus {
    SimBus::default().with_manual_clock()
}

#[test]
fn factory_values() {
    let mut bus = arm();
    assert_eq!(read(&mut bus, 11, &ct::MODEL_NUMBER), 1020);
    assert_eq!(read(&mut bus, 11, &ct::FIRMWARE_VERSION), 48);
    assert_eq!(read(&mut bus, 12, &ct::ID), 12);
    assert_eq!(read(&mut bus, 12, &ct::BAUD_RATE), 1);
    assert_eq!(read(&mut bus, 12, &ct::RETURN_DELAY_TIME), 250);
    assert_eq!(read(&mut bus, 12, &ct::OPERATING_MODE), 3);
    assert_eq!(read(&mut bus, 12, &ct::VELOCITY_LIMIT), 350);
    assert_eq!(read(&mut bus, 12, &ct::CURRENT_LIMIT), 1193);
    assert_eq!(read(&mut bus, 12, &ct::MAX_POSITION_LIMIT), 4095);
    assert_eq!(read(&mut bus, 12, &ct::MIN_POSITION_LIMIT), 0);
    assert_eq!(read(&mut bus, 12, &ct::SHUTDOWN), 52);
    assert_eq!(read(&mut bus, 12, &ct::POSITION_P_GAIN), 800);
    assert_eq!(read(&mut bus, 12, &ct::STATUS_RETURN_LEVEL), 2);
    assert_eq!(read(&mut bus, 12, &ct::PRESENT_POSITION), 2048);
    // The whole table reads in one go, and beyond it is an Access error.
    let r = send(&mut bus, |t| packet::read(t, 11, 0, 147));
    assert_eq!(r[0].status().unwrap().params.len(), 147);
    assert_eq!(error_of(&send(&mut bus, |t| packet::read(t, 11, 140, 8))), Some(ErrorCode::Access));
}

#[test]
fn write_rules() {
    let mut bus = arm();
    assert_eq!(write(&mut bus, 11, &ct::TORQUE_ENABLE, 1), None);
    // EEPROM with torque on.
    assert_eq!(write(&mut bus, 11, &ct::RETURN_DELAY_TIME, 0), Some(ErrorCode::Access));
    assert_eq!(write(&mut bus, 11, &ct::OPERATING_MODE, 5), Some(ErrorCode::Access));
    // Read-only and undefined addresses.
    assert_eq!(write(&mut bus, 11, &ct::PRESENT_POSITION, 5), Some(ErrorCode::Access));
    assert_eq!(error_of(&send(&mut bus, |t| packet::write(t, 11, 66, &[0]))), Some(ErrorCode::Access));
    // Out of range, and a partial item.
    assert_eq!(write(&mut bus, 11, &ct::LED, 2), Some(ErrorCode::DataRange));
    assert_eq!(write(&mut bus, 11, &ct::PROFILE_VELOCITY, 40_000), Some(ErrorCode::DataRange));
    assert_eq!(error_of(&send(&mut bus, |t| packet::write(t, 11, 116, &[0, 8]))), Some(ErrorCode::DataLength));
    // Beyond the position limits: refused and not applied.
    assert_eq!(write(&mut bus, 11, &ct::GOAL_POSITION, 4096), Some(ErrorCode::DataLimit));
    assert_eq!(write(&mut bus, 11, &ct::GOAL_POSITION, -1), Some(ErrorCode::DataLimit));
    assert_eq!(read(&mut bus, 11, &ct::GOAL_POSITION), 2048);
    // With torque off, EEPROM is writable; tighter limits then apply.
    assert_eq!(write(&mut bus, 11, &ct::TORQUE_ENABLE, 0), None);
    assert_eq!(write(&mut bus, 11, &ct::MAX_POSITION_LIMIT, 3000), None);
    assert_eq!(write(&mut bus, 11, &ct::GOAL_POSITION, 3001), Some(ErrorCode::DataLimit));
    assert_eq!(write(&mut bus, 11, &ct::GOAL_POSITION, 3000), None);
    // Extended position mode has no limit check.
    assert_eq!(write(&mut bus, 11, &ct::OPERATING_MODE, 4), None);
    assert_eq!(write(&mut bus, 11, &ct::GOAL_POSITION, 9000), None);
    assert_eq!(write(&mut bus, 11, &ct::OPERATING_MODE, 2), Some(ErrorCode::DataRange));
    // A multi-item write is all or nothing.
    let both: Vec<u8> = [0u32, 0].iter().flat_map(|v| v.to_le_bytes()).collect();
    assert_eq!(error_of(&send(&mut bus, |t| packet::write(t, 12, 108, &both))), None);
    let bad: Vec<u8> = [10u32, 99_999].iter().flat_map(|v| v.to_le_bytes()).collect();
    assert_eq!(error_of(&send(&mut bus, |t| packet::write(t, 12, 108, &bad))), Some(ErrorCode::DataRange));
    assert_eq!(read(&mut bus, 12, &ct::PROFILE_ACCELERATION), 0);
}

/// Counts per second in one velocity unit, and per second squared in one acceleration unit.
const V: f64 = 0.229 / 60.0 * 4096.0;
const A: f64 = 214.577 / 3600.0 * 4096.0;

#[test]
fn trapezoidal_profile_follows_the_goal() {
    let mut bus = arm();
    write(&mut bus, 12, &ct::PROFILE_VELOCITY, 100);
    write(&mut bus, 12, &ct::PROFILE_ACCELERATION, 20);
    write(&mut bus, 12, &ct::TORQUE_ENABLE, 1);
    write(&mut bus, 12, &ct::GOAL_POSITION, 3048);
    let (vmax, a, d) = (100.0 * V, 20.0 * A, 1000.0);
    let t_acc = vmax / a;
    let total = d / vmax + t_acc;
    // Mid-acceleration: x = a t^2 / 2.
    bus.step_clock(Duration::from_secs_f64(t_acc / 2.0));
    let s = bus.servo(12).unwrap();
    let expect = 0.5 * a * (t_acc / 2.0).powi(2);
    assert!((s.position() - 2048.0 - expect).abs() < 3.0, "{} vs {expect}", s.position() - 2048.0);
    assert!(s.moving());
    // Cruise at the profile velocity.
    bus.step_clock(Duration::from_secs_f64(total / 2.0 - t_acc / 2.0));
    assert_eq!(read(&mut bus, 12, &ct::PRESENT_VELOCITY), 100);
    assert_eq!(read(&mut bus, 12, &ct::MOVING), 1);
    assert_eq!(read(&mut bus, 12, &ct::MOVING_STATUS) & 0b11, 0b10);
    let mid = read(&mut bus, 12, &ct::PRESENT_POSITION);
    assert!((mid - 2548).abs() <= 3, "{mid}");
    assert!(read(&mut bus, 12, &ct::PRESENT_CURRENT) > 0);
    // Not there just before the end; there and still just after.
    bus.step_clock(Duration::from_secs_f64(total / 2.0 - 0.03));
    assert!(bus.servo(12).unwrap().moving());
    bus.step_clock(Duration::from_millis(40));
    assert_eq!(read(&mut bus, 12, &ct::PRESENT_POSITION), 3048);
    assert_eq!(read(&mut bus, 12, &ct::MOVING), 0);
    assert_eq!(read(&mut bus, 12, &ct::MOVING_STATUS) & 1, 1);
    assert_eq!(read(&mut bus, 12, &ct::PRESENT_VELOCITY), 0);
}

#[test]
fn zero_profile_means_velocity_limit_and_infinite_acceleration() {
    let mut bus = arm();
    write(&mut bus, 13, &ct::TORQUE_ENABLE, 1);
    write(&mut bus, 13, &ct::GOAL_POSITION, 1048);
    let t = 1000.0 / (350.0 * V);
    bus.step_clock(Duration::from_secs_f64(0.5 * t));
    assert!((bus.servo(13).unwrap().position() - 1548.0).abs() < 10.0);
    assert_eq!(read(&mut bus, 13, &ct::PRESENT_VELOCITY), -350);
    bus.step_clock(Duration::from_secs_f64(0.5 * t + 0.002));
    assert_eq!(read(&mut bus, 13, &ct::PRESENT_POSITION), 1048);
}

#[test]
fn torque_off_holds_position() {
    let mut bus = arm();
    write(&mut bus, 11, &ct::TORQUE_ENABLE, 1);
    write(&mut bus, 11, &ct::GOAL_POSITION, 1000);
    bus.step_clock(Duration::from_millis(50));
    write(&mut bus, 11, &ct::TORQUE_ENABLE, 0);
    let here = bus.servo(11).unwrap().position();
    bus.step_clock(Duration::from_secs(1));
    assert_eq!(bus.servo(11).unwrap().position(), here);
    assert_eq!(read(&mut bus, 11, &ct::MOVING), 0);
}

#[test]
fn hardware_error_sets_alert_until_reboot() {
    let mut bus = arm();
    write(&mut bus, 14, &ct::TORQUE_ENABLE, 1);
    bus.servo_mut(14).unwrap().inject_hardware_error(ct::HardwareErrors::OVERLOAD);
    let r = send(&mut bus, |t| packet::ping(t, 14));
    assert!(r[0].status().unwrap().error.alert());
    assert_eq!(r[0].status().unwrap().error.code(), None);
    assert_eq!(read_alerted(&mut bus, 14, &ct::HARDWARE_ERROR_STATUS), 0x20);
    assert_eq!(read_alerted(&mut bus, 14, &ct::TORQUE_ENABLE), 0);
    assert_eq!(write(&mut bus, 14, &ct::TORQUE_ENABLE, 1), Some(ErrorCode::ResultFail));
    assert_eq!(ct::HardwareErrors(0x20).to_string(), "overload");
    // Other servos are unaffected.
    assert!(!send(&mut bus, |t| packet::ping(t, 13))[0].status().unwrap().error.alert());
    write(&mut bus, 14, &ct::LED, 1);
    send(&mut bus, |t| packet::reboot(t, 14));
    assert_eq!(read(&mut bus, 14, &ct::HARDWARE_ERROR_STATUS), 0);
    assert_eq!(read(&mut bus, 14, &ct::LED), 0, "reboot resets RAM");
    assert_eq!(write(&mut bus, 14, &ct::TORQUE_ENABLE, 1), None);
}

fn read_alerted(bus: &mut SimBus, id: u8, reg: &ct::Register) -> i64 {
    let r = send(bus, |t| packet::read(t, id, reg.address, u16::from(reg.size)));
    let s = r[0].status().unwrap();
    assert!(s.error.alert());
    reg.decode(s.params)
}

#[test]
fn bus_watchdog_stops_a_servo_left_alone() {
    let mut bus = arm();
    write(&mut bus, 12, &ct::TORQUE_ENABLE, 1);
    write(&mut bus, 12, &ct::BUS_WATCHDOG, 5); // 100 ms
    write(&mut bus, 12, &ct::GOAL_POSITION, 4000);
    // Kept alive by traffic every 60 ms.
    for _ in 0..3 {
        bus.step_clock(Duration::from_millis(60));
        send(&mut bus, |t| packet::ping(t, 12));
    }
    assert_eq!(bus.servo(12).unwrap().get(&ct::BUS_WATCHDOG), 5);
    // Left alone: it stops 100 ms after the last instruction.
    bus.step_clock(Duration::from_millis(300));
    let s = bus.servo(12).unwrap();
    assert_eq!(s.get(&ct::BUS_WATCHDOG), 0xFF);
    let stopped = s.position();
    assert!(stopped < 4000.0 - 100.0, "{stopped}");
    assert!((f64::from(s.goal()) - stopped).abs() <= 0.5);
    bus.step_clock(Duration::from_millis(100));
    assert_eq!(bus.servo(12).unwrap().position(), stopped);
    // Goals are refused until the watchdog is written 0.
    assert_eq!(write(&mut bus, 12, &ct::GOAL_POSITION, 3000), Some(ErrorCode::DataRange));
    assert_eq!(write(&mut bus, 12, &ct::BUS_WATCHDOG, 3), Some(ErrorCode::DataRange));
    assert_eq!(write(&mut bus, 12, &ct::BUS_WATCHDOG, 0), None);
    assert_eq!(write(&mut bus, 12, &ct::GOAL_POSITION, 3000), None);
    // With torque off the watchdog does not fire.
    write(&mut bus, 13, &ct::BUS_WATCHDOG, 1);
    bus.step_clock(Duration::from_millis(200));
    assert_eq!(bus.servo(13).unwrap().get(&ct::BUS_WATCHDOG), 1);
}

#[test]
fn status_return_level_and_broadcast() {
    let mut bus = arm();
    // The reply to the write that lowers the level already follows the new level.
    assert!(send(&mut bus, |t| packet::write(t, 11, 68, &[1])).is_empty());
    assert!(send(&mut bus, |t| packet::write(t, 11, 65, &[1])).is_empty());
    assert_eq!(read(&mut bus, 11, &ct::LED), 1);
    assert!(send(&mut bus, |t| packet::write(t, 12, 68, &[0])).is_empty());
    assert!(send(&mut bus, |t| packet::read(t, 12, 65, 1)).is_empty());
    assert_eq!(send(&mut bus, |t| packet::ping(t, 12)).len(), 1, "ping is always answered");
    // Broadcast write: no replies, all applied.
    assert!(send(&mut bus, |t| packet::write(t, 0xFE, 65, &[1])).is_empty());
    assert!((13..=15).all(|id| bus.servo(id).unwrap().get(&ct::LED) == 1));
}

#[test]
fn broadcast_ping_and_sync_and_bulk_reads_answer_in_order() {
    let servos = [14, 3, 9].into_iter().map(|id| Xm430::new(id).with_position(1000 + i32::from(id))).collect();
    let mut bus = SimBus::new(servos, MonitorConfig::default()).with_manual_clock();
    let ids: Vec<u8> = send(&mut bus, |t| packet::ping(t, 0xFE)).iter().map(|p| p.id).collect();
    assert_eq!(ids, [3, 9, 14]);
    let r = send(&mut bus, |t| packet::sync_read(t, 132, 4, &[14, 3, 77, 9]));
    let got: Vec<(u8, i64)> =
        r.iter().map(|p| (p.id, ct::PRESENT_POSITION.decode(p.status().unwrap().params))).collect();
    assert_eq!(got, [(14, 1014), (3, 1003), (9, 1009)]);
    let r = send(&mut bus, |t| packet::bulk_read(t, &[(9, 132, 4), (3, 0, 2), (14, 146, 1)]));
    let got: Vec<(u8, Vec<u8>)> = r.iter().map(|p| (p.id, p.status().unwrap().params.to_vec())).collect();
    assert_eq!(got, [(9, 1009u32.to_le_bytes().to_vec()), (3, vec![0xFC, 0x03]), (14, vec![30])]);
    // Each servo's return delay is honoured (factory 250 x 2 us).
    let mut tx = Vec::new();
    packet::ping(&mut tx, 0xFE);
    let mut d = Decoder::new();
    d.push(&tx);
    let replies = bus.handle_packet(&d.next().unwrap().unwrap());
    assert!(replies.iter().all(|r| r.delay == Duration::from_micros(500)));
}

#[test]
fn reg_write_action_factory_reset_clear() {
    let mut bus = arm();
    assert_eq!(error_of(&send(&mut bus, |t| packet::action(t, 11))), Some(ErrorCode::Instruction));
    assert_eq!(error_of(&send(&mut bus, |t| packet::reg_write(t, 11, 65, &[1]))), None);
    assert_eq!(read(&mut bus, 11, &ct::REGISTERED_INSTRUCTION), 1);
    assert_eq!(read(&mut bus, 11, &ct::LED), 0);
    assert!(send(&mut bus, |t| packet::action(t, 0xFE)).is_empty());
    assert_eq!(read(&mut bus, 11, &ct::LED), 1);
    assert_eq!(read(&mut bus, 11, &ct::REGISTERED_INSTRUCTION), 0);
    write(&mut bus, 11, &ct::RETURN_DELAY_TIME, 0);
    write(&mut bus, 11, &ct::BAUD_RATE, 3);
    send(&mut bus, |t| packet::factory_reset(t, 11, packet::FactoryReset::KeepIdAndBaud));
    assert_eq!(read(&mut bus, 11, &ct::RETURN_DELAY_TIME), 250);
    assert_eq!(read(&mut bus, 11, &ct::BAUD_RATE), 3);
    send(&mut bus, |t| packet::factory_reset(t, 11, packet::FactoryReset::All));
    assert!(bus.servo(11).is_none());
    assert_eq!(read(&mut bus, 1, &ct::BAUD_RATE), 1);
    // Clear folds a multi-turn position back into one turn.
    write(&mut bus, 12, &ct::OPERATING_MODE, 4);
    write(&mut bus, 12, &ct::TORQUE_ENABLE, 1);
    write(&mut bus, 12, &ct::GOAL_POSITION, 5000);
    bus.step_clock(Duration::from_secs(2));
    assert_eq!(error_of(&send(&mut bus, |t| packet::clear_multi_turn(t, 12))), None);
    assert_eq!(read(&mut bus, 12, &ct::PRESENT_POSITION), 5000 - 4096);
}

#[test]
fn gripper_stalls_on_an_object() {
    let mut bus = arm();
    write(&mut bus, 15, &ct::OPERATING_MODE, 5);
    write(&mut bus, 15, &ct::GOAL_CURRENT, 300);
    write(&mut bus, 15, &ct::TORQUE_ENABLE, 1);
    bus.servo_mut(15).unwrap().set_obstacle(Some(2400));
    write(&mut bus, 15, &ct::GOAL_POSITION, 2600);
    bus.step_clock(Duration::from_secs(1));
    let g = bus.gripper().unwrap();
    assert!(g.blocked && g.torque);
    assert_eq!((g.position, g.goal, g.current), (2400.0, 2600, 300));
    assert_eq!(read(&mut bus, 15, &ct::PRESENT_CURRENT), 300);
    // Opening again moves away from the object.
    write(&mut bus, 15, &ct::GOAL_POSITION, 2048);
    bus.step_clock(Duration::from_secs(1));
    let g = bus.gripper().unwrap();
    assert!(!g.blocked);
    assert_eq!(g.position, 2048.0);
    bus.servo_mut(15).unwrap().set_present_current(Some(-77));
    assert_eq!(read(&mut bus, 15, &ct::PRESENT_CURRENT), -77);
    let log = bus.goal_log(15).unwrap();
    assert_eq!(log.iter().map(|s| s.goal).collect::<Vec<_>>(), [2600, 2048]);
    assert!(log[1].time_s > log[0].time_s);
}

#[test]
fn monitor_records_limit_speed_profile_and_owner_violations() {
    let joints = vec![JointLimit { id: 11, min: 1000, max: 3000 }, JointLimit { id: 12, min: 1000, max: 3000 }];
    let config = MonitorConfig { joints, max_speed_rad_s: 2.0, ..MonitorConfig::default() };
    let mut bus = SimBus::new(vec![Xm430::new(11), Xm430::new(12)], config).with_manual_clock();
    bus.add_check(Box::new(|goals| {
        let sum: i32 = goals.iter().map(|g| g.1).sum();
        (sum > 5500).then(|| format!("below the table: sum {sum}"))
    }));
    let goals = |bus: &mut SimBus, a: i32, b: i32| {
        send(bus, |t| packet::sync_write(t, 116, 4, [(11, a.to_le_bytes()), (12, b.to_le_bytes())]));
    };
    // Smooth streaming at 1.5 rad/s (under 2): 10 ms steps of 9.8 counts.
    for k in 0..50 {
        goals(&mut bus, 2048 + k * 10, 2048);
        bus.step_clock(Duration::from_millis(10));
    }
    // One goal held up 9.9 ms by the line and delivered right before the next: no speed is judged from that.
    goals(&mut bus, 2048 + 500, 2048);
    bus.step_clock(Duration::from_micros(19_900));
    goals(&mut bus, 2048 + 510, 2048);
    bus.step_clock(Duration::from_micros(100));
    goals(&mut bus, 2048 + 520, 2048);
    bus.step_clock(Duration::from_millis(10));
    assert!(bus.violations().is_empty(), "{:?}", bus.violations());
    // A jump while streaming: 300 counts in 10 ms (measured over the 25 ms window: still far above 2 rad/s).
    goals(&mut bus, 2048 + 530 + 300, 2048);
    assert!(
        matches!(bus.violations()[0].kind, ViolationKind::Speed { rad_s } if rad_s > 10.0),
        "{:?}",
        bus.violations()
    );
    assert_eq!(bus.violations()[0].id, Some(11));
    // After a pause, a far goal is a point-to-point move, not a speed violation.
    bus.step_clock(Duration::from_millis(500));
    goals(&mut bus, 1500, 2048);
    assert_eq!(bus.violations().len(), 1);
    // Outside limits (plain write, a servo refuses nothing here since its own limits are wider).
    bus.step_clock(Duration::from_millis(500));
    send(&mut bus, |t| packet::write(t, 12, 116, &3500i32.to_le_bytes()));
    let v = &bus.violations()[1];
    assert_eq!(v.kind, ViolationKind::OutOfLimits { goal: 3500, min: 1000, max: 3000 });
    assert!(v.text.contains("servo 12"), "{}", v.text);
    // The owner's check saw 1500 + 3500 = 5000: fine; now 2100 + 3500.
    bus.step_clock(Duration::from_millis(500));
    send(&mut bus, |t| packet::bulk_write(t, &[(11, 116, &2100i32.to_le_bytes()[..])]));
    let v = bus.violations().last().unwrap();
    assert_eq!(v.kind, ViolationKind::Check);
    assert_eq!(v.text, "below the table: sum 5600");
    // A profile velocity above the limit: 200 units = 4.8 rad/s.
    send(&mut bus, |t| packet::write(t, 11, 112, &200u32.to_le_bytes()));
    assert!(matches!(bus.violations().last().unwrap().kind, ViolationKind::ProfileVelocity { .. }));
    assert_eq!(bus.violations().len(), 4);
}

#[test]
fn fault_specs_parse_and_name_bad_keys() {
    let f: Faults = "drop=0.01,corrupt=0.02,delay=0.05:3ms,silent=13,silent=14,seed=7".parse().unwrap();
    assert_eq!(f.drop, 0.01);
    assert_eq!(f.corrupt, 0.02);
    assert_eq!((f.delay_rate, f.delay), (0.05, Duration::from_millis(3)));
    assert_eq!(f.silent, [13, 14]);
    assert_eq!(f.seed, 7);
    let e = "drop=0.01,jitter=3".parse::<Faults>().unwrap_err().to_string();
    assert!(e.contains("unknown key `jitter`"), "{e}");
    let e = "corrupt=2".parse::<Faults>().unwrap_err().to_string();
    assert!(e.contains("`corrupt`"), "{e}");
    let e = "delay=0.1:3parsecs".parse::<Faults>().unwrap_err().to_string();
    assert!(e.contains("`delay`"), "{e}");
    let e = "silent=x".parse::<Faults>().unwrap_err().to_string();
    assert!(e.contains("`silent`"), "{e}");
}

#[test]
fn faults_are_deterministic_for_a_seed() {
    let run = |seed| {
        let f: Faults = format!("drop=0.05,corrupt=0.05,seed={seed}").parse().unwrap();
        let mut bus = arm().with_faults(f);
        let mut bytes: Vec<u8> = (0..=255).cycle().take(10_000).collect();
        bus.mangle(&mut bytes);
        (bytes, bus.fault_stats())
    };
    let (a, sa) = run(7);
    assert_eq!(run(7).0, a);
    assert_ne!(run(8).0, a);
    assert!((400..600).contains(&sa.dropped), "{sa:?}");
    assert!((400..600).contains(&sa.corrupted), "{sa:?}");
    assert_eq!(a.len() as u64, 10_000 - sa.dropped);
    // A silent servo acts but never answers.
    let mut bus = arm().with_faults("silent=13".parse().unwrap());
    assert!(send(&mut bus, |t| packet::write(t, 13, 65, &[1])).is_empty());
    assert_eq!(bus.servo(13).unwrap().get(&ct::LED), 1);
    assert_eq!(send(&mut bus, |t| packet::sync_read(t, 132, 4, &[12, 13, 14])).len(), 2);
}

#[test]
fn unit_conversions() {
    assert_eq!(ct::counts_to_rad(2048), 0.0);
    assert!((ct::counts_to_rad(3072) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    assert_eq!(ct::rad_to_counts(-std::f64::consts::PI), 0);
    assert_eq!(ct::rad_to_counts(ct::counts_to_rad(1234)), 1234);
    assert!((ct::velocity_to_rad_s(1) - 0.229 * 2.0 * std::f64::consts::PI / 60.0).abs() < 1e-12);
    assert_eq!(ct::rad_s_to_velocity(4.8), 200);
    assert!((ct::current_to_ma(100) - 269.0).abs() < 1e-9);
    assert_eq!(ct::ma_to_current(269.0), 100);
    assert!((ct::accel_to_rad_s2(1) - 0.374_507).abs() < 1e-5);
    assert_eq!(ct::rad_s2_to_accel(0.01), 1);
    assert_eq!(ct::rad_s2_to_accel(0.0), 0);
    assert_eq!(ct::HardwareErrors(0x2D).to_string(), "input voltage error, overheating, motor encoder error, overload");
    assert_eq!(ct::baud_from_register(3), Some(1_000_000));
    // The table is sorted, non-overlapping and within 147 bytes.
    for w in ct::ALL.windows(2) {
        assert!(w[0].address + u16::from(w[0].size) <= w[1].address, "{} overlaps {}", w[0].name, w[1].name);
    }
    assert_eq!(ct::register_at(118).unwrap().name, "Goal Position");
    assert!(ct::register_at(66).is_none());
    assert_eq!(ct::ALL.iter().filter(|r| r.area == ct::Area::Eeprom).map(|r| r.address).max(), Some(63));
}

/// An in-memory line at 1 Mbps to the arm at factory settings (return delay 500 us), with `faults`.
fn memory_line(faults: &str) -> (MemoryBus, MemoryLink) {
    let bus = MemoryBus::new(SimBus::default().with_faults(faults.parse().unwrap()));
    let link = bus.open(1_000_000);
    (bus, link)
}

/// What one read of the line brings, waiting at most until `deadline_s` of bus time.
fn receive_next(link: &mut MemoryLink, deadline_s: f64) -> Vec<u8> {
    let epoch = link.now() - Duration::from_secs_f64(link.bus().now_s());
    let mut buf = [0u8; 512];
    let n = link.receive(&mut buf, epoch + Duration::from_secs_f64(deadline_s)).unwrap();
    buf[..n].to_vec()
}

/// Everything the line delivers until `deadline_s` of bus time (the clock then stands at the deadline).
fn receive_until(link: &mut MemoryLink, deadline_s: f64) -> Vec<u8> {
    let mut got = Vec::new();
    loop {
        let chunk = receive_next(link, deadline_s);
        if chunk.is_empty() {
            return got;
        }
        got.extend_from_slice(&chunk);
    }
}

fn ping_bytes(id: u8) -> Vec<u8> {
    let mut tx = Vec::new();
    packet::ping(&mut tx, id);
    tx
}

#[test]
fn the_memory_line_takes_the_wire_time_and_the_return_delay_on_the_bus_clock() {
    let (bus, mut link) = memory_line("");
    let t0 = link.now();
    link.send(&ping_bytes(11)).unwrap();
    // 10 bytes at 10 bits a byte at 1 Mbps: 100 us for the ping to reach the servos.
    assert!((bus.now_s() - 100e-6).abs() < 1e-9, "{}", bus.now_s());
    // The status: model 1020, firmware 48, after the 500 us return delay and its own 140 us on the wire.
    let mut want = Vec::new();
    packet::status(&mut want, 11, 0, &[0xFC, 0x03, 48]);
    assert_eq!(receive_next(&mut link, 1.0), want);
    assert!((bus.now_s() - 740e-6).abs() < 1e-9, "{}", bus.now_s());
    // Nothing more comes: waiting runs the clock to the deadline, and the line's clock is the bus's.
    assert!(receive_until(&mut link, 0.002).is_empty());
    assert!((bus.now_s() - 0.002).abs() < 1e-8);
    assert_eq!((link.now() - t0).as_micros(), 2000);
    link.sleep_until(t0 + Duration::from_millis(5));
    assert!((bus.now_s() - 0.005).abs() < 1e-8);
    // A broadcast ping: every servo in ID order, each after its return delay and the one before it.
    link.send(&ping_bytes(0xFE)).unwrap();
    let mut d = Decoder::new();
    for _ in 0..5 {
        d.push(&receive_next(&mut link, 1.0));
    }
    let ids: Vec<u8> = d.map(|p| p.unwrap().id).collect();
    assert_eq!(ids, [11, 12, 13, 14, 15]);
    assert!((bus.now_s() - (0.005 + 100e-6 + 5.0 * 640e-6)).abs() < 1e-8, "{}", bus.now_s());
}

#[test]
fn the_memory_line_applies_the_bus_faults_in_both_directions() {
    // Every byte dropped on the way: nothing reaches the servos, nothing comes back.
    let (bus, mut link) = memory_line("drop=1");
    link.send(&ping_bytes(11)).unwrap();
    assert!(receive_until(&mut link, 0.01).is_empty());
    assert_eq!(bus.lock().fault_stats().dropped, 10);
    // Corrupted replies: bits flipped in both directions, so frames fail their CRC or never form.
    let (bus, mut link) = memory_line("corrupt=0.02,seed=5");
    let mut decoder = Decoder::new();
    for _ in 0..200 {
        link.send(&ping_bytes(12)).unwrap();
        decoder.push(&receive_until(&mut link, bus.now_s() + 0.003));
    }
    let frames: Vec<_> = decoder.collect();
    let good = frames.iter().filter(|f| f.is_ok()).count();
    assert!(good > 50 && good < 200, "{good} good of {}", frames.len());
    assert!(frames.iter().any(|f| f.is_err()), "no corrupted frame seen");
    assert!(bus.lock().fault_stats().corrupted > 50);
    // A held-back reply comes late; input discarded before it arrives does not lose it, after it does.
    let (bus, mut link) = memory_line("delay=1:5ms");
    link.send(&ping_bytes(13)).unwrap();
    assert!(receive_until(&mut link, 0.002).is_empty());
    link.discard_input().unwrap();
    assert_eq!(receive_next(&mut link, 0.01).len(), 14);
    assert!((bus.now_s() - (100e-6 + 5.5e-3 + 140e-6)).abs() < 1e-8, "{}", bus.now_s());
    link.send(&ping_bytes(13)).unwrap();
    link.sleep_until(link.now() + Duration::from_millis(10));
    link.discard_input().unwrap();
    assert!(receive_until(&mut link, bus.now_s() + 0.01).is_empty());
    assert_eq!(bus.lock().fault_stats().delayed, 2);
    // A silent servo acts and never answers.
    let (bus, mut link) = memory_line("silent=14");
    let mut tx = Vec::new();
    packet::write(&mut tx, 14, ct::LED.address, &[1]);
    link.send(&tx).unwrap();
    assert!(receive_until(&mut link, 0.01).is_empty());
    assert_eq!(bus.lock().servo(14).unwrap().get(&ct::LED), 1);
}

#[test]
fn a_partial_packet_is_dropped_once_the_line_goes_quiet() {
    let (_bus, mut link) = memory_line("");
    // A packet whose LEN promises 100 bytes that never come: the servos wait for them...
    let mut bogus = ping_bytes(11);
    bogus[5] = 100;
    link.send(&bogus).unwrap();
    // ...so a ping right behind it is taken for its body and not answered...
    link.send(&ping_bytes(11)).unwrap();
    assert!(receive_until(&mut link, 0.001).is_empty());
    // ...but once the line has been quiet for 2 ms the partial packet is forgotten.
    link.sleep_until(link.now() + Duration::from_millis(2));
    link.send(&ping_bytes(11)).unwrap();
    assert_eq!(receive_until(&mut link, 0.01).len(), 14);
}

#[test]
fn events_happen_at_their_bus_times() {
    let bus = MemoryBus::new(SimBus::default());
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let log = std::sync::Arc::clone(&seen);
    bus.at(0.0105, move |b| {
        b.servo_mut(11).unwrap().put(&ct::LED, 1);
        log.lock().unwrap().push(b.now());
    });
    let ticks = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let counter = std::sync::Arc::clone(&ticks);
    bus.every(Duration::from_millis(2), move |_| {
        counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    });
    bus.advance(Duration::from_millis(9));
    assert_eq!(bus.lock().servo(11).unwrap().get(&ct::LED), 0);
    assert_eq!(ticks.load(std::sync::atomic::Ordering::Relaxed), 4);
    bus.advance(Duration::from_millis(12));
    assert_eq!(*seen.lock().unwrap(), [0.0105]);
    assert_eq!(ticks.load(std::sync::atomic::Ordering::Relaxed), 10);
    // Running until a condition: a servo's move to a goal, on the bus clock.
    bus.lock().servo_mut(12).unwrap().write(ct::TORQUE_ENABLE.address, &[1]).unwrap();
    bus.lock().servo_mut(12).unwrap().write(ct::GOAL_POSITION.address, &2548i32.to_le_bytes()).unwrap();
    let t0 = bus.now_s();
    assert!(bus.run_until(Duration::from_secs(1), |b| !b.servo(12).unwrap().moving()));
    // 500 counts at the Velocity Limit (350 units, 1336 counts/s) take 0.374 s.
    let took = bus.now_s() - t0;
    assert!((took - 500.0 / (350.0 * V)).abs() < 0.002, "{took} s");
    assert!(!bus.run_until(Duration::from_millis(50), |b| b.servo(12).unwrap().goal() == 0));
}
