//! One simulated XM430-W350: the control table with its access rules, the velocity-based profile, hardware
//! errors, the Bus Watchdog, and the instructions it acts on.

use std::time::Duration;

use crate::dynamixel::control_table::{self as ct, Access, Area, Register, TABLE_SIZE};
use crate::dynamixel::device::{self, Request};
use crate::dynamixel::packet::{ErrorByte, ErrorCode, FactoryReset, CLEAR_MULTI_TURN};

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

    /// Runs the model up to `now`, tripping the Bus Watchdog on the way if it expired before `heard_until` (the time
    /// up to which every instruction on the line has been acted on; at most `now`).
    pub fn advance(&mut self, now: f64, heard_until: f64) {
        let window = self.get(&ct::BUS_WATCHDOG);
        if self.torque() && (1..=127).contains(&window) {
            let expiry = self.last_instruction + window as f64 * WATCHDOG_UNIT_S;
            if expiry < heard_until.min(now) {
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
    pub(super) fn execute(&mut self, request: &Request<'_>, now: f64) -> Result<Vec<u8>, ErrorCode> {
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
    pub(super) fn error_byte(&self, code: Option<ErrorCode>) -> u8 {
        let alert = if self.get(&ct::HARDWARE_ERROR_STATUS) != 0 { ErrorByte::ALERT } else { 0 };
        alert | code.map_or(0, ErrorCode::bits)
    }
}
