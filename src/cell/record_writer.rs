//! The recording's writer: a process of its own (`sorter record-writer DIR`, started by the recorder in
//! [`super::record`]) that reads the run's photos and messages from a pipe, encodes the photos (lossless PNG files,
//! a half-size JPEG for viewing) and writes them and every message into the MCAP file.
//!
//! Why a process: Linux shares a busy machine's CPU between sessions (their autogroups) before it shares it between
//! a session's threads, so a writer thread's CPU time, whatever its priority, is taken from the control loop's share.
//! A writer in its own session (it calls `setsid` as it starts) is charged to that session instead, and at idle
//! priority there it gives its core at once to a thread of the cell that wakes (a session of its own keeps it from
//! being starved, as an idle thread in the sorter's session was); what stays in the sorter is copying each photo's
//! pixels into the pipe (README.md, Performance, has the figures).
//!
//! The stream, from the recorder: frames of `kind` (u8), `stamp` (u64, ns on the recording's clock), `length` (u32)
//! and as many bytes of payload, all little-endian. A photo: its description as JSON (u32 length first), its rows
//! and columns (u32 each) and its 8-bit BGR pixels; a joint state: 14 f64 (positions, velocities, currents, gripper
//! position and current); a goal: 4 f64; any other message: its topic (u8) and its JSON. The end of the stream
//! ends the recording (the recorder finished, or the sorter died): the MCAP file is finished and indexed. After
//! each photo and at the end the writer prints what it has written ([`RecordStats`], one JSON line) on its
//! standard output, so the recorder knows what was written even if the writer dies.

use crate::arm::ArmState;
use crate::kinematics::Joints;
use anyhow::{Context, Result};
use base64::Engine;
use opencv::core::Vector;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::Path;
use std::time::Instant;

/// The MCAP file's name in a recording's folder.
pub const MCAP_FILE: &str = "run.mcap";
/// The folder of photos in a recording's folder.
pub const PHOTOS_DIR: &str = "photos";
/// The photos in the MCAP file are for viewing (the lossless photos are the PNG files): JPEG at this quality, this
/// fraction of the photo's width and height. At 1280x720: 640x360, about 23 kB and 3.0-3.5 ms of CPU a photo (at
/// full size and quality 90 it was 117 kB and 9.5 ms).
const JPEG_QUALITY: i32 = 80;
const JPEG_SCALE: f64 = 0.5;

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
/// The topics of messages the recorder sends as JSON.
pub(super) const PLAN: u8 = 4;
pub(super) const EVENTS: u8 = 5;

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

/// The kinds of frame in the stream.
const PHOTO: u8 = 0;
const STATE: u8 = 1;
const GOAL: u8 = 2;
const JSON: u8 = 3;
/// The largest frame the writer accepts (a 4K photo is 25 MB): a longer length means a broken stream.
const MAX_FRAME: usize = 64 << 20;

/// What a recording wrote, and what it could not keep up with.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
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

/// The writer's CPU time by step (ms, summed): encoding the photos as PNG and as JPEG, writing the PNG files,
/// making the messages' JSON (the photos' base64 included), and writing the MCAP file; and how long it waited,
/// ready to run, for a CPU (`waited`: long on a busy machine). From the kernel's account of the thread (Linux's
/// schedstat); where that cannot be read, the steps' wall-clock time and `waited` 0. `send` is what the recording
/// costs the sorter's own process: its sending thread's CPU time, copying the photos and messages into the pipe.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WriterTime {
    pub png: f64,
    pub jpeg: f64,
    pub photo_files: f64,
    pub json: f64,
    pub mcap: f64,
    pub waited: f64,
    pub send: f64,
}

/// The calling thread's clock: its CPU time, from the kernel's account of it (`/proc/thread-self/schedstat`: ns
/// run, ns waited ready to run), or the wall clock where that cannot be read.
pub(super) struct ThreadClock {
    schedstat: Option<File>,
    wall: Instant,
    /// The CPU time at the last lap, and at the start (ns run, ns waited).
    last: (u64, u64),
    first: (u64, u64),
}

impl ThreadClock {
    /// The clock of the calling thread (the file names the thread that opens it).
    pub(super) fn start() -> ThreadClock {
        let schedstat = File::open("/proc/thread-self/schedstat").ok();
        let mut clock = ThreadClock { schedstat, wall: Instant::now(), last: (0, 0), first: (0, 0) };
        clock.last = clock.read().unwrap_or_default();
        clock.first = clock.last;
        clock
    }

    fn read(&self) -> Option<(u64, u64)> {
        use std::os::unix::fs::FileExt;
        let mut buf = [0u8; 96];
        let n = self.schedstat.as_ref()?.read_at(&mut buf, 0).ok()?;
        let text = std::str::from_utf8(&buf[..n]).ok()?;
        let mut fields = text.split_whitespace().map(|w| w.parse::<u64>().ok());
        let read = (fields.next()??, fields.next()??);
        // Zeros: a kernel without the account, or a thread just started that the account has not caught up with
        // (so the file is kept, and read again at the next lap).
        (read != (0, 0)).then_some(read)
    }

    /// Milliseconds of the thread's CPU time (or of the wall clock, where the account reads nothing) since the
    /// last lap.
    pub(super) fn lap(&mut self) -> f64 {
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

/// Writes one frame of the stream: `kind`, `stamp`, then the payload's parts.
fn write_frame(out: &mut impl Write, kind: u8, stamp: u64, parts: &[&[u8]]) -> std::io::Result<()> {
    let length: usize = parts.iter().map(|p| p.len()).sum();
    let length = u32::try_from(length).map_err(|_| std::io::Error::other("a recorded message over 4 GB"))?;
    let mut head = [0u8; 13];
    head[0] = kind;
    head[1..9].copy_from_slice(&stamp.to_le_bytes());
    head[9..].copy_from_slice(&length.to_le_bytes());
    out.write_all(&head)?;
    parts.iter().try_for_each(|p| out.write_all(p))
}

/// Little-endian bytes of `values`.
fn f64_bytes(values: impl IntoIterator<Item = f64>) -> Vec<u8> {
    values.into_iter().flat_map(f64::to_le_bytes).collect()
}

/// Sends a photo: its description (JSON: `photo`, `taken_ns`, `taken_ms`, `capture_ms`, `detect_ms`,
/// `detections`, `rejected`) and its 8-bit BGR pixels, `rows` by `cols`.
pub(super) fn send_photo(
    out: &mut impl Write,
    stamp: u64,
    about: &Value,
    rows: u32,
    cols: u32,
    pixels: &[u8],
) -> Result<()> {
    let about = serde_json::to_vec(about)?;
    let head = [(about.len() as u32).to_le_bytes(), rows.to_le_bytes(), cols.to_le_bytes()];
    write_frame(out, PHOTO, stamp, &[&head[0], &about, &head[1], &head[2], pixels])?;
    Ok(())
}

/// Sends one control cycle's joint state.
pub(super) fn send_state(out: &mut impl Write, stamp: u64, s: &ArmState) -> Result<()> {
    let values = s.joints.0.into_iter().chain(s.velocity.0).chain(s.current_ma);
    let bytes = f64_bytes(values.chain([s.gripper_rad, s.gripper_current_ma]));
    Ok(write_frame(out, STATE, stamp, &[&bytes])?)
}

/// Sends one control cycle's goal.
pub(super) fn send_goal(out: &mut impl Write, stamp: u64, g: &Joints) -> Result<()> {
    Ok(write_frame(out, GOAL, stamp, &[&f64_bytes(g.0)])?)
}

/// Sends a message of `topic` ([`PLAN`], [`EVENTS`]) as JSON (its timestamp is added by the writer).
pub(super) fn send_json(out: &mut impl Write, stamp: u64, topic: u8, v: &Value) -> Result<()> {
    Ok(write_frame(out, JSON, stamp, &[&[topic], &serde_json::to_vec(v)?])?)
}

/// Reads the next frame (kind, stamp, payload into `payload`); None at the end of the stream.
fn read_frame(input: &mut impl Read, payload: &mut Vec<u8>) -> Result<Option<(u8, u64)>> {
    let mut head = [0u8; 13];
    match input.read_exact(&mut head[..1]) {
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        read => read.context("reading the recording's stream")?,
    }
    input.read_exact(&mut head[1..]).context("reading the recording's stream: it ends inside a message")?;
    let stamp = u64::from_le_bytes(head[1..9].try_into()?);
    let length = u32::from_le_bytes(head[9..].try_into()?) as usize;
    anyhow::ensure!(length <= MAX_FRAME, "a recorded message of {length} bytes: the stream is broken");
    payload.resize(length, 0);
    input.read_exact(payload).context("reading the recording's stream: it ends inside a message")?;
    Ok(Some((head[0], stamp)))
}

/// Splits `n` bytes off the front of `bytes`.
fn take<'b>(bytes: &mut &'b [u8], n: usize) -> Result<&'b [u8]> {
    anyhow::ensure!(bytes.len() >= n, "a recorded message is shorter than its kind's");
    let (head, rest) = bytes.split_at(n);
    *bytes = rest;
    Ok(head)
}

fn take_u32(bytes: &mut &[u8]) -> Result<u32> {
    Ok(u32::from_le_bytes(take(bytes, 4)?.try_into()?))
}

fn take_f64s<const N: usize>(bytes: &mut &[u8]) -> Result<[f64; N]> {
    let mut out = [0.0; N];
    for v in &mut out {
        *v = f64::from_le_bytes(take(bytes, 8)?.try_into()?);
    }
    Ok(out)
}

/// The writer: reads the stream from `input` until it ends, writing the photos into `dir`'s photo folder and
/// everything into its MCAP file, and prints its [`RecordStats`] on `progress` after each photo and at the end. A
/// message's log time is its stamp, or the one before it if later (two threads can stamp, then queue, in the other
/// order): the file is in log-time order. A failure to write ends the writing (said in the stats); the stream is
/// still read to its end, so the sender is never left blocked.
pub fn serve(dir: &Path, input: &mut impl Read, progress: &mut impl Write) -> Result<()> {
    let path = dir.join(MCAP_FILE);
    let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    let mut mcap = mcap::Writer::new(BufWriter::new(file)).with_context(|| format!("starting {}", path.display()))?;
    let mut channels = [0u16; TOPICS.len()];
    for (k, (topic, schema, text)) in TOPICS.iter().enumerate() {
        let schema_id = mcap.add_schema(schema, "jsonschema", text.as_bytes())?;
        channels[k] = mcap.add_channel(schema_id, topic, "json", &BTreeMap::new())?;
    }
    let mut writer = Writer { dir, stats: RecordStats::default(), clock: ThreadClock::start() };
    report(progress, &writer.stats)?;
    let mut sequence = [0u32; TOPICS.len()];
    let mut payload = Vec::new();
    let mut last = 0;
    loop {
        let (kind, t) = match read_frame(input, &mut payload) {
            Ok(Some(frame)) => frame,
            Ok(None) => break,
            // The sorter died halfway through a message: what came before is kept, the file finished.
            Err(e) => {
                writer.stats.error.get_or_insert(format!("{e:#}"));
                break;
            }
        };
        if writer.stats.error.is_some() {
            continue;
        }
        let t = t.max(last);
        last = t;
        let written = writer.encode(kind, t, &payload).and_then(|messages| {
            for (topic, data) in messages {
                sequence[topic] += 1;
                let header = mcap::records::MessageHeader {
                    channel_id: channels[topic],
                    sequence: sequence[topic],
                    log_time: t,
                    publish_time: t,
                };
                mcap.write_to_known_channel(&header, &data)?;
                writer.stats.messages += 1;
            }
            writer.stats.writer_ms.mcap += writer.clock.lap();
            Ok(())
        });
        if let Err(e) = written {
            writer.stats.error = Some(format!("{e:#}"));
        }
        if kind == PHOTO {
            report(progress, &writer.stats)?;
        }
    }
    if let Err(e) = mcap.finish() {
        writer.stats.error.get_or_insert(format!("finishing {}: {e}", path.display()));
    }
    writer.stats.writer_ms.mcap += writer.clock.lap();
    writer.stats.writer_ms.waited = writer.clock.waited_ms();
    report(progress, &writer.stats)
}

/// Prints `stats` as one JSON line.
fn report(progress: &mut impl Write, stats: &RecordStats) -> Result<()> {
    writeln!(progress, "{}", serde_json::to_string(stats)?)?;
    Ok(progress.flush()?)
}

/// The writer's state: where photos go, what it has written, its CPU clock.
struct Writer<'d> {
    dir: &'d Path,
    stats: RecordStats,
    clock: ThreadClock,
}

impl Writer<'_> {
    /// The MCAP messages (topic, JSON) of one frame; a photo is also written to the photo folder.
    fn encode(&mut self, kind: u8, t: u64, payload: &[u8]) -> Result<Vec<(usize, Vec<u8>)>> {
        let stamp = json!({"sec": t / 1_000_000_000, "nsec": t % 1_000_000_000});
        let mut bytes = payload;
        let messages = match kind {
            PHOTO => {
                let about_len = take_u32(&mut bytes)? as usize;
                let mut about: Value = serde_json::from_slice(take(&mut bytes, about_len)?)?;
                let rows = take_u32(&mut bytes)?;
                let cols = take_u32(&mut bytes)?;
                let png = encode_png(bytes, rows, cols)?;
                self.stats.writer_ms.png += self.clock.lap();
                let photo = opencv::core::Mat::new_rows_cols_with_data(rows as i32, (cols * 3) as i32, bytes)?;
                let photo = opencv::prelude::MatTraitConst::reshape(&photo, 3, rows as i32)?;
                let jpeg = encode_jpeg_preview(&photo)?;
                self.stats.writer_ms.jpeg += self.clock.lap();
                let index = about["photo"].as_u64().unwrap_or_default();
                let name = photo_name(index, about["taken_ms"].as_u64().unwrap_or_default());
                let file = self.dir.join(PHOTOS_DIR).join(&name);
                std::fs::write(&file, &png).with_context(|| format!("writing {}", file.display()))?;
                self.stats.writer_ms.photo_files += self.clock.lap();
                self.stats.photos += 1;
                let taken = about["taken_ns"].as_u64().unwrap_or(t);
                let taken = json!({"sec": taken / 1_000_000_000, "nsec": taken % 1_000_000_000});
                let image = json!({
                    "timestamp": taken,
                    "frame_id": "camera",
                    "format": "jpeg",
                    "data": base64::engine::general_purpose::STANDARD.encode(&jpeg),
                });
                let fields = about.as_object_mut().context("a recorded photo's description is not an object")?;
                fields.remove("taken_ns");
                fields.remove("taken_ms");
                fields.insert("timestamp".into(), taken);
                fields.insert("file".into(), format!("{PHOTOS_DIR}/{name}").into());
                vec![(IMAGE, image), (DETECTIONS, about)]
            }
            STATE => {
                let v: [f64; 14] = take_f64s(&mut bytes)?;
                vec![(
                    STATES,
                    json!({
                        "timestamp": stamp,
                        "position_rad": &v[0..4],
                        "velocity_rad_s": &v[4..8],
                        "current_ma": &v[8..12],
                        "gripper_rad": v[12],
                        "gripper_current_ma": v[13],
                    }),
                )]
            }
            GOAL => {
                let g: [f64; 4] = take_f64s(&mut bytes)?;
                vec![(GOALS, json!({"timestamp": stamp, "position_rad": g}))]
            }
            JSON => {
                let topic = take(&mut bytes, 1)?[0] as usize;
                anyhow::ensure!(
                    topic == PLAN as usize || topic == EVENTS as usize,
                    "a recorded message of topic {topic}"
                );
                let mut v: Value = serde_json::from_slice(bytes)?;
                v["timestamp"] = stamp;
                vec![(topic, v)]
            }
            other => anyhow::bail!("a recorded message of kind {other}: the stream is broken"),
        };
        let encoded = messages.into_iter().map(|(topic, v)| Ok((topic, serde_json::to_vec(&v)?))).collect();
        self.stats.writer_ms.json += self.clock.lap();
        encoded
    }
}

/// A photo's file name: its count in the feed and its capture time (ms from the recording's start), so that the
/// names sort in capture order.
fn photo_name(index: u64, t_ms: u64) -> String {
    format!("{index:06}_{t_ms:08}ms.png")
}

/// The photo (8-bit BGR pixels, `rows` by `cols`) as a lossless PNG without compression (stored deflate blocks, no filter): the pixels
/// reordered to RGB and checksummed, about 10 ms of CPU at 1280x720 on a loaded machine where the `png` crate's
/// fastest compressor took 22-25 ms (its files were half the size: 1.4 MB against 2.8).
fn encode_png(bgr: &[u8], rows: u32, cols: u32) -> Result<Vec<u8>> {
    let row = cols as usize * 3;
    anyhow::ensure!(bgr.len() == rows as usize * row, "a recorded photo's size is wrong");
    let stored = fdeflate::StoredOnlyCompressor::<()>::compressed_size(bgr.len() + rows as usize);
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
    let mut encoder = png::Encoder::new(&mut out, cols, rows);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().context("encoding a photo as PNG")?;
    writer.write_chunk(png::chunk::IDAT, &idat).context("encoding a photo as PNG")?;
    writer.finish().context("encoding a photo as PNG")?;
    Ok(out)
}

/// The photo for viewing in the MCAP file: scaled by `JPEG_SCALE`, JPEG at `JPEG_QUALITY`.
pub(super) fn encode_jpeg_preview(photo: &impl opencv::core::ToInputArray) -> Result<Vec<u8>> {
    let mut small = opencv::core::Mat::default();
    let zero = opencv::core::Size::default();
    opencv::imgproc::resize(photo, &mut small, zero, JPEG_SCALE, JPEG_SCALE, opencv::imgproc::INTER_AREA)
        .context("scaling a photo down")?;
    let mut buf = Vector::<u8>::new();
    let params = Vector::from_slice(&[opencv::imgcodecs::IMWRITE_JPEG_QUALITY, JPEG_QUALITY]);
    let encoded = opencv::imgcodecs::imencode(".jpg", &small, &mut buf, &params).context("encoding a photo as JPEG")?;
    anyhow::ensure!(encoded, "OpenCV could not encode a photo as JPEG");
    Ok(buf.as_slice().to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every message of a stream is written, in order, and the file finished; a stream that ends inside a message
    /// ends the writing there: what came before is kept and the file finished.
    #[test]
    fn a_stream_is_written_whole_and_a_cut_one_up_to_the_cut() {
        let dir = std::env::temp_dir().join(format!("sorter-record-writer-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join(PHOTOS_DIR)).unwrap();
        let state = ArmState {
            joints: Joints([0.1, 0.2, 0.3, 0.4]),
            velocity: Joints::default(),
            current_ma: [1.0; 4],
            gripper_rad: 0.5,
            gripper_current_ma: 2.0,
        };
        let mut stream = Vec::new();
        for k in 0..100 {
            send_state(&mut stream, 1000 + k, &state).unwrap();
            send_goal(&mut stream, 1000 + k, &state.joints).unwrap();
        }
        send_json(&mut stream, 2000, EVENTS, &json!({"event": "drop", "object": 1, "bin": "red"})).unwrap();
        let pixels = vec![128u8; 48 * 64 * 3];
        let about = json!({"photo": 1, "taken_ns": 1500, "taken_ms": 0, "detections": [], "rejected": []});
        send_photo(&mut stream, 2500, &about, 48, 64, &pixels).unwrap();
        let mut progress = Vec::new();
        serve(&dir, &mut stream.as_slice(), &mut progress).unwrap();
        let last = String::from_utf8(progress).unwrap();
        let stats: RecordStats = serde_json::from_str(last.lines().last().unwrap()).unwrap();
        assert_eq!((stats.messages, stats.photos, stats.error), (203, 1, None));
        let bytes = std::fs::read(dir.join(MCAP_FILE)).unwrap();
        // A finished MCAP file ends with its magic.
        assert_eq!(&bytes[bytes.len() - 8..], b"\x89MCAP0\r\n");
        let png = std::fs::read(dir.join(PHOTOS_DIR).join(photo_name(1, 0))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

        // Cut inside the photo: what came before is written, the file finished, the cut said.
        let mut progress = Vec::new();
        serve(&dir, &mut &stream[..stream.len() - 10], &mut progress).unwrap();
        let last = String::from_utf8(progress).unwrap();
        let stats: RecordStats = serde_json::from_str(last.lines().last().unwrap()).unwrap();
        assert_eq!((stats.messages, stats.photos), (201, 0));
        assert!(stats.error.unwrap().contains("ends inside a message"));
        let bytes = std::fs::read(dir.join(MCAP_FILE)).unwrap();
        assert_eq!(&bytes[bytes.len() - 8..], b"\x89MCAP0\r\n");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
