//! The pseudo-terminal server: a simulated bus served from a background thread on the device side of a
//! pseudo-terminal, which the controller opens like any serial port.

use std::io::{self, Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serialport::{SerialPort, TTYPort};

use super::bus::{SimBus, LINE_QUIET};
use crate::dynamixel::packet::Decoder;
use crate::priority;

impl SimBus {
    /// Serves this bus on a new pseudo-terminal from a background thread.
    pub fn spawn(self) -> io::Result<SimHandle> {
        let (master, slave) = TTYPort::pair().map_err(io::Error::from)?;
        let path = slave.name().ok_or_else(|| io::Error::other("pseudo-terminal has no name"))?;
        let bus = Arc::new(Mutex::new(self));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (bus, stop) = (Arc::clone(&bus), Arc::clone(&stop));
            std::thread::Builder::new().name("sim-servos".into()).spawn(move || {
                // Real servos answer on time however busy the controller's computer is, so the simulated ones
                // must not wait for a core behind other processes.
                priority::raise(priority::SIMULATOR_FIFO);
                serve(master, &bus, &stop)
            })?
        };
        Ok(SimHandle { bus, stop, thread: Some(thread), path, _slave: slave })
    }
}

fn lock(bus: &Mutex<SimBus>) -> MutexGuard<'_, SimBus> {
    bus.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The server loop: bytes in from the master side, replies out, until `stop`.
fn serve(mut master: TTYPort, bus: &Mutex<SimBus>, stop: &AtomicBool) {
    let mut decoder = Decoder::new();
    let mut buf = [0u8; 1024];
    let mut inbound = Vec::with_capacity(1024);
    // A short poll keeps the watchdog and the clock moving when the line is idle, and tells when it went quiet.
    let _ = master.set_timeout(LINE_QUIET);
    while !stop.load(Ordering::Relaxed) {
        let n = match master.read(&mut buf) {
            Ok(n) => n,
            Err(e) if e.kind() == io::ErrorKind::TimedOut => 0,
            Err(_) => {
                std::thread::sleep(Duration::from_millis(1));
                0
            }
        };
        // Less than a buffer: the line was read to its end now, whenever this thread next gets the bus.
        let drained = (n < buf.len()).then(Instant::now);
        if n == 0 && decoder.pending() > 0 {
            // Quiet for a poll with a packet unfinished: a servo drops it.
            decoder.clear();
        }
        inbound.clear();
        inbound.extend_from_slice(&buf[..n]);
        // The rate the controller set on its end: the terminal's settings are shared by both ends.
        let line_baud = if n > 0 { master.baud_rate().ok() } else { None };
        let mut bus = lock(bus);
        if line_baud.is_some() {
            bus.set_line_baud(line_baud);
        }
        let replies = bus.receive(&mut decoder, &mut inbound);
        if let Some(at) = drained {
            bus.line_read_until(at.elapsed());
        }
        drop(bus);
        // Replies due at once go out in one write, as they would follow each other on a real bus.
        let mut outbound = Vec::new();
        for r in replies {
            if !r.delay.is_zero() {
                if master.write_all(&outbound).is_err() {
                    break;
                }
                outbound.clear();
                std::thread::sleep(r.delay);
            }
            outbound.extend_from_slice(&r.bytes);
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
