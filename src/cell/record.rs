//! A run recorded as it goes (`sorter run --record DIR`): every photo the controller saw, as a lossless PNG named by
//! its count and capture time, and one MCAP file with the photos, their detections, the control cycles (joint
//! states and goals), the planned moves and the loop's steps, each on its own topic, JSON-encoded with a JSON
//! schema. Observing only queues (bounded: a photo or a message that finds the queue full is dropped and counted,
//! never waited for); a writer thread encodes and writes, so memory stays bounded however long the run.
//!
//! The writer runs at ordinary priority and its encoding is kept cheap (about 17 ms of CPU a 1280x720 photo on a
//! loaded machine): on a busy machine the kernel shares the CPU between sessions (their autogroups) before it
//! shares it between a process's threads, so whatever time the writer spends runnable counts against the control
//! loop's share, however low its own priority. A writer at idle priority was starved yet runnable most of the run and made the loop's
//! p99 lateness two to three times worse; one at ordinary priority that does its little work at once costs it less
//! (README.md, Performance, has the figures).

use super::feed::Shot;
use super::observe::{Event, Observer};
use crate::arm::ArmState;
use crate::config::Config;
use crate::handeye::HandEye;
use crate::kinematics::Joints;
use crate::vision::detect::Detection;
use anyhow::{Context, Result};
use base64::Engine;
use opencv::core::Vector;
use serde::Serialize;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// The MCAP file's name in a recording's folder.
pub const MCAP_FILE: &str = "run.mcap";
/// The folder of photos in a recording's folder.
pub const PHOTOS_DIR: &str = "photos";
/// Photos waiting to be written at most (each a full-size BGR image: 2.8 MB at 1280x720).
const MAX_QUEUED_PHOTOS: usize = 12;
/// The photos in the MCAP file are for viewing (the lossless photos are the PNG files): JPEG at this quality, this
/// fraction of the photo's width and height. At 1280x720: 640x360, about 23 kB and 3.0-3.5 ms of CPU a photo (at
/// full size and quality 90 it was 117 kB and 9.5 ms).
const JPEG_QUALITY: i32 = 80;
const JPEG_SCALE: f64 = 0.5;
/// Other messages waiting to be written at most (a few hundred bytes each; a minute of control cycles).
const MAX_QUEUED_MESSAGES: usize = 6000;

/// The topics of the MCAP file: name, schema name, JSON schema.
const TOPICS: [(&str, &str, &str); 6] = [
    ("/camera/image", "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA),
    ("/detections", "sorter.Detections", DETECTIONS_SCHEMA),
    ("/arm/joint_states", "sorter.JointStates", JOINT_STATES_SCHEMA),
    ("/arm/joint_goals", "sorter.JointGoals", JOINT_GOALS_SCHEMA),
    ("/plan", "sorter.PlannedMove", PLANNED_SCHEMA),
    ("/events", "sorter.Event", EVENT_SCHEMA),
];
const IMAGE: usize = 0;
const DETECTIONS: usize = 1;
const STATES: usize = 2;
const GOALS: usize = 3;
const PLAN: usize = 4;
const EVENTS: usize = 5;

const COMPRESSED_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","type":"object","properties":{
"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},
"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#;
const DETECTIONS_SCHEMA: &str = r#"{"title":"sorter.Detections","type":"object","properties":{
"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},
"photo":{"type":"integer"},"capture_ms":{"type":"number"},"detect_ms":{"type":"number"},
"detections":{"type":"array","items":{"type":"object","properties":{"color":{"type":"string"},"kind":{"type":"string"},
"pixel":{"type":"array","items":{"type":"number"}},"radius_px":{"type":"number"},"color_share":{"type":"number"},
"robot_mm":{"type":"array","items":{"type":"number"}}}}},
"rejected":{"type":"array","items":{"type":"object","properties":{"pixel":{"type":"array","items":{"type":"number"}},"reason":{"type":"string"}}}}}}"#;
const JOINT_STATES_SCHEMA: &str = r#"{"title":"sorter.JointStates","type":"object","properties":{
"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},
"position_rad":{"type":"array","items":{"type":"number"}},"velocity_rad_s":{"type":"array","items":{"type":"number"}},
"current_ma":{"type":"array","items":{"type":"number"}},"gripper_rad":{"type":"number"},"gripper_current_ma":{"type":"number"}}}"#;
const JOINT_GOALS_SCHEMA: &str = r#"{"title":"sorter.JointGoals","type":"object","properties":{
"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},
"position_rad":{"type":"array","items":{"type":"number"}}}}"#;
const PLANNED_SCHEMA: &str = r#"{"title":"sorter.PlannedMove","type":"object","properties":{
"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},
"what":{"type":"string"},"object":{"type":["integer","null"]},
"segments":{"type":"array","items":{"type":"object","properties":{"name":{"type":"string"},
"t_s":{"type":"array","items":{"type":"number"}},"position_rad":{"type":"array","items":{"type":"array","items":{"type":"number"}}}}}}}}"#;
const EVENT_SCHEMA: &str = r#"{"title":"sorter.Event","type":"object","properties":{
"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},
"event":{"type":"string","enum":["pass_start","seen","pick","grasp","drop","judged","skip","follow"]}}}"#;

/// What a recording wrote, and what it could not keep up with.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RecordStats {
    pub photos: u64,
    /// Messages written to the MCAP file, photos included.
    pub messages: u64,
    /// Photos and other messages dropped because the writer had fallen behind (the queue was full).
    pub dropped_photos: u64,
    pub dropped_messages: u64,
    /// Why writing stopped early, if it did (the run went on unrecorded).
    pub error: Option<String>,
    /// Where the writer's time went (ms, summed over the run).
    pub writer_ms: WriterTime,
}

/// The writer thread's CPU time by step (ms, summed): encoding the photos as PNG and as JPEG, writing the PNG
/// files, making the messages' JSON (the photos' base64 included), and writing the MCAP file; and how long it
/// waited, ready to run, for a CPU (`waited`: long on a busy machine). From the kernel's account of the thread
/// (Linux's schedstat); where that cannot be read, the steps' wall-clock time and `waited` 0.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct WriterTime {
    pub png: f64,
    pub jpeg: f64,
    pub photo_files: f64,
    pub json: f64,
    pub mcap: f64,
    pub waited: f64,
}

/// The calling thread's clock: its CPU time, from the kernel's account of it (`/proc/thread-self/schedstat`: ns
/// run, ns waited ready to run), or the wall clock where that cannot be read.
struct ThreadClock {
    schedstat: Option<File>,
    wall: Instant,
    /// The CPU time at the last lap, and at the start (ns run, ns waited).
    last: (u64, u64),
    first: (u64, u64),
}

impl ThreadClock {
    /// The clock of the calling thread (the file names the thread that opens it).
    fn start() -> ThreadClock {
        let schedstat = File::open("/proc/thread-self/schedstat").ok();
        let mut clock = ThreadClock { schedstat, wall: Instant::now(), last: (0, 0), first: (0, 0) };
        clock.last = clock.read().unwrap_or_default();
        clock.first = clock.last;
        clock
    }

    fn read(&mut self) -> Option<(u64, u64)> {
        use std::os::unix::fs::FileExt;
        let mut buf = [0u8; 96];
        let n = self.schedstat.as_ref()?.read_at(&mut buf, 0).ok()?;
        let text = std::str::from_utf8(&buf[..n]).ok()?;
        let mut fields = text.split_whitespace().map(|w| w.parse::<u64>().ok());
        let read = (fields.next()??, fields.next()??);
        if read.0 == 0 && read.1 == 0 {
            // A kernel without the account: its file reads zeros.
            self.schedstat = None;
            return None;
        }
        Some(read)
    }

    /// Milliseconds of the thread's CPU time (or of the wall clock) since the last lap.
    fn lap(&mut self) -> f64 {
        let now = Instant::now();
        let wall_ms = (now - self.wall).as_secs_f64() * 1e3;
        self.wall = now;
        match self.read() {
            Some(read) => {
                let ms = read.0.saturating_sub(self.last.0) as f64 / 1e6;
                self.last = read;
                ms
            }
            None => wall_ms,
        }
    }

    /// Milliseconds the thread has waited ready to run since its clock started (0 where that is not known).
    fn waited_ms(&mut self) -> f64 {
        match self.read() {
            Some(read) => read.1.saturating_sub(self.first.1) as f64 / 1e6,
            None => 0.0,
        }
    }
}

/// A message waiting for the writer, stamped (ns on the recording's clock) as it was queued.
enum Queued {
    Photo(Arc<Shot>),
    State(ArmState),
    Goal(Joints),
    Json(usize, Value),
    /// The recording is finished: what was queued before is written, then the file closed.
    End,
}

/// A recording in progress: an [`Observer`] that queues, and the thread that writes.
pub struct Recorder {
    dir: PathBuf,
    /// The recording's clock: monotonic, from its start; `unix_ns` is the wall-clock time then, added to every
    /// stamp so that tools show the time of day (the offset is one constant: order and intervals are the monotonic
    /// clock's).
    start: Instant,
    unix_ns: u64,
    /// The queue to the writer: a bounded channel whose sender never waits (`try_send`), so an observed thread
    /// never blocks on the writer, whatever its priority.
    queue: SyncSender<(u64, Queued)>,
    photos_queued: AtomicUsize,
    dropped_photos: AtomicU64,
    dropped_messages: AtomicU64,
    writer: Mutex<Option<JoinHandle<RecordStats>>>,
}

impl Recorder {
    /// Starts recording into `dir` (which must exist): creates its photo folder and the MCAP file, and starts the
    /// writer thread.
    pub fn start(dir: &Path) -> Result<Arc<Recorder>> {
        let photos = dir.join(PHOTOS_DIR);
        std::fs::create_dir_all(&photos).with_context(|| format!("creating {}", photos.display()))?;
        let path = dir.join(MCAP_FILE);
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut mcap =
            mcap::Writer::new(BufWriter::new(file)).with_context(|| format!("starting {}", path.display()))?;
        let mut channels = [0u16; TOPICS.len()];
        for (k, (topic, schema, text)) in TOPICS.iter().enumerate() {
            let schema_id = mcap.add_schema(schema, "jsonschema", text.as_bytes())?;
            channels[k] = mcap.add_channel(schema_id, topic, "json", &BTreeMap::new())?;
        }
        let unix_ns = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        let (queue, queued) = std::sync::mpsc::sync_channel(MAX_QUEUED_MESSAGES + MAX_QUEUED_PHOTOS);
        let recorder = Arc::new(Recorder {
            dir: dir.to_path_buf(),
            start: Instant::now(),
            unix_ns,
            queue,
            photos_queued: AtomicUsize::new(0),
            dropped_photos: AtomicU64::new(0),
            dropped_messages: AtomicU64::new(0),
            writer: Mutex::new(None),
        });
        let writing = Arc::clone(&recorder);
        let handle = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || writing.write_all(&queued, mcap, channels, path))
            .context("starting the recording's writer thread")?;
        *recorder.writer.lock().unwrap_or_else(|p| p.into_inner()) = Some(handle);
        Ok(recorder)
    }

    /// Stops recording: what is queued is written, the MCAP file finished. What was written and dropped.
    pub fn finish(&self) -> RecordStats {
        let handle = self.writer.lock().unwrap_or_else(|p| p.into_inner()).take();
        let Some(handle) = handle else {
            return RecordStats { error: Some("already finished".into()), ..RecordStats::default() };
        };
        // Waits for room if the queue is full: the run is over, nothing else waits on it.
        let _ = self.queue.send((0, Queued::End));
        let mut stats = handle.join().unwrap_or_else(|_| RecordStats {
            error: Some("the writer thread panicked".into()),
            ..RecordStats::default()
        });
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

    /// The writer thread: writes what is queued, in order, until the end. A message's log time is its stamp, or
    /// the one before it if later (two threads can stamp, then queue, in the other order): the file is in log-time
    /// order. A failure to write ends the recording (said in its stats); the run goes on.
    fn write_all(
        &self,
        queued: &Receiver<(u64, Queued)>,
        mut mcap: mcap::Writer<BufWriter<File>>,
        channels: [u16; TOPICS.len()],
        path: PathBuf,
    ) -> RecordStats {
        let mut stats = RecordStats::default();
        let mut clock = ThreadClock::start();
        let mut sequence = [0u32; TOPICS.len()];
        let mut failed = None;
        let mut last = 0;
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
            let t = t.max(last);
            last = t;
            let written = self.encode(t, item, &mut stats, &mut clock).and_then(|messages| {
                for (topic, data) in messages {
                    sequence[topic] += 1;
                    let header = mcap::records::MessageHeader {
                        channel_id: channels[topic],
                        sequence: sequence[topic],
                        log_time: t,
                        publish_time: t,
                    };
                    mcap.write_to_known_channel(&header, &data)?;
                    stats.messages += 1;
                }
                stats.writer_ms.mcap += clock.lap();
                Ok(())
            });
            if let Err(e) = written {
                failed = Some(format!("{e:#}"));
            }
        }
        if let Err(e) = mcap.finish() {
            failed.get_or_insert(format!("finishing {}: {e}", path.display()));
        }
        stats.writer_ms.mcap += clock.lap();
        stats.writer_ms.waited = clock.waited_ms();
        stats.error = failed;
        stats
    }

    /// The MCAP messages (topic, JSON) of one queued item; a photo is also written to the photo folder.
    fn encode(
        &self,
        t: u64,
        item: Queued,
        stats: &mut RecordStats,
        clock: &mut ThreadClock,
    ) -> Result<Vec<(usize, Vec<u8>)>> {
        let stamp = json!({"sec": t / 1_000_000_000, "nsec": t % 1_000_000_000});
        let messages = match item {
            Queued::Photo(shot) => {
                let taken = self.stamp(shot.taken);
                let png = encode_png(&shot.photo)?;
                stats.writer_ms.png += clock.lap();
                let jpeg = encode_jpeg_preview(&shot.photo)?;
                stats.writer_ms.jpeg += clock.lap();
                let name = photo_name(shot.index, shot.taken.saturating_duration_since(self.start).as_millis());
                let file = self.dir.join(PHOTOS_DIR).join(&name);
                std::fs::write(&file, &png).with_context(|| format!("writing {}", file.display()))?;
                stats.writer_ms.photo_files += clock.lap();
                stats.photos += 1;
                let taken = json!({"sec": taken / 1_000_000_000, "nsec": taken % 1_000_000_000});
                let image = json!({
                    "timestamp": taken,
                    "frame_id": "camera",
                    "format": "jpeg",
                    "data": base64::engine::general_purpose::STANDARD.encode(&jpeg),
                });
                let frame = &shot.frame;
                let detections = json!({
                    "timestamp": taken,
                    "photo": shot.index,
                    "file": format!("{PHOTOS_DIR}/{name}"),
                    "capture_ms": shot.capture_ms,
                    "detect_ms": shot.detect_ms,
                    "detections": frame.detections.iter().map(Detection::json).collect::<Vec<_>>(),
                    "rejected": frame.rejected.iter().filter(|r| !r.speck)
                        .map(|r| json!({"pixel": [r.pixel.x, r.pixel.y], "reason": r.reason})).collect::<Vec<_>>(),
                });
                vec![(IMAGE, image), (DETECTIONS, detections)]
            }
            Queued::State(s) => vec![(
                STATES,
                json!({
                    "timestamp": stamp,
                    "position_rad": s.joints.0,
                    "velocity_rad_s": s.velocity.0,
                    "current_ma": s.current_ma,
                    "gripper_rad": s.gripper_rad,
                    "gripper_current_ma": s.gripper_current_ma,
                }),
            )],
            Queued::Goal(g) => vec![(GOALS, json!({"timestamp": stamp, "position_rad": g.0}))],
            Queued::Json(topic, mut v) => {
                v["timestamp"] = stamp;
                vec![(topic, v)]
            }
            Queued::End => Vec::new(),
        };
        let encoded = messages.into_iter().map(|(topic, v)| Ok((topic, serde_json::to_vec(&v)?))).collect();
        stats.writer_ms.json += clock.lap();
        encoded
    }
}

impl Observer for Recorder {
    fn observe(&self, event: &Event<'_>) {
        match event {
            Event::Photo(shot) => self.push(Queued::Photo(Arc::clone(shot))),
            Event::Cycle { goal, state } => {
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

/// A photo's file name: its count in the feed and its capture time (ms from the recording's start), so that the
/// names sort in capture order.
fn photo_name(index: u64, t_ms: u128) -> String {
    format!("{index:06}_{t_ms:08}ms.png")
}

/// The photo (8-bit BGR) as a lossless PNG without compression (stored deflate blocks, no filter): the pixels
/// reordered to RGB and checksummed, about 10 ms of CPU at 1280x720 on a loaded machine where the `png` crate's
/// fastest compressor took 22-25 ms (its files were half the size: 1.4 MB against 2.8).
fn encode_png(photo: &opencv::core::Mat) -> Result<Vec<u8>> {
    use opencv::prelude::*;
    anyhow::ensure!(photo.typ() == opencv::core::CV_8UC3, "a photo to record is not 8-bit BGR");
    let bgr = crate::vision::photo::pixel_bytes(photo)?;
    let row = photo.cols() as usize * 3;
    let stored = fdeflate::StoredOnlyCompressor::<()>::compressed_size(bgr.len() + photo.rows() as usize);
    let mut zlib = fdeflate::StoredOnlyCompressor::new(std::io::Cursor::new(Vec::with_capacity(stored)))?;
    // Each row: its filter type (0, none), then its pixels.
    let mut line = vec![0u8; row + 1];
    for pixels in bgr.chunks_exact(row) {
        for (rgb, bgr) in line[1..].chunks_exact_mut(3).zip(pixels.chunks_exact(3)) {
            rgb.copy_from_slice(&[bgr[2], bgr[1], bgr[0]]);
        }
        zlib.write_data(&line)?;
    }
    let idat = zlib.finish()?.into_inner();
    let mut out = Vec::with_capacity(idat.len() + 64);
    let mut encoder = png::Encoder::new(&mut out, photo.cols() as u32, photo.rows() as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().context("encoding a photo as PNG")?;
    writer.write_chunk(png::chunk::IDAT, &idat).context("encoding a photo as PNG")?;
    writer.finish().context("encoding a photo as PNG")?;
    Ok(out)
}

/// The photo for viewing in the MCAP file: scaled by `JPEG_SCALE`, JPEG at `JPEG_QUALITY`.
pub(super) fn encode_jpeg_preview(photo: &opencv::core::Mat) -> Result<Vec<u8>> {
    let mut small = opencv::core::Mat::default();
    let zero = opencv::core::Size::default();
    opencv::imgproc::resize(photo, &mut small, zero, JPEG_SCALE, JPEG_SCALE, opencv::imgproc::INTER_AREA)
        .context("scaling a photo down")?;
    encode(&small, ".jpg", opencv::imgcodecs::IMWRITE_JPEG_QUALITY, JPEG_QUALITY)
}

/// The photo encoded as `ext` (".png", ".jpg") with one OpenCV parameter.
pub(super) fn encode(photo: &opencv::core::Mat, ext: &str, param: i32, value: i32) -> Result<Vec<u8>> {
    let mut buf = Vector::<u8>::new();
    let params = Vector::from_slice(&[param, value]);
    let encoded = opencv::imgcodecs::imencode(ext, photo, &mut buf, &params)
        .with_context(|| format!("encoding a photo as {ext}"))?;
    anyhow::ensure!(encoded, "OpenCV could not encode a photo as {ext}");
    Ok(buf.as_slice().to_vec())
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

/// Writes what the run used into the recording: the config file (the built-in one's text without one), the
/// calibration and the registration; with `measured` (`--handeye`), what the run sorted with instead of what it was
/// given: the config with the measured board pose, and the registration measured through.
pub fn save_inputs(
    dir: &Path,
    config: Option<&Path>,
    calibration: &Path,
    extrinsics: &Path,
    measured: Option<&HandEye>,
) -> Result<()> {
    let text = match config {
        Some(from) => crate::files::read_text(from)?,
        None => crate::config::BUILT_IN.to_string(),
    };
    let text = match measured {
        Some(m) => Config::with_board_pose(&text, config.unwrap_or(Path::new("the built-in config")), &m.board)?,
        None => text,
    };
    let config_to = dir.join(CONFIG_FILE);
    std::fs::write(&config_to, text).with_context(|| format!("writing {}", config_to.display()))?;
    let calibration_to = dir.join(CALIBRATION_FILE);
    std::fs::copy(calibration, &calibration_to)
        .with_context(|| format!("copying {} into {}", calibration.display(), calibration_to.display()))?;
    let extrinsics_to = dir.join(EXTRINSICS_FILE);
    match measured.and_then(|m| m.extrinsics.as_ref()) {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Messages pushed faster than they are written are either written or counted as dropped, never lost
    /// silently, and the file is finished either way.
    #[test]
    fn every_message_is_written_or_counted_dropped() {
        let dir = std::env::temp_dir().join(format!("sorter-recorder-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let recorder = Recorder::start(&dir).unwrap();
        let state = ArmState {
            joints: Joints([0.1, 0.2, 0.3, 0.4]),
            velocity: Joints::default(),
            current_ma: [1.0; 4],
            gripper_rad: 0.5,
            gripper_current_ma: 2.0,
        };
        let pushed = 3 * MAX_QUEUED_MESSAGES as u64;
        for _ in 0..pushed {
            recorder.observe(&Event::Cycle { goal: None, state: &state });
        }
        let stats = recorder.finish();
        assert_eq!(stats.error, None);
        assert_eq!(stats.messages + stats.dropped_messages, pushed, "{stats:?}");
        assert!(stats.messages > 0);
        let bytes = std::fs::read(dir.join(MCAP_FILE)).unwrap();
        // A finished MCAP file ends with its magic.
        assert_eq!(&bytes[bytes.len() - 8..], b"\x89MCAP0\r\n");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
