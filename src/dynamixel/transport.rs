//! The byte transport under the client: a serial port, a pseudo-terminal, or anything else that
//! moves bytes with a read deadline. The transport also keeps the time the client and the arm go by: the
//! machine's clock for a port, a simulated clock for a simulated line.

use std::io::{self, Read, Write};
use std::time::Instant;

use serialport::{ClearBuffer, SerialPort, TTYPort};

/// A half-duplex byte link to the bus.
pub trait Transport: Send {
    /// Sends every byte.
    fn send(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// Reads whatever is available into `buf`, waiting at most until `deadline`; `Ok(0)` means
    /// nothing arrived in time.
    fn receive(&mut self, buf: &mut [u8], deadline: Instant) -> io::Result<usize>;
    /// Throws away input received and not yet read.
    fn discard_input(&mut self) -> io::Result<()>;
    /// The line's baud rate as the port reports it (a pseudo-terminal reports whatever was set).
    fn baud(&self) -> io::Result<u32>;
    /// The time on this line's clock (the machine's, unless the line is simulated).
    fn now(&self) -> Instant {
        Instant::now()
    }
    /// Waits until `t` on this line's clock.
    fn sleep_until(&mut self, t: Instant) {
        std::thread::sleep(t.saturating_duration_since(Instant::now()));
    }
    /// Whether this line keeps the machine's time, so that waiting on it gives the core away (a simulated line
    /// only moves its clock: a real-time thread streaming on it would never sleep).
    fn real_time(&self) -> bool {
        true
    }
}

/// Implements [`Transport`] for serial-port types through their `SerialPort` methods.
macro_rules! serial_transport {
    ($($port:ty),*) => {$(
        impl Transport for $port {
            fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
                self.write_all(bytes)
            }
            fn receive(&mut self, buf: &mut [u8], deadline: Instant) -> io::Result<usize> {
                loop {
                    self.set_timeout(deadline.saturating_duration_since(Instant::now()))?;
                    match self.read(buf) {
                        Err(e) if matches!(e.kind(), io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock) => return Ok(0),
                        // A signal (Ctrl-C) woke the wait: the reply may still come, so wait on to the deadline.
                        Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                        other => return other,
                    }
                }
            }
            fn discard_input(&mut self) -> io::Result<()> {
                Ok(self.clear(ClearBuffer::Input)?)
            }
            fn baud(&self) -> io::Result<u32> {
                Ok(self.baud_rate()?)
            }
        }
    )*};
}

serial_transport!(Box<dyn SerialPort>, TTYPort);
