//! An in-memory line to a simulated bus, for tests of the client and the arm that must be fast and repeatable:
//! the controller's instruction bytes go straight to the bus's device side and the servos' status bytes come back,
//! with the bus's faults applied as on the pseudo-terminal, all on the bus's manual clock.
//!
//! Time is the bus's. Sending moves the clock by the bytes' wire time (10 bits a byte at the link's baud); a
//! status arrives after its servo's return delay (and any injected delay) and its own wire time, after the status
//! before it; waiting for input moves the clock to the next status's arrival, or to the deadline if none comes in
//! time; [`Transport::sleep_until`] moves it to the time asked. Nothing depends on the machine's speed: the same
//! calls give the same bytes at the same bus times. A test can move the clock itself ([`MemoryBus::advance`],
//! [`MemoryBus::run_until`]) and have things happen at given bus times ([`MemoryBus::at`], [`MemoryBus::every`]):
//! a servo fault in the middle of a stream, or the world stepped against the servos.
//!
//! Simplifications against a serial line: a status arrives whole (at its last byte), and discarding input drops
//! the statuses that have wholly arrived.

use std::collections::VecDeque;
use std::io;
use std::ops::{Deref, DerefMut};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use super::bus::{SimBus, LINE_QUIET};
use crate::dynamixel::packet::Decoder;
use crate::dynamixel::Transport;

/// Bits on the wire per byte: start, 8 data, stop.
const BITS_PER_BYTE: f64 = 10.0;

/// The clock step of [`MemoryBus::run_until`].
const RUN_STEP_S: f64 = 0.001;

/// Something to do to the bus at a bus time, once or every period.
struct Event {
    at_s: f64,
    every_s: Option<f64>,
    action: Box<dyn FnMut(&mut SimBus) + Send>,
}

/// The bus and what is scheduled on it.
struct Shared {
    bus: SimBus,
    events: Vec<Event>,
}

impl Shared {
    /// Runs the clock forward to `t_s` (never back), doing the events due on the way at their times, in time
    /// order (ties in the order they were scheduled).
    fn run_to(&mut self, t_s: f64) {
        loop {
            let next = self
                .events
                .iter()
                .enumerate()
                .filter(|(_, e)| e.at_s <= t_s)
                .min_by(|a, b| a.1.at_s.total_cmp(&b.1.at_s));
            let Some((i, _)) = next else { break };
            let Shared { bus, events } = self;
            let event = &mut events[i];
            bus.step_clock_to(event.at_s);
            (event.action)(bus);
            match event.every_s {
                Some(period) => event.at_s += period,
                None => drop(events.remove(i)),
            }
        }
        self.bus.step_clock_to(t_s);
    }
}

/// A simulated bus on its manual clock, shared by the test and the [`MemoryLink`]s it opens: the test's view.
#[derive(Clone)]
pub struct MemoryBus(Arc<Mutex<Shared>>);

/// The bus, locked for inspection or changes (the clock does not move while it is held).
pub struct BusGuard<'a>(MutexGuard<'a, Shared>);

impl Deref for BusGuard<'_> {
    type Target = SimBus;
    fn deref(&self) -> &SimBus {
        &self.0.bus
    }
}

impl DerefMut for BusGuard<'_> {
    fn deref_mut(&mut self) -> &mut SimBus {
        &mut self.0.bus
    }
}

impl MemoryBus {
    /// `bus` switched to a manual clock at 0 s, for in-memory links.
    pub fn new(bus: SimBus) -> Self {
        MemoryBus(Arc::new(Mutex::new(Shared { bus: bus.with_manual_clock(), events: Vec::new() })))
    }

    fn shared(&self) -> MutexGuard<'_, Shared> {
        self.0.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// The controller's end of a line at `baud` (which sets the wire time of every byte).
    pub fn open(&self, baud: u32) -> MemoryLink {
        MemoryLink {
            bus: self.clone(),
            wire_s_per_byte: BITS_PER_BYTE / f64::from(baud.max(1)),
            baud,
            epoch: Instant::now(),
            decoder: Decoder::new(),
            inbound: VecDeque::new(),
            last_instruction_s: 0.0,
            line_free_s: 0.0,
        }
    }

    /// The bus, locked.
    pub fn lock(&self) -> BusGuard<'_> {
        BusGuard(self.shared())
    }

    /// Bus time, seconds.
    pub fn now_s(&self) -> f64 {
        self.shared().bus.now()
    }

    /// Runs the clock forward by `dt`, doing the events due on the way.
    pub fn advance(&self, dt: Duration) {
        let mut shared = self.shared();
        let t = shared.bus.now() + dt.as_secs_f64();
        shared.run_to(t);
    }

    /// Runs the clock forward in 1 ms steps until `done` holds or `limit` has passed; whether it held.
    pub fn run_until(&self, limit: Duration, mut done: impl FnMut(&SimBus) -> bool) -> bool {
        let mut shared = self.shared();
        let end = shared.bus.now() + limit.as_secs_f64();
        loop {
            if done(&shared.bus) {
                return true;
            }
            let now = shared.bus.now();
            if now >= end {
                return false;
            }
            shared.run_to((now + RUN_STEP_S).min(end));
        }
    }

    /// Does `action` to the bus when the clock reaches `t_s` (at once, the next time the clock moves, if it is
    /// already past).
    pub fn at(&self, t_s: f64, action: impl FnOnce(&mut SimBus) + Send + 'static) {
        let mut action = Some(action);
        let action = Box::new(move |bus: &mut SimBus| {
            if let Some(f) = action.take() {
                f(bus);
            }
        });
        self.shared().events.push(Event { at_s: t_s, every_s: None, action });
    }

    /// Does `action` to the bus every `period` of bus time from now on (e.g. stepping a world against the servos).
    ///
    /// # Panics
    /// If `period` is zero.
    pub fn every(&self, period: Duration, action: impl FnMut(&mut SimBus) + Send + 'static) {
        assert!(!period.is_zero(), "a periodic event needs a period");
        let mut shared = self.shared();
        let at_s = shared.bus.now() + period.as_secs_f64();
        shared.events.push(Event { at_s, every_s: Some(period.as_secs_f64()), action: Box::new(action) });
    }
}

/// The controller's end of an in-memory line to a [`MemoryBus`]: a [`Transport`] whose clock is the bus's.
pub struct MemoryLink {
    bus: MemoryBus,
    baud: u32,
    wire_s_per_byte: f64,
    /// The instant that stands for bus time 0 on the [`Transport`] clock.
    epoch: Instant,
    /// The servos' framing of the bytes they hear (a partial packet waits here for the rest).
    decoder: Decoder,
    /// Statuses on their way: arrival (bus time, s) and what is left of their bytes, in order.
    inbound: VecDeque<(f64, Vec<u8>)>,
    /// When the last instruction byte reached the servos (bus time, s).
    last_instruction_s: f64,
    /// When the statuses already under way have all been sent (bus time, s).
    line_free_s: f64,
}

impl MemoryLink {
    /// The bus behind this line.
    pub fn bus(&self) -> &MemoryBus {
        &self.bus
    }

    fn wire_s(&self, bytes: usize) -> f64 {
        bytes as f64 * self.wire_s_per_byte
    }

    /// Bus time (s) of an instant on this line's clock. One nanosecond is added so that after running the clock
    /// to it, [`Transport::now`] is not before the instant (the conversion may round down).
    fn bus_time(&self, t: Instant) -> f64 {
        t.saturating_duration_since(self.epoch).as_secs_f64() + 1e-9
    }
}

impl Transport for MemoryLink {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        let mut shared = self.bus.shared();
        let now = shared.bus.now();
        if self.decoder.pending() > 0 && now - self.last_instruction_s >= LINE_QUIET.as_secs_f64() {
            self.decoder.clear();
        }
        let heard = now + self.wire_s(bytes.len());
        shared.run_to(heard);
        self.last_instruction_s = heard;
        let mut bytes = bytes.to_vec();
        for reply in shared.bus.receive(&mut self.decoder, &mut bytes) {
            let start = heard.max(self.line_free_s) + reply.delay.as_secs_f64();
            self.line_free_s = start + self.wire_s(reply.bytes.len());
            if !reply.bytes.is_empty() {
                self.inbound.push_back((self.line_free_s, reply.bytes));
            }
        }
        Ok(())
    }

    fn receive(&mut self, buf: &mut [u8], deadline: Instant) -> io::Result<usize> {
        let deadline_s = self.bus_time(deadline);
        let mut shared = self.bus.shared();
        let now = shared.bus.now();
        match self.inbound.front_mut() {
            Some((at, bytes)) if *at <= deadline_s.max(now) => {
                shared.run_to(*at);
                let n = bytes.len().min(buf.len());
                buf[..n].copy_from_slice(&bytes[..n]);
                bytes.drain(..n);
                if bytes.is_empty() {
                    self.inbound.pop_front();
                }
                Ok(n)
            }
            _ => {
                shared.run_to(deadline_s);
                Ok(0)
            }
        }
    }

    fn discard_input(&mut self) -> io::Result<()> {
        let now = self.bus.now_s();
        self.inbound.retain(|(at, _)| *at > now);
        Ok(())
    }

    fn baud(&self) -> io::Result<u32> {
        Ok(self.baud)
    }

    fn now(&self) -> Instant {
        self.epoch + Duration::from_secs_f64(self.bus.now_s())
    }

    fn sleep_until(&mut self, t: Instant) {
        let t_s = self.bus_time(t);
        self.bus.shared().run_to(t_s);
    }

    fn real_time(&self) -> bool {
        false
    }
}
