//! The payloads, little-endian, fixed layouts (`docs/protocol.md` has the tables). Per-pin
//! arrays are read into and written from caller-owned slices: nothing allocates.

use crate::frame::{Kind, CRC32C};
use crate::ProtocolError;

/// The layouts below, as text: its CRC-32C is the schema hash both sides compare in the
/// handshake, so a firmware built from another layout is refused even at the same version.
pub const SCHEMA: &str = "clay-link/1;\
hello=u8 version,u32 schema;\
capabilities=u8 version,u8[3] firmware,u16 rows,u16 cols,u8 adc_bits,u16 row_valves,u16 column_valves,\
u8 supply_valves,u16 loop_hz,u16 watchdog_min_ms,u16 watchdog_max_ms,u32 schema;\
arm=u16 watchdog_ms;disarm=;heartbeat=;clear_fault=;\
configuration=u8 key,u32 value;\
fault=u8 code,u16 pin,u32 detail;\
command=u8 flags(source,vent,estop),u16 inlet,u16 outlet,i16[rows] row_duty,u8[ceil(cols/8)] columns;\
sensor=u16 status,u32 last_command,u16 line_count,u16[rows*cols] height_counts";

/// The schema hash of this build.
pub fn schema_hash() -> u32 {
    CRC32C.checksum(SCHEMA.as_bytes())
}

fn need(kind: Kind, payload: &[u8], expected: usize) -> Result<(), ProtocolError> {
    if payload.len() == expected {
        Ok(())
    } else {
        Err(ProtocolError::Length {
            kind: kind.name(),
            len: payload.len(),
            expected,
        })
    }
}

fn u16_at(p: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([p[i], p[i + 1]])
}

fn u32_at(p: &[u8], i: usize) -> u32 {
    u32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]])
}

/// Host → device: who is there, and which protocol the host speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Hello {
    /// Protocol version.
    pub version: u8,
    /// Schema hash.
    pub schema: u32,
}

impl Hello {
    /// Payload length.
    pub const LEN: usize = 5;
    /// Append the payload.
    pub fn write(&self, out: &mut Vec<u8>) {
        out.push(self.version);
        out.extend_from_slice(&self.schema.to_le_bytes());
    }
    /// Parse a payload.
    pub fn read(p: &[u8]) -> Result<Self, ProtocolError> {
        need(Kind::Hello, p, Self::LEN)?;
        Ok(Self {
            version: p[0],
            schema: u32_at(p, 1),
        })
    }
}

/// Supply valves a device has (bits of [`Capabilities::supply_valves`]).
pub mod supply_valves {
    /// The inlet flow-valve pair.
    pub const INLET: u8 = 1;
    /// The outlet flow-valve pair.
    pub const OUTLET: u8 = 2;
    /// The source-selection valve.
    pub const SOURCE: u8 = 4;
    /// The vent valve.
    pub const VENT: u8 = 8;
}

/// Device → host: what the device is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capabilities {
    /// Protocol version.
    pub version: u8,
    /// Firmware version, major.minor.patch.
    pub firmware: [u8; 3],
    /// Pin rows.
    pub rows: u16,
    /// Pin columns.
    pub cols: u16,
    /// Bits of the height and line ADCs.
    pub adc_bits: u8,
    /// Row valves.
    pub row_valves: u16,
    /// Column valves.
    pub column_valves: u16,
    /// Supply valves ([`supply_valves`] bits).
    pub supply_valves: u8,
    /// The device's own tick rate, Hz.
    pub loop_hz: u16,
    /// Shortest watchdog it accepts, ms.
    pub watchdog_min_ms: u16,
    /// Longest watchdog it accepts, ms.
    pub watchdog_max_ms: u16,
    /// Schema hash.
    pub schema: u32,
}

impl Capabilities {
    /// Payload length.
    pub const LEN: usize = 24;
    /// Append the payload.
    pub fn write(&self, out: &mut Vec<u8>) {
        out.push(self.version);
        out.extend_from_slice(&self.firmware);
        for v in [self.rows, self.cols] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.push(self.adc_bits);
        for v in [self.row_valves, self.column_valves] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.push(self.supply_valves);
        for v in [self.loop_hz, self.watchdog_min_ms, self.watchdog_max_ms] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.schema.to_le_bytes());
    }
    /// Parse a payload.
    pub fn read(p: &[u8]) -> Result<Self, ProtocolError> {
        need(Kind::Capabilities, p, Self::LEN)?;
        Ok(Self {
            version: p[0],
            firmware: [p[1], p[2], p[3]],
            rows: u16_at(p, 4),
            cols: u16_at(p, 6),
            adc_bits: p[8],
            row_valves: u16_at(p, 9),
            column_valves: u16_at(p, 11),
            supply_valves: p[13],
            loop_hz: u16_at(p, 14),
            watchdog_min_ms: u16_at(p, 16),
            watchdog_max_ms: u16_at(p, 18),
            schema: u32_at(p, 20),
        })
    }
}

/// Host → device: apply commands from now on; without a valid command for `watchdog_ms` the
/// device goes to its safe state and latches a fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Arm {
    /// Watchdog, ms.
    pub watchdog_ms: u16,
}

impl Arm {
    /// Payload length.
    pub const LEN: usize = 2;
    /// Append the payload.
    pub fn write(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.watchdog_ms.to_le_bytes());
    }
    /// Parse a payload.
    pub fn read(p: &[u8]) -> Result<Self, ProtocolError> {
        need(Kind::Arm, p, Self::LEN)?;
        Ok(Self {
            watchdog_ms: u16_at(p, 0),
        })
    }
}

/// Configuration keys.
pub mod config {
    /// The watchdog, ms.
    pub const WATCHDOG_MS: u8 = 1;
    /// Send a sensor frame every this many ticks (1: every tick).
    pub const SENSOR_DECIMATION: u8 = 2;
}

/// Host → device: one setting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Configuration {
    /// Which ([`config`]).
    pub key: u8,
    /// Its value.
    pub value: u32,
}

impl Configuration {
    /// Payload length.
    pub const LEN: usize = 5;
    /// Append the payload.
    pub fn write(&self, out: &mut Vec<u8>) {
        out.push(self.key);
        out.extend_from_slice(&self.value.to_le_bytes());
    }
    /// Parse a payload.
    pub fn read(p: &[u8]) -> Result<Self, ProtocolError> {
        need(Kind::Configuration, p, Self::LEN)?;
        Ok(Self {
            key: p[0],
            value: u32_at(p, 1),
        })
    }
}

/// Fault codes.
pub mod fault {
    /// No valid command within the watchdog time.
    pub const WATCHDOG: u8 = 1;
    /// A height sensor stopped changing while its pin was driven.
    pub const SENSOR_STUCK: u8 = 2;
    /// A height sensor reads its rail.
    pub const SENSOR_RAILED: u8 = 3;
    /// The pump's pressure is gone.
    pub const PUMP_LOST: u8 = 4;
    /// The host asked for an emergency stop.
    pub const ESTOP: u8 = 5;
    /// Name of a code, for messages.
    pub fn name(code: u8) -> &'static str {
        match code {
            WATCHDOG => "watchdog: no valid command in time",
            SENSOR_STUCK => "a height sensor is stuck",
            SENSOR_RAILED => "a height sensor reads its rail",
            PUMP_LOST => "the pump's pressure is lost",
            ESTOP => "emergency stop",
            _ => "unknown fault",
        }
    }
}

/// Device → host: a fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fault {
    /// Which ([`fault`]).
    pub code: u8,
    /// The pin concerned (`u16::MAX`: none).
    pub pin: u16,
    /// Code-specific detail (the watchdog: ms since the last valid command).
    pub detail: u32,
}

impl Fault {
    /// Payload length.
    pub const LEN: usize = 7;
    /// Append the payload.
    pub fn write(&self, out: &mut Vec<u8>) {
        out.push(self.code);
        out.extend_from_slice(&self.pin.to_le_bytes());
        out.extend_from_slice(&self.detail.to_le_bytes());
    }
    /// Parse a payload.
    pub fn read(p: &[u8]) -> Result<Self, ProtocolError> {
        need(Kind::Fault, p, Self::LEN)?;
        Ok(Self {
            code: p[0],
            pin: u16_at(p, 1),
            detail: u32_at(p, 3),
        })
    }
}

/// Bits of [`CommandHeader::flags`].
pub mod command_flags {
    /// The supply's source-selection valve open.
    pub const SOURCE_OPEN: u8 = 1;
    /// The vent valve open.
    pub const VENT_OPEN: u8 = 2;
    /// Emergency stop: safe state at once, latched as a fault.
    pub const ESTOP: u8 = 4;
}

/// The scalar part of a command; the row duties and column states travel beside it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CommandHeader {
    /// [`command_flags`] bits.
    pub flags: u8,
    /// Inlet pair's duty, 0..=65535 for 0..=1.
    pub inlet: u16,
    /// Outlet pair's duty, 0..=65535 for 0..=1.
    pub outlet: u16,
}

/// Payload length of a command for `rows × cols`.
pub const fn command_len(rows: usize, cols: usize) -> usize {
    5 + 2 * rows + cols.div_ceil(8)
}

/// A signed duty fraction as an `i16` (±32767 for ±1; NaN closes the valve).
pub fn duty_to_wire(d: f64) -> i16 {
    if d.is_finite() {
        (d.clamp(-1.0, 1.0) * 32767.0).round() as i16
    } else {
        0
    }
}

/// The duty fraction of a wire `i16`.
pub fn duty_from_wire(d: i16) -> f64 {
    (d as f64 / 32767.0).clamp(-1.0, 1.0)
}

/// An unsigned duty fraction as a `u16` (65535 for 1).
pub fn fraction_to_wire(d: f64) -> u16 {
    if d.is_finite() {
        (d.clamp(0.0, 1.0) * 65535.0).round() as u16
    } else {
        0
    }
}

/// The fraction of a wire `u16`.
pub fn fraction_from_wire(d: u16) -> f64 {
    d as f64 / 65535.0
}

/// Append a command payload.
pub fn write_command(out: &mut Vec<u8>, header: &CommandHeader, row_duty: &[i16], column_open: &[bool]) {
    out.push(header.flags);
    out.extend_from_slice(&header.inlet.to_le_bytes());
    out.extend_from_slice(&header.outlet.to_le_bytes());
    for d in row_duty {
        out.extend_from_slice(&d.to_le_bytes());
    }
    for chunk in column_open.chunks(8) {
        let mut byte = 0u8;
        for (bit, &open) in chunk.iter().enumerate() {
            byte |= (open as u8) << bit;
        }
        out.push(byte);
    }
}

/// Parse a command payload for `row_duty.len()` rows and `column_open.len()` columns into them.
pub fn read_command(p: &[u8], row_duty: &mut [i16], column_open: &mut [bool]) -> Result<CommandHeader, ProtocolError> {
    let (rows, cols) = (row_duty.len(), column_open.len());
    need(Kind::Command, p, command_len(rows, cols))?;
    for (r, d) in row_duty.iter_mut().enumerate() {
        *d = i16::from_le_bytes([p[5 + 2 * r], p[6 + 2 * r]]);
    }
    let bits = &p[5 + 2 * rows..];
    for (c, open) in column_open.iter_mut().enumerate() {
        *open = bits[c / 8] >> (c % 8) & 1 == 1;
    }
    Ok(CommandHeader {
        flags: p[0],
        inlet: u16_at(p, 1),
        outlet: u16_at(p, 3),
    })
}

/// Bits of [`SensorHeader::status`].
pub mod status {
    /// Armed: applying commands.
    pub const ARMED: u16 = 1;
    /// A fault is latched (safe state until cleared).
    pub const FAULT_LATCHED: u16 = 2;
    /// The watchdog tripped (part of the latched fault).
    pub const WATCHDOG: u16 = 4;
    /// Emergency stop latched.
    pub const ESTOP: u16 = 8;
    /// The pump's pressure is lost.
    pub const PUMP_LOST: u16 = 16;
    /// A height sensor is stuck or railed.
    pub const SENSOR_FAULT: u16 = 32;
}

/// The scalar part of a sensor frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SensorHeader {
    /// [`status`] bits.
    pub status: u16,
    /// Sequence number of the last command applied (0: none yet).
    pub last_command: u32,
    /// The line pressure sensor's ADC count.
    pub line_count: u16,
}

/// Payload length of a sensor frame for `pins` pins.
pub const fn sensor_len(pins: usize) -> usize {
    8 + 2 * pins
}

/// Append a sensor payload.
pub fn write_sensor(out: &mut Vec<u8>, header: &SensorHeader, counts: &[u16]) {
    out.extend_from_slice(&header.status.to_le_bytes());
    out.extend_from_slice(&header.last_command.to_le_bytes());
    out.extend_from_slice(&header.line_count.to_le_bytes());
    for c in counts {
        out.extend_from_slice(&c.to_le_bytes());
    }
}

/// Parse a sensor payload for `counts.len()` pins into `counts`.
pub fn read_sensor(p: &[u8], counts: &mut [u16]) -> Result<SensorHeader, ProtocolError> {
    need(Kind::Sensor, p, sensor_len(counts.len()))?;
    for (i, c) in counts.iter_mut().enumerate() {
        *c = u16_at(p, 8 + 2 * i);
    }
    Ok(SensorHeader {
        status: u16_at(p, 0),
        last_command: u32_at(p, 2),
        line_count: u16_at(p, 6),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_payload_round_trips_and_a_wrong_length_is_refused() {
        let caps = Capabilities {
            version: 1,
            firmware: [0, 3, 1],
            rows: 5,
            cols: 5,
            adc_bits: 12,
            row_valves: 5,
            column_valves: 5,
            supply_valves: supply_valves::INLET | supply_valves::OUTLET,
            loop_hz: 1000,
            watchdog_min_ms: 5,
            watchdog_max_ms: 1000,
            schema: schema_hash(),
        };
        let mut out = Vec::new();
        caps.write(&mut out);
        assert_eq!(out.len(), Capabilities::LEN);
        assert_eq!(Capabilities::read(&out), Ok(caps));
        assert!(Capabilities::read(&out[1..]).is_err());
        let (duty, cols) = (
            [duty_to_wire(0.5), duty_to_wire(-1.0), duty_to_wire(f64::NAN)],
            [true, false, true, true, false, false, false, false, true],
        );
        let header = CommandHeader {
            flags: command_flags::SOURCE_OPEN,
            inlet: fraction_to_wire(0.25),
            outlet: 0,
        };
        let mut out = Vec::new();
        write_command(&mut out, &header, &duty, &cols);
        assert_eq!(out.len(), command_len(3, 9));
        let (mut d2, mut c2) = ([0i16; 3], [false; 9]);
        assert_eq!(read_command(&out, &mut d2, &mut c2), Ok(header));
        assert_eq!((d2, c2), (duty, cols));
        assert!((duty_from_wire(d2[0]) - 0.5).abs() < 1e-4 && duty_from_wire(d2[2]) == 0.0);
        let counts = [16u16, 4095, 0, 200];
        let sh = SensorHeader {
            status: status::ARMED,
            last_command: 42,
            line_count: 900,
        };
        let mut out = Vec::new();
        write_sensor(&mut out, &sh, &counts);
        let mut c3 = [0u16; 4];
        assert_eq!(read_sensor(&out, &mut c3), Ok(sh));
        assert_eq!(c3, counts);
        assert!(
            read_sensor(&out, &mut [0u16; 5]).is_err(),
            "another array size is refused"
        );
    }
}
