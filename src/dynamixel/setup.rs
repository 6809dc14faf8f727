//! Setting a servo up: its ID or baud rate changed (both EEPROM registers, written with torque off) and checked by
//! reading it back, on a bus where no other servo could be changed by mistake.

use super::client::Client;
use super::control_table::{self as ct, BAUD_RATES};
use super::transport::Transport;

/// Why a servo's ID or baud rate was not changed, or not verified.
#[derive(Debug)]
pub enum SetupError {
    /// The bus has no servo, several without one named, or not the one named.
    WhichServo(String),
    /// The new ID is taken by another servo on the bus.
    Taken(u8),
    /// A rate that is not an XM430 rate.
    NotARate(u32),
    /// The bus failed while writing or reading back.
    Bus(super::Error),
    /// Written, but the servo does not read back what was written.
    NotVerified(String),
}

impl std::fmt::Display for SetupError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SetupError::WhichServo(why) => f.write_str(why),
            SetupError::Taken(id) => write!(f, "id {id} is already another servo's on this bus"),
            SetupError::NotARate(b) => write!(f, "{b} is not an XM430 baud rate (one of {BAUD_RATES:?})"),
            SetupError::Bus(e) => write!(f, "{e}"),
            SetupError::NotVerified(why) => write!(f, "written, but not verified: {why}"),
        }
    }
}

impl std::error::Error for SetupError {}

impl From<super::Error> for SetupError {
    fn from(e: super::Error) -> Self {
        SetupError::Bus(e)
    }
}

/// The one servo to change: `id` if given (it must answer), else the only servo on the bus (`found`, from a scan).
pub fn which(found: &[u8], id: Option<u8>) -> Result<u8, SetupError> {
    match (id, found) {
        (Some(id), _) if found.contains(&id) => Ok(id),
        (Some(id), _) => Err(SetupError::WhichServo(format!("no servo {id} answers (found {found:?})"))),
        (None, [only]) => Ok(*only),
        (None, []) => Err(SetupError::WhichServo("no servo answers at this rate".into())),
        (None, many) => Err(SetupError::WhichServo(format!(
            "{} servos answer ({many:?}): name the one to change with --id, or connect it alone",
            many.len()
        ))),
    }
}

/// Changes servo `id`'s ID to `new` (torque off, then the ID register) and reads it back at the new ID.
pub fn set_id<T: Transport>(client: &mut Client<T>, found: &[u8], id: u8, new: u8) -> Result<(), SetupError> {
    if new != id && found.contains(&new) {
        return Err(SetupError::Taken(new));
    }
    client.write_u8(id, ct::TORQUE_ENABLE.address, 0)?;
    // The servo may answer the write under its new ID already: reading back at the new ID decides.
    let written = client.write_u8(id, ct::ID.address, new);
    match client.read_u8(new, ct::ID.address) {
        Ok(v) if v == new => Ok(()),
        Ok(v) => Err(SetupError::NotVerified(format!("servo {new} reads ID {v}"))),
        Err(e) => Err(SetupError::NotVerified(match written {
            Err(w) => format!("{w}; and no servo {new} answers: {e}"),
            Ok(()) => format!("no servo {new} answers: {e}"),
        })),
    }
}

/// The Baud Rate register's value for `baud`.
pub fn baud_value(baud: u32) -> Result<u8, SetupError> {
    BAUD_RATES.iter().position(|&b| b == baud).map(|v| v as u8).ok_or(SetupError::NotARate(baud))
}

/// Changes servo `id`'s baud rate register to `value` (torque off first). The servo answers the write at the old
/// rate or not at all once it switched, so a lost status is not a failure: [`verify_baud`] at the new rate decides.
pub fn write_baud<T: Transport>(client: &mut Client<T>, id: u8, value: u8) -> Result<(), SetupError> {
    client.write_u8(id, ct::TORQUE_ENABLE.address, 0)?;
    match client.write_u8(id, ct::BAUD_RATE.address, value) {
        Ok(()) => Ok(()),
        Err(e) if e.is_transient() => Ok(()),
        Err(e) => Err(e.into()),
    }
}

/// Reads servo `id`'s Baud Rate register on a client at the new rate: it must be `value`.
pub fn verify_baud<T: Transport>(client: &mut Client<T>, id: u8, value: u8) -> Result<(), SetupError> {
    match client.read_u8(id, ct::BAUD_RATE.address) {
        Ok(v) if v == value => Ok(()),
        Ok(v) => Err(SetupError::NotVerified(format!("servo {id} reads Baud Rate {v}, not {value}"))),
        Err(e) => Err(SetupError::NotVerified(format!("servo {id} does not answer at the new rate: {e}"))),
    }
}
