//! The bus master: instructions out, status packets in, with computed reply timeouts, retries
//! for reads, and errors that name the servo.
//!
//! # Reply timeouts
//! A reply is awaited for
//! `bits(tx + replies) / baud + n_replies * return_delay + margin`, where every byte costs 10
//! bits on the wire (start, 8 data, stop), a status is 11 bytes plus its data (plus a third for
//! worst-case stuffing), and a sync or bulk read waits for one status per servo, each after that
//! servo's Return Delay Time. The margin (default 3 ms) covers what the wire time does not: the
//! servo's processing, the OS scheduler, and the USB-serial adapter's latency (a U2D2/FTDI with
//! its latency timer at 1 ms delivers within 1-2 ms). At 1 Mbps with return delay 0 a 5-servo
//! sync read of 4 bytes is thus ~3.9 ms, not the official SDK's flat 34 ms per reply.
//!
//! # Retries
//! Reads (ping, read, sync read, bulk read) that time out, arrive corrupted, come from the
//! wrong ID or report a CRC error are retried up to `read_retries` times (default 2): reading
//! twice changes nothing. Writes with a status are not retried unless `retry_writes` is set:
//! a lost status does not mean a lost write. After a retried exchange succeeds, the client waits one more reply
//! time and throws away what comes: the reply it took may have been the earlier attempt's, late, and the retry's
//! own would otherwise be taken for the answer to the next request. Sync Write and Bulk Write get no status at all;
//! a sync write of goal positions is idempotent (the same goal twice is the same goal), so a
//! streaming loop simply sends the next one. Reg Write, Action, Reboot, Factory Reset and Clear
//! are never retried.

use std::fmt;
use std::io;
use std::time::{Duration, Instant};

use super::control_table::{HardwareErrors, Register, HARDWARE_ERROR_STATUS};
use super::packet::{self, Decoder, ErrorCode, FactoryReset, FrameError, StatusPacket, BROADCAST_ID, MAX_ID};
use super::transport::Transport;

/// Bytes of a status packet besides its data: header 4, ID, LEN 2, INST, ERR, CRC 2.
pub const STATUS_OVERHEAD: usize = 11;

/// How the client talks to the bus.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClientConfig {
    /// Baud rate used to compute timeouts (a pseudo-terminal has none of its own).
    pub baud: u32,
    /// Slack added to every computed timeout (default 3 ms, see the module docs).
    pub margin: Duration,
    /// Extra attempts for a read that failed in transit (default 2).
    pub read_retries: u32,
    /// Also retry plain Writes (default false).
    pub retry_writes: bool,
    /// The servos' Return Delay Time (factory 500 us; fast loops set the servos to 0).
    pub return_delay: Duration,
    /// The servos' Status Return Level: 0 ping only, 1 ping and reads, 2 everything (factory).
    pub status_return_level: u8,
}

impl Default for ClientConfig {
    fn default() -> Self {
        ClientConfig {
            baud: 1_000_000,
            margin: Duration::from_millis(3),
            read_retries: 2,
            retry_writes: false,
            return_delay: Duration::from_micros(500),
            status_return_level: 2,
        }
    }
}

/// Counters of what the client has seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ClientStats {
    /// Instruction packets sent (retries included).
    pub transactions: u64,
    /// Attempts repeated after a failure in transit.
    pub retries: u64,
    /// Replies that did not come in time.
    pub timeouts: u64,
    /// Frames thrown away for a bad CRC or length.
    pub frame_errors: u64,
    /// Second statuses from a servo already heard in an exchange (late replies of an earlier attempt), ignored.
    pub stragglers: u64,
}

/// A servo's answer to Ping.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PingInfo {
    /// The servo's ID.
    pub id: u8,
    /// Model number (1020 for an XM430-W350).
    pub model: u16,
    /// Firmware version.
    pub firmware: u8,
    /// The status carried the Alert bit (read Hardware Error Status).
    pub alert: bool,
}

/// What went wrong on the bus. `context` describes the operation, e.g.
/// `sync read of 4 bytes at 132 from ids [11, 12, 13, 14, 15]`.
#[derive(Debug)]
pub enum Error {
    /// The transport failed.
    Io {
        /// The operation.
        context: String,
        /// The transport's error.
        source: io::Error,
    },
    /// No valid status from these servos before the timeout.
    NoStatus {
        /// The silent servos.
        ids: Vec<u8>,
        /// The timeout that passed.
        waited: Duration,
        /// The operation.
        context: String,
    },
    /// Servos whose status was missing while corrupted frames arrived.
    Corrupt {
        /// The servos with no valid status.
        ids: Vec<u8>,
        /// The last framing error seen.
        frame: FrameError,
        /// The operation.
        context: String,
    },
    /// A status came from a servo that was not expected (at this point).
    UnexpectedId {
        /// The servo whose status was due.
        expected: u8,
        /// The servo that answered.
        got: u8,
        /// The operation.
        context: String,
    },
    /// A servo answered with an error code.
    Servo {
        /// The servo.
        id: u8,
        /// Its error code.
        code: ErrorCode,
        /// The status also carried the Alert bit.
        alert: bool,
        /// The operation.
        context: String,
    },
    /// A servo's status carried the Alert bit: it has a hardware error; read Hardware Error
    /// Status (70, see [`Client::hardware_errors`]) and reboot it.
    Alert {
        /// The servo.
        id: u8,
        /// The operation.
        context: String,
    },
    /// A status of the wrong shape (e.g. a data length other than requested).
    Malformed {
        /// The servo.
        id: u8,
        /// What was wrong.
        detail: String,
        /// The operation.
        context: String,
    },
    /// The caller's arguments cannot make a valid packet.
    InvalidArgument(String),
}

fn id_list(ids: &[u8]) -> String {
    let s: Vec<String> = ids.iter().map(u8::to_string).collect();
    s.join(", ")
}

fn servos(ids: &[u8]) -> String {
    format!("{} {}", if ids.len() == 1 { "servo" } else { "servos" }, id_list(ids))
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Io { context, source } => write!(f, "bus I/O error: {source} ({context})"),
            Error::NoStatus { ids, waited, context } => {
                write!(f, "no status from {} within {:.1} ms ({context})", servos(ids), waited.as_secs_f64() * 1e3)
            }
            Error::Corrupt { ids, frame, context } => {
                write!(f, "corrupted status from {}: {frame} ({context})", servos(ids))
            }
            Error::UnexpectedId { expected, got, context } => {
                write!(f, "status from servo {got} where servo {expected} was due ({context})")
            }
            Error::Servo { id, code, alert, context } => {
                let alert = if *alert { ", and its alert bit is set (hardware error)" } else { "" };
                write!(f, "servo {id} reports {code}{alert} ({context})")
            }
            Error::Alert { id, context } => write!(
                f,
                "servo {id} raised its alert bit: hardware error, read Hardware Error Status (70) ({context})"
            ),
            Error::Malformed { id, detail, context } => {
                write!(f, "malformed status from servo {id}: {detail} ({context})")
            }
            Error::InvalidArgument(s) => write!(f, "invalid bus request: {s}"),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Io { source, .. } => Some(source),
            Error::Corrupt { frame, .. } => Some(frame),
            _ => None,
        }
    }
}

impl Error {
    /// Whether another attempt may succeed (a failure in transit, not a servo's refusal).
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            Error::NoStatus { .. }
                | Error::Corrupt { .. }
                | Error::UnexpectedId { .. }
                | Error::Malformed { .. }
                | Error::Servo { code: ErrorCode::Crc, .. }
        )
    }
}

/// An operation, described for error messages (formatted only when something fails).
#[derive(Clone, Copy)]
enum Op<'a> {
    Ping(u8),
    Scan,
    Read { id: u8, addr: u16, len: u16 },
    Write { kind: &'static str, id: u8, addr: u16, len: usize },
    Plain { kind: &'static str, id: u8 },
    SyncRead { addr: u16, len: u16, ids: &'a [u8] },
    BulkRead(&'a [(u8, u16, u16)]),
}

impl fmt::Display for Op<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Op::Ping(id) => write!(f, "ping of servo {id}"),
            Op::Scan => f.write_str("broadcast ping"),
            Op::Read { id, addr, len } => {
                write!(f, "read of {len} bytes at {addr} from servo {id}")
            }
            Op::Write { kind, id, addr, len } => write!(f, "{kind} of {len} bytes at {addr} to servo {id}"),
            Op::Plain { kind, id } => write!(f, "{kind} of servo {id}"),
            Op::SyncRead { addr, len, ids } => {
                write!(f, "sync read of {len} bytes at {addr} from ids [{}]", id_list(ids))
            }
            Op::BulkRead(items) => {
                let s: Vec<String> = items.iter().map(|(id, a, n)| format!("{id}: {n} bytes at {a}")).collect();
                write!(f, "bulk read of [{}]", s.join(", "))
            }
        }
    }
}

/// How one exchange treats replies.
struct Expect<'a> {
    /// Servos expected to answer, in reply order.
    ids: &'a [u8],
    /// Data bytes each reply must carry, by index into `ids` (`None`: any).
    len: &'a dyn Fn(usize) -> Option<usize>,
    /// Total data bytes expected, for the timeout.
    param_bytes: usize,
    /// Accept the Alert bit without failing (ping, reboot, reading Hardware Error Status).
    alert_ok: bool,
    /// Fail on a status from an ID not due (off for a scan).
    strict: bool,
}

/// The Dynamixel bus master over a [`Transport`].
///
/// ```
/// use sorter::dynamixel::{control_table as ct, Client, ClientConfig};
/// use sorter::sim::servos::SimBus;
/// use std::time::Duration;
///
/// // Five simulated XM430-W350s (ids 11..15) behind a pseudo-terminal, opened like any serial port.
/// let sim = SimBus::default().spawn()?;
/// // A wide reply margin: the simulator shares the machine with everything else running.
/// let config = ClientConfig { margin: Duration::from_millis(50), ..ClientConfig::default() };
/// let mut client = Client::new(sim.open(config.baud)?, config);
///
/// let servo = client.ping(11)?;
/// assert_eq!((servo.id, servo.model), (11, 1020));
/// assert_eq!(client.read_register(11, &ct::RETURN_DELAY_TIME)?, 250); // factory: 500 us
/// // One sync read for all five: every servo rests at raw 2048 (0 rad).
/// let positions = client.sync_read_i32(ct::PRESENT_POSITION.address, &[11, 12, 13, 14, 15])?;
/// assert_eq!(positions, [2048; 5]);
/// // A silent id is named in the error.
/// let silent = client.ping(42).unwrap_err();
/// assert!(silent.to_string().contains("no status from servo 42"), "{silent}");
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct Client<T: Transport> {
    port: T,
    config: ClientConfig,
    tx: Vec<u8>,
    rx: [u8; 512],
    decoder: Decoder,
    stats: ClientStats,
    last_deadline: Instant,
    /// The last exchange failed, so late or stray bytes may be waiting.
    dirty: bool,
}

impl<T: Transport> Client<T> {
    /// A client over `port` with `config`.
    pub fn new(port: T, config: ClientConfig) -> Self {
        Client {
            last_deadline: port.now(),
            port,
            config,
            tx: Vec::with_capacity(256),
            rx: [0; 512],
            decoder: Decoder::new(),
            stats: ClientStats::default(),
            dirty: true,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    /// Changes the configuration (e.g. after setting the servos' return delay to 0).
    pub fn config_mut(&mut self) -> &mut ClientConfig {
        &mut self.config
    }

    /// What the client has seen so far.
    pub fn stats(&self) -> ClientStats {
        self.stats
    }

    /// The transport.
    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.port
    }

    /// The time on the transport's clock (see [`Transport::now`]).
    pub fn now(&self) -> Instant {
        self.port.now()
    }

    /// Waits until `t` on the transport's clock.
    pub fn sleep_until(&mut self, t: Instant) {
        self.port.sleep_until(t);
    }

    /// The wait for `replies` statuses carrying `param_bytes` data bytes in all, after sending
    /// `tx_bytes` (see the module docs for the formula).
    pub fn reply_timeout(&self, tx_bytes: usize, replies: usize, param_bytes: usize) -> Duration {
        let rx_bytes = replies * STATUS_OVERHEAD + param_bytes + param_bytes / 3;
        let bits = 10 * (tx_bytes + rx_bytes) as u64;
        let wire = Duration::from_nanos(bits * 1_000_000_000 / u64::from(self.config.baud.max(1)));
        wire + self.config.return_delay * replies as u32 + self.config.margin
    }

    fn send(&mut self, op: Op<'_>) -> Result<(), Error> {
        self.stats.transactions += 1;
        self.port.send(&self.tx).map_err(|source| Error::Io { context: op.to_string(), source })
    }

    /// Sends `self.tx` and collects the expected statuses, handing each one's data to `on_reply`; a failure
    /// leaves the line marked dirty so the next exchange first discards what may still arrive.
    fn exchange(
        &mut self,
        op: Op<'_>,
        expect: &Expect<'_>,
        on_reply: &mut dyn FnMut(usize, &StatusPacket<'_>),
    ) -> Result<(), Error> {
        let result = self.exchange_once(op, expect, on_reply);
        self.dirty |= result.is_err();
        result
    }

    /// One exchange: send, then collect statuses until all came or the deadline passed.
    fn exchange_once(
        &mut self,
        op: Op<'_>,
        expect: &Expect<'_>,
        on_reply: &mut dyn FnMut(usize, &StatusPacket<'_>),
    ) -> Result<(), Error> {
        let io_err = |source| Error::Io { context: op.to_string(), source };
        self.decoder.clear();
        // Stale input (late replies) exists only after an exchange that failed; skip the syscall otherwise.
        if self.dirty {
            self.port.discard_input().map_err(io_err)?;
            self.dirty = false;
        }
        self.send(op)?;
        let timeout = self.reply_timeout(self.tx.len(), expect.ids.len(), expect.param_bytes);
        let deadline = self.port.now() + timeout;
        self.last_deadline = deadline;
        let mut next = 0;
        let mut missing = Vec::new();
        let mut frame = None;
        let mut alert = None;
        while next < expect.ids.len() {
            let n = self.port.receive(&mut self.rx, deadline).map_err(io_err)?;
            if n == 0 && self.port.now() >= deadline {
                break;
            }
            self.decoder.push(&self.rx[..n]);
            while let Some(item) = self.decoder.next_packet() {
                let packet = match item {
                    Ok(p) => p,
                    Err(e) => {
                        self.stats.frame_errors += 1;
                        frame = Some(e);
                        continue;
                    }
                };
                // Instruction packets (an echo on a shared line) are not for us.
                let Some(status) = packet.status() else {
                    continue;
                };
                let Some(k) = expect.ids[next..].iter().position(|&id| id == status.id) else {
                    // A second status from a servo already heard: the late reply of an exchange that timed out
                    // (its retry is this one). Taking it for a confused bus would fail every retry in turn.
                    if expect.ids[..next].contains(&status.id) {
                        self.stats.stragglers += 1;
                        continue;
                    }
                    if expect.strict {
                        let expected = expect.ids.get(next).copied().unwrap_or(status.id);
                        return Err(Error::UnexpectedId { expected, got: status.id, context: op.to_string() });
                    }
                    continue;
                };
                missing.extend_from_slice(&expect.ids[next..next + k]);
                let index = next + k;
                next = index + 1;
                if let Some(code) = status.error.code() {
                    let (id, alert) = (status.id, status.error.alert());
                    return Err(Error::Servo { id, code, alert, context: op.to_string() });
                }
                if let Some(want) = (expect.len)(index).filter(|&w| w != status.params.len()) {
                    return Err(Error::Malformed {
                        id: status.id,
                        detail: format!("{} data bytes where {want} were requested", status.params.len()),
                        context: op.to_string(),
                    });
                }
                if status.error.alert() && !expect.alert_ok {
                    alert.get_or_insert(status.id);
                }
                on_reply(index, &status);
            }
        }
        missing.extend_from_slice(&expect.ids[next..]);
        if !expect.strict {
            return Ok(());
        }
        if !missing.is_empty() {
            self.stats.timeouts += 1;
            return Err(match frame {
                Some(frame) => Error::Corrupt { ids: missing, frame, context: op.to_string() },
                None => Error::NoStatus { ids: missing, waited: timeout, context: op.to_string() },
            });
        }
        match alert {
            Some(id) => Err(Error::Alert { id, context: op.to_string() }),
            None => Ok(()),
        }
    }

    /// [`exchange`](Self::exchange) with up to `retries` more attempts after transient failures,
    /// letting the previous attempt's stragglers drain first.
    fn exchange_retrying(
        &mut self,
        op: Op<'_>,
        retries: u32,
        expect: &Expect<'_>,
        on_reply: &mut dyn FnMut(usize, &StatusPacket<'_>),
    ) -> Result<(), Error> {
        let mut attempt = 0;
        loop {
            match self.exchange(op, expect, on_reply) {
                Err(e) if e.is_transient() && attempt < retries => {
                    attempt += 1;
                    self.stats.retries += 1;
                    self.drain_until(self.last_deadline);
                }
                other => {
                    if attempt > 0 {
                        self.settle(self.reply_timeout(self.tx.len(), expect.ids.len(), expect.param_bytes));
                    }
                    return other;
                }
            }
        }
    }

    /// After an exchange that was asked again: the late reply to an earlier attempt may have answered the retry,
    /// and then the retry's own reply is still on its way, indistinguishable from the answer to whatever is asked
    /// next. Waits one more reply time and throws away what comes, and the next exchange starts by discarding.
    fn settle(&mut self, timeout: Duration) {
        self.drain_until(Instant::now() + timeout);
        self.dirty = true;
    }

    /// Reads and throws away input until `deadline`, so late replies do not pollute a retry.
    fn drain_until(&mut self, deadline: Instant) {
        while self.port.now() < deadline {
            if self.port.receive(&mut self.rx, deadline).is_err() {
                break;
            }
        }
    }

    fn replies_expected(&self, id: u8, level: u8) -> bool {
        id != BROADCAST_ID && self.config.status_return_level >= level
    }

    /// Sends `self.tx` to `id` and waits for its empty status when the return level says one comes.
    fn command(&mut self, op: Op<'_>, id: u8, retries: u32, alert_ok: bool) -> Result<(), Error> {
        if !self.replies_expected(id, 2) {
            return self.send(op);
        }
        let expect = Expect { ids: &[id], len: &|_| Some(0), param_bytes: 0, alert_ok, strict: true };
        self.exchange_retrying(op, retries, &expect, &mut |_, _| {})
    }

    /// Pings `id`: its model number and firmware. A status with the Alert bit still answers.
    pub fn ping(&mut self, id: u8) -> Result<PingInfo, Error> {
        self.tx.clear();
        packet::ping(&mut self.tx, id);
        let mut info = None;
        let expect = Expect { ids: &[id], len: &|_| Some(3), param_bytes: 3, alert_ok: true, strict: true };
        self.exchange_retrying(Op::Ping(id), self.config.read_retries, &expect, &mut |_, s| {
            info = Some(ping_info(s));
        })?;
        Ok(info.expect("exchange succeeded without the reply"))
    }

    /// Broadcast ping: every servo that answers before the computed timeout (all 253 possible
    /// IDs, each after its return delay), in ID order.
    pub fn scan(&mut self) -> Result<Vec<PingInfo>, Error> {
        self.tx.clear();
        packet::ping(&mut self.tx, BROADCAST_ID);
        let all: Vec<u8> = (0..=MAX_ID).collect();
        let mut found = Vec::new();
        let expect = Expect { ids: &all, len: &|_| Some(3), param_bytes: 3 * all.len(), alert_ok: true, strict: false };
        self.exchange(Op::Scan, &expect, &mut |_, s| found.push(ping_info(s)))?;
        Ok(found)
    }

    /// Reads `buf.len()` bytes at `addr` from `id` into `buf`.
    pub fn read_into(&mut self, id: u8, addr: u16, buf: &mut [u8]) -> Result<(), Error> {
        let len = u16::try_from(buf.len()).map_err(|_| Error::InvalidArgument("read too long".into()))?;
        if id == BROADCAST_ID {
            return Err(Error::InvalidArgument("a broadcast Read gets no reply; use sync_read".into()));
        }
        self.tx.clear();
        packet::read(&mut self.tx, id, addr, len);
        let n = buf.len();
        let expect = Expect { ids: &[id], len: &|_| Some(n), param_bytes: n, alert_ok: false, strict: true };
        let op = Op::Read { id, addr, len };
        self.exchange_retrying(op, self.config.read_retries, &expect, &mut |_, s| buf.copy_from_slice(s.params))
    }

    /// Reads `len` bytes at `addr` from `id`.
    pub fn read(&mut self, id: u8, addr: u16, len: u16) -> Result<Vec<u8>, Error> {
        let mut buf = vec![0; usize::from(len)];
        self.read_into(id, addr, &mut buf)?;
        Ok(buf)
    }

    /// Reads one byte.
    pub fn read_u8(&mut self, id: u8, addr: u16) -> Result<u8, Error> {
        let mut b = [0; 1];
        self.read_into(id, addr, &mut b)?;
        Ok(b[0])
    }

    /// Reads a little-endian u16.
    pub fn read_u16(&mut self, id: u8, addr: u16) -> Result<u16, Error> {
        let mut b = [0; 2];
        self.read_into(id, addr, &mut b)?;
        Ok(u16::from_le_bytes(b))
    }

    /// Reads a little-endian u32.
    pub fn read_u32(&mut self, id: u8, addr: u16) -> Result<u32, Error> {
        let mut b = [0; 4];
        self.read_into(id, addr, &mut b)?;
        Ok(u32::from_le_bytes(b))
    }

    /// Reads a register, sign-extended if it is signed.
    pub fn read_register(&mut self, id: u8, reg: &Register) -> Result<i64, Error> {
        let mut b = [0; 4];
        self.read_into(id, reg.address, &mut b[..usize::from(reg.size)])?;
        Ok(reg.decode(&b))
    }

    /// Reads Hardware Error Status (70), accepting the Alert bit that comes with it.
    pub fn hardware_errors(&mut self, id: u8) -> Result<HardwareErrors, Error> {
        self.tx.clear();
        packet::read(&mut self.tx, id, HARDWARE_ERROR_STATUS.address, 1);
        let mut bits = 0;
        let expect = Expect { ids: &[id], len: &|_| Some(1), param_bytes: 1, alert_ok: true, strict: true };
        let op = Op::Read { id, addr: HARDWARE_ERROR_STATUS.address, len: 1 };
        self.exchange_retrying(op, self.config.read_retries, &expect, &mut |_, s| bits = s.params[0])?;
        Ok(HardwareErrors(bits))
    }

    /// Writes `data` at `addr` on `id` (broadcast allowed: no status then).
    pub fn write(&mut self, id: u8, addr: u16, data: &[u8]) -> Result<(), Error> {
        self.tx.clear();
        packet::write(&mut self.tx, id, addr, data);
        let retries = if self.config.retry_writes { self.config.read_retries } else { 0 };
        self.command(Op::Write { kind: "write", id, addr, len: data.len() }, id, retries, false)
    }

    /// Writes one byte.
    pub fn write_u8(&mut self, id: u8, addr: u16, value: u8) -> Result<(), Error> {
        self.write(id, addr, &[value])
    }

    /// Writes a little-endian u16.
    pub fn write_u16(&mut self, id: u8, addr: u16, value: u16) -> Result<(), Error> {
        self.write(id, addr, &value.to_le_bytes())
    }

    /// Writes a little-endian u32.
    pub fn write_u32(&mut self, id: u8, addr: u16, value: u32) -> Result<(), Error> {
        self.write(id, addr, &value.to_le_bytes())
    }

    /// Writes a register (value truncated to its size).
    pub fn write_register(&mut self, id: u8, reg: &Register, value: i64) -> Result<(), Error> {
        let (bytes, n) = reg.encode(value);
        self.write(id, reg.address, &bytes[..n])
    }

    /// Registers a write on `id`, applied by [`action`](Self::action).
    pub fn reg_write(&mut self, id: u8, addr: u16, data: &[u8]) -> Result<(), Error> {
        self.tx.clear();
        packet::reg_write(&mut self.tx, id, addr, data);
        self.command(Op::Write { kind: "reg write", id, addr, len: data.len() }, id, 0, false)
    }

    /// Applies registered writes (broadcast applies them on every servo at once).
    pub fn action(&mut self, id: u8) -> Result<(), Error> {
        self.tx.clear();
        packet::action(&mut self.tx, id);
        self.command(Op::Plain { kind: "action", id }, id, 0, false)
    }

    /// Reboots `id` (clears a hardware error; the status may carry the Alert bit).
    pub fn reboot(&mut self, id: u8) -> Result<(), Error> {
        self.tx.clear();
        packet::reboot(&mut self.tx, id);
        self.command(Op::Plain { kind: "reboot", id }, id, 0, true)
    }

    /// Factory-resets `id`, keeping what `mode` says.
    pub fn factory_reset(&mut self, id: u8, mode: FactoryReset) -> Result<(), Error> {
        self.tx.clear();
        packet::factory_reset(&mut self.tx, id, mode);
        self.command(Op::Plain { kind: "factory reset", id }, id, 0, true)
    }

    /// Clears the multi-turn count of `id`.
    pub fn clear_multi_turn(&mut self, id: u8) -> Result<(), Error> {
        self.tx.clear();
        packet::clear_multi_turn(&mut self.tx, id);
        self.command(Op::Plain { kind: "clear", id }, id, 0, false)
    }

    /// Sync Read of `len` bytes at `addr` from `ids` into `out` (`len` bytes per id, in the
    /// order of `ids`). Every servo must answer; a silent one is named in the error. A retry
    /// re-asks only the servos whose status was lost.
    pub fn sync_read_into(&mut self, addr: u16, len: u16, ids: &[u8], out: &mut [u8]) -> Result<(), Error> {
        let n = usize::from(len);
        if ids.is_empty() || ids.len() > 253 || out.len() != n * ids.len() {
            return Err(Error::InvalidArgument(format!(
                "sync read of {n} bytes from {} servos needs a {} byte buffer, got {}",
                ids.len(),
                n * ids.len(),
                out.len()
            )));
        }
        // A retry asks again only the servos whose status was lost.
        let mut pending = [0u8; 253];
        let mut waiting = ids.len().min(pending.len());
        pending[..waiting].copy_from_slice(&ids[..waiting]);
        let op = Op::SyncRead { addr, len, ids };
        let mut attempt = 0;
        loop {
            if waiting == 0 {
                return Ok(());
            }
            let asked = &pending[..waiting];
            let mut received = [false; 253];
            self.tx.clear();
            packet::sync_read(&mut self.tx, addr, len, asked);
            let expect =
                Expect { ids: asked, len: &|_| Some(n), param_bytes: n * asked.len(), alert_ok: false, strict: true };
            let result = self.exchange(op, &expect, &mut |i, s| {
                if let Some(slot) = ids.iter().position(|&id| id == asked[i]) {
                    out[slot * n..(slot + 1) * n].copy_from_slice(s.params);
                    received[i] = true;
                }
            });
            match result {
                Err(e) if e.is_transient() && attempt < self.config.read_retries => {
                    attempt += 1;
                    self.stats.retries += 1;
                    self.drain_until(self.last_deadline);
                    let mut kept = 0;
                    for i in 0..waiting {
                        if !received[i] {
                            pending[kept] = pending[i];
                            kept += 1;
                        }
                    }
                    waiting = kept;
                }
                other => {
                    if attempt > 0 {
                        self.settle(self.reply_timeout(self.tx.len(), ids.len(), n * ids.len()));
                    }
                    return other;
                }
            }
        }
    }

    /// Sync Read of `len` bytes at `addr`: one value per id, in the order of `ids`.
    pub fn sync_read(&mut self, addr: u16, len: u16, ids: &[u8]) -> Result<Vec<Vec<u8>>, Error> {
        let mut flat = vec![0; usize::from(len) * ids.len()];
        self.sync_read_into(addr, len, ids, &mut flat)?;
        Ok(flat.chunks(usize::from(len).max(1)).map(<[u8]>::to_vec).collect())
    }

    /// Sync Read of a 4-byte item as i32 (e.g. Present Position), in the order of `ids`.
    pub fn sync_read_i32(&mut self, addr: u16, ids: &[u8]) -> Result<Vec<i32>, Error> {
        let mut flat = [0u8; 4 * 253];
        let flat = &mut flat[..4 * ids.len().min(253)];
        self.sync_read_into(addr, 4, ids, flat)?;
        Ok(flat.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }

    /// Sync Write of `len` bytes at `addr`: each `(id, data)` with `data` exactly `len` bytes.
    /// No status comes back; the write is idempotent, so a lost one is fixed by the next.
    pub fn sync_write<D: AsRef<[u8]>>(&mut self, addr: u16, len: u16, items: &[(u8, D)]) -> Result<(), Error> {
        if let Some((id, d)) = items.iter().find(|(_, d)| d.as_ref().len() != usize::from(len)) {
            return Err(Error::InvalidArgument(format!(
                "sync write of {len} bytes at {addr}: servo {id} given {} bytes",
                d.as_ref().len()
            )));
        }
        self.tx.clear();
        packet::sync_write(&mut self.tx, addr, len, items.iter().map(|(id, d)| (*id, d.as_ref())));
        self.send(Op::Plain { kind: "sync write", id: BROADCAST_ID })
    }

    /// Sync Write of a 4-byte item (e.g. Goal Position) to each `(id, value)`.
    pub fn sync_write_i32(&mut self, addr: u16, items: &[(u8, i32)]) -> Result<(), Error> {
        self.tx.clear();
        packet::sync_write(&mut self.tx, addr, 4, items.iter().map(|(id, v)| (*id, v.to_le_bytes())));
        self.send(Op::Plain { kind: "sync write", id: BROADCAST_ID })
    }

    /// Bulk Read: for each `(id, addr, len)` the bytes read, in that order.
    pub fn bulk_read(&mut self, items: &[(u8, u16, u16)]) -> Result<Vec<Vec<u8>>, Error> {
        let ids: Vec<u8> = items.iter().map(|i| i.0).collect();
        let lens = |i: usize| Some(usize::from(items[i].2));
        let total = items.iter().map(|i| usize::from(i.2)).sum();
        self.tx.clear();
        packet::bulk_read(&mut self.tx, items);
        let mut out = vec![Vec::new(); items.len()];
        let expect = Expect { ids: &ids, len: &lens, param_bytes: total, alert_ok: false, strict: true };
        self.exchange_retrying(Op::BulkRead(items), self.config.read_retries, &expect, &mut |i, s| {
            out[i] = s.params.to_vec()
        })?;
        Ok(out)
    }

    /// Bulk Write: for each `(id, addr, data)`. No status comes back.
    pub fn bulk_write(&mut self, items: &[(u8, u16, &[u8])]) -> Result<(), Error> {
        self.tx.clear();
        packet::bulk_write(&mut self.tx, items);
        self.send(Op::Plain { kind: "bulk write", id: BROADCAST_ID })
    }
}

fn ping_info(s: &StatusPacket<'_>) -> PingInfo {
    PingInfo {
        id: s.id,
        model: u16::from_le_bytes([s.params[0], s.params[1]]),
        firmware: s.params[2],
        alert: s.error.alert(),
    }
}
