//! The arm layer against the simulated servos: configuration, streaming, and every way a move must stop or never
//! start, on an in-memory line on the bus's simulated clock (faults and interruptions at exact bus times); and a
//! streamed move and a lost reply through the real serial stack on a pseudo-terminal in the `pty_` tests.

mod common;

use common::{config, connect, memory_bus, ready, settle};
use sorter::arm::{check_setpoints, Arm, ArmError, ArmSpec};
use sorter::dynamixel::control_table as ct;
use sorter::dynamixel::Error as BusError;
use sorter::dynamixel::{Client, ClientConfig};
use sorter::kinematics::{Joints, Pose};
use sorter::sim::servos::memory::MemoryBus;
use sorter::sim::servos::{SimBus, SimHandle};
use sorter::trajectory::{Profile, Trajectory};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// A goal at a joint limit is read back one encoder count past it (179.9 deg is read as 179.912): from there the
/// arm still moves back inside (a move to park), and no goal sent is outside the limits.
#[test]
fn an_arm_resting_a_count_past_a_limit_moves_back_inside() {
    let sim = memory_bus("");
    let mut arm = ready(&sim);
    let c = config();
    let stop = AtomicBool::new(false);
    let max = c.kinematics().limits.max.0;
    for j in [0, 2, 3] {
        let mut edge = Joints::from_deg([0.0, -60.0, 60.0, 0.0]);
        edge.0[j] = max[j];
        arm.move_to(edge, &c.motion_limits(), 0.0, &stop).unwrap();
        settle(&sim);
        let past = arm.read_state().unwrap().joints.0[j] - max[j];
        assert!(past > 0.0, "joint {j} reads {past:e} rad from its limit, not past it: the case is not made");
        let park = Joints::from_deg(c.motion.park_deg);
        arm.move_to(park, &c.motion_limits(), 0.0, &stop).unwrap();
        settle(&sim);
        assert!(arm.read_state().unwrap().joints.max_abs_diff(&park) < 0.01);
    }
    assert!(sim.lock().violations().is_empty(), "{:?}", sim.lock().violations());
}

#[test]
fn configure_sets_the_servos_up_and_a_move_reaches_its_target() {
    let sim = memory_bus("");
    let mut arm = ready(&sim);
    {
        let bus = sim.lock();
        for id in 11..=14 {
            let s = bus.servo(id).unwrap();
            assert_eq!(s.get(&ct::RETURN_DELAY_TIME), 0);
            assert_eq!(s.get(&ct::OPERATING_MODE), 3);
        }
        let g = bus.servo(15).unwrap();
        assert_eq!(g.get(&ct::OPERATING_MODE), 5, "gripper in current-based position mode");
        assert_eq!(g.get(&ct::CURRENT_LIMIT), i64::from(ct::ma_to_current(300.0)));
        // The config's q2 limits are in servo 12's own limit registers.
        let s12 = bus.servo(12).unwrap();
        assert_eq!(s12.get(&ct::MIN_POSITION_LIMIT), i64::from(ct::rad_to_counts((-117.4f64).to_radians())));
        assert_eq!(s12.get(&ct::MAX_POSITION_LIMIT), i64::from(ct::rad_to_counts(89.9f64.to_radians())));
    }
    let c = config();
    let target = c.kinematics().ik(&Pose::new(200.0, 50.0, 30.0, 90.0), &Joints::default()).unwrap();
    let stop = AtomicBool::new(false);
    let report = arm.move_to(target, &c.motion_limits(), 0.0, &stop).unwrap();
    assert!(report.setpoints > 10);
    settle(&sim);
    let end = arm.read_state().unwrap().joints;
    assert!(end.max_abs_diff(&target) < 0.003, "{:?} vs {:?}", end.to_deg(), target.to_deg());
    let p = c.kinematics().fk(&end).position_mm;
    assert!((p - nalgebra::Vector3::new(200.0, 50.0, 30.0)).norm() < 1.0, "{p}");
    arm.gripper(false).unwrap();
    settle(&sim);
    let g = arm.read_state().unwrap().gripper_rad;
    assert!((g - 50f64.to_radians()).abs() < 0.01, "gripper at {} deg", g.to_degrees());
    assert!(sim.lock().violations().is_empty(), "{:?}", sim.lock().violations());
}

#[test]
fn a_refused_plan_sends_nothing() {
    let sim = memory_bus("");
    let mut arm = ready(&sim);
    let spec = arm.spec().clone();
    let logged = |sim: &MemoryBus| (11..=14).map(|id| sim.lock().goal_log(id).map_or(0, |l| l.len())).sum::<usize>();
    let before = logged(&sim);
    let here = arm.read_state().unwrap().joints;
    // Through q4's limit (the hand tilting back past 114.5 deg).
    let past = Joints::from_deg([0.0, 0.0, 0.0, 120.0]);
    let limits = config().motion_limits();
    let plan = Trajectory::joint(here, past, Profile::Quintic, &limits, 0.0).sample_at_rate(100.0);
    let e = arm.stream(&plan, &AtomicBool::new(false)).unwrap_err();
    assert!(matches!(e, ArmError::Refused { .. }), "{e}");
    assert!(
        e.to_string().contains("outside the joint limits: q4 =") && e.to_string().contains("> 114.5 deg max"),
        "{e}"
    );
    // Too fast: 6 rad/s planned where the hard limit is 275 deg/s (4.8 rad/s).
    let far = Joints::from_deg([90.0, 0.0, 0.0, 0.0]);
    let fast = sorter::trajectory::MotionLimits { velocity_rad_s: [6.0; 4], acceleration_rad_s2: [200.0; 4] };
    let plan = Trajectory::joint(here, far, Profile::Quintic, &fast, 0.0).sample_at_rate(100.0);
    let e = check_setpoints(&spec, &here, &plan, 100.0).unwrap_err();
    assert!(e.to_string().contains("deg/s > 275.0 deg/s limit"), "{e}");
    assert!(arm.stream(&plan, &AtomicBool::new(false)).is_err());
    // Into the table: the hand pointing down from a low shoulder.
    let low = Joints::from_deg([0.0, 80.0, 30.0, 60.0]);
    let plan = Trajectory::joint(here, low, Profile::Quintic, &limits, 0.0).sample_at_rate(100.0);
    let e = arm.stream(&plan, &AtomicBool::new(false)).unwrap_err();
    assert!(e.to_string().contains("below the table"), "{e}");
    assert_eq!(logged(&sim), before, "a refused move wrote goals");
}

#[test]
fn a_silent_servo_is_named_at_connect() {
    let sim = memory_bus("silent=13");
    let e = connect(&sim).err().unwrap();
    let msg = e.to_string();
    assert!(matches!(e, ArmError::Silent { ref missing, .. } if missing == &[13]), "{msg}");
    assert!(msg.contains("servo(s) 13") && msg.contains("found 11, 12, 14, 15"), "{msg}");
}

/// The 3 s move of the stream tests: from `here` to (40, 20, 10, 30) deg at 100 Hz.
fn three_second_plan(here: Joints) -> Vec<sorter::trajectory::Setpoint> {
    let target = Joints::from_deg([40.0, 20.0, 10.0, 30.0]);
    Trajectory::joint(here, target, Profile::Quintic, &config().motion_limits(), 3.0).sample_at_rate(100.0)
}

/// Streams the 3 s move while `interfere` acts on the simulator `after_s` of bus time into it (given the stop
/// flag, as Ctrl-C sets it): the error that ended the stream, the bus, and how long (s of bus time) after the
/// interference the stream ended.
fn stream_with(
    after_s: f64,
    interfere: impl FnOnce(&mut SimBus, &AtomicBool) + Send + 'static,
) -> (ArmError, MemoryBus, f64) {
    let sim = memory_bus("");
    let mut arm = ready(&sim);
    let here = arm.read_state().unwrap().joints;
    let plan = three_second_plan(here);
    let stop = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&stop);
    let at_s = sim.now_s() + after_s;
    sim.at(at_s, move |bus| interfere(bus, &flag));
    let err = arm.stream(&plan, &stop).unwrap_err();
    let ended_after_s = sim.now_s() - at_s;
    (err, sim, ended_after_s)
}

#[test]
fn an_alert_stops_the_move_with_the_decoded_hardware_error() {
    let (e, _sim, _) = stream_with(0.2, |bus, _| bus.servo_mut(12).unwrap().inject_hardware_error(0x04));
    assert!(matches!(e, ArmError::Hardware { id: 12, .. }), "{e}");
    assert!(e.to_string().contains("overheating"), "{e}");
}

#[test]
fn a_lost_reply_stops_the_move_naming_the_servo() {
    let (e, _sim, ended_after_s) = stream_with(0.2, |bus, _| bus.faults_mut().silent.push(14));
    assert!(matches!(e, ArmError::Bus(BusError::NoStatus { ref ids, .. }) if ids == &[14]), "{e}");
    assert!(e.to_string().contains("servo 14"), "{e}");
    // Soon, not at the move's end 2.8 s later: after the state read is asked again for the watchdog window (0.1 s),
    // then the barrier that waits out servo 14's late status (up to a window), and the attempt to turn its watchdog
    // off again (another window): about 0.3 s of reply timeouts on the bus clock.
    assert!(ended_after_s < 0.35, "stopped {ended_after_s:.3} s after servo 14 fell silent");
}

#[test]
fn ctrl_c_stops_streaming_and_holds_position() {
    let (e, sim, _) = stream_with(1.5, |_, stop| stop.store(true, Ordering::Relaxed));
    assert!(matches!(e, ArmError::Interrupted), "{e}");
    settle(&sim);
    let bus = sim.lock();
    for id in 11..=14 {
        let s = bus.servo(id).unwrap();
        // Stopped mid-move, holding: the goal is where it is, not the move's end.
        assert!((f64::from(s.goal()) - s.position()).abs() < 30.0, "servo {id}: goal {} at {}", s.goal(), s.position());
        assert!(!s.moving(), "servo {id} still moving");
    }
    // Half way through the 0 -> 40 deg move.
    let q1 = ct::counts_to_rad(bus.servo(11).unwrap().goal()).to_degrees();
    assert!(q1 > 10.0 && q1 < 30.0, "q1 held at {q1} deg");
}

#[test]
fn a_blocked_joint_stops_on_the_following_error() {
    let (e, _sim, _) = stream_with(0.2, |bus, _| {
        let s = bus.servo_mut(11).unwrap();
        let here = s.position().round() as i32;
        s.set_obstacle(Some(here + 5));
    });
    assert!(matches!(e, ArmError::Following { id: 11, .. }), "{e}");
    assert!(e.to_string().contains("lags its goal"), "{e}");
}

#[test]
fn eeprom_changes_with_torque_on_are_refused_not_forced() {
    let sim = memory_bus("");
    let mut arm = connect(&sim).unwrap();
    arm.torque(true).unwrap();
    let e = arm.configure().unwrap_err();
    assert!(matches!(e, ArmError::TorqueOn { .. }), "{e}");
    assert!(e.to_string().contains("would drop the arm"), "{e}");
    assert!(sim.lock().servo(11).unwrap().torque(), "torque was turned off");
}

#[test]
fn a_thirty_second_stream_survives_one_percent_corruption_both_ways() {
    let sim = memory_bus("corrupt=0.01,seed=11");
    // The config's own reply margin: retries must be quick enough that the Bus Watchdog (100 ms) keeps hearing
    // valid instructions while a third of the packets arrive corrupted.
    let mut arm = connect(&sim).unwrap();
    // At 1% per byte a 94-byte cycle fails more often than not: allow retries enough for the odd bad run.
    arm.client_mut().config_mut().read_retries = 12;
    arm.configure().unwrap();
    arm.torque(true).unwrap();
    let c = config();
    let stop = AtomicBool::new(false);
    let a = Joints::from_deg([-40.0, 10.0, 20.0, 40.0]);
    let b = Joints::from_deg([40.0, 30.0, -10.0, 60.0]);
    let mut total = 0.0;
    let mut retries = 0;
    for target in [a, b, a] {
        let r = arm.move_to(target, &c.motion_limits(), 10.0, &stop).unwrap();
        total += r.duration_s;
        retries += r.retries;
    }
    assert!(total >= 30.0, "{total}");
    assert!(retries > 100, "only {retries} retries: were faults injected?");
    assert!(sim.lock().fault_stats().corrupted > 1000);
    assert!(sim.lock().violations().is_empty(), "{:?}", sim.lock().violations());
}

#[test]
fn a_refused_setpoint_that_is_not_a_number_never_reaches_the_wire() {
    let spec = ArmSpec::from_config(&config());
    let here = Joints::default();
    let bad = sorter::trajectory::Setpoint { t_s: 0.0, joints: Joints([f64::NAN, 0.0, 0.0, 0.0]), velocity: here };
    let e = check_setpoints(&spec, &here, &[bad], 100.0).unwrap_err();
    assert!(e.to_string().contains("q1 is not a number"), "{e}");
}

#[test]
fn the_bench_changes_no_goal_not_even_a_closed_grip() {
    let sim = memory_bus("");
    let mut arm = ready(&sim);
    arm.gripper(false).unwrap();
    let goals = |sim: &MemoryBus| (11..=15).map(|id| sim.lock().servo(id).unwrap().goal()).collect::<Vec<_>>();
    let before = goals(&sim);
    let r = arm.bench(200, &AtomicBool::new(false)).unwrap();
    assert_eq!(r.cycles, 200);
    assert_eq!(goals(&sim), before);
}

#[test]
fn a_fired_bus_watchdog_is_named_not_mistaken_for_a_blocked_joint() {
    let (e, _sim, _) = stream_with(0.3, |bus, _| {
        bus.servo_mut(11).unwrap().put(&ct::BUS_WATCHDOG, i64::from(ct::BUS_WATCHDOG_ERROR));
    });
    assert!(matches!(e, ArmError::WatchdogFired { id: 11, .. }), "{e}");
    assert!(e.to_string().contains("Bus Watchdog fired"), "{e}");
}

/// The shipped config's simulated arm behind a real pseudo-terminal, and the arm on it, configured, torque on,
/// with a reply margin for a loaded machine (tests run side by side on two cores).
fn pty_arm() -> (SimHandle, Arm<serialport::TTYPort>) {
    let sim = sorter::sim::arm_bus(&config()).spawn().unwrap();
    let spec = ArmSpec { reply_margin: Duration::from_millis(20), ..ArmSpec::from_config(&config()) };
    let mut arm = Arm::connect(sim.open(spec.baud).unwrap(), spec).unwrap();
    arm.configure().unwrap();
    arm.torque(true).unwrap();
    (sim, arm)
}

/// The real serial stack in real time: a streamed move reaches its target with no safety violation.
#[test]
fn pty_realtime_a_streamed_move_reaches_its_target() {
    let (sim, mut arm) = pty_arm();
    let here = arm.read_state().unwrap().joints;
    let plan = three_second_plan(here);
    let target = plan.last().unwrap().joints;
    let report = arm.stream(&plan, &AtomicBool::new(false)).unwrap();
    assert_eq!(report.setpoints, plan.len());
    common::wait_for("the joints to stop", Duration::from_secs(10), || {
        let bus = sim.lock();
        (11..=14).all(|id| !bus.servo(id).unwrap().moving())
    });
    let end = arm.read_state().unwrap().joints;
    assert!(end.max_abs_diff(&target) < 0.003, "{:?} vs {:?}", end.to_deg(), target.to_deg());
    assert!(sim.lock().violations().is_empty(), "{:?}", sim.lock().violations());
}

/// The real serial stack in real time: a servo that falls silent mid-stream stops the move, named.
#[test]
fn pty_realtime_a_lost_reply_stops_the_move_naming_the_servo() {
    let (sim, mut arm) = pty_arm();
    let here = arm.read_state().unwrap().joints;
    let plan = three_second_plan(here);
    let err = std::thread::scope(|s| {
        let streaming = s.spawn(|| arm.stream(&plan, &AtomicBool::new(false)));
        common::wait_for("the stream to start", Duration::from_secs(10), || {
            sim.lock().goal_log(11).is_some_and(|log| log.len() > 5)
        });
        sim.lock().faults_mut().silent.push(14);
        streaming.join().unwrap().unwrap_err()
    });
    assert!(matches!(err, ArmError::Bus(BusError::NoStatus { ref ids, .. }) if ids == &[14]), "{err}");
    // Stopped well before the move's end: the servos were not sent the whole plan.
    let sent = sim.lock().goal_log(11).unwrap().len();
    assert!(sent < plan.len(), "{sent} of {} goals sent", plan.len());
}

/// The simulator's stall is not the controller's silence. With the simulator's server kept off the bus for 300 ms
/// (the bus locked, as by a thread that gets no core) while a goal goes out every 20 ms, no Bus Watchdog fires; with
/// nothing sent for as long, it does.
#[test]
fn pty_realtime_a_stalled_simulator_fires_no_watchdog_over_goals_sent_in_time() {
    let sim = SimBus::default().spawn().unwrap();
    let mut client = Client::new(sim.open(1_000_000).unwrap(), ClientConfig::default());
    client.write_register(11, &ct::TORQUE_ENABLE, 1).unwrap();
    client.write_register(11, &ct::BUS_WATCHDOG, 5).unwrap(); // 100 ms
    let goal = client.read_register(11, &ct::PRESENT_POSITION).unwrap() as i32;
    let send_goals = |client: &mut Client<serialport::TTYPort>, n: usize| {
        for _ in 0..n {
            client.sync_write_i32(ct::GOAL_POSITION.address, &[(11, goal)]).unwrap();
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    {
        let _stalled = sim.lock();
        send_goals(&mut client, 15);
    }
    send_goals(&mut client, 3);
    assert_eq!(client.read_register(11, &ct::BUS_WATCHDOG).unwrap(), 5);
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(client.read_register(11, &ct::BUS_WATCHDOG).unwrap(), i64::from(ct::BUS_WATCHDOG_ERROR));
}

/// Moves planned one after another as the cell plans a pick (each from where the last plan ended, not from a fresh
/// reading) at full speed through a noisy bus (1% of the bytes dropped, 1% corrupted): a sync write of goals gets no
/// status, so lost goals leave a servo behind; each stream ends only once the arm is where its plan ended, so the
/// next plan's first setpoint is where the arm is and nothing is refused.
#[test]
fn moves_planned_end_to_end_start_where_the_arm_is_through_a_noisy_bus() {
    let sim = memory_bus("drop=0.01,corrupt=0.01,seed=5");
    let mut arm = ready(&sim);
    let c = config();
    let stop = AtomicBool::new(false);
    let targets = [[-60.0, 20.0, 10.0, 50.0], [60.0, -20.0, 30.0, 60.0], [-30.0, 30.0, -20.0, 70.0]];
    let mut planned_end = arm.read_state().unwrap().joints;
    for round in 0..3 {
        for (k, t) in targets.iter().enumerate() {
            let target = Joints::from_deg(*t);
            let plan =
                Trajectory::joint(planned_end, target, Profile::Quintic, &c.motion_limits(), 0.0).sample_at_rate(100.0);
            let report = arm.stream(&plan, &stop).unwrap_or_else(|e| panic!("move {k} of round {round}: {e}"));
            assert!(report.setpoints >= plan.len());
            let here = arm.read_state().unwrap().joints;
            let off_deg = here.max_abs_diff(&target).to_degrees();
            assert!(off_deg <= 0.5, "move {k} of round {round} ended {off_deg:.2} deg from its plan's end: {report:?}");
            planned_end = target;
        }
    }
    let faults = sim.lock().fault_stats();
    assert!(faults.dropped > 100 && faults.corrupted > 100, "{faults:?}");
    assert!(sim.lock().violations().is_empty(), "{:?}", sim.lock().violations());
}
