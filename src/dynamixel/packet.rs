//! Protocol 2.0 framing: CRC-16, byte stuffing, instruction encoding and a streaming decoder.
//!
//! Pure code, no I/O. Encoders append to a caller-owned `Vec<u8>` so a control loop can reuse one
//! buffer; the decoder keeps one internal buffer and never allocates per byte.

use std::fmt;

/// The four header bytes that start every packet.
pub const HEADER: [u8; 4] = [0xFF, 0xFF, 0xFD, 0x00];
/// The broadcast ID: every device acts on it; only Ping and the sync/bulk reads get replies.
pub const BROADCAST_ID: u8 = 0xFE;
/// The highest ID a device may have.
pub const MAX_ID: u8 = 252;
/// The largest LEN field the decoder accepts. Protocol 2.0 allows 65535, but no packet on an
/// XM430 bus comes near this; a larger value is treated as a false header so one corrupted
/// length byte cannot stall the stream waiting for kilobytes that never come.
pub const MAX_LEN: usize = 1024;
/// Bytes of a packet that are not LEN's payload: header (4), ID (1) and LEN itself (2).
pub const PREFIX_LEN: usize = 7;

/// Instruction codes of Protocol 2.0.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Instruction {
    /// Ask a device for its model number and firmware version.
    Ping = 0x01,
    /// Read bytes from the control table.
    Read = 0x02,
    /// Write bytes to the control table.
    Write = 0x03,
    /// Store a write to be applied by a later Action.
    RegWrite = 0x04,
    /// Apply a registered write.
    Action = 0x05,
    /// Restore factory settings (with an option byte, see [`FactoryReset`]).
    FactoryReset = 0x06,
    /// Restart the device.
    Reboot = 0x08,
    /// Clear the multi-turn position count.
    Clear = 0x10,
    /// A device's reply.
    Status = 0x55,
    /// Read the same item from several devices.
    SyncRead = 0x82,
    /// Write the same item on several devices.
    SyncWrite = 0x83,
    /// Read different items from several devices.
    BulkRead = 0x92,
    /// Write different items on several devices.
    BulkWrite = 0x93,
}

impl Instruction {
    /// The instruction with this code, if it is one of Protocol 2.0's.
    pub fn from_code(code: u8) -> Option<Self> {
        use Instruction::*;
        Some(match code {
            0x01 => Ping,
            0x02 => Read,
            0x03 => Write,
            0x04 => RegWrite,
            0x05 => Action,
            0x06 => FactoryReset,
            0x08 => Reboot,
            0x10 => Clear,
            0x55 => Status,
            0x82 => SyncRead,
            0x83 => SyncWrite,
            0x92 => BulkRead,
            0x93 => BulkWrite,
            _ => return None,
        })
    }
}

/// The option byte of Factory Reset: what survives the reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum FactoryReset {
    /// Reset everything, ID (to 1) and baud rate (to 57600) included.
    All = 0xFF,
    /// Reset everything but the ID.
    KeepId = 0x01,
    /// Reset everything but the ID and the baud rate.
    KeepIdAndBaud = 0x02,
}

/// The parameters of Clear that clear the multi-turn count ("DXL\"" after option 1).
pub const CLEAR_MULTI_TURN: [u8; 5] = [0x01, 0x44, 0x58, 0x4C, 0x22];

const fn crc_table() -> [u16; 256] {
    let mut table = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u16) << 8;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 0x8000 != 0 { (crc << 1) ^ 0x8005 } else { crc << 1 };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

static CRC_TABLE: [u16; 256] = crc_table();

/// Continues a CRC-16 (poly 0x8005, init 0, not reflected, no final xor) over `data`.
pub fn crc16_update(mut crc: u16, data: &[u8]) -> u16 {
    for &b in data {
        crc = (crc << 8) ^ CRC_TABLE[usize::from((crc >> 8) as u8 ^ b)];
    }
    crc
}

/// CRC-16 of Protocol 2.0 (CRC-16/UMTS) over `data`.
pub fn crc16(data: &[u8]) -> u16 {
    crc16_update(0, data)
}

/// Builds one packet in place: the header, ID and a LEN placeholder at creation; INST and
/// parameters pushed through the stuffing state machine; LEN and CRC filled in by [`finish`].
///
/// [`finish`]: PacketBuilder::finish
pub struct PacketBuilder<'a> {
    buf: &'a mut Vec<u8>,
    start: usize,
    stuffer: Stuffer,
}

/// The stuffing state machine: how many bytes of `FF FF FD` were just written (0..=2).
#[derive(Default)]
struct Stuffer {
    run: u8,
}

impl Stuffer {
    fn push(&mut self, out: &mut Vec<u8>, byte: u8) {
        out.push(byte);
        if self.run == 2 && byte == 0xFD {
            out.push(0xFD);
            self.run = 0;
        } else if byte == 0xFF {
            self.run = (self.run + 1).min(2);
        } else {
            self.run = 0;
        }
    }
}

impl<'a> PacketBuilder<'a> {
    /// Starts a packet for `id` with instruction code `inst`, appended to `buf`.
    pub fn new(buf: &'a mut Vec<u8>, id: u8, inst: u8) -> Self {
        let start = buf.len();
        buf.extend_from_slice(&HEADER);
        buf.extend_from_slice(&[id, 0, 0]);
        let mut b = PacketBuilder { buf, start, stuffer: Stuffer::default() };
        b.push(inst);
        b
    }

    /// Appends one body byte, stuffing `FD` after every `FF FF FD`.
    pub fn push(&mut self, byte: u8) {
        self.stuffer.push(self.buf, byte);
    }

    /// Appends body bytes.
    pub fn extend(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.push(b);
        }
    }

    /// Appends a little-endian u16.
    pub fn u16(&mut self, v: u16) {
        self.extend(&v.to_le_bytes());
    }

    /// Writes LEN (stuffed body + CRC) and the CRC; returns the packet's length in bytes.
    pub fn finish(self) -> usize {
        let len = self.buf.len() - self.start - PREFIX_LEN + 2;
        let len16 = u16::try_from(len).expect("packet longer than LEN can express");
        self.buf[self.start + 5..self.start + 7].copy_from_slice(&len16.to_le_bytes());
        let crc = crc16(&self.buf[self.start..]);
        self.buf.extend_from_slice(&crc.to_le_bytes());
        self.buf.len() - self.start
    }
}

/// Appends a packet with raw parameters; the general form behind the helpers below.
pub fn encode(buf: &mut Vec<u8>, id: u8, inst: u8, params: &[u8]) -> usize {
    let mut b = PacketBuilder::new(buf, id, inst);
    b.extend(params);
    b.finish()
}

/// Appends a Ping.
pub fn ping(buf: &mut Vec<u8>, id: u8) -> usize {
    encode(buf, id, Instruction::Ping as u8, &[])
}

/// Appends a Read of `len` bytes at `addr`.
pub fn read(buf: &mut Vec<u8>, id: u8, addr: u16, len: u16) -> usize {
    let mut b = PacketBuilder::new(buf, id, Instruction::Read as u8);
    b.u16(addr);
    b.u16(len);
    b.finish()
}

fn addressed(buf: &mut Vec<u8>, id: u8, inst: Instruction, addr: u16, data: &[u8]) -> usize {
    let mut b = PacketBuilder::new(buf, id, inst as u8);
    b.u16(addr);
    b.extend(data);
    b.finish()
}

/// Appends a Write of `data` at `addr`.
pub fn write(buf: &mut Vec<u8>, id: u8, addr: u16, data: &[u8]) -> usize {
    addressed(buf, id, Instruction::Write, addr, data)
}

/// Appends a Reg Write of `data` at `addr` (applied by a later Action).
pub fn reg_write(buf: &mut Vec<u8>, id: u8, addr: u16, data: &[u8]) -> usize {
    addressed(buf, id, Instruction::RegWrite, addr, data)
}

/// Appends an Action.
pub fn action(buf: &mut Vec<u8>, id: u8) -> usize {
    encode(buf, id, Instruction::Action as u8, &[])
}

/// Appends a Reboot.
pub fn reboot(buf: &mut Vec<u8>, id: u8) -> usize {
    encode(buf, id, Instruction::Reboot as u8, &[])
}

/// Appends a Factory Reset with its option byte.
pub fn factory_reset(buf: &mut Vec<u8>, id: u8, mode: FactoryReset) -> usize {
    encode(buf, id, Instruction::FactoryReset as u8, &[mode as u8])
}

/// Appends a Clear of the multi-turn count.
pub fn clear_multi_turn(buf: &mut Vec<u8>, id: u8) -> usize {
    encode(buf, id, Instruction::Clear as u8, &CLEAR_MULTI_TURN)
}

/// Appends a Sync Read of `len` bytes at `addr` from `ids` (they reply in this order).
pub fn sync_read(buf: &mut Vec<u8>, addr: u16, len: u16, ids: &[u8]) -> usize {
    let mut b = PacketBuilder::new(buf, BROADCAST_ID, Instruction::SyncRead as u8);
    b.u16(addr);
    b.u16(len);
    b.extend(ids);
    b.finish()
}

/// Appends a Sync Write of `len` bytes at `addr`: one `(id, data)` per device, each `data`
/// exactly `len` bytes (checked by the caller, see `Client::sync_write`).
pub fn sync_write<D: AsRef<[u8]>>(
    buf: &mut Vec<u8>,
    addr: u16,
    len: u16,
    items: impl IntoIterator<Item = (u8, D)>,
) -> usize {
    let mut b = PacketBuilder::new(buf, BROADCAST_ID, Instruction::SyncWrite as u8);
    b.u16(addr);
    b.u16(len);
    for (id, data) in items {
        b.push(id);
        b.extend(data.as_ref());
    }
    b.finish()
}

/// Appends a Bulk Read: one `(id, addr, len)` per device (they reply in this order).
pub fn bulk_read(buf: &mut Vec<u8>, items: &[(u8, u16, u16)]) -> usize {
    let mut b = PacketBuilder::new(buf, BROADCAST_ID, Instruction::BulkRead as u8);
    for &(id, addr, len) in items {
        b.push(id);
        b.u16(addr);
        b.u16(len);
    }
    b.finish()
}

/// Appends a Bulk Write: one `(id, addr, data)` per device.
pub fn bulk_write(buf: &mut Vec<u8>, items: &[(u8, u16, &[u8])]) -> usize {
    let mut b = PacketBuilder::new(buf, BROADCAST_ID, Instruction::BulkWrite as u8);
    for &(id, addr, data) in items {
        b.push(id);
        b.u16(addr);
        b.u16(u16::try_from(data.len()).expect("bulk write item too long"));
        b.extend(data);
    }
    b.finish()
}

/// Appends a Status packet (the device side): error byte then parameters.
pub fn status(buf: &mut Vec<u8>, id: u8, error: u8, params: &[u8]) -> usize {
    let mut b = PacketBuilder::new(buf, id, Instruction::Status as u8);
    b.push(error);
    b.extend(params);
    b.finish()
}

/// Appends `body` with stuffing applied (each `FF FF FD` followed by an extra `FD`).
pub fn stuff_into(out: &mut Vec<u8>, body: &[u8]) {
    let mut stuffer = Stuffer::default();
    for &b in body {
        stuffer.push(out, b);
    }
}

/// Appends `stuffed` with stuffing removed (the `FD` after each `FF FF FD` dropped). Returns false if an `FF FF FD`
/// is not followed by its stuffing `FD`: no sender makes that, so the bytes are corrupt.
pub fn unstuff_into(out: &mut Vec<u8>, stuffed: &[u8]) -> bool {
    unstuff_after(out, 0, stuffed)
}

/// [`unstuff_into`] continuing after `run` bytes of `FF FF FD` already seen (0..=2): stuffing spans the
/// instruction byte and the parameters, so parameters after an `FF` instruction start with a run of one.
fn unstuff_after(out: &mut Vec<u8>, mut run: u8, stuffed: &[u8]) -> bool {
    for &b in stuffed {
        if run == 3 {
            run = 0;
            if b != 0xFD {
                return false;
            }
            continue;
        }
        out.push(b);
        run = match (run, b) {
            (2, 0xFD) => 3,
            (_, 0xFF) => (run + 1).min(2),
            _ => 0,
        };
    }
    // A body may not end in an FF FF FD whose stuffing byte is missing either.
    run != 3
}

/// One decoded packet: its ID, instruction code and unstuffed parameters. For a status packet
/// the parameters start with the error byte; see [`Packet::status`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Packet {
    /// The ID field.
    pub id: u8,
    /// The instruction code (0x55 for a status).
    pub instruction: u8,
    /// The parameters after unstuffing.
    pub params: Vec<u8>,
}

impl Packet {
    /// This packet as a status reply, if it is one (instruction 0x55 with an error byte).
    pub fn status(&self) -> Option<StatusPacket<'_>> {
        match (self.instruction, self.params.split_first()) {
            (0x55, Some((&error, params))) => Some(StatusPacket { id: self.id, error: ErrorByte(error), params }),
            _ => None,
        }
    }
}

/// A status reply borrowed from a [`Packet`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StatusPacket<'a> {
    /// The replying device.
    pub id: u8,
    /// Its error byte.
    pub error: ErrorByte,
    /// The data after the error byte.
    pub params: &'a [u8],
}

/// The error codes of a status's low seven bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorCode {
    /// 1: the instruction failed.
    ResultFail,
    /// 2: undefined instruction, or Action without Reg Write.
    Instruction,
    /// 3: the instruction's CRC did not match.
    Crc,
    /// 4: a value outside the address's range.
    DataRange,
    /// 5: fewer bytes than the item's size.
    DataLength,
    /// 6: a value outside the configured limit (e.g. a goal beyond the position limits).
    DataLimit,
    /// 7: read-only or undefined address, or EEPROM written with torque on.
    Access,
    /// Any other code.
    Other(u8),
}

impl ErrorCode {
    /// The code for the low seven bits of an error byte; `None` for 0 (no error).
    pub fn from_bits(bits: u8) -> Option<Self> {
        use ErrorCode::*;
        Some(match bits & 0x7F {
            0 => return None,
            1 => ResultFail,
            2 => Instruction,
            3 => Crc,
            4 => DataRange,
            5 => DataLength,
            6 => DataLimit,
            7 => Access,
            n => Other(n),
        })
    }

    /// The code's numeric value.
    pub fn bits(self) -> u8 {
        use ErrorCode::*;
        match self {
            ResultFail => 1,
            Instruction => 2,
            Crc => 3,
            DataRange => 4,
            DataLength => 5,
            DataLimit => 6,
            Access => 7,
            Other(n) => n & 0x7F,
        }
    }
}

impl fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let text = match self {
            ErrorCode::ResultFail => "result fail (the instruction failed)",
            ErrorCode::Instruction => "instruction error (undefined instruction, or Action without Reg Write)",
            ErrorCode::Crc => "CRC error (the instruction packet was corrupted)",
            ErrorCode::DataRange => "data range error (value outside the item's range)",
            ErrorCode::DataLength => "data length error (fewer bytes than the item's size)",
            ErrorCode::DataLimit => "data limit error (value outside the configured limit)",
            ErrorCode::Access => "access error (read-only or undefined address, or EEPROM written with torque on)",
            ErrorCode::Other(n) => return write!(f, "unknown error code {n}"),
        };
        f.write_str(text)
    }
}

/// A status's error byte: bit 7 is the Alert flag, the low seven bits an [`ErrorCode`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ErrorByte(pub u8);

impl ErrorByte {
    /// The Alert bit: the device has a hardware error (read Hardware Error Status, 70).
    pub const ALERT: u8 = 0x80;

    /// Whether the Alert bit is set.
    pub fn alert(self) -> bool {
        self.0 & Self::ALERT != 0
    }

    /// The error code, if any.
    pub fn code(self) -> Option<ErrorCode> {
        ErrorCode::from_bits(self.0)
    }
}

impl fmt::Display for ErrorByte {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.code(), self.alert()) {
            (None, false) => f.write_str("ok"),
            (None, true) => f.write_str("alert (hardware error)"),
            (Some(c), false) => write!(f, "{c}"),
            (Some(c), true) => write!(f, "{c}, with alert (hardware error)"),
        }
    }
}

/// Why the decoder threw away something that began with a header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameError {
    /// The CRC did not match.
    Crc {
        /// The packet's ID field.
        id: u8,
        /// The CRC computed over the bytes received.
        computed: u16,
        /// The CRC the packet carried.
        received: u16,
    },
    /// LEN was below the minimum (3) or above [`MAX_LEN`].
    Length {
        /// The packet's ID field.
        id: u8,
        /// The LEN field.
        len: u16,
    },
    /// An `FF FF FD` in the body without its stuffing `FD` (the CRC matched by chance or the sender is broken).
    Stuffing {
        /// The packet's ID field.
        id: u8,
    },
}

impl FrameError {
    /// The ID field of the rejected frame (itself possibly corrupted).
    pub fn id(&self) -> u8 {
        match *self {
            FrameError::Crc { id, .. } | FrameError::Length { id, .. } | FrameError::Stuffing { id } => id,
        }
    }
}

impl fmt::Display for FrameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            FrameError::Crc { id, computed, received } => {
                write!(f, "bad CRC in packet from id {id}: computed {computed:#06x}, received {received:#06x}")
            }
            FrameError::Length { id, len } => {
                write!(f, "impossible length {len} in packet header for id {id}")
            }
            FrameError::Stuffing { id } => write!(f, "unstuffed FF FF FD in the body of a packet from id {id}"),
        }
    }
}

impl std::error::Error for FrameError {}

/// A streaming packet decoder: [`push`] whatever bytes arrived, then take packets with
/// [`next`] (it is an iterator) until it returns `None` (more bytes needed).
///
/// It hunts for the header and counts the garbage it skips; a bad CRC or impossible length
/// yields a [`FrameError`] and the hunt resumes one byte past the false header. Never panics.
///
/// [`push`]: Decoder::push
/// [`next`]: Iterator::next
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    pos: usize,
    skipped: u64,
}

impl Decoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds received bytes.
    pub fn push(&mut self, data: &[u8]) {
        if self.pos > 0 && self.pos >= self.buf.len() / 2 {
            self.buf.drain(..self.pos);
            self.pos = 0;
        }
        self.buf.extend_from_slice(data);
    }

    /// Forgets everything buffered (e.g. before a new transaction).
    pub fn clear(&mut self) {
        self.buf.clear();
        self.pos = 0;
    }

    /// Bytes buffered and not yet consumed.
    pub fn pending(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// Bytes skipped so far while hunting for a header (garbage and rejected frames' first byte).
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// The ID and LEN fields of a frame begun and not finished, if one is buffered (with its LEN).
    pub fn partial(&self) -> Option<(u8, u16)> {
        let avail = &self.buf[self.pos..];
        (avail.len() >= PREFIX_LEN && avail[..4] == HEADER)
            .then(|| (avail[4], u16::from_le_bytes([avail[5], avail[6]])))
    }

    /// Gives up the frame begun (its header was false, or its LEN claims more than can come): the hunt resumes
    /// one byte past its header, so frames it seemed to swallow are still found.
    pub fn drop_partial(&mut self) {
        if self.partial().is_some() {
            self.skip(1);
        }
    }

    fn skip(&mut self, n: usize) {
        self.pos += n;
        self.skipped += n as u64;
    }

    /// The next complete packet, a framing error, or `None` when more bytes are needed.
    pub fn next_packet(&mut self) -> Option<Result<Packet, FrameError>> {
        let avail = &self.buf[self.pos..];
        match avail.windows(4).position(|w| w == HEADER) {
            Some(i) => self.skip(i),
            None => {
                // Keep a tail that could be the start of a header.
                let keep =
                    (1..=3.min(avail.len())).rev().find(|&k| avail[avail.len() - k..] == HEADER[..k]).unwrap_or(0);
                self.skip(avail.len() - keep);
                return None;
            }
        }
        let avail = &self.buf[self.pos..];
        if avail.len() < PREFIX_LEN {
            return None;
        }
        let id = avail[4];
        let len = u16::from_le_bytes([avail[5], avail[6]]);
        if !(3..=MAX_LEN as u16).contains(&len) {
            self.skip(1);
            return Some(Err(FrameError::Length { id, len }));
        }
        let total = PREFIX_LEN + usize::from(len);
        if avail.len() < total {
            return None;
        }
        let computed = crc16(&avail[..total - 2]);
        let received = u16::from_le_bytes([avail[total - 2], avail[total - 1]]);
        if computed != received {
            self.skip(1);
            return Some(Err(FrameError::Crc { id, computed, received }));
        }
        let instruction = avail[PREFIX_LEN];
        let mut params = Vec::with_capacity(total - PREFIX_LEN - 3);
        if !unstuff_after(&mut params, u8::from(instruction == 0xFF), &avail[PREFIX_LEN + 1..total - 2]) {
            self.skip(1);
            return Some(Err(FrameError::Stuffing { id }));
        }
        self.pos += total;
        Some(Ok(Packet { id, instruction, params }))
    }
}

impl Iterator for Decoder {
    type Item = Result<Packet, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_packet()
    }
}
