//! The client against the simulated bus: its logic on an in-memory line on the bus's simulated clock (exact
//! timeouts, repeatable faults), and the real serial stack on a pseudo-terminal in the `pty_` tests.

mod common;

use std::time::{Duration, Instant};

use serialport::TTYPort;
use sorter::dynamixel::control_table as ct;
use sorter::dynamixel::packet::{ErrorCode, FactoryReset};
use sorter::dynamixel::{Client, ClientConfig, Error, Transport};
use sorter::sim::servos::memory::{MemoryBus, MemoryLink};
use sorter::sim::servos::{SimBus, SimHandle};

const ARM: [u8; 5] = [11, 12, 13, 14, 15];

/// `bus` on an in-memory line, and a client over it with `config`.
fn start(bus: SimBus, config: ClientConfig) -> (MemoryBus, Client<MemoryLink>) {
    let bus = MemoryBus::new(bus);
    let link = bus.open(config.baud);
    (bus, Client::new(link, config))
}

/// The arm at factory settings, the client at its defaults.
fn arm() -> (MemoryBus, Client<MemoryLink>) {
    start(SimBus::default(), ClientConfig::default())
}

#[test]
fn ping_scan_read_write() {
    let (sim, mut c) = arm();
    let p = c.ping(13).unwrap();
    assert_eq!((p.id, p.model, p.firmware, p.alert), (13, 1020, 48, false));
    let found = c.scan().unwrap().servos;
    assert_eq!(found.iter().map(|p| p.id).collect::<Vec<_>>(), ARM);
    assert!(found.iter().all(|p| p.model == 1020));
    assert_eq!(c.read_u16(11, 0).unwrap(), 1020);
    assert_eq!(c.read_u8(11, ct::RETURN_DELAY_TIME.address).unwrap(), 250);
    assert_eq!(c.read_u32(11, ct::PRESENT_POSITION.address).unwrap(), 2048);
    assert_eq!(c.read(11, 132, 4).unwrap(), 2048u32.to_le_bytes());
    c.write_u8(12, ct::LED.address, 1).unwrap();
    c.write_u16(12, ct::POSITION_P_GAIN.address, 640).unwrap();
    c.write_u32(12, ct::PROFILE_VELOCITY.address, 77).unwrap();
    c.write_register(12, &ct::HOMING_OFFSET, -5).unwrap();
    assert_eq!(c.read_u16(12, ct::POSITION_P_GAIN.address).unwrap(), 640);
    assert_eq!(c.read_register(12, &ct::HOMING_OFFSET).unwrap(), -5);
    let s = sim.lock();
    let servo = s.servo(12).unwrap();
    assert_eq!((servo.get(&ct::LED), servo.get(&ct::PROFILE_VELOCITY)), (1, 77));
    drop(s);
    // The timeout is computed, not a flat pad: 14 bytes out, 15 back (+1 worst-case stuffing) at 10 bits/byte at
    // 1 Mbps = 300 us, + 500 us return delay, + the margin.
    let t = c.reply_timeout(14, 1, 4) - c.config().margin;
    assert_eq!(t, Duration::from_micros(300 + 500));
    assert!(c.stats().transactions >= 10);
    // On the bus clock a read takes its wire time and the return delay: 14 bytes out, 15 back, 500 us.
    let t0 = sim.now_s();
    c.read_u32(11, ct::PRESENT_POSITION.address).unwrap();
    assert!((sim.now_s() - t0 - 790e-6).abs() < 1e-6, "{} us", (sim.now_s() - t0) * 1e6);
}

#[test]
fn reg_write_action_reboot_factory_reset_clear() {
    let (_sim, mut c) = arm();
    c.reg_write(11, ct::LED.address, &[1]).unwrap();
    assert_eq!(c.read_u8(11, ct::REGISTERED_INSTRUCTION.address).unwrap(), 1);
    assert_eq!(c.read_u8(11, ct::LED.address).unwrap(), 0);
    c.action(11).unwrap();
    assert_eq!(c.read_u8(11, ct::LED.address).unwrap(), 1);
    c.reboot(11).unwrap();
    assert_eq!(c.read_u8(11, ct::LED.address).unwrap(), 0);
    c.write_u8(14, ct::RETURN_DELAY_TIME.address, 3).unwrap();
    c.factory_reset(14, FactoryReset::KeepId).unwrap();
    assert_eq!(c.read_u8(14, ct::RETURN_DELAY_TIME.address).unwrap(), 250);
    c.clear_multi_turn(13).unwrap();
    match c.action(12) {
        Err(Error::Servo { id: 12, code: ErrorCode::Instruction, .. }) => {}
        other => panic!("{other:?}"),
    }
}

/// A condition on the simulator's truth.
type Truth<'a> = &'a dyn Fn(&SimBus) -> bool;

/// Sync and bulk writes reach the servos (they move to the goals written) and sync and bulk reads bring back what
/// was asked, in the order asked. `wait` waits until a condition on the simulator's truth holds.
fn sync_and_bulk<T: Transport>(c: &mut Client<T>, wait: &dyn Fn(Truth<'_>)) {
    let at =
        |id: u8, counts: i32| move |b: &SimBus| b.servo(id).unwrap().get(&ct::PRESENT_POSITION) == i64::from(counts);
    c.write(0xFE, ct::RETURN_DELAY_TIME.address, &[0]).unwrap();
    c.config_mut().return_delay = Duration::ZERO;
    c.sync_write(ct::TORQUE_ENABLE.address, 1, &ARM.map(|id| (id, [1u8]))).unwrap();
    c.sync_write_i32(116, &[(11, 2100), (12, 2000), (13, 2048), (14, 1900), (15, 2300)]).unwrap();
    wait(&|b| at(11, 2100)(b) && at(12, 2000)(b) && at(14, 1900)(b) && at(15, 2300)(b));
    assert_eq!(c.sync_read_i32(132, &[15, 11, 14]).unwrap(), [2300, 2100, 1900]);
    let raw = c.sync_read(116, 4, &ARM).unwrap();
    assert_eq!(raw[1], 2000u32.to_le_bytes());
    c.bulk_write(&[(11, 65, &[1][..]), (13, 116, &2500i32.to_le_bytes()[..])]).unwrap();
    wait(&|b| at(13, 2500)(b));
    let got = c.bulk_read(&[(13, 132, 4), (11, 65, 1), (12, 0, 2)]).unwrap();
    assert_eq!(got, [2500u32.to_le_bytes().to_vec(), vec![1], vec![0xFC, 0x03]]);
    assert!(matches!(c.sync_write(116, 4, &[(11, [0u8; 2])]), Err(Error::InvalidArgument(_))));
}

#[test]
fn sync_and_bulk_transfers() {
    let (sim, mut c) = arm();
    sync_and_bulk(&mut c, &|done| assert!(sim.run_until(Duration::from_secs(2), done), "not reached in 2 s"));
}

#[test]
fn a_silent_servo_is_named_within_the_computed_timeout() {
    let bus = SimBus::default().with_faults("silent=13".parse().unwrap());
    let (sim, mut c) = start(bus, ClientConfig { read_retries: 0, ..ClientConfig::default() });
    let timeout = c.reply_timeout(19, 5, 20).as_secs_f64();
    // The sync read's 19 bytes take 190 us on the wire; every status 15 bytes (150 us) after a 500 us delay.
    let (tx, status) = (190e-6, 650e-6);
    let t0 = sim.now_s();
    let err = c.sync_read_i32(132, &ARM).unwrap_err();
    let elapsed = sim.now_s() - t0;
    // Replies come in order, so 14's status already proves 13 silent: the wait ends with 15's, not the timeout.
    assert!((elapsed - (tx + 4.0 * status)).abs() < 1e-6, "{elapsed} s vs timeout {timeout} s");
    assert!(matches!(&err, Error::NoStatus { ids, .. } if ids == &[13]), "{err:?}");
    let text = err.to_string();
    assert!(
        text.starts_with("no status from servo 13 within ")
            && text.ends_with("ms (sync read of 4 bytes at 132 from ids [11, 12, 13, 14, 15])"),
        "{text}"
    );
    // Silent last in line: the whole computed timeout passes, and no more.
    let t0 = sim.now_s();
    let err = c.sync_read_i32(132, &[11, 12, 14, 15, 13]).unwrap_err();
    let elapsed = sim.now_s() - t0;
    assert!((elapsed - (tx + timeout)).abs() < 1e-6, "{elapsed} s vs timeout {timeout} s");
    assert!(err.to_string().starts_with("no status from servo 13 within 6.5 ms"), "{err}");
    // With retries, only the silent servo is asked again; still named; retries counted; three timeouts in all.
    c.config_mut().read_retries = 2;
    // 13 timed out, so its status may still come: the next operation with another question first makes sure none
    // can (a barrier, waited out for four margins as 13 stays silent).
    let t0 = sim.now_s();
    assert!(c.ping(12).is_ok());
    let barrier = sim.now_s() - t0;
    assert!(barrier >= 4.0 * c.config().margin.as_secs_f64(), "{barrier} s");
    let t0 = sim.now_s();
    let err = c.read_u8(13, 65).unwrap_err();
    let one = c.reply_timeout(14, 1, 1).as_secs_f64() + 140e-6;
    assert!((sim.now_s() - t0 - 3.0 * one).abs() < 1e-6, "{} s vs 3 x {one} s", sim.now_s() - t0);
    assert!(err.to_string().contains("servo 13"), "{err}");
    assert_eq!(c.stats().retries, 2);
    assert!(c.ping(12).is_ok());
}

#[test]
fn servo_errors_are_typed_and_named() {
    let (sim, mut c) = arm();
    c.write_u8(11, ct::TORQUE_ENABLE.address, 1).unwrap();
    let e = c.write_u8(11, ct::RETURN_DELAY_TIME.address, 0).unwrap_err();
    assert!(matches!(e, Error::Servo { id: 11, code: ErrorCode::Access, alert: false, .. }), "{e:?}");
    assert!(e.to_string().starts_with("servo 11 reports access error"), "{e}");
    let e = c.write_u32(11, ct::GOAL_POSITION.address, 5000).unwrap_err();
    assert!(matches!(e, Error::Servo { id: 11, code: ErrorCode::DataLimit, .. }), "{e:?}");
    assert!(e.to_string().contains("write of 4 bytes at 116 to servo 11"), "{e}");
    // A hardware error: the Alert bit is its own error; the error status reads; reboot clears.
    sim.lock().servo_mut(14).unwrap().inject_hardware_error(ct::HardwareErrors::OVERHEATING);
    let e = c.sync_read_i32(132, &ARM).unwrap_err();
    assert!(matches!(e, Error::Alert { id: 14, .. }), "{e:?}");
    assert!(!e.is_transient());
    assert!(c.ping(14).unwrap().alert);
    assert_eq!(c.hardware_errors(14).unwrap().to_string(), "overheating");
    assert!(matches!(c.read_u8(14, 64), Err(Error::Alert { id: 14, .. })));
    c.reboot(14).unwrap();
    assert_eq!(c.hardware_errors(14).unwrap(), ct::HardwareErrors(0));
    assert_eq!(c.sync_read_i32(132, &ARM).unwrap().len(), 5);
}

#[test]
fn streaming_through_a_corrupting_line_succeeds_with_retries() {
    let bus = SimBus::default().with_faults("corrupt=0.01,seed=7".parse().unwrap());
    let config = ClientConfig { read_retries: 12, return_delay: Duration::ZERO, ..ClientConfig::default() };
    let (sim, mut c) = start(bus, config);
    for id in ARM {
        sim.lock().servo_mut(id).unwrap().put(&ct::RETURN_DELAY_TIME, 0);
    }
    // Torque on, robustly (a corrupted write is simply sent again).
    while c.sync_read(64, 1, &ARM).map(|v| v.iter().any(|b| b[0] == 0)).unwrap_or(true) {
        c.sync_write(64, 1, &ARM.map(|id| (id, [1u8]))).unwrap();
    }
    let t0 = sim.now_s();
    let mut last = Vec::new();
    for _ in 0..2000 {
        // A slow sine on every joint: under 1 rad/s, inside every limit.
        let t = sim.now_s() - t0;
        let goal = 2048 + (300.0 * (2.0 * t).sin()) as i32;
        c.sync_write_i32(116, &ARM.map(|id| (id, goal))).unwrap();
        last = c.sync_read_i32(132, &ARM).expect("sync read with retries");
    }
    let stats = c.stats();
    let s = sim.lock();
    let faults = s.fault_stats();
    println!("{stats:?} {faults:?} in {:.2} s of bus time", s.now() - t0);
    assert!(faults.corrupted > 500, "{faults:?}");
    assert!(stats.retries > 100, "{stats:?}");
    assert!(stats.frame_errors > 0, "{stats:?}");
    assert!(s.violations().is_empty(), "{:?}", s.violations());
    assert!(last.iter().all(|p| (1700..=2400).contains(p)), "{last:?}");
    assert!(s.goal_log(11).unwrap().len() > 1000);
}

/// Replies held back past the reply timeout arrive during the retry: the late status of a servo already heard is
/// set aside, not taken for a confused bus (which would fail every retry in turn).
#[test]
fn late_replies_from_a_timed_out_attempt_do_not_fail_the_retry() {
    let bus = SimBus::default().with_faults("delay=0.05:5ms,seed=3".parse().unwrap());
    let config = ClientConfig {
        read_retries: 8,
        return_delay: Duration::ZERO,
        margin: Duration::from_millis(3),
        ..ClientConfig::default()
    };
    let (sim, mut c) = start(bus, config);
    for id in ARM {
        sim.lock().servo_mut(id).unwrap().put(&ct::RETURN_DELAY_TIME, 0);
    }
    for _ in 0..1000 {
        assert_eq!(c.sync_read_i32(132, &ARM).expect("sync read with late replies").len(), 5);
    }
    let stats = c.stats();
    eprintln!("{stats:?}");
    assert!(stats.timeouts > 10 && stats.stragglers > 10, "{stats:?}");
}

/// The simulated arm behind a real pseudo-terminal, and a client on it with a margin for a loaded machine.
fn pty_arm(bus: SimBus) -> (SimHandle, Client<TTYPort>) {
    let config = ClientConfig { margin: Duration::from_millis(20), ..ClientConfig::default() };
    let sim = bus.spawn().expect("spawn the simulated bus");
    let port = sim.open(config.baud).expect("open the pty");
    (sim, Client::new(port, config))
}

/// The real serial stack: ping, scan, reads and writes, sync and bulk transfers through a pseudo-terminal.
#[test]
fn pty_ping_read_write_and_sync_through_a_real_serial_port() {
    let (sim, mut c) = pty_arm(SimBus::default());
    assert!(sim.path().starts_with("/dev/"), "{}", sim.path());
    assert_eq!(c.ping(13).unwrap().model, 1020);
    assert_eq!(c.scan().unwrap().servos.iter().map(|p| p.id).collect::<Vec<_>>(), ARM);
    assert_eq!(c.read_u32(11, ct::PRESENT_POSITION.address).unwrap(), 2048);
    c.write_u16(12, ct::POSITION_P_GAIN.address, 640).unwrap();
    assert_eq!(c.read_u16(12, ct::POSITION_P_GAIN.address).unwrap(), 640);
    sync_and_bulk(&mut c, &|done| common::wait_for("the goals", Duration::from_secs(10), || done(&sim.lock())));
    sim.stop();
}

/// The real serial stack in real time: a silent servo is named once the computed timeout has passed (and not
/// much later: the margin is generous for a loaded machine).
#[test]
fn pty_realtime_a_lost_reply_is_named_after_the_computed_timeout() {
    let (_sim, mut c) = pty_arm(SimBus::default().with_faults("silent=13".parse().unwrap()));
    c.config_mut().read_retries = 0;
    let timeout = c.reply_timeout(14, 1, 1);
    let t0 = Instant::now();
    let err = c.read_u8(13, 65).unwrap_err();
    let elapsed = t0.elapsed();
    assert!(matches!(&err, Error::NoStatus { ids, .. } if ids == &[13]), "{err:?}");
    assert!(elapsed >= timeout && elapsed < timeout + Duration::from_secs(1), "{elapsed:?} vs {timeout:?}");
    assert!(c.ping(12).is_ok());
}

/// A third of the ping replies corrupted (a ping status is 14 bytes: 2.85% of the bytes flipped spoils a third of
/// them, and a quarter of the broadcast requests too): every scan still finds exactly the five servos and counts the
/// bad replies, over many seeds.
#[test]
fn a_scan_through_a_corrupting_line_finds_every_servo_over_many_seeds() {
    let (mut replies, mut bad, mut rounds) = (0, 0, 0);
    let seeds = 200;
    for seed in 0..seeds {
        let faults = format!("corrupt=0.0285,seed={seed}").parse().unwrap();
        let (_sim, mut c) = start(SimBus::default().with_faults(faults), ClientConfig::default());
        let report = c.scan().expect("scan");
        let ids: Vec<u8> = report.servos.iter().map(|p| p.id).collect();
        assert_eq!(ids, ARM, "seed {seed}: {report:?}");
        assert!(report.servos.iter().all(|p| p.model == 1020 && p.firmware == 48), "seed {seed}: {report:?}");
        assert!(!report.unsure, "seed {seed}: {report:?}");
        (replies, bad, rounds) = (replies + report.replies, bad + report.bad_replies, rounds + report.rounds);
    }
    eprintln!("{seeds} scans: {rounds} rounds, {bad} of {replies} replies bad");
    // The line was as bad as stated: about a third of the replies that came were corrupted.
    assert!((0.2..0.45).contains(&(f64::from(bad) / f64::from(replies))), "{bad} of {replies}");
}

/// The arm on an in-memory line with `faults`, as a control loop talks to it: no return delay, and the patience of
/// the arm's Bus Watchdog window (100 ms).
fn patient(faults: &str) -> (MemoryBus, Client<MemoryLink>) {
    let bus = SimBus::default().with_faults(faults.parse().unwrap());
    let config = ClientConfig {
        return_delay: Duration::ZERO,
        patience: Duration::from_millis(100),
        read_retries: 2,
        ..ClientConfig::default()
    };
    let (sim, c) = start(bus, config);
    for id in ARM {
        sim.lock().servo_mut(id).unwrap().put(&ct::RETURN_DELAY_TIME, 0);
    }
    (sim, c)
}

/// Through 1% dropped and 1% corrupted bytes each way, a five-servo sync read (a control cycle's read) always
/// succeeds within the patience the arm gives it (its Bus Watchdog window), however many attempts that takes.
#[test]
fn sync_reads_through_a_dropping_and_corrupting_line_succeed_within_the_patience() {
    let (sim, mut c) = patient("drop=0.01,corrupt=0.01,seed=11");
    for i in 0..1000 {
        let read = c.sync_read(126, 10, &ARM);
        assert_eq!(read.unwrap_or_else(|e| panic!("read {i}: {e}")).len(), 5);
    }
    let stats = c.stats();
    let faults = sim.lock().fault_stats();
    eprintln!("{stats:?} {faults:?}");
    assert!(faults.dropped > 300 && faults.corrupted > 300, "{faults:?}");
    assert!(stats.retries > 100, "{stats:?}");
}

/// At 5% dropped and 5% corrupted bytes the link is too bad to use, and the error says so: replies came, corrupted,
/// so the cable is the suspect, not a missing servo.
#[test]
fn a_hopeless_line_is_named_as_noise_not_as_a_missing_servo() {
    let bus = SimBus::default().with_faults("drop=0.05,corrupt=0.05,seed=5".parse().unwrap());
    let config = ClientConfig { read_retries: 0, patience: Duration::from_millis(100), ..ClientConfig::default() };
    let (_sim, mut c) = start(bus, config);
    let mut named = 0;
    for _ in 0..20 {
        if let Err(e) = c.sync_read(126, 10, &ARM) {
            let text = e.to_string();
            assert!(!text.contains("no status"), "{text}");
            assert!(text.contains("replies corrupted: check the cable, termination and baud"), "{text}");
            named += 1;
        }
    }
    assert!(named > 0);
}

/// The same noise through the real serial stack in real time: a five-servo sync read still always succeeds within
/// the patience (the simulated servos answer on time, the client asks again).
#[test]
fn pty_realtime_sync_reads_through_a_dropping_and_corrupting_line_succeed_within_the_patience() {
    let (sim, mut c) = pty_arm(SimBus::default().with_faults("drop=0.01,corrupt=0.01,seed=11".parse().unwrap()));
    c.config_mut().patience = Duration::from_millis(100);
    c.config_mut().margin = Duration::from_millis(5);
    for i in 0..500 {
        let read = c.sync_read(126, 10, &ARM);
        assert_eq!(read.unwrap_or_else(|e| panic!("read {i}: {e} ({:?})", c.stats())).len(), 5);
    }
    eprintln!("{:?} {:?}", c.stats(), sim.lock().fault_stats());
}

/// While a sync read asks again for one servo's lost status (here a servo that never answers), the others of the
/// operation keep hearing instructions often enough that their Bus Watchdogs (on, at the patience) never fire, even
/// when some of the requests asking all of them are themselves lost on the line.
#[test]
fn the_servos_keep_hearing_while_one_is_asked_again() {
    let (sim, mut c) = patient("silent=15,drop=0.03,seed=2");
    let watched = [11, 12, 13, 14];
    {
        let mut s = sim.lock();
        for id in ARM {
            let servo = s.servo_mut(id).unwrap();
            servo.put(&ct::TORQUE_ENABLE, 1);
            if watched.contains(&id) {
                servo.put(&ct::BUS_WATCHDOG, 5); // 100 ms
            }
        }
    }
    for i in 0..60 {
        match c.sync_read(126, 10, &ARM) {
            Err(Error::NoStatus { ids, .. } | Error::Corrupt { ids, .. }) => assert_eq!(ids, [15], "read {i}"),
            other => panic!("read {i}: {other:?}"),
        }
        let s = sim.lock();
        for id in watched {
            let value = s.servo(id).unwrap().get(&ct::BUS_WATCHDOG);
            assert_ne!(value, i64::from(ct::BUS_WATCHDOG_ERROR), "servo {id}'s watchdog fired during read {i}");
        }
    }
    let faults = sim.lock().fault_stats();
    assert!(faults.dropped > 100, "{faults:?}");
}
