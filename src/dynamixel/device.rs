//! The device side of the codec: an instruction packet parsed into a typed request, as a
//! servo (or the simulator) sees it.

use super::packet::{ErrorCode, Instruction, Packet};

/// An instruction packet's meaning, borrowing its parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request<'a> {
    /// Ping.
    Ping,
    /// Read `len` bytes at `addr`.
    Read {
        /// Start address.
        addr: u16,
        /// Byte count.
        len: u16,
    },
    /// Write `data` at `addr`.
    Write {
        /// Start address.
        addr: u16,
        /// Bytes to write.
        data: &'a [u8],
    },
    /// Register `data` at `addr` for a later Action.
    RegWrite {
        /// Start address.
        addr: u16,
        /// Bytes to write.
        data: &'a [u8],
    },
    /// Apply the registered write.
    Action,
    /// Factory reset with its option byte.
    FactoryReset(u8),
    /// Reboot.
    Reboot,
    /// Clear, with its option parameters.
    Clear(&'a [u8]),
    /// Sync Read of `len` bytes at `addr` from `ids`, replying in that order.
    SyncRead {
        /// Start address.
        addr: u16,
        /// Byte count.
        len: u16,
        /// The devices, in reply order.
        ids: &'a [u8],
    },
    /// Sync Write of `len` bytes at `addr`.
    SyncWrite(SyncWrite<'a>),
    /// Bulk Read; entries of (id, addr, len), replying in that order.
    BulkRead(&'a [u8]),
    /// Bulk Write; entries of (id, addr, len, data).
    BulkWrite(&'a [u8]),
}

/// The body of a Sync Write: `len` bytes at `addr` for each listed device.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SyncWrite<'a> {
    /// Start address.
    pub addr: u16,
    /// Bytes per device.
    pub len: u16,
    body: &'a [u8],
}

impl<'a> SyncWrite<'a> {
    /// The data for device `id`, if the packet addresses it.
    pub fn data_for(&self, id: u8) -> Option<&'a [u8]> {
        let stride = usize::from(self.len) + 1;
        self.body.chunks_exact(stride).find(|c| c[0] == id).map(|c| &c[1..])
    }

    /// The IDs the packet addresses, in order.
    pub fn ids(&self) -> impl Iterator<Item = u8> + 'a {
        let stride = usize::from(self.len) + 1;
        self.body.chunks_exact(stride).map(|c| c[0])
    }
}

fn le16(b: &[u8]) -> u16 {
    u16::from_le_bytes([b[0], b[1]])
}

/// The (addr, len) a Bulk Read asks of `id`, if any.
pub fn bulk_read_entry(entries: &[u8], id: u8) -> Option<(u16, u16)> {
    entries.chunks_exact(5).find(|c| c[0] == id).map(|c| (le16(&c[1..]), le16(&c[3..])))
}

/// The IDs a Bulk Read addresses, in reply order.
pub fn bulk_read_ids(entries: &[u8]) -> impl Iterator<Item = u8> + '_ {
    entries.chunks_exact(5).map(|c| c[0])
}

/// Each (id, addr, data) of a Bulk Write; `None` for a truncated body.
pub fn bulk_write_entries(body: &[u8]) -> Option<Vec<(u8, u16, &[u8])>> {
    let mut out = Vec::new();
    let mut rest = body;
    while !rest.is_empty() {
        if rest.len() < 5 {
            return None;
        }
        let n = usize::from(le16(&rest[3..]));
        let data = rest.get(5..5 + n)?;
        out.push((rest[0], le16(&rest[1..]), data));
        rest = &rest[5 + n..];
    }
    Some(out)
}

/// Parses an instruction packet. An unknown instruction gives [`ErrorCode::Instruction`];
/// parameters of the wrong shape give [`ErrorCode::DataLength`].
pub fn parse_request(packet: &Packet) -> Result<Request<'_>, ErrorCode> {
    let p = packet.params.as_slice();
    let need = |n: usize| {
        if p.len() >= n {
            Ok(())
        } else {
            Err(ErrorCode::DataLength)
        }
    };
    let inst = Instruction::from_code(packet.instruction).ok_or(ErrorCode::Instruction)?;
    Ok(match inst {
        Instruction::Ping => Request::Ping,
        Instruction::Read => {
            need(4)?;
            Request::Read { addr: le16(p), len: le16(&p[2..]) }
        }
        Instruction::Write | Instruction::RegWrite => {
            need(3)?;
            let (addr, data) = (le16(p), &p[2..]);
            if inst == Instruction::Write {
                Request::Write { addr, data }
            } else {
                Request::RegWrite { addr, data }
            }
        }
        Instruction::Action => Request::Action,
        Instruction::FactoryReset => {
            need(1)?;
            Request::FactoryReset(p[0])
        }
        Instruction::Reboot => Request::Reboot,
        Instruction::Clear => Request::Clear(p),
        Instruction::SyncRead => {
            need(4)?;
            Request::SyncRead { addr: le16(p), len: le16(&p[2..]), ids: &p[4..] }
        }
        Instruction::SyncWrite => {
            need(4)?;
            let (addr, len, body) = (le16(p), le16(&p[2..]), &p[4..]);
            if len == 0 || body.len() % (usize::from(len) + 1) != 0 {
                return Err(ErrorCode::DataLength);
            }
            Request::SyncWrite(SyncWrite { addr, len, body })
        }
        Instruction::BulkRead => {
            if p.len() % 5 != 0 {
                return Err(ErrorCode::DataLength);
            }
            Request::BulkRead(p)
        }
        Instruction::BulkWrite => {
            bulk_write_entries(p).ok_or(ErrorCode::DataLength)?;
            Request::BulkWrite(p)
        }
        Instruction::Status => return Err(ErrorCode::Instruction),
    })
}
