//! A simulated bus of XM430-W350 servos, served on the device side of the Protocol 2.0 codec
//! behind a pseudo-terminal, with fault injection, a goal log and an independent safety monitor.
//!
//! The simulator shares only the wire format and the control table with the controller: the
//! controller opens [`SimHandle::path`] like any serial port.
//!
//! Modelled: the control table with factory values and access rules (Access error for
//! read-only and undefined addresses and for EEPROM writes with torque on, Data Range, Data
//! Length, Data Limit for a goal outside the position limits in position modes); a
//! velocity-based trapezoidal profile (Profile Velocity 0 = Velocity Limit, Profile
//! Acceleration 0 = infinite) advanced by real or stepped time; Moving, Moving Status, Present
//! Velocity and a plausible Present Current; hardware errors (Alert bit on every status, torque
//! off, cleared only by Reboot); the Bus Watchdog; Status Return Level; Return Delay Time;
//! Reg Write / Action; Reboot; Factory Reset; Clear.
//!
//! Simulator choices where the e-manual is silent: an instruction packet with a bad CRC is
//! ignored (no status); enabling torque sets Goal Position to Present Position; enabling torque
//! while a hardware error is latched fails with Result Fail; while the Bus Watchdog reads -1
//! only writing 0 to it is accepted (Data Range otherwise); the watchdog counts instruction
//! packets addressed to the servo (its ID, broadcast, or naming it in a sync/bulk packet).

use std::collections::VecDeque;
use std::fmt;
use std::io::{self, Read, Write};
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serialport::{SerialPort, TTYPort};

use crate::dynamixel::control_table::{self as ct, Access, Area, Register, TABLE_SIZE};
use crate::dynamixel::device::{self, Request};
use crate::dynamixel::packet::{self, ErrorByte, ErrorCode, FactoryReset, Packet, BROADCAST_ID, CLEAR_MULTI_TURN};

/// Position counts per second in one velocity unit (0.229 rpm).
const COUNTS_S_PER_VELOCITY_UNIT: f64 = ct::RPM_PER_VELOCITY_UNIT / 60.0 * ct::COUNTS_PER_REV;
/// Position counts per second squared in one acceleration unit (214.577 rev/min^2).
const COUNTS_S2_PER_ACCEL_UNIT: f64 = ct::REV_MIN2_PER_ACCEL_UNIT / 3600.0 * ct::COUNTS_PER_REV;
/// Integration step of the motion model, seconds.
const STEP_S: f64 = 0.001;
/// Seconds per Bus Watchdog unit.
const WATCHDOG_UNIT_S: f64 = 0.020;

/// One simulated XM430-W350: its control table and motion state. Times are seconds on the
/// owning bus's clock.
#[derive(Debug, Clone)]
pub struct Xm430 {
    table: [u8; TABLE_SIZE],
    pos: f64,
    vel: f64,
    time: f64,
    last_instruction: f64,
    registered: Option<(u16, Vec<u8>)>,
    current_override: Option<i16>,
    /// An obstacle's position (counts) and the side the servo is on (-1 below it, +1 above).
    obstacle: Option<(i32, f64)>,
    blocked: bool,
}

impl Xm430 {
    /// A servo with factory settings, the given ID, at raw position 2048.
    pub fn new(id: u8) -> Self {
        let mut s = Xm430 {
            table: [0; TABLE_SIZE],
            pos: f64::from(ct::CENTER_COUNTS),
            vel: 0.0,
            time: 0.0,
            last_instruction: 0.0,
            registered: None,
            current_override: None,
            obstacle: None,
            blocked: false,
        };
        s.reset_area(|_| true);
        s.put(&ct::ID, i64::from(id));
        s
    }

    /// The same servo resting at `counts` (goal too).
    pub fn with_position(mut self, counts: i32) -> Self {
        self.pos = f64::from(counts);
        self.put(&ct::GOAL_POSITION, i64::from(counts));
        self.refresh();
        self
    }

    /// Restores factory values of every register `which` selects, then the derived state.
    fn reset_area(&mut self, which: impl Fn(&Register) -> bool) {
        for reg in ct::ALL.iter().filter(|r| which(r)) {
            self.put(reg, reg.default);
        }
        self.put(&ct::GOAL_POSITION, self.pos.round() as i64);
        self.vel = 0.0;
        self.registered = None;
        self.blocked = false;
        self.refresh();
    }

    /// A register's value, sign-extended if signed.
    pub fn get(&self, reg: &Register) -> i64 {
        let a = usize::from(reg.address);
        reg.decode(&self.table[a..a + usize::from(reg.size)])
    }

    /// Stores a register's value with no checks: for the simulator's owner (e.g. to set the
    /// return delay, or a servo's ID before it joins a bus).
    pub fn put(&mut self, reg: &Register, value: i64) {
        let (bytes, n) = reg.encode(value);
        let a = usize::from(reg.address);
        self.table[a..a + n].copy_from_slice(&bytes[..n]);
    }

    /// The servo's ID.
    pub fn id(&self) -> u8 {
        self.table[usize::from(ct::ID.address)]
    }

    /// Present position, counts (the model's exact value, not rounded).
    pub fn position(&self) -> f64 {
        self.pos
    }

    /// Present velocity, counts per second.
    pub fn velocity(&self) -> f64 {
        self.vel
    }

    /// Goal Position, counts.
    pub fn goal(&self) -> i32 {
        self.get(&ct::GOAL_POSITION) as i32
    }

    /// Whether torque is on.
    pub fn torque(&self) -> bool {
        self.get(&ct::TORQUE_ENABLE) != 0
    }

    /// Whether the profile is still running.
    pub fn moving(&self) -> bool {
        self.get(&ct::MOVING) != 0
    }

    /// The Return Delay Time as a duration.
    pub fn return_delay(&self) -> Duration {
        Duration::from_micros(2 * self.get(&ct::RETURN_DELAY_TIME) as u64)
    }

    /// Latches a hardware error (bits of Hardware Error Status): every status then carries the
    /// Alert bit, torque goes off and the servo holds where it is, until a Reboot.
    pub fn inject_hardware_error(&mut self, bits: u8) {
        self.put(&ct::HARDWARE_ERROR_STATUS, i64::from(bits));
        self.torque_off();
    }

    /// Forces Present Current (e.g. a gripper squeezing an object); `None` returns to the model.
    pub fn set_present_current(&mut self, current: Option<i16>) {
        self.current_override = current;
        self.refresh();
    }

    /// An obstacle at raw position `counts`: motion that would cross it stops there and the servo
    /// pushes with its current limit (Goal Current in current-based position mode).
    pub fn set_obstacle(&mut self, counts: Option<i32>) {
        self.obstacle = counts.map(|c| (c, if self.pos <= f64::from(c) { -1.0 } else { 1.0 }));
        self.blocked = false;
    }

    /// Whether the servo is pushing against its obstacle.
    pub fn blocked(&self) -> bool {
        self.blocked
    }

    fn torque_off(&mut self) {
        self.put(&ct::TORQUE_ENABLE, 0);
        self.put(&ct::GOAL_POSITION, self.pos.round() as i64);
        self.vel = 0.0;
        self.refresh();
    }

    fn position_mode(&self) -> bool {
        matches!(self.get(&ct::OPERATING_MODE), 3..=5)
    }

    fn watchdog_tripped(&self) -> bool {
        self.table[usize::from(ct::BUS_WATCHDOG.address)] == ct::BUS_WATCHDOG_ERROR
    }

    /// Runs the model up to `now`, tripping the Bus Watchdog on the way if it expires.
    pub fn advance(&mut self, now: f64) {
        let window = self.get(&ct::BUS_WATCHDOG);
        if self.torque() && (1..=127).contains(&window) {
            let expiry = self.last_instruction + window as f64 * WATCHDOG_UNIT_S;
            if expiry < now {
                self.integrate(expiry);
                self.put(&ct::GOAL_POSITION, self.pos.round() as i64);
                self.vel = 0.0;
                self.table[usize::from(ct::BUS_WATCHDOG.address)] = ct::BUS_WATCHDOG_ERROR;
            }
        }
        self.integrate(now);
        self.refresh();
    }

    fn integrate(&mut self, until: f64) {
        while self.time < until {
            let dt = (until - self.time).min(STEP_S);
            self.step(dt);
            self.time += dt;
        }
    }

    fn step(&mut self, dt: f64) {
        if !self.torque() || self.blocked {
            self.vel = 0.0;
            return;
        }
        let accel = match self.get(&ct::PROFILE_ACCELERATION) {
            0 => f64::INFINITY,
            a => a as f64 * COUNTS_S2_PER_ACCEL_UNIT,
        };
        let vmax = match self.get(&ct::PROFILE_VELOCITY) {
            0 => self.get(&ct::VELOCITY_LIMIT),
            v => v,
        } as f64
            * COUNTS_S_PER_VELOCITY_UNIT;
        let goal = f64::from(self.goal());
        let target = match self.get(&ct::OPERATING_MODE) {
            1 => self.get(&ct::GOAL_VELOCITY) as f64 * COUNTS_S_PER_VELOCITY_UNIT,
            3..=5 => {
                let d = goal - self.pos;
                let stop = if accel.is_finite() { (2.0 * accel * d.abs()).sqrt() } else { d.abs() / dt };
                d.signum() * vmax.min(stop)
            }
            _ => 0.0,
        };
        let dv = (target - self.vel).clamp(-accel * dt, accel * dt);
        self.vel += dv;
        let next = self.pos + self.vel * dt;
        if self.position_mode() && (goal - self.pos) * (goal - next) <= 0.0 {
            self.pos = goal;
            self.vel = 0.0;
        } else {
            self.pos = next;
        }
        // A wall: the servo stays on the side of the obstacle it was on when the obstacle appeared.
        if let Some((ob, side)) = self.obstacle {
            let ob = f64::from(ob);
            if (self.pos - ob) * side < 0.0 {
                self.pos = ob;
                self.vel = 0.0;
                self.blocked = true;
            }
        }
    }

    /// Recomputes the read-only registers from the motion state.
    fn refresh(&mut self) {
        let torque = self.torque();
        let goal = f64::from(self.goal());
        let settled = (goal - self.pos).abs() < 0.5 && self.vel == 0.0;
        let profiling = torque && self.position_mode() && !settled && !self.blocked;
        let profile_type = match (self.get(&ct::PROFILE_VELOCITY), self.get(&ct::PROFILE_ACCELERATION)) {
            (_, 0) => 0b01,
            _ => 0b11,
        };
        let in_position = u8::from(settled) | (u8::from(profiling) << 1) | (profile_type << 4);
        let limit = self.get(&ct::CURRENT_LIMIT);
        let current = match (self.current_override, torque, self.blocked) {
            (Some(c), _, _) => i64::from(c),
            (None, false, _) => 0,
            (None, true, true) => {
                let push = if self.get(&ct::OPERATING_MODE) == 5 { self.get(&ct::GOAL_CURRENT) } else { limit };
                push.clamp(-limit, limit)
            }
            (None, true, false) => (4.0 + 0.05 * self.vel.abs()).copysign(self.vel + 1e-9) as i64,
        };
        let velocity = (self.vel / COUNTS_S_PER_VELOCITY_UNIT).round() as i64;
        self.put(&ct::PRESENT_POSITION, self.pos.round() as i64);
        self.put(&ct::POSITION_TRAJECTORY, self.pos.round() as i64);
        self.put(&ct::PRESENT_VELOCITY, velocity);
        self.put(&ct::VELOCITY_TRAJECTORY, velocity);
        self.put(&ct::PRESENT_CURRENT, current);
        self.put(&ct::MOVING, i64::from(profiling));
        self.put(&ct::MOVING_STATUS, i64::from(in_position));
        self.put(&ct::REALTIME_TICK, ((self.time * 1000.0) as i64) % 32768);
    }

    /// Reads `len` bytes at `addr`; beyond the table is an Access error.
    pub fn read(&self, addr: u16, len: u16) -> Result<&[u8], ErrorCode> {
        let (a, n) = (usize::from(addr), usize::from(len));
        if n == 0 {
            return Err(ErrorCode::DataLength);
        }
        self.table.get(a..a + n).ok_or(ErrorCode::Access)
    }

    /// Checks a write of `data` at `addr` against the access rules, ranges and limits.
    fn check_write(&self, addr: u16, data: &[u8]) -> Result<(), ErrorCode> {
        if data.is_empty() {
            return Err(ErrorCode::DataLength);
        }
        let end = usize::from(addr) + data.len();
        if end > TABLE_SIZE {
            return Err(ErrorCode::Access);
        }
        let mut a = addr;
        while usize::from(a) < end {
            let reg = ct::register_at(a).ok_or(ErrorCode::Access)?;
            if reg.access == Access::R || (reg.area == Area::Eeprom && self.torque()) {
                return Err(ErrorCode::Access);
            }
            if reg.address != a || usize::from(reg.address) + usize::from(reg.size) > end {
                return Err(ErrorCode::DataLength);
            }
            let value = reg.decode(&data[usize::from(a - addr)..]);
            self.check_value(reg, value)?;
            a += u16::from(reg.size);
        }
        Ok(())
    }

    fn check_value(&self, reg: &Register, value: i64) -> Result<(), ErrorCode> {
        let goal_item = [ct::GOAL_PWM, ct::GOAL_CURRENT, ct::GOAL_VELOCITY, ct::GOAL_POSITION].contains(reg);
        let watchdog_locked = self.watchdog_tripped() && (goal_item || (*reg == ct::BUS_WATCHDOG && value != 0));
        let bad_mode = *reg == ct::OPERATING_MODE && ![0, 1, 3, 4, 5, 16].contains(&value);
        if !(reg.min..=reg.max).contains(&value) || watchdog_locked || bad_mode {
            return Err(ErrorCode::DataRange);
        }
        let (lo, hi) = (self.get(&ct::MIN_POSITION_LIMIT), self.get(&ct::MAX_POSITION_LIMIT));
        let limited_mode = matches!(self.get(&ct::OPERATING_MODE), 3 | 5);
        if *reg == ct::GOAL_POSITION && limited_mode && !(lo..=hi).contains(&value) {
            return Err(ErrorCode::DataLimit);
        }
        if *reg == ct::TORQUE_ENABLE && value == 1 && self.get(&ct::HARDWARE_ERROR_STATUS) != 0 {
            return Err(ErrorCode::ResultFail);
        }
        Ok(())
    }

    /// Writes `data` at `addr` as an instruction would, all or nothing.
    pub fn write(&mut self, addr: u16, data: &[u8]) -> Result<(), ErrorCode> {
        self.check_write(addr, data)?;
        let torque_was = self.torque();
        let a = usize::from(addr);
        self.table[a..a + data.len()].copy_from_slice(data);
        if torque_was && !self.torque() {
            self.torque_off();
        } else if !torque_was && self.torque() {
            self.put(&ct::GOAL_POSITION, self.pos.round() as i64);
            self.blocked = false;
        }
        if ct::GOAL_POSITION.span().contains(&addr) {
            self.blocked = false;
        }
        self.refresh();
        Ok(())
    }

    /// Reboot: RAM back to factory values, hardware error cleared, position kept.
    pub fn reboot(&mut self) {
        self.reset_area(|r| r.area == Area::Ram);
    }

    /// Factory reset: everything back to factory values except what `option` keeps.
    pub fn factory_reset(&mut self, option: u8) -> Result<(), ErrorCode> {
        let (keep_id, keep_baud) = match option {
            o if o == FactoryReset::All as u8 => (false, false),
            o if o == FactoryReset::KeepId as u8 => (true, false),
            o if o == FactoryReset::KeepIdAndBaud as u8 => (true, true),
            _ => return Err(ErrorCode::DataRange),
        };
        self.reset_area(|r| !((keep_id && *r == ct::ID) || (keep_baud && *r == ct::BAUD_RATE)));
        Ok(())
    }

    /// Acts on one request addressed to this servo; the status data on success.
    fn execute(&mut self, request: &Request<'_>, now: f64) -> Result<Vec<u8>, ErrorCode> {
        self.last_instruction = now;
        match *request {
            Request::Ping => {
                let model = self.get(&ct::MODEL_NUMBER) as u16;
                let fw = self.get(&ct::FIRMWARE_VERSION) as u8;
                Ok(vec![model as u8, (model >> 8) as u8, fw])
            }
            Request::Read { addr, len } | Request::SyncRead { addr, len, .. } => {
                self.read(addr, len).map(<[u8]>::to_vec)
            }
            Request::BulkRead(entries) => {
                let (addr, len) = device::bulk_read_entry(entries, self.id()).ok_or(ErrorCode::DataLength)?;
                self.read(addr, len).map(<[u8]>::to_vec)
            }
            Request::Write { addr, data } => self.write(addr, data).map(|_| Vec::new()),
            Request::SyncWrite(sw) => {
                let data = sw.data_for(self.id()).ok_or(ErrorCode::DataLength)?;
                self.write(sw.addr, data).map(|_| Vec::new())
            }
            Request::BulkWrite(body) => {
                let entries = device::bulk_write_entries(body).ok_or(ErrorCode::DataLength)?;
                let (_, addr, data) = entries.into_iter().find(|e| e.0 == self.id()).ok_or(ErrorCode::DataLength)?;
                self.write(addr, data).map(|_| Vec::new())
            }
            Request::RegWrite { addr, data } => {
                self.check_write(addr, data)?;
                self.registered = Some((addr, data.to_vec()));
                self.put(&ct::REGISTERED_INSTRUCTION, 1);
                Ok(Vec::new())
            }
            Request::Action => {
                let (addr, data) = self.registered.take().ok_or(ErrorCode::Instruction)?;
                self.put(&ct::REGISTERED_INSTRUCTION, 0);
                self.write(addr, &data).map(|_| Vec::new())
            }
            Request::Reboot => {
                self.reboot();
                Ok(Vec::new())
            }
            Request::FactoryReset(option) => self.factory_reset(option).map(|_| Vec::new()),
            Request::Clear(params) if params == CLEAR_MULTI_TURN => {
                if self.moving() {
                    return Err(ErrorCode::ResultFail);
                }
                self.pos = self.pos.rem_euclid(ct::COUNTS_PER_REV);
                self.put(&ct::GOAL_POSITION, self.pos.round() as i64);
                self.refresh();
                Ok(Vec::new())
            }
            Request::Clear(_) => Err(ErrorCode::DataRange),
        }
    }

    /// The error byte for a status carrying `code`, with the Alert bit if an error is latched.
    fn error_byte(&self, code: Option<ErrorCode>) -> u8 {
        let alert = if self.get(&ct::HARDWARE_ERROR_STATUS) != 0 { ErrorByte::ALERT } else { 0 };
        alert | code.map_or(0, ErrorCode::bits)
    }
}

/// Fault injection, parsed from a spec such as `drop=0.01,corrupt=0.01,delay=0.02:3ms,silent=13,seed=7`.
///
/// `drop` and `corrupt` (flip one bit) act on each byte in both directions at the given rate;
/// `delay=RATE:DURATION` holds a reply back by DURATION at RATE; `silent=ID` (repeatable) makes
/// that servo never answer (it still acts on instructions); `seed` makes it all reproducible.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Faults {
    /// Per-byte drop probability.
    pub drop: f64,
    /// Per-byte bit-flip probability.
    pub corrupt: f64,
    /// Per-reply delay probability.
    pub delay_rate: f64,
    /// How long a delayed reply is held.
    pub delay: Duration,
    /// Servos that never answer.
    pub silent: Vec<u8>,
    /// Seed of the fault generator.
    pub seed: u64,
}

/// A fault spec that could not be parsed; names the bad key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FaultSpecError(pub String);

impl fmt::Display for FaultSpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "bad fault spec: {}", self.0)
    }
}

impl std::error::Error for FaultSpecError {}

fn parse_rate(key: &str, v: &str) -> Result<f64, FaultSpecError> {
    v.parse::<f64>()
        .ok()
        .filter(|r| (0.0..=1.0).contains(r))
        .ok_or_else(|| FaultSpecError(format!("`{key}` needs a rate between 0 and 1, got `{v}`")))
}

fn parse_duration(key: &str, v: &str) -> Result<Duration, FaultSpecError> {
    let bad = || FaultSpecError(format!("`{key}` needs a duration up to 1s like 3ms, 500us or 1s, got `{v}`"));
    let split = v.find(|c: char| !(c.is_ascii_digit() || c == '.')).ok_or_else(bad)?;
    let n: f64 = v[..split].parse().map_err(|_| bad())?;
    let scale = match &v[split..] {
        "s" => 1.0,
        "ms" => 1e-3,
        "us" => 1e-6,
        _ => return Err(bad()),
    };
    // At most a second: a reply held longer is a lost one (and a huge number would overflow a Duration).
    if n * scale > 1.0 {
        return Err(bad());
    }
    Ok(Duration::from_secs_f64(n * scale))
}

impl FromStr for Faults {
    type Err = FaultSpecError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let mut f = Faults::default();
        for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let (key, value) =
                item.split_once('=').ok_or_else(|| FaultSpecError(format!("`{item}` is not KEY=VALUE")))?;
            match key {
                "drop" => f.drop = parse_rate(key, value)?,
                "corrupt" => f.corrupt = parse_rate(key, value)?,
                "delay" => {
                    let (rate, d) = value
                        .split_once(':')
                        .ok_or_else(|| FaultSpecError(format!("`delay` needs RATE:DURATION, got `{value}`")))?;
                    f.delay_rate = parse_rate(key, rate)?;
                    f.delay = parse_duration(key, d)?;
                }
                "silent" => f.silent.push(
                    value.parse().map_err(|_| FaultSpecError(format!("`silent` needs a servo id, got `{value}`")))?,
                ),
                "seed" => {
                    f.seed =
                        value.parse().map_err(|_| FaultSpecError(format!("`seed` needs an integer, got `{value}`")))?
                }
                _ => {
                    return Err(FaultSpecError(format!(
                        "unknown key `{key}` (known: drop, corrupt, delay, silent, seed)"
                    )))
                }
            }
        }
        Ok(f)
    }
}

/// A small deterministic generator (SplitMix64) so fault runs repeat for a seed.
#[derive(Debug, Clone)]
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 <= p
    }
}

/// Counts of the faults injected so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FaultStats {
    /// Bytes dropped.
    pub dropped: u64,
    /// Bytes with a bit flipped.
    pub corrupted: u64,
    /// Replies delayed.
    pub delayed: u64,
    /// Replies suppressed because the servo is silent.
    pub silenced: u64,
}

/// One joint's allowed raw range for the monitor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JointLimit {
    /// Servo ID.
    pub id: u8,
    /// Lowest allowed goal, counts.
    pub min: i32,
    /// Highest allowed goal, counts.
    pub max: i32,
}

/// An extra check over the latest goal of every joint, in the order of
/// [`MonitorConfig::joints`]; returns a description when the goals are unsafe.
pub type GoalCheck = Box<dyn FnMut(&[(u8, i32)]) -> Option<String> + Send>;

/// What the monitor enforces.
///
/// Rules: a Goal Position outside its joint's `[min, max]` is a violation; while streaming (goals
/// for one joint less than `streaming_window` apart) each goal and the one at least
/// `speed_window` before it imply the speed `|delta| / (dt + timing_slack)` (one count of
/// quantisation is forgiven), and a speed above `max_speed_rad_s * (1 + tolerance)` is a
/// violation. The window spans a few control periods because a pseudo-terminal sometimes delivers a
/// goal late, right before the next one: two goals 0.1 ms apart say nothing about speed. A goal
/// after a longer pause is a point-to-point move governed by the profile, so only an explicit
/// Profile Velocity above the limit is a violation (0 means the Velocity Limit and is not
/// flagged); the owner's [`GoalCheck`]s run after every packet that changes a joint's goal.
#[derive(Debug, Clone, PartialEq)]
pub struct MonitorConfig {
    /// The joints watched (the gripper is usually not one of them).
    pub joints: Vec<JointLimit>,
    /// Largest allowed joint speed, rad/s.
    pub max_speed_rad_s: f64,
    /// Fraction above the speed limit tolerated (default 0.1).
    pub tolerance: f64,
    /// Goals closer together than this count as streaming (default 100 ms).
    pub streaming_window: Duration,
    /// Time added to each step's interval for delivery jitter (default 2 ms).
    pub timing_slack: Duration,
    /// Speed is measured over at least this long (default 25 ms: two to three control periods).
    pub speed_window: Duration,
}

impl Default for MonitorConfig {
    /// The OpenManipulator-X: joints 11..14 within the ROBOTIS library limits, 4.8 rad/s.
    fn default() -> Self {
        let lim = |id, lo: f64, hi: f64| JointLimit { id, min: ct::rad_to_counts(lo), max: ct::rad_to_counts(hi) };
        MonitorConfig {
            joints: vec![
                lim(11, -std::f64::consts::PI, std::f64::consts::PI),
                lim(12, -2.05, 1.57),
                lim(13, -1.57, 1.53),
                lim(14, -1.8, 2.0),
            ],
            max_speed_rad_s: 4.8,
            tolerance: 0.1,
            streaming_window: Duration::from_millis(100),
            timing_slack: Duration::from_millis(2),
            speed_window: Duration::from_millis(25),
        }
    }
}

/// What a violation was about.
#[derive(Debug, Clone, PartialEq)]
pub enum ViolationKind {
    /// A goal outside the joint's limits.
    OutOfLimits {
        /// The goal, counts.
        goal: i32,
        /// The joint's lower limit.
        min: i32,
        /// The joint's upper limit.
        max: i32,
    },
    /// A streamed goal step faster than allowed.
    Speed {
        /// The implied speed.
        rad_s: f64,
    },
    /// A Profile Velocity above the speed limit.
    ProfileVelocity {
        /// The profile velocity.
        rad_s: f64,
    },
    /// An owner's check failed.
    Check,
}

/// One recorded violation.
#[derive(Debug, Clone, PartialEq)]
pub struct Violation {
    /// Bus time, seconds.
    pub time_s: f64,
    /// The servo, when one is to blame.
    pub id: Option<u8>,
    /// What kind.
    pub kind: ViolationKind,
    /// A sentence for people.
    pub text: String,
}

/// One logged Goal Position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoalSample {
    /// Bus time, seconds.
    pub time_s: f64,
    /// The goal, counts.
    pub goal: i32,
}

/// How many goals per servo the log keeps.
pub const GOAL_LOG_CAPACITY: usize = 20_000;

/// The independent safety monitor (see [`MonitorConfig`] for its rules).
pub struct Monitor {
    config: MonitorConfig,
    checks: Vec<GoalCheck>,
    /// Per joint, its goals of the last `speed_window` and the one before (newest last).
    recent: Vec<VecDeque<GoalSample>>,
    violations: Vec<Violation>,
}

impl Monitor {
    fn new(config: MonitorConfig) -> Self {
        let recent = vec![VecDeque::new(); config.joints.len()];
        Monitor { config, checks: Vec::new(), recent, violations: Vec::new() }
    }

    fn record(&mut self, time_s: f64, id: Option<u8>, kind: ViolationKind, text: String) {
        self.violations.push(Violation { time_s, id, kind, text });
    }

    /// Looks at one accepted goal; returns whether it was a watched joint's.
    fn goal(&mut self, time_s: f64, id: u8, goal: i32) -> bool {
        let Some(j) = self.config.joints.iter().position(|l| l.id == id) else {
            return false;
        };
        let JointLimit { min, max, .. } = self.config.joints[j];
        if !(min..=max).contains(&goal) {
            let text = format!("servo {id}: goal {goal} outside its limits [{min}, {max}]");
            self.record(time_s, Some(id), ViolationKind::OutOfLimits { goal, min, max }, text);
        }
        let recent = &mut self.recent[j];
        if recent.back().is_some_and(|last| time_s - last.time_s >= self.config.streaming_window.as_secs_f64()) {
            // A pause: the next goal is a point-to-point move, not a streamed step.
            recent.clear();
        }
        let window = self.config.speed_window.as_secs_f64();
        // The newest goal at least a window old, or failing that the oldest one kept.
        let base = recent.iter().rev().find(|g| time_s - g.time_s >= window).or(recent.front()).copied();
        if let Some(prev) = base {
            let dt = time_s - prev.time_s;
            let counts = (f64::from(goal - prev.goal).abs() - 1.0).max(0.0);
            let rad_s =
                counts * std::f64::consts::TAU / ct::COUNTS_PER_REV / (dt + self.config.timing_slack.as_secs_f64());
            let limit = self.config.max_speed_rad_s;
            if rad_s > limit * (1.0 + self.config.tolerance) {
                let text = format!(
                    "servo {id}: goal went {} -> {goal} in {:.1} ms, {rad_s:.2} rad/s > {limit} rad/s",
                    prev.goal,
                    dt * 1e3
                );
                self.violations.push(Violation { time_s, id: Some(id), kind: ViolationKind::Speed { rad_s }, text });
            }
        }
        recent.push_back(GoalSample { time_s, goal });
        while recent.len() > 2 && time_s - recent[1].time_s >= window {
            recent.pop_front();
        }
        true
    }

    fn profile_velocity(&mut self, time_s: f64, id: u8, units: i64) {
        let rad_s = ct::velocity_to_rad_s(units as i32);
        let limit = self.config.max_speed_rad_s;
        if self.config.joints.iter().any(|l| l.id == id) && rad_s > limit * (1.0 + self.config.tolerance) {
            let text = format!("servo {id}: profile velocity {units} = {rad_s:.2} rad/s > {limit} rad/s");
            self.record(time_s, Some(id), ViolationKind::ProfileVelocity { rad_s }, text);
        }
    }

    fn run_checks(&mut self, time_s: f64) {
        let Some(goals) = self
            .config
            .joints
            .iter()
            .zip(&self.recent)
            .map(|(l, s)| s.back().map(|s| (l.id, s.goal)))
            .collect::<Option<Vec<_>>>()
        else {
            return;
        };
        let texts: Vec<String> = self.checks.iter_mut().filter_map(|c| c(&goals)).collect();
        for text in texts {
            self.record(time_s, None, ViolationKind::Check, text);
        }
    }
}

/// The gripper as the world simulation needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperState {
    /// Servo ID.
    pub id: u8,
    /// Present position, counts.
    pub position: f64,
    /// Goal Position, counts.
    pub goal: i32,
    /// Present Current, 2.69 mA units.
    pub current: i16,
    /// Pushing against an object.
    pub blocked: bool,
    /// Torque on.
    pub torque: bool,
}

/// A status the bus sends back: after `delay`, the bytes of one status packet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply {
    /// The answering servo.
    pub id: u8,
    /// Wait before sending (the servo's Return Delay Time plus any injected delay).
    pub delay: Duration,
    /// The encoded status packet.
    pub bytes: Vec<u8>,
}

enum Clock {
    Real(Instant),
    Manual(f64),
}

/// Several simulated servos on one bus, with the monitor, the goal log and fault injection.
pub struct SimBus {
    servos: Vec<Xm430>,
    clock: Clock,
    monitor: Monitor,
    goal_log: Vec<(u8, VecDeque<GoalSample>)>,
    gripper: Option<u8>,
    faults: Faults,
    rng: Rng,
    fault_stats: FaultStats,
}

impl Default for SimBus {
    /// The OpenManipulator-X: joints 11..14 and the gripper 15 at 2048, default monitor.
    fn default() -> Self {
        SimBus::new((11..=15).map(Xm430::new).collect(), MonitorConfig::default()).with_gripper(15)
    }
}

impl SimBus {
    /// A bus of `servos` watched by a monitor with `monitor`, on the real clock.
    pub fn new(servos: Vec<Xm430>, monitor: MonitorConfig) -> Self {
        SimBus {
            servos,
            clock: Clock::Real(Instant::now()),
            monitor: Monitor::new(monitor),
            goal_log: Vec::new(),
            gripper: None,
            faults: Faults::default(),
            rng: Rng(0),
            fault_stats: FaultStats::default(),
        }
    }

    /// Marks servo `id` as the gripper (see [`gripper`](Self::gripper)).
    pub fn with_gripper(mut self, id: u8) -> Self {
        self.gripper = Some(id);
        self
    }

    /// Injects `faults` (the generator restarts from their seed).
    pub fn with_faults(mut self, faults: Faults) -> Self {
        self.set_faults(faults);
        self
    }

    /// Replaces the faults (the generator restarts from their seed).
    pub fn set_faults(&mut self, faults: Faults) {
        self.rng = Rng(faults.seed);
        self.faults = faults;
    }

    /// The faults injected.
    pub fn faults_mut(&mut self) -> &mut Faults {
        &mut self.faults
    }

    /// Counts of faults injected so far.
    pub fn fault_stats(&self) -> FaultStats {
        self.fault_stats
    }

    /// Switches to a manual clock at 0 s, moved only by [`step_clock`](Self::step_clock).
    pub fn with_manual_clock(mut self) -> Self {
        self.clock = Clock::Manual(0.0);
        self
    }

    /// Moves a manual clock forward and runs the servos to the new time (no-op on a real clock).
    pub fn step_clock(&mut self, dt: Duration) {
        if let Clock::Manual(t) = &mut self.clock {
            *t += dt.as_secs_f64();
        }
        self.advance();
    }

    /// Bus time in seconds.
    pub fn now(&self) -> f64 {
        match self.clock {
            Clock::Real(start) => start.elapsed().as_secs_f64(),
            Clock::Manual(t) => t,
        }
    }

    /// Runs every servo up to now.
    pub fn advance(&mut self) {
        let now = self.now();
        for s in &mut self.servos {
            s.advance(now);
        }
    }

    /// The servo with `id`.
    pub fn servo(&self, id: u8) -> Option<&Xm430> {
        self.servos.iter().find(|s| s.id() == id)
    }

    /// The servo with `id`, to inspect or modify.
    pub fn servo_mut(&mut self, id: u8) -> Option<&mut Xm430> {
        self.servos.iter_mut().find(|s| s.id() == id)
    }

    /// Registers an extra check over the joints' latest goals.
    pub fn add_check(&mut self, check: GoalCheck) {
        self.monitor.checks.push(check);
    }

    /// Every violation the monitor recorded.
    pub fn violations(&self) -> &[Violation] {
        &self.monitor.violations
    }

    /// The logged goals of servo `id`, oldest first (at most [`GOAL_LOG_CAPACITY`]).
    pub fn goal_log(&self, id: u8) -> Option<&VecDeque<GoalSample>> {
        self.goal_log.iter().find(|(i, _)| *i == id).map(|(_, log)| log)
    }

    /// The gripper's state, if a gripper is set.
    pub fn gripper(&self) -> Option<GripperState> {
        let s = self.servo(self.gripper?)?;
        Some(GripperState {
            id: s.id(),
            position: s.position(),
            goal: s.goal(),
            current: s.get(&ct::PRESENT_CURRENT) as i16,
            blocked: s.blocked(),
            torque: s.torque(),
        })
    }

    fn log_goal(&mut self, time_s: f64, id: u8, goal: i32) {
        let i = match self.goal_log.iter().position(|(i, _)| *i == id) {
            Some(i) => i,
            None => {
                self.goal_log.push((id, VecDeque::new()));
                self.goal_log.len() - 1
            }
        };
        let log = &mut self.goal_log[i].1;
        if log.len() == GOAL_LOG_CAPACITY {
            log.pop_front();
        }
        log.push_back(GoalSample { time_s, goal });
    }

    /// Acts on one instruction packet; the statuses to send back, in bus order.
    pub fn handle_packet(&mut self, packet: &Packet) -> Vec<Reply> {
        let now = self.now();
        self.advance();
        let request = device::parse_request(packet);
        let broadcast = packet.id == BROADCAST_ID;
        let position = |servos: &[Xm430], id: u8| servos.iter().position(|s| s.id() == id);
        let targets: Vec<usize> = match &request {
            Ok(Request::SyncRead { ids, .. }) => ids.iter().filter_map(|&id| position(&self.servos, id)).collect(),
            Ok(Request::SyncWrite(sw)) => sw.ids().filter_map(|id| position(&self.servos, id)).collect(),
            Ok(Request::BulkRead(e)) => device::bulk_read_ids(e).filter_map(|id| position(&self.servos, id)).collect(),
            Ok(Request::BulkWrite(b)) => device::bulk_write_entries(b)
                .unwrap_or_default()
                .iter()
                .filter_map(|e| position(&self.servos, e.0))
                .collect(),
            _ if broadcast => {
                let mut all: Vec<usize> = (0..self.servos.len()).collect();
                all.sort_by_key(|&i| self.servos[i].id());
                all
            }
            _ => position(&self.servos, packet.id).into_iter().collect(),
        };
        let mut replies = Vec::new();
        let mut joint_goal_changed = false;
        for i in targets {
            let result = match &request {
                Ok(r) => self.servos[i].execute(r, now),
                Err(code) => Err(*code),
            };
            if result.is_ok() {
                joint_goal_changed |= self.observe(&request, i, now);
            }
            if let Some(delay) = self.reply_delay(i, &request, broadcast) {
                let servo = &self.servos[i];
                let id = servo.id();
                let (error, data) = match &result {
                    Ok(d) => (servo.error_byte(None), d.as_slice()),
                    Err(code) => (servo.error_byte(Some(*code)), &[][..]),
                };
                let mut bytes = Vec::with_capacity(16 + data.len());
                packet::status(&mut bytes, id, error, data);
                replies.push(Reply { id, delay, bytes });
            }
        }
        if joint_goal_changed {
            self.monitor.run_checks(now);
        }
        replies
    }

    /// Logs and monitors what an accepted request wrote on servo `i`; whether a joint's goal changed.
    fn observe(&mut self, request: &Result<Request<'_>, ErrorCode>, i: usize, now: f64) -> bool {
        let written = match request {
            Ok(Request::Write { addr, data }) => Some((*addr, data.len())),
            Ok(Request::SyncWrite(sw)) => Some((sw.addr, usize::from(sw.len))),
            Ok(Request::BulkWrite(b)) => device::bulk_write_entries(b)
                .unwrap_or_default()
                .into_iter()
                .find(|e| e.0 == self.servos[i].id())
                .map(|(_, a, d)| (a, d.len())),
            Ok(Request::Action) => Some((ct::GOAL_POSITION.address, 4)),
            _ => None,
        };
        let Some((addr, len)) = written else {
            return false;
        };
        let covers =
            |r: &Register| addr <= r.address && usize::from(r.address) + usize::from(r.size) <= usize::from(addr) + len;
        let servo = &self.servos[i];
        let (id, goal, profile) = (servo.id(), servo.goal(), servo.get(&ct::PROFILE_VELOCITY));
        if covers(&ct::PROFILE_VELOCITY) {
            self.monitor.profile_velocity(now, id, profile);
        }
        if !covers(&ct::GOAL_POSITION) {
            return false;
        }
        self.log_goal(now, id, goal);
        self.monitor.goal(now, id, goal)
    }

    /// When servo `i` answers `request` (None: it does not), per broadcast rules, Status
    /// Return Level, silence and injected delays.
    fn reply_delay(&mut self, i: usize, request: &Result<Request<'_>, ErrorCode>, broadcast: bool) -> Option<Duration> {
        let servo = &self.servos[i];
        let (level, is_read) = match request {
            Ok(Request::Ping) => (0, true),
            Ok(Request::Read { .. } | Request::SyncRead { .. } | Request::BulkRead(_)) => (1, true),
            _ => (2, false),
        };
        if (broadcast && !is_read) || servo.get(&ct::STATUS_RETURN_LEVEL) < level {
            return None;
        }
        if self.faults.silent.contains(&servo.id()) {
            self.fault_stats.silenced += 1;
            return None;
        }
        let mut delay = servo.return_delay();
        if self.rng.chance(self.faults.delay_rate) {
            self.fault_stats.delayed += 1;
            delay += self.faults.delay;
        }
        Some(delay)
    }

    /// Drops and corrupts bytes in place per the fault spec (used on both directions).
    pub fn mangle(&mut self, bytes: &mut Vec<u8>) {
        if self.faults.drop == 0.0 && self.faults.corrupt == 0.0 {
            return;
        }
        let (rng, faults, stats) = (&mut self.rng, &self.faults, &mut self.fault_stats);
        bytes.retain_mut(|b| {
            if rng.chance(faults.drop) {
                stats.dropped += 1;
                return false;
            }
            if rng.chance(faults.corrupt) {
                stats.corrupted += 1;
                *b ^= 1 << (rng.next_u64() % 8);
            }
            true
        });
    }

    /// Serves this bus on a new pseudo-terminal from a background thread.
    pub fn spawn(self) -> io::Result<SimHandle> {
        let (master, slave) = TTYPort::pair().map_err(io::Error::from)?;
        let path = slave.name().ok_or_else(|| io::Error::other("pseudo-terminal has no name"))?;
        let bus = Arc::new(Mutex::new(self));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (bus, stop) = (Arc::clone(&bus), Arc::clone(&stop));
            std::thread::Builder::new().name("sim-servos".into()).spawn(move || serve(master, &bus, &stop))?
        };
        Ok(SimHandle { bus, stop, thread: Some(thread), path, _slave: slave })
    }
}

fn lock(bus: &Mutex<SimBus>) -> MutexGuard<'_, SimBus> {
    bus.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The server loop: bytes in from the master side, replies out, until `stop`.
fn serve(mut master: TTYPort, bus: &Mutex<SimBus>, stop: &AtomicBool) {
    let mut decoder = packet::Decoder::new();
    let mut buf = [0u8; 1024];
    let mut inbound = Vec::with_capacity(1024);
    // A short poll keeps the watchdog and the clock moving when the line is idle.
    let _ = master.set_timeout(Duration::from_millis(2));
    while !stop.load(Ordering::Relaxed) {
        let n = match master.read(&mut buf) {
            Ok(n) => n,
            Err(e) if e.kind() == io::ErrorKind::TimedOut => 0,
            Err(_) => {
                std::thread::sleep(Duration::from_millis(1));
                0
            }
        };
        if n == 0 && decoder.pending() > 0 {
            // A servo drops a partial packet when the line goes quiet (e.g. a corrupted LEN
            // promised more bytes than were sent).
            decoder.clear();
        }
        inbound.clear();
        inbound.extend_from_slice(&buf[..n]);
        let mut sim = lock(bus);
        sim.advance();
        sim.mangle(&mut inbound);
        decoder.push(&inbound);
        // Bad frames are ignored, as a servo ignores an instruction with a bad CRC.
        let packets: Vec<Packet> = decoder.by_ref().filter_map(Result::ok).collect();
        drop(sim);
        // Replies due at once go out in one write, as they would follow each other on a real bus.
        let mut outbound = Vec::new();
        for p in packets {
            let replies = lock(bus).handle_packet(&p);
            for mut r in replies {
                if !r.delay.is_zero() {
                    if master.write_all(&outbound).is_err() {
                        break;
                    }
                    outbound.clear();
                    std::thread::sleep(r.delay);
                }
                lock(bus).mangle(&mut r.bytes);
                outbound.extend_from_slice(&r.bytes);
            }
        }
        // A failed write means the controller closed its end; the next read notices.
        let _ = master.write_all(&outbound);
    }
}

/// A running simulated bus: the device path to open, state access, and shutdown (also on drop).
pub struct SimHandle {
    bus: Arc<Mutex<SimBus>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    path: String,
    /// Held open so the master side never sees a hang-up before the controller opens the path.
    _slave: TTYPort,
}

impl SimHandle {
    /// The device path the controller opens (e.g. `/dev/pts/3`).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Opens the controller's end at `baud` (a pseudo-terminal ignores it).
    pub fn open(&self, baud: u32) -> serialport::Result<TTYPort> {
        serialport::new(&self.path, baud).open_native()
    }

    /// The bus, run up to now, locked for inspection or changes.
    pub fn lock(&self) -> MutexGuard<'_, SimBus> {
        let mut bus = lock(&self.bus);
        bus.advance();
        bus
    }

    /// Stops the server thread and waits for it.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for SimHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}
