//! `sorter run --view`: the live view's endpoints over real sockets, its refusals, a stuck browser against the
//! control loop's timing (the report's `control` lateness with and without, on the same scenario), and the page in
//! headless Chromium (Debian's `chromium`, installed by `scripts/setup --test`), its screenshot's pixels checked.

mod common;

use common::{config, sorter, sorter_command, temp_dir, wait_for};
use serde_json::Value;
use sorter::cell::live_view::LiveView;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::Duration;

/// Two balls of two colours: a short run.
const SCENARIO: &str = "[[objects]]\ncolor = \"red\"\nboard_mm = [60.0, 30.0]\n\n\
                        [[objects]]\ncolor = \"green\"\nboard_mm = [170.0, 40.0]\n";

/// How late the control cycles may start (p99) with stuck clients on the view: within twice the figure without, plus
/// this (ms), on the same scenario. Measured on a loaded 2-core machine: 2.0 and 2.6 ms with, 2.1 and 2.0 without;
/// runs of the same scenario there differ by up to about 2.5 ms from the load alone. An observer that waited on a
/// stuck client would stall the loop for good (the servos' Bus Watchdog stops them after 100 ms).
const MARGIN_MS: f64 = 3.0;

/// A free port on the loopback interface (bound, then released).
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Sends `request` as it is and reads the whole answer: status line, headers, body.
fn exchange(port: u16, request: &[u8]) -> (String, String, Vec<u8>) {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(request).unwrap();
    let mut answer = Vec::new();
    s.read_to_end(&mut answer).unwrap();
    let end = answer.windows(4).position(|w| w == b"\r\n\r\n").expect("an answer with a head");
    let head = String::from_utf8(answer[..end].to_vec()).unwrap();
    let (status, headers) = head.split_once("\r\n").unwrap_or((&head, ""));
    (status.to_string(), headers.to_string(), answer[end + 4..].to_vec())
}

fn get(port: u16, path: &str) -> (String, String, Vec<u8>) {
    exchange(port, format!("GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n").as_bytes())
}

fn state(port: u16) -> Value {
    try_state(port).expect("an answer from /api/state")
}

/// The state, or None if the server does not answer (gone).
fn try_state(port: u16) -> Option<Value> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(10))).ok()?;
    s.write_all(b"GET /api/state HTTP/1.1\r\n\r\n").ok()?;
    let mut answer = Vec::new();
    s.read_to_end(&mut answer).ok()?;
    let end = answer.windows(4).position(|w| w == b"\r\n\r\n")?;
    assert!(answer.starts_with(b"HTTP/1.1 200 OK\r\n"));
    serde_json::from_slice(&answer[end + 4..]).ok()
}

/// Bad requests get 4xx and the server goes on; connections beyond its bound get 503 at once.
#[test]
fn bad_requests_get_4xx_and_connections_are_bounded() {
    let view = LiveView::start("127.0.0.1:0".parse().unwrap(), &config().colors, Duration::from_millis(25)).unwrap();
    let port: u16 = view.url().trim_end_matches('/').rsplit(':').next().unwrap().parse().unwrap();
    assert_eq!(get(port, "/nope").0, "HTTP/1.1 404 Not Found");
    assert_eq!(get(port, "/api/../etc/passwd").0, "HTTP/1.1 404 Not Found");
    let (status, headers, _) = exchange(port, b"POST /api/state HTTP/1.1\r\nContent-Length: 0\r\n\r\n");
    assert_eq!(status, "HTTP/1.1 405 Method Not Allowed");
    assert!(headers.contains("Allow: GET, HEAD"), "{headers}");
    assert_eq!(exchange(port, b"\x00\xff garbage\r\n\r\n").0, "HTTP/1.1 400 Bad Request");
    assert_eq!(exchange(port, b"GET /\r\n\r\n").0, "HTTP/1.1 400 Bad Request");
    let long = format!("GET /{} HTTP/1.1\r\n\r\n", "a".repeat(20_000));
    assert_eq!(exchange(port, long.as_bytes()).0, "HTTP/1.1 400 Bad Request");
    // Nothing photographed yet: no photo, an empty state of the documented shape.
    assert_eq!(get(port, "/api/frame.jpg").0, "HTTP/1.1 404 Not Found");
    let (status, headers, body) = exchange(port, b"HEAD / HTTP/1.1\r\n\r\n");
    assert_eq!(status, "HTTP/1.1 200 OK");
    assert!(headers.contains("text/html") && body.is_empty(), "{headers}");
    wait_for("the first state", Duration::from_secs(10), || state(port).get("arm").is_some());
    let s = state(port);
    assert_eq!(s["arm"]["joints_deg"].as_array().unwrap().len(), 4, "{s}");
    assert!(s["arm"]["gripper_deg"].is_number() && s["elapsed_s"].is_number(), "{s}");
    assert!(s["objects"].is_array() && s["passes"].is_array(), "{s}");

    // Connections that never send their request hold the server's every place; the next is refused at once.
    let held: Vec<TcpStream> = (0..16).map(|_| TcpStream::connect(("127.0.0.1", port)).unwrap()).collect();
    wait_for("every place taken", Duration::from_secs(10), || {
        let (status, _, body) = get(port, "/");
        status == "HTTP/1.1 503 Service Unavailable" && body == b"too many connections\n"
    });
    drop(held);
    wait_for("places freed", Duration::from_secs(10), || get(port, "/").0 == "HTTP/1.1 200 OK");
}

/// `--view` on an address other machines reach without --view-public, and on a port in use, are refused (exit 2,
/// naming the address and why) before the cell starts.
#[test]
fn refused_addresses_move_nothing() {
    let out = sorter(&["run", "--view", "0.0.0.0:18099"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("0.0.0.0:18099") && stderr.contains("--view-public"), "{stderr}");
    let taken = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let out = sorter(&["run", "--view", &addr]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains(&addr) && stderr.contains("in use"), "{stderr}");
    assert!(!stderr.contains("running the simulated cell"), "{stderr}");
    let out = sorter(&["run", "--view-public"]);
    assert_eq!(out.status.code(), Some(2), "--view-public needs --view");
}

/// Waits until `done` holds, asking every 200 ms (as a page would, not faster: the run being measured shares the
/// machine with this test); fails naming `what` after `limit`.
fn poll(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let t0 = std::time::Instant::now();
    while !done() {
        assert!(t0.elapsed() < limit, "waited {limit:?} for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// `sorter run ARGS --json` started, its stderr lines sent on as they come.
fn start(args: &[&str]) -> (Child, Receiver<String>) {
    let mut child =
        sorter_command().args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    (child, rx)
}

/// The run's JSON report once it has ended.
fn report(child: Child) -> Value {
    let out = child.wait_with_output().unwrap();
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

/// The pixels of a PNG as RGB rows.
fn read_png(path: &std::path::Path) -> (usize, usize, Vec<[u8; 3]>) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let channels = info.color_type.samples();
    let px = buf[..info.buffer_size()].chunks(channels).map(|p| [p[0], p[1], p[2]]).collect();
    (info.width as usize, info.height as usize, px)
}

/// A run with stuck clients on the view (they connect, ask, and never read) starts its control cycles as on time
/// as the same run without a view; the page in headless Chromium then shows the photo and both objects sorted.
#[test]
fn a_stuck_client_costs_nothing_and_the_page_shows_the_run() {
    let dir = temp_dir("live-view");
    let scenario = dir.join("two.toml");
    std::fs::write(&scenario, SCENARIO).unwrap();
    let scenario = scenario.to_str().unwrap();

    let (without, _) = start(&["run", "--json", "--scenario", scenario]);
    let without = report(without);
    assert_eq!(without["status"], "done", "{without}");

    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let (child, lines) = start(&["run", "--json", "--watch", "--scenario", scenario, "--view", &addr]);
    let url = format!("http://{addr}/");
    let said = lines.recv_timeout(Duration::from_secs(30)).unwrap();
    let said = if said.contains("live view") { said } else { lines.recv_timeout(Duration::from_secs(30)).unwrap() };
    assert_eq!(said, format!("sorter: live view at {url}"));
    // Stuck: asking for the events and the photo, never reading; and one that never asks.
    let stuck: Vec<TcpStream> = ["/api/events", "/api/events", "/api/frame.jpg", "/api/frame.jpg", ""]
        .iter()
        .map(|path| {
            let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
            if !path.is_empty() {
                s.write_all(format!("GET {path} HTTP/1.1\r\n\r\n").as_bytes()).unwrap();
            }
            s
        })
        .collect();

    // The endpoints while the cell runs: the page (self-contained), the state, the photo, the event stream.
    let (status, headers, page) = get(port, "/");
    assert_eq!(status, "HTTP/1.1 200 OK");
    assert!(headers.contains("Content-Type: text/html"), "{headers}");
    let page = String::from_utf8(page).unwrap();
    assert!(page.contains("<canvas") && page.contains("EventSource"), "the page");
    assert!(!page.contains("http://") && !page.contains("https://") && !page.contains("src=\"/"), "not self-contained");
    poll("a photo", Duration::from_secs(60), || get(port, "/api/frame.jpg").0 == "HTTP/1.1 200 OK");
    let (_, headers, jpeg) = get(port, "/api/frame.jpg");
    assert!(headers.contains("Content-Type: image/jpeg"), "{headers}");
    assert_eq!(&jpeg[..3], b"\xff\xd8\xff", "JPEG magic");
    let mut events = TcpStream::connect(("127.0.0.1", port)).unwrap();
    events.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    events.write_all(b"GET /api/events HTTP/1.1\r\nAccept: text/event-stream\r\n\r\n").unwrap();
    let mut events = BufReader::new(events);
    let mut head = String::new();
    while !head.ends_with("\r\n\r\n") {
        events.read_line(&mut head).unwrap();
    }
    assert!(head.starts_with("HTTP/1.1 200 OK\r\n") && head.contains("Content-Type: text/event-stream"), "{head}");
    // Two events, each `event: state`, an id, one `data:` line of the state's JSON, a blank line.
    for _ in 0..2 {
        let mut event = Vec::new();
        loop {
            let mut line = String::new();
            events.read_line(&mut line).unwrap();
            if line == "\n" {
                break;
            }
            event.push(line);
        }
        assert_eq!(event.len(), 3, "{event:?}");
        assert_eq!(event[0], "event: state\n");
        assert!(event[1].starts_with("id: "), "{event:?}");
        let data: Value = serde_json::from_str(event[2].strip_prefix("data: ").unwrap()).unwrap();
        assert_eq!(data["arm"]["joints_deg"].as_array().map(Vec::len), Some(4), "{data}");
    }
    drop(events);

    let mut child = child;
    poll("both sorted", Duration::from_secs(120), || {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("sorter ended ({status}): {}", lines.try_iter().collect::<Vec<_>>().join("\n"));
        }
        try_state(port).is_some_and(|s| s["counters"]["sorted"] == 2)
    });
    let s = state(port);
    let objects = s["objects"].as_array().unwrap();
    assert_eq!(objects.len(), 2, "{s}");
    assert!(objects.iter().all(|o| o["state"] == "sorted"), "{s}");
    assert!(s["passes"].as_array().unwrap().len() >= 2, "{s}");
    // The loop's lateness, from the streamed cycles it was told of (a quarter of the default 100 ms watchdog).
    let control = &s["control"];
    assert!(control["cycles"].as_u64().unwrap() > 100, "{control}");
    assert_eq!(control["alarm_ms"], 25.0, "{control}");
    let late = |k: &str| control[k].as_f64().unwrap();
    assert!(late("late_p50_ms") <= late("late_p99_ms") && late("late_p99_ms") <= late("late_max_ms"), "{control}");

    let shot = dir.join("page.png");
    // The photo comes with the page's first event and its fetch: on a busy machine it can miss the first screenshot's
    // 4 s, so up to three are taken, until one shows it.
    for attempt in 1..=3 {
        let out = Command::new("chromium")
            .args(["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--window-size=1280,800"])
            .arg("--timeout=4000")
            .arg(format!("--screenshot={}", shot.display()))
            .arg(&url)
            .output()
            .expect("chromium (scripts/setup --test installs it)");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let (mean, sd) = photo_place(&shot);
        if mean > 50.0 && sd > 30.0 {
            break;
        }
        eprintln!("screenshot {attempt}: the photo's place is blank (mean {mean:.0}, sd {sd:.0})");
    }
    let _ = Command::new("kill").args(["-INT", &child.id().to_string()]).status();
    let with = report(child);
    drop(stuck);

    let late = |r: &Value| r["control"]["late_p99_ms"].as_f64().unwrap();
    eprintln!("control p99: {} ms with stuck clients on the view, {} ms without", late(&with), late(&without));
    assert!(with["control"]["cycles"].as_u64().unwrap() > 100, "{}", with["control"]);
    assert!(
        late(&with) <= 2.0 * late(&without) + MARGIN_MS,
        "control p99 {} ms with stuck clients on the view, {} ms without",
        late(&with),
        late(&without)
    );

    // The screenshot: the photo's place shows a photo, not a blank; the object table (right half, under its title)
    // has two rows in the "sorted" green.
    let (mean, sd) = photo_place(&shot);
    assert!(mean > 50.0 && sd > 30.0, "the photo's place: mean {mean:.0}, sd {sd:.0} (blank?)");
    let (w, _, px) = read_png(&shot);
    let at = |x: usize, y: usize| px[y * w + x];
    let green_rows: Vec<usize> =
        (60..300).filter(|&y| (660..1270).any(|x| matches!(at(x, y), [0..=40, 90..=140, 0..=40]))).collect();
    let bands = green_rows.windows(2).filter(|p| p[1] > p[0] + 1).count() + usize::from(!green_rows.is_empty());
    assert_eq!(bands, 2, "rows of sorted-green text in the table: {green_rows:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The brightness (mean, standard deviation) of the photo's place (624x351 px at (17, 67)) in a 1280x800 screenshot.
fn photo_place(shot: &std::path::Path) -> (f64, f64) {
    let (w, h, px) = read_png(shot);
    assert_eq!((w, h), (1280, 800));
    let photo: Vec<f64> = (80..400)
        .step_by(4)
        .flat_map(|y| (40..620).step_by(4).map(move |x| (x, y)))
        .map(|(x, y)| px[y * w + x].iter().map(|&c| f64::from(c)).sum::<f64>() / 3.0)
        .collect();
    let mean = photo.iter().sum::<f64>() / photo.len() as f64;
    let sd = (photo.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / photo.len() as f64).sqrt();
    (mean, sd)
}
