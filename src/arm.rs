//! The OpenManipulator-X on a Dynamixel bus: connect, configure, torque, joint state, streaming setpoints at a
//! fixed control rate with safety checks, and the gripper.
//!
//! Every setpoint is checked before it reaches the wire (joint limits, the table, speed); a move whose plan breaks
//! any check sends nothing. While streaming, the servos' Bus Watchdog is on (they stop by themselves if this
//! process dies), the following error is watched, and an Alert bit is decoded from Hardware Error Status.
//!
//! A lost or corrupted reply is asked for again, in every exchange (connect, configure, stream, gripper), for as
//! long as the Bus Watchdog window: meanwhile no new goal is sent, so the servos keep their last one, and the
//! stream's schedule slides rather than jumping ahead. Only a servo unheard for longer than the window (by then a
//! deaf one has stopped by itself) stops the arm, naming the servo, and saying so when the replies came
//! corrupted (a noisy link, not a missing servo).

use crate::config::Config;
use crate::dynamixel::control_table::{self as ct, Area, HardwareErrors, Register};
use crate::dynamixel::{Client, ClientConfig, Error as BusError, Transport};
use crate::kinematics::{Joints, Kinematics, Refusal};
use crate::priority::{self, Raised, Standing};
use crate::trajectory::{Profile, Setpoint, Trajectory};
use std::fmt;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Model number of the XM430-W350.
pub const XM430_W350: u16 = 1020;

/// A joint within this (rad) of its goal is there, and a move to it sends nothing: under one encoder count
/// (0.0015 rad).
pub const AT_GOAL_RAD: f64 = 1e-3;

/// Oldest firmware with the Bus Watchdog (e-manual).
pub const MIN_FIRMWARE: u8 = 38;

/// What the arm layer needs of the config, in radians and servo terms.
#[derive(Clone, Debug, PartialEq)]
pub struct ArmSpec {
    pub joint_ids: [u8; 4],
    pub gripper_id: u8,
    pub baud: u32,
    pub kinematics: Kinematics,
    /// Hard per-joint speed limit (rad/s): no streamed step may imply more.
    pub max_speed_rad_s: [f64; 4],
    pub gripper_open_rad: f64,
    pub gripper_closed_rad: f64,
    pub gripper_current_limit_ma: f64,
    /// Largest tolerated difference between the last goal and the present position while streaming.
    pub max_following_error_rad: f64,
    /// Bus Watchdog window while streaming.
    pub watchdog: Duration,
    /// Slack added to every computed reply timeout.
    pub reply_margin: Duration,
    /// Retries of a read whose reply was lost or corrupted.
    pub read_retries: u32,
    pub control_rate_hz: f64,
    /// Stream at a real-time priority where the system permits (`servos.realtime`).
    pub realtime: bool,
}

impl ArmSpec {
    /// The arm as the config describes it.
    pub fn from_config(c: &Config) -> Self {
        ArmSpec {
            joint_ids: c.servos.joint_ids,
            gripper_id: c.servos.gripper_id,
            baud: c.servos.baud,
            kinematics: c.kinematics(),
            max_speed_rad_s: c.hard_limits().velocity_rad_s,
            gripper_open_rad: c.gripper.open_deg.to_radians(),
            gripper_closed_rad: c.gripper.closed_deg.to_radians(),
            gripper_current_limit_ma: c.gripper.current_limit_ma,
            max_following_error_rad: c.motion.max_following_error_deg.to_radians(),
            watchdog: Duration::from_millis(c.servos.watchdog_ms),
            reply_margin: Duration::from_secs_f64(c.servos.reply_margin_ms / 1e3),
            read_retries: c.servos.read_retries,
            control_rate_hz: c.motion.control_rate_hz,
            realtime: c.servos.realtime,
        }
    }

    /// Whether a closed gripper holds something: it stopped (`settled`) at `closed_deg`, at least `margin_deg` short
    /// of fully closed, and pushes with at least `HOLDING_CURRENT` of its current limit (current-based position mode
    /// squeezes with up to the limit; closed on nothing it ends near closed and pushes on nothing).
    pub fn holds(&self, closed_deg: f64, settled: bool, current_ma: f64, margin_deg: f64) -> bool {
        settled
            && closed_deg < self.gripper_closed_rad.to_degrees() - margin_deg
            && current_ma.abs() >= HOLDING_CURRENT * self.gripper_current_limit_ma
    }

    /// All five ids, joints then gripper.
    pub fn ids(&self) -> [u8; 5] {
        let j = self.joint_ids;
        [j[0], j[1], j[2], j[3], self.gripper_id]
    }
}

/// While the gripper moves, its position is read this often: 30 reads in the cell's `cell.gripper_s` (0.6 s), each a
/// millisecond or two of a 1 Mbps bus.
pub const GRIPPER_POLL: Duration = Duration::from_millis(20);
/// Two reads of the gripper less than this apart (deg) are "still": over three encoder counts, so a count of
/// noise is not motion, and far less than a closing gripper moves in `GRIPPER_POLL`.
pub const GRIPPER_SETTLED_DEG: f64 = 0.3;
/// The gripper has stopped (closed on an object or on itself, or open) after this many still reads in a row
/// (60 ms), not when it merely slows at the end of its profile.
pub const GRIPPER_SETTLED_READS: u32 = 3;

/// Closed on an object, the gripper pushes with at least this share of `gripper.current_limit_ma` (current-based
/// position mode squeezes with up to the limit); closing on nothing it needs much less once the fingers stop.
pub const HOLDING_CURRENT: f64 = 0.3;

/// While the joints settle, their state is read this often: a 1 Mbps bus reads all five in about a millisecond.
const SETTLE_POLL: Duration = Duration::from_millis(10);

/// Why a setpoint was refused before it reached the wire.
#[derive(Clone, Debug, PartialEq)]
pub enum Unsafe {
    /// Outside the joint limits (or not a number), or part of the arm below the table.
    Pose(Refusal),
    /// A step faster than the joint's speed limit.
    TooFast { joint: usize, rad_s: f64, limit_rad_s: f64 },
}

impl fmt::Display for Unsafe {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Unsafe::Pose(r @ Refusal::Limit(_)) => write!(f, "outside the joint limits: {r}"),
            Unsafe::Pose(r) => write!(f, "unsafe: {r}"),
            Unsafe::TooFast { joint, rad_s, limit_rad_s } => write!(
                f,
                "q{} would turn at {:.1} deg/s > {:.1} deg/s limit",
                joint + 1,
                rad_s.to_degrees(),
                limit_rad_s.to_degrees()
            ),
        }
    }
}

/// What stopped the arm, or kept it from starting.
#[derive(Debug)]
pub enum ArmError {
    /// The bus failed (the message names the servo, e.g. a lost reply).
    Bus(BusError),
    /// Servos that did not answer a ping, with a hint.
    Silent { missing: Vec<u8>, found: Vec<u8>, baud: u32 },
    /// A servo that is not an XM430-W350 or whose firmware lacks the Bus Watchdog.
    WrongServo { id: u8, model: u16, firmware: u8 },
    /// A servo raised its Alert bit; its Hardware Error Status decoded.
    Hardware { id: u8, errors: HardwareErrors },
    /// A setpoint refused before the wire; nothing of the move was sent.
    Refused { index: usize, joints: Joints, reason: Unsafe },
    /// A joint lagged too far behind its goal; the arm was told to hold.
    Following { id: u8, joint: usize, goal_rad: f64, present_rad: f64, limit_rad: f64 },
    /// Stopped on request (Ctrl-C); the arm holds where it was.
    Interrupted,
    /// A servo's Bus Watchdog fired: no valid instruction reached it for its window, so it stopped.
    WatchdogFired { id: u8, window: Duration },
    /// An EEPROM value needs changing but torque is on (turning it off would drop the arm).
    TorqueOn { id: u8, register: &'static str, now: i64, wanted: i64 },
}

impl fmt::Display for ArmError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ArmError::Bus(e) => write!(f, "{e}"),
            ArmError::Silent { missing, found, baud } => {
                let list = |v: &[u8]| v.iter().map(u8::to_string).collect::<Vec<_>>().join(", ");
                write!(f, "no answer from servo(s) {} at {baud} baud", list(missing))?;
                if found.is_empty() {
                    write!(
                        f,
                        "; nothing answered: check the power and the cable, the baud rate (the factory rate is 57600: \
                         `sorter bus scan --baud 57600`), and on a U2D2 the FTDI latency timer"
                    )
                } else {
                    write!(
                        f,
                        " (found {}): check the ids in the config against `sorter bus scan`, and that a servo was not \
                         left at another baud rate",
                        list(found)
                    )
                }
            }
            ArmError::WrongServo { id, model, firmware } => write!(
                f,
                "servo {id} is model {model} firmware {firmware}; expected an XM430-W350 (model {XM430_W350}) with \
                 firmware >= {MIN_FIRMWARE}"
            ),
            ArmError::Hardware { id, errors } => {
                write!(f, "servo {id} shut down with a hardware error: {errors}; power-cycle or reboot it")
            }
            ArmError::Refused { index, joints, reason } => {
                let q = joints.to_deg();
                write!(
                    f,
                    "move refused before sending anything: setpoint {index} ({:.1}, {:.1}, {:.1}, {:.1}) deg is {reason}",
                    q[0], q[1], q[2], q[3]
                )
            }
            ArmError::Following { id, joint, goal_rad, present_rad, limit_rad } => write!(
                f,
                "servo {id} (q{}) lags its goal by {:.1} deg > {:.1} deg (goal {:.1}, present {:.1}): blocked or overloaded; \
                 holding",
                joint + 1,
                (goal_rad - present_rad).abs().to_degrees(),
                limit_rad.to_degrees(),
                goal_rad.to_degrees(),
                present_rad.to_degrees()
            ),
            ArmError::Interrupted => write!(f, "interrupted: streaming stopped, the arm holds its position"),
            ArmError::WatchdogFired { id, window } => write!(
                f,
                "servo {id} stopped: its Bus Watchdog fired ({} ms without a valid instruction); the bus is losing \
                 too many packets or this process stalled",
                window.as_millis()
            ),
            ArmError::TorqueOn { id, register, now, wanted } => write!(
                f,
                "servo {id} needs {register} = {wanted} (now {now}), which it accepts only with torque off, and its \
                 torque is on: turning it off would drop the arm. Support the arm, power-cycle the servos (they start \
                 with torque off) and run again"
            ),
        }
    }
}

impl std::error::Error for ArmError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            // The bus error is already in this one's message: the chain goes on from its cause.
            ArmError::Bus(e) => std::error::Error::source(e),
            _ => None,
        }
    }
}

impl From<BusError> for ArmError {
    fn from(e: BusError) -> Self {
        ArmError::Bus(e)
    }
}

/// Checks a planned move before anything is sent: every setpoint within the joint limits and above the table,
/// and no step from `start` through the setpoints faster than the speed limits at `rate_hz`.
pub fn check_setpoints(spec: &ArmSpec, start: &Joints, setpoints: &[Setpoint], rate_hz: f64) -> Result<(), ArmError> {
    let kin = &spec.kinematics;
    let dt = 1.0 / rate_hz;
    let mut prev = *start;
    for (index, sp) in setpoints.iter().enumerate() {
        let q = sp.joints;
        let refuse = |reason| ArmError::Refused { index, joints: q, reason };
        if let Some(r) = kin.refusal(&q) {
            return Err(refuse(Unsafe::Pose(r)));
        }
        for j in 0..4 {
            let rad_s = (q.0[j] - prev.0[j]).abs() / dt;
            // The first step starts from a measured position: one encoder count of slack there.
            let slack = if index == 0 { ct::counts_to_rad(ct::CENTER_COUNTS + 1) / dt } else { 0.0 };
            if rad_s.is_nan() || rad_s > spec.max_speed_rad_s[j] + slack {
                return Err(refuse(Unsafe::TooFast { joint: j, rad_s, limit_rad_s: spec.max_speed_rad_s[j] }));
            }
        }
        prev = q;
    }
    Ok(())
}

/// Joint state from one sync read.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmState {
    pub joints: Joints,
    /// rad/s
    pub velocity: Joints,
    pub current_ma: [f64; 4],
    pub gripper_rad: f64,
    pub gripper_current_ma: f64,
}

/// What a streamed move did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StreamReport {
    pub setpoints: usize,
    pub duration_s: f64,
    /// Largest |goal - present| seen (rad).
    pub max_following_error_rad: f64,
    /// Largest lateness of a control cycle behind its schedule.
    pub max_late: Duration,
    /// Read retries the bus needed.
    pub retries: u64,
}

/// Control-cycle timing of `bench`.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchReport {
    pub cycles: usize,
    pub hz: f64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    /// The bytes on the wire per cycle at the port's baud, as time: the fastest any controller could cycle.
    pub wire_us: f64,
}

/// The goal of control cycle k at t s after the start of a stream, given the last goal sent (None ends it).
type GoalSource<'a> = dyn FnMut(usize, f64, &Joints) -> Result<Option<Joints>, ArmError> + 'a;

/// Present-state block read in one sync read: Present Current (126, 2), Velocity (128, 4), Position (132, 4).
const STATE_ADDR: u16 = 126;
const STATE_LEN: u16 = 10;

/// Each cycle's goals go out in this many sync writes back to back. A sync write gets no status, and one of 34
/// bytes is lost on a line that garbles 2% of its bytes half the time; a goal lost puts the servo a step behind, and
/// while the plan moves at the speed limit (the servo's own Velocity Limit) it never makes the step up. Three copies
/// lose a cycle's goal one time in eight there, for 1 ms of wire time at 1 Mbps.
const GOAL_COPIES: usize = 3;

/// A stream ends once every joint is within this of its last goal (half a degree, about six encoder counts, a
/// fraction of one cycle's step at the speed limit): the next move, planned from that goal, starts where the arm is.
const ARRIVED_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;

/// The longest a stream waits for the arm to arrive at its last goal, sending it again each cycle.
const ARRIVE_WITHIN: Duration = Duration::from_millis(500);

/// The arm on a bus.
///
/// ```
/// use sorter::arm::{self, Arm, ArmSpec};
/// use sorter::config::Config;
/// use sorter::dynamixel::control_table as ct;
/// use sorter::kinematics::{Joints, Pose};
/// use std::path::Path;
/// use std::sync::atomic::AtomicBool;
///
/// let config = Config::load(Path::new("config/sorter.toml"))?;
/// // The config's arm simulated on a pseudo-terminal: `sorter bus sim` serves the same.
/// let sim = sorter::sim::arm_bus(&config).spawn()?;
/// let spec = ArmSpec::from_config(&config);
/// let mut arm = Arm::connect(arm::open_port(sim.path(), spec.baud)?, spec)?; // pings, checks model and firmware
/// arm.configure()?; // return delay 0, modes, limits in the servos' own registers
///
/// let target = config.kinematics().ik(&Pose::new(250.0, 50.0, 150.0, 45.0), &Joints::default())?;
/// let stop = AtomicBool::new(false); // `sorter move` sets it on Ctrl-C
/// let report = arm.move_to(target, &config.motion_limits(), 0.0, &stop)?;
/// assert!(report.setpoints > 10);
///
/// // The simulator saw the last goal at the target and no setpoint outside the limits.
/// let bus = sim.lock();
/// for (j, id) in config.servos.joint_ids.into_iter().enumerate() {
///     assert_eq!(bus.servo(id).unwrap().goal(), ct::rad_to_counts(target.0[j]));
/// }
/// assert!(bus.violations().is_empty());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct Arm<T: Transport> {
    client: Client<T>,
    spec: ArmSpec,
    /// When the gripper was last told to open (on the client's clock).
    opened_at: Option<Instant>,
    /// Told of every control cycle, if set ([`Arm::on_cycle`]).
    cycle_hook: Option<CycleHook>,
    timing: CycleTiming,
    /// Where the streaming thread stood while it last streamed (None before the first stream).
    standing: Option<Standing>,
}

/// Told of each control cycle: the goal sent (None while the gripper is polled), the state read back, and for a
/// streamed cycle how late it started against its schedule. It runs inside the control loop, so it must return at
/// once (hand the data on, never wait).
pub type CycleHook = Box<dyn FnMut(Option<&Joints>, &ArmState, Option<Duration>) + Send>;

/// How late the streaming cycles started against their schedule: a histogram in 0.1 ms steps up to 100 ms (later
/// ones in the last bin), so any number of cycles costs the same memory; and the count of cycles later than an
/// alarm (a quarter of the Bus Watchdog window: a cycle that late has spent a quarter of the time before the servos
/// stop).
#[derive(Clone, Debug)]
pub struct CycleTiming {
    bins: Vec<u64>,
    max: Duration,
    alarm: Duration,
    over_alarm: u64,
}

/// The histogram's step and its number of bins.
const TIMING_STEP: Duration = Duration::from_micros(100);
const TIMING_BINS: usize = 1000;

impl CycleTiming {
    /// No cycles yet; those later than `alarm` counted apart.
    pub fn new(alarm: Duration) -> Self {
        CycleTiming { bins: vec![0; TIMING_BINS], max: Duration::ZERO, alarm, over_alarm: 0 }
    }

    /// Counts a cycle that started `late`.
    pub fn add(&mut self, late: Duration) {
        let k = ((late.as_nanos() / TIMING_STEP.as_nanos()) as usize).min(TIMING_BINS - 1);
        self.bins[k] += 1;
        self.max = self.max.max(late);
        self.over_alarm += u64::from(late > self.alarm);
    }

    /// The alarm: lateness counted apart.
    pub fn alarm(&self) -> Duration {
        self.alarm
    }

    /// Cycles that started later than the alarm.
    pub fn over_alarm(&self) -> u64 {
        self.over_alarm
    }

    /// Cycles timed.
    pub fn cycles(&self) -> u64 {
        self.bins.iter().sum()
    }

    /// The lateness (ms) that `share` (0..=1) of the cycles stayed within, to the histogram's 0.1 ms step.
    pub fn quantile_ms(&self, share: f64) -> f64 {
        let want = (share * self.cycles() as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (k, n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= want {
                return (k + 1) as f64 * TIMING_STEP.as_secs_f64() * 1e3;
            }
        }
        0.0
    }

    /// The latest a cycle started (ms).
    pub fn max_ms(&self) -> f64 {
        self.max.as_secs_f64() * 1e3
    }
}

impl<T: Transport> Arm<T> {
    /// Pings every servo and checks model and firmware; nothing is written.
    pub fn connect(port: T, spec: ArmSpec) -> Result<Self, ArmError> {
        // Every write the arm makes sets a register to a value, so repeating one after a lost status is safe. A
        // servo is given up once unheard for as long as it would itself wait before stopping.
        let config = ClientConfig {
            baud: spec.baud,
            margin: spec.reply_margin,
            retry_writes: true,
            read_retries: spec.read_retries,
            patience: spec.watchdog,
            ..ClientConfig::default()
        };
        let mut client = Client::new(port, config);
        let (mut found, mut missing, mut noise) = (Vec::new(), Vec::new(), None);
        for id in spec.ids() {
            match client.ping(id) {
                Ok(info) => {
                    if info.model != XM430_W350 || info.firmware < MIN_FIRMWARE {
                        return Err(ArmError::WrongServo { id, model: info.model, firmware: info.firmware });
                    }
                    if info.alert {
                        return Err(ArmError::Hardware { id, errors: client.hardware_errors(id)? });
                    }
                    found.push(id);
                }
                Err(BusError::NoStatus { .. }) => missing.push(id),
                // Replies came but garbled: the link, not the ids or the baud, is the suspect.
                Err(e @ BusError::Corrupt { .. }) => {
                    noise.get_or_insert(e);
                }
                Err(e) => return Err(e.into()),
            }
        }
        if let Some(e) = noise {
            return Err(e.into());
        }
        if !missing.is_empty() {
            return Err(ArmError::Silent { missing, found, baud: spec.baud });
        }
        let timing = CycleTiming::new(spec.watchdog / 4);
        Ok(Arm { client, spec, opened_at: None, cycle_hook: None, timing, standing: None })
    }

    /// Sets (or with None, removes) the hook told of every control cycle.
    pub fn on_cycle(&mut self, hook: Option<CycleHook>) {
        self.cycle_hook = hook;
    }

    /// How late the streaming cycles have started, over every stream since the arm was connected.
    pub fn cycle_timing(&self) -> &CycleTiming {
        &self.timing
    }

    /// Where the streaming thread stood while it last streamed: real-time where the system permits (see
    /// [`crate::priority`]); None before the first stream.
    pub fn standing(&self) -> Option<Standing> {
        self.standing
    }

    /// The spec the arm was connected with.
    pub fn spec(&self) -> &ArmSpec {
        &self.spec
    }

    /// The bus client, for diagnostics.
    pub fn client_mut(&mut self) -> &mut Client<T> {
        &mut self.client
    }

    /// Sets the servos up for streaming: return delay 0, joints in position mode with the config's limits in the
    /// servos' own limit registers and the speed limit as Velocity Limit, the gripper in current-based position
    /// mode with the current limit, profiles off (the stream is the profile), watchdog off until a stream starts.
    ///
    /// Only values that differ are written. EEPROM values are writable only with torque off, and turning torque
    /// off drops a real arm, so if one needs changing while torque is on this refuses and says what to do.
    pub fn configure(&mut self) -> Result<(), ArmError> {
        let spec = self.spec.clone();
        let kin = &spec.kinematics;
        let mut wanted: Vec<(u8, &'static Register, i64)> = Vec::new();
        for id in spec.ids() {
            wanted.push((id, &ct::BUS_WATCHDOG, 0));
            wanted.push((id, &ct::RETURN_DELAY_TIME, 0));
        }
        for (j, &id) in spec.joint_ids.iter().enumerate() {
            let v = ct::rad_s_to_velocity(spec.max_speed_rad_s[j]).clamp(1, 1023);
            wanted.extend([
                (id, &ct::OPERATING_MODE, 3),
                (id, &ct::MIN_POSITION_LIMIT, i64::from(ct::rad_to_counts(kin.limits.min.0[j]).max(0))),
                (id, &ct::MAX_POSITION_LIMIT, i64::from(ct::rad_to_counts(kin.limits.max.0[j]).min(4095))),
                (id, &ct::VELOCITY_LIMIT, i64::from(v)),
            ]);
        }
        let g = spec.gripper_id;
        let slack = 5f64.to_radians();
        let current = i64::from(ct::ma_to_current(spec.gripper_current_limit_ma));
        wanted.extend([
            (g, &ct::OPERATING_MODE, 5),
            (g, &ct::CURRENT_LIMIT, current),
            (g, &ct::MIN_POSITION_LIMIT, i64::from(ct::rad_to_counts(spec.gripper_open_rad - slack))),
            (g, &ct::MAX_POSITION_LIMIT, i64::from(ct::rad_to_counts(spec.gripper_closed_rad + slack))),
            (g, &ct::GOAL_CURRENT, current),
        ]);
        for id in spec.ids() {
            wanted.push((id, &ct::PROFILE_ACCELERATION, 0));
            wanted.push((id, &ct::PROFILE_VELOCITY, 0));
        }
        for (id, reg, value) in wanted {
            let now = self.client.read_register(id, reg)?;
            if now == value {
                continue;
            }
            if reg.area == Area::Eeprom && self.client.read_register(id, &ct::TORQUE_ENABLE)? == 1 {
                return Err(ArmError::TorqueOn { id, register: reg.name, now, wanted: value });
            }
            self.client.write_register(id, reg, value)?;
        }
        // Every servo now answers without delay: timeouts can be tighter.
        self.client.config_mut().return_delay = Duration::ZERO;
        Ok(())
    }

    /// Torque on or off for all five servos.
    pub fn torque(&mut self, on: bool) -> Result<(), ArmError> {
        let items = self.spec.ids().map(|id| (id, i64::from(on)));
        self.set_each(&ct::TORQUE_ENABLE, &items)
    }

    /// Sets `reg` on every servo of `items` to its value at once: a sync write (all hear the same packet, so none
    /// waits on another's retries with its Bus Watchdog running), read back with a sync read and sent again where
    /// it did not take; a servo that still has not taken it is written alone, so that its refusal is reported.
    fn set_each(&mut self, reg: &Register, items: &[(u8, i64)]) -> Result<(), ArmError> {
        const ROUNDS: usize = 3;
        let mut pending: Vec<(u8, i64)> = items.to_vec();
        for _ in 0..ROUNDS {
            // Every servo of `items` hears each round (setting a register to its value again is harmless): one
            // already set and left out would hear nothing while the others are read back, and a Bus Watchdog just
            // switched on would fire.
            let data: Vec<(u8, [u8; 4])> = items.iter().map(|&(id, v)| (id, reg.encode(v).0)).collect();
            let data: Vec<(u8, &[u8])> = data.iter().map(|(id, b)| (*id, &b[..usize::from(reg.size)])).collect();
            self.client.sync_write(reg.address, u16::from(reg.size), &data)?;
            let ids: Vec<u8> = pending.iter().map(|p| p.0).collect();
            let now = match self.client.sync_read(reg.address, u16::from(reg.size), &ids) {
                Ok(now) => now,
                Err(e) => return Err(self.explain(e)),
            };
            let mut k = 0;
            pending.retain(|&(_, v)| {
                k += 1;
                reg.decode(&now[k - 1]) != v
            });
            if pending.is_empty() {
                return Ok(());
            }
        }
        for (id, v) in pending {
            self.client.write_register(id, reg, v)?;
        }
        Ok(())
    }

    /// Reads an error from the bus into an arm error, decoding a hardware error behind an Alert bit.
    fn explain(&mut self, e: BusError) -> ArmError {
        let id = match &e {
            BusError::Alert { id, .. } => Some(*id),
            BusError::Servo { id, alert: true, .. } => Some(*id),
            _ => None,
        };
        match id.map(|id| (id, self.client.hardware_errors(id))) {
            Some((id, Ok(errors))) => ArmError::Hardware { id, errors },
            _ => ArmError::Bus(e),
        }
    }

    /// Position, velocity and current of every servo, in one sync read.
    pub fn read_state(&mut self) -> Result<ArmState, ArmError> {
        let ids = self.spec.ids();
        let mut buf = [0u8; 5 * STATE_LEN as usize];
        if let Err(e) = self.client.sync_read_into(STATE_ADDR, STATE_LEN, &ids, &mut buf) {
            return Err(self.explain(e));
        }
        let field = |k: usize, at: usize, n: usize| {
            let b = &buf[k * STATE_LEN as usize + at..][..n];
            if n == 2 {
                i32::from(i16::from_le_bytes([b[0], b[1]]))
            } else {
                i32::from_le_bytes([b[0], b[1], b[2], b[3]])
            }
        };
        let position = |k| ct::counts_to_rad(field(k, 6, 4));
        let velocity = |k| ct::velocity_to_rad_s(field(k, 2, 4));
        let current = |k| ct::current_to_ma(field(k, 0, 2) as i16);
        Ok(ArmState {
            joints: Joints(std::array::from_fn(position)),
            velocity: Joints(std::array::from_fn(velocity)),
            current_ma: std::array::from_fn(current),
            gripper_rad: position(4),
            gripper_current_ma: current(4),
        })
    }

    fn write_goals(&mut self, q: &Joints) -> Result<(), ArmError> {
        let ids = self.spec.joint_ids;
        let items: [(u8, i32); 4] = std::array::from_fn(|j| (ids[j], ct::rad_to_counts(q.0[j])));
        self.client.sync_write_i32(ct::GOAL_POSITION.address, &items)?;
        Ok(())
    }

    fn set_watchdog(&mut self, window: Duration) -> Result<(), ArmError> {
        let units = (window.as_millis() / 20).clamp(0, 127) as i64;
        let items = self.spec.joint_ids.map(|id| (id, units));
        self.set_each(&ct::BUS_WATCHDOG, &items)
    }

    /// Holds the arm where it is now (goal := present), the goals read back: unlike a streamed goal, a lost one
    /// would not be made good by the next.
    pub fn hold(&mut self) -> Result<Joints, ArmError> {
        let q = self.read_state()?.joints;
        let ids = self.spec.joint_ids;
        let items: [(u8, i64); 4] = std::array::from_fn(|j| (ids[j], i64::from(ct::rad_to_counts(q.0[j]))));
        self.set_each(&ct::GOAL_POSITION, &items)?;
        Ok(q)
    }

    /// Streams `setpoints` at the control rate: checks all of them first (a refused plan sends nothing), then
    /// per cycle a sync write of the goals and a sync read of the state, watching the following error, with the
    /// Bus Watchdog on. `stop` (set by Ctrl-C) ends the stream and holds position.
    pub fn stream(&mut self, setpoints: &[Setpoint], stop: &AtomicBool) -> Result<StreamReport, ArmError> {
        self.stream_planned(setpoints, None, stop)
    }

    /// [`Arm::stream`], telling the gripper to open in the same control cycle as setpoint `open_at` is sent (the
    /// moment is kept: [`Arm::opened_at`]), without waiting for it.
    pub fn stream_opening(
        &mut self,
        setpoints: &[Setpoint],
        open_at: usize,
        stop: &AtomicBool,
    ) -> Result<StreamReport, ArmError> {
        self.stream_planned(setpoints, Some((open_at, self.spec.gripper_open_rad)), stop)
    }

    /// [`Arm::stream`], the gripper sent towards `rad` ([`Arm::gripper_to`]) in the same control cycle as setpoint
    /// `at` is sent, without waiting for it.
    pub fn stream_gripping(
        &mut self,
        setpoints: &[Setpoint],
        at: usize,
        rad: f64,
        stop: &AtomicBool,
    ) -> Result<StreamReport, ArmError> {
        self.stream_planned(setpoints, Some((at, rad)), stop)
    }

    /// Checks `setpoints` from where the arm is, then streams them, the gripper sent to an angle (rad) with the
    /// setpoint of that index, if given.
    fn stream_planned(
        &mut self,
        setpoints: &[Setpoint],
        grip_at: Option<(usize, f64)>,
        stop: &AtomicBool,
    ) -> Result<StreamReport, ArmError> {
        let rate = self.spec.control_rate_hz;
        let start_state = self.read_state()?;
        check_setpoints(&self.spec, &start_state.joints, setpoints, rate)?;
        self.streaming(&mut |k, _, _| Ok(setpoints.get(k).map(|s| s.joints)), grip_at, stop)
    }

    /// When the gripper was last told to open, if it was.
    pub fn opened_at(&self) -> Option<Instant> {
        self.opened_at
    }

    /// Streams goals computed cycle by cycle (velocity-level control): `next(k, t_s, last_goal)` gives the goal of
    /// cycle `k` at `t_s` after the start, or None to end. Each goal is checked against the joint limits, the table
    /// and the speed limits from the previous one before it is sent; a refused one holds the arm and ends the stream.
    pub fn follow(
        &mut self,
        next: &mut dyn FnMut(usize, f64, &Joints) -> Option<Joints>,
        stop: &AtomicBool,
    ) -> Result<StreamReport, ArmError> {
        let rate = self.spec.control_rate_hz;
        let spec = self.spec.clone();
        let mut checked = |k: usize, t: f64, last: &Joints| -> Result<Option<Joints>, ArmError> {
            let Some(q) = next(k, t, last) else { return Ok(None) };
            let sp = Setpoint { t_s: t, joints: q, velocity: Joints::default() };
            check_setpoints(&spec, last, &[sp], rate).map_err(|e| match e {
                ArmError::Refused { joints, reason, .. } => ArmError::Refused { index: k, joints, reason },
                other => other,
            })?;
            Ok(Some(q))
        };
        let result = self.streaming(&mut checked, None, stop);
        if matches!(result, Err(ArmError::Refused { .. })) {
            self.hold()?;
        }
        result
    }

    /// The streaming loop of `stream` and `follow`, with the Bus Watchdog on for its duration; the gripper told to
    /// sent to an angle with the goal of an index, if given.
    fn streaming(
        &mut self,
        next: &mut GoalSource<'_>,
        grip_at: Option<(usize, f64)>,
        stop: &AtomicBool,
    ) -> Result<StreamReport, ArmError> {
        let retries_before = self.client.stats().retries;
        // Above ordinary work for the stream's duration: a busy machine must not starve the servos' watchdog. Not on
        // a simulated line, whose waits never sleep: a real-time thread there would hold its core throughout.
        let raise = self.spec.realtime && self.client.transport().real_time();
        let raised = raise.then(|| Raised::new(priority::CONTROL_FIFO));
        self.standing = raised.as_ref().map(Raised::standing).or(self.standing);
        let result = self.set_watchdog(self.spec.watchdog).and_then(|()| self.stream_checked(next, grip_at, stop));
        // Whatever happened (even a watchdog only partly set), leave it off so the idle arm keeps taking goals.
        let off = self.set_watchdog(Duration::ZERO);
        let mut report = result?;
        off?;
        report.retries = self.client.stats().retries - retries_before;
        Ok(report)
    }

    fn stream_checked(
        &mut self,
        next: &mut GoalSource<'_>,
        grip_at: Option<(usize, f64)>,
        stop: &AtomicBool,
    ) -> Result<StreamReport, ArmError> {
        let period = Duration::from_secs_f64(1.0 / self.spec.control_rate_hz);
        let mut t0 = self.client.now();
        let mut report = StreamReport::default();
        let mut last_goal: Option<Joints> = None;
        let mut last_sent = self.read_state()?.joints;
        for k in 0.. {
            let late;
            if stop.load(Ordering::Relaxed) {
                self.hold()?;
                return Err(ArmError::Interrupted);
            }
            let due = t0 + period * k as u32;
            let now = self.client.now();
            if now < due {
                self.client.sleep_until(due);
                late = self.client.now().saturating_duration_since(due);
            } else {
                late = now - due;
                // Late: the schedule slides so the next setpoint still comes a full period after this one (sending
                // the backlog at once would step faster than planned).
                report.max_late = report.max_late.max(now - due);
                t0 += now - due;
            }
            self.timing.add(late);
            let Some(goal) = next(k, (period * k as u32).as_secs_f64(), &last_sent)? else { break };
            let state = self.send_goals(&goal, Some(late))?;
            if let Some((_, rad)) = grip_at.filter(|(at, _)| *at == k) {
                self.gripper_to(rad)?;
            }
            report.setpoints += 1;
            last_sent = goal;
            // The goal sent one cycle ago is what the servo has been chasing.
            if let Some(goal) = last_goal {
                for j in 0..4 {
                    let err = (goal.0[j] - state.joints.0[j]).abs();
                    report.max_following_error_rad = report.max_following_error_rad.max(err);
                    if err > self.spec.max_following_error_rad {
                        let id = self.spec.joint_ids[j];
                        // A servo that heard no valid instruction for a watchdog window stops and refuses goals.
                        if self.client.read_register(id, &ct::BUS_WATCHDOG)? == i64::from(ct::BUS_WATCHDOG_ERROR) {
                            return Err(ArmError::WatchdogFired { id, window: self.spec.watchdog });
                        }
                        self.hold()?;
                        return Err(ArmError::Following {
                            id: self.spec.joint_ids[j],
                            joint: j,
                            goal_rad: goal.0[j],
                            present_rad: state.joints.0[j],
                            limit_rad: self.spec.max_following_error_rad,
                        });
                    }
                }
            }
            last_goal = Some(goal);
        }
        if let Some(goal) = last_goal {
            self.arrive(&goal, period, stop)?;
        }
        report.duration_s = (self.client.now() - t0).as_secs_f64();
        Ok(report)
    }

    /// Sends the goals ([`GOAL_COPIES`] times) and reads the state; `late`, how late a scheduled cycle started.
    fn send_goals(&mut self, goal: &Joints, late: Option<Duration>) -> Result<ArmState, ArmError> {
        for _ in 0..GOAL_COPIES {
            self.write_goals(goal)?;
        }
        let state = self.read_state()?;
        if let Some(hook) = &mut self.cycle_hook {
            hook(Some(goal), &state, late);
        }
        Ok(state)
    }

    /// After the last setpoint: keeps sending `goal` each cycle until every joint has come within [`ARRIVED_RAD`]
    /// of it (or [`ARRIVE_WITHIN`] passed), so that a move ends where it was planned to and the next one starts
    /// where the arm is.
    fn arrive(&mut self, goal: &Joints, period: Duration, stop: &AtomicBool) -> Result<(), ArmError> {
        let give_up = self.client.now() + ARRIVE_WITHIN;
        loop {
            let state = self.send_goals(goal, None)?;
            if state.joints.max_abs_diff(goal) <= ARRIVED_RAD {
                return Ok(());
            }
            if self.client.now() >= give_up {
                // Short of its goal and no longer getting there: a servo stopped by its Bus Watchdog refuses goals,
                // any other is blocked. Either way the move did not end where it was planned to.
                let j = (0..4).max_by(|&a, &b| {
                    (goal.0[a] - state.joints.0[a]).abs().total_cmp(&(goal.0[b] - state.joints.0[b]).abs())
                });
                let j = j.unwrap_or(0);
                let id = self.spec.joint_ids[j];
                if self.client.read_register(id, &ct::BUS_WATCHDOG)? == i64::from(ct::BUS_WATCHDOG_ERROR) {
                    return Err(ArmError::WatchdogFired { id, window: self.spec.watchdog });
                }
                self.hold()?;
                return Err(ArmError::Following {
                    id,
                    joint: j,
                    goal_rad: goal.0[j],
                    present_rad: state.joints.0[j],
                    limit_rad: ARRIVED_RAD,
                });
            }
            if stop.load(Ordering::Relaxed) {
                self.hold()?;
                return Err(ArmError::Interrupted);
            }
            let next = self.client.now() + period;
            self.client.sleep_until(next);
        }
    }

    /// Configures the servos, holds the joints where they are and turns torque on: ready to move, nothing moved.
    pub fn prepare(&mut self) -> Result<(), ArmError> {
        self.configure()?;
        self.hold()?;
        self.torque(true)
    }

    /// The one checked move, which every command that moves the arm makes: from where the arm is to `to`. Nothing
    /// but torque (holding where the arm is) is sent if every joint is within [`AT_GOAL_RAD`] of it already; else `plan(from)` gives the move's legs, all
    /// of them are checked (joint limits, the table, speed; each leg from where the one before ends) before the
    /// first is sent, torque comes on, and each is streamed, the last ending only once the arm is at its goal. The
    /// streams' reports, one per leg (none when the arm was there). `from` is where the arm is, brought within the
    /// joint limits: an arm resting a few encoder counts past one (a goal at the limit read back one count past it,
    /// sag, a push) moves back inside, its first goal a step of those few counts.
    pub fn go<E: From<ArmError>>(
        &mut self,
        to: Joints,
        plan: impl FnOnce(Joints) -> Result<Vec<Vec<Setpoint>>, E>,
        stop: &AtomicBool,
    ) -> Result<Vec<StreamReport>, E> {
        let here = self.read_state()?.joints;
        if here.max_abs_diff(&to) < AT_GOAL_RAD {
            // There already; torque on all the same (holding where it is), as after any move.
            self.hold()?;
            self.torque(true)?;
            return Ok(Vec::new());
        }
        let limits = &self.spec.kinematics.limits;
        let from = Joints(std::array::from_fn(|j| here.0[j].clamp(limits.min.0[j], limits.max.0[j])));
        let legs = plan(from)?;
        let rate = self.spec.control_rate_hz;
        let mut start = here;
        for leg in &legs {
            check_setpoints(&self.spec, &start, leg, rate)?;
            start = leg.last().map_or(start, |s| s.joints);
        }
        self.torque(true)?;
        let mut reports = Vec::with_capacity(legs.len());
        for leg in &legs {
            reports.push(self.stream(leg, stop)?);
        }
        Ok(reports)
    }

    /// [`Arm::go`] to `target` by a quintic at the motion limits (at least `min_duration_s`); its report (an
    /// empty one if the arm was there).
    pub fn move_to(
        &mut self,
        target: Joints,
        limits: &crate::trajectory::MotionLimits,
        min_duration_s: f64,
        stop: &AtomicBool,
    ) -> Result<StreamReport, ArmError> {
        let rate = self.spec.control_rate_hz;
        let plan = |here| {
            Ok::<_, ArmError>(vec![
                Trajectory::joint(here, target, Profile::Quintic, limits, min_duration_s).sample_at_rate(rate)
            ])
        };
        Ok(self.go(target, plan, stop)?.pop().unwrap_or_default())
    }

    /// Opens or closes the gripper (current-based position: it stops on an object at the current limit).
    pub fn gripper(&mut self, open: bool) -> Result<(), ArmError> {
        self.gripper_to(if open { self.spec.gripper_open_rad } else { self.spec.gripper_closed_rad })
    }

    /// Sends the gripper towards angle `rad`, clamped to its open and closed angles (without waiting).
    pub fn gripper_to(&mut self, rad: f64) -> Result<(), ArmError> {
        let rad = rad.clamp(self.spec.gripper_open_rad, self.spec.gripper_closed_rad);
        let id = self.spec.gripper_id;
        self.client.write_register(id, &ct::GOAL_POSITION, i64::from(ct::rad_to_counts(rad)))?;
        // Told to open fully (a release); opening part way for a grasp is not that.
        if rad <= self.spec.gripper_open_rad {
            self.opened_at = Some(self.client.now());
        }
        Ok(())
    }

    /// Opens or closes the gripper and waits until it stops moving (or `within` passes): where it is (deg), and
    /// whether it had stopped.
    pub fn grip(&mut self, open: bool, within: Duration, stop: &AtomicBool) -> Result<(f64, bool), ArmError> {
        let rad = if open { self.spec.gripper_open_rad } else { self.spec.gripper_closed_rad };
        self.grip_to(rad, within, stop)
    }

    /// Sends the gripper towards angle `rad` ([`Arm::gripper_to`]) and waits as [`Arm::grip`] does.
    pub fn grip_to(&mut self, rad: f64, within: Duration, stop: &AtomicBool) -> Result<(f64, bool), ArmError> {
        self.gripper_to(rad)?;
        let deadline = self.client.now() + within;
        let mut last = f64::NAN;
        let mut still = 0;
        loop {
            let next = self.client.now() + GRIPPER_POLL;
            self.client.sleep_until(next);
            let state = self.read_state()?;
            if let Some(hook) = &mut self.cycle_hook {
                hook(None, &state, None);
            }
            let now = state.gripper_rad.to_degrees();
            still = if (now - last).abs() < GRIPPER_SETTLED_DEG { still + 1 } else { 0 };
            last = now;
            if still >= GRIPPER_SETTLED_READS || self.client.now() >= deadline {
                return Ok((now, still >= GRIPPER_SETTLED_READS));
            }
            if stop.load(Ordering::Relaxed) {
                return Err(ArmError::Interrupted);
            }
        }
    }

    /// Waits until the gripper has opened to at least `rad` (or `within` passes, or Ctrl-C): whether it did.
    pub fn wait_gripper_open(&mut self, rad: f64, within: Duration, stop: &AtomicBool) -> Result<bool, ArmError> {
        let deadline = self.client.now() + within;
        let opens_down = self.spec.gripper_open_rad < self.spec.gripper_closed_rad;
        let opened = |now: f64| if opens_down { now <= rad } else { now >= rad };
        loop {
            if opened(self.read_state()?.gripper_rad) {
                return Ok(true);
            }
            if self.client.now() >= deadline {
                return Ok(false);
            }
            if stop.load(Ordering::Relaxed) {
                return Err(ArmError::Interrupted);
            }
            let next = self.client.now() + Duration::from_millis(5);
            self.client.sleep_until(next);
        }
    }

    /// Waits until every joint is within `tolerance_rad` of `target` and still (or `within` passes); the joints then.
    pub fn settle(&mut self, target: &Joints, tolerance_rad: f64, within: Duration) -> Result<Joints, ArmError> {
        let deadline = self.client.now() + within;
        loop {
            let state = self.read_state()?;
            let still = state.velocity.0.iter().all(|v| v.abs() < 1e-3);
            if (still && state.joints.max_abs_diff(target) <= tolerance_rad) || self.client.now() >= deadline {
                return Ok(state.joints);
            }
            let next = self.client.now() + SETTLE_POLL;
            self.client.sleep_until(next);
        }
    }

    /// `cycles` control cycles of sync write + sync read for all five servos, writing each servo's own Goal
    /// Position back to it so nothing changes (not even the grip of a closed gripper); timed on the transport's clock.
    /// Setting `stop` (Ctrl-C) ends it between cycles with [`ArmError::Interrupted`].
    pub fn bench(&mut self, cycles: usize, stop: &AtomicBool) -> Result<BenchReport, ArmError> {
        let ids = self.spec.ids();
        let goal = self.client.sync_read_i32(ct::GOAL_POSITION.address, &ids)?;
        let goals: Vec<(u8, i32)> = ids.iter().copied().zip(goal).collect();
        let mut times = Vec::with_capacity(cycles);
        let t0 = self.client.now();
        for _ in 0..cycles {
            if stop.load(Ordering::Relaxed) {
                return Err(ArmError::Interrupted);
            }
            let t = self.client.now();
            self.client.sync_write_i32(ct::GOAL_POSITION.address, &goals)?;
            self.client.sync_read_i32(ct::PRESENT_POSITION.address, &ids)?;
            times.push((self.client.now() - t).as_secs_f64() * 1e6);
        }
        let total = (self.client.now() - t0).as_secs_f64();
        times.sort_by(f64::total_cmp);
        let pct = |p: f64| times[((times.len() - 1) as f64 * p).round() as usize];
        Ok(BenchReport {
            cycles,
            hz: cycles as f64 / total,
            p50_us: pct(0.5),
            p99_us: pct(0.99),
            max_us: *times.last().unwrap_or(&0.0),
            wire_us: cycle_wire_us(ids.len(), self.spec.baud),
        })
    }
}

/// Wire time (us) of one control cycle for `servos` servos at `baud`: a sync write of 4-byte goals, a sync read
/// of 4-byte positions and one 15-byte status per servo, 10 bits per byte, no return delay.
pub fn cycle_wire_us(servos: usize, baud: u32) -> f64 {
    let mut tx = Vec::new();
    let ids: Vec<u8> = (1..=servos as u8).collect();
    crate::dynamixel::packet::sync_write(&mut tx, 116, 4, ids.iter().map(|&id| (id, [0u8; 4])));
    crate::dynamixel::packet::sync_read(&mut tx, 132, 4, &ids);
    let bytes = tx.len() + servos * (crate::dynamixel::client::STATUS_OVERHEAD + 4);
    (bytes * 10) as f64 * 1e6 / f64::from(baud)
}

/// On Linux, for an FTDI port (`/dev/ttyUSB*`), a warning with the fix when its latency timer is above 1 ms.
pub fn latency_warning(port: &str) -> Option<String> {
    let (file, ms) = latency_timer(port)?;
    (ms > 1).then(|| {
        format!(
            "warning: {port}'s FTDI latency timer is {ms} ms, so every reply waits up to {ms} ms; set it to 1: \
             `echo 1 | sudo tee {file}`, or for good with the udev rule in README (Real hardware)"
        )
    })
}

/// A USB serial adapter's (ttyUSB*) latency timer: its sysfs file and its value in ms; None on other ports.
pub fn latency_timer(port: &str) -> Option<(String, u32)> {
    let real = std::fs::canonicalize(port).ok()?;
    let name = real.file_name()?.to_str()?.to_owned();
    if !name.starts_with("ttyUSB") {
        return None;
    }
    let file = format!("/sys/bus/usb-serial/devices/{name}/latency_timer");
    let ms: u32 = std::fs::read_to_string(&file).ok()?.trim().parse().ok()?;
    Some((file, ms))
}

/// A serial port that cannot be opened: its path and the reason.
#[derive(Debug)]
pub struct PortError {
    pub path: String,
    pub source: serialport::Error,
}

impl fmt::Display for PortError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "cannot open serial port {}: {}", self.path, self.source)
    }
}

impl std::error::Error for PortError {}

/// Opens the bus's serial port at `baud`; a port that cannot be opened is bad input, named with the reason.
pub fn open_port(path: &str, baud: u32) -> Result<serialport::TTYPort, PortError> {
    serialport::new(path, baud).open_native().map_err(|source| PortError { path: path.to_string(), source })
}
