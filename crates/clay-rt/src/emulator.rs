//! The device side of the protocol, with the twin as its hardware: what a Digital Clay
//! firmware does, run on the host so that the whole hardware path is tested without hardware.
//!
//! Its own 1 kHz tick: read what arrived, answer a hello with the capabilities, take the
//! newest valid command, step the twin, sample every sensor as ADC counts and stream a sensor
//! frame. Firmware behaviour:
//!
//! * **watchdog** — armed, a tick with no valid command for `watchdog_ms` (20 ms by default)
//!   seals every column, closes every valve, puts the line on its regulator, latches the
//!   fault and reports it; only a clear-fault from the host (then a fresh command) releases it;
//! * **emergency stop** — a command with the e-stop flag does the same at once;
//! * **sensor faults** — a height count at a rail is reported once per episode (status bit).
//!
//! Faults to inject ([`Injection`]): drop or corrupt outgoing frames at a rate, delay them,
//! stall the stream, a stuck or railed height sensor, the pump's pressure lost.

use crate::device::counts::Calibration;
use crate::device::{Device, EnvironmentSender, SimDevice, Simulated};
use clay_core::params::DeviceFile;
use clay_core::{Commands, Sensors};
use clay_link::frame::{Decoder, FrameWriter, Kind};
use clay_link::messages::{
    self, command_flags, fault, status, Arm, Capabilities, CommandHeader, Configuration, Fault, Hello, SensorHeader,
};
use clay_link::PROTOCOL_VERSION;
use clay_twin::Twin;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Shortest and longest watchdog the emulated firmware accepts, ms.
pub const WATCHDOG_RANGE_MS: (u16, u16) = (5, 2000);
/// The watchdog when the host does not ask for one, ms.
pub const DEFAULT_WATCHDOG_MS: u16 = 20;
/// The emulated firmware's version.
pub const FIRMWARE: [u8; 3] = [1, 0, 0];

/// Faults to inject, changeable while the emulator runs.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Injection {
    /// Fraction of outgoing frames dropped.
    pub drop_rate: f64,
    /// Fraction of outgoing frames with one byte flipped.
    pub corrupt_rate: f64,
    /// Delay added to every outgoing frame, s.
    pub delay_s: f64,
    /// Send nothing for this long from when it is set, s.
    pub stall_s: f64,
    /// A height sensor that keeps its last count.
    pub stuck_pin: Option<usize>,
    /// A height sensor that reads its top rail.
    pub railed_pin: Option<usize>,
    /// The pump's pressure lost.
    pub pump_lost: bool,
    /// A row valve that never opens, whatever its duty (its row's pins do not move).
    pub dead_row_valve: Option<usize>,
    /// A column valve that never opens (its column's pins stay sealed).
    pub dead_column_valve: Option<usize>,
}

/// What the emulator has done, for tests and the command line.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EmulatorStats {
    /// Ticks run.
    pub ticks: u64,
    /// Valid commands applied.
    pub commands: u64,
    /// Frames from the host refused (CRC, COBS, length, version, kind).
    pub bad_frames: u64,
    /// Frames sent, dropped and corrupted.
    pub sent: u64,
    /// Frames dropped by the injection.
    pub dropped: u64,
    /// Frames corrupted by the injection.
    pub corrupted: u64,
    /// Whether it is armed.
    pub armed: bool,
    /// The latched fault, if any ([`clay_link::messages::fault`] code).
    pub latched: Option<u8>,
    /// Times the watchdog tripped.
    pub watchdog_trips: u64,
    /// Device time of the last watchdog trip, s.
    pub last_trip_s: Option<f64>,
    /// Device time of the last valid command, s.
    pub last_command_s: Option<f64>,
    /// Whether every column is sealed and every valve closed now.
    pub safe: bool,
}

/// A running emulator: the pseudo-terminal its host opens, and handles on it.
pub struct Emulator {
    path: String,
    stop: Arc<AtomicBool>,
    injection: Arc<Mutex<Injection>>,
    stats: Arc<Mutex<EmulatorStats>>,
    environments: EnvironmentSender,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Emulator {
    /// Start the twin of `file` (`rows × cols`, noise seed `seed`) behind a new pseudo-terminal.
    pub fn start_pty(file: &DeviceFile, rows: usize, cols: usize, seed: u64) -> Result<Self, String> {
        let twin = Twin::new(file, rows, cols, seed).map_err(|e| e.to_string())?;
        let (master, slave) = serialport::TTYPort::pair().map_err(|e| format!("cannot open a pseudo-terminal: {e}"))?;
        let path = serialport::SerialPort::name(&slave).ok_or("the pseudo-terminal has no name")?;
        let port: Box<dyn Port> = Box::new(PtyMaster { master, _slave: slave });
        Ok(Self::start(file, twin, port, path))
    }

    /// Start the twin behind any byte port (tests use in-memory pipes).
    pub fn start(file: &DeviceFile, twin: Twin, port: Box<dyn Port>, path: String) -> Self {
        let dev = SimDevice::new(twin);
        let environments = dev.environment_sender();
        let stop = Arc::new(AtomicBool::new(false));
        let injection = Arc::new(Mutex::new(Injection::default()));
        let stats = Arc::new(Mutex::new(EmulatorStats::default()));
        let mut firmware = Firmware::new(file, dev, port, injection.clone(), stats.clone());
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("clay-emulator".into())
            .spawn(move || {
                // A firmware has a core of its own; the emulated one asks for the next best.
                let _ = crate::realtime::raise_priority();
                firmware.run(&flag)
            })
            .expect("the emulator thread starts");
        Self {
            path,
            stop,
            injection,
            stats,
            environments,
            thread: Some(thread),
        }
    }

    /// The port a host opens (the pseudo-terminal's path).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Change the faults injected.
    pub fn inject(&self, injection: Injection) {
        *self.injection.lock().unwrap_or_else(|e| e.into_inner()) = injection;
    }

    /// What it has done so far.
    pub fn stats(&self) -> EmulatorStats {
        self.stats.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Environments of the twin (a finger on the emulated device).
    pub fn environments(&self) -> &EnvironmentSender {
        &self.environments
    }

    /// Stop the emulator and close its port.
    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.stop();
    }
}

/// A byte port: what the emulated firmware reads from and writes to.
pub trait Port: Send {
    /// Read what has arrived (never waits long), returning the byte count (0: nothing).
    fn read_available(&mut self, buf: &mut [u8]) -> std::io::Result<usize>;
    /// Write everything.
    fn write_all_bytes(&mut self, bytes: &[u8]) -> std::io::Result<()>;
}

/// The master side of a pseudo-terminal; the slave is kept open so that the port survives a
/// host that closes and reopens it.
struct PtyMaster {
    master: serialport::TTYPort,
    _slave: serialport::TTYPort,
}

impl Port for PtyMaster {
    fn read_available(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        use serialport::SerialPort;
        let n = self.master.bytes_to_read().map_err(std::io::Error::other)? as usize;
        if n == 0 {
            return Ok(0);
        }
        let n = n.min(buf.len());
        self.master.read(&mut buf[..n])
    }

    fn write_all_bytes(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.master.write_all(bytes)
    }
}

/// The emulated firmware's state.
struct Firmware {
    dev: SimDevice,
    port: Box<dyn Port>,
    cal: Calibration,
    rows: usize,
    cols: usize,
    decoder: Decoder,
    writer: FrameWriter,
    rx: Vec<u8>,
    sensors: Sensors,
    counts: Vec<u16>,
    last_counts: Vec<u16>,
    duty: Vec<i16>,
    columns: Vec<bool>,
    pending: Commands,
    applied: Commands,
    seq: u32,
    armed: bool,
    latched: Option<u8>,
    railed_reported: bool,
    watchdog_s: f64,
    last_valid_s: f64,
    last_command_seq: u32,
    replies: Vec<Vec<u8>>,
    outgoing: VecDeque<(Instant, Vec<u8>)>,
    injection: Arc<Mutex<Injection>>,
    stats: Arc<Mutex<EmulatorStats>>,
    stall_until: Option<Instant>,
    rng: u64,
}

impl Firmware {
    fn new(
        file: &DeviceFile,
        dev: SimDevice,
        port: Box<dyn Port>,
        injection: Arc<Mutex<Injection>>,
        stats: Arc<Mutex<EmulatorStats>>,
    ) -> Self {
        let (rows, cols) = (dev.rows(), dev.cols());
        let pins = rows * cols;
        let max_payload = messages::sensor_len(pins)
            .max(messages::command_len(rows, cols))
            .max(64);
        Self {
            dev,
            port,
            cal: Calibration::for_device(file),
            rows,
            cols,
            decoder: Decoder::new(max_payload),
            writer: FrameWriter::new(max_payload),
            rx: vec![0; 1 << 16],
            sensors: Sensors::new(pins),
            counts: vec![0; pins],
            last_counts: vec![0; pins],
            duty: vec![0; rows],
            columns: vec![false; cols],
            pending: Commands::safe(rows, cols),
            applied: Commands::safe(rows, cols),
            seq: 0,
            armed: false,
            latched: None,
            railed_reported: false,
            watchdog_s: DEFAULT_WATCHDOG_MS as f64 * 1e-3,
            last_valid_s: 0.0,
            last_command_seq: 0,
            replies: Vec::new(),
            outgoing: VecDeque::new(),
            injection,
            stats,
            stall_until: None,
            rng: 0x9e37_79b9_7f4a_7c15,
        }
    }

    fn now_s(&self) -> f64 {
        self.dev.twin().time()
    }

    fn random(&mut self) -> f64 {
        // xorshift64*: reproducible, no dependency, good enough to pick frames.
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        (self.rng.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }

    fn frame(&mut self, kind: Kind, payload: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
        self.seq = self.seq.wrapping_add(1);
        let time_us = (self.now_s() * 1e6) as u64;
        payload(self.writer.begin(kind, self.seq, time_us));
        self.writer.finish().to_vec()
    }

    fn capabilities(&self) -> Capabilities {
        Capabilities {
            version: PROTOCOL_VERSION,
            firmware: FIRMWARE,
            rows: self.rows as u16,
            cols: self.cols as u16,
            adc_bits: 12,
            row_valves: self.rows as u16,
            column_valves: self.cols as u16,
            supply_valves: messages::supply_valves::INLET
                | messages::supply_valves::OUTLET
                | messages::supply_valves::SOURCE
                | messages::supply_valves::VENT,
            loop_hz: (1.0 / self.dev.twin().tick_period()).round() as u16,
            watchdog_min_ms: WATCHDOG_RANGE_MS.0,
            watchdog_max_ms: WATCHDOG_RANGE_MS.1,
            schema: messages::schema_hash(),
        }
    }

    fn fault(&mut self, code: u8, pin: u16, detail: u32) {
        let f = Fault { code, pin, detail };
        let bytes = self.frame(Kind::Fault, |p| f.write(p));
        self.replies.push(bytes);
    }

    fn latch(&mut self, code: u8, detail: u32) {
        if self.latched.is_none() {
            self.latched = Some(code);
            self.fault(code, u16::MAX, detail);
        }
    }

    /// Take in what arrived.
    fn receive(&mut self) {
        // A port that fails to read is a port with nothing to read: the watchdog handles a
        // host that is gone.
        let n = self.port.read_available(&mut self.rx).unwrap_or_default();
        if n == 0 {
            return;
        }
        let bytes = std::mem::take(&mut self.rx);
        let mut decoder = std::mem::replace(&mut self.decoder, Decoder::new(0));
        let mut frames: Vec<(Kind, u32, Vec<u8>)> = Vec::new();
        let mut bad = 0;
        decoder.push(&bytes[..n], |f| match f {
            Ok(f) => frames.push((f.kind, f.seq, f.payload.to_vec())),
            Err(_) => bad += 1,
        });
        self.decoder = decoder;
        self.rx = bytes;
        self.stats.lock().unwrap_or_else(|e| e.into_inner()).bad_frames += bad;
        for (kind, seq, payload) in frames {
            self.handle(kind, seq, &payload);
        }
    }

    fn handle(&mut self, kind: Kind, seq: u32, payload: &[u8]) {
        let now = self.now_s();
        match kind {
            Kind::Hello => {
                if Hello::read(payload).is_ok() {
                    let caps = self.capabilities();
                    let bytes = self.frame(Kind::Capabilities, |p| caps.write(p));
                    self.replies.push(bytes);
                }
            }
            Kind::Arm => {
                if let Ok(arm) = Arm::read(payload) {
                    let ms = arm.watchdog_ms.clamp(WATCHDOG_RANGE_MS.0, WATCHDOG_RANGE_MS.1);
                    self.watchdog_s = ms as f64 * 1e-3;
                    self.armed = true;
                    self.last_valid_s = now;
                }
            }
            Kind::Disarm => self.armed = false,
            Kind::ClearFault => {
                self.latched = None;
                self.railed_reported = false;
                self.last_valid_s = now;
            }
            Kind::Configuration => {
                if let Ok(c) = Configuration::read(payload) {
                    if c.key == messages::config::WATCHDOG_MS {
                        let ms = (c.value.min(u16::MAX as u32) as u16).clamp(WATCHDOG_RANGE_MS.0, WATCHDOG_RANGE_MS.1);
                        self.watchdog_s = ms as f64 * 1e-3;
                    }
                }
            }
            Kind::Command => {
                let Ok(header) = messages::read_command(payload, &mut self.duty, &mut self.columns) else {
                    self.stats.lock().unwrap_or_else(|e| e.into_inner()).bad_frames += 1;
                    return;
                };
                if header.flags & command_flags::ESTOP != 0 {
                    self.latch(fault::ESTOP, 0);
                }
                if !self.armed || self.latched.is_some() {
                    return;
                }
                self.apply_command(&header);
                self.last_valid_s = now;
                self.last_command_seq = seq;
                let mut stats = self.stats.lock().unwrap_or_else(|e| e.into_inner());
                stats.commands += 1;
                stats.last_command_s = Some(now);
            }
            Kind::Heartbeat | Kind::Capabilities | Kind::Sensor | Kind::Fault => {}
        }
    }

    fn apply_command(&mut self, header: &CommandHeader) {
        for (out, &d) in self.pending.row_duty.iter_mut().zip(&self.duty) {
            *out = messages::duty_from_wire(d);
        }
        self.pending.column_open.copy_from_slice(&self.columns);
        self.pending.supply_inlet_duty = messages::fraction_from_wire(header.inlet);
        self.pending.supply_outlet_duty = messages::fraction_from_wire(header.outlet);
        self.pending.supply_source_open = header.flags & command_flags::SOURCE_OPEN != 0;
        self.pending.supply_vent_open = header.flags & command_flags::VENT_OPEN != 0;
    }

    /// One tick of the firmware.
    fn tick(&mut self, injection: &Injection) {
        self.receive();
        let now = self.now_s();
        if self.armed && self.latched.is_none() && now - self.last_valid_s > self.watchdog_s {
            let silent_ms = ((now - self.last_valid_s) * 1e3) as u32;
            self.latch(fault::WATCHDOG, silent_ms);
            let mut stats = self.stats.lock().unwrap_or_else(|e| e.into_inner());
            stats.watchdog_trips += 1;
            stats.last_trip_s = Some(now);
        }
        let live = self.armed && self.latched.is_none();
        if live {
            self.applied.copy_from(&self.pending);
        } else {
            self.applied.make_safe();
        }
        if let Some(duty) = injection.dead_row_valve.and_then(|r| self.applied.row_duty.get_mut(r)) {
            *duty = 0.0;
        }
        if let Some(open) = injection
            .dead_column_valve
            .and_then(|c| self.applied.column_open.get_mut(c))
        {
            *open = false;
        }
        self.dev.twin_mut().supply_mut().set_pump_lost(injection.pump_lost);
        let _ = self.dev.write(&self.applied);
        let period = self.dev.twin().tick_period();
        self.dev.advance(period);
        let _ = self.dev.read(&mut self.sensors);
        for (i, c) in self.counts.iter_mut().enumerate() {
            // A sensor stuck before it ever read keeps its first reading (not the count 0,
            // which is a rail).
            *c = if injection.stuck_pin == Some(i) && self.last_counts[i] != 0 {
                self.last_counts[i]
            } else if injection.railed_pin == Some(i) {
                self.cal.full_scale()
            } else {
                self.cal.height_count(self.sensors.heights_m[i])
            };
        }
        self.last_counts.copy_from_slice(&self.counts);
        let railed = self.counts.iter().position(|&c| c == 0 || c == self.cal.full_scale());
        if let (Some(pin), false) = (railed, self.railed_reported) {
            self.railed_reported = true;
            self.fault(fault::SENSOR_RAILED, pin as u16, self.counts[pin] as u32);
        }
        let mut bits = 0;
        for (on, bit) in [
            (self.armed, status::ARMED),
            (self.latched.is_some(), status::FAULT_LATCHED),
            (self.latched == Some(fault::WATCHDOG), status::WATCHDOG),
            (self.latched == Some(fault::ESTOP), status::ESTOP),
            (injection.pump_lost, status::PUMP_LOST),
            (railed.is_some(), status::SENSOR_FAULT),
        ] {
            if on {
                bits |= bit;
            }
        }
        let header = SensorHeader {
            status: bits,
            last_command: self.last_command_seq,
            line_count: self.cal.line_count(self.sensors.line_pressure_pa),
        };
        let counts = std::mem::take(&mut self.counts);
        let frame = self.frame(Kind::Sensor, |p| messages::write_sensor(p, &header, &counts));
        self.counts = counts;
        for reply in std::mem::take(&mut self.replies) {
            self.send(reply, injection);
        }
        self.send(frame, injection);
        self.flush();
        let mut stats = self.stats.lock().unwrap_or_else(|e| e.into_inner());
        stats.ticks += 1;
        stats.armed = self.armed;
        stats.latched = self.latched;
        stats.safe = !live;
    }

    /// Queue a frame for sending, through the injected faults.
    fn send(&mut self, mut frame: Vec<u8>, injection: &Injection) {
        if self.stall_until.is_some_and(|t| Instant::now() < t) {
            return;
        }
        let dropped = injection.drop_rate > 0.0 && self.random() < injection.drop_rate;
        let corrupt = !dropped && injection.corrupt_rate > 0.0 && self.random() < injection.corrupt_rate;
        let mut stats = self.stats.lock().unwrap_or_else(|e| e.into_inner());
        if dropped {
            stats.dropped += 1;
            return;
        }
        if corrupt && frame.len() > 4 {
            let i = 1 + (self.rng as usize) % (frame.len() - 2);
            frame[i] ^= 0x10;
            if frame[i] == 0 {
                frame[i] = 0x10;
            }
            stats.corrupted += 1;
        }
        stats.sent += 1;
        drop(stats);
        let due = Instant::now() + Duration::from_secs_f64(injection.delay_s.max(0.0));
        self.outgoing.push_back((due, frame));
    }

    fn flush(&mut self) {
        let now = Instant::now();
        while self.outgoing.front().is_some_and(|(due, _)| *due <= now) {
            if let Some((_, bytes)) = self.outgoing.pop_front() {
                // A host that is gone leaves the pty's buffer full; the firmware carries on.
                let _ = self.port.write_all_bytes(&bytes);
            }
        }
    }

    fn run(&mut self, stop: &AtomicBool) {
        let period = Duration::from_secs_f64(self.dev.twin().tick_period());
        let mut next = Instant::now();
        let mut stalled_for = 0.0;
        while !stop.load(Ordering::Relaxed) {
            let injection = self.injection.lock().unwrap_or_else(|e| e.into_inner()).clone();
            if injection.stall_s > 0.0 && injection.stall_s != stalled_for {
                self.stall_until = Some(Instant::now() + Duration::from_secs_f64(injection.stall_s));
            }
            stalled_for = injection.stall_s;
            self.tick(&injection);
            next += period;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else if now - next > period * 20 {
                next = now; // far behind (a stopped debugger): start the grid again
            }
        }
    }
}
