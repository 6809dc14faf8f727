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
//! wrong ID or report a CRC error are attempted again (reading twice changes nothing): at least
//! `read_retries` times (default 2) and, when `patience` is set, until that long has passed since
//! the first attempt. The arm sets the patience to its Bus Watchdog window, so a servo is given up
//! only once it has been unheard for longer than it would itself wait for an instruction. Every
//! attempt keeps its tight timeout, and ends as soon as nothing more is due (every expected byte
//! has arrived, or the last servo in line has answered), so a corrupted status is not waited out.
//! A sync-read retry asks only the servos whose status is missing, except that with a patience every servo of the
//! operation is asked again once a quarter of it has passed since all were last known to have heard (an attempt
//! asking all that some servo answered), and on every attempt after that until one is: a servo's Bus Watchdog counts
//! instructions addressed to it, and one not asked while another's status is retried would otherwise hear nothing
//! for the whole patience.
//!
//! A status that comes after its attempt timed out (a busy machine, a slow adapter) still answers
//! the same question, so it is taken during a later attempt of the same operation, or by the next
//! operation if that asks the same thing (the next control cycle's read). Before an operation asks
//! something else after an attempt timed out, a barrier makes sure no late status can answer it:
//! each servo that may still owe one is asked for the 7 bytes at address 0 (model, model
//! information, firmware), a length nothing else asks for; a servo answers in the order it was
//! asked, so whatever it sends before that answer is late and set aside.
//!
//! Writes with a status are not retried unless `retry_writes` is set: a lost status does not mean
//! a lost write (setting a register to a value twice is harmless, which is why the arm sets it).
//! Sync Write and Bulk Write get no status at all; a sync write of goal positions is idempotent
//! (the same goal twice is the same goal), so a streaming loop simply sends the next one. Reg
//! Write, Action, Reboot, Factory Reset and Clear are never retried: a second Action or Reboot
//! is another action.
//!
//! When the client gives up, the error says how often it asked and for how long, and when replies
//! arrived corrupted or cut short, how many of how many: a noisy link is named as noise, not as a
//! missing servo.
//!
//! # Scan
//! A broadcast ping on a noisy bus can lose any servo's status. [`Client::scan`] repeats it until
//! two rounds agree (at least two, more while bad replies remain that no servo found accounts
//! for, or a servo found was not heard in the last round), pings one by one every ID named by a
//! corrupted or cut-short reply, and says how many replies were bad.

use std::collections::BTreeMap;
use std::fmt;
use std::io;
use std::time::{Duration, Instant};

use super::control_table::{HardwareErrors, Register, HARDWARE_ERROR_STATUS};
use super::packet::{self, Decoder, ErrorCode, FactoryReset, FrameError, StatusPacket, BROADCAST_ID, HEADER, MAX_ID};
use super::protocol1;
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
    /// Extra attempts, at least, for a read that failed in transit (default 2).
    pub read_retries: u32,
    /// Keep attempting a read that failed in transit until this long has passed since the first attempt
    /// (default zero: `read_retries` alone decides).
    pub patience: Duration,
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
            patience: Duration::ZERO,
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
    /// Statuses that came too late to count (a second one from a servo already heard, or the answer to an
    /// earlier question), set aside.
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
    /// Nothing from these servos in any attempt: they are silent (or absent, or at another baud).
    NoStatus {
        /// The silent servos.
        ids: Vec<u8>,
        /// The timeout of each attempt.
        waited: Duration,
        /// How many times the request was sent.
        attempts: u32,
        /// From the first attempt to giving up.
        elapsed: Duration,
        /// The operation.
        context: String,
    },
    /// No valid status from these servos while replies arrived corrupted or cut short: the link is bad.
    Corrupt {
        /// The servos with no valid status.
        ids: Vec<u8>,
        /// Replies that arrived corrupted or cut short.
        corrupted: u32,
        /// Replies that arrived, intact or not.
        replies: u32,
        /// The last framing error seen, if a frame was rejected (rather than cut short).
        frame: Option<FrameError>,
        /// How many times the request was sent.
        attempts: u32,
        /// From the first attempt to giving up.
        elapsed: Duration,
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
            Error::NoStatus { ids, waited, attempts, elapsed, context } => {
                write!(f, "no status from {} within {:.1} ms", servos(ids), waited.as_secs_f64() * 1e3)?;
                if *attempts > 1 {
                    write!(f, ", asked {attempts} times over {:.0} ms", elapsed.as_secs_f64() * 1e3)?;
                }
                write!(f, " ({context})")
            }
            Error::Corrupt { ids, corrupted, replies, attempts, elapsed, context, .. } => write!(
                f,
                "no valid status from {} (asked {attempts} times over {:.0} ms): {corrupted} of {replies} replies \
                 corrupted: check the cable, termination and baud ({context})",
                servos(ids),
                elapsed.as_secs_f64() * 1e3
            ),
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
            Error::Corrupt { frame: Some(frame), .. } => Some(frame),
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

/// How one attempt treats replies.
struct Expect<'a> {
    /// Servos asked in this attempt, in reply order.
    ids: &'a [u8],
    /// Data bytes each reply must carry, by index into `ids` (`None`: any).
    len: &'a dyn Fn(usize) -> Option<usize>,
    /// Total data bytes expected, for the timeout.
    param_bytes: usize,
    /// Accept the Alert bit without failing (ping, reboot, reading Hardware Error Status).
    alert_ok: bool,
    /// Fail on a status from an ID not due (off for a scan).
    strict: bool,
    /// Every servo of the operation: a status from one not asked in this attempt is late, not confused.
    op_ids: &'a [u8],
}

/// How persistently an operation is attempted after failures in transit.
#[derive(Clone, Copy)]
struct Retry {
    /// Extra attempts, at least.
    count: u32,
    /// Attempts go on until this long after the first.
    patience: Duration,
}

impl Retry {
    const NEVER: Retry = Retry { count: 0, patience: Duration::ZERO };
}

/// What the line may still deliver.
#[derive(Debug, PartialEq)]
enum Line {
    /// Nothing is due.
    Clean,
    /// Just opened: whatever is buffered is not ours.
    Unknown,
    /// An attempt timed out: statuses of the servos `owing` may still come, answering `question` (instruction and
    /// parameters, the ID left out).
    Late {
        /// The question they answer.
        question: Vec<u8>,
        /// The servos that may still send one.
        owing: Vec<u8>,
    },
}

/// A barrier reads this many bytes at address 0 (model number, model information, firmware): no other operation
/// asks for as many, so its answer is told apart from a late status.
const BARRIER_LEN: u16 = 7;

/// What the attempts of one operation saw, for the error when it gives up.
#[derive(Debug, Default)]
struct Tally {
    started: Option<Instant>,
    attempts: u32,
    /// Statuses that arrived intact.
    intact: u32,
    /// Replies rejected (CRC, length, stuffing), cut short, or garbled past recognition.
    corrupted: u32,
    /// The last frame rejected.
    frame: Option<FrameError>,
    /// Servos whose status was missing when an attempt timed out (rather than ending because nothing more was
    /// due): their statuses may still come.
    owing: Vec<u8>,
    /// The operation's question (its first request's instruction and parameters).
    question: Vec<u8>,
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
    line: Line,
    tally: Tally,
    /// Replies seen on this line so far, intact and corrupted (or cut short): what a silent operation on a line
    /// known to be noisy is judged by.
    line_replies: (u32, u32),
}

/// What [`Client::scan`] found, and how clean the line was.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ScanReport {
    /// Every servo whose ping status arrived intact (in a broadcast round or a unicast ping), in ID order.
    pub servos: Vec<PingInfo>,
    /// Broadcast rounds sent.
    pub rounds: u32,
    /// Replies to the broadcast rounds, intact or not.
    pub replies: u32,
    /// Of those, the ones that arrived corrupted or cut short.
    pub bad_replies: u32,
    /// IDs named by bad replies and not yet found, pinged one by one (each at most once per round).
    pub followed_up: Vec<u8>,
    /// The last round still had bad replies that no servo found accounts for, or did not hear from every servo
    /// found, or some round had more replies than servos were found: there may be more servos.
    pub unsure: bool,
}

/// Silent broadcast rounds before a scan concludes that no servo is there (a line that corrupts a third of the
/// replies loses a quarter of the requests: five lost in a row is a chance in a thousand).
const EMPTY_BUS_ROUNDS: u32 = 5;

/// The most broadcast rounds a scan sends.
const MAX_SCAN_ROUNDS: u32 = 8;

/// A ping status: header 4, ID, LEN 2 (= 7), INST (0x55), ERR, model 2, firmware, CRC 2.
const PING_STATUS_LEN: usize = 14;

/// The replies to one broadcast ping in the bytes of its round: the statuses that arrived intact, and for each
/// one that did not, the ID it names (None when that byte is lost). A reply is recognised by its header or, when
/// the header is damaged, by the LEN and instruction bytes that follow its ID (`07 00 55`).
fn ping_replies(raw: &[u8]) -> (Vec<PingInfo>, Vec<Option<u8>>) {
    // Where replies start, by either landmark.
    let mut starts: Vec<(usize, Option<u8>)> = Vec::new();
    for p in 0..raw.len() {
        if raw[p..].starts_with(&HEADER) {
            starts.push((p, raw.get(p + 4).copied()));
        } else if p >= 1 && raw[p..].starts_with(&[0x07, 0x00, 0x55]) {
            starts.push((p.saturating_sub(5), Some(raw[p - 1])));
        }
    }
    starts.sort_by_key(|s| s.0);
    // Landmarks of one reply lie within a few bytes of each other (a dropped byte shifts them).
    starts.dedup_by(|later, earlier| later.0 < earlier.0 + 4);
    let (mut intact, mut bad) = (Vec::new(), Vec::new());
    for (k, &(start, id)) in starts.iter().enumerate() {
        let end = starts.get(k + 1).map_or(raw.len(), |s| s.0).min(start + PING_STATUS_LEN);
        let mut decoder = Decoder::new();
        decoder.push(&raw[start..end]);
        let status = match decoder.next_packet() {
            Some(Ok(p)) => p.status().filter(|s| s.params.len() == 3).map(|s| ping_info(&s)),
            _ => None,
        };
        match status {
            Some(info) if !intact.iter().any(|i: &PingInfo| i.id == info.id) => intact.push(info),
            Some(_) => {}
            None => bad.push(id.filter(|&id| id <= MAX_ID)),
        }
    }
    (intact, bad)
}

impl<T: Transport> Client<T> {
    /// A client over `port` with `config`.
    pub fn new(port: T, config: ClientConfig) -> Self {
        Client {
            port,
            config,
            tx: Vec::with_capacity(256),
            rx: [0; 512],
            decoder: Decoder::new(),
            stats: ClientStats::default(),
            line: Line::Unknown,
            tally: Tally::default(),
            line_replies: (0, 0),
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
    pub fn transport(&self) -> &T {
        &self.port
    }

    /// The transport, to change.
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

    /// The question in `self.tx`: its instruction and parameters (the ID, LEN and CRC left out).
    fn question(&self) -> &[u8] {
        self.tx.get(packet::PREFIX_LEN..self.tx.len().saturating_sub(2)).unwrap_or(&[])
    }

    /// Starts an operation whose first request is in `self.tx`: unless the line may only deliver late answers
    /// to this same question, what it has buffered is thrown away, and a barrier waits out what servos may still
    /// send.
    fn begin(&mut self, op: Op<'_>) -> Result<(), Error> {
        let io_err = |source| Error::Io { context: op.to_string(), source };
        match std::mem::replace(&mut self.line, Line::Clean) {
            // Nothing is due, so whatever the decoder holds is junk.
            Line::Clean => self.decoder.clear(),
            Line::Late { question, owing } if question.as_slice() == self.question() => {
                self.line = Line::Late { question, owing };
            }
            Line::Unknown => {
                self.port.discard_input().map_err(io_err)?;
                self.decoder.clear();
            }
            Line::Late { owing, .. } => {
                self.port.discard_input().map_err(io_err)?;
                self.decoder.clear();
                let request = std::mem::take(&mut self.tx);
                let barrier = self.barrier(&owing);
                self.tx = request;
                barrier?;
            }
        }
        self.tally = Tally { started: Some(self.port.now()), question: self.question().to_vec(), ..Tally::default() };
        Ok(())
    }

    /// Asks each of `owing` for the [`BARRIER_LEN`] bytes at address 0 until it answers with as many, setting aside
    /// every other status: a servo answers in order, so all it owed has come (or was lost) by then. A servo that
    /// does not answer for the patience (at least four margins) is left: silent, it owes nothing that could come.
    fn barrier(&mut self, owing: &[u8]) -> Result<(), Error> {
        let give_up = self.port.now() + self.config.patience.max(self.config.margin * 4);
        let mut pending: Vec<u8> = owing.to_vec();
        while !pending.is_empty() && self.port.now() < give_up {
            self.tx.clear();
            packet::sync_read(&mut self.tx, 0, BARRIER_LEN, &pending);
            let asked = pending.clone();
            let op = Op::SyncRead { addr: 0, len: BARRIER_LEN, ids: &asked };
            self.send(op)?;
            let rx_bytes = usize::from(BARRIER_LEN) * pending.len();
            let deadline = self.port.now() + self.reply_timeout(self.tx.len(), pending.len(), rx_bytes);
            while !pending.is_empty() {
                let n = self
                    .port
                    .receive(&mut self.rx, deadline)
                    .map_err(|source| Error::Io { context: op.to_string(), source })?;
                if n == 0 && self.port.now() >= deadline {
                    break;
                }
                self.decoder.push(&self.rx[..n]);
                while let Some(item) = self.decoder.next_packet() {
                    let Some(status) = item.ok().and_then(|p| p.status().map(|s| (s.id, s.params.len()))) else {
                        continue;
                    };
                    match pending.iter().position(|&id| id == status.0) {
                        Some(i) if status.1 == usize::from(BARRIER_LEN) => {
                            pending.remove(i);
                        }
                        _ => self.stats.stragglers += 1,
                    }
                }
            }
        }
        self.decoder.clear();
        Ok(())
    }

    /// Ends an operation: the servos whose status was missing when an attempt timed out may still send it.
    fn end(&mut self) {
        self.line_replies.0 += std::mem::take(&mut self.tally.intact);
        self.line_replies.1 += std::mem::take(&mut self.tally.corrupted);
        let owing = std::mem::take(&mut self.tally.owing);
        if owing.is_empty() {
            return;
        }
        match &mut self.line {
            Line::Late { question, owing: known } if *question == self.tally.question => {
                for id in owing {
                    if !known.contains(&id) {
                        known.push(id);
                    }
                }
            }
            _ => self.line = Line::Late { question: self.tally.question.clone(), owing },
        }
    }

    /// One attempt: sends `self.tx`, then collects the statuses due until all came, nothing more is due, or the
    /// timeout passed, handing each one's data to `on_reply` (by index into `expect.ids`).
    fn attempt(
        &mut self,
        op: Op<'_>,
        expect: &Expect<'_>,
        on_reply: &mut dyn FnMut(usize, &StatusPacket<'_>),
    ) -> Result<(), Error> {
        let io_err = |source| Error::Io { context: op.to_string(), source };
        self.tally.attempts += 1;
        self.send(op)?;
        let timeout = self.reply_timeout(self.tx.len(), expect.ids.len(), expect.param_bytes);
        let deadline = self.port.now() + timeout;
        // The bytes of every status due, unstuffed: once they have arrived and nothing is half-received, no more
        // can come for this attempt.
        let due_bytes: usize = (0..expect.ids.len()).map(|i| STATUS_OVERHEAD + (expect.len)(i).unwrap_or(0)).sum();
        // The longest LEN a status due can have (INST, ERR, data, CRC, with worst-case stuffing): a frame begun
        // with a longer one is garbage, however long we waited for the rest of it.
        let max_len = (0..expect.ids.len())
            .map(|i| (expect.len)(i).map(|n| 4 + n + n / 3 + 1))
            .try_fold(0, |m, l| l.map(|l| m.max(l)));
        let (mut received, mut heard) = (0usize, [false; 256]);
        let mut left = expect.ids.len();
        let (frames_before, skipped_before) = (self.stats.frame_errors, self.decoder.skipped());
        let mut alert = None;
        let (mut last_answered, mut timed_out) = (false, false);
        while left > 0 {
            let n = self.port.receive(&mut self.rx, deadline).map_err(io_err)?;
            if n == 0 && self.port.now() >= deadline {
                timed_out = true;
                break;
            }
            received += n;
            self.decoder.push(&self.rx[..n]);
            loop {
                let Some(item) = self.decoder.next_packet() else {
                    match self.decoder.partial() {
                        Some((id, len)) if max_len.is_some_and(|m| usize::from(len) > m) => {
                            self.decoder.drop_partial();
                            self.stats.frame_errors += 1;
                            self.tally.corrupted += 1;
                            self.tally.frame = Some(FrameError::Length { id, len });
                            continue;
                        }
                        _ => break,
                    }
                };
                let packet = match item {
                    Ok(p) => p,
                    Err(e) => {
                        self.stats.frame_errors += 1;
                        self.tally.corrupted += 1;
                        self.tally.frame = Some(e);
                        continue;
                    }
                };
                // Instruction packets (an echo on a shared line) are not for us.
                let Some(status) = packet.status() else {
                    continue;
                };
                self.tally.intact += 1;
                let index = expect.ids.iter().position(|&id| id == status.id);
                let late_line = !matches!(self.line, Line::Clean);
                // A barrier asked again may be answered twice: the second answer comes during a later operation.
                let barrier_answer = status.params.len() == usize::from(BARRIER_LEN)
                    && index.is_none_or(|i| (expect.len)(i).is_some_and(|n| n != usize::from(BARRIER_LEN)));
                if index.is_some_and(|i| heard[i])
                    || (index.is_none() && (late_line || expect.op_ids.contains(&status.id)))
                    || barrier_answer
                {
                    // A second status from a servo already heard, one from a servo not asked now while late answers
                    // may come, or the late answer to a barrier: set aside, its bytes not counted as due ones.
                    self.stats.stragglers += 1;
                    received = received.saturating_sub(STATUS_OVERHEAD + status.params.len());
                    continue;
                }
                let Some(index) = index else {
                    if expect.strict {
                        let expected =
                            expect.ids.iter().zip(&heard).find(|(_, h)| !**h).map_or(status.id, |(id, _)| *id);
                        return Err(Error::UnexpectedId { expected, got: status.id, context: op.to_string() });
                    }
                    continue;
                };
                heard[index] = true;
                left -= 1;
                last_answered |= index + 1 == expect.ids.len();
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
            // Replies come in line: once the last servo has answered, or every byte due has come, the others'
            // statuses were lost or garbled, and waiting longer brings nothing.
            let all_arrived = received >= due_bytes && self.decoder.pending() == 0;
            if left > 0 && expect.strict && (last_answered || all_arrived) {
                break;
            }
        }
        if self.stats.frame_errors == frames_before && self.decoder.skipped() > skipped_before {
            // Bytes that never looked like a frame (a damaged header): at least one reply garbled.
            self.tally.corrupted += 1;
        }
        if !expect.strict {
            return Ok(());
        }
        if left > 0 {
            self.stats.timeouts += 1;
            let missing: Vec<u8> = expect.ids.iter().zip(&heard).filter(|(_, h)| !**h).map(|(id, _)| *id).collect();
            if timed_out {
                for &id in &missing {
                    if !self.tally.owing.contains(&id) {
                        self.tally.owing.push(id);
                    }
                }
            }
            // Whether it was noise is the operation's judgement, over all its attempts (see `give_up`).
            return Err(Error::NoStatus {
                ids: missing,
                waited: timeout,
                attempts: 1,
                elapsed: timeout,
                context: op.to_string(),
            });
        }
        match alert {
            Some(id) => Err(Error::Alert { id, context: op.to_string() }),
            None => Ok(()),
        }
    }

    /// Whether to attempt again after `e`: a failure in transit, and retries or patience left.
    fn again(&mut self, e: &Error, retry: Retry) -> bool {
        let elapsed = self.tally.started.map_or(Duration::ZERO, |t| self.port.now().saturating_duration_since(t));
        let more = e.is_transient() && (self.tally.attempts <= retry.count || elapsed < retry.patience);
        if more {
            self.stats.retries += 1;
        }
        more
    }

    /// The error of an operation that gave up: how often and how long it asked, and, when replies arrived
    /// corrupted or cut short, how many of how many (then the link is the suspect, not the servo).
    /// An operation that heard nothing at all, on a line that has delivered corrupted replies before (its requests
    /// may have been what was corrupted this time), is judged by the line's record.
    fn give_up(&mut self, e: Error) -> Error {
        if self.decoder.partial().is_some() {
            self.tally.corrupted += 1;
        }
        let (mut intact, mut corrupted) = (self.tally.intact, self.tally.corrupted);
        self.end();
        if corrupted == 0 && intact == 0 {
            (intact, corrupted) = self.line_replies;
        }
        let Tally { attempts, frame, started, .. } = std::mem::take(&mut self.tally);
        let elapsed = started.map_or(Duration::ZERO, |t| self.port.now().saturating_duration_since(t));
        match e {
            Error::NoStatus { ids, context, .. } if corrupted > 0 => {
                Error::Corrupt { ids, corrupted, replies: intact + corrupted, frame, attempts, elapsed, context }
            }
            Error::NoStatus { ids, waited, context, .. } => Error::NoStatus { ids, waited, attempts, elapsed, context },
            other => other,
        }
    }

    /// An operation of one request (in `self.tx`) repeated whole after failures in transit as `retry` allows.
    fn exchange_retrying(
        &mut self,
        op: Op<'_>,
        retry: Retry,
        expect: &Expect<'_>,
        on_reply: &mut dyn FnMut(usize, &StatusPacket<'_>),
    ) -> Result<(), Error> {
        self.begin(op)?;
        loop {
            match self.attempt(op, expect, on_reply) {
                Err(e) if self.again(&e, retry) => {}
                Err(e) => return Err(self.give_up(e)),
                Ok(()) => {
                    self.end();
                    return Ok(());
                }
            }
        }
    }

    /// The retry policy of reads.
    fn read_retry(&self) -> Retry {
        Retry { count: self.config.read_retries, patience: self.config.patience }
    }

    fn replies_expected(&self, id: u8, level: u8) -> bool {
        id != BROADCAST_ID && self.config.status_return_level >= level
    }

    /// Sends `self.tx` to `id` and waits for its empty status when the return level says one comes.
    fn command(&mut self, op: Op<'_>, id: u8, retry: Retry, alert_ok: bool) -> Result<(), Error> {
        if !self.replies_expected(id, 2) {
            return self.send(op);
        }
        let ids = [id];
        let expect = Expect { ids: &ids, len: &|_| Some(0), param_bytes: 0, alert_ok, strict: true, op_ids: &ids };
        self.exchange_retrying(op, retry, &expect, &mut |_, _| {})
    }

    /// Pings `id`: its model number and firmware. A status with the Alert bit still answers.
    pub fn ping(&mut self, id: u8) -> Result<PingInfo, Error> {
        self.tx.clear();
        packet::ping(&mut self.tx, id);
        let mut info = None;
        let ids = [id];
        let expect =
            Expect { ids: &ids, len: &|_| Some(3), param_bytes: 3, alert_ok: true, strict: true, op_ids: &ids };
        self.exchange_retrying(Op::Ping(id), self.read_retry(), &expect, &mut |_, s| {
            info = Some(ping_info(s));
        })?;
        Ok(info.expect("exchange succeeded without the reply"))
    }

    /// Pings `id` in Protocol 1.0 (a servo switched to 1.0 hears nothing of 2.0): its error byte if it answered.
    /// Only to find such a servo; everything else this client says is 2.0.
    pub fn ping_protocol1(&mut self, id: u8) -> Result<Option<u8>, Error> {
        let io_err = |source| Error::Io { context: format!("Protocol 1.0 ping of servo {id}"), source };
        self.port.discard_input().map_err(io_err)?;
        self.decoder.clear();
        // Whatever comes after this is not 2.0 the decoder could use.
        self.line = Line::Unknown;
        self.stats.transactions += 1;
        let request = protocol1::ping(id);
        self.port.send(&request).map_err(io_err)?;
        let deadline = self.port.now() + self.reply_timeout(request.len(), 1, 0);
        let mut raw = Vec::new();
        loop {
            let n = self.port.receive(&mut self.rx, deadline).map_err(io_err)?;
            raw.extend_from_slice(&self.rx[..n]);
            if let Some(&(_, error)) = protocol1::short_packets(&raw).iter().find(|(from, _)| *from == id) {
                return Ok(Some(error));
            }
            if n == 0 && self.port.now() >= deadline {
                return Ok(None);
            }
        }
    }

    /// One broadcast ping: every reply that arrives before the computed timeout (all 253 possible IDs, each
    /// after its return delay), intact or not.
    fn broadcast_round(&mut self) -> Result<(Vec<PingInfo>, Vec<Option<u8>>), Error> {
        self.tx.clear();
        packet::ping(&mut self.tx, BROADCAST_ID);
        self.begin(Op::Scan)?;
        self.send(Op::Scan)?;
        let replies = usize::from(MAX_ID) + 1;
        let deadline = self.port.now() + self.reply_timeout(self.tx.len(), replies, 3 * replies);
        let mut raw = Vec::with_capacity(replies * PING_STATUS_LEN);
        loop {
            let n = self
                .port
                .receive(&mut self.rx, deadline)
                .map_err(|source| Error::Io { context: Op::Scan.to_string(), source })?;
            if n == 0 && self.port.now() >= deadline {
                break;
            }
            raw.extend_from_slice(&self.rx[..n]);
        }
        let (intact, bad) = ping_replies(&raw);
        self.stats.frame_errors += bad.len() as u64;
        Ok((intact, bad))
    }

    /// Finds every servo on the bus, robustly on a noisy line (see the module docs): broadcast rounds until two
    /// agree, every servo found was heard in the last and every bad reply is accounted for by a servo found (at
    /// most [`MAX_SCAN_ROUNDS`]; an empty bus
    /// takes five silent rounds, as a noisy line can lose a request), with a unicast ping of each ID named only by bad replies.
    pub fn scan(&mut self) -> Result<ScanReport, Error> {
        let mut found: BTreeMap<u8, PingInfo> = BTreeMap::new();
        let mut report = ScanReport::default();
        // Each servo answers a round once: the most replies of any round is how many servos there are at least.
        let mut most_replies = 0;
        while report.rounds < MAX_SCAN_ROUNDS {
            let (intact, bad) = self.broadcast_round()?;
            most_replies = most_replies.max(intact.len() + bad.len());
            report.rounds += 1;
            report.replies += (intact.len() + bad.len()) as u32;
            report.bad_replies += bad.len() as u32;
            let mut new = 0;
            let mut heard: Vec<u8> = intact.iter().map(|info| info.id).collect();
            for info in intact {
                new += u32::from(found.insert(info.id, info).is_none());
            }
            // A servo answers once a round: a bad reply stands for the servo it names, unless that servo's reply
            // came intact or another bad reply already stood for it (then its ID byte was what was corrupted). One
            // naming a servo not found yet is followed up with a unicast ping.
            let mut unaccounted = false;
            for named in bad {
                let Some(id) = named.filter(|id| !heard.contains(id)) else {
                    unaccounted = true;
                    continue;
                };
                heard.push(id);
                if found.contains_key(&id) {
                    continue;
                }
                if !report.followed_up.contains(&id) {
                    report.followed_up.push(id);
                }
                match self.ping(id) {
                    Ok(info) => {
                        new += 1;
                        found.insert(info.id, info);
                    }
                    Err(e) if e.is_transient() => unaccounted = true,
                    Err(e) => return Err(e),
                }
            }
            // A bad reply no servo accounts for, a servo found that this round did not hear from (its request or
            // reply lost), or fewer servos found than some round had replies, leaves the round unsure: it cannot
            // confirm the last one.
            report.unsure = unaccounted || found.keys().any(|id| !heard.contains(id)) || found.len() < most_replies;
            let agreed = report.rounds >= 2 && new == 0 && !report.unsure;
            if agreed && (!found.is_empty() || report.rounds >= EMPTY_BUS_ROUNDS) {
                break;
            }
        }
        report.servos = found.into_values().collect();
        Ok(report)
    }

    /// Reads `buf.len()` bytes at `addr` from `id` into `buf`.
    pub fn read_into(&mut self, id: u8, addr: u16, buf: &mut [u8]) -> Result<(), Error> {
        let len = u16::try_from(buf.len()).map_err(|_| Error::InvalidArgument("read too long".into()))?;
        if id == BROADCAST_ID {
            return Err(Error::InvalidArgument("a broadcast Read gets no reply; use sync_read".into()));
        }
        self.tx.clear();
        packet::read(&mut self.tx, id, addr, len);
        let (n, ids) = (buf.len(), [id]);
        let expect =
            Expect { ids: &ids, len: &|_| Some(n), param_bytes: n, alert_ok: false, strict: true, op_ids: &ids };
        let op = Op::Read { id, addr, len };
        self.exchange_retrying(op, self.read_retry(), &expect, &mut |_, s| buf.copy_from_slice(s.params))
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
        let (mut bits, ids) = (0, [id]);
        let expect =
            Expect { ids: &ids, len: &|_| Some(1), param_bytes: 1, alert_ok: true, strict: true, op_ids: &ids };
        let op = Op::Read { id, addr: HARDWARE_ERROR_STATUS.address, len: 1 };
        self.exchange_retrying(op, self.read_retry(), &expect, &mut |_, s| bits = s.params[0])?;
        Ok(HardwareErrors(bits))
    }

    /// Writes `data` at `addr` on `id` (broadcast allowed: no status then).
    pub fn write(&mut self, id: u8, addr: u16, data: &[u8]) -> Result<(), Error> {
        self.tx.clear();
        packet::write(&mut self.tx, id, addr, data);
        let retry = if self.config.retry_writes { self.read_retry() } else { Retry::NEVER };
        self.command(Op::Write { kind: "write", id, addr, len: data.len() }, id, retry, false)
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
        self.command(Op::Write { kind: "reg write", id, addr, len: data.len() }, id, Retry::NEVER, false)
    }

    /// Applies registered writes (broadcast applies them on every servo at once).
    pub fn action(&mut self, id: u8) -> Result<(), Error> {
        self.tx.clear();
        packet::action(&mut self.tx, id);
        self.command(Op::Plain { kind: "action", id }, id, Retry::NEVER, false)
    }

    /// Reboots `id` (clears a hardware error; the status may carry the Alert bit).
    pub fn reboot(&mut self, id: u8) -> Result<(), Error> {
        self.tx.clear();
        packet::reboot(&mut self.tx, id);
        self.command(Op::Plain { kind: "reboot", id }, id, Retry::NEVER, true)
    }

    /// Factory-resets `id`, keeping what `mode` says.
    pub fn factory_reset(&mut self, id: u8, mode: FactoryReset) -> Result<(), Error> {
        self.tx.clear();
        packet::factory_reset(&mut self.tx, id, mode);
        self.command(Op::Plain { kind: "factory reset", id }, id, Retry::NEVER, true)
    }

    /// Clears the multi-turn count of `id`.
    pub fn clear_multi_turn(&mut self, id: u8) -> Result<(), Error> {
        self.tx.clear();
        packet::clear_multi_turn(&mut self.tx, id);
        self.command(Op::Plain { kind: "clear", id }, id, Retry::NEVER, false)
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
        // A retry asks again only the servos whose status was lost (and, with a patience, now and then all of them).
        let count = ids.len().min(253);
        let mut pending = [0u8; 253];
        let mut waiting = count;
        pending[..waiting].copy_from_slice(&ids[..waiting]);
        // Which of `ids` have answered, over the attempts.
        let mut have = [false; 253];
        let op = Op::SyncRead { addr, len, ids };
        let retry = self.read_retry();
        self.tx.clear();
        packet::sync_read(&mut self.tx, addr, len, ids);
        self.begin(op)?;
        // While one servo's status is asked for again, the others hear nothing: with a patience (a Bus Watchdog
        // window) every servo is asked again once a quarter of it has passed since they were last known to have
        // heard (an attempt asking all of them that some servo answered), and on every attempt after that until one
        // is known to have been heard, so none goes unaddressed for as long as the window.
        let mut all_heard = self.port.now();
        loop {
            let asked_all = waiting == count;
            let attempt_start = self.port.now();
            let mut answered = false;
            let asked = &pending[..waiting];
            self.tx.clear();
            packet::sync_read(&mut self.tx, addr, len, asked);
            let expect = Expect {
                ids: asked,
                len: &|_| Some(n),
                param_bytes: n * asked.len(),
                alert_ok: false,
                strict: true,
                op_ids: ids,
            };
            let result = self.attempt(op, &expect, &mut |i, s| {
                if let Some(slot) = ids.iter().position(|&id| id == asked[i]) {
                    out[slot * n..(slot + 1) * n].copy_from_slice(s.params);
                    have[slot] = true;
                }
                answered = true;
            });
            if asked_all && answered {
                all_heard = attempt_start;
            }
            match result {
                Err(e) if self.again(&e, retry) => {
                    let now = self.port.now();
                    let keep_alive =
                        !retry.patience.is_zero() && now.saturating_duration_since(all_heard) >= retry.patience / 4;
                    waiting = 0;
                    for (slot, &id) in ids[..count].iter().enumerate() {
                        if keep_alive || !have[slot] {
                            pending[waiting] = id;
                            waiting += 1;
                        }
                    }
                    if have[..count].iter().all(|&h| h) {
                        // Every status came, over the attempts (an alert or error would not be transient).
                        self.end();
                        return Ok(());
                    }
                }
                Err(mut e) => {
                    // Name only the servos never heard (a keep-alive attempt also asked ones that had answered).
                    if let Error::NoStatus { ids: missing, .. } = &mut e {
                        missing.retain(|id| ids.iter().position(|x| x == id).is_none_or(|slot| !have[slot]));
                    }
                    return Err(self.give_up(e));
                }
                Ok(()) => {
                    self.end();
                    return Ok(());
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
        let expect = Expect { ids: &ids, len: &lens, param_bytes: total, alert_ok: false, strict: true, op_ids: &ids };
        self.exchange_retrying(Op::BulkRead(items), self.read_retry(), &expect, &mut |i, s| {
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
