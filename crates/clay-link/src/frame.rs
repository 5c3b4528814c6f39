//! Framing: a header, the payload and a CRC-32C, COBS-encoded, ended by a zero byte.
//!
//! ```text
//! byte 0      protocol version
//! byte 1      kind (see `Kind`)
//! bytes 2..6  sequence number, u32 LE (each sender counts its own frames)
//! bytes 6..14 the sender's clock, µs, u64 LE (the device's own timestamp on device frames)
//! bytes 14..  payload
//! last 4      CRC-32C (Castagnoli) of everything before it, u32 LE
//! ```

use crate::{ProtocolError, PROTOCOL_VERSION};
use crc::{Crc, CRC_32_ISCSI};

/// CRC-32C, the Castagnoli polynomial (iSCSI, ext4, SCTP).
pub const CRC32C: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);
/// Header bytes before the payload.
pub const HEADER_LEN: usize = 14;
/// CRC bytes after the payload.
pub const CRC_LEN: usize = 4;

/// The kinds of frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    /// Host → device: who is there?
    Hello = 1,
    /// Device → host: what the device is.
    Capabilities = 2,
    /// Host → device: start applying commands, with a watchdog.
    Arm = 3,
    /// Host → device: stop applying commands; safe state.
    Disarm = 4,
    /// Host → device: valve commands for the next ticks.
    Command = 5,
    /// Device → host: every sensor, every tick.
    Sensor = 6,
    /// Host → device: a setting.
    Configuration = 7,
    /// Either way: alive, nothing to say.
    Heartbeat = 8,
    /// Device → host: a fault it detected.
    Fault = 9,
    /// Host → device: clear a latched fault.
    ClearFault = 10,
}

impl Kind {
    /// The kind of byte `b`.
    pub fn from_byte(b: u8) -> Result<Self, ProtocolError> {
        Ok(match b {
            1 => Kind::Hello,
            2 => Kind::Capabilities,
            3 => Kind::Arm,
            4 => Kind::Disarm,
            5 => Kind::Command,
            6 => Kind::Sensor,
            7 => Kind::Configuration,
            8 => Kind::Heartbeat,
            9 => Kind::Fault,
            10 => Kind::ClearFault,
            other => return Err(ProtocolError::Kind(other)),
        })
    }

    /// Name, for errors.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Hello => "hello",
            Kind::Capabilities => "capabilities",
            Kind::Arm => "arm",
            Kind::Disarm => "disarm",
            Kind::Command => "command",
            Kind::Sensor => "sensor",
            Kind::Configuration => "configuration",
            Kind::Heartbeat => "heartbeat",
            Kind::Fault => "fault",
            Kind::ClearFault => "clear-fault",
        }
    }
}

/// A decoded frame, borrowing its payload from the decoder's buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame<'a> {
    /// Its kind.
    pub kind: Kind,
    /// The sender's sequence number.
    pub seq: u32,
    /// The sender's clock, µs.
    pub time_us: u64,
    /// The payload.
    pub payload: &'a [u8],
}

/// Bytes on the wire for a payload of `payload_len` bytes: a leading zero (it ends whatever
/// garbage came before, so the frame is not glued to it), the COBS encoding (one byte more per
/// 254 and one), and the closing zero.
pub const fn wire_len(payload_len: usize) -> usize {
    let raw = HEADER_LEN + payload_len + CRC_LEN;
    cobs::max_encoding_length(raw) + 2
}

/// Builds frames in preallocated buffers: after [`FrameWriter::new`], writing never allocates.
#[derive(Debug, Clone)]
pub struct FrameWriter {
    raw: Vec<u8>,
    wire: Vec<u8>,
    max_payload: usize,
}

impl FrameWriter {
    /// A writer for payloads up to `max_payload` bytes.
    pub fn new(max_payload: usize) -> Self {
        Self {
            raw: Vec::with_capacity(HEADER_LEN + max_payload + CRC_LEN),
            wire: vec![0; wire_len(max_payload)],
            max_payload,
        }
    }

    /// Start a frame: returns the buffer to append the payload to (at most the writer's
    /// `max_payload` bytes; more is cut off at [`FrameWriter::finish`]).
    pub fn begin(&mut self, kind: Kind, seq: u32, time_us: u64) -> &mut Vec<u8> {
        self.raw.clear();
        self.raw.push(PROTOCOL_VERSION);
        self.raw.push(kind as u8);
        self.raw.extend_from_slice(&seq.to_le_bytes());
        self.raw.extend_from_slice(&time_us.to_le_bytes());
        &mut self.raw
    }

    /// Seal the frame begun: CRC, COBS, delimiters. Returns the bytes to send.
    pub fn finish(&mut self) -> &[u8] {
        self.raw.truncate(HEADER_LEN + self.max_payload);
        let crc = CRC32C.checksum(&self.raw);
        self.raw.extend_from_slice(&crc.to_le_bytes());
        self.wire[0] = 0;
        let n = cobs::encode(&self.raw, &mut self.wire[1..]);
        self.wire[n + 1] = 0;
        &self.wire[..n + 2]
    }
}

/// What a decoder has seen, for the link's health.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Frames decoded and accepted.
    pub frames: u64,
    /// Frames refused for their CRC.
    pub crc_errors: u64,
    /// Frames refused for anything else (COBS, length, version, kind).
    pub malformed: u64,
    /// Frames longer than the buffer (dropped up to the next delimiter).
    pub overflows: u64,
}

/// Splits a byte stream into frames at its zero delimiters and checks each. Never panics, never
/// allocates after construction; garbage costs at most the frame it is in.
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: Vec<u8>,
    capacity: usize,
    overflowed: bool,
    /// What it has seen.
    pub stats: DecoderStats,
}

impl Decoder {
    /// A decoder for payloads up to `max_payload` bytes.
    pub fn new(max_payload: usize) -> Self {
        let capacity = wire_len(max_payload);
        Self {
            buf: Vec::with_capacity(capacity),
            capacity,
            overflowed: false,
            stats: DecoderStats::default(),
        }
    }

    /// Feed `bytes`; `on_frame` gets every frame completed in them, good or refused. Refusals
    /// are counted in [`Decoder::stats`].
    pub fn push(&mut self, bytes: &[u8], mut on_frame: impl FnMut(Result<Frame<'_>, ProtocolError>)) {
        for &b in bytes {
            if b != 0 {
                if self.buf.len() < self.capacity {
                    self.buf.push(b);
                } else {
                    self.overflowed = true;
                }
                continue;
            }
            if self.overflowed {
                self.stats.overflows += 1;
                on_frame(Err(ProtocolError::TooLong(self.capacity)));
            } else if !self.buf.is_empty() {
                let result = check(&mut self.buf);
                match &result {
                    Ok(_) => self.stats.frames += 1,
                    Err(ProtocolError::Crc) => self.stats.crc_errors += 1,
                    Err(_) => self.stats.malformed += 1,
                }
                on_frame(result.map(|(kind, seq, time_us, range)| Frame {
                    kind,
                    seq,
                    time_us,
                    payload: &self.buf[range],
                }));
            }
            self.buf.clear();
            self.overflowed = false;
        }
    }
}

/// Decode (in place) and check one COBS packet; the payload's range in `buf` on success.
fn check(buf: &mut [u8]) -> Result<(Kind, u32, u64, std::ops::Range<usize>), ProtocolError> {
    let n = cobs::decode_in_place(buf).map_err(|_| ProtocolError::Cobs)?;
    if n < HEADER_LEN + CRC_LEN {
        return Err(ProtocolError::Short(n));
    }
    let body = n - CRC_LEN;
    let crc = u32::from_le_bytes([buf[body], buf[body + 1], buf[body + 2], buf[body + 3]]);
    if CRC32C.checksum(&buf[..body]) != crc {
        return Err(ProtocolError::Crc);
    }
    if buf[0] != PROTOCOL_VERSION {
        return Err(ProtocolError::Version(buf[0]));
    }
    let kind = Kind::from_byte(buf[1])?;
    let seq = u32::from_le_bytes([buf[2], buf[3], buf[4], buf[5]]);
    let mut t = [0u8; 8];
    t.copy_from_slice(&buf[6..14]);
    Ok((kind, seq, u64::from_le_bytes(t), HEADER_LEN..body))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn frame(kind: Kind, seq: u32, payload: &[u8]) -> Vec<u8> {
        let mut w = FrameWriter::new(payload.len());
        w.begin(kind, seq, 123_456).extend_from_slice(payload);
        w.finish().to_vec()
    }

    fn decode_all(d: &mut Decoder, bytes: &[u8]) -> Vec<(Kind, u32, Vec<u8>)> {
        let mut out = Vec::new();
        d.push(bytes, |f| {
            if let Ok(f) = f {
                out.push((f.kind, f.seq, f.payload.to_vec()));
            }
        });
        out
    }

    #[test]
    fn a_frame_round_trips_and_garbage_before_it_costs_nothing_more() {
        let payload = [0u8, 1, 2, 0, 255, 0];
        let wire = frame(Kind::Sensor, 7, &payload);
        assert_eq!(wire.len(), wire_len(payload.len()));
        assert_eq!(wire.iter().filter(|&&b| b == 0).count(), 2, "two zeros: the delimiters");
        let mut d = Decoder::new(64);
        let mut stream = vec![9, 9, 9, 0, 3, 4];
        stream.extend_from_slice(&wire);
        let got = decode_all(&mut d, &stream);
        assert_eq!(got, vec![(Kind::Sensor, 7, payload.to_vec())]);
        assert_eq!(d.stats.frames, 1);
        assert!(d.stats.malformed + d.stats.crc_errors >= 1);
    }

    #[test]
    fn a_flipped_bit_is_caught_and_the_next_frame_still_decodes() {
        let wire = frame(Kind::Command, 1, &[10, 20, 30, 40]);
        let mut d = Decoder::new(64);
        for byte in 1..wire.len() - 1 {
            for bit in 0..8 {
                let mut bad = wire.clone();
                bad[byte] ^= 1 << bit;
                if bad[byte] == 0 || byte == 0 {
                    continue; // a new delimiter: two short frames, both refused
                }
                let mut stream = bad;
                stream.extend_from_slice(&wire);
                let got = decode_all(&mut d, &stream);
                assert_eq!(got.len(), 1, "byte {byte} bit {bit}");
                assert_eq!(got[0].1, 1);
            }
        }
        assert!(d.stats.crc_errors + d.stats.malformed > 0);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(5000))]

        #[test]
        fn arbitrary_bytes_never_panic_and_never_pass_as_a_frame_unless_they_are_one(
            bytes in proptest::collection::vec(any::<u8>(), 0..600)
        ) {
            let mut d = Decoder::new(256);
            let mut accepted = 0;
            d.push(&bytes, |f| if f.is_ok() { accepted += 1 });
            // A random packet passes only with a matching CRC and version: 1 in 2^32·256.
            prop_assert_eq!(accepted, 0);
        }

        #[test]
        fn frames_survive_any_garbage_between_them(
            payloads in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..200), 1..6),
            garbage in proptest::collection::vec(any::<u8>(), 0..100),
        ) {
            let mut d = Decoder::new(256);
            let mut stream = Vec::new();
            for (i, p) in payloads.iter().enumerate() {
                stream.extend_from_slice(&garbage);
                stream.push(0);
                stream.extend_from_slice(&frame(Kind::Sensor, i as u32, p));
            }
            let got = decode_all(&mut d, &stream);
            prop_assert_eq!(got.len(), payloads.len());
            for (i, (_, seq, p)) in got.iter().enumerate() {
                prop_assert_eq!(*seq, i as u32);
                prop_assert_eq!(p, &payloads[i]);
            }
        }
    }
}
