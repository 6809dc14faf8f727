//! A run recorded as it goes (`sorter run --record DIR`): every photo the controller saw, as a lossless PNG named by
//! its count and capture time, and one MCAP file with the photos, their detections, the control cycles (joint
//! states and goals), the planned moves and the loop's steps, each on its own topic, JSON-encoded with a JSON
//! schema; the inputs the run used and its report beside them.
//!
//! Observing only queues (bounded: a photo or a message that finds the queue full is dropped and counted, never
//! waited for). A sending thread copies what is queued into a pipe to the writer, a process of its own in its own
//! session ([`super::record_writer`]), which encodes and writes: the encoding's CPU time is not taken from the
//! control loop's share of a busy machine, and memory stays bounded however long the run. The writer ends with the
//! run (the pipe closes, it finishes the MCAP file), and with the sorter if it dies; if the writer dies or falls
//! silent, the run goes on unrecorded and its report says so.

use super::observe::Shot;
use super::observe::{Event, Observer};
pub use super::record_writer::{RecordStats, WriterTime, MCAP_FILE, PHOTOS_DIR};
use super::record_writer::{ThreadClock, EVENTS, PLAN};
use crate::arm::ArmState;
use crate::config::Config;
use crate::kinematics::Joints;
use crate::vision::detect::Detection;
use crate::vision::storage::ExtrinsicsFile;
use anyhow::{Context, Result};
use nalgebra::Isometry3;
use serde_json::{json, Value};
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// The hidden subcommand of the `sorter` binary that is the writer (`sorter record-writer DIR`).
pub const WRITER_COMMAND: &str = "record-writer";
/// Photos waiting to be sent at most (each a full-size BGR image: 2.8 MB at 1280x720).
const MAX_QUEUED_PHOTOS: usize = 12;
/// Other messages waiting to be sent at most (a few hundred bytes each; a minute of control cycles).
const MAX_QUEUED_MESSAGES: usize = 6000;
/// The pipe to the writer's size (Linux's largest for an unprivileged process, by default).
const PIPE_BYTES: i32 = 1 << 20;
/// How long the writer may take, once the run has ended, to write what is left and finish the file: then it is
/// stopped and the recording said to have failed (it has at most a queue of photos to write, well under a second
/// on an idle machine).
const FINISH_WAIT: Duration = Duration::from_secs(30);

/// A message waiting to be sent, stamped (ns on the recording's clock) as it was queued.
enum Queued {
    Photo(Arc<Shot>),
    State(ArmState),
    Goal(Joints),
    Json(u8, Value),
    /// The recording is finished: what was queued before is sent, then the pipe closed.
    End,
}

/// The writer process and the threads that talk to it.
struct Writing {
    child: Child,
    /// Returns its CPU time (ms) and why sending stopped early, if it did.
    sender: JoinHandle<(f64, Option<String>)>,
    /// Returns the writer's last account of what it wrote.
    progress: JoinHandle<RecordStats>,
}

/// A recording in progress: an [`Observer`] that queues, a thread that sends, the process that writes.
pub struct Recorder {
    /// The recording's clock: monotonic, from its start; `unix_ns` is the wall-clock time then, added to every
    /// stamp so that tools show the time of day (the offset is one constant: order and intervals are the monotonic
    /// clock's).
    start: Instant,
    unix_ns: u64,
    /// The queue to the sender: a bounded channel whose sender never waits (`try_send`), so an observed thread
    /// never blocks on the writer, whatever its priority.
    queue: SyncSender<(u64, Queued)>,
    photos_queued: AtomicUsize,
    dropped_photos: AtomicU64,
    dropped_messages: AtomicU64,
    writing: Mutex<Option<Writing>>,
}

impl Recorder {
    /// Starts recording into `dir` (which must exist): creates its photo folder, starts the writer (`program`, the
    /// `sorter` binary, run as `program record-writer DIR`) and waits for it to have created the MCAP file.
    pub fn start(dir: &Path, program: &Path) -> Result<Arc<Recorder>> {
        let photos = dir.join(PHOTOS_DIR);
        std::fs::create_dir_all(&photos).with_context(|| format!("creating {}", photos.display()))?;
        let mut child = Command::new(program)
            .arg(WRITER_COMMAND)
            .arg(dir)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting the recording's writer ({})", program.display()))?;
        let (Some(pipe), Some(out)) = (child.stdin.take(), child.stdout.take()) else {
            anyhow::bail!("starting the recording's writer: no pipe to it");
        };
        // A pipe of PIPE_BYTES, not the usual 64 kB: a photo goes through in a few writes, not forty.
        let _ = nix::fcntl::fcntl(&pipe, nix::fcntl::FcntlArg::F_SETPIPE_SZ(PIPE_BYTES));
        let mut lines = BufReader::new(out).lines();
        // Its first account: it has created the MCAP file.
        let first = lines.next().and_then(|l| serde_json::from_str::<RecordStats>(&l.ok()?).ok());
        let Some(first) = first else {
            let status = child.wait().context("waiting for the recording's writer")?;
            anyhow::bail!("the recording's writer did not start ({status}; its error, if any, is above)");
        };
        let progress = std::thread::Builder::new()
            .name("recording-progress".into())
            .spawn(move || {
                crate::priority::lower();
                lines.map_while(|l| l.ok()).fold(first, |last, l| serde_json::from_str(&l).unwrap_or(last))
            })
            .context("starting the recording's threads")?;
        let unix_ns = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        let (queue, queued) = std::sync::mpsc::sync_channel(MAX_QUEUED_MESSAGES + MAX_QUEUED_PHOTOS);
        let recorder = Arc::new(Recorder {
            start: Instant::now(),
            unix_ns,
            queue,
            photos_queued: AtomicUsize::new(0),
            dropped_photos: AtomicU64::new(0),
            dropped_messages: AtomicU64::new(0),
            writing: Mutex::new(None),
        });
        let sending = Arc::clone(&recorder);
        let sender = std::thread::Builder::new()
            .name("recording-sender".into())
            .spawn(move || {
                crate::priority::lower();
                sending.send_all(&queued, pipe)
            })
            .context("starting the recording's threads")?;
        *recorder.writing.lock().unwrap_or_else(|p| p.into_inner()) = Some(Writing { child, sender, progress });
        Ok(recorder)
    }

    /// Stops recording: what is queued is sent and written, the MCAP file finished (the writer is stopped if it
    /// takes longer than `FINISH_WAIT`). What was written and dropped, and why the recording failed if it did.
    pub fn finish(&self) -> RecordStats {
        let writing = self.writing.lock().unwrap_or_else(|p| p.into_inner()).take();
        let Some(Writing { mut child, sender, progress }) = writing else {
            return RecordStats { error: Some("already finished".into()), ..RecordStats::default() };
        };
        let deadline = Instant::now() + FINISH_WAIT;
        let mut stopped = false;
        // Past the deadline the writer is stopped: the sender, if blocked on the pipe, then fails and drains.
        let mut wait = |child: &mut Child| {
            if Instant::now() > deadline && !stopped {
                stopped = true;
                let _ = child.kill();
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        while let Err(TrySendError::Full(_)) = self.queue.try_send((0, Queued::End)) {
            wait(&mut child);
        }
        while !sender.is_finished() {
            wait(&mut child);
        }
        let (send_ms, send_error) = sender.join().unwrap_or((0.0, Some("the recording's sender panicked".into())));
        let status = loop {
            match child.try_wait() {
                Ok(Some(status)) => break Some(status),
                Ok(None) => wait(&mut child),
                Err(_) => break None,
            }
        };
        let mut stats = progress.join().unwrap_or_default();
        if let Some(ended) = early_end(status, stopped) {
            stats.error = Some(ended);
        }
        if let Some(e) = send_error {
            stats.error.get_or_insert(e);
        }
        stats.writer_ms.send = send_ms;
        stats.dropped_photos = self.dropped_photos.load(Ordering::Relaxed);
        stats.dropped_messages = self.dropped_messages.load(Ordering::Relaxed);
        stats
    }

    /// Nanoseconds on the recording's clock at `t`.
    fn stamp(&self, t: Instant) -> u64 {
        self.unix_ns + t.saturating_duration_since(self.start).as_nanos() as u64
    }

    /// Queues `item`, stamped now, or drops and counts it if the queue is full (for a photo: if
    /// `MAX_QUEUED_PHOTOS` are waiting already). Never waits.
    fn push(&self, item: Queued) {
        let photo = matches!(item, Queued::Photo(_));
        if photo && self.photos_queued.fetch_add(1, Ordering::Relaxed) >= MAX_QUEUED_PHOTOS {
            self.photos_queued.fetch_sub(1, Ordering::Relaxed);
            self.dropped_photos.fetch_add(1, Ordering::Relaxed);
            return;
        }
        match self.queue.try_send((self.stamp(Instant::now()), item)) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) if photo => {
                self.photos_queued.fetch_sub(1, Ordering::Relaxed);
                self.dropped_photos.fetch_add(1, Ordering::Relaxed);
            }
            Err(TrySendError::Full(_)) => {
                self.dropped_messages.fetch_add(1, Ordering::Relaxed);
            }
            // Finished: nothing more is recorded.
            Err(TrySendError::Disconnected(_)) => {}
        }
    }

    /// The sending thread: sends what is queued, in order, until the end, then closes the pipe (the writer then
    /// finishes). If the writer has gone, the rest is taken off the queue and let go. Its CPU time (ms) and why
    /// sending stopped, if it did.
    fn send_all(&self, queued: &Receiver<(u64, Queued)>, pipe: ChildStdin) -> (f64, Option<String>) {
        let mut clock = ThreadClock::start();
        let mut out = BufWriter::new(pipe);
        let mut failed = None;
        for (t, item) in queued.iter() {
            if matches!(item, Queued::End) {
                break;
            }
            if matches!(item, Queued::Photo(_)) {
                self.photos_queued.fetch_sub(1, Ordering::Relaxed);
            }
            if failed.is_some() {
                continue;
            }
            if let Err(e) = self.send(&mut out, t, item).and_then(|()| Ok(out.flush()?)) {
                failed = Some(format!("sending to the recording's writer: {e:#}"));
            }
        }
        drop(out);
        (clock.lap(), failed)
    }

    /// Sends one queued item.
    fn send(&self, out: &mut impl Write, t: u64, item: Queued) -> Result<()> {
        use super::record_writer::{send_goal, send_json, send_photo, send_state};
        match item {
            Queued::Photo(shot) => {
                let frame = &shot.frame;
                let about = json!({
                    "photo": shot.index,
                    "taken_ns": self.stamp(shot.taken),
                    "taken_ms": shot.taken.saturating_duration_since(self.start).as_millis() as u64,
                    "capture_ms": shot.capture_ms,
                    "detect_ms": shot.detect_ms,
                    "detections": frame.detections.iter().map(Detection::json).collect::<Vec<_>>(),
                    "rejected": frame.rejected.iter().filter(|r| !r.speck)
                        .map(|r| json!({"pixel": [r.pixel.x, r.pixel.y], "reason": r.reason})).collect::<Vec<_>>(),
                });
                use opencv::prelude::*;
                anyhow::ensure!(shot.photo.typ() == opencv::core::CV_8UC3, "a photo to record is not 8-bit BGR");
                let pixels = crate::vision::photo::pixel_bytes(&shot.photo)?;
                send_photo(out, t, &about, shot.photo.rows() as u32, shot.photo.cols() as u32, &pixels)
            }
            Queued::State(s) => send_state(out, t, &s),
            Queued::Goal(g) => send_goal(out, t, &g),
            Queued::Json(topic, v) => send_json(out, t, topic, &v),
            Queued::End => Ok(()),
        }
    }
}

/// Why the writer ended early, if it did: it exited with a failure or a signal, or was stopped for taking too long.
fn early_end(status: Option<ExitStatus>, stopped: bool) -> Option<String> {
    let why = match status {
        _ if stopped => {
            format!("the recording's writer took over {} s to finish and was stopped", FINISH_WAIT.as_secs())
        }
        Some(s) if s.success() => return None,
        Some(s) => format!("the recording's writer ended early ({s})"),
        None => "the recording's writer could not be waited for".to_string(),
    };
    Some(why + ": the run went on unrecorded; the counts are what it had written by its last photo")
}

impl Observer for Recorder {
    fn observe(&self, event: &Event<'_>) {
        match event {
            Event::Photo(shot) => self.push(Queued::Photo(Arc::clone(shot))),
            Event::Cycle { goal, state, .. } => {
                if let Some(g) = goal {
                    self.push(Queued::Goal(**g));
                }
                self.push(Queued::State(**state));
            }
            Event::Planned { what, object, segments } => {
                let segments: Vec<Value> = segments
                    .iter()
                    .map(|(name, s)| {
                        json!({
                            "name": name,
                            "t_s": s.iter().map(|p| p.t_s).collect::<Vec<_>>(),
                            "position_rad": s.iter().map(|p| p.joints.0).collect::<Vec<_>>(),
                        })
                    })
                    .collect();
                self.push(Queued::Json(PLAN, json!({"what": what, "object": object, "segments": segments})));
            }
            Event::Step(step) => {
                let v =
                    serde_json::to_value(step).unwrap_or_else(|e| json!({"event": "error", "reason": e.to_string()}));
                self.push(Queued::Json(EVENTS, v));
            }
        }
    }
}

/// The config file's name in a recording's folder.
pub const CONFIG_FILE: &str = "config.toml";
/// The camera calibration's and the registration's names in a recording's folder.
pub const CALIBRATION_FILE: &str = "camera.yml";
pub const EXTRINSICS_FILE: &str = "extrinsics.yml";
/// The run report's name in a recording's folder.
pub const REPORT_FILE: &str = "report.json";

/// Refuses a folder that already holds a recording (it would be mixed with this one's).
pub fn check_dir(dir: &Path) -> Result<(), String> {
    match [MCAP_FILE, PHOTOS_DIR, REPORT_FILE].iter().find(|f| dir.join(f).exists()) {
        Some(f) => Err(format!("{} already holds a recording ({f}): choose another folder", dir.display())),
        None => Ok(()),
    }
}

/// Removes what a finished recorder wrote into `dir` (for a run that failed before the cell started), as far as
/// it can: the folder itself stays.
pub fn discard(dir: &Path) {
    let _ = std::fs::remove_file(dir.join(MCAP_FILE));
    let _ = std::fs::remove_dir_all(dir.join(PHOTOS_DIR));
}

/// What a run measured before sorting (`--handeye`) and sorted with: the board's pose in the robot frame, and the
/// registration it was measured through, if any.
pub struct Measured<'a> {
    pub board: &'a Isometry3<f64>,
    pub extrinsics: Option<&'a ExtrinsicsFile>,
}

/// Writes what the run used into the recording: the config file (the built-in one's text without one), the
/// calibration and the registration; with `measured`, what the run sorted with instead of what it was given: the
/// config with the measured board pose, and the registration measured through.
pub fn save_inputs(
    dir: &Path,
    config: Option<&Path>,
    calibration: &Path,
    extrinsics: &Path,
    measured: Option<Measured<'_>>,
) -> Result<()> {
    let text = match config {
        Some(from) => crate::files::read_text(from)?,
        None => crate::config::BUILT_IN.to_string(),
    };
    let text = match measured {
        Some(ref m) => Config::with_board_pose(&text, config.unwrap_or(Path::new("the built-in config")), m.board)?,
        None => text,
    };
    let config_to = dir.join(CONFIG_FILE);
    std::fs::write(&config_to, text).with_context(|| format!("writing {}", config_to.display()))?;
    let calibration_to = dir.join(CALIBRATION_FILE);
    std::fs::copy(calibration, &calibration_to)
        .with_context(|| format!("copying {} into {}", calibration.display(), calibration_to.display()))?;
    let extrinsics_to = dir.join(EXTRINSICS_FILE);
    match measured.and_then(|m| m.extrinsics) {
        Some(e) => crate::vision::storage::save_extrinsics(&extrinsics_to, e)?,
        None => std::fs::copy(extrinsics, &extrinsics_to)
            .map(drop)
            .with_context(|| format!("copying {} into {}", extrinsics.display(), extrinsics_to.display()))?,
    }
    Ok(())
}

/// Writes the run report (and what the recording wrote and dropped, as its `recording` key) into the recording.
pub fn save_report(dir: &Path, mut report: Value, stats: &RecordStats) -> Result<()> {
    report["recording"] = serde_json::to_value(stats)?;
    let path = dir.join(REPORT_FILE);
    let text = serde_json::to_string_pretty(&report)? + "\n";
    crate::vision::storage::write_file_atomically(&path, text.as_bytes())
}

/// What a recording's folder holds for a replay: its photos, and the config, calibration and registration it was
/// made with (None where the file is not there).
pub struct Replay {
    pub photos: PathBuf,
    pub config: Option<PathBuf>,
    pub calibration: Option<PathBuf>,
    pub extrinsics: Option<PathBuf>,
}

impl Replay {
    /// The recording in `dir`, if it is one (it has a photo folder).
    pub fn find(dir: &Path) -> Option<Replay> {
        let photos = dir.join(PHOTOS_DIR);
        let file = |name: &str| Some(dir.join(name)).filter(|p| p.is_file());
        photos.is_dir().then(|| Replay {
            photos,
            config: file(CONFIG_FILE),
            calibration: file(CALIBRATION_FILE),
            extrinsics: file(EXTRINSICS_FILE),
        })
    }
}
