//! The harness of tests/peer/xm430.py, a bus of XM430-W350s written independently from the e-manual: start it,
//! talk to it, read its own account of what it received and holds.

#![allow(dead_code, reason = "each test file uses the part of the harness it needs")]

use serde_json::Value;
use serialport::TTYPort;
use sorter::dynamixel::{Client, ClientConfig};
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::Duration;

/// The slack on the reply timeouts of [`Peer::client`].
pub const MARGIN: Duration = Duration::from_millis(100);

/// The Python servo bus, driven through its stdin.
pub struct Peer {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    pub path: String,
}

impl Peer {
    /// Starts the peer with `args` (e.g. `--model 1030`, `--bug crc`) and waits for its port.
    pub fn start(args: &[&str]) -> Peer {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peer/xm430.py");
        let mut child = Command::new("/usr/bin/python3")
            .arg(&script)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("/usr/bin/python3 (Debian's python3)");
        let stdin = child.stdin.take().unwrap();
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        let path = line.trim().strip_prefix("port ").unwrap_or_else(|| panic!("the peer said {line:?}")).to_string();
        Peer { child, stdin, stdout, path }
    }

    /// One command and the peer's answer (after "ok").
    pub fn ask(&mut self, command: &str) -> String {
        writeln!(self.stdin, "{command}").unwrap();
        self.stdin.flush().unwrap();
        let mut line = String::new();
        self.stdout.read_line(&mut line).unwrap();
        let answer = line.trim_end();
        assert!(answer.starts_with("ok"), "peer: {command}: {answer}");
        answer.trim_start_matches("ok").trim_start().to_string()
    }

    /// Bytes of a servo's control table, as the peer holds them.
    pub fn table(&mut self, id: u8, addr: u16, len: u16) -> Vec<u8> {
        let hex = self.ask(&format!("get {id} {addr} {len}"));
        (0..hex.len()).step_by(2).map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap()).collect()
    }

    pub fn table_i32(&mut self, id: u8, addr: u16) -> i32 {
        let b = self.table(id, addr, 4);
        i32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }

    /// The instruction packets received since the last call, oldest first.
    pub fn log(&mut self) -> Vec<Value> {
        serde_json::from_str::<Value>(&self.ask("log")).unwrap().as_array().unwrap().clone()
    }

    /// A client on the peer's port. The margin on every reply timeout is wide (a Python process on a loaded
    /// two-core machine can be late by tens of milliseconds): these tests are about behaviour, not timing.
    pub fn client(&self) -> Client<TTYPort> {
        let port = serialport::new(&self.path, 1_000_000).open_native().expect("open the peer's pty");
        Client::new(port, ClientConfig { margin: MARGIN, ..ClientConfig::default() })
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "quit");
        let _ = self.stdin.flush();
        if self.child.wait().is_err() {
            let _ = self.child.kill();
        }
    }
}

/// The instruction codes in a log, with the ids each named (sync and bulk reads list theirs).
pub fn instructions(log: &[Value]) -> Vec<(u64, Vec<u8>)> {
    log.iter()
        .map(|e| {
            let inst = e["inst"].as_u64().unwrap();
            let params = e["params"].as_str().unwrap_or("");
            let bytes: Vec<u8> =
                (0..params.len()).step_by(2).map(|i| u8::from_str_radix(&params[i..i + 2], 16).unwrap()).collect();
            let ids = match inst {
                0x82 => bytes[4..].to_vec(),
                0x92 => bytes.chunks(5).map(|c| c[0]).collect(),
                _ => vec![e["id"].as_u64().unwrap() as u8],
            };
            (inst, ids)
        })
        .collect()
}
