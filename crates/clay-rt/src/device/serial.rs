//! The hardware backend: a Digital Clay device on a serial port (USB CDC or UART), spoken to in
//! the `clay-link` protocol (`docs/protocol.md`).
//!
//! **Pacing.** The device runs its own 1 kHz tick and streams a sensor frame each tick; a USB
//! round trip (1–2 ms) is longer than a tick, so the host cannot ask for each sample. Instead
//! the host loop paces itself on the device's frames ([`Device::paces_itself`]): `read` waits
//! for the next sensor frame (bounded by a timeout, never on Python or a lock) and takes the
//! newest if several arrived; `write` sends the command computed from it, which the device
//! applies on its next tick. A command is therefore one to two device ticks old when applied;
//! the device's watchdog bounds how stale it may get.
//!
//! **Link health** ([`LinkHealth`], shared with the telemetry): frames received, frames lost
//! (gaps in the device's sequence numbers), CRC and other refused frames, the round-trip
//! latency (a command's send time to the first sensor frame that says it was applied),
//! reconnects, the device's status bits, and a log of the faults it reported.
//!
//! **Reconnect.** A read or write that fails closes the port; each later read tries to reopen
//! it (at most every 200 ms) and redo the handshake, failing with [`DeviceError::Link`] until
//! it succeeds; the runtime's fault policy sends the safe state meanwhile.

use super::counts::Calibration;
use super::{Device, DeviceError};
use clay_core::params::DeviceFile;
use clay_core::{Commands, Sensors};
use clay_link::frame::{Decoder, FrameWriter, Kind};
use clay_link::messages::{self, command_flags, fault, status, Arm, Capabilities, CommandHeader, Fault, Hello};
use clay_link::PROTOCOL_VERSION;
use crossbeam_queue::ArrayQueue;
use std::io::{Read, Write};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long the handshake waits for the capabilities.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_millis(1000);
/// How long a read waits for a sensor frame before it fails.
pub const READ_TIMEOUT: Duration = Duration::from_millis(50);
/// A gap between two reads longer than this (the device's default watchdog) is the host away,
/// not the link: the frames the port's buffer dropped meanwhile are not counted lost.
pub const HOST_AWAY: Duration = Duration::from_millis(20);
/// How long after such a gap the reads may take to reach the end of the backlog.
const BACKLOG_READ: Duration = Duration::from_millis(200);
/// The watchdog the host asks for, ms.
pub const WATCHDOG_MS: u16 = 20;
/// Reconnect attempts at most this often.
const RECONNECT_EVERY: Duration = Duration::from_millis(200);
/// Faults kept in the log.
const FAULT_LOG: usize = 64;
/// Commands whose send times are kept for the latency.
const SENT_RING: usize = 1024;

/// One fault the device reported (or the host detected on the link).
#[derive(Debug, Clone, PartialEq)]
pub struct FaultRecord {
    /// Host time since the device was opened, s.
    pub time_s: f64,
    /// What it was.
    pub what: &'static str,
    /// The pin concerned, if one.
    pub pin: Option<usize>,
}

/// The link's health, readable from any thread while the loop runs.
#[derive(Debug)]
pub struct LinkHealth {
    /// Sensor frames received.
    pub frames: AtomicU64,
    /// Sensor frames the device sent that never arrived (sequence gaps).
    pub lost: AtomicU64,
    /// Frames refused for their CRC.
    pub crc_errors: AtomicU64,
    /// Frames refused for anything else.
    pub malformed: AtomicU64,
    /// Last round-trip latency, µs.
    pub latency_us: AtomicU64,
    /// Largest round-trip latency seen, µs.
    pub latency_max_us: AtomicU64,
    /// Reads that timed out.
    pub timeouts: AtomicU64,
    /// Successful reconnects.
    pub reconnects: AtomicU64,
    /// Height readings at a rail, replaced by the pin's last good one.
    pub sensor_rejects: AtomicU64,
    /// The device's last status bits ([`clay_link::messages::status`]).
    pub status: AtomicU64,
    /// Set by any thread to have the next command clear the device's latched fault.
    pub clear_requested: std::sync::atomic::AtomicBool,
    /// The faults reported since a reader last drained them (the oldest are dropped past
    /// 64): lock-free, so the loop never waits on a reader.
    pub faults: ArrayQueue<FaultRecord>,
}

impl Default for LinkHealth {
    fn default() -> Self {
        Self {
            frames: AtomicU64::new(0),
            lost: AtomicU64::new(0),
            crc_errors: AtomicU64::new(0),
            malformed: AtomicU64::new(0),
            latency_us: AtomicU64::new(0),
            latency_max_us: AtomicU64::new(0),
            timeouts: AtomicU64::new(0),
            reconnects: AtomicU64::new(0),
            sensor_rejects: AtomicU64::new(0),
            status: AtomicU64::new(0),
            clear_requested: std::sync::atomic::AtomicBool::new(false),
            faults: ArrayQueue::new(FAULT_LOG),
        }
    }
}

impl LinkHealth {
    fn log(&self, time_s: f64, what: &'static str, pin: Option<usize>) {
        let _ = self.faults.force_push(FaultRecord { time_s, what, pin });
    }
}

/// A Digital Clay device on a serial port.
pub struct SerialDevice {
    path: String,
    baud: u32,
    rows: usize,
    cols: usize,
    cal: Calibration,
    port: Option<Box<dyn serialport::SerialPort>>,
    decoder: Decoder,
    writer: FrameWriter,
    rx: Vec<u8>,
    counts: Vec<u16>,
    /// Each pin's last height read off its rails, m.
    last_good: Vec<f64>,
    /// Per pin, whether a railed reading has been logged (once per pin).
    railed: Vec<bool>,
    /// Per pin: ticks it has been driven (its row valve open past half duty, its column open)
    /// with its count unchanged, and whether that was logged as a stuck sensor.
    driven_still: Vec<u32>,
    stuck_logged: Vec<bool>,
    /// The duty each pin got from the last command, and its count before this sample.
    pin_duty: Vec<f64>,
    previous_counts: Vec<u16>,
    duty: Vec<i16>,
    seq: u32,
    last_device_seq: Option<u32>,
    sent_at: Vec<Option<Instant>>,
    /// When the host last read the port (or finished the handshake), and until when the gap
    /// a backlog leaves is taken as the host's absence (see [`HOST_AWAY`]).
    last_read_at: Option<Instant>,
    absorb_gap_until: Option<Instant>,
    opened: Instant,
    last_attempt: Option<Instant>,
    capabilities: Option<Capabilities>,
    health: Arc<LinkHealth>,
    started: bool,
    pending_clear: bool,
}

impl SerialDevice {
    /// A device on `path` at `baud` (USB CDC ignores it) described by `file`, expected to be
    /// `rows × cols`. Nothing is opened until [`Device::start`].
    pub fn new(file: &DeviceFile, path: &str, rows: usize, cols: usize, baud: u32) -> Self {
        let max_payload = messages::sensor_len(rows * cols)
            .max(messages::command_len(rows, cols))
            .max(64);
        Self {
            path: path.to_string(),
            baud,
            rows,
            cols,
            cal: Calibration::for_device(file),
            port: None,
            decoder: Decoder::new(max_payload),
            writer: FrameWriter::new(max_payload),
            rx: vec![0; 1 << 16],
            counts: vec![0; rows * cols],
            last_good: vec![0.0; rows * cols],
            railed: vec![false; rows * cols],
            driven_still: vec![0; rows * cols],
            stuck_logged: vec![false; rows * cols],
            pin_duty: vec![0.0; rows * cols],
            previous_counts: vec![0; rows * cols],
            duty: vec![0; rows],
            seq: 0,
            last_device_seq: None,
            sent_at: vec![None; SENT_RING],
            last_read_at: None,
            absorb_gap_until: None,
            opened: Instant::now(),
            last_attempt: None,
            capabilities: None,
            health: Arc::new(LinkHealth::default()),
            started: false,
            pending_clear: false,
        }
    }

    /// The link's health (shared: read it from any thread).
    pub fn health(&self) -> Arc<LinkHealth> {
        self.health.clone()
    }

    /// What the device said it is.
    pub fn capabilities(&self) -> Option<Capabilities> {
        self.capabilities
    }

    /// Ask the device to clear a latched fault with the next command.
    pub fn clear_fault(&mut self) {
        self.pending_clear = true;
    }

    fn since_open(&self) -> f64 {
        self.opened.elapsed().as_secs_f64()
    }

    fn send(&mut self, kind: Kind, payload: impl FnOnce(&mut Vec<u8>)) -> Result<(), DeviceError> {
        self.seq = self.seq.wrapping_add(1);
        let time_us = self.opened.elapsed().as_micros() as u64;
        payload(self.writer.begin(kind, self.seq, time_us));
        let bytes = self.writer.finish();
        let port = self.port.as_mut().ok_or(DeviceError::NotStarted)?;
        match port.write_all(bytes) {
            Ok(()) => Ok(()),
            Err(e) => {
                self.port = None;
                Err(DeviceError::Link(format!("writing to {}: {e}", self.path)))
            }
        }
    }

    /// Open the port and run the handshake: hello → capabilities (checked) → arm.
    fn connect(&mut self) -> Result<(), DeviceError> {
        self.last_attempt = Some(Instant::now());
        let port = serialport::new(&self.path, self.baud)
            .timeout(Duration::from_millis(2))
            .open()
            .map_err(|e| match e.kind() {
                serialport::ErrorKind::NoDevice => DeviceError::Link(format!("no such port: {}", self.path)),
                serialport::ErrorKind::Io(std::io::ErrorKind::NotFound) => {
                    DeviceError::Link(format!("no such port: {}", self.path))
                }
                _ => DeviceError::Link(format!("cannot open {}: {e}", self.path)),
            })?;
        let _ = port.clear(serialport::ClearBuffer::All);
        self.port = Some(port);
        self.decoder = Decoder::new(messages::sensor_len(self.rows * self.cols).max(64));
        let hello = Hello {
            version: PROTOCOL_VERSION,
            schema: messages::schema_hash(),
        };
        self.send(Kind::Hello, |p| hello.write(p))?;
        let deadline = Instant::now() + HANDSHAKE_TIMEOUT;
        let caps = loop {
            if Instant::now() > deadline {
                self.port = None;
                return Err(DeviceError::Protocol(format!(
                    "{} is not a Digital Clay device: no capabilities within {} ms of a hello",
                    self.path,
                    HANDSHAKE_TIMEOUT.as_millis()
                )));
            }
            let mut caps = None;
            let mut refused = None;
            self.pump(|kind, _, payload| {
                if kind == Kind::Capabilities {
                    match Capabilities::read(payload) {
                        Ok(c) => caps = Some(c),
                        Err(e) => refused = Some(e),
                    }
                }
            })?;
            if let Some(e) = refused {
                return Err(DeviceError::Protocol(format!("its capabilities: {e}")));
            }
            if let Some(c) = caps {
                break c;
            }
        };
        self.check(&caps)?;
        self.capabilities = Some(caps);
        let arm = Arm {
            watchdog_ms: WATCHDOG_MS,
        };
        self.send(Kind::Arm, |p| arm.write(p))?;
        self.last_device_seq = None;
        // Frames pile up from now on: the first read after a long wait drains them uncounted.
        self.last_read_at = Some(Instant::now());
        Ok(())
    }

    fn check(&mut self, caps: &Capabilities) -> Result<(), DeviceError> {
        let refuse = |why: String| Err(DeviceError::Protocol(why));
        if caps.version != PROTOCOL_VERSION {
            self.port = None;
            return refuse(format!(
                "the device speaks protocol version {}, this host version {PROTOCOL_VERSION}",
                caps.version
            ));
        }
        if caps.schema != messages::schema_hash() {
            self.port = None;
            return refuse(format!(
                "the device's frame schema {:08x} differs from this host's {:08x} (same version, other layouts: update the firmware or the host)",
                caps.schema,
                messages::schema_hash()
            ));
        }
        if (caps.rows as usize, caps.cols as usize) != (self.rows, self.cols) {
            self.port = None;
            return refuse(format!(
                "the device is {}x{}, the device file asks for {}x{}",
                caps.rows, caps.cols, self.rows, self.cols
            ));
        }
        Ok(())
    }

    /// Read what has arrived and hand every good frame to `on_frame`; refused frames are
    /// counted. An I/O error closes the port.
    fn pump(&mut self, mut on_frame: impl FnMut(Kind, u32, &[u8])) -> Result<usize, DeviceError> {
        let port = self.port.as_mut().ok_or(DeviceError::NotStarted)?;
        let n = match port.read(&mut self.rx) {
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut || e.kind() == std::io::ErrorKind::WouldBlock => 0,
            Err(e) => {
                self.port = None;
                return Err(DeviceError::Link(format!("reading {}: {e}", self.path)));
            }
        };
        let before = self.decoder.stats;
        self.decoder.push(&self.rx[..n], |f| {
            if let Ok(f) = f {
                on_frame(f.kind, f.seq, f.payload);
            }
        });
        let after = self.decoder.stats;
        self.health
            .crc_errors
            .fetch_add(after.crc_errors - before.crc_errors, Ordering::Relaxed);
        self.health.malformed.fetch_add(
            after.malformed + after.overflows - before.malformed - before.overflows,
            Ordering::Relaxed,
        );
        Ok(n)
    }

    fn reconnect(&mut self) -> Result<(), DeviceError> {
        if self.last_attempt.is_some_and(|t| t.elapsed() < RECONNECT_EVERY) {
            std::thread::sleep(Duration::from_millis(1));
            return Err(DeviceError::Link(format!(
                "{} is disconnected; reconnecting",
                self.path
            )));
        }
        self.connect()?;
        self.health.reconnects.fetch_add(1, Ordering::Relaxed);
        let t = self.since_open();
        self.health.log(t, "link restored", None);
        Ok(())
    }
}

impl Device for SerialDevice {
    fn rows(&self) -> usize {
        self.rows
    }

    fn cols(&self) -> usize {
        self.cols
    }

    fn start(&mut self) -> Result<(), DeviceError> {
        if self.started && self.port.is_some() {
            return Ok(());
        }
        self.connect()?;
        self.started = true;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), DeviceError> {
        if self.port.is_some() {
            let safe = Commands::safe(self.rows, self.cols);
            let _ = self.write(&safe);
            let _ = self.send(Kind::Disarm, |_| {});
        }
        self.port = None;
        self.started = false;
        Ok(())
    }

    fn read(&mut self, out: &mut Sensors) -> Result<(), DeviceError> {
        if !self.started {
            return Err(DeviceError::NotStarted);
        }
        if self.port.is_none() {
            self.reconnect()?;
        }
        let deadline = Instant::now() + READ_TIMEOUT;
        let pins = self.rows * self.cols;
        // A host away longer than the device's watchdog (between calls in virtual time, or
        // between the handshake and the first tick) let the port's buffer overflow: the device
        // dropped what did not fit, and the one gap that leaves between the backlog and the
        // frames after it is the host's absence (a watchdog trip, logged), not the link's loss.
        if self.last_read_at.is_some_and(|t| t.elapsed() > HOST_AWAY) {
            self.absorb_gap_until = Some(Instant::now() + BACKLOG_READ);
        }
        self.last_read_at = Some(Instant::now());
        loop {
            let mut got: Option<messages::SensorHeader> = None;
            let mut faults: [Option<Fault>; 4] = [None; 4];
            let mut counts = std::mem::take(&mut self.counts);
            let mut bad_sensor = false;
            // Every frame the device sends takes the next number of its sequence: a gap is a
            // frame lost (counted for every frame that arrived, not only the newest taken).
            let (mut last_seq, mut lost, mut received) = (self.last_device_seq, 0u64, 0u64);
            let mut absorb = self.absorb_gap_until.is_some_and(|t| Instant::now() < t);
            let mut absorbed = false;
            let mut note = |seq: u32| {
                if let Some(last) = last_seq {
                    let gap = (seq.wrapping_sub(last).saturating_sub(1) as u64).min(1 << 20);
                    if gap > 0 && absorb {
                        absorb = false;
                        absorbed = true;
                    } else {
                        lost += gap;
                    }
                }
                last_seq = Some(seq);
            };
            let pumped = self.pump(|kind, seq, payload| match kind {
                Kind::Sensor => {
                    note(seq);
                    let Some(slots) = counts.get_mut(..pins) else {
                        bad_sensor = true;
                        return;
                    };
                    match messages::read_sensor(payload, slots) {
                        Ok(h) => {
                            received += 1;
                            got = Some(h);
                        }
                        Err(_) => bad_sensor = true,
                    }
                }
                Kind::Fault => {
                    note(seq);
                    if let Ok(f) = Fault::read(payload) {
                        if let Some(slot) = faults.iter_mut().find(|s| s.is_none()) {
                            *slot = Some(f);
                        }
                    }
                }
                _ => note(seq),
            });
            // The buffer goes back before any error is passed on: a later read needs it whole.
            self.counts = counts;
            if absorbed {
                self.absorb_gap_until = None;
            }
            pumped?;
            self.last_device_seq = last_seq;
            self.health.lost.fetch_add(lost, Ordering::Relaxed);
            self.health.frames.fetch_add(received, Ordering::Relaxed);
            if bad_sensor {
                self.health.malformed.fetch_add(1, Ordering::Relaxed);
            }
            for f in faults.into_iter().flatten() {
                let pin = (f.pin != u16::MAX).then_some(f.pin as usize);
                let t = self.since_open();
                self.health.log(t, fault::name(f.code), pin);
            }
            if let Some(header) = got {
                self.health.status.store(header.status as u64, Ordering::Relaxed);
                if let Some(sent) = self.sent_at[header.last_command as usize % SENT_RING].take() {
                    let us = sent.elapsed().as_micros() as u64;
                    self.health.latency_us.store(us, Ordering::Relaxed);
                    self.health.latency_max_us.fetch_max(us, Ordering::Relaxed);
                }
                // A count at a rail is no height (a broken wire, a shorted sensor): the pin keeps
                // its last good reading, and the first such sample is logged.
                let rail = self.cal.full_scale();
                for (i, ((h, good), &c)) in out
                    .heights_m
                    .iter_mut()
                    .zip(&mut self.last_good)
                    .zip(&self.counts)
                    .enumerate()
                {
                    if c == 0 || c == rail {
                        if !self.railed[i] {
                            self.railed[i] = true;
                            let t = self.opened.elapsed().as_secs_f64();
                            self.health
                                .log(t, "a height reading at its rail: the last good one is used", Some(i));
                        }
                        self.health.sensor_rejects.fetch_add(1, Ordering::Relaxed);
                        *h = *good;
                    } else {
                        *h = self.cal.height_m(c);
                        *good = *h;
                    }
                }
                self.watch_for_stuck_sensors();
                out.line_pressure_pa = self.cal.line_pa(header.line_count);
                out.time_s = self.since_open();
                return Ok(());
            }
            if Instant::now() > deadline {
                self.health.timeouts.fetch_add(1, Ordering::Relaxed);
                return Err(DeviceError::Timeout(READ_TIMEOUT.as_secs_f64()));
            }
        }
    }

    fn write(&mut self, commands: &Commands) -> Result<(), DeviceError> {
        if self.port.is_none() {
            return Err(DeviceError::Link(format!("{} is disconnected", self.path)));
        }
        for (w, &d) in self.duty.iter_mut().zip(&commands.row_duty) {
            *w = messages::duty_to_wire(d);
        }
        let mut flags = 0;
        if commands.supply_source_open {
            flags |= command_flags::SOURCE_OPEN;
        }
        if commands.supply_vent_open {
            flags |= command_flags::VENT_OPEN;
        }
        let header = CommandHeader {
            flags,
            inlet: messages::fraction_to_wire(commands.supply_inlet_duty),
            outlet: messages::fraction_to_wire(commands.supply_outlet_duty),
        };
        for (i, d) in self.pin_duty.iter_mut().enumerate() {
            let open = commands.column_open.get(i % self.cols).copied().unwrap_or(false);
            *d = if open {
                commands.row_duty.get(i / self.cols).copied().unwrap_or(0.0)
            } else {
                0.0
            };
        }
        let asked = self.health.clear_requested.swap(false, Ordering::Relaxed);
        if std::mem::take(&mut self.pending_clear) || asked {
            self.send(Kind::ClearFault, |_| {})?;
        }
        let duty = std::mem::take(&mut self.duty);
        let result = self.send(Kind::Command, |p| {
            messages::write_command(p, &header, &duty, &commands.column_open)
        });
        self.duty = duty;
        self.sent_at[self.seq as usize % SENT_RING] = Some(Instant::now());
        result
    }

    /// Hardware: time passes by itself.
    fn advance(&mut self, _period_s: f64) {}

    fn paces_itself(&self) -> bool {
        true
    }
}

/// A pin driven this hard whose count does not change…
const STUCK_DUTY: f64 = 0.5;
/// …for this many samples in a row (at least 15 mm of travel at that duty) has a stuck sensor.
const STUCK_SAMPLES: u32 = 100;

impl SerialDevice {
    /// Log a height sensor as stuck when its pin is driven hard for [`STUCK_SAMPLES`] samples
    /// without its count moving (a pin driven that hard moves a count every few ms, unless it
    /// sits on an end stop, where a full-scale or zero count is expected).
    fn watch_for_stuck_sensors(&mut self) {
        let rail = self.cal.full_scale();
        for i in 0..self.counts.len() {
            let c = self.counts[i];
            let at_stop = c <= self.cal.height_count(0.0) || c == rail;
            let driven = self.pin_duty[i].abs() > STUCK_DUTY && !at_stop;
            self.driven_still[i] = if driven && c == self.previous_counts[i] {
                self.driven_still[i].saturating_add(1)
            } else {
                0
            };
            if self.driven_still[i] >= STUCK_SAMPLES && !self.stuck_logged[i] {
                self.stuck_logged[i] = true;
                let t = self.opened.elapsed().as_secs_f64();
                self.health.log(
                    t,
                    "a height sensor is stuck: its pin was driven and its count did not move",
                    Some(i),
                );
            }
            self.previous_counts[i] = c;
        }
    }

    /// Whether the device reports a latched fault now.
    pub fn fault_latched(&self) -> bool {
        self.health.status.load(Ordering::Relaxed) as u16 & status::FAULT_LATCHED != 0
    }
}
