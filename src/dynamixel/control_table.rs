//! The XM430-W350 control table as typed registers, and unit conversions.
//!
//! Each [`Register`] carries its range and factory value too, so the simulator's model is built
//! from the same table the controller reads from.

use std::f64::consts::TAU;
use std::fmt;

/// Who may write a register.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Read only.
    R,
    /// Read and write.
    RW,
}

/// Where a register lives: EEPROM items are writable only with torque off.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Area {
    /// Non-volatile; written only while Torque Enable is 0.
    Eeprom,
    /// Volatile; reset by Reboot.
    Ram,
}

/// One item of the control table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Register {
    /// The e-manual's name.
    pub name: &'static str,
    /// First byte's address.
    pub address: u16,
    /// Size in bytes (1, 2 or 4), little-endian on the wire.
    pub size: u8,
    /// Read-only or read-write.
    pub access: Access,
    /// EEPROM or RAM.
    pub area: Area,
    /// Smallest value a write may carry (negative means the item is signed).
    pub min: i64,
    /// Largest value a write may carry.
    pub max: i64,
    /// Factory value.
    pub default: i64,
}

impl Register {
    /// Whether the item is a signed (two's complement) value.
    pub fn signed(&self) -> bool {
        self.min < 0
    }

    /// Decodes the item's little-endian bytes, sign-extending signed items.
    pub fn decode(&self, bytes: &[u8]) -> i64 {
        let mut raw = [0u8; 8];
        let n = usize::from(self.size).min(bytes.len());
        raw[..n].copy_from_slice(&bytes[..n]);
        let v = u64::from_le_bytes(raw);
        let shift = 64 - 8 * u32::from(self.size);
        if self.signed() {
            ((v << shift) as i64) >> shift
        } else {
            v as i64
        }
    }

    /// Encodes a value into the item's little-endian bytes (truncated to its size).
    pub fn encode(&self, value: i64) -> ([u8; 4], usize) {
        let b = (value as u32).to_le_bytes();
        (b, usize::from(self.size))
    }

    /// The addresses this item covers.
    pub fn span(&self) -> std::ops::Range<u16> {
        self.address..self.address + u16::from(self.size)
    }
}

const fn reg(
    name: &'static str,
    address: u16,
    size: u8,
    access: Access,
    area: Area,
    (min, max): (i64, i64),
    default: i64,
) -> Register {
    Register { name, address, size, access, area, min, max, default }
}

use Access::{R, RW};
use Area::{Eeprom as E, Ram as M};

const U8: (i64, i64) = (0, 0xFF);
const U16: (i64, i64) = (0, 0xFFFF);
const I16: (i64, i64) = (i16::MIN as i64, i16::MAX as i64);
const U32: (i64, i64) = (0, u32::MAX as i64);
const I32: (i64, i64) = (i32::MIN as i64, i32::MAX as i64);
const GAIN: (i64, i64) = (0, 16383);

/// Model Number (1020 for the XM430-W350).
pub const MODEL_NUMBER: Register = reg("Model Number", 0, 2, R, E, U16, 1020);
/// Model Information.
pub const MODEL_INFORMATION: Register = reg("Model Information", 2, 4, R, E, U32, 0);
/// Firmware Version.
pub const FIRMWARE_VERSION: Register = reg("Firmware Version", 6, 1, R, E, U8, 48);
/// ID (0..252).
pub const ID: Register = reg("ID", 7, 1, RW, E, (0, 252), 1);
/// Baud Rate: see [`baud_from_register`].
pub const BAUD_RATE: Register = reg("Baud Rate", 8, 1, RW, E, (0, 7), 1);
/// Return Delay Time, unit 2 us.
pub const RETURN_DELAY_TIME: Register = reg("Return Delay Time", 9, 1, RW, E, (0, 254), 250);
/// Drive Mode: bit 0 reverse, bit 2 time-based profile.
pub const DRIVE_MODE: Register = reg("Drive Mode", 10, 1, RW, E, (0, 13), 0);
/// Operating Mode: 0 current, 1 velocity, 3 position, 4 extended position, 5 current-based position, 16 PWM.
pub const OPERATING_MODE: Register = reg("Operating Mode", 11, 1, RW, E, (0, 16), 3);
/// Secondary (shadow) ID; 255 = off.
pub const SECONDARY_ID: Register = reg("Secondary ID", 12, 1, RW, E, (0, 255), 255);
/// Protocol Type (2 = Protocol 2.0).
pub const PROTOCOL_TYPE: Register = reg("Protocol Type", 13, 1, RW, E, (1, 2), 2);
/// Homing Offset, counts.
pub const HOMING_OFFSET: Register = reg("Homing Offset", 20, 4, RW, E, (-1_044_479, 1_044_479), 0);
/// Moving Threshold, velocity units.
pub const MOVING_THRESHOLD: Register = reg("Moving Threshold", 24, 4, RW, E, (0, 1023), 10);
/// Temperature Limit, degrees C.
pub const TEMPERATURE_LIMIT: Register = reg("Temperature Limit", 31, 1, RW, E, (0, 100), 80);
/// Max Voltage Limit, 0.1 V.
pub const MAX_VOLTAGE_LIMIT: Register = reg("Max Voltage Limit", 32, 2, RW, E, (60, 160), 160);
/// Min Voltage Limit, 0.1 V.
pub const MIN_VOLTAGE_LIMIT: Register = reg("Min Voltage Limit", 34, 2, RW, E, (60, 160), 95);
/// PWM Limit.
pub const PWM_LIMIT: Register = reg("PWM Limit", 36, 2, RW, E, (0, 885), 885);
/// Current Limit, 2.69 mA units.
pub const CURRENT_LIMIT: Register = reg("Current Limit", 38, 2, RW, E, (0, 1193), 1193);
/// Velocity Limit, 0.229 rpm units.
pub const VELOCITY_LIMIT: Register = reg("Velocity Limit", 44, 4, RW, E, (0, 1023), 350);
/// Max Position Limit, counts.
pub const MAX_POSITION_LIMIT: Register = reg("Max Position Limit", 48, 4, RW, E, (0, 4095), 4095);
/// Min Position Limit, counts.
pub const MIN_POSITION_LIMIT: Register = reg("Min Position Limit", 52, 4, RW, E, (0, 4095), 0);
/// Shutdown: which hardware errors turn torque off.
pub const SHUTDOWN: Register = reg("Shutdown", 63, 1, RW, E, U8, 52);
/// Torque Enable.
pub const TORQUE_ENABLE: Register = reg("Torque Enable", 64, 1, RW, M, (0, 1), 0);
/// LED.
pub const LED: Register = reg("LED", 65, 1, RW, M, (0, 1), 0);
/// Status Return Level: 0 ping only, 1 ping and reads, 2 all.
pub const STATUS_RETURN_LEVEL: Register = reg("Status Return Level", 68, 1, RW, M, (0, 2), 2);
/// Registered Instruction: 1 while a Reg Write waits for Action.
pub const REGISTERED_INSTRUCTION: Register = reg("Registered Instruction", 69, 1, R, M, U8, 0);
/// Hardware Error Status: see [`HardwareErrors`].
pub const HARDWARE_ERROR_STATUS: Register = reg("Hardware Error Status", 70, 1, R, M, U8, 0);
/// Velocity I Gain.
pub const VELOCITY_I_GAIN: Register = reg("Velocity I Gain", 76, 2, RW, M, GAIN, 1920);
/// Velocity P Gain.
pub const VELOCITY_P_GAIN: Register = reg("Velocity P Gain", 78, 2, RW, M, GAIN, 100);
/// Position D Gain.
pub const POSITION_D_GAIN: Register = reg("Position D Gain", 80, 2, RW, M, GAIN, 0);
/// Position I Gain.
pub const POSITION_I_GAIN: Register = reg("Position I Gain", 82, 2, RW, M, GAIN, 0);
/// Position P Gain.
pub const POSITION_P_GAIN: Register = reg("Position P Gain", 84, 2, RW, M, GAIN, 800);
/// Feedforward 2nd Gain.
pub const FEEDFORWARD_2ND_GAIN: Register = reg("Feedforward 2nd Gain", 88, 2, RW, M, GAIN, 0);
/// Feedforward 1st Gain.
pub const FEEDFORWARD_1ST_GAIN: Register = reg("Feedforward 1st Gain", 90, 2, RW, M, GAIN, 0);
/// Bus Watchdog, unit 20 ms, 0 = off; reads [`BUS_WATCHDOG_ERROR`] after it fired.
pub const BUS_WATCHDOG: Register = reg("Bus Watchdog", 98, 1, RW, M, (0, 127), 0);
/// Goal PWM.
pub const GOAL_PWM: Register = reg("Goal PWM", 100, 2, RW, M, (-885, 885), 885);
/// Goal Current, 2.69 mA units.
pub const GOAL_CURRENT: Register = reg("Goal Current", 102, 2, RW, M, (-1193, 1193), 1193);
/// Goal Velocity, 0.229 rpm units.
pub const GOAL_VELOCITY: Register = reg("Goal Velocity", 104, 4, RW, M, (-1023, 1023), 0);
/// Profile Acceleration, 214.577 rev/min^2 units (0 = infinite).
pub const PROFILE_ACCELERATION: Register = reg("Profile Acceleration", 108, 4, RW, M, (0, 32767), 0);
/// Profile Velocity, 0.229 rpm units (0 = Velocity Limit).
pub const PROFILE_VELOCITY: Register = reg("Profile Velocity", 112, 4, RW, M, (0, 32767), 0);
/// Goal Position, counts.
pub const GOAL_POSITION: Register = reg("Goal Position", 116, 4, RW, M, (-1_048_575, 1_048_575), 2048);
/// Realtime Tick, ms modulo 32768.
pub const REALTIME_TICK: Register = reg("Realtime Tick", 120, 2, R, M, U16, 0);
/// Moving: 1 while the servo moves.
pub const MOVING: Register = reg("Moving", 122, 1, R, M, U8, 0);
/// Moving Status: bit 0 in position, bit 1 profile ongoing, bits 4-5 profile type.
pub const MOVING_STATUS: Register = reg("Moving Status", 123, 1, R, M, U8, 0);
/// Present PWM.
pub const PRESENT_PWM: Register = reg("Present PWM", 124, 2, R, M, I16, 0);
/// Present Current, 2.69 mA units.
pub const PRESENT_CURRENT: Register = reg("Present Current", 126, 2, R, M, I16, 0);
/// Present Velocity, 0.229 rpm units.
pub const PRESENT_VELOCITY: Register = reg("Present Velocity", 128, 4, R, M, I32, 0);
/// Present Position, counts.
pub const PRESENT_POSITION: Register = reg("Present Position", 132, 4, R, M, I32, 2048);
/// Velocity Trajectory (the profile's velocity), 0.229 rpm units.
pub const VELOCITY_TRAJECTORY: Register = reg("Velocity Trajectory", 136, 4, R, M, I32, 0);
/// Position Trajectory (the profile's position), counts.
pub const POSITION_TRAJECTORY: Register = reg("Position Trajectory", 140, 4, R, M, I32, 2048);
/// Present Input Voltage, 0.1 V.
pub const PRESENT_INPUT_VOLTAGE: Register = reg("Present Input Voltage", 144, 2, R, M, U16, 120);
/// Present Temperature, degrees C.
pub const PRESENT_TEMPERATURE: Register = reg("Present Temperature", 146, 1, R, M, U8, 30);

/// Every register, in address order.
pub const ALL: &[Register] = &[
    MODEL_NUMBER,
    MODEL_INFORMATION,
    FIRMWARE_VERSION,
    ID,
    BAUD_RATE,
    RETURN_DELAY_TIME,
    DRIVE_MODE,
    OPERATING_MODE,
    SECONDARY_ID,
    PROTOCOL_TYPE,
    HOMING_OFFSET,
    MOVING_THRESHOLD,
    TEMPERATURE_LIMIT,
    MAX_VOLTAGE_LIMIT,
    MIN_VOLTAGE_LIMIT,
    PWM_LIMIT,
    CURRENT_LIMIT,
    VELOCITY_LIMIT,
    MAX_POSITION_LIMIT,
    MIN_POSITION_LIMIT,
    SHUTDOWN,
    TORQUE_ENABLE,
    LED,
    STATUS_RETURN_LEVEL,
    REGISTERED_INSTRUCTION,
    HARDWARE_ERROR_STATUS,
    VELOCITY_I_GAIN,
    VELOCITY_P_GAIN,
    POSITION_D_GAIN,
    POSITION_I_GAIN,
    POSITION_P_GAIN,
    FEEDFORWARD_2ND_GAIN,
    FEEDFORWARD_1ST_GAIN,
    BUS_WATCHDOG,
    GOAL_PWM,
    GOAL_CURRENT,
    GOAL_VELOCITY,
    PROFILE_ACCELERATION,
    PROFILE_VELOCITY,
    GOAL_POSITION,
    REALTIME_TICK,
    MOVING,
    MOVING_STATUS,
    PRESENT_PWM,
    PRESENT_CURRENT,
    PRESENT_VELOCITY,
    PRESENT_POSITION,
    VELOCITY_TRAJECTORY,
    POSITION_TRAJECTORY,
    PRESENT_INPUT_VOLTAGE,
    PRESENT_TEMPERATURE,
];

/// Size of the table in bytes (addresses 0..=146).
pub const TABLE_SIZE: usize = 147;

/// The first address of the RAM area; everything below is EEPROM.
pub const RAM_START: u16 = 64;

/// Value Bus Watchdog reads after it fired (-1 as a byte).
pub const BUS_WATCHDOG_ERROR: u8 = 0xFF;

/// The register covering `addr`, if any.
pub fn register_at(addr: u16) -> Option<&'static Register> {
    ALL.iter().find(|r| r.span().contains(&addr))
}

/// The XM430's baud rates in bit/s, by Baud Rate register value (0..=7).
pub const BAUD_RATES: [u32; 8] = [9600, 57_600, 115_200, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000];

/// Baud rate in bit/s for a Baud Rate register value.
pub fn baud_from_register(value: u8) -> Option<u32> {
    BAUD_RATES.get(usize::from(value)).copied()
}

/// Position counts per revolution.
pub const COUNTS_PER_REV: f64 = 4096.0;
/// The raw position that is 0 rad.
pub const CENTER_COUNTS: i32 = 2048;
/// One velocity unit in rpm.
pub const RPM_PER_VELOCITY_UNIT: f64 = 0.229;
/// One current unit in mA.
pub const MA_PER_CURRENT_UNIT: f64 = 2.69;
/// One profile-acceleration unit in rev/min^2.
pub const REV_MIN2_PER_ACCEL_UNIT: f64 = 214.577;

/// Radians for a raw position (2048 = 0 rad, 4096 counts a turn).
pub fn counts_to_rad(counts: i32) -> f64 {
    fractional_counts_to_rad(f64::from(counts))
}

/// [`counts_to_rad`] of a position between counts (a simulated servo's exact one).
pub fn fractional_counts_to_rad(counts: f64) -> f64 {
    (counts - f64::from(CENTER_COUNTS)) * TAU / COUNTS_PER_REV
}

/// The raw position nearest to `rad`.
pub fn rad_to_counts(rad: f64) -> i32 {
    (rad * COUNTS_PER_REV / TAU).round() as i32 + CENTER_COUNTS
}

/// rad/s per velocity unit (0.229 rpm).
pub const RAD_S_PER_VELOCITY_UNIT: f64 = RPM_PER_VELOCITY_UNIT * TAU / 60.0;
/// rad/s^2 per profile-acceleration unit (214.577 rev/min^2).
pub const RAD_S2_PER_ACCEL_UNIT: f64 = REV_MIN2_PER_ACCEL_UNIT * TAU / 3600.0;

/// rad/s for a velocity value.
pub fn velocity_to_rad_s(units: i32) -> f64 {
    f64::from(units) * RAD_S_PER_VELOCITY_UNIT
}

/// The velocity value nearest to `rad_s`.
pub fn rad_s_to_velocity(rad_s: f64) -> i32 {
    (rad_s / RAD_S_PER_VELOCITY_UNIT).round() as i32
}

/// mA for a current value.
pub fn current_to_ma(units: i16) -> f64 {
    f64::from(units) * MA_PER_CURRENT_UNIT
}

/// The current value nearest to `ma`.
pub fn ma_to_current(ma: f64) -> i16 {
    (ma / MA_PER_CURRENT_UNIT).round() as i16
}

/// rad/s^2 for a profile-acceleration value.
pub fn accel_to_rad_s2(units: u32) -> f64 {
    f64::from(units) * RAD_S2_PER_ACCEL_UNIT
}

/// The profile-acceleration value nearest to `rad_s2` (at least 1 for any positive input, since
/// 0 would mean infinite acceleration).
pub fn rad_s2_to_accel(rad_s2: f64) -> u32 {
    let units = (rad_s2 / RAD_S2_PER_ACCEL_UNIT).round().max(0.0) as u32;
    if rad_s2 > 0.0 {
        units.max(1)
    } else {
        units
    }
}

/// The bits of Hardware Error Status (70).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct HardwareErrors(pub u8);

impl HardwareErrors {
    /// Input voltage out of the configured range.
    pub const INPUT_VOLTAGE: u8 = 0x01;
    /// Internal temperature above the limit.
    pub const OVERHEATING: u8 = 0x04;
    /// Motor encoder fault.
    pub const MOTOR_ENCODER: u8 = 0x08;
    /// Electrical shock or insufficient power.
    pub const ELECTRICAL_SHOCK: u8 = 0x10;
    /// Persistent load beyond the maximum output.
    pub const OVERLOAD: u8 = 0x20;

    const NAMES: [(u8, &'static str); 5] = [
        (Self::INPUT_VOLTAGE, "input voltage error"),
        (Self::OVERHEATING, "overheating"),
        (Self::MOTOR_ENCODER, "motor encoder error"),
        (Self::ELECTRICAL_SHOCK, "electrical shock"),
        (Self::OVERLOAD, "overload"),
    ];

    /// The text of every set bit (unknown bits as hex).
    pub fn descriptions(self) -> Vec<String> {
        let mut out: Vec<String> =
            Self::NAMES.iter().filter(|(bit, _)| self.0 & bit != 0).map(|(_, n)| (*n).to_string()).collect();
        let known = Self::NAMES.iter().fold(0, |acc, (bit, _)| acc | bit);
        if self.0 & !known != 0 {
            out.push(format!("unknown bits {:#04x}", self.0 & !known));
        }
        out
    }
}

impl fmt::Display for HardwareErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0 == 0 {
            f.write_str("no hardware error")
        } else {
            f.write_str(&self.descriptions().join(", "))
        }
    }
}
