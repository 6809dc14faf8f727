//! The live view of a run (`sorter run --view ADDR`): a small web server in the process serving one self-contained
//! page that shows the latest photo with its detections, each object's state, the arm's joints over the last
//! seconds, the pass log and the counters. Observing only hands the event to a channel (bounded, never waited
//! for); a thread keeps the view's state from it and publishes it as JSON; each browser
//! connection has its own thread with read and write time limits, and there are at most `MAX_CLIENTS` of them, so
//! a slow or stuck browser costs the cell nothing and memory stays bounded.

use super::observe::Shot;
use super::observe::{Event, Observer, Step};
use super::record_writer::encode_jpeg_preview;
use super::report::ControlTiming;
use crate::arm::{ArmState, CycleTiming};
use crate::config::ColorConfig;
use crate::priority;
use crate::vision::annotate::annotate;
use anyhow::{Context, Result};
use serde::Serialize;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// The address `--view` serves on when given without one.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8080";
/// Browser connections served at once at most; one more is answered 503 and closed.
const MAX_CLIENTS: usize = 16;
/// A request's head (request line and headers) at most.
const MAX_HEAD_BYTES: usize = 8192;
/// How long a client may take to send its request, and to take each write of the answer, before it is dropped.
const READ_LIMIT: Duration = Duration::from_secs(5);
const WRITE_LIMIT: Duration = Duration::from_secs(2);
/// Events waiting for the view's thread at most (a control cycle's state is a few dozen bytes).
const MAX_QUEUED: usize = 4096;
/// The state is published at most this often (the page's refresh).
const PUBLISH_EVERY: Duration = Duration::from_millis(100);
/// The joints' plot covers this long, sampled this often.
const HISTORY: Duration = Duration::from_secs(10);
const SAMPLE_EVERY: Duration = Duration::from_millis(100);
/// Pass log entries kept (the newest).
const MAX_PASSES: usize = 50;
/// An idle event stream gets a comment this often, so that a dead connection is found.
const KEEP_ALIVE: Duration = Duration::from_secs(10);

const PAGE: &str = include_str!("live_view.html");

/// Where to serve, checked: a loopback address, or any with `public`. The reason as text if refused.
pub fn parse_addr(text: &str, public: bool) -> Result<SocketAddr, String> {
    let addrs: Vec<SocketAddr> = text
        .to_socket_addrs()
        .map_err(|e| format!("{text} is not an address with a port (e.g. {DEFAULT_ADDR}): {e}"))?
        .collect();
    let addr = *addrs.first().ok_or_else(|| format!("{text} names no address"))?;
    if !public && !addr.ip().is_loopback() {
        return Err(format!(
            "{addr} is reachable from other machines, and the view has no login: serve on a loopback address \
             (e.g. {DEFAULT_ADDR}) or add --view-public"
        ));
    }
    Ok(addr)
}

/// One thing the view's thread is told of.
enum Update {
    Photo(Arc<Shot>),
    /// The state read back, and how late a streamed cycle started.
    Cycle(ArmState, Option<Duration>),
    Step(Step),
}

/// What the view's thread publishes and the connections read.
struct Shared {
    /// The state as JSON and its version (counts publications), with a condition variable for event streams.
    state: Mutex<(u64, Arc<String>)>,
    published: Condvar,
    /// The newest photo, and the annotated JPEG of the newest one encoded (by its count).
    photo: Mutex<Option<Arc<Shot>>>,
    jpeg: Mutex<Option<(u64, Arc<Vec<u8>>)>>,
    colors: Vec<ColorConfig>,
    clients: AtomicUsize,
    ended: AtomicBool,
}

/// A live view being served: an [`Observer`] that hands events to the view's thread. Once every handle to it is
/// dropped (the run is over), the page shows the final state; the server answers until the process ends.
pub struct LiveView {
    addr: SocketAddr,
    queue: SyncSender<Update>,
}

impl LiveView {
    /// Serves the view on `addr` (the listening socket is bound here, so a port in use is an error before anything
    /// moves), with the photos annotated in `colors`, control cycles later than `alarm` counted apart.
    pub fn start(addr: SocketAddr, colors: &[ColorConfig], alarm: Duration) -> Result<Arc<LiveView>> {
        let listener = TcpListener::bind(addr).with_context(|| format!("serving the live view on {addr}"))?;
        let addr = listener.local_addr()?;
        let shared = Arc::new(Shared {
            state: Mutex::new((0, Arc::new(String::from("{}")))),
            published: Condvar::new(),
            photo: Mutex::new(None),
            jpeg: Mutex::new(None),
            colors: colors.to_vec(),
            clients: AtomicUsize::new(0),
            ended: AtomicBool::new(false),
        });
        let (queue, updates) = std::sync::mpsc::sync_channel(MAX_QUEUED);
        let keeping = Arc::clone(&shared);
        std::thread::Builder::new()
            .name("view".into())
            .spawn(move || {
                priority::lower();
                keep_state(&updates, &keeping, alarm);
            })
            .context("starting the live view's thread")?;
        std::thread::Builder::new()
            .name("view-server".into())
            .spawn(move || {
                priority::lower();
                serve(&listener, &shared);
            })
            .context("starting the live view's server")?;
        Ok(Arc::new(LiveView { addr, queue }))
    }

    /// The page's address.
    pub fn url(&self) -> String {
        format!("http://{}/", self.addr)
    }

    fn push(&self, update: Update) {
        // Full (the view's thread has fallen behind): the view misses this one, the cell never waits.
        let _ = self.queue.try_send(update);
    }
}

impl Observer for LiveView {
    fn observe(&self, event: &Event<'_>) {
        match event {
            Event::Photo(shot) => self.push(Update::Photo(Arc::clone(shot))),
            Event::Cycle { state, late, .. } => self.push(Update::Cycle(**state, *late)),
            Event::Planned { .. } => {}
            Event::Step(step) => self.push(Update::Step((*step).clone())),
        }
    }
}

/// The view's state, as `/api/state` serves it.
#[derive(Default, Serialize)]
struct ViewState {
    elapsed_s: f64,
    /// False once the run is over.
    running: bool,
    objects: Vec<ObjectView>,
    arm: ArmView,
    passes: VecDeque<PassView>,
    /// The newest photo's count and what was found in it.
    photo: Option<PhotoView>,
    counters: Counters,
    /// How late the streamed control cycles have started.
    control: ControlTiming,
}

#[derive(Clone, Serialize)]
struct ObjectView {
    id: usize,
    color: String,
    kind: String,
    robot_mm: [f64; 3],
    /// seen, picking, held, dropped, sorted, missed, skipped, following.
    state: &'static str,
    reason: Option<String>,
    attempts: usize,
}

#[derive(Default, Serialize)]
struct ArmView {
    joints_deg: [f64; 4],
    gripper_deg: f64,
    /// The joints over the last seconds: times (s since the run's start) and the four joints (deg) at each.
    history_t_s: VecDeque<f64>,
    history_deg: VecDeque<[f64; 4]>,
}

#[derive(Serialize)]
struct PassView {
    pass: usize,
    photo: u64,
    detected: usize,
    t_s: f64,
    /// What happened in the pass, in order.
    log: Vec<String>,
}

#[derive(Serialize)]
struct PhotoView {
    index: u64,
    detections: usize,
    detect_ms: f64,
}

#[derive(Default, Serialize)]
struct Counters {
    photos: u64,
    cycles: u64,
    picks: u64,
    sorted: u64,
    missed: u64,
    skipped: u64,
}

impl ViewState {
    fn object(&mut self, id: usize) -> Option<&mut ObjectView> {
        self.objects.iter_mut().find(|o| o.id == id)
    }

    fn log(&mut self, line: String) {
        if let Some(p) = self.passes.back_mut() {
            p.log.push(line);
        }
    }

    fn set(&mut self, id: usize, state: &'static str, reason: Option<String>) {
        if let Some(o) = self.object(id) {
            o.state = state;
            o.reason = reason;
        }
    }

    fn apply(&mut self, step: Step, t_s: f64) {
        match step {
            Step::PassStart { pass, photo, detected } => {
                self.passes.push_back(PassView { pass, photo, detected, t_s, log: Vec::new() });
                while self.passes.len() > MAX_PASSES {
                    self.passes.pop_front();
                }
            }
            Step::Seen { object, color, kind, robot_mm } => {
                self.log(format!("seen {object}: {color} {kind}"));
                let seen = ObjectView {
                    id: object,
                    color,
                    kind: kind.to_string(),
                    robot_mm,
                    state: "seen",
                    reason: None,
                    attempts: 0,
                };
                match self.object(object) {
                    Some(o) => *o = seen,
                    None => self.objects.push(seen),
                }
            }
            Step::Pick { object, bin, attempt, .. } => {
                self.counters.picks += 1;
                self.log(format!("pick {object} for {bin} (attempt {attempt})"));
                self.set(object, "picking", None);
                if let Some(o) = self.object(object) {
                    o.attempts = attempt;
                }
            }
            Step::Grasp { object, held, .. } => {
                self.log(format!("grasp {object}: {}", if held { "held" } else { "missed" }));
                if held {
                    self.set(object, "held", None);
                } else {
                    self.counters.missed += 1;
                    self.set(object, "missed", Some("the gripper closed on nothing".into()));
                }
            }
            Step::Drop { object, bin } => {
                self.log(format!("drop {object} into {bin}"));
                self.set(object, "dropped", None);
            }
            Step::Judged { object, sorted, reason } => {
                self.log(format!("judged {object}: {}", if sorted { "sorted" } else { "not sorted" }));
                if sorted {
                    self.counters.sorted += 1;
                    self.set(object, "sorted", None);
                } else {
                    self.set(object, "dropped", reason);
                }
            }
            Step::Skip { object, reason } => {
                self.counters.skipped += 1;
                self.log(format!("skip {object}: {reason}"));
                self.set(object, "skipped", Some(reason));
            }
            Step::Follow { object, ended, cycles, .. } => {
                self.log(format!("followed {object} for {cycles} cycles: {ended}"));
                self.set(object, "following", Some(ended));
            }
        }
    }
}

/// The view's thread: applies what it is told to the state and publishes the state as JSON, at most every
/// `PUBLISH_EVERY`, until the run is over (then once more, marked so).
fn keep_state(updates: &Receiver<Update>, shared: &Shared, alarm: Duration) {
    let start = Instant::now();
    let mut timing = CycleTiming::new(alarm);
    let mut state = ViewState { running: true, ..ViewState::default() };
    let mut sampled: Option<Instant> = None;
    let mut changed = true;
    let mut published = Instant::now();
    loop {
        let update = updates.recv_timeout(PUBLISH_EVERY);
        changed |= update.is_ok();
        let now = Instant::now();
        let t_s = now.duration_since(start).as_secs_f64();
        match update {
            Ok(Update::Photo(shot)) => {
                state.counters.photos += 1;
                state.photo = Some(PhotoView {
                    index: shot.index,
                    detections: shot.frame.detections.len(),
                    detect_ms: shot.detect_ms,
                });
                *shared.photo.lock().unwrap_or_else(|p| p.into_inner()) = Some(shot);
            }
            Ok(Update::Cycle(s, late)) => {
                state.counters.cycles += 1;
                if let Some(late) = late {
                    timing.add(late);
                }
                state.arm.joints_deg = s.joints.0.map(f64::to_degrees);
                state.arm.gripper_deg = s.gripper_rad.to_degrees();
                if sampled.is_none_or(|t| now.duration_since(t) >= SAMPLE_EVERY) {
                    sampled = Some(now);
                    state.arm.history_t_s.push_back(t_s);
                    state.arm.history_deg.push_back(state.arm.joints_deg);
                    while state.arm.history_t_s.front().is_some_and(|t| t_s - t > HISTORY.as_secs_f64()) {
                        state.arm.history_t_s.pop_front();
                        state.arm.history_deg.pop_front();
                    }
                }
            }
            Ok(Update::Step(step)) => state.apply(step, t_s),
            Err(RecvTimeoutError::Disconnected) => state.running = false,
            Err(RecvTimeoutError::Timeout) => {}
        }
        if changed && (published.elapsed() >= PUBLISH_EVERY || !state.running) {
            state.elapsed_s = t_s;
            state.control = ControlTiming::of(&timing, None);
            let json = serde_json::to_string(&state).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"));
            let mut s = shared.state.lock().unwrap_or_else(|p| p.into_inner());
            *s = (s.0 + 1, Arc::new(json));
            drop(s);
            shared.published.notify_all();
            published = Instant::now();
            changed = false;
        }
        if !state.running {
            shared.ended.store(true, Ordering::Relaxed);
            shared.published.notify_all();
            return;
        }
    }
}

/// The server: each connection on its own thread, at most `MAX_CLIENTS` at once (one more is answered 503).
fn serve(listener: &TcpListener, shared: &Arc<Shared>) {
    for stream in listener.incoming() {
        let Ok(mut stream) = stream else { continue };
        let _ = stream.set_read_timeout(Some(READ_LIMIT));
        let _ = stream.set_write_timeout(Some(WRITE_LIMIT));
        if shared.clients.fetch_add(1, Ordering::Relaxed) >= MAX_CLIENTS {
            shared.clients.fetch_sub(1, Ordering::Relaxed);
            let _ = respond(&mut stream, "503 Service Unavailable", "text/plain", b"too many connections\n", false);
            close(&mut stream, Duration::from_millis(50));
            continue;
        }
        let serving = Arc::clone(shared);
        let spawned = std::thread::Builder::new().name("view-client".into()).spawn(move || {
            let _ = answer(&mut stream, &serving);
            close(&mut stream, Duration::from_millis(500));
            serving.clients.fetch_sub(1, Ordering::Relaxed);
        });
        if spawned.is_err() {
            shared.clients.fetch_sub(1, Ordering::Relaxed);
        }
    }
}

/// Reads one request and answers it; the connection is closed after (an event stream: when the client goes, is
/// too slow to take a write, or the run is over).
fn answer(stream: &mut TcpStream, shared: &Shared) -> std::io::Result<()> {
    let Some(head) = read_head(stream)? else {
        return respond(stream, "400 Bad Request", "text/plain", b"bad request\n", false);
    };
    let mut words = head.lines().next().unwrap_or("").split_whitespace();
    let (Some(method), Some(target), Some(version)) = (words.next(), words.next(), words.next()) else {
        return respond(stream, "400 Bad Request", "text/plain", b"bad request line\n", false);
    };
    if !version.starts_with("HTTP/1.") {
        return respond(stream, "505 HTTP Version Not Supported", "text/plain", b"HTTP/1.x only\n", false);
    }
    let path = target.split(['?', '#']).next().unwrap_or("");
    if !["/", "/api/state", "/api/frame.jpg", "/api/events"].contains(&path) {
        return respond(stream, "404 Not Found", "text/plain", b"not found\n", false);
    }
    let head_only = match method {
        "GET" => false,
        "HEAD" => true,
        _ => {
            let text = "HTTP/1.1 405 Method Not Allowed\r\nAllow: GET, HEAD\r\nContent-Type: text/plain\r\n\
                        Content-Length: 19\r\nConnection: close\r\n\r\nmethod not allowed\n";
            return stream.write_all(text.as_bytes());
        }
    };
    match path {
        "/" => respond(stream, "200 OK", "text/html; charset=utf-8", PAGE.as_bytes(), head_only),
        "/api/state" => {
            let json = Arc::clone(&shared.state.lock().unwrap_or_else(|p| p.into_inner()).1);
            respond(stream, "200 OK", "application/json", json.as_bytes(), head_only)
        }
        "/api/frame.jpg" => match frame_jpeg(shared) {
            Ok(Some(jpeg)) => respond(stream, "200 OK", "image/jpeg", &jpeg, head_only),
            Ok(None) => respond(stream, "404 Not Found", "text/plain", b"no photo yet\n", head_only),
            Err(e) => respond(stream, "500 Internal Server Error", "text/plain", format!("{e:#}\n").as_bytes(), false),
        },
        _ => events(stream, shared, head_only),
    }
}

/// Closes a connection after its answer: the sending side first, then what the client still sends is read (for
/// at most `within` and 64 KiB) and dropped, so that the client gets the whole answer rather than a reset for
/// unread data.
fn close(stream: &mut TcpStream, within: Duration) {
    let _ = stream.shutdown(std::net::Shutdown::Write);
    let _ = stream.set_read_timeout(Some(within));
    let _ = std::io::copy(&mut stream.take(64 * 1024), &mut std::io::sink());
}

/// The request's head up to its blank line, or None if it is not text or is too long.
fn read_head(stream: &mut TcpStream) -> std::io::Result<Option<String>> {
    let mut head = Vec::new();
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        if head.len() > MAX_HEAD_BYTES {
            return Ok(None);
        }
        let n = stream.read(&mut buf)?;
        if n == 0 {
            return Ok(None);
        }
        head.extend_from_slice(&buf[..n]);
    }
    Ok(String::from_utf8(head).ok())
}

/// A whole answer, closing the connection after.
fn respond(stream: &mut TcpStream, status: &str, kind: &str, body: &[u8], head_only: bool) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nCache-Control: no-store\r\n\
         Connection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes())?;
    if !head_only {
        stream.write_all(body)?;
    }
    stream.flush()
}

/// The newest photo with its detections drawn, at half size (the page's), as JPEG: encoded once per photo, on the
/// first request for it (a tenth of a core at five photos a second while a page is open; nothing when none is).
fn frame_jpeg(shared: &Shared) -> Result<Option<Arc<Vec<u8>>>> {
    let Some(shot) = shared.photo.lock().unwrap_or_else(|p| p.into_inner()).clone() else { return Ok(None) };
    if let Some((index, jpeg)) = &*shared.jpeg.lock().unwrap_or_else(|p| p.into_inner()) {
        if *index == shot.index {
            return Ok(Some(Arc::clone(jpeg)));
        }
    }
    // The recording's viewing copy: half size, JPEG.
    let jpeg = Arc::new(encode_jpeg_preview(&annotate(&shot.photo, &shot.frame, &shared.colors)?)?);
    *shared.jpeg.lock().unwrap_or_else(|p| p.into_inner()) = Some((shot.index, Arc::clone(&jpeg)));
    Ok(Some(jpeg))
}

/// `/api/events`: the state as a server-sent event (`event: state`, `data:` the JSON) each time it is published,
/// a comment when idle, until the run is over or the client goes (or takes longer than `WRITE_LIMIT` to take a
/// write: nothing queues up for a slow client, it only ever gets the newest state).
fn events(stream: &mut TcpStream, shared: &Shared, head_only: bool) -> std::io::Result<()> {
    stream.write_all(
        b"HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n",
    )?;
    if head_only {
        return Ok(());
    }
    let mut sent = 0;
    loop {
        let (version, json) = {
            let guard = shared.state.lock().unwrap_or_else(|p| p.into_inner());
            let (guard, _) = shared
                .published
                .wait_timeout_while(guard, KEEP_ALIVE, |s| s.0 == sent && !shared.ended.load(Ordering::Relaxed))
                .unwrap_or_else(|p| p.into_inner());
            (guard.0, Arc::clone(&guard.1))
        };
        if version == sent {
            if shared.ended.load(Ordering::Relaxed) {
                return Ok(());
            }
            stream.write_all(b": still here\n\n")?;
        } else {
            sent = version;
            stream.write_all(format!("event: state\nid: {version}\ndata: {json}\n\n").as_bytes())?;
        }
        stream.flush()?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_loopback_without_public() {
        assert_eq!(parse_addr(DEFAULT_ADDR, false), Ok("127.0.0.1:8080".parse().unwrap()));
        assert!(parse_addr("[::1]:9000", false).is_ok());
        let e = parse_addr("0.0.0.0:8080", false).unwrap_err();
        assert!(e.contains("0.0.0.0:8080") && e.contains("--view-public"), "{e}");
        assert!(parse_addr("0.0.0.0:8080", true).is_ok());
        assert!(parse_addr("127.0.0.1", false).unwrap_err().contains("not an address with a port"));
    }

    /// Each object's state follows the loop's steps; the pass log keeps what happened in each pass.
    #[test]
    fn objects_follow_the_steps() {
        let mut s = ViewState::default();
        s.apply(Step::PassStart { pass: 1, photo: 3, detected: 2 }, 0.5);
        for (object, color) in [(0, "red"), (1, "blue")] {
            let kind = crate::vision::detect::Kind::Ball;
            s.apply(Step::Seen { object, color: color.into(), kind, robot_mm: [200.0, 0.0, 12.0] }, 0.5);
        }
        let pick = Step::Pick {
            object: 0,
            color: "red".into(),
            kind: crate::vision::detect::Kind::Ball,
            bin: "left".into(),
            robot_mm: [200.0, 0.0, 12.0],
            attempt: 1,
        };
        s.apply(pick, 1.0);
        assert_eq!(s.objects[0].state, "picking");
        s.apply(Step::Grasp { object: 0, held: true, gripper_deg: 10.0, gripper_ma: 80.0 }, 2.0);
        s.apply(Step::Drop { object: 0, bin: "left".into() }, 3.0);
        s.apply(Step::Judged { object: 0, sorted: true, reason: None }, 4.0);
        s.apply(Step::Skip { object: 1, reason: "out of reach".into() }, 4.0);
        assert_eq!((s.objects[0].state, s.objects[0].attempts), ("sorted", 1));
        assert_eq!((s.objects[1].state, s.objects[1].reason.as_deref()), ("skipped", Some("out of reach")));
        assert_eq!((s.counters.sorted, s.counters.skipped, s.counters.picks), (1, 1, 1));
        assert_eq!(s.passes[0].log.len(), 7, "{:?}", s.passes[0].log);
    }
}
