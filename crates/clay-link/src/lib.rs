//! Digital Clay's host–device protocol (version [`PROTOCOL_VERSION`]); `docs/protocol.md` is its
//! specification.
//!
//! * [`frame`] — the framing: every frame is `version, kind, sequence number, sender's time,
//!   payload, CRC-32C`, COBS-encoded and ended by a zero byte, so a receiver resynchronises at
//!   the next zero after any garbage; the CRC-32C (Castagnoli) detects every burst up to 32 bits
//!   and keeps a Hamming distance of 4 up to several kilobytes — a 100×100 sensor frame is
//!   20 kB, where CRC-16 would be weak.
//! * [`messages`] — the payloads: hello, capabilities, arm, disarm, command, sensor,
//!   configuration, heartbeat, fault and clear-fault, with fixed little-endian layouts.
//! * [`budget`] — bytes per tick up and down for an array size, against the links a lab has.
//!
//! Nothing here allocates after construction or panics on any input: the same code can run in
//! a firmware.

pub mod budget;
pub mod frame;
pub mod messages;

/// The protocol version this crate speaks. A device that answers another version is refused.
pub const PROTOCOL_VERSION: u8 = 1;

/// Why a frame or a payload was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ProtocolError {
    /// The COBS encoding is broken.
    #[error("the frame's COBS encoding is broken")]
    Cobs,
    /// Shorter than a header and its CRC.
    #[error("the frame is {0} bytes, shorter than a header and a CRC")]
    Short(usize),
    /// Longer than the receiver's buffer.
    #[error("the frame is longer than the receiver's {0}-byte buffer")]
    TooLong(usize),
    /// The CRC does not match.
    #[error("the frame's CRC does not match")]
    Crc,
    /// Another protocol version.
    #[error("the frame is protocol version {0}; this host speaks version {PROTOCOL_VERSION}")]
    Version(u8),
    /// A kind this version does not know.
    #[error("unknown frame kind {0}")]
    Kind(u8),
    /// The payload's length does not fit its kind (and the array size).
    #[error("a {kind} payload of {len} bytes does not fit its layout ({expected} bytes expected)")]
    Length {
        /// The frame kind's name.
        kind: &'static str,
        /// Its length.
        len: usize,
        /// The length its layout needs.
        expected: usize,
    },
}
