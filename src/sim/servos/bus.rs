//! The simulated bus: several servos behind the device side of the codec, with the monitor, the goal log, fault
//! injection and the bus clock (real, or manual and stepped).

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use super::faults::{FaultStats, Faults, Injector};
use super::monitor::{GoalCheck, GoalSample, Monitor, MonitorConfig, Violation};
use super::xm430::Xm430;
use crate::dynamixel::control_table::{self as ct, Register};
use crate::dynamixel::device::{self, Request};
use crate::dynamixel::packet::{self, Decoder, ErrorCode, Packet, BROADCAST_ID};
use crate::dynamixel::protocol1;

/// A servo drops the bytes of an unfinished packet once the line has been quiet this long (e.g. a corrupted LEN
/// promised more bytes than were sent).
pub const LINE_QUIET: Duration = Duration::from_millis(2);

/// How many goals per servo the log keeps.
pub const GOAL_LOG_CAPACITY: usize = 20_000;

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
    faults: Injector,
    /// The rate the controller's end of the line is set to (None: not known, or the rates are not modelled: every
    /// servo hears). A servo at another rate hears only garbage, which it ignores, as a real one does.
    line_baud: Option<u32>,
    /// Whether servos hear only a line at their own Baud Rate ([`SimBus::with_baud_model`]).
    models_baud: bool,
    /// Bus time up to which the line is known to have been read to its end ([`SimBus::line_read_until`]; None:
    /// nothing serves the line from a thread, so now).
    line_read: Option<f64>,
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
            faults: Injector::default(),
            line_baud: None,
            models_baud: false,
            line_read: None,
        }
    }

    /// Servos hear only a line at the rate of their Baud Rate register (set it to the rate the controller uses);
    /// without this every servo hears whatever rate the line is set to.
    pub fn with_baud_model(mut self) -> Self {
        self.models_baud = true;
        self
    }

    /// Sets the rate the controller's end of the line is at (the pseudo-terminal server reads it from the
    /// terminal's settings, which a pseudo-terminal keeps but does not act on).
    pub fn set_line_baud(&mut self, baud: Option<u32>) {
        self.line_baud = baud;
    }

    /// Whether servo `i` hears the line: its Baud Rate register matches the line's rate (or that is not known).
    fn hears(&self, i: usize) -> bool {
        let own = u8::try_from(self.servos[i].get(&ct::BAUD_RATE)).ok().and_then(ct::baud_from_register);
        !self.models_baud || self.line_baud.is_none_or(|line| own == Some(line))
    }

    /// Whether servo `i` speaks Protocol 1.0 (its Protocol Type register says 1): it then hears nothing of 2.0.
    fn speaks_protocol1(&self, i: usize) -> bool {
        self.servos[i].get(&ct::PROTOCOL_TYPE) == 1
    }

    /// The Protocol 1.0 pings in `bytes`, answered by the servos in 1.0 that hear the line (the only 1.0 the
    /// simulated servos understand: enough for a scan to recognise them).
    fn protocol1_pings(&mut self, bytes: &[u8]) -> Vec<Reply> {
        let mut replies = Vec::new();
        for (id, instruction) in protocol1::short_packets(bytes) {
            let answering: Vec<usize> = (0..self.servos.len())
                .filter(|&i| self.servos[i].id() == id && self.speaks_protocol1(i) && self.hears(i))
                .collect();
            for i in answering.into_iter().filter(|_| instruction == protocol1::PING) {
                if !self.faults.silences(id) {
                    let bytes = protocol1::ping_status(id, 0).to_vec();
                    replies.push(Reply { id, delay: self.servos[i].return_delay(), bytes });
                }
            }
        }
        replies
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
        self.faults.set(faults);
    }

    /// The faults injected.
    pub fn faults_mut(&mut self) -> &mut Faults {
        &mut self.faults.faults
    }

    /// Counts of faults injected so far.
    pub fn fault_stats(&self) -> FaultStats {
        self.faults.stats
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

    /// Moves a manual clock forward to `t_s` (never back) and runs the servos to it (no-op on a real clock).
    pub fn step_clock_to(&mut self, t_s: f64) {
        if let Clock::Manual(t) = &mut self.clock {
            *t = t.max(t_s);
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

    /// Runs every servo up to now. A Bus Watchdog fires only where its window ran out before the line was last
    /// read to its end: an instruction read later may have been waiting on the line while the server thread could
    /// not run, and a real servo would have heard it when it came.
    pub fn advance(&mut self) {
        let now = self.now();
        let heard_until = self.line_read.map_or(now, |t| t.min(now));
        for s in &mut self.servos {
            s.advance(now, heard_until);
        }
    }

    /// Tells the bus that its server read everything on the line `ago` before now (on a manual clock, nothing: its
    /// time is not the server's). A stalled server (no core for it, the bus locked by the world) thus never fires a
    /// servo's Bus Watchdog over instructions the controller sent in time; the simulator's timing is its own affair.
    pub fn line_read_until(&mut self, ago: Duration) {
        if matches!(self.clock, Clock::Real(_)) {
            self.line_read = Some((self.now() - ago.as_secs_f64()).max(0.0));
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

    /// Bytes from the controller as the servos hear them: mangled per the faults, framed by `decoder` (which keeps
    /// an unfinished packet for the next bytes; a bad frame is ignored, as a servo ignores an instruction with a bad
    /// CRC), and acted on. The statuses to send back, in bus order, already mangled.
    pub fn receive(&mut self, decoder: &mut Decoder, bytes: &mut Vec<u8>) -> Vec<Reply> {
        self.advance();
        self.faults.mangle(bytes);
        let mut replies = self.protocol1_pings(bytes);
        decoder.push(bytes);
        let packets: Vec<Packet> = decoder.by_ref().filter_map(Result::ok).collect();
        replies.extend(packets.iter().flat_map(|p| self.handle_packet(p)));
        for reply in &mut replies {
            self.faults.mangle(&mut reply.bytes);
        }
        replies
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
        let targets: Vec<usize> = targets.into_iter().filter(|&i| self.hears(i) && !self.speaks_protocol1(i)).collect();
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
        if self.faults.silences(servo.id()) {
            return None;
        }
        Some(servo.return_delay() + self.faults.extra_delay())
    }

    /// Drops and corrupts bytes in place per the fault spec (as on both directions of the line).
    pub fn mangle(&mut self, bytes: &mut Vec<u8>) {
        self.faults.mangle(bytes);
    }
}
